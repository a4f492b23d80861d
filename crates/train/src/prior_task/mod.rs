//! Prior training (`lgaa-train` with a `[prior]` section; docs/priors.md): the frozen networks
//! LGAA lifts — the autoencoder and the multi-view diffusion prior — trained by the same loop as
//! LGAA itself, so a run that cannot download pretrained weights still lifts the features of a
//! prior that has learned something.
//!
//! The prior set is one ldm-named parameter store holding every network LGAA reads (VAE, geometry
//! UNet, appearance UNet, CLIP text tower): the trained one is trainable, the rest frozen, and
//! networks the starting file lacks are initialised from `run.seed`. At the end the whole set is
//! written as `prior.safetensors` (with `prior.json`: the config and what the run did), which is a
//! `model.prior_checkpoint` for LGAA training and for the next prior run.
//!
//! - `vae`: every object's 4 input views and their albedo, in [−1, 1], through the encoder; a
//!   latent drawn from the posterior (noise from `(seed, step, slot)`), decoded; the loss of
//!   [`lgaa_models::objective::vae_loss`].
//! - `mvdream`: the clean latents `0.18215·μ` of the 4 input views (the frozen encoder's posterior
//!   mode), one timestep per object, noise per object, [`noised_and_target`], the UNet with the
//!   views' cameras (the priors' camera encoding) and multi-view attention over the 4 views, the
//!   caption's CLIP context — replaced by the empty prompt's with probability
//!   `prior.cfg_dropout`, drawn per object from `(seed, step, slot)` — and the MSE to the target.

mod export;
mod validation;

pub use export::{check_prior_set, export_prior_set, prior_set_layout, ExportReport};

use crate::config_prior::{PriorConfig, PriorKind};
use crate::lgaa_task::{text_contexts, TowerIdentity};
use crate::run::{LossParts, Task};
use lgaa_autodiff::{no_grad, Var};
use lgaa_data::{Buffer, Dataset, Sample};
use lgaa_models::lgaa::{
    repeat_rows, Scale, APPEARANCE_PRIOR_PREFIX, GEOMETRY_PRIOR_PREFIX, VAE_PREFIX,
};
use lgaa_models::objective::{diffusion_loss, noised_and_target, vae_loss, Posterior};
use lgaa_models::{
    AppearancePrior, GeometryPrior, LgaaConfig, NoiseSchedule, ParamStore, Prediction, UNet,
    VaeDecoder, VaeEncoder, VarBuilder,
};
use lgaa_pipeline::cameras::prior_camera;
use lgaa_tensor::{rng, DType, Device, Error, Result, Tensor};
use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

/// The networks of the prior set, as built from the store.
#[derive(Clone)]
pub struct PriorNets {
    pub encoder: VaeEncoder,
    pub decoder: VaeDecoder,
    pub unet: UNet,
    /// The IDArb-shaped appearance prior.
    pub appearance: UNet,
    /// The CLIP text tower (trainable with `prior.train_text_tower`).
    pub text: lgaa_clip::TextTransformer,
}

pub struct PriorTask {
    pub cfg: PriorConfig,
    pub kind: PriorKind,
    prediction: Prediction,
    /// The sizes of every network (LGAA's config at the run's resolution).
    pub sizes: LgaaConfig,
    store: ParamStore,
    nets: PriorNets,
    dataset: Arc<Dataset>,
    train_ids: usize,
    /// Caption → `[1, 77, D]` (`text_encoder = clip`, frozen tower).
    contexts: Option<HashMap<String, Tensor>>,
    /// The tokenizer of a text tower trained with the prior (`prior.train_text_tower`).
    tokenizer: Option<lgaa_clip::ClipTokenizer>,
    schedule: NoiseSchedule,
    /// The clean latents of an object's input views (by object and view indices: each epoch
    /// picks an object's input azimuths anew), when the views do not change otherwise (white
    /// background, no augmentation).
    latents: HashMap<String, Tensor>,
}

fn at(vb: &VarBuilder, dotted: &str) -> VarBuilder {
    dotted.split('.').fold(vb.clone(), |v, p| v.pp(p))
}

