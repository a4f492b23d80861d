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

/// An instance's recovered lighting at the training resolution (stage 2).
pub struct InstanceLighting {
    pub env: lgaa_shading::EnvLight,
    /// View index → (occlusion `[1, H, W]`, indirect `[3, H, W]`).
    pub views: HashMap<usize, (Tensor, Tensor)>,
}

/// The loader of the current training epoch and the last sample it gave.
struct Prefetch {
    epoch: u64,
    loader: lgaa_data::Loader,
    /// The first position `last` can stand for (the search for it started there).
    from: usize,
    last: Option<(usize, Sample)>,
}

impl Drop for Prefetch {
    /// The epoch's skip count, when there were skips (an epoch ends or the run stops).
    fn drop(&mut self) {
        let r = self.loader.report();
        if r.skipped > 0 {
            eprintln!(
                "lgaa-train: epoch {}: skipped {} of {} training samples built (broken files; see the warnings)",
                self.epoch, r.skipped, r.seen
            );
        }
    }
}

/// Recovered lightings kept in memory (each is a few hundred kB at the default settings).
const LIGHTING_CACHE: usize = 256;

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

/// The priors' camera encoding and IDArb's poses, shared with generation.
pub use lgaa_pipeline::cameras::{idarb_poses, prior_camera};
/// ImageDream's image condition, shared with generation.
pub use lgaa_pipeline::conditioning::reference_features;

/// The model configuration of a run ([`lgaa_models::ModelSection::lgaa_config`] at `data.resolution`).
pub fn model_config(cfg: &TrainConfig) -> Result<LgaaConfig> {
    cfg.model.lgaa_config(cfg.data.resolution)
}

/// `model.image_encoder`: `clip` (true) or `none` (false).
pub fn image_encoder_on(cfg: &TrainConfig) -> Result<bool> {
    cfg.model.image_encoder_on()
}

/// The device of `run.device`: `cpu`, or `wgpu` (the default adapter; `LGAA_ADAPTER` picks one).
/// Both stages run there (stage 2's deferred shading samples the cube maps in shading.wgsl).
pub fn train_device(cfg: &TrainConfig) -> Result<Device> {
    match cfg.run.device.as_str() {
        "cpu" => Ok(Device::Cpu),
        "wgpu" => Device::wgpu().map_err(|e| {
            Error::arg(
                "config",
                format!("run.device = `wgpu`: no usable adapter: {e}"),
            )
        }),
        other => Err(Error::arg(
            "config",
            format!("run.device = `{other}`: expected `cpu` or `wgpu`"),
        )),
    }
}

/// ImageDream's image tower of a run (`lgaa_pipeline::conditioning::image_encoder`).
pub fn image_encoder(
    cfg: &TrainConfig,
    model_cfg: &LgaaConfig,
    store: &ParamStore,
) -> Result<Option<lgaa_clip::ClipImageEncoder>> {
    lgaa_pipeline::conditioning::image_encoder(&cfg.model, model_cfg, store)
}

/// Moves every parameter of `store` (frozen and trainable, keeping identities) to `device`, and
/// makes it the device of parameters created later.
pub fn move_store(store: ParamStore, device: &Device) -> Result<ParamStore> {
    for p in store.params()? {
        let v = store.get(&p.name)?;
        store.set_value(&p.name, v.value().to_device(device)?)?;
    }
    store.with_dtype(DType::F32, device.clone())
}

/// `model.prior_dtype`: the storage type of the frozen priors' weights.
pub fn prior_dtype(cfg: &TrainConfig) -> Result<DType> {
    cfg.model.prior_dtype()
}

/// The parameter store of a run's frozen weights ([`lgaa_models::ModelSection::prior_store`] from `run.seed`).
pub fn prior_store(cfg: &TrainConfig, log: &mut dyn FnMut(String)) -> Result<ParamStore> {
    cfg.model
        .prior_store(cfg.run.seed, cfg.data.resolution, log)
}

/// After every model of a run is built from `store` ([`lgaa_models::ModelSection::check_prior_store`]).
pub fn check_prior_store(cfg: &TrainConfig, store: &ParamStore) -> Result<()> {
    cfg.model.check_prior_store(store)
}

