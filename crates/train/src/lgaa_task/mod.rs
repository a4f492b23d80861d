//! The LGAA training task: frozen priors → Wrapper/Switcher → Gaussian decoder → 2DGS render of
//! all 8 views → the paper's losses (docs/architecture.md §6): RGB and albedo `λ_mse·MSE + λ_ssim·SSIM-loss +
//! λ_lpips·LPIPS`, alpha BCE, metallic/roughness MSE, depth distortion (a large weight for the
//! first epochs, then a small one) and normal consistency.
//!
//! Conventions. Rendered albedo has no background (the renderer applies it to colour only), so it is
//! composited as `albedo + (1 − α)·bg` before comparison with the dataset's composited albedo;
//! rendered metallic/roughness are alpha-premultiplied, like the dataset's. The camera fed to the
//! priors is the camera-to-world of each input view in OpenGL axes (`c2w_cv · diag(1, −1, −1, 1)`),
//! translation normalised to unit length, flattened row-major (docs/facts.md §1).
//!
//! Conditioning (`lgaa_models::lgaa::Conditioning`): the text context is the caption's CLIP
//! embedding with `model.text_encoder = clip` (cached next to the index), zeros with `none`. An
//! ImageDream geometry prior (`model.geometry_prior = imagedream`) gets the empty prompt's context
//! instead of the caption, and each sample's first input view as its reference image: its clean
//! latent is the reference frame and its CLIP image features (`model.image_encoder = clip`: the
//! view quantised to 8 bits, open_clip's preprocessing, the tower's penultimate tokens; `none`:
//! one zero token) go through the prior's Resampler. An IDArb appearance prior gets the CLIP
//! embeddings of its three domain prompts (`text_encoder = clip`; zeros with `none`) and the CaPE
//! poses of the input views' real camera centres (`idarb_pose`).
//!
//! Stage 2 (`run.stage = 2`) adds `λ_shading ·` [`lgaa_losses::deferred_shading_loss`]: the
//! rendered G-buffers, un-premultiplied (`Σ w·f / α`; albedo sRGB-decoded, as stored), with the
//! world normal and the per-pixel direction to the camera, shaded under the instance's environment
//! and per-view occlusion/indirect images recovered by `lgaa prep-shading`, composited by the rendered
//! alpha on the sample's background, against the ground-truth RGB. The same conventions as the
//! recovery, so ground-truth G-buffers reproduce the recovery's PSNR (tested).

mod batching;
mod captions;
mod lighting;
mod model;
mod step;
#[cfg(test)]
mod tests;
mod validation;

use batching::Prefetch;
pub use batching::{open_data, open_dataset, open_dataset_with_stop};
use captions::caption_embeddings;
pub use captions::{domain_contexts, text_contexts, TowerIdentity};
pub use lighting::InstanceLighting;
pub use model::*;
pub use validation::{write_grid, Renders};

use crate::config_lgaa::TrainConfig;
use crate::run::{LossParts, Task};
use lgaa_autodiff::Var;
use lgaa_data::{Buffer, Dataset, Sample};
use lgaa_losses::lpips::Lpips;
use lgaa_losses::{bce, mse, ssim_loss, SsimVariant};
use lgaa_models::lgaa::IDARB_DOMAIN_PROMPTS;
use lgaa_models::{
    AppearancePrior, Conditioning, GeometryPrior, LgaaConfig, LgaaModel, ParamStore, Splats,
};
use lgaa_render::{render_splats_batch, Camera};
use lgaa_tensor::{rng, DType, Device, Error, Result, Tensor};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::{Arc, Mutex};

/// The rendered G-buffers of the supervision views, as the renderer returns them.
pub struct RenderedGBuffers {
    /// `[V, 3, H, W]` `Σ w·albedo` (no background).
    pub albedo: Var,
    /// `[V, 1, H, W]` `Σ w·m`, `Σ w·r`.
    pub metallic: Var,
    pub roughness: Var,
    /// `[V, 3, H, W]` `Σ w·n`, world space.
    pub normal_world: Var,
    /// `[V, 1, H, W]`.
    pub alpha: Var,
}