/// Declares every network of the prior set in `store` (the trained `kind` trainable — with
/// `train_text`, the text tower too — the others frozen; whatever the store lacks initialised
/// from its seed) and returns them.
pub fn build_prior_set(
    store: &ParamStore,
    sizes: &LgaaConfig,
    kind: PriorKind,
    train_text: bool,
    model_config: &str,
) -> Result<PriorNets> {
    let root = store.root();
    let vb = |prefix: &str| {
        let v = at(&root, prefix).init_missing();
        if prefix == kind.prefix() || (train_text && prefix == lgaa_clip::LDM_PREFIX) {
            v.trainable()
        } else {
            v.frozen()
        }
    };
    let encoder = VaeEncoder::new(&sizes.vae, &vb(VAE_PREFIX))?;
    let decoder = VaeDecoder::new(&sizes.vae, &vb(VAE_PREFIX))?;
    let unet = UNet::new(&sizes.prior, &vb(GEOMETRY_PRIOR_PREFIX))?;
    let appearance = UNet::new(&sizes.appearance, &vb(APPEARANCE_PRIOR_PREFIX))?;
    let tcfg = lgaa_clip::text_config(model_config, sizes.prior.context_dim)?;
    let text = lgaa_clip::TextTransformer::new(&tcfg, &vb(lgaa_clip::LDM_PREFIX))?;
    Ok(PriorNets {
        encoder,
        decoder,
        unet,
        appearance,
        text,
    })
}

/// The sizes of the prior set of `model.config` at `resolution`: MVDream geometry prior, IDArb
/// appearance prior, the VAE.
pub fn prior_sizes(model_config: &str, resolution: usize) -> Result<LgaaConfig> {
    let scale = Scale::parse(model_config)?;
    let mut c = LgaaConfig::new(scale, GeometryPrior::MvDream, AppearancePrior::IdArb);
    c.image_size = resolution;
    Ok(c)
}

impl PriorTask {
    pub fn new(
        cfg: PriorConfig,
        dataset: Dataset,
        log: &mut dyn FnMut(String),
    ) -> Result<PriorTask> {
        let kind = cfg.kind()?;
        let prediction = cfg.prediction()?;
        let sizes = prior_sizes(&cfg.model.config, cfg.data.resolution)?;
        let seed = cfg.run.seed;
        let store = match cfg.prior_file() {
            None => {
                log(format!("prior set: random from seed {seed}"));
                ParamStore::random(seed)
            }
            Some(p) => {
                let mut t = lgaa_models::params::load_tensors(p)?;
                let own = format!("{}.", kind.prefix());
                if cfg.fine_tune()? && !t.keys().any(|k| k.starts_with(&own)) {
                    return Err(Error::file(
                        p.display(),
                        format!(
                            "prior.init = checkpoint fine-tunes {}, but this file has no `{own}*` tensors (prior.init = fresh starts it from scratch)",
                            kind.name()
                        ),
                    ));
                }
                if !cfg.fine_tune()? {
                    let before = t.len();
                    t.retain(|k, _| !k.starts_with(&own));
                    if before != t.len() {
                        log(format!(
                            "prior.init = fresh: {} tensors of {} in {} ignored",
                            before - t.len(),
                            kind.prefix(),
                            p.display()
                        ));
                    }
                }
                log(format!(
                    "prior set: {} (missing networks from seed {seed})",
                    p.display()
                ));
                ParamStore::from_tensors(t, p.display().to_string()).with_init_seed(seed)?
            }
        };
        let train_text = cfg.prior.train_text_tower;
        let nets = build_prior_set(&store, &sizes, kind, train_text, &cfg.model.config)?;
        let train_ids = crate::lgaa_task::train_split(dataset.len(), &cfg.data)?;
        let tokenizer = if train_text {
            let vocab =
                lgaa_clip::vocab::vocab_or_fetch(&lgaa_weights::default_weights_dir(), &mut |m| {
                    log(m.to_string())
                })?;
            log("text tower: trained with the prior (prior.train_text_tower)".into());
            Some(lgaa_clip::ClipTokenizer::from_file(&vocab)?)
        } else {
            None
        };
        let contexts = if cfg.text_on()? && !train_text {
            Some(text_contexts(
                &TowerIdentity {
                    model_config: &cfg.model.config,
                    prior_file: cfg.prior_file(),
                    seed,
                },
                sizes.prior.context_dim,
                &store,
                &dataset,
                &cfg.prior.val_prompts,
                log,
            )?)
        } else {
            None
        };
        store.finish(&lgaa_models::Unused::Allow)?;
        Ok(PriorTask {
            train_ids,
            cfg,
            kind,
            prediction,
            sizes,
            store,
            nets,
            dataset: Arc::new(dataset),
            contexts,
            tokenizer,
            schedule: NoiseSchedule::default(),
            latents: HashMap::new(),
        })
    }

