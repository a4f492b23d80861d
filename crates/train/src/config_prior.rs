//! The run config (TOML) of prior training: `lgaa-train --config configs/prior-tiny.toml` with a
//! `[prior]` section trains one of the frozen networks LGAA builds on — the autoencoder or the
//! multi-view diffusion prior — with the same loop, checkpoints, resume, metrics and progress as
//! LGAA training. Every field is required and unknown keys are rejected by name.

use crate::config_lgaa::{DataSection, OptimSection, RunSection};
use lgaa_tensor::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PriorConfig {
    pub run: RunSection,
    pub data: DataSection,
    pub model: PriorModelSection,
    pub prior: PriorSection,
    pub optim: OptimSection,
}

/// What the prior set is and where it starts from.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PriorModelSection {
    /// `tiny` or `paper`: the sizes of the VAE, the UNets and the text tower (as LGAA's
    /// `model.config`).
    pub config: String,
    /// The prior set to start from (an ldm-named `.ckpt`/`.safetensors`, e.g. the `prior.safetensors`
    /// of an earlier prior run); empty or `"random"`: every network random from `run.seed`.
    pub prior_checkpoint: String,
    /// The caption context: `clip` (the captions through the CLIP text tower of the set, frozen;
    /// the CLIP vocabulary is fetched on first use, as `lgaa weights clip-vocab` does) or `none`
    /// (zeros: an unconditional prior).
    pub text_encoder: String,
}

/// What to train and how.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PriorSection {
    /// `vae`: the autoencoder (`first_stage_model`) on the input views' RGB and albedo,
    /// reconstruction + KL; `mvdream`: the multi-view diffusion prior (`model.diffusion_model`) on
    /// the VAE latents of an object's 4 input views at their cameras, conditioned by its caption;
    /// `idarb`: the appearance prior (`appearance_prior.model.diffusion_model`) on the latents of
    /// the views' albedo, normal and metallic-roughness images, conditioned by the RGB views'.
    pub kind: String,
    /// `fresh`: the trained network starts from its initialisation (its weights in
    /// `model.prior_checkpoint`, if any, are ignored); `checkpoint`: it is fine-tuned from them.
    pub init: String,
    /// The diffusion target: `eps` (SD-2.1 base, MVDream) or `v`.
    pub prediction: String,
    /// Probability that an object's condition is dropped for classifier-free guidance training:
    /// its caption replaced by the empty prompt's (`mvdream`), its RGB latents by zeros (`idarb`).
    pub cfg_dropout: f64,
    /// Min-SNR loss weighting `min(SNR_t, γ)/SNR_t` per sample (IDArb's, γ = 5); 0 = unweighted.
    pub min_snr_gamma: f64,
    /// Training timesteps are uniform in `[t_min, t_max)`.
    pub t_min: usize,
    pub t_max: usize,
    /// The KL weight of the autoencoder loss (ldm's meaning: SD 1e-6).
    pub kl_weight: f64,
    /// After VAE training, rescale the autoencoder exactly (its `quant_conv` and
    /// `post_quant_conv`) so that the diffusion latents `0.18215·μ` of the training views have
    /// unit standard deviation, the property SD's scale factor was chosen for.
    pub unit_latents: bool,
    /// Validation samples of the diffusion prior: these prompts (the held-out objects' captions
    /// are added), each from a fixed seed, with `val_steps` DDIM steps at guidance `val_guidance`.
    pub val_prompts: Vec<String>,
    pub val_steps: usize,
    pub val_guidance: f64,
    /// `mvdream` only: train the CLIP text tower (`cond_stage_model.*`) with the UNet, the
    /// captions' contexts computed with gradients every step, instead of reading a frozen tower.
    /// MVDream keeps a *pretrained* CLIP frozen; a tiny tower trained from scratch with the prior
    /// is what gives the caption words distinct, useful contexts when none can be downloaded.
    #[serde(default)]
    pub train_text_tower: bool,
    /// The type `prior.safetensors` is written in at the end: `f32`, or `f16` (half the size, for
    /// a set to ship; loading widens it to the compute type).
    #[serde(default = "default_export_dtype")]
    pub export_dtype: String,
}

fn default_export_dtype() -> String {
    "f32".into()
}

/// The tensor type of a `prior.export_dtype` name (`f32`, `f16`); `None` for any other.
pub fn export_dtype(name: &str) -> Option<lgaa_tensor::DType> {
    match name {
        "f32" => Some(lgaa_tensor::DType::F32),
        "f16" => Some(lgaa_tensor::DType::F16),
        _ => None,
    }
}

/// The trained network.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PriorKind {
    Vae,
    MvDream,
    IdArb,
}