pub struct LgaaTask {
    pub cfg: TrainConfig,
    pub model_cfg: LgaaConfig,
    store: ParamStore,
    model: LgaaModel,
    dataset: Arc<Dataset>,
    train_ids: usize,
    prefetch: Option<Prefetch>,
    /// Caption → text context `[1, 77, context_dim]` (`""` for objects without one).
    captions: Option<HashMap<String, Tensor>>,
    /// ImageDream's image tower (`model.image_encoder = clip`).
    image_encoder: Option<lgaa_clip::ClipImageEncoder>,
    /// IDArb's domain contexts `[3, 77, context_dim]` (`model.text_encoder = clip`).
    domain_context: Option<Tensor>,
    lpips: Option<Lpips>,
    ssim: SsimVariant,
    lighting: Mutex<HashMap<String, Arc<InstanceLighting>>>,
    /// `run.device`: where the parameters live and every step computes.
    device: Device,
    /// From a resumed checkpoint: (epoch, samples of it skipped before the resumed position).
    resumed_skips: Option<(u64, usize)>,
}

impl LgaaTask {
    pub fn new(
        cfg: TrainConfig,
        dataset: Dataset,
        log: &mut dyn FnMut(String),
    ) -> Result<LgaaTask> {
        let model_cfg = model_config(&cfg)?;
        let device = train_device(&cfg)?;
        let store = prior_store(&cfg, log)?;
        if !matches!(cfg.run.stage, 1 | 2) {
            return Err(Error::arg(
                "config",
                format!("run.stage = {}: expected 1 or 2", cfg.run.stage),
            ));
        }
        let mut model = LgaaModel::new(&model_cfg, &store)?;
        if !cfg.model.init_checkpoint.is_empty() {
            let dir = Path::new(&cfg.model.init_checkpoint);
            let ck = crate::CheckpointStore::load(dir)?;
            model = install_params(
                &model,
                &store,
                &ck.params,
                dir,
                "model.init_checkpoint",
                false,
            )?;
            log(format!(
                "initialised the trainable parameters from {}",
                dir.display()
            ));
        }
        let lpips = if cfg.loss.lpips > 0.0 {
            let dir = lgaa_weights::default_weights_dir();
            let t = lgaa_losses::lpips::Trunk::Vgg16;
            // `model.recompute` also checkpoints LPIPS's trunk (its activations over 8 views at
            // 256² are the largest of the step's losses).
            Some(
                Lpips::load(dir.join(t.file_name()), t)?
                    .with_recompute(cfg.model.recompute)
                    .to_device(&device)?,
            )
        } else {
            None
        };
        let ssim = match cfg.loss.ssim_variant.as_str() {
            "kornia" => SsimVariant::Kornia,
            "3dgs" => SsimVariant::Gs3d,
            other => {
                return Err(Error::arg(
                    "config",
                    format!("loss.ssim_variant = `{other}`: expected `kornia` or `3dgs`"),
                ))
            }
        };
        let captions = match cfg.model.text_encoder.as_str() {
            "none" => None,
            "clip" => Some(caption_embeddings(&cfg, &model_cfg, &store, &dataset, log)?),
            other => {
                return Err(Error::arg(
                    "config",
                    format!("model.text_encoder = `{other}`: expected `none` or `clip`"),
                ))
            }
        };
        let domain_context = match &captions {
            Some(c) if model_cfg.appearance_kind == AppearancePrior::IdArb => {
                Some(domain_contexts(c)?)
            }
            _ => None,
        };
        // Built on the host (the same values on every device), then moved once.
        let (store, model, captions) = if device.is_cpu() {
            (store, model, captions)
        } else {
            let store = move_store(store, &device)?;
            let model = LgaaModel::new(&model_cfg, &store)?;
            let captions = captions
                .map(|c| {
                    c.into_iter()
                        .map(|(k, t)| Ok((k, t.to_device(&device)?)))
                        .collect::<Result<HashMap<_, _>>>()
                })
                .transpose()?;
            log(format!("training on {device:?}"));
            (store, model, captions)
        };
        let domain_context = domain_context.map(|t| t.to_device(&device)).transpose()?;
        let image_encoder = image_encoder(&cfg, &model_cfg, &store)?;
        check_prior_store(&cfg, &store)?;
        let train_ids = train_split(dataset.len(), &cfg.data)?;
        Ok(LgaaTask {
            train_ids,
            cfg,
            model_cfg,
            store,
            model,
            dataset: Arc::new(dataset),
            lpips,
            ssim,
            lighting: Mutex::new(HashMap::new()),
            prefetch: None,
            captions,
            image_encoder,
            domain_context,
            device,
            resumed_skips: None,
        })
    }
    /// Objects of the dataset used for training (the rest are held out for validation).
    pub fn num_train_objects(&self) -> usize {
        self.train_ids
    }

