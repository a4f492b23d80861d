//! Building the LGAA model of a run from its `[model]` config section, and reinstalling a
//! checkpoint's trainable parameters into it. Training (`lgaa-train`) and generation
//! (`lgaa-pipeline`) both build through here, so `lgaa generate` rebuilds exactly the model a run
//! trained, random priors included (same names, same seed, same values).

use crate::lgaa::{Scale, ADAPTER_PREFIX, APPEARANCE_PRIOR_PREFIX, GEOMETRY_PRIOR_PREFIX};
use crate::{
    AppearancePrior, GeometryPrior, LgaaConfig, LgaaModel, ParamStore, UNetConfig, Unused,
};
use lgaa_tensor::{DType, Error, Result, Tensor};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// The `[model]` section of an `lgaa-train` run config (TOML). Every field is required and unknown
/// keys are rejected by name.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSection {
    /// `tiny` or `paper`.
    pub config: String,
    /// Pretrained prior/VAE weights (ldm `.ckpt`/`.pt` or safetensors); empty = random priors.
    pub prior_checkpoint: String,
    /// The appearance prior's own weights (IDArb's `unet/diffusion_pytorch_model.safetensors` in
    /// diffusers naming, or an ldm-named UNet file), loaded over `prior_checkpoint` at
    /// `appearance_prior.model.diffusion_model.*`; empty = the appearance prior comes from
    /// `prior_checkpoint` (or is random with random priors).
    pub appearance_checkpoint: String,
    /// Storage of the frozen priors' weight matrices and kernels: `f32`, or `bf16` / `f16` (half the
    /// memory; every op widens them and computes in f32). Trainable parameters are always f32.
    pub prior_dtype: String,
    /// The geometry (RGB) prior: `mvdream` (text-conditioned) or `imagedream` (image-conditioned;
    /// each sample's first input view is the reference image).
    pub geometry_prior: String,
    /// The appearance (PBR) prior: `idarb` (the paper's) or `mvdream` (an MVDream-shaped UNet with
    /// its own weights).
    pub appearance_kind: String,
    /// The appearance-prior branch on (`false`: the "w/o appearance prior" ablation).
    pub appearance_prior: bool,
    pub switcher: bool,
    /// Gradient checkpointing of the wrapped blocks.
    pub recompute: bool,
    /// The priors' text context: `none` (zeros) or `clip` (each caption through the CLIP text tower
    /// stored with the priors, computed once and cached next to the dataset index; the CLIP
    /// vocabulary is fetched on first use, as `lgaa weights clip-vocab` does).
    pub text_encoder: String,
    /// ImageDream's image features of the reference view: `clip` (the CLIP image tower stored with
    /// the priors at `cond_stage_model.model.visual.*`; for random priors random from the run seed,
    /// like the text tower) or `none` (zero features). Unused by an MVDream geometry prior.
    pub image_encoder: String,
    /// Start a fresh run from the trainable parameters of this checkpoint directory (e.g. stage 1's
    /// last `runs/…/checkpoints/step-…`); empty = the initialisation (zero convs). Ignored on resume.
    pub init_checkpoint: String,
    /// What the geometry prior predicts, for sampling (`lgaa generate`): `eps` (MVDream,
    /// ImageDream; the default) or `v` (the tiny prior set `lgaa-train` trains, docs/priors.md).
    #[serde(default = "eps")]
    pub prior_prediction: String,
}

fn eps() -> String {
    "eps".into()
}

/// `model.prior_checkpoint` spelling out that the priors are random on purpose.
pub const RANDOM_PRIORS: &str = "random";

impl ModelSection {
    /// The prior weights file, or `None` for random priors (`prior_checkpoint` empty or
    /// `"random"`; the run config allows the empty form only for the tiny config).
    pub fn prior_file(&self) -> Option<&Path> {
        match self.prior_checkpoint.as_str() {
            "" | RANDOM_PRIORS => None,
            p => Some(Path::new(p)),
        }
    }

