//! `lgaa-models`: the networks of LGAA, written with PyTorch's module names so checkpoints load by
//! walking a prefix path ([`params::VarBuilder`]).
//!
//! - [`build`]: the model of a run from its `[model]` config section, a checkpoint's parameters
//!   installed into it;
//! - [`run_checkpoint`]: `lgaa-train`'s checkpoint directories, read-only;
//! - [`params`]: the parameter store (load/save, frozen vs trainable, random init, shape-only meta
//!   mode, one error for every mismatch);
//! - [`checkpoint`]: PyTorch zip checkpoints read without Python (restricted unpickler);
//! - [`layers`]: Linear, Conv2d, norms, attention, ResBlock, SpatialTransformer, resamplers,
//!   timestep embedding;
//! - [`unet`]: the MVDream multi-view UNet (ldm names) returning the features LGAA consumes;
//! - [`vae`]: the SD VAE encoder and decoder (ldm names);
//! - [`schedule`]: the SD noise schedule (`ᾱ_t`, `add_noise`, counter-based noise);
//! - [`ddim`]: the DDIM sampler (diffusers' `DDIMScheduler` conventions) and classifier-free guidance;
//! - [`generate`]: text-to-multi-view sampling with LGAA applied once near t = 150;
//! - [`names`]: ldm ↔ diffusers UNet and VAE parameter names;
//! - [`keys`]: which keys of a checkpoint file a model uses, whatever its prefix and naming;
//! - [`wrapper`]: the LGAA Wrapper (zero-initialised 1×1 convs around the frozen decoder blocks);
//! - [`lgaa`]: the LGAA model: priors → Wrapper → Switcher → GaussianDecoder → 2DGS splats.

pub mod build;
pub mod checkpoint;
pub mod ddim;
pub mod generate;
pub mod keys;
pub mod layers;
pub mod lgaa;
pub mod names;
pub mod objective;
pub mod params;
pub mod run_checkpoint;
pub mod schedule;
pub mod unet;
pub mod vae;
pub mod wrapper;

pub use build::ModelSection;
pub use ddim::{cfg_combine, guided, Ddim, DdimConfig, Prediction, TimestepSpacing};
pub use generate::{GenerateConfig, Generated, TextEncoder};
pub use lgaa::{
    AppearancePrior, Conditioning, DecoderMode, GaussianDecoder, GeometryInputs, GeometryPrior,
    LgaaConfig, LgaaFeatures, LgaaModel, PixelShuffleDecoder, Scale, SplatDecoder, Splats,
    Switcher, WrapperMode,
};
pub use params::{Init, ParamInfo, ParamStore, Selection, Unused, VarBuilder};
pub use schedule::NoiseSchedule;
pub use unet::{imagedream_frames, DomainConfig, ImagePromptConfig, UNet, UNetConfig, UNetOutput};
pub use vae::{VaeConfig, VaeDecoder, VaeEncoder};
pub use wrapper::{Wrapper, WrapperOutput};