    pub fn num_train_objects(&self) -> usize {
        self.train_ids
    }

    pub fn num_trainable(&self) -> usize {
        self.params().iter().map(|(_, v)| v.value().numel()).sum()
    }

    pub fn store(&self) -> &ParamStore {
        &self.store
    }

    pub fn nets(&self) -> &PriorNets {
        &self.nets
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

    /// The images the autoencoder learns of a sample: its 4 input views' RGB, then their albedo,
    /// `[8, 3, H, W]` in [0, 1].
    fn vae_images(s: &Sample) -> Result<Tensor> {
        let rgb = s.tensor(Buffer::Input)?;
        let albedo = s.tensor(Buffer::Albedo)?.narrow(0, 0, rgb.shape()[0])?;
        Tensor::cat(&[&rgb, &albedo], 0)
    }

    /// The appearance prior's targets of a sample's 4 input views, `[4·3, 3, H, W]` in [0, 1],
    /// ordered (view, domain): albedo (as stored, composited), the camera-space normal
    /// (`(n + 1)/2` in IDArb's axes: OpenCV's negated, x left, y up, z towards the camera) and
    /// metallic-roughness (`[m, r, 0]`), the last two composited on the sample's background by the
    /// alpha as the albedo is.
    pub fn appearance_images(s: &Sample) -> Result<Tensor> {
        let v = lgaa_data::dataset::INPUT_VIEWS;
        let bg = s.background;
        let mut out: Vec<f32> = Vec::new();
        let mut hw = (0, 0);
        for view in &s.views[..v] {
            let (w, h) = (view.alpha.width, view.alpha.height);
            hw = (h, w);
            let r = view.camera.world_to_camera();
            let plane = |f: &dyn Fn(usize) -> [f32; 3], out: &mut Vec<f32>| {
                for c in 0..3 {
                    out.extend((0..w * h).map(|p| f(p)[c]));
                }
            };
            plane(
                &|p| {
                    let a = &view.albedo.data[3 * p..3 * p + 3];
                    [a[0], a[1], a[2]]
                },
                &mut out,
            );
            plane(
                &|p| {
                    let a = view.alpha.data[p] as f64;
                    let n = &view.normal.data[3 * p..3 * p + 3];
                    let nc = r.transform_vector3(glam::DVec3::new(
                        n[0] as f64,
                        n[1] as f64,
                        n[2] as f64,
                    ));
                    let lub = [-nc.x, -nc.y, -nc.z];
                    [0, 1, 2].map(|c| ((lub[c] + a) / 2.0 + (1.0 - a) * bg[c] as f64) as f32)
                },
                &mut out,
            );
            plane(
                &|p| {
                    let a = view.alpha.data[p];
                    let (m, ro) = (view.metallic.data[p], view.roughness.data[p]);
                    [
                        m + (1.0 - a) * bg[0],
                        ro + (1.0 - a) * bg[1],
                        (1.0 - a) * bg[2],
                    ]
                },
                &mut out,
            );
        }
        Tensor::from_vec(out, &[v * 3, 3, hw.0, hw.1])
    }

    /// The latents `[4·3, z, h, w]` of [`PriorTask::appearance_images`] (posterior mode).
    pub(super) fn appearance_latents(&mut self, s: &Sample) -> Result<Tensor> {
        self.cached_latents("appearance", s, Self::appearance_images)
    }

    /// IDArb's domain contexts `[3, L, D]` (zeros with `text_encoder = none`).
    pub(super) fn domain_context(&self) -> Result<Tensor> {
        let rows: Vec<Tensor> = lgaa_models::lgaa::IDARB_DOMAIN_PROMPTS
            .iter()
            .map(|p| self.context(p))
            .collect::<Result<_>>()?;
        Tensor::cat(&rows.iter().collect::<Vec<_>>(), 0)
    }

    /// The appearance loss of a batch with the given timesteps, noise seeds and condition drops.
    pub fn appearance_batch_loss(
        &mut self,
        batch: &[Sample],
        draws: &[(usize, u64, bool)],
    ) -> Result<Var> {
        let mut x0 = Vec::new();
        let mut eps = Vec::new();
        let mut cond = Vec::new();
        let mut poses = Vec::new();
        let v = lgaa_data::dataset::INPUT_VIEWS;
        for (s, &(_, noise, _)) in batch.iter().zip(draws) {
            let z = self.appearance_latents(s)?;
            eps.push(Tensor::randn(
                noise,
                0.0,
                1.0,
                z.shape(),
                z.dtype(),
                z.device(),
            )?);
            x0.push(z);
            cond.push(self.clean_latents(s)?);
            let cams: Vec<_> = s.views[..v].iter().map(|vw| vw.camera).collect();
            poses.push(lgaa_pipeline::cameras::idarb_poses(&cams)?);
        }
        let cat = |x: &[Tensor]| Tensor::cat(&x.iter().collect::<Vec<_>>(), 0);
        let t: Vec<usize> = draws.iter().map(|d| d.0).collect();
        let drop: Vec<bool> = draws.iter().map(|d| d.2).collect();
        let (x0, eps, cond, poses) = (cat(&x0)?, cat(&eps)?, cat(&cond)?, cat(&poses)?);
        idarb_loss(
            &self.nets.appearance,
            &self.schedule,
            self.prediction,
            &AppearanceBatch {
                x0: &x0,
                eps: &eps,
                t: &t,
                condition: &cond,
                drop: &drop,
                domain_context: &self.domain_context()?,
                poses: &poses,
            },
            v,
            self.cfg.prior.min_snr_gamma,
        )
    }

    /// The clean diffusion latents `[4, z, h, w]` of a sample's input views.
    fn clean_latents(&mut self, s: &Sample) -> Result<Tensor> {
        self.cached_latents("rgb", s, |s| s.tensor(Buffer::Input))
    }

    /// The diffusion latents (posterior mode) of `images(s)` in [0, 1], cached by `what`, object
    /// and input views when the views do not change between epochs (white background).
    fn cached_latents(
        &mut self,
        what: &str,
        s: &Sample,
        images: impl FnOnce(&Sample) -> Result<Tensor>,
    ) -> Result<Tensor> {
        let cacheable = self.cfg.data.background == "white";
        let v = lgaa_data::dataset::INPUT_VIEWS;
        let key = format!("{what} {} {:?}", s.id, &s.view_indices()[..v]);
        if let Some(t) = self.latents.get(&key).filter(|_| cacheable) {
            return Ok(t.clone());
        }
        let x = images(s)?.affine(2.0, -1.0)?;
        let z = no_grad(|| self.nets.encoder.encode_latents(&Var::constant(x)))?.into_value();
        if cacheable {
            self.latents.insert(key, z.clone());
        }
        Ok(z)
    }

    /// Rebuilds the networks from the store (after its values changed).
    pub(super) fn rebuild(&mut self) -> Result<()> {
        self.nets = build_prior_set(
            &self.store,
            &self.sizes,
            self.kind,
            self.cfg.prior.train_text_tower,
            &self.cfg.model.config,
        )?;
        Ok(())
    }

    /// The contexts `[N, L, D]` of `captions` through the text tower being trained, with
    /// gradients; `None` when the tower is frozen (its contexts are in the cache).
    pub fn trained_contexts(&self, captions: &[&str]) -> Result<Option<Var>> {
        let Some(tok) = &self.tokenizer else {
            return Ok(None);
        };
        let (tokens, _) = tok.tokenize_batch(captions)?;
        Ok(Some(self.nets.text.penultimate(&tokens)?))
    }

    /// The context `[1, L, D]` of a caption (`""`: the unconditional one).
    pub fn context(&self, caption: &str) -> Result<Tensor> {
        if let Some(c) = no_grad(|| self.trained_contexts(&[caption]))? {
            return Ok(c.into_value());
        }
        match &self.contexts {
            None => Tensor::zeros(
                &[1, 77, self.sizes.prior.context_dim],
                DType::F32,
                &Device::Cpu,
            ),
            Some(c) => c.get(caption).cloned().ok_or_else(|| {
                Error::arg("lgaa-train", format!("no text context for `{caption}`"))
            }),
        }
    }

    /// The timestep, noise seed and caption drop of the object in `slot` at `step`.
    pub fn draws(&self, step: u64, slot: u64) -> (usize, u64, bool) {
        let key = rng::bits(step, slot);
        let seed = self.cfg.run.seed;
        let (t0, t1) = (self.cfg.prior.t_min, self.cfg.prior.t_max);
        let t = t0 + (rng::uniform(seed ^ 0x7157, key) * (t1 - t0) as f64) as usize;
        let drop = rng::uniform(seed ^ 0xcf9d, key) < self.cfg.prior.cfg_dropout;
        (t.min(t1 - 1), rng::bits(seed ^ 0x9015e, key), drop)
    }

    /// The diffusion loss of a batch of objects with the given timesteps, noise seeds and
    /// caption drops (one each per object).
    pub fn diffusion_batch_loss(
        &mut self,
        batch: &[Sample],
        draws: &[(usize, u64, bool)],
    ) -> Result<Var> {
        let v = lgaa_data::dataset::INPUT_VIEWS;
        let mut x0 = Vec::new();
        let mut eps = Vec::new();
        let mut captions = Vec::new();
        let mut cams = Vec::new();
        for (s, &(_, noise, _)) in batch.iter().zip(draws) {
            let z = self.clean_latents(s)?;
            eps.push(Tensor::randn(
                noise,
                0.0,
                1.0,
                z.shape(),
                z.dtype(),
                z.device(),
            )?);
            x0.push(z);
            captions.push(s.caption.as_deref().unwrap_or(""));
            cams.push(Self::input_cameras(s)?);
        }
        let cat = |x: &[Tensor]| Tensor::cat(&x.iter().collect::<Vec<_>>(), 0);
        let (x0, eps, cams) = (cat(&x0)?, cat(&eps)?, cat(&cams)?);
        // The captions and the empty prompt in one pass of a tower being trained; the cached
        // contexts of a frozen one.
        let mut texts = captions.clone();
        texts.push("");
        let (ctx, uncond) = match self.trained_contexts(&texts)? {
            Some(c) => (
                c.narrow(0, 0, captions.len())?,
                c.narrow(0, captions.len(), 1)?,
            ),
            None => {
                let rows: Vec<Tensor> = captions
                    .iter()
                    .map(|c| self.context(c))
                    .collect::<Result<_>>()?;
                (Var::constant(cat(&rows)?), Var::constant(self.context("")?))
            }
        };
        let t: Vec<usize> = draws.iter().map(|d| d.0).collect();
        let drop: Vec<bool> = draws.iter().map(|d| d.2).collect();
        mvdream_loss(
            &self.nets.unet,
            &self.schedule,
            self.prediction,
            &DiffusionBatch {
                x0: &x0,
                eps: &eps,
                t: &t,
                context: &ctx,
                uncond: &uncond,
                drop: &drop,
                cameras: &cams,
            },
            v,
        )
    }

    /// The held-out denoising loss of clean latents `x0 [V, z, h, w]` of one object at timestep
    /// `t` with noise `eps`, its context `[1, L, D]` and cameras `[V, 16]`.
    pub fn unet_loss(
        &self,
        x0: &Tensor,
        eps: &Tensor,
        t: usize,
        ctx: &Tensor,
        cams: &Tensor,
    ) -> Result<Var> {
        let ctx = Var::constant(ctx.clone());
        mvdream_loss(
            &self.nets.unet,
            &self.schedule,
            self.prediction,
            &DiffusionBatch {
                x0,
                eps,
                t: &[t],
                context: &ctx,
                uncond: &ctx,
                drop: &[false],
                cameras: cams,
            },
            lgaa_data::dataset::INPUT_VIEWS,
        )
    }

    /// The autoencoder loss of a batch with one posterior-noise seed per object; returns (loss,
    /// L1, KL per image).
    pub fn vae_batch_loss(&self, batch: &[Sample], seeds: &[u64]) -> Result<(Var, Var, Var)> {
        let mut xs = Vec::new();
        let mut noise = Vec::new();
        let z = self.sizes.vae.z_channels;
        let f = self.nets.encoder.factor();
        for (s, &seed) in batch.iter().zip(seeds) {
            let x = Self::vae_images(s)?.affine(2.0, -1.0)?;
            let sh = x.shape().to_vec();
            noise.push(Tensor::randn(
                seed,
                0.0,
                1.0,
                &[sh[0], z, sh[2] / f, sh[3] / f],
                DType::F32,
                &Device::Cpu,
            )?);
            xs.push(x);
        }
        let cat = |x: &[Tensor]| Tensor::cat(&x.iter().collect::<Vec<_>>(), 0);
        let (x, noise) = (cat(&xs)?, cat(&noise)?);
        self.vae_loss_of(&x, &noise)
    }

    /// The autoencoder loss of images `x [N, 3, H, W]` in [−1, 1] with posterior noise `noise`.
    pub fn vae_loss_of(&self, x: &Tensor, noise: &Tensor) -> Result<(Var, Var, Var)> {
        vae_step_loss(
            &self.nets.encoder,
            &self.nets.decoder,
            x,
            noise,
            self.cfg.prior.kl_weight,
        )
    }
}

/// One batch of the multi-view diffusion objective: `B` objects of `V` consecutive views.
pub struct DiffusionBatch<'a> {
    /// Clean latents `[B·V, z, h, w]`.
    pub x0: &'a Tensor,
    /// Noise, as `x0`.
    pub eps: &'a Tensor,
    /// One timestep per object (`B`).
    pub t: &'a [usize],
    /// Each object's text context `[B, L, D]` (a constant, or the output of a text tower being
    /// trained with the prior).
    pub context: &'a Var,
    /// The empty prompt's context `[1, L, D]`.
    pub uncond: &'a Var,
    /// Per object: its caption dropped (the empty prompt's context in its place).
    pub drop: &'a [bool],
    /// The views' cameras `[B·V, 16]`.
    pub cameras: &'a Tensor,
}

