//! `texture`: bilinear texture lookup with clamp-to-edge, differentiable in the texels and in uv.

use super::{check_float, to_tensor};
use lgaa_autodiff::{apply_custom, CustomOp, Var};
use lgaa_tensor::{Error, Result, Tensor};
use rayon::prelude::*;
use std::sync::Arc;

const OP: &str = "texture";

/// Samples `tex [C, Ht, Wt]` at `uv [V, 2, H, W]` (f32 or f64) into `[V, C, H, W]` of `tex`'s
/// dtype: bilinear between the four nearest texel centres (texel `k` of `N` at `(k + 0.5)/N`),
/// indices clamped to the edge; `u` along the width, `v` along the height, `v = 0` at row 0.
/// Non-finite uv is an error.
pub fn texture(tex: &Var, uv: &Var) -> Result<Var> {
    let ts = tex.shape();
    if ts.len() != 3 || ts.contains(&0) {
        return Err(Error::shape(
            OP,
            format!("tex: expected [C, Ht, Wt] with no empty axis, got {ts:?}"),
        ));
    }
    let us = uv.shape();
    if us.len() != 4 || us[1] != 2 {
        return Err(Error::shape(
            OP,
            format!("uv: expected [V, 2, H, W], got {us:?}"),
        ));
    }
    check_float(OP, "tex", tex.value())?;
    check_float(OP, "uv", uv.value())?;
    let mut out = apply_custom(Arc::new(TextureOp), &[tex, uv])?;
    out.pop()
        .ok_or_else(|| Error::arg(OP, "the op returned no output"))
}

struct TextureOp;

/// The two clamped taps and the weight of the second along one axis of `n` texels.
#[inline]
fn taps(t: f64, n: usize) -> (usize, usize, f64) {
    let s = t * n as f64 - 0.5;
    let f0 = s.floor();
    let frac = s - f0;
    // Clamp in f64 first, so huge coordinates cannot overflow the integer conversion.
    let i0 = f0.clamp(-1.0, n as f64) as i64;
    let clampi = |i: i64| i.clamp(0, n as i64 - 1) as usize;
    (clampi(i0), clampi(i0 + 1), frac)
}

struct Dims {
    c: usize,
    th: usize,
    tw: usize,
    v: usize,
    h: usize,
    w: usize,
}

fn dims(tex: &Tensor, uv: &Tensor) -> Dims {
    let (t, u) = (tex.shape(), uv.shape());
    Dims {
        c: t[0],
        th: t[1],
        tw: t[2],
        v: u[0],
        h: u[2],
        w: u[3],
    }
}

fn read_uv(uv: &Tensor) -> Result<Vec<f64>> {
    let u = uv.to_vec_f64()?;
    if let Some(i) = u.iter().position(|x| !x.is_finite()) {
        return Err(Error::arg(
            OP,
            format!("uv: element {i} is {}, expected finite", u[i]),
        ));
    }
    Ok(u)
}