    /// `model.image_encoder`: `clip` (true) or `none` (false).
    pub fn image_encoder_on(&self) -> Result<bool> {
        match self.image_encoder.as_str() {
            "clip" => Ok(true),
            "none" => Ok(false),
            other => Err(Error::arg(
                "config",
                format!("model.image_encoder = `{other}`: expected `none` or `clip`"),
            )),
        }
    }

    /// `model.prior_prediction`.
    pub fn prediction(&self) -> Result<crate::Prediction> {
        match self.prior_prediction.as_str() {
            "eps" => Ok(crate::Prediction::Epsilon),
            "v" => Ok(crate::Prediction::VPrediction),
            other => Err(Error::arg(
                "config",
                format!("model.prior_prediction = `{other}`: expected `eps` or `v`"),
            )),
        }
    }

    /// `model.prior_dtype`: the storage type of the frozen priors' weights.
    pub fn prior_dtype(&self) -> Result<DType> {
        match self.prior_dtype.as_str() {
            "f32" => Ok(DType::F32),
            "bf16" => Ok(DType::BF16),
            "f16" => Ok(DType::F16),
            other => Err(Error::arg(
                "config",
                format!("model.prior_dtype = `{other}`: expected `f32`, `bf16` or `f16`"),
            )),
        }
    }

    /// The model configuration: `model.config` (`tiny` or `paper`) with its priors
    /// (`model.geometry_prior`, `model.appearance_kind`), the run's training `resolution` and the
    /// ablation switches. Unknown names (also of `model.image_encoder`) are errors naming the key.
    pub fn lgaa_config(&self, resolution: usize) -> Result<LgaaConfig> {
        let scale = Scale::parse(&self.config)?;
        let geometry = GeometryPrior::parse("model.geometry_prior", &self.geometry_prior)?;
        self.prediction()?;
        let appearance = AppearancePrior::parse("model.appearance_kind", &self.appearance_kind)?;
        self.image_encoder_on()?;
        let mut model_cfg = LgaaConfig::new(scale, geometry, appearance);
        model_cfg.image_size = resolution;
        model_cfg.appearance_prior = self.appearance_prior;
        model_cfg.switcher = self.switcher;
        model_cfg.recompute = self.recompute;
        Ok(model_cfg)
    }

    /// The parameter store of a run's frozen weights: random from `seed` (the run's `run.seed`)
    /// without `model.prior_checkpoint`, else that file (new layers initialised from `seed`), with
    /// `model.appearance_checkpoint` over it; frozen weights held in `model.prior_dtype`. The same
    /// names and seed give the same values, so `lgaa generate` rebuilds a run's random priors
    /// exactly. [`ModelSection::check_prior_store`] reports what did not load once every model is
    /// built. `resolution` as for [`ModelSection::lgaa_config`].
    pub fn prior_store(
        &self,
        seed: u64,
        resolution: usize,
        log: &mut dyn FnMut(String),
    ) -> Result<ParamStore> {
        let dtype = self.prior_dtype()?;
        let appearance = &self.appearance_checkpoint;
        let store = match self.prior_file() {
            None => {
                if !appearance.is_empty() {
                    return Err(Error::arg(
                        "config",
                        format!("model.appearance_checkpoint = `{appearance}` needs model.prior_checkpoint (the geometry prior and VAE weights) too"),
                    ));
                }
                log(format!(
                    "priors: random from seed {seed} (no model.prior_checkpoint given)"
                ));
                ParamStore::random(seed)
            }
            Some(prior) if appearance.is_empty() => {
                ParamStore::load(prior)?.with_init_seed(seed)?
            }
            Some(prior) => {
                // Every appearance-prior weight comes from its own file: none falls back to the
                // prior checkpoint's copy.
                let mut t = crate::params::load_tensors(prior)?;
                let before = t.len();
                let own = format!("{APPEARANCE_PRIOR_PREFIX}.");
                t.retain(|k, _| !k.starts_with(&own));
                let model_cfg = self.lgaa_config(resolution)?;
                let a = appearance_tensors(Path::new(appearance), &model_cfg.appearance)?;
                log(format!(
                    "appearance prior: {} tensors from {appearance} (in place of {} in {})",
                    a.len(),
                    before - t.len(),
                    prior.display()
                ));
                ParamStore::from_tensors(t, prior.display().to_string())
                    .with_init_seed(seed)?
                    .overlay(a, appearance.clone())?
            }
        };
        if dtype != DType::F32 {
            log(format!("frozen prior weights held in {dtype}"));
        }
        store.with_frozen_dtype(dtype)
    }