/// The multi-view diffusion objective (module docs): each object's timestep shared by its `views`
/// views, its context or (dropped) the empty prompt's repeated per view, [`noised_and_target`],
/// the UNet with multi-view attention over each object's views, the MSE to the target.
pub fn mvdream_loss(
    unet: &UNet,
    schedule: &NoiseSchedule,
    prediction: Prediction,
    b: &DiffusionBatch<'_>,
    views: usize,
) -> Result<Var> {
    let n = b.t.len();
    let ctx_rows = b.context.shape().first().copied().unwrap_or(0);
    if b.drop.len() != n
        || ctx_rows != n
        || b.x0.shape().first() != Some(&(n * views))
        || b.uncond.shape().first() != Some(&1)
    {
        return Err(Error::shape(
            "mvdream_loss",
            format!(
                "{n} timesteps, {} drops, context {:?}, empty context {:?}, latents {:?}: expected B of each, [1, L, D] and [B·{views}, …]",
                b.drop.len(),
                b.context.shape(),
                b.uncond.shape(),
                b.x0.shape()
            ),
        ));
    }
    // Row i·views + k of the UNet's context: object i's, or (dropped) the empty prompt's, row n of
    // [context; uncond].
    let both = Var::cat(&[b.context, b.uncond], 0)?;
    let cs = both.shape().to_vec();
    let pick: Vec<i64> = (0..n)
        .flat_map(|i| std::iter::repeat_n(if b.drop[i] { n } else { i } as i64, views))
        .collect();
    let ctx = both
        .reshape(&[n + 1, cs[1] * cs[2]])?
        .index_select(&Tensor::from_vec(pick, &[n * views])?, 0)?
        .reshape(&[n * views, cs[1], cs[2]])?;
    let ts: Vec<usize> =
        b.t.iter()
            .flat_map(|&t| std::iter::repeat_n(t, views))
            .collect();
    let (xt, target) = noised_and_target(schedule, b.x0, b.eps, &ts, prediction)?;
    let tt = Tensor::from_vec(ts.iter().map(|&t| t as f32).collect(), &[ts.len()])?;
    let out = unet.forward(
        &Var::constant(xt),
        &tt,
        Some(&ctx),
        Some(&Var::constant(b.cameras.clone())),
        views,
    )?;
    diffusion_loss(&out.out, &target)
}

