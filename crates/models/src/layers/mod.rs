//! Building blocks with PyTorch module names and layouts. Each layer is built from a
//! [`VarBuilder`](crate::VarBuilder) positioned at its module path and holds `Var` handles, so
//! layers are cheap to clone and two models can share the same (frozen) weights.

mod attention;
mod basic;
mod cape;
mod embedding;
mod resampler;
mod resnet;
mod transformer;

pub use attention::{CrossAttention, ImagePromptProj, Rotary};
pub use basic::{pixel_shuffle, Conv2d, GroupNorm, LayerNorm, Linear};
pub use cape::{rotate_every_two, Cape};
pub use embedding::{timestep_embedding, TimeEmbed};
pub use resampler::{PerceiverAttention, Resampler, ResamplerConfig, ResamplerFeedForward};
pub use resnet::{Downsample, ResBlock, Upsample};
pub use transformer::{BasicTransformerBlock, FeedForward, SpatialTransformer, TransformerOptions};