pub use lgaa_models::build::{appearance_tensors, install_params};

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
        let n = dataset.len();
        let val = cfg.data.val_objects;
        if val >= n {
            return Err(Error::arg(
                "config",
                format!("data.val_objects = {val}: the dataset has {n} objects, so at most {} can be held out for validation (one must be left for training)", n.saturating_sub(1)),
            ));
        }
        if cfg.data.batch_size == 0 || cfg.data.batch_size > n - val {
            return Err(Error::arg(
                "config",
                format!(
                    "data.batch_size = {}: expected 1 to {} (the training objects of the dataset)",
                    cfg.data.batch_size,
                    n - val
                ),
            ));
        }
        Ok(LgaaTask {
            train_ids: n - val,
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

    /// Samples of `epoch` skipped at positions before `cursor`, as far as this task has seen them.
    fn skips_before(&self, epoch: u64, cursor: u64) -> usize {
        let cursor = cursor as usize;
        match &self.prefetch {
            Some(p) if p.epoch == epoch => {
                let r = p.loader.report();
                p.loader.skipped_before() + r.positions.iter().filter(|&&q| q < cursor).count()
            }
            _ => match self.resumed_skips {
                Some((e, n)) if e == epoch => n,
                _ => 0,
            },
        }
    }

    /// The recovered lighting of instance `id`, read and resized once (stage 2).
    pub fn lighting(&self, id: &str) -> Result<Arc<InstanceLighting>> {
        if let Some(l) = self.lighting.lock().map_err(poisoned)?.get(id) {
            return Ok(l.clone());
        }
        let root = &self.dataset.config.root;
        let rec = crate::prep_shading::read_shading(root, id)?;
        let env = crate::prep_shading::env_from_base(&rec.base, rec.env_min_resolution)?
            .to_device(&self.device)?;
        let res = self.cfg.data.resolution;
        let mut views = HashMap::new();
        for (v, occ, ind) in rec.views {
            // Both are 0 off the object (where nothing was optimised): resize the values over the
            // optimised pixels only.
            let mut mask = lgaa_data::Image::zeros(ind.width, ind.height, 1);
            for (m, px) in mask.data.iter_mut().zip(ind.data.chunks_exact(3)) {
                *m = if px.iter().any(|&x| x > 0.0) {
                    1.0
                } else {
                    0.0
                };
            }
            let (occ, _) = lgaa_data::image_ops::resize_area_weighted(&occ, &mask, res, res);
            let (ind, _) = lgaa_data::image_ops::resize_area_weighted(&ind, &mask, res, res);
            let on = |i: &lgaa_data::Image| i.to_tensor()?.to_device(&self.device);
            views.insert(v, (on(&occ)?, on(&ind)?));
        }
        let l = Arc::new(InstanceLighting { env, views });
        let mut cache = self.lighting.lock().map_err(poisoned)?;
        if cache.len() >= LIGHTING_CACHE {
            cache.clear();
        }
        cache.insert(id.to_string(), l.clone());
        Ok(l)
    }

    /// The stage-2 deferred-shading loss of sample `s` for rendered G-buffers `r` (see the module docs).
    pub fn shading_loss(&self, s: &Sample, r: &RenderedGBuffers) -> Result<Var> {
        let light = self.lighting(&s.id)?;
        let (mut occ, mut ind) = (vec![], vec![]);
        for v in &s.views {
            let (o, i) = light.views.get(&v.index).ok_or_else(|| {
                Error::file(
                    crate::prep_shading::shading_dir(&self.dataset.config.root, &s.id).display(),
                    format!(
                        "no recovered occlusion/indirect image for view {} (rerun `lgaa prep-shading` with that view)",
                        v.index
                    ),
                )
            })?;
            occ.push(o.clone());
            ind.push(i.clone());
        }
        let stack = |t: &[Tensor]| -> Result<Var> {
            Ok(Var::constant(Tensor::stack(
                &t.iter().collect::<Vec<_>>(),
                0,
            )?))
        };
        let a = r.alpha.clamp(1e-4, 1.0)?;
        let straight = |x: &Var| x.broadcast_div(&a);
        let (h, w) = (r.alpha.shape()[2], r.alpha.shape()[3]);
        let mut view = vec![0f32; s.views.len() * 3 * h * w];
        for (vi, v) in s.views.iter().enumerate() {
            let cam = &v.camera;
            let o = cam.centre();
            for y in 0..h {
                for x in 0..w {
                    let d = (cam.unproject(x as f64 + 0.5, y as f64 + 0.5, 1.0) - o).normalize();
                    for c in 0..3 {
                        view[((vi * 3 + c) * h + y) * w + x] = -d[c] as f32;
                    }
                }
            }
        }
        let view_dir = Var::constant(
            Tensor::from_vec(view, &[s.views.len(), 3, h, w])?.to_device(&self.device)?,
        );
        let g = lgaa_shading::GBuffer {
            albedo: lgaa_shading::srgb_decode(&straight(&r.albedo)?)?,
            metallic: straight(&r.metallic)?.clamp(0.0, 1.0)?,
            roughness: straight(&r.roughness)?.clamp(0.0, 1.0)?,
            // Where nothing is rendered the normal is 0: a tiny pull towards the viewer keeps the
            // lookup direction defined there (alpha hides those pixels).
            normal: r.normal_world.add(&view_dir.scale(1e-6)?)?,
            view_dir,
            alpha: Some(r.alpha.clone()),
            occlusion: Some(stack(&occ)?),
            indirect: Some(stack(&ind)?),
        };
        let bg = s.background.map(|c| c as f64);
        lgaa_losses::deferred_shading_loss(
            &g,
            &light.env,
            &lgaa_shading::BrdfLut::global(),
            bg,
            &Var::constant(s.tensor(Buffer::Rgb)?.to_device(&self.device)?),
            None,
        )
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

    /// Training sample `index` of `epoch` from the prefetching loader: the first sample at or after
    /// position `index` of the epoch order that builds (a broken one is skipped with a warning and
    /// counted; too many stop the run), so the mapping depends only on the data and resuming
    /// reproduces it. Requests are sequential within an epoch; any other request restarts the
    /// loader at that position.
    fn train_sample(&mut self, epoch: u64, index: u64) -> Result<Sample> {
        let index = index as usize;
        let usable = |p: &Prefetch| {
            // `last` answers every index in `from..=pos`; the loader goes on from `pos + 1`.
            p.epoch == epoch && p.from <= index
        };
        if !self.prefetch.as_ref().is_some_and(usable) {
            let order = lgaa_data::dataset::epoch_order(self.train_ids, self.cfg.run.seed, epoch);
            let config = lgaa_data::LoaderConfig {
                workers: self.cfg.data.workers,
                max_skip_fraction: self.cfg.data.max_skip_fraction,
                skipped_before: self.skips_before(epoch, index as u64),
                ..Default::default()
            };
            self.prefetch = Some(Prefetch {
                epoch,
                loader: lgaa_data::Loader::with_order(
                    self.dataset.clone(),
                    epoch,
                    order,
                    index,
                    config,
                ),
                from: index,
                last: None,
            });
        }
        let p = self.prefetch.as_mut().expect("set above");
        loop {
            if let Some((pos, s)) = &p.last {
                if *pos >= index {
                    return Ok(s.clone());
                }
                p.from = pos + 1;
            }
            match p.loader.next_with_position() {
                Some(Ok(ps)) => p.last = Some(ps),
                Some(Err(e)) => return Err(e),
                // Re-training an earlier sample in place of the broken tail would bias the epoch
                // silently; within the skip budget this is still an error that says what to do.
                None => {
                    return Err(Error::arg(
                        "lgaa-train",
                        format!(
                            "every training sample from position {index} to the end of epoch {epoch} failed to build \
                             (see the warnings for the files): fix or filter them out (data.filter)"
                        ),
                    ))
                }
            }
        }
    }

    fn sample(&self, epoch: u64, index: u64, train: bool) -> Result<Sample> {
        let id = if train {
            lgaa_data::dataset::epoch_order(self.train_ids, self.cfg.run.seed, epoch)
                [index as usize]
        } else {
            self.train_ids + index as usize
        };
        self.dataset.sample(epoch, id)
    }

    /// The timestep and the noise seed of the sample in `slot` (its position in the epoch) at
    /// `step`: each sample of a batch, and of every accumulated batch, has its own.
    fn sample_noise(&self, step: u64, slot: u64) -> (usize, u64) {
        let key = rng::bits(step, slot);
        let (t0, t1) = (self.cfg.loss.t_min, self.cfg.loss.t_max);
        let t = t0 + (rng::uniform(self.cfg.run.seed ^ 0x7157, key) * (t1 - t0) as f64) as usize;
        (t, rng::bits(self.cfg.run.seed ^ 0x9015e, key))
    }

    /// The splats of a batch of samples (`slot0`: the first one's position in the epoch) and each
    /// sample's cameras.
    fn forward(
        &self,
        batch: &[Sample],
        step: u64,
        slot0: u64,
    ) -> Result<(Splats, Vec<Vec<Camera>>)> {
        let res = self.cfg.data.resolution;
        let b = batch.len();
        let dev = &self.device;
        let cat =
            |ts: Vec<Tensor>| -> Result<Tensor> { Tensor::cat(&ts.iter().collect::<Vec<_>>(), 0) };
        let images = cat(batch
            .iter()
            .map(|s| s.tensor(Buffer::Input)?.reshape(&[1, 4, 3, res, res]))
            .collect::<Result<_>>()?)?
        .to_device(dev)?;
        let cams: Vec<Vec<Camera>> = batch
            .iter()
            .map(|s| s.views.iter().map(|v| v.camera).collect())
            .collect();
        let pc: Vec<f32> = cams
            .iter()
            .flat_map(|c| c[..4].iter().flat_map(prior_camera))
            .collect();
        let cameras = Tensor::from_vec(pc, &[b, 4, 16])?.to_device(dev)?;
        let (timesteps, seeds): (Vec<usize>, Vec<u64>) = (0..b as u64)
            .map(|j| self.sample_noise(step, slot0 + j))
            .unzip();
        let mc = &self.model_cfg;
        let image = mc.geometry_kind == GeometryPrior::ImageDream;
        let context = cat(batch
            .iter()
            .map(|s| {
                // ImageDream is conditioned by the image: its text is the empty prompt.
                let caption = if image {
                    ""
                } else {
                    s.caption.as_deref().unwrap_or("")
                };
                match &self.captions {
                    None => Tensor::zeros(&[1, 77, mc.prior.context_dim], DType::F32, dev),
                    Some(c) => c.get(caption).cloned().ok_or_else(|| {
                        Error::arg(
                            "lgaa-train",
                            format!("{}: caption without an embedding", s.id),
                        )
                    }),
                }
            })
            .collect::<Result<_>>()?)?;
        let mut cond = Conditioning::text(&context);
        if image {
            let reference = images.narrow(1, 0, 1)?.reshape(&[b, 3, res, res])?;
            cond.image_features = Some(reference_features(
                self.image_encoder.as_ref(),
                mc,
                &reference,
            )?);
        }
        if mc.appearance_prior && mc.appearance_kind == AppearancePrior::IdArb {
            cond.domain_context = self.domain_context.clone();
            let poses = cat(cams
                .iter()
                .map(|c| idarb_poses(&c[..4]))
                .collect::<Result<_>>()?)?;
            cond.poses = Some(poses.to_device(dev)?);
        }
        Ok((
            self.model
                .forward_batch(&images, &cameras, &timesteps, &seeds, &cond)?,
            cams,
        ))
    }

    /// The loss of a batch of samples (`slot0`: the first one's position in the epoch; every
    /// term is a mean over the batch's views, so equal to the mean of the samples' own losses)
    /// and its logged parts.
    fn sample_loss(
        &self,
        batch: &[Sample],
        step: u64,
        epoch: u64,
        slot0: u64,
    ) -> Result<(Var, LossParts, Renders)> {
        let (sp, cams) = self.forward(batch, step, slot0)?;
        lgaa_tensor::memory::trace("after the model forward");
        let features = Var::cat(&[&sp.color, &sp.albedo, &sp.metallic, &sp.roughness], 2)?;
        let dev = &self.device;
        let b = batch.len();
        let backgrounds: Vec<f32> = batch.iter().flat_map(|s| s.background).collect();
        let bg = Var::constant(Tensor::from_vec(backgrounds.clone(), &[b, 3])?.to_device(dev)?);
        let out = render_splats_batch(
            &sp.positions,
            &sp.quaternions,
            &sp.scales,
            &sp.opacity,
            &features,
            &bg,
            &cams,
        )?;
        lgaa_tensor::memory::trace("after rendering");
        // The batch's views as one stack `[B·V, ch, H, W]`, object-major.
        let views = |v: &Var| -> Result<Var> {
            let s = v.shape();
            v.reshape(&[s[0] * s[1], s[2], s[3], s[4]])
        };
        let out = lgaa_render::RenderOutputs {
            features: views(&out.features)?,
            alpha: views(&out.alpha)?,
            depth: views(&out.depth)?,
            median_depth: views(&out.median_depth)?,
            normal_cam: views(&out.normal_cam)?,
            normal_world: views(&out.normal_world)?,
            distortion: views(&out.distortion)?,
        };
        let all_cams: Vec<Camera> = cams.concat();
        let f = &out.features;
        let rgb = f.narrow(1, 0, 3)?;
        let inv_alpha = out.alpha.scale(-1.0)?.add_scalar(1.0)?;
        let per_view: Vec<f32> = batch
            .iter()
            .flat_map(|s| std::iter::repeat_n(s.background, s.views.len()).flatten())
            .collect();
        let bg4 =
            Var::constant(Tensor::from_vec(per_view, &[all_cams.len(), 3, 1, 1])?.to_device(dev)?);
        let albedo = f
            .narrow(1, 3, 3)?
            .add(&inv_alpha.broadcast_mul(&bg4)?.contiguous()?)?;
        let (metal, rough) = (f.narrow(1, 6, 1)?, f.narrow(1, 7, 1)?);
        let gt = |buf| -> Result<Var> {
            let ts = batch
                .iter()
                .map(|s| s.tensor(buf))
                .collect::<Result<Vec<_>>>()?;
            Ok(Var::constant(
                Tensor::cat(&ts.iter().collect::<Vec<_>>(), 0)?.to_device(dev)?,
            ))
        };
        let (gt_rgb, gt_alb, gt_a) = (gt(Buffer::Rgb)?, gt(Buffer::Albedo)?, gt(Buffer::Alpha)?);
        let l = &self.cfg.loss;
        // The parts are read back together, once (one transfer on a device).
        let mut part_values: Vec<(String, Tensor)> = vec![];
        let mut total: Option<Var> = None;
        let mut add = |name: &str, w: f64, v: Var| -> Result<()> {
            if w == 0.0 {
                return Ok(());
            }
            part_values.push((name.to_string(), v.value().reshape(&[1])?));
            let term = v.scale(w)?;
            total = Some(match total.take() {
                Some(t) => t.add(&term)?,
                None => term,
            });
            Ok(())
        };
        for (name, pred, target) in [("rgb", &rgb, &gt_rgb), ("albedo", &albedo, &gt_alb)] {
            let pred = pred.contiguous()?;
            add(&format!("{name}_mse"), l.mse, mse(&pred, target, None)?)?;
            add(
                &format!("{name}_ssim"),
                l.ssim,
                ssim_loss(&pred, target, self.ssim)?,
            )?;
            if let Some(net) = &self.lpips {
                add(
                    &format!("{name}_lpips"),
                    l.lpips,
                    net.loss01(&pred, target)?,
                )?;
            }
        }
        // BCE needs probabilities in [0, 1]; rendered alpha is ≤ 1 − 1e-4 by the transmittance stop.
        add(
            "alpha_bce",
            l.bce_alpha,
            bce(&out.alpha.clamp(1e-6, 1.0 - 1e-6)?, &gt_a, None)?,
        )?;
        add(
            "metallic_mse",
            l.mse_mr,
            mse(&metal.contiguous()?, &gt(Buffer::Metallic)?, None)?,
        )?;
        add(
            "roughness_mse",
            l.mse_mr,
            mse(&rough.contiguous()?, &gt(Buffer::Roughness)?, None)?,
        )?;
        let dist_w = if epoch < l.distortion_epochs {
            l.distortion
        } else {
            l.distortion_after
        };
        add(
            "distortion",
            dist_w,
            lgaa_render::regularisers::distortion_loss(&out.distortion)?,
        )?;
        add(
            "normal_consistency",
            l.normal_consistency,
            lgaa_render::regularisers::normal_consistency(
                &out.normal_cam,
                &out.depth,
                &out.alpha,
                &all_cams,
            )?,
        )?;
        if self.cfg.run.stage == 2 {
            // Each sample under its own lighting; the mean over the batch.
            let mut shading: Option<Var> = None;
            let mut v0 = 0;
            for s in batch {
                let nv = s.views.len();
                let part = |x: &Var| x.narrow(0, v0, nv);
                let rendered = RenderedGBuffers {
                    albedo: part(&f.narrow(1, 3, 3)?)?.contiguous()?,
                    metallic: part(&metal)?.contiguous()?,
                    roughness: part(&rough)?.contiguous()?,
                    normal_world: part(&out.normal_world)?.contiguous()?,
                    alpha: part(&out.alpha)?.contiguous()?,
                };
                let term = self.shading_loss(s, &rendered)?.scale(1.0 / b as f64)?;
                shading = Some(match shading.take() {
                    Some(t) => t.add(&term)?,
                    None => term,
                });
                v0 += nv;
            }
            if let Some(v) = shading {
                add("shading", l.shading, v)?;
            }
        }
        let total = total.ok_or_else(|| Error::arg("config", "every loss weight is zero"))?;
        Ok((
            total,
            part_values,
            Renders {
                rgb: rgb.value().clone(),
                albedo: albedo.value().clone(),
                alpha: out.alpha.value().clone(),
            },
        ))
    }
}

/// Rendered images kept for validation grids.
pub struct Renders {
    pub rgb: Tensor,
    pub albedo: Tensor,
    pub alpha: Tensor,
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
        // Validation reads its renders at once, outside the training loop's retry.
        lgaa_render::gpu::set_capacity_mode(false);
        let nval = self.dataset.len() - self.train_ids;
        let mut acc: BTreeMap<String, f64> = BTreeMap::new();
        for i in 0..nval {
            let s = self.sample(0, i as u64, false)?;
            let (_, _, r) = lgaa_autodiff::no_grad(|| {
                self.sample_loss(std::slice::from_ref(&s), step, 0, i as u64)
            })?;
            let cpu = |t: &Tensor| t.to_device(&Device::Cpu);
            let r = Renders {
                rgb: cpu(&r.rgb)?,
                albedo: cpu(&r.albedo)?,
                alpha: cpu(&r.alpha)?,
            };
            let (gt_rgb, gt_alb, gt_a) = (
                s.tensor(Buffer::Rgb)?,
                s.tensor(Buffer::Albedo)?,
                s.tensor(Buffer::Alpha)?,
            );
            let psnr = |a: &Tensor, b: &Tensor| -> Result<f64> {
                lgaa_losses::psnr(a, b, 1.0)?.mean_all()?.to_scalar_f64()
            };
            *acc.entry("psnr_rgb".into()).or_default() += psnr(&r.rgb, &gt_rgb)? / nval as f64;
            *acc.entry("psnr_albedo".into()).or_default() +=
                psnr(&r.albedo, &gt_alb)? / nval as f64;
            let (pa, ga) = (r.alpha.to_vec::<f32>()?, gt_a.to_vec::<f32>()?);
            let inter = pa
                .iter()
                .zip(&ga)
                .filter(|(p, g)| **p > 0.5 && **g > 0.5)
                .count() as f64;
            let union = pa
                .iter()
                .zip(&ga)
                .filter(|(p, g)| **p > 0.5 || **g > 0.5)
                .count()
                .max(1) as f64;
            *acc.entry("alpha_iou".into()).or_default() += inter / union / nval as f64;
            write_grid(
                &dir.join(format!("{}.png", s.id.replace('/', "_"))),
                &[&gt_rgb, &r.rgb, &gt_alb, &r.albedo],
            )?;
        }
        Ok(acc)
    }
}

/// Writes rows of `[V, 3, H, W]` images in [0, 1] as one PNG.
pub fn write_grid(path: &Path, rows: &[&Tensor]) -> Result<()> {
    let s = rows[0].shape();
    let (v, h, w) = (s[0], s[2], s[3]);
    let mut img = image::RgbImage::new((v * w) as u32, (rows.len() * h) as u32);
    for (ri, t) in rows.iter().enumerate() {
        let d = t.to_vec::<f32>()?;
        for vi in 0..v {
            for y in 0..h {
                for x in 0..w {
                    let px = |c: usize| {
                        (d[((vi * 3 + c) * h + y) * w + x].clamp(0.0, 1.0) * 255.0).round() as u8
                    };
                    img.put_pixel(
                        (vi * w + x) as u32,
                        (ri * h + y) as u32,
                        image::Rgb([px(0), px(1), px(2)]),
                    );
                }
            }
        }
    }
    img.save(path)
        .map_err(|e| Error::file(path.display(), e.to_string()))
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

/// The dataset a config trains on: `data.root` (written as a synthetic dataset first when it is
/// empty and `data.synth_objects > 0`), with the index, keep-list (stage 2: the prep-shading
/// selection), captions, resolution, background and augmentation of the config.
pub fn open_dataset(cfg: &TrainConfig) -> Result<Dataset> {
    open_dataset_with_stop(cfg, None)
}

/// [`open_dataset`], where a synthetic set being written stops (and leaves nothing behind) when
/// `stop` is set (Ctrl-C).
pub fn open_dataset_with_stop(
    cfg: &TrainConfig,
    stop: Option<Arc<std::sync::atomic::AtomicBool>>,
) -> Result<Dataset> {
    use lgaa_data::{Background, DatasetConfig, ViewConfig};
    use std::path::PathBuf;
    let root = PathBuf::from(&cfg.data.root);
    let has_data = std::fs::read_dir(&root)
        .map(|mut d| d.next().is_some())
        .unwrap_or(false);
    if !has_data {
        if cfg.data.synth_objects == 0 {
            return Err(Error::file(
                root.display(),
                "no dataset here (set data.synth_objects > 0 to create a synthetic one)",
            ));
        }
        eprintln!(
            "lgaa-train: writing a synthetic dataset of {} objects at {}² into {}",
            cfg.data.synth_objects,
            cfg.data.synth_resolution,
            root.display()
        );
        let mut sc = lgaa_data::synth::SynthConfig::new(
            cfg.data.synth_objects,
            cfg.data.synth_resolution,
            cfg.run.seed,
        );
        sc.stop = stop;
        let mut bar = crate::Progress::new("synth", cfg.data.synth_objects as u64);
        lgaa_data::synth::write_dataset_with(&root, &sc, &mut |_, _| bar.inc(1, ""))?;
        bar.finish("");
    }
    let mut dc = DatasetConfig::new(&root);
    dc.index =
        opt(&cfg.data.index).or_else(|| Some(root.join("index.json")).filter(|p| p.exists()));
    dc.filter = opt(&cfg.data.filter);
    if cfg.run.stage == 2 {
        // Stage 2 trains on the instances whose lighting was recovered well enough.
        let selected =
            opt(&cfg.data.shading_selected).unwrap_or_else(|| root.join("shading_selected.txt"));
        if dc.filter.is_some() {
            return Err(Error::arg(
                "config",
                "run.stage = 2 uses data.shading_selected as its keep-list; leave data.filter empty",
            ));
        }
        if !selected.is_file() {
            return Err(Error::file(
                selected.display(),
                "stage 2 needs the instance list of `lgaa prep-shading --data DIR` (set data.shading_selected)",
            ));
        }
        dc.filter = Some(selected);
    }
    dc.captions = opt(&cfg.data.captions);
    dc.view = ViewConfig {
        resolution: cfg.data.resolution,
        mr_srgb: cfg.data.mr_srgb,
    };
    dc.background = match cfg.data.background.as_str() {
        "random" => Background::Random,
        "white" => Background::Fixed([1.0; 3]),
        other => {
            return Err(Error::arg(
                "config",
                format!("data.background = `{other}`: expected `random` or `white`"),
            ))
        }
    };
    dc.grid_distortion = (cfg.data.grid_distortion > 0.0).then_some(cfg.data.grid_distortion);
    dc.seed = cfg.run.seed;
    Dataset::open(dc)
}

/// IDArb's domain contexts `[3, L, D]` from the text contexts of its prompts.
pub fn domain_contexts(contexts: &HashMap<String, Tensor>) -> Result<Tensor> {
    let rows: Vec<&Tensor> = IDARB_DOMAIN_PROMPTS
        .iter()
        .map(|p| {
            contexts.get(*p).ok_or_else(|| {
                Error::arg(
                    "lgaa-train",
                    format!("no embedding of the IDArb prompt `{p}`"),
                )
            })
        })
        .collect::<Result<_>>()?;
    Tensor::cat(&rows, 0)
}

/// The text context of every caption of `dataset` (and of the empty prompt and IDArb's domain
/// prompts), through the CLIP text
/// tower stored with the priors; computed once and kept in the embedding cache next to the index
/// (keyed by the tower's identity: the prior checkpoint's path and size, or the random seed).
fn caption_embeddings(
    cfg: &TrainConfig,
    model_cfg: &LgaaConfig,
    store: &ParamStore,
    dataset: &Dataset,
    log: &mut dyn FnMut(String),
) -> Result<HashMap<String, Tensor>> {
    let tcfg = lgaa_clip::text_config(&cfg.model.config, model_cfg.prior.context_dim)?;
    let weights = lgaa_weights::default_weights_dir();
    let encoder = lgaa_clip::ClipTextEncoder::build(&store.root().frozen(), &tcfg, &weights)?;
    // The tower's weights as held: f32 keeps the identity of caches written before prior_dtype.
    let held = match store.frozen_dtype()? {
        DType::F32 => String::new(),
        d => format!(":{d}"),
    };
    let identity = match cfg.model.prior_file() {
        None => format!("random-seed{}-{:?}{held}", cfg.run.seed, tcfg),
        // The weights' content, not their path: a file replaced in place gets new embeddings,
        // the same file moved keeps its cache.
        Some(p) => format!("{}:{:?}{held}", lgaa_clip::cache::file_digest(p)?, tcfg),
    };
    let index = dataset
        .config
        .index
        .clone()
        .unwrap_or_else(|| dataset.config.root.join("index.json"));
    let mut cache = lgaa_clip::EmbeddingCache::open(
        lgaa_clip::EmbeddingCache::path_next_to(&index),
        &identity,
    )?;
    let mut texts: Vec<String> = dataset
        .ids()
        .iter()
        .filter_map(|id| dataset.caption(id).map(str::to_string))
        .collect();
    texts.push(String::new());
    texts.extend(IDARB_DOMAIN_PROMPTS.iter().map(|p| p.to_string()));
    texts.sort();
    texts.dedup();
    let before = cache.len();
    const BATCH: usize = 32;
    let mut out = HashMap::new();
    let mut bar = crate::Progress::new("captions", texts.len() as u64);
    for chunk in texts.chunks(BATCH) {
        let refs: Vec<&str> = chunk.iter().map(String::as_str).collect();
        let embs = cache.get_or_compute(&refs, |missing| encoder.encode_batch(missing))?;
        for (t, e) in chunk.iter().zip(embs) {
            let s = e.shape().to_vec();
            out.insert(t.clone(), e.reshape(&[1, s[0], s[1]])?);
        }
        bar.inc(chunk.len() as u64, "");
    }
    bar.finish("");
    cache.save()?;
    log(format!(
        "caption embeddings: {} texts, {} computed, {} from {}",
        texts.len(),
        cache.len().saturating_sub(before),
        texts.len() - cache.len().saturating_sub(before),
        cache.path().display()
    ));
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use lgaa_models::{Selection, UNet};

    fn tiny(sets: &[&str]) -> TrainConfig {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/tiny.toml");
        let text = std::fs::read_to_string(path).unwrap();
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        crate::config::from_toml::<TrainConfig>(&text, path, &sets)
            .unwrap()
            .0
    }

    fn set(key: &str, path: &Path) -> String {
        format!("{key}=\"{}\"", path.display())
    }

    /// A step on a batch of two is the mean of the two samples' own steps (each with its
    /// timestep and noise): the loss, every logged part and every gradient. Run for the tiny
    /// MVDream pair and for ImageDream + IDArb (the per-object reference images and CaPE poses).
    #[test]
    fn a_batch_of_two_is_the_mean_of_its_samples() {
        use crate::run::Task;
        let root = std::env::temp_dir().join(format!("lgaa-batch-{}", std::process::id()));
        let data = set("data.root", &root);
        for pair in [
            &[][..],
            &[
                "model.geometry_prior=\"imagedream\"",
                "model.appearance_kind=\"idarb\"",
                "model.image_encoder=\"none\"",
            ][..],
        ] {
            let mut sets = vec![data.as_str(), "data.synth_objects=4", "data.workers=1"];
            sets.extend_from_slice(pair);
            let task = |batch: &str| {
                let mut s = sets.clone();
                s.push(batch);
                let cfg = tiny(&s);
                LgaaTask::new(cfg.clone(), open_dataset(&cfg).unwrap(), &mut |_| {}).unwrap()
            };
            let (mut one, mut two) = (task("data.batch_size=1"), task("data.batch_size=2"));
            assert_eq!(
                (one.epoch_len(), two.epoch_len()),
                (3, 1),
                "3 training objects"
            );
            let run = |t: &mut LgaaTask, index: u64| {
                let (l, parts) = t.loss(0, index, 5).unwrap();
                let g = l.backward().unwrap();
                let grads: Vec<Tensor> = t
                    .params()
                    .iter()
                    .map(|(n, v)| {
                        g.get(v)
                            .unwrap_or_else(|| panic!("no gradient for {n}"))
                            .clone()
                    })
                    .collect();
                let mut values = vec![l.value().to_scalar_f64().unwrap()];
                values.extend(parts.iter().map(|(_, p)| p.to_scalar_f64().unwrap()));
                (values, grads)
            };
            let ((a, ga), (b, gb)) = (run(&mut one, 0), run(&mut one, 1));
            let (m, gm) = run(&mut two, 0);
            for (i, v) in m.iter().enumerate() {
                let want = (a[i] + b[i]) / 2.0;
                assert!(
                    (v - want).abs() <= 1e-5 * want.abs().max(1e-3),
                    "{pair:?} value {i}: batch {v} vs mean of the samples {want} ({} and {})",
                    a[i],
                    b[i]
                );
            }
            assert_ne!(a[0], b[0], "the two samples give the same loss");
            for (((n, _), g), (g0, g1)) in one.params().iter().zip(&gm).zip(ga.iter().zip(&gb)) {
                let want = g0.add(g1).unwrap().affine(0.5, 0.0).unwrap();
                let (x, y) = (g.to_vec_f64().unwrap(), want.to_vec_f64().unwrap());
                let num: f64 = x
                    .iter()
                    .zip(&y)
                    .map(|(p, q)| (p - q).powi(2))
                    .sum::<f64>()
                    .sqrt();
                let den: f64 = y.iter().map(|q| q * q).sum::<f64>().sqrt();
                // f32 sums in another order (measured: at most 1.7e-4, on biases whose
                // gradients are sums of near-cancelling pixels).
                assert!(
                    num <= 1e-3 * den + 1e-12,
                    "{pair:?} {n}: relative gradient error {}",
                    num / den
                );
            }
        }
        // Batches need as many training objects.
        for bad in ["data.batch_size=0", "data.batch_size=4"] {
            let cfg = tiny(&[data.as_str(), "data.synth_objects=4", bad]);
            let err = LgaaTask::new(cfg.clone(), open_dataset(&cfg).unwrap(), &mut |_| {})
                .err()
                .expect("accepted")
                .to_string();
            assert!(
                err.contains("data.batch_size") && err.contains("expected 1 to 3"),
                "{err}"
            );
        }
        std::fs::remove_dir_all(&root).ok();
    }

    /// `model.appearance_checkpoint` (IDArb's UNet in diffusers naming) loads over the prior
    /// checkpoint into the appearance prior, with the frozen weights held in `model.prior_dtype`;
    /// what does not fit is one error naming the file and the key.
    #[test]
    fn appearance_checkpoint_loads_over_the_priors_in_diffusers_naming() {
        let dir = std::env::temp_dir().join(format!("lgaa-appearance-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let base = tiny(&["model.text_encoder=\"none\""]);
        let mcfg = model_config(&base).unwrap();
        // The priors (seed 3) and, separately, an appearance UNet (seed 4) renamed to diffusers.
        let priors = ParamStore::random(3);
        LgaaModel::new(&mcfg, &priors).unwrap();
        let prior_file = dir.join("priors.safetensors");
        priors.save(&prior_file, Selection::Frozen).unwrap();
        let app = ParamStore::random(4);
        UNet::new(&mcfg.appearance, &app.root().frozen()).unwrap();
        let r = mcfg.appearance.num_res_blocks;
        let diffusers: Vec<(String, Tensor)> = app
            .params()
            .unwrap()
            .iter()
            .map(|p| {
                let name = lgaa_models::names::ldm_to_diffusers(&p.name, r)
                    .unwrap_or_else(|_| p.name.clone());
                (name, app.get(&p.name).unwrap().value().clone())
            })
            .collect();
        assert!(diffusers.iter().any(|(n, _)| n.starts_with("down_blocks.")));
        let save = |path: &Path, skip: Option<&str>, extra: bool| {
            let mut v: Vec<(&str, &Tensor)> = diffusers
                .iter()
                .filter(|(n, _)| Some(n.as_str()) != skip)
                .map(|(n, t)| (n.as_str(), t))
                .collect();
            let z = Tensor::zeros(&[2], DType::F32, &Device::Cpu).unwrap();
            if extra {
                v.push(("down_blocks.9.extra.weight", &z));
            }
            lgaa_tensor::safetensors::save(path, &v, &BTreeMap::new()).unwrap();
        };
        let app_file = dir.join("idarb-unet.safetensors");
        save(&app_file, None, false);

        let cfg = tiny(&[
            "model.text_encoder=\"none\"",
            "model.prior_dtype=\"bf16\"",
            &set("model.prior_checkpoint", &prior_file),
            &set("model.appearance_checkpoint", &app_file),
        ]);
        let store = prior_store(&cfg, &mut |_| {}).unwrap();
        LgaaModel::new(&mcfg, &store).unwrap();
        check_prior_store(&cfg, &store).unwrap();
        let bf16 = |t: &Tensor| t.to_dtype(DType::BF16).unwrap().to_vec::<f32>().unwrap();
        let (mut from_app, mut from_priors) = (0, 0);
        for p in store.params().unwrap().iter().filter(|p| !p.trainable) {
            let got = store.get(&p.name).unwrap().value().clone();
            let (want, n) = match p.name.strip_prefix(&format!("{APPEARANCE_PRIOR_PREFIX}.")) {
                Some(rest) => (app.get(rest).unwrap().value().clone(), &mut from_app),
                None => (
                    priors.get(&p.name).unwrap().value().clone(),
                    &mut from_priors,
                ),
            };
            *n += 1;
            if got.dtype() == DType::BF16 {
                assert_eq!(got.to_vec::<f32>().unwrap(), bf16(&want), "{}", p.name);
            } else {
                assert_eq!(got.dtype(), DType::F32, "{}", p.name);
                assert_eq!(
                    got.to_vec::<f32>().unwrap(),
                    want.to_vec::<f32>().unwrap(),
                    "{}",
                    p.name
                );
            }
        }
        assert_eq!(from_app, app.params().unwrap().len());
        assert!(from_priors > 0);

        // A key missing from, or one too many in, the appearance file: named with the file.
        let fails = |path: &Path, needle: &str| {
            let cfg = tiny(&[
                "model.text_encoder=\"none\"",
                &set("model.prior_checkpoint", &prior_file),
                &set("model.appearance_checkpoint", path),
            ]);
            let store = prior_store(&cfg, &mut |_| {}).unwrap();
            LgaaModel::new(&mcfg, &store).unwrap();
            let e = check_prior_store(&cfg, &store).unwrap_err().to_string();
            assert!(e.contains(needle) && e.contains("idarb"), "{e}");
        };
        let dropped = "conv_in.weight";
        assert!(diffusers.iter().any(|(n, _)| n == dropped));
        let cut = dir.join("idarb-cut.safetensors");
        save(&cut, Some(dropped), false);
        fails(&cut, "missing keys");
        let extra = dir.join("idarb-extra.safetensors");
        save(&extra, None, true);
        fails(&extra, "down_blocks.9.extra.weight");

        let err = |cfg: TrainConfig| match prior_store(&cfg, &mut |_| {}) {
            Ok(_) => panic!("accepted"),
            Err(e) => e.to_string(),
        };
        let e = err(tiny(&[&set("model.appearance_checkpoint", &app_file)]));
        assert!(e.contains("needs model.prior_checkpoint"), "{e}");
        let e = err(tiny(&["model.prior_dtype=\"f8\""]));
        assert!(e.contains("model.prior_dtype = `f8`"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
