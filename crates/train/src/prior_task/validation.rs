//! Validation of prior training on the held-out objects: the autoencoder's reconstructions
//! (PSNR, a grid), the diffusion prior's denoising loss at fixed timesteps and noise, and DDIM
//! samples — of the held-out objects' captions at their own cameras (PSNR against their views)
//! and of the configured prompts on the generation orbit.

use super::*;
use crate::lgaa_task::write_grid;
use lgaa_models::{guided, Ddim, DdimConfig};
use std::collections::BTreeMap;

/// The timesteps of the validation denoising loss.
pub const VAL_TIMESTEPS: [usize; 5] = [100, 300, 500, 700, 900];

/// The seed of a validation sample's initial noise (`row` of the sample grid).
pub fn sample_seed(run_seed: u64, row: usize) -> u64 {
    rng::mix64(run_seed ^ 0x5a3f_1e00 ^ row as u64)
}

impl PriorTask {
    fn held_out(&self) -> Result<Vec<Sample>> {
        (0..(self.dataset.len() - self.train_ids) as u64)
            .map(|i| self.sample(0, i, false))
            .collect()
    }

    /// PSNR of the reconstructions (posterior mean) of the held-out objects' RGB and albedo views;
    /// `recon.png` per object: rows ground-truth RGB, reconstructed RGB, ground-truth albedo,
    /// reconstructed albedo.
    pub(super) fn validate_vae(&mut self, dir: &Path) -> Result<BTreeMap<String, f64>> {
        let held = self.held_out()?;
        let mut acc = BTreeMap::new();
        for s in &held {
            let img = Self::vae_images(s)?;
            let recon = self.reconstruct(&img)?;
            let v = img.shape()[0] / 2;
            let (gr, ga) = (img.narrow(0, 0, v)?, img.narrow(0, v, v)?);
            let (rr, ra) = (recon.narrow(0, 0, v)?, recon.narrow(0, v, v)?);
            let psnr = |a: &Tensor, b: &Tensor| -> Result<f64> {
                lgaa_losses::psnr(a, b, 1.0)?.mean_all()?.to_scalar_f64()
            };
            let n = held.len() as f64;
            *acc.entry("psnr_rgb".to_string()).or_default() += psnr(&rr, &gr)? / n;
            *acc.entry("psnr_albedo".to_string()).or_default() += psnr(&ra, &ga)? / n;
            write_grid(
                &dir.join(format!("{}.png", s.id.replace('/', "_"))),
                &[&gr, &rr, &ga, &ra],
            )?;
        }
        Ok(acc)
    }

    /// Images `[N, 3, H, W]` in [0, 1] through the autoencoder (posterior mean), clamped to [0, 1].
    pub fn reconstruct(&self, img: &Tensor) -> Result<Tensor> {
        let x = img.affine(2.0, -1.0)?;
        let z = no_grad(|| self.nets.encoder.encode_latents(&Var::constant(x)))?;
        self.decode(&z.into_value())
    }

    /// Diffusion latents to images in [0, 1].
    pub fn decode(&self, z: &Tensor) -> Result<Tensor> {
        let y = no_grad(|| self.nets.decoder.decode_latents(&Var::constant(z.clone())))?;
        y.into_value().affine(0.5, 0.5)?.clamp(0.0, 1.0)
    }

    /// DDIM samples of 4 views at `cameras [4, 16]` for `caption`, from the noise of `seed`, with
    /// `prior.val_steps` steps and guidance `prior.val_guidance`; images `[4, 3, H, W]` in [0, 1].
    pub fn sample_views(&self, caption: &str, cameras: &Tensor, seed: u64) -> Result<Tensor> {
        self.decode(&self.sample_latents(caption, cameras, seed)?)
    }