    /// `data.batch_size`: the samples of one `loss` call.
    pub fn batch_size(&self) -> usize {
        self.cfg.data.batch_size
    }

    /// `run.device`: where the parameters live and the step computes.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The model as currently installed.
    pub fn model(&self) -> &LgaaModel {
        &self.model
    }

    pub fn num_trainable(&self) -> usize {
        self.model
            .trainable()
            .iter()
            .map(|(_, v)| v.value().numel())
            .sum()
    }
}

impl Task for LgaaTask {
    fn params(&self) -> Vec<(String, Var)> {
        self.model.trainable()
    }

    fn set_params(&mut self, params: &[(String, Tensor)]) -> Result<()> {
        for (n, t) in params {
            self.store.set_value(n, t.to_device(&self.device)?)?;
        }
        // Models hold clones of the store's parameters: rebuild to see the new values (cheap: the
        // frozen weights are shared handles).
        self.model = LgaaModel::new(&self.model_cfg, &self.store)?;
        Ok(())
    }

    /// Batches in an epoch (`data.batch_size` samples each; a last incomplete batch is dropped).
    /// The current epoch's skip count before the data position, so that a resumed run's skip
    /// budget runs out exactly where the uninterrupted run's would.
    fn state(&self, epoch: u64, cursor: u64) -> serde_json::Value {
        serde_json::json!({"epoch": epoch, "skipped": self.skips_before(epoch, cursor)})
    }

    fn restore_state(&mut self, state: &serde_json::Value) -> Result<()> {
        self.resumed_skips = match (state["epoch"].as_u64(), state["skipped"].as_u64()) {
            (Some(e), Some(n)) => Some((e, n as usize)),
            _ => None,
        };
        Ok(())
    }

    fn epoch_len(&self) -> u64 {
        (self.train_ids / self.batch_size()) as u64
    }

    fn loss(&mut self, epoch: u64, index: u64, step: u64) -> Result<(Var, LossParts)> {
        // On a device the rasterizer sizes its pair buffers from a guess checked with the step's
        // one read (a too-small guess makes the loop recompute the step).
        lgaa_render::gpu::set_capacity_mode(!self.device.is_cpu());
        let bs = self.batch_size() as u64;
        let batch = (0..bs)
            .map(|j| self.train_sample(epoch, index * bs + j))
            .collect::<Result<Vec<_>>>()?;
        let (l, parts, _) = self.sample_loss(&batch, step, epoch, index * bs)?;
        Ok((l, parts))
    }

    /// PSNR of RGB and albedo, alpha IoU on the held-out objects; a PNG grid per object
    /// (rows: ground-truth RGB, rendered RGB, ground-truth albedo, rendered albedo; columns: the 8 views).
    fn validate(&mut self, step: u64, dir: &Path) -> Result<BTreeMap<String, f64>> {
        self.validate_views(step, dir)
    }
}

/// The training objects of a dataset of `n` (the last `data.val_objects` are held out), checked
/// against `data.batch_size`.
pub fn train_split(n: usize, data: &crate::config_lgaa::DataSection) -> Result<usize> {
    let val = data.val_objects;
    if val >= n {
        return Err(Error::arg(
            "config",
            format!("data.val_objects = {val}: the dataset has {n} objects, so at most {} can be held out for validation (one must be left for training)", n.saturating_sub(1)),
        ));
    }
    if data.batch_size == 0 || data.batch_size > n - val {
        return Err(Error::arg(
            "config",
            format!(
                "data.batch_size = {}: expected 1 to {} (the training objects of the dataset)",
                data.batch_size,
                n - val
            ),
        ));
    }
    Ok(n - val)
}

fn poisoned<T>(_: std::sync::PoisonError<T>) -> Error {
    Error::arg(
        "lgaa-train",
        "the lighting cache lock was poisoned by a panic",
    )
}

fn opt(s: &str) -> Option<std::path::PathBuf> {
    (!s.is_empty()).then(|| std::path::PathBuf::from(s))
}