impl PriorKind {
    pub fn name(self) -> &'static str {
        match self {
            PriorKind::Vae => "vae",
            PriorKind::MvDream => "mvdream",
            PriorKind::IdArb => "idarb",
        }
    }

    /// Where the trained network's parameters live in the prior set.
    pub fn prefix(self) -> &'static str {
        match self {
            PriorKind::Vae => lgaa_models::lgaa::VAE_PREFIX,
            PriorKind::MvDream => lgaa_models::lgaa::GEOMETRY_PRIOR_PREFIX,
            PriorKind::IdArb => lgaa_models::lgaa::APPEARANCE_PRIOR_PREFIX,
        }
    }
}

impl PriorConfig {
    pub fn kind(&self) -> Result<PriorKind> {
        match self.prior.kind.as_str() {
            "vae" => Ok(PriorKind::Vae),
            "mvdream" => Ok(PriorKind::MvDream),
            "idarb" => Ok(PriorKind::IdArb),
            other => Err(Error::arg(
                "config",
                format!("prior.kind = `{other}`: expected `vae`, `mvdream` or `idarb`"),
            )),
        }
    }

    pub fn prediction(&self) -> Result<lgaa_models::Prediction> {
        match self.prior.prediction.as_str() {
            "eps" => Ok(lgaa_models::Prediction::Epsilon),
            "v" => Ok(lgaa_models::Prediction::VPrediction),
            other => Err(Error::arg(
                "config",
                format!("prior.prediction = `{other}`: expected `eps` or `v`"),
            )),
        }
    }

    /// `prior.init = checkpoint`.
    pub fn fine_tune(&self) -> Result<bool> {
        match self.prior.init.as_str() {
            "fresh" => Ok(false),
            "checkpoint" => Ok(true),
            other => Err(Error::arg(
                "config",
                format!("prior.init = `{other}`: expected `fresh` or `checkpoint`"),
            )),
        }
    }

    /// `model.text_encoder = clip`.
    pub fn text_on(&self) -> Result<bool> {
        match self.model.text_encoder.as_str() {
            "clip" => Ok(true),
            "none" => Ok(false),
            other => Err(Error::arg(
                "config",
                format!("model.text_encoder = `{other}`: expected `clip` or `none`"),
            )),
        }
    }

    /// The starting prior set, or `None` for random networks.
    pub fn prior_file(&self) -> Option<&Path> {
        match self.model.prior_checkpoint.as_str() {
            "" | crate::config_lgaa::RANDOM_PRIORS => None,
            p => Some(Path::new(p)),
        }
    }
}