    /// The latents `[4, z, h, w]` of [`PriorTask::sample_views`].
    pub fn sample_latents(&self, caption: &str, cameras: &Tensor, seed: u64) -> Result<Tensor> {
        let v = lgaa_data::dataset::INPUT_VIEWS;
        let h = self.cfg.data.resolution / self.nets.encoder.factor();
        let z = self.sizes.vae.z_channels;
        let mut dc = DdimConfig::sd21(self.cfg.prior.val_steps);
        dc.prediction = self.prediction;
        let ddim = Ddim::new(self.schedule.clone(), dc)?;
        let cond = repeat_rows(&self.context(caption)?, v)?;
        let uncond = repeat_rows(&self.context("")?, v)?;
        let unet = &self.nets.unet;
        let run = |x: &Tensor, t: usize, ctx: &Tensor, cams: &Tensor| -> Result<Tensor> {
            let n = x.shape()[0];
            let ts = Tensor::full(t as f64, &[n], DType::F32, &Device::Cpu)?;
            let out = no_grad(|| {
                unet.forward(
                    &Var::constant(x.clone()),
                    &ts,
                    Some(&Var::constant(ctx.clone())),
                    Some(&Var::constant(cams.clone())),
                    v,
                )
            })?;
            Ok(out.out.into_value())
        };
        let x_t = Tensor::randn(seed, 0.0, 1.0, &[v, z, h, h], DType::F32, &Device::Cpu)?;
        let g = self.cfg.prior.val_guidance;
        if g == 1.0 {
            ddim.sample(&x_t, seed, |x, t| run(x, t, &cond, cameras))
        } else {
            let ctx2 = Tensor::cat(&[&uncond, &cond], 0)?;
            let cams2 = Tensor::cat(&[cameras, cameras], 0)?;
            ddim.sample(
                &x_t,
                seed,
                guided(g, |x2: &Tensor, t| run(x2, t, &ctx2, &cams2)),
            )
        }
    }

    /// The clean diffusion latents `[4, z, h, w]` of a sample's input views (the encoder's
    /// posterior mode).
    pub fn latents_of(&mut self, s: &Sample) -> Result<Tensor> {
        self.clean_latents(s)
    }

    /// The cameras `[4, 16]` of a sample's input views.
    pub fn input_cameras(s: &Sample) -> Result<Tensor> {
        let v = lgaa_data::dataset::INPUT_VIEWS;
        let pc: Vec<f32> = s.views[..v]
            .iter()
            .flat_map(|vw| prior_camera(&vw.camera))
            .collect();
        Tensor::from_vec(pc, &[v, 16])
    }

