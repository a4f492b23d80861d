//! `lgaa-pipeline`: generation (docs/architecture.md §7) as a library, below the training crate:
//! `lgaa generate` is argument parsing around [`generate::run`].
//!
//! - [`run_config`]: the parts of a run's stored config that rebuild its model (`[model]`,
//!   `run.seed`, `data.resolution`);
//! - [`cameras`]: the priors' camera encoding, IDArb's poses, the generation orbit;
//! - [`conditioning`]: text contexts, ImageDream's image condition, the conditioning image file;
//! - [`generate`]: a checkpoint → the rebuilt model → DDIM with LGAA at t ≈ 150 → the asset;
//! - [`output`]: writing the asset (multi-view PNGs, `.ply`, rendered views) and relighting a
//!   rendered view under an environment (`lgaa render --env`).
//!
//! It sits above `lgaa-models` (the networks, the model building, the checkpoint reader), because
//! generation also needs the CLIP towers (`lgaa-clip`, which itself builds on `lgaa-models`) and
//! the renderer (`lgaa-render`) for the turntable (and `lgaa-shading` to relight renders); `lgaa-train` uses its camera and conditioning
//! helpers, so training and generation feed the priors the same way.

pub mod cameras;
pub mod conditioning;
pub mod generate;
pub mod output;
pub mod run_config;

pub use generate::{Condition, Generator, Settings};
pub use run_config::RunModel;