/// The autoencoder objective (module docs) of images `x [N, 3, H, W]` in [−1, 1] with posterior
/// noise `noise [N, z, H/f, W/f]`: encoder → posterior → `z = μ + σ·ε` → `post_quant_conv` →
/// decoder; returns (loss, mean |x − x̂|, KL per image).
pub fn vae_step_loss(
    encoder: &VaeEncoder,
    decoder: &VaeDecoder,
    x: &Tensor,
    noise: &Tensor,
    kl_weight: f64,
) -> Result<(Var, Var, Var)> {
    let moments = encoder.encode(&Var::constant(x.clone()))?;
    let post = Posterior::new(&moments)?;
    let z = post.sample(noise)?;
    let recon = decoder.decode(&decoder.post_quant_conv.forward(&z)?)?;
    vae_loss(x, &recon, &post, kl_weight)
}

/// One batch of the appearance objective: `B` objects of `V` views and `T` domains.
pub struct AppearanceBatch<'a> {
    /// Clean domain latents `[B·V·T, z, h, w]`, ordered (object, view, domain).
    pub x0: &'a Tensor,
    /// Noise, as `x0` (independent per domain).
    pub eps: &'a Tensor,
    /// One timestep per object, shared by its views and domains.
    pub t: &'a [usize],
    /// The RGB views' clean latents `[B·V, z, h, w]`.
    pub condition: &'a Tensor,
    /// Per object: its condition dropped (zero latents in its place).
    pub drop: &'a [bool],
    /// The domains' text contexts `[T, L, D]`.
    pub domain_context: &'a Tensor,
    /// The views' CaPE poses `[B, V, 4]`.
    pub poses: &'a Tensor,
}

