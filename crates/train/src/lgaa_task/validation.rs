//! Validation on the held-out objects: PSNR of RGB and albedo, alpha IoU, and a PNG grid per object.

use super::*;

/// Rendered images kept for validation grids.
pub struct Renders {
    pub rgb: Tensor,
    pub albedo: Tensor,
    pub alpha: Tensor,
}

impl LgaaTask {
    /// PSNR of RGB and albedo, alpha IoU on the held-out objects; a PNG grid per object
    /// (rows: ground-truth RGB, rendered RGB, ground-truth albedo, rendered albedo; columns: the 8 views).
    pub(super) fn validate_views(
        &mut self,
        step: u64,
        dir: &Path,
    ) -> Result<BTreeMap<String, f64>> {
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
