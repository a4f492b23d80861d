//! `lgaa-clip`: the conditioning encoders of the multi-view priors (docs/facts.md §1: OpenCLIP ViT-H/14,
//! penultimate text layer, 77 tokens; ImageDream's CLIP image tokens).
//!
//! - [`tokenizer`]: the CLIP byte-level BPE tokenizer (49,408 ids, 77-token rows), with the text
//!   clean-up of [`clean`] and the HTML character references of [`html`];
//! - [`vocab`]: the merges file, fetched from the pinned `open_clip_torch` wheel
//!   (`lgaa weights clip-vocab`);
//! - [`text`]: the OpenCLIP text tower (penultimate features for SD-2.x, pooled embedding);
//! - [`vision`]: the CLIP image tower (pooled embedding, token sequence, ImageDream's penultimate
//!   tokens) and [`preprocess`], open_clip's resize / crop / normalise;
//! - [`model`]: both towers with open_clip's state_dict names; [`config`]: ViT-H/14 and tiny;
//! - [`cache`]: caption embeddings stored next to a dataset index.
//!
//! Layers are built from `lgaa-models` [`VarBuilder`](lgaa_models::VarBuilder)s with open_clip's
//! module names, so checkpoints load by prefix (`cond_stage_model.model.` in ldm files).

pub mod block;
pub mod cache;
pub mod clean;
pub mod config;
pub mod encoder;
pub mod html;
pub mod model;
pub mod preprocess;
pub mod text;
pub mod tokenizer;
pub mod vision;
pub mod vocab;

pub use cache::{weights_identity, EmbeddingCache};
pub use config::{ClipConfig, TextConfig, VisionConfig};
pub use encoder::{text_config, vision_config, ClipImageEncoder, ClipTextEncoder, VISION_PREFIX};
pub use model::Clip;
pub use text::{TextLayer, TextTransformer, LDM_PREFIX};
pub use tokenizer::{ClipTokenizer, Tokens};
pub use vision::{VisionOutput, VisionTransformer};