/// The appearance (IDArb) objective: the UNet gets `cat([x_t, condition], channels)` (the
/// condition repeated per domain, zeros where dropped), the domain contexts, the views' poses;
/// the squared error to the target is averaged per sample and, with `min_snr_gamma > 0`, weighted
/// by `min(SNR_t, γ)/SNR_t` (IDArb's Min-SNR weighting) before the mean over samples.
pub fn idarb_loss(
    unet: &UNet,
    schedule: &NoiseSchedule,
    prediction: Prediction,
    b: &AppearanceBatch<'_>,
    views: usize,
    min_snr_gamma: f64,
) -> Result<Var> {
    let n = b.t.len();
    let nt = b.domain_context.shape().first().copied().unwrap_or(0);
    let rows = n * views * nt;
    if b.drop.len() != n
        || b.x0.shape().first() != Some(&rows)
        || b.condition.shape().first() != Some(&(n * views))
        || b.poses.shape() != [n, views, 4]
    {
        return Err(Error::shape(
            "idarb_loss",
            format!(
                "{n} timesteps, {} drops, latents {:?}, condition {:?}, poses {:?}, {nt} domains: expected B, B, [B·{views}·{nt}, …], [B·{views}, …], [B, {views}, 4]",
                b.drop.len(),
                b.x0.shape(),
                b.condition.shape(),
                b.poses.shape()
            ),
        ));
    }
    let per_obj = views * nt;
    let ts: Vec<usize> =
        b.t.iter()
            .flat_map(|&t| std::iter::repeat_n(t, per_obj))
            .collect();
    let (xt, target) = noised_and_target(schedule, b.x0, b.eps, &ts, prediction)?;
    let conds: Vec<Tensor> = (0..n)
        .map(|i| {
            let c = b.condition.narrow(0, i * views, views)?;
            let c = if b.drop[i] { c.zeros_like()? } else { c };
            repeat_rows(&c, nt)
        })
        .collect::<Result<_>>()?;
    let cond = Tensor::cat(&conds.iter().collect::<Vec<_>>(), 0)?;
    let x = Tensor::cat(&[&xt, &cond], 1)?;
    let ctx = lgaa_models::lgaa::tile_rows(b.domain_context, n * views)?;
    let tt = Tensor::from_vec(ts.iter().map(|&t| t as f32).collect(), &[rows])?;
    let out = unet.forward_with_pose(
        &Var::constant(x),
        &tt,
        Some(&Var::constant(ctx)),
        None,
        views,
        Some(b.poses),
    )?;
    if min_snr_gamma <= 0.0 {
        return diffusion_loss(&out.out, &target);
    }
    let d = out.out.sub(&Var::constant(target))?;
    let per_elem = d.mul(&d)?;
    let s = per_elem.shape().to_vec();
    let per_obj_elems = per_elem
        .reshape(&[n, s.iter().product::<usize>() / n])?
        .mean(&[1], false)?;
    let w: Vec<f32> =
        b.t.iter()
            .map(|&t| {
                let ab = schedule.alpha_bar(t)?;
                let snr = ab / (1.0 - ab);
                Ok((snr.min(min_snr_gamma) / snr) as f32)
            })
            .collect::<Result<_>>()?;
    per_obj_elems
        .mul(&Var::constant(Tensor::from_vec(w, &[n])?))?
        .mean_all()
}

