//! `lgaa-train`: the training machinery — TOML configs with unknown keys rejected by name, AdamW
//! with PyTorch's exact update, learning-rate schedules, gradient clipping, atomic checkpoints that
//! resume bit-identically, a progress bar, logging, JSON-lines metrics, TensorBoard event files
//! and loss-curve images.

pub mod checkpoint;
pub mod cli;
pub mod config;
pub mod config_lgaa;
pub mod config_prior;
pub mod curve;
pub mod lgaa_task;
pub mod logging;
pub mod optim;
pub mod prep_shading;
pub mod prior_task;
pub mod run;
pub mod schedule;
pub mod tensorboard;

/// `lgaa --version` and `lgaa-train --version`: the package version and the git revision built
/// (`unknown` where git was absent at build time; see `build.rs`).
pub const VERSION: &str = concat!(
    env!("CARGO_PKG_VERSION"),
    " (git ",
    env!("LGAA_GIT_REV"),
    ")"
);

pub use checkpoint::{Checkpoint, CheckpointStore, TrainState};
pub use lgaa_progress::Progress;
pub use optim::{clip_grad_norm, clip_grad_norm_deferred, AdamW, AdamWConfig};
pub use run::{read_scalars, train, LossParts, Resume, RunConfig, Summary, Task};
pub use schedule::LrSchedule;