    /// The held-out objects' denoising loss at [`VAL_TIMESTEPS`] (fixed noise, captions kept;
    /// `mse_uncond`: with the empty prompt instead, so that the gap shows what the caption adds);
    /// `samples.png`: per held-out object its input views and the sample of its caption at their
    /// cameras (`psnr_sample` between the two), then one row per `prior.val_prompts` prompt on the
    /// generation orbit; `samples.json` names the rows.
    pub(super) fn validate_mvdream(
        &mut self,
        _step: u64,
        dir: &Path,
    ) -> Result<BTreeMap<String, f64>> {
        let held = self.held_out()?;
        let mut acc = BTreeMap::new();
        let v = lgaa_data::dataset::INPUT_VIEWS;
        let mut rows: Vec<Tensor> = Vec::new();
        let mut names = Vec::new();
        let n = held.len() as f64;
        for (i, s) in held.iter().enumerate() {
            let x0 = self.clean_latents(s)?;
            let caption = s.caption.as_deref().unwrap_or("");
            let ctx = self.context(caption)?;
            let cams = Self::input_cameras(s)?;
            let empty = self.context("")?;
            let (mut total, mut total_uncond) = (0.0, 0.0);
            for &t in &VAL_TIMESTEPS {
                let eps = Tensor::randn(
                    rng::mix64(0xa11d ^ (i as u64) << 16 ^ t as u64),
                    0.0,
                    1.0,
                    x0.shape(),
                    DType::F32,
                    &Device::Cpu,
                )?;
                let l = no_grad(|| self.unet_loss(&x0, &eps, t, &ctx, &cams))?;
                total += l.value().to_scalar_f64()?;
                let l = no_grad(|| self.unet_loss(&x0, &eps, t, &empty, &cams))?;
                total_uncond += l.value().to_scalar_f64()?;
            }
            let k = VAL_TIMESTEPS.len() as f64 * n;
            *acc.entry("mse".to_string()).or_default() += total / k;
            // The same with the empty prompt: the gap is what the caption adds.
            *acc.entry("mse_uncond".to_string()).or_default() += total_uncond / k;
            let gt = s.tensor(Buffer::Input)?;
            let sample =
                self.sample_views(caption, &cams, sample_seed(self.cfg.run.seed, rows.len()))?;
            let psnr = lgaa_losses::psnr(&sample, &gt, 1.0)?
                .mean_all()?
                .to_scalar_f64()?;
            *acc.entry("psnr_sample".to_string()).or_default() += psnr / n;
            names.push(format!("{}: input views", s.id));
            rows.push(gt);
            names.push(format!("{}: sample of `{caption}`", s.id));
            rows.push(sample);
        }
        let orbit = lgaa_pipeline::cameras::orbit(v, self.cfg.data.resolution)?;
        let pc: Vec<f32> = orbit.iter().flat_map(prior_camera).collect();
        let cams = Tensor::from_vec(pc, &[v, 16])?;
        for p in self.cfg.prior.val_prompts.clone() {
            let sample =
                self.sample_views(&p, &cams, sample_seed(self.cfg.run.seed, rows.len()))?;
            names.push(format!("sample of `{p}`"));
            rows.push(sample);
        }
        if !rows.is_empty() {
            write_grid(&dir.join("samples.png"), &rows.iter().collect::<Vec<_>>())?;
            let path = dir.join("samples.json");
            std::fs::write(
                &path,
                serde_json::to_vec_pretty(&serde_json::json!({"rows": names}))
                    .expect("JSON of strings"),
            )
            .map_err(|e| Error::Io {
                context: format!("writing {}", path.display()),
                source: e,
            })?;
        }
        Ok(acc)
    }

    /// DDIM samples of the three appearance domains of one object's 4 views from its RGB views'
    /// latents `[4, z, h, w]` and poses `[1, 4, 4]` (guidance `prior.val_guidance` against zero
    /// condition latents); images `[4·3, 3, H, W]` in [0, 1], ordered (view, domain).
    pub fn sample_appearance(
        &self,
        condition: &Tensor,
        poses: &Tensor,
        seed: u64,
    ) -> Result<Tensor> {
        let v = lgaa_data::dataset::INPUT_VIEWS;
        let dctx = self.domain_context()?;
        let nt = dctx.shape()[0];
        let s = condition.shape().to_vec();
        let mut dc = DdimConfig::sd21(self.cfg.prior.val_steps);
        dc.prediction = self.prediction;
        let ddim = Ddim::new(self.schedule.clone(), dc)?;
        let unet = &self.nets.appearance;
        let run = |x: &Tensor, t: usize, cond: &Tensor, objects: usize| -> Result<Tensor> {
            let n = x.shape()[0];
            let c = repeat_rows(cond, nt)?;
            let ts = Tensor::full(t as f64, &[n], DType::F32, &Device::Cpu)?;
            let ctx = lgaa_models::lgaa::tile_rows(&dctx, objects * v)?;
            let p = lgaa_models::lgaa::tile_rows(poses, objects)?;
            let out = no_grad(|| {
                unet.forward_with_pose(
                    &Var::constant(Tensor::cat(&[x, &c], 1)?),
                    &ts,
                    Some(&Var::constant(ctx)),
                    None,
                    v,
                    Some(&p),
                )
            })?;
            Ok(out.out.into_value())
        };
        let x_t = Tensor::randn(
            seed,
            0.0,
            1.0,
            &[v * nt, s[1], s[2], s[3]],
            DType::F32,
            &Device::Cpu,
        )?;
        let g = self.cfg.prior.val_guidance;
        let z = if g == 1.0 {
            ddim.sample(&x_t, seed, |x, t| run(x, t, condition, 1))?
        } else {
            let c2 = Tensor::cat(&[&condition.zeros_like()?, condition], 0)?;
            ddim.sample(&x_t, seed, guided(g, |x2: &Tensor, t| run(x2, t, &c2, 2)))?
        };
        self.decode(&z)
    }

