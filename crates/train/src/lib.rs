//! `lgaa-train`: the training machinery — TOML configs with unknown keys rejected by name, AdamW
//! with PyTorch's exact update, learning-rate schedules, gradient clipping, atomic checkpoints that
//! resume bit-identically, a progress bar, JSON-lines metrics and loss-curve images.

pub mod checkpoint;
pub mod cli;
pub mod config;
pub mod config_lgaa;
pub mod curve;
pub mod lgaa_task;
pub mod optim;
pub mod prep_shading;
pub mod progress;
pub mod run;
pub mod schedule;

pub use checkpoint::{Checkpoint, CheckpointStore, TrainState};
pub use optim::{clip_grad_norm, clip_grad_norm_deferred, AdamW, AdamWConfig};
pub use progress::Progress;
pub use run::{read_scalars, train, LossParts, Resume, RunConfig, Summary, Task};
pub use schedule::LrSchedule;
