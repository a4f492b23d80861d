//! The `lgaa-train` run config (TOML). Every field is required (except `data.batch_size`, 1 when
//! absent, so configs stored in older checkpoints still load) and unknown keys are rejected by
//! name, so `configs/tiny.toml` and `configs/paper.toml` spell out every hyperparameter.

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub run: RunSection,
    pub data: DataSection,
    pub model: ModelSection,
    pub loss: LossSection,
    pub optim: OptimSection,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSection {
    /// Where checkpoints, metrics, curves and validation renders go.
    pub out_dir: String,
    pub seed: u64,
    pub epochs: u64,
    /// Stop (with a checkpoint) after this many optimizer steps in total without changing the
    /// schedule, which is laid out for `epochs`; 0 = no limit.
    pub max_steps: u64,
    pub checkpoint_every: u64,
    pub keep_checkpoints: usize,
    pub log_every: u64,
    pub validate_every: u64,
    /// `cpu` (the wgpu training step is a later issue).
    pub device: String,
    /// 1: direct G-buffer supervision; 2: fine-tuning with the deferred-shading loss on the
    /// instances `lgaa prep-shading` selected (paper §3.4). Absent: 1 (prior-training configs
    /// have no stages).
    #[serde(default = "one_u64")]
    pub stage: u64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataSection {
    /// G-Objaverse root (folders or per-object tars).
    pub root: String,
    /// Index JSON (`dir_id/instance_id` list); empty scans the root.
    pub index: String,
    /// Keep-list (the paper filters to 69k instances); empty keeps all.
    pub filter: String,
    /// Caption JSON; empty for none.
    pub captions: String,
    /// When the root has no dataset: write a synthetic one with this many objects (0 = error).
    pub synth_objects: usize,
    pub synth_resolution: usize,
    /// Training resolution (paper 256).
    pub resolution: usize,
    /// Objects per training step, run through the model as one batch (paper 2 per GPU); the
    /// optimizer's batch is `batch_size · optim.grad_accum`. Each object has its own timestep and
    /// noise. Absent (configs written before it): 1.
    #[serde(default = "one")]
    pub batch_size: usize,
    /// Held-out objects (the last ones of the index) for validation.
    pub val_objects: usize,
    /// `random` or `white`.
    pub background: String,
    /// LGM-style grid distortion strength of the input views; 0 disables.
    pub grid_distortion: f64,
    pub mr_srgb: bool,
    /// Prefetching loader threads (samples are built ahead of the step).
    pub workers: usize,
    /// A training epoch that skips more than this fraction of broken samples stops the run.
    pub max_skip_fraction: f64,
    /// Stage 2's keep-list; empty = `<root>/shading_selected.txt` written by `lgaa prep-shading`.
    pub shading_selected: String,
}

fn one() -> usize {
    1
}

fn one_u64() -> u64 {
    1
}

/// The `[model]` section lives with the model building (`lgaa_models::build`), which `lgaa
/// generate` uses without the training crate.
pub use lgaa_models::build::{ModelSection, RANDOM_PRIORS};

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossSection {
    pub mse: f64,
    pub ssim: f64,
    /// LPIPS-VGG weight (paper 5); needs `lgaa weights lpips` when > 0.
    pub lpips: f64,
    /// `kornia` or `3dgs`.
    pub ssim_variant: String,
    pub bce_alpha: f64,
    pub mse_mr: f64,
    /// Depth-distortion weight for the first `distortion_epochs` epochs (paper 2e4), then
    /// `distortion_after` (paper 1e2).
    pub distortion: f64,
    pub distortion_after: f64,
    pub distortion_epochs: u64,
    pub normal_consistency: f64,
    /// Weight of the deferred-shading loss (stage 2 only).
    pub shading: f64,
    /// Training timesteps are uniform in `[t_min, t_max)`.
    pub t_min: usize,
    pub t_max: usize,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimSection {
    pub lr: f64,
    pub min_lr: f64,
    pub warmup_steps: u64,
    /// `cosine`, `linear` or `constant`.
    pub decay: String,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    /// Global gradient-norm clip; 0 disables.
    pub clip_norm: f64,
    pub grad_accum: u64,
}

/// Checks the values that serde cannot (ranges, relations between keys) before anything is built;
/// errors name the key, its value and what is allowed. Nothing is clamped silently.
pub fn validate(cfg: &TrainConfig, source: &str) -> lgaa_tensor::Result<()> {
    let bad = |key: &str, msg: String| -> lgaa_tensor::Result<()> {
        Err(lgaa_tensor::Error::file(source, format!("{key}: {msg}")))
    };
    let (t0, t1) = (cfg.loss.t_min, cfg.loss.t_max);
    if t0 >= t1 || t1 > 1000 {
        return bad(
            "loss.t_min / loss.t_max",
            format!(
                "[{t0}, {t1}): expected t_min < t_max ≤ 1000 (the priors' 1000 training timesteps)"
            ),
        );
    }
    if cfg.run.keep_checkpoints == 0 {
        return bad("run.keep_checkpoints", "0: expected at least 1".into());
    }
    if cfg.data.workers == 0 {
        return bad(
            "data.workers",
            "0: expected at least 1 loader thread".into(),
        );
    }
    if cfg.data.batch_size == 0 {
        return bad("data.batch_size", "0: expected at least 1".into());
    }
    if cfg.optim.grad_accum == 0 {
        return bad("optim.grad_accum", "0: expected at least 1".into());
    }
    if !(0.0..=1.0).contains(&cfg.data.max_skip_fraction) {
        return bad(
            "data.max_skip_fraction",
            format!(
                "{}: expected a fraction in [0, 1]",
                cfg.data.max_skip_fraction
            ),
        );
    }
    if cfg.data.resolution == 0 || cfg.data.resolution % 8 != 0 {
        return bad(
            "data.resolution",
            format!(
                "{}: expected a positive multiple of 8 (the latent is 1/8 of the image)",
                cfg.data.resolution
            ),
        );
    }
    if cfg.model.prior_checkpoint.is_empty() && cfg.model.config != "tiny" {
        return bad(
            "model.prior_checkpoint",
            format!(
                "empty with model.config = `{}`: a full-size model needs its pretrained priors (an ldm .ckpt or \
                 safetensors file); set model.prior_checkpoint = \"{RANDOM_PRIORS}\" to train on random priors on purpose",
                cfg.model.config
            ),
        );
    }
    Ok(())
}