    /// The held-out objects' appearance denoising loss at [`VAL_TIMESTEPS`] (fixed noise, the
    /// condition kept) and a sample of their domains: PSNR of the sampled albedo, normal and
    /// metallic-roughness images against the object's; `<object>.png` rows: the RGB views, then
    /// per domain the object's images and the sampled ones.
    pub(super) fn validate_idarb(&mut self, dir: &Path) -> Result<BTreeMap<String, f64>> {
        let held = self.held_out()?;
        let mut acc = BTreeMap::new();
        let v = lgaa_data::dataset::INPUT_VIEWS;
        let n = held.len() as f64;
        for (i, s) in held.iter().enumerate() {
            let x0 = self.appearance_latents(s)?;
            let cond = self.clean_latents(s)?;
            let cams: Vec<_> = s.views[..v].iter().map(|vw| vw.camera).collect();
            let poses = lgaa_pipeline::cameras::idarb_poses(&cams)?;
            let dctx = self.domain_context()?;
            let mut total = 0.0;
            for &t in &VAL_TIMESTEPS {
                let eps = Tensor::randn(
                    rng::mix64(0xa22d ^ (i as u64) << 16 ^ t as u64),
                    0.0,
                    1.0,
                    x0.shape(),
                    DType::F32,
                    &Device::Cpu,
                )?;
                let b = super::AppearanceBatch {
                    x0: &x0,
                    eps: &eps,
                    t: &[t],
                    condition: &cond,
                    drop: &[false],
                    domain_context: &dctx,
                    poses: &poses,
                };
                let l = no_grad(|| {
                    super::idarb_loss(
                        &self.nets.appearance,
                        &self.schedule,
                        self.prediction,
                        &b,
                        v,
                        0.0,
                    )
                })?;
                total += l.value().to_scalar_f64()?;
            }
            *acc.entry("mse".to_string()).or_default() += total / VAL_TIMESTEPS.len() as f64 / n;
            let gt = Self::appearance_images(s)?;
            let sample =
                self.sample_appearance(&cond, &poses, sample_seed(self.cfg.run.seed, i))?;
            let nt = gt.shape()[0] / v;
            let domain = |t: &Tensor, d: usize| -> Result<Tensor> {
                let rows: Vec<Tensor> = (0..v)
                    .map(|k| t.narrow(0, k * nt + d, 1))
                    .collect::<Result<_>>()?;
                Tensor::cat(&rows.iter().collect::<Vec<_>>(), 0)
            };
            let mut grid = vec![s.tensor(Buffer::Input)?];
            for (d, name) in ["albedo", "normal", "mr"].iter().enumerate() {
                let (a, b) = (domain(&gt, d)?, domain(&sample, d)?);
                let psnr = lgaa_losses::psnr(&b, &a, 1.0)?
                    .mean_all()?
                    .to_scalar_f64()?;
                *acc.entry(format!("psnr_{name}")).or_default() += psnr / n;
                grid.push(a);
                grid.push(b);
            }
            write_grid(
                &dir.join(format!("{}.png", s.id.replace('/', "_"))),
                &grid.iter().collect::<Vec<_>>(),
            )?;
        }
        Ok(acc)
    }
}