/// Checks what serde cannot (names, ranges, relations) before anything is built; errors name the
/// key, its value and what is allowed.
pub fn validate(cfg: &PriorConfig, source: &str) -> Result<()> {
    let bad = |key: &str, msg: String| -> Result<()> {
        Err(Error::file(source, format!("{key}: {msg}")))
    };
    let kind = cfg.kind().map_err(|e| Error::file(source, e.to_string()))?;
    cfg.prediction()
        .map_err(|e| Error::file(source, e.to_string()))?;
    let fine_tune = cfg
        .fine_tune()
        .map_err(|e| Error::file(source, e.to_string()))?;
    cfg.text_on()
        .map_err(|e| Error::file(source, e.to_string()))?;
    if !matches!(cfg.model.config.as_str(), "tiny" | "paper") {
        return bad(
            "model.config",
            format!("`{}`: expected `tiny` or `paper`", cfg.model.config),
        );
    }
    if cfg.run.stage != 1 {
        return bad(
            "run.stage",
            format!(
                "{}: stages are LGAA's; a prior run has none (leave it out)",
                cfg.run.stage
            ),
        );
    }
    if fine_tune && cfg.prior_file().is_none() {
        return bad(
            "prior.init",
            "`checkpoint` fine-tunes the network of model.prior_checkpoint, which is empty".into(),
        );
    }
    if !(0.0..=1.0).contains(&cfg.prior.cfg_dropout) {
        return bad(
            "prior.cfg_dropout",
            format!(
                "{}: expected a probability in [0, 1]",
                cfg.prior.cfg_dropout
            ),
        );
    }
    let (t0, t1) = (cfg.prior.t_min, cfg.prior.t_max);
    if t0 >= t1 || t1 > 1000 {
        return bad(
            "prior.t_min / prior.t_max",
            format!("[{t0}, {t1}): expected t_min < t_max ≤ 1000"),
        );
    }
    if cfg.prior.train_text_tower && (cfg.prior.kind != "mvdream" || !cfg.text_on()?) {
        return bad(
            "prior.train_text_tower",
            format!(
                "true with prior.kind = `{}`, model.text_encoder = `{}`: the text tower trains with the multi-view prior (`mvdream`) and `clip` captions",
                cfg.prior.kind, cfg.model.text_encoder
            ),
        );
    }
    if export_dtype(&cfg.prior.export_dtype).is_none() {
        return bad(
            "prior.export_dtype",
            format!("`{}`: expected `f32` or `f16`", cfg.prior.export_dtype),
        );
    }
    if !(cfg.prior.kl_weight >= 0.0 && cfg.prior.kl_weight.is_finite()) {
        return bad(
            "prior.kl_weight",
            format!("{}: expected a finite weight ≥ 0", cfg.prior.kl_weight),
        );
    }
    if !(cfg.prior.min_snr_gamma >= 0.0 && cfg.prior.min_snr_gamma.is_finite()) {
        return bad(
            "prior.min_snr_gamma",
            format!(
                "{}: expected a finite γ ≥ 0 (0: unweighted)",
                cfg.prior.min_snr_gamma
            ),
        );
    }
    if kind != PriorKind::Vae && (cfg.prior.val_steps == 0 || cfg.prior.val_steps > 1000) {
        return bad(
            "prior.val_steps",
            format!("{}: expected 1 to 1000 DDIM steps", cfg.prior.val_steps),
        );
    }
    if !cfg.prior.val_guidance.is_finite() {
        return bad(
            "prior.val_guidance",
            format!("{}: expected a finite scale", cfg.prior.val_guidance),
        );
    }
    if cfg.data.grid_distortion > 0.0 {
        return bad(
            "data.grid_distortion",
            format!(
                "{}: a prior learns the views as they are; distorted views are not multi-view consistent (set 0)",
                cfg.data.grid_distortion
            ),
        );
    }
    let f = 2usize.pow(
        match cfg.model.config.as_str() {
            "tiny" => lgaa_models::VaeConfig::tiny(),
            _ => lgaa_models::VaeConfig::paper(),
        }
        .ch_mult
        .len() as u32
            - 1,
    );
    // The tiny UNet halves the latent twice: the latent side must divide by 4.
    if cfg.data.resolution == 0 || cfg.data.resolution % (4 * f) != 0 {
        return bad(
            "data.resolution",
            format!(
                "{}: expected a positive multiple of {} (the VAE's factor {f} times the UNet's 4)",
                cfg.data.resolution,
                4 * f
            ),
        );
    }
    for (key, v) in [
        ("run.keep_checkpoints", cfg.run.keep_checkpoints as u64),
        ("data.workers", cfg.data.workers as u64),
        ("data.batch_size", cfg.data.batch_size as u64),
        ("optim.grad_accum", cfg.optim.grad_accum),
    ] {
        if v == 0 {
            return bad(key, "0: expected at least 1".into());
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `configs/prior-tiny.toml` with `sets`, validated.
    fn check(sets: &[&str]) -> Result<()> {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/prior-tiny.toml");
        let text = std::fs::read_to_string(path).unwrap();
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        let (cfg, _) = crate::config::from_toml::<PriorConfig>(&text, "prior-tiny.toml", &sets)?;
        validate(&cfg, "prior-tiny.toml")
    }

    #[test]
    fn the_shipped_prior_configs_are_valid() {
        for name in ["prior-vae-tiny", "prior-tiny", "prior-idarb-tiny"] {
            let path = format!("{}/../../configs/{name}.toml", env!("CARGO_MANIFEST_DIR"));
            let text = std::fs::read_to_string(&path).unwrap();
            let (cfg, _) = crate::config::from_toml::<PriorConfig>(&text, &path, &[]).unwrap();
            validate(&cfg, &path).unwrap();
        }
    }

    /// Every bad value is an error naming the file and the key.
    #[test]
    fn bad_prior_values_name_the_key() {
        for (set, key) in [
            ("prior.kind=\"unet\"", "prior.kind"),
            ("prior.prediction=\"x0\"", "prior.prediction"),
            ("prior.init=\"warm\"", "prior.init"),
            ("prior.cfg_dropout=1.5", "prior.cfg_dropout"),
            ("prior.t_min=1000", "prior.t_min"),
            ("prior.t_max=1001", "prior.t_max"),
            ("prior.kl_weight=-1.0", "prior.kl_weight"),
            ("prior.min_snr_gamma=nan", "prior.min_snr_gamma"),
            ("prior.export_dtype=\"bf16\"", "prior.export_dtype"),
            ("model.text_encoder=\"none\"", "prior.train_text_tower"),
            ("prior.kind=\"idarb\"", "prior.train_text_tower"),
        ] {
            let e = match check(&[set]) {
                Ok(()) => panic!("{set} accepted"),
                Err(e) => e.to_string(),
            };
            assert!(
                e.contains("prior-tiny.toml") && e.contains(key),
                "{set}: {e}"
            );
        }
        check(&[
            "prior.train_text_tower=false",
            "model.text_encoder=\"none\"",
        ])
        .unwrap();
    }
}