impl Task for PriorTask {
    fn params(&self) -> Vec<(String, Var)> {
        self.store.trainable().unwrap_or_default()
    }

    fn set_params(&mut self, params: &[(String, Tensor)]) -> Result<()> {
        for (n, t) in params {
            self.store.set_value(n, t.clone())?;
        }
        self.rebuild()?;
        if self.kind == PriorKind::Vae {
            self.latents.clear();
        }
        Ok(())
    }

    fn epoch_len(&self) -> u64 {
        (self.train_ids / self.cfg.data.batch_size) as u64
    }

    fn loss(&mut self, epoch: u64, index: u64, step: u64) -> Result<(Var, LossParts)> {
        let bs = self.cfg.data.batch_size as u64;
        let batch = (0..bs)
            .map(|j| self.sample(epoch, index * bs + j, true))
            .collect::<Result<Vec<_>>>()?;
        let draws: Vec<_> = (0..bs).map(|j| self.draws(step, index * bs + j)).collect();
        match self.kind {
            PriorKind::Vae => {
                let seeds: Vec<u64> = draws.iter().map(|d| d.1).collect();
                let (loss, l1, kl) = self.vae_batch_loss(&batch, &seeds)?;
                Ok((
                    loss,
                    vec![
                        ("l1".into(), l1.into_value()),
                        ("kl".into(), kl.into_value()),
                    ],
                ))
            }
            PriorKind::IdArb => {
                let loss = self.appearance_batch_loss(&batch, &draws)?;
                let dropped = draws.iter().filter(|d| d.2).count() as f64 / draws.len() as f64;
                let mse = loss.value().clone();
                Ok((
                    loss,
                    vec![
                        ("loss_weighted".into(), mse),
                        (
                            "dropped".into(),
                            Tensor::full(dropped, &[1], DType::F32, &Device::Cpu)?,
                        ),
                    ],
                ))
            }
            PriorKind::MvDream => {
                let loss = self.diffusion_batch_loss(&batch, &draws)?;
                let dropped = draws.iter().filter(|d| d.2).count() as f64 / draws.len() as f64;
                let mse = loss.value().clone();
                Ok((
                    loss,
                    vec![
                        ("mse".into(), mse),
                        (
                            "dropped".into(),
                            Tensor::full(dropped, &[1], DType::F32, &Device::Cpu)?,
                        ),
                    ],
                ))
            }
        }
    }

    fn validate(
        &mut self,
        step: u64,
        dir: &Path,
    ) -> Result<std::collections::BTreeMap<String, f64>> {
        match self.kind {
            PriorKind::Vae => self.validate_vae(dir),
            PriorKind::MvDream => self.validate_mvdream(step, dir),
            PriorKind::IdArb => self.validate_idarb(dir),
        }
    }
}
