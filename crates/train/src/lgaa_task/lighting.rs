//! Stage 2: the recovered lighting of each instance (read and resized once, kept in a bounded
//! cache) and the deferred-shading loss of a sample (see the module docs of `lgaa_task`).

use super::*;

/// An instance's recovered lighting at the training resolution (stage 2).
pub struct InstanceLighting {
    pub env: lgaa_shading::EnvLight,
    /// View index → (occlusion `[1, H, W]`, indirect `[3, H, W]`).
    pub views: HashMap<usize, (Tensor, Tensor)>,
}

/// Recovered lightings kept in memory (each is a few hundred kB at the default settings).
const LIGHTING_CACHE: usize = 256;

impl LgaaTask {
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
}
