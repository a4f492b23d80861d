//! The training step of a batch: priors → LGAA → splats → the 2DGS render of every view → the
//! losses and their logged parts (see the module docs of `lgaa_task`).

use super::*;

impl LgaaTask {
    /// The splats of a batch of samples (`slot0`: the first one's position in the epoch) and each
    /// sample's cameras.
    pub(super) fn forward(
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
    pub(super) fn sample_loss(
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