impl CustomOp for TextureOp {
    fn name(&self) -> &'static str {
        OP
    }

    fn cpu_forward(&self, inputs: &[&Tensor]) -> Result<Vec<Tensor>> {
        let [tex, uv] = inputs else {
            return Err(Error::arg(OP, "expected 2 inputs"));
        };
        let d = dims(tex, uv);
        let t = tex.to_vec_f64()?;
        let u = read_uv(uv)?;
        let hw = d.h * d.w;
        // One work item per (view, channel plane).
        let planes: Vec<Vec<f64>> = (0..d.v * d.c)
            .into_par_iter()
            .map(|vc| {
                let (v, ch) = (vc / d.c, vc % d.c);
                let tp = &t[ch * d.th * d.tw..(ch + 1) * d.th * d.tw];
                (0..hw)
                    .map(|p| {
                        let (x0, x1, fx) = taps(u[(v * 2) * hw + p], d.tw);
                        let (y0, y1, fy) = taps(u[(v * 2 + 1) * hw + p], d.th);
                        let at = |y: usize, x: usize| tp[y * d.tw + x];
                        (1.0 - fy) * ((1.0 - fx) * at(y0, x0) + fx * at(y0, x1))
                            + fy * ((1.0 - fx) * at(y1, x0) + fx * at(y1, x1))
                    })
                    .collect()
            })
            .collect();
        Ok(vec![to_tensor(
            planes.concat(),
            &[d.v, d.c, d.h, d.w],
            tex.dtype(),
        )?])
    }

    fn cpu_backward(
        &self,
        inputs: &[Tensor],
        _outputs: &[Tensor],
        grad_outputs: &[Option<Tensor>],
    ) -> Result<Vec<Option<Tensor>>> {
        let [tex, uv] = inputs else {
            return Err(Error::arg(OP, "expected 2 inputs"));
        };
        let Some(Some(g)) = grad_outputs.first() else {
            return Ok(vec![None, None]);
        };
        let g = g.to_vec_f64()?;
        let d = dims(tex, uv);
        let t = tex.to_vec_f64()?;
        let u = read_uv(uv)?;
        let hw = d.h * d.w;
        let mut gt = vec![0.0; t.len()];
        let mut gu = vec![0.0; u.len()];
        // One serial pass in (view, channel, pixel) order: the texel scatter is deterministic.
        for v in 0..d.v {
            for ch in 0..d.c {
                let base = ch * d.th * d.tw;
                for p in 0..hw {
                    let gp = g[(v * d.c + ch) * hw + p];
                    if gp == 0.0 {
                        continue;
                    }
                    let (x0, x1, fx) = taps(u[(v * 2) * hw + p], d.tw);
                    let (y0, y1, fy) = taps(u[(v * 2 + 1) * hw + p], d.th);
                    let i = |y: usize, x: usize| base + y * d.tw + x;
                    gt[i(y0, x0)] += gp * (1.0 - fy) * (1.0 - fx);
                    gt[i(y0, x1)] += gp * (1.0 - fy) * fx;
                    gt[i(y1, x0)] += gp * fy * (1.0 - fx);
                    gt[i(y1, x1)] += gp * fy * fx;
                    let (t00, t01, t10, t11) =
                        (t[i(y0, x0)], t[i(y0, x1)], t[i(y1, x0)], t[i(y1, x1)]);
                    gu[(v * 2) * hw + p] +=
                        gp * d.tw as f64 * ((1.0 - fy) * (t01 - t00) + fy * (t11 - t10));
                    gu[(v * 2 + 1) * hw + p] +=
                        gp * d.th as f64 * ((1.0 - fx) * (t10 - t00) + fx * (t11 - t01));
                }
            }
        }
        Ok(vec![
            Some(to_tensor(gt, tex.shape(), tex.dtype())?),
            Some(to_tensor(gu, uv.shape(), uv.dtype())?),
        ])
    }

    #[cfg(feature = "wgpu")]
    fn wgpu_forward(
        &self,
        d: &lgaa_tensor::wgpu::WgpuDevice,
        inputs: &[&Tensor],
    ) -> Result<Vec<Tensor>> {
        let [tex, uv] = inputs else {
            return Err(Error::arg(OP, "expected 2 inputs"));
        };
        Ok(vec![super::gpu_ops::texture_forward(d, OP, tex, uv)?])
    }

    #[cfg(feature = "wgpu")]
    fn wgpu_backward(
        &self,
        d: &lgaa_tensor::wgpu::WgpuDevice,
        inputs: &[Tensor],
        _outputs: &[Tensor],
        grad_outputs: &[Option<Tensor>],
    ) -> Result<Vec<Option<Tensor>>> {
        let [tex, uv] = inputs else {
            return Err(Error::arg(OP, "expected 2 inputs"));
        };
        let Some(Some(g)) = grad_outputs.first() else {
            return Ok(vec![None, None]);
        };
        let [gt, gu] = super::gpu_ops::texture_backward(d, OP, tex, uv, g)?;
        Ok(vec![Some(gt), Some(gu)])
    }
}
