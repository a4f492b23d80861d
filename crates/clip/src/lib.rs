//! `lgaa-clip`: the conditioning encoders of the multi-view priors.
//!
//! - [`tokenizer`]: the CLIP byte-level BPE tokenizer (49,408 ids, 77-token context), with the
//!   text clean-up of [`clean`] and the HTML references of [`html`];
//! - [`vocab`]: the merges file, fetched from the pinned `open_clip_torch` wheel
//!   (`lgaa weights clip-vocab`).

pub mod clean;
pub mod html;
pub mod tokenizer;
pub mod vocab;

pub use tokenizer::{ClipTokenizer, Tokens};