    /// After every model of a run is built from `store`: missing or mis-shaped prior weights are
    /// one error naming the file and keys. Keys no model used are fine in `model.prior_checkpoint`
    /// (EMA copies, schedule buffers, towers a run does not use) but not under the appearance prior
    /// when `model.appearance_checkpoint` loads it (a file of another architecture).
    pub fn check_prior_store(&self, store: &ParamStore) -> Result<()> {
        let unused = if self.appearance_checkpoint.is_empty() {
            Unused::Allow
        } else {
            Unused::AllowExcept(vec![format!("{APPEARANCE_PRIOR_PREFIX}.")])
        };
        store.finish(&unused)
    }
}

/// The tensors of an appearance-prior UNet file under the store's appearance-prior names: a
/// diffusers `UNet2DConditionModel` state dict (IDArb's `unet/…safetensors`) is renamed to ldm
/// names; an ldm-named file keeps its `model.diffusion_model.*` keys (or all keys of a bare UNet).
pub fn appearance_tensors(path: &Path, ucfg: &UNetConfig) -> Result<BTreeMap<String, Tensor>> {
    let t = crate::params::load_tensors(path)?;
    let ldm_prefix = format!("{GEOMETRY_PRIOR_PREFIX}.");
    let unet = if t.keys().any(|k| k.starts_with(&ldm_prefix)) {
        crate::params::strip_prefix(&t, GEOMETRY_PRIOR_PREFIX)
    } else if t
        .keys()
        .any(|k| k.starts_with("down_blocks.") || k.starts_with("mid_block."))
    {
        crate::names::unet_from_diffusers(t, ucfg)
    } else {
        t
    };
    if unet.is_empty() {
        return Err(Error::file(
            path.display(),
            "model.appearance_checkpoint holds no UNet tensors",
        ));
    }
    Ok(crate::params::add_prefix(unet, APPEARANCE_PRIOR_PREFIX))
}

/// Installs the trainable parameters `params` (of checkpoint `dir`, named in errors as `what`)
/// into `store` and returns the model rebuilt from it. Every missing or mis-shaped parameter is
/// reported in one error; with `strict`, so are `lgaa.*` parameters the model does not have (a
/// checkpoint of another configuration).
pub fn install_params(
    model: &LgaaModel,
    store: &ParamStore,
    params: &BTreeMap<String, Tensor>,
    dir: &Path,
    what: &str,
    strict: bool,
) -> Result<LgaaModel> {
    let trainable = model.trainable();
    let mut problems = vec![];
    for (name, v) in &trainable {
        match params.get(name) {
            None => problems.push(format!("missing `{name}`")),
            Some(t) if t.shape() != v.shape() => problems.push(format!(
                "`{name}` is {:?}, the model needs {:?}",
                t.shape(),
                v.shape()
            )),
            Some(t) => store.set_value(name, t.to_dtype(v.value().dtype())?)?,
        }
    }
    if strict {
        let prefix = format!("{ADAPTER_PREFIX}.");
        for name in params.keys() {
            if name.starts_with(&prefix) && !trainable.iter().any(|(n, _)| n == name) {
                problems.push(format!("unexpected `{name}`"));
            }
        }
    }
    if !problems.is_empty() {
        const SHOWN: usize = 8;
        let more = problems.len().saturating_sub(SHOWN);
        problems.truncate(SHOWN);
        if more > 0 {
            problems.push(format!("… and {more} more"));
        }
        return Err(Error::file(
            dir.display(),
            format!("{what} does not fit this model: {}", problems.join("; ")),
        ));
    }
    // Models hold clones of the store's parameters: rebuild to see the new values.
    LgaaModel::new(&model.config, store)
}
