//! Trilinear cube-map sampling as one fused CPU op with an analytic backward: gradients to the
//! texels of every level (so an environment can be optimised), to the lookup direction and to the
//! level coordinate.
//!
//! Per level: the direction picks a face and face coordinates (`cube` module conventions),
//! `x = (sc + 1)/2·S − ½`, `y = (tc + 1)/2·S − ½`, and the four bilinear taps may step one texel
//! past the face, where they read the neighbouring face (seam rule in `cube`). Across levels the
//! value is `(1 − f)·level[⌊ℓ⌋] + f·level[⌊ℓ⌋ + 1]` for `ℓ` clamped to `[0, M − 1]` (zero
//! gradient outside). Directions need not be unit length (the lookup is scale invariant) but must
//! be finite and non-zero. A fixed rotation maps world directions into the map's y-up frame first.

use super::cube::{dir_to_face, seamless_texel, AXES};
use lgaa_autodiff::{apply_custom, CustomOp, Var};
use lgaa_tensor::{Error, Result, Tensor};
use rayon::prelude::*;
use std::sync::Arc;

pub type Mat3 = [[f64; 3]; 3];

pub const IDENTITY: Mat3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

fn mat_vec(m: &Mat3, v: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|i| m[i][0] * v[0] + m[i][1] * v[1] + m[i][2] * v[2])
}

fn mat_t_vec(m: &Mat3, v: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|i| m[0][i] * v[0] + m[1][i] * v[1] + m[2][i] * v[2])
}

/// One level's bilinear footprint: 4 taps (row-major 00, 01, 10, 11), each the mean of 1 or 3 texels.
struct Footprint {
    taps: [([usize; 3], usize); 4],
    fx: f64,
    fy: f64,
}

fn footprint(face: usize, sc: f64, tc: f64, s: usize) -> Footprint {
    let x = (sc + 1.0) * 0.5 * s as f64 - 0.5;
    let y = (tc + 1.0) * 0.5 * s as f64 - 0.5;
    // |sc|, |tc| ≤ 1 keeps x, y in [−½, S − ½]; the clamp guards rounding.
    let x0 = x.floor().clamp(-1.0, s as f64 - 1.0);
    let y0 = y.floor().clamp(-1.0, s as f64 - 1.0);
    let (fx, fy) = ((x - x0).clamp(0.0, 1.0), (y - y0).clamp(0.0, 1.0));
    let (xi, yi) = (x0 as isize, y0 as isize);
    let taps = [(yi, xi), (yi, xi + 1), (yi + 1, xi), (yi + 1, xi + 1)]
        .map(|(r, c)| seamless_texel(face, r, c, s));
    Footprint { taps, fx, fy }
}

impl Footprint {
    fn weights(&self) -> [f64; 4] {
        let (fx, fy) = (self.fx, self.fy);
        [
            (1.0 - fx) * (1.0 - fy),
            fx * (1.0 - fy),
            (1.0 - fx) * fy,
            fx * fy,
        ]
    }

    fn tap(&self, tex: &[f64], t: usize, c: usize, ch: usize) -> f64 {
        let (idx, n) = &self.taps[t];
        idx[..*n].iter().map(|&i| tex[i * ch + c]).sum::<f64>() / *n as f64
    }

    /// Value and derivatives w.r.t. the face coordinates (sc, tc) for channel `c`.
    fn eval(&self, tex: &[f64], c: usize, ch: usize, s: usize) -> (f64, f64, f64) {
        let t = [0, 1, 2, 3].map(|i| self.tap(tex, i, c, ch));
        let w = self.weights();
        let v = w[0] * t[0] + w[1] * t[1] + w[2] * t[2] + w[3] * t[3];
        let dx = (1.0 - self.fy) * (t[1] - t[0]) + self.fy * (t[3] - t[2]);
        let dy = (1.0 - self.fx) * (t[2] - t[0]) + self.fx * (t[3] - t[1]);
        let k = 0.5 * s as f64;
        (v, dx * k, dy * k)
    }
}

/// The fused sampler. Inputs: `dirs [B, 3, …]`, then (when `levels > 1`) `lod [B, 1, …]`, then the
/// levels `[6, S_i, S_i, C]`. Output `[B, C, …]`.
struct CubeSampleOp {
    levels: usize,
    world_to_env: Mat3,
    /// Whether any level is tracked: only then are the texel gradients computed (the stage-2 loss
    /// samples a constant environment).
    texel_grads: bool,
}

/// Sizes of one call.
pub(crate) struct Dims {
    pub batch: usize,
    pub pixels: usize,
    pub channels: usize,
    pub sizes: Vec<usize>,
}

struct Parsed {
    batch: usize,
    pixels: usize,
    channels: usize,
    sizes: Vec<usize>,
    dirs: Vec<f64>,
    lod: Vec<f64>,
    tex: Vec<Vec<f64>>,
}

impl CubeSampleOp {
    /// Shape and dtype checks (no data read).
    fn dims(&self, inputs: &[&Tensor]) -> Result<Dims> {
        const OP: &str = "cube_sample";
        let d = inputs[0];
        if d.rank() < 2 || d.shape()[1] != 3 {
            return Err(Error::shape(
                OP,
                format!("directions must be [B, 3, …], got {:?}", d.shape()),
            ));
        }
        let (batch, pixels) = (d.shape()[0], d.numel() / (3 * d.shape()[0]).max(1));
        let first_level = if self.levels > 1 { 2 } else { 1 };
        if self.levels > 1 {
            let l = inputs[1];
            let mut want = d.shape().to_vec();
            want[1] = 1;
            if l.shape() != want.as_slice() {
                return Err(Error::shape(
                    OP,
                    format!(
                        "level coordinate must be {want:?} for directions {:?}, got {:?}",
                        d.shape(),
                        l.shape()
                    ),
                ));
            }
        }
        let mut sizes = vec![];
        let mut channels = 0;
        for (i, t) in inputs[first_level..].iter().enumerate() {
            let s = t.shape();
            if s.len() != 4 || s[0] != 6 || s[1] != s[2] || s[1] == 0 || (i > 0 && s[3] != channels)
            {
                return Err(Error::shape(
                    OP,
                    format!("level {i} must be [6, S, S, C] with one C for all levels, got {s:?}"),
                ));
            }
            if t.dtype() != d.dtype() {
                return Err(Error::DTypeMismatch {
                    op: OP,
                    lhs: d.dtype(),
                    rhs: t.dtype(),
                });
            }
            channels = s[3];
            sizes.push(s[1]);
        }
        Ok(Dims {
            batch,
            pixels,
            channels,
            sizes,
        })
    }

    fn parse(&self, inputs: &[&Tensor]) -> Result<Parsed> {
        const OP: &str = "cube_sample";
        let Dims {
            batch,
            pixels,
            channels,
            sizes,
        } = self.dims(inputs)?;
        let first_level = if self.levels > 1 { 2 } else { 1 };
        let lod = if self.levels > 1 {
            inputs[1].to_vec_f64()?
        } else {
            vec![]
        };
        let tex = inputs[first_level..]
            .iter()
            .map(|t| t.to_vec_f64())
            .collect::<Result<Vec<_>>>()?;
        let dirs = inputs[0].to_vec_f64()?;
        for p in 0..batch * pixels {
            let (b, k) = (p / pixels, p % pixels);
            let v = [0, 1, 2].map(|c| dirs[(b * 3 + c) * pixels + k]);
            if !v.iter().all(|x| x.is_finite()) || v == [0.0; 3] {
                return Err(Error::arg(
                    OP,
                    format!("direction {v:?} at batch {b} pixel {k} is zero or not finite"),
                ));
            }
        }
        if let Some(i) = lod.iter().position(|v| !v.is_finite()) {
            return Err(Error::arg(
                OP,
                format!("non-finite level coordinate at element {i}"),
            ));
        }
        Ok(Parsed {
            batch,
            pixels,
            channels,
            sizes,
            dirs,
            lod,
            tex,
        })
    }
}

/// Lookup state of one pixel: env-frame face coordinates and the two levels with their mix.
struct Lookup {
    face: usize,
    sc: f64,
    tc: f64,
    d: [f64; 3],
    l0: usize,
    l1: usize,
    f: f64,
    lod_inside: bool,
}

impl Parsed {
    fn lookup(&self, p: usize, rot: &Mat3) -> Lookup {
        let (b, k) = (p / self.pixels, p % self.pixels);
        let d = mat_vec(
            rot,
            [0, 1, 2].map(|c| self.dirs[(b * 3 + c) * self.pixels + k]),
        );
        let (face, sc, tc) = dir_to_face(d);
        let m = self.sizes.len();
        let (l0, l1, f, lod_inside) = if m == 1 {
            (0, 0, 0.0, false)
        } else {
            let raw = self.lod[p];
            let l = raw.clamp(0.0, (m - 1) as f64);
            let l0 = (l.floor() as usize).min(m - 2);
            (l0, l0 + 1, l - l0 as f64, raw > 0.0 && raw < (m - 1) as f64)
        };
        Lookup {
            face,
            sc,
            tc,
            d,
            l0,
            l1,
            f,
            lod_inside,
        }
    }
}

impl CustomOp for CubeSampleOp {
    fn name(&self) -> &'static str {
        "cube_sample"
    }

    #[cfg(feature = "wgpu")]
    fn wgpu_forward(
        &self,
        d: &lgaa_tensor::wgpu::WgpuDevice,
        inputs: &[&Tensor],
    ) -> Result<Vec<Tensor>> {
        let dm = self.dims(inputs)?;
        Ok(vec![super::gpu::cube_forward(
            d,
            inputs,
            &dm,
            &self.world_to_env,
        )?])
    }

    #[cfg(feature = "wgpu")]
    fn wgpu_backward(
        &self,
        d: &lgaa_tensor::wgpu::WgpuDevice,
        inputs: &[Tensor],
        _outputs: &[Tensor],
        grads: &[Option<Tensor>],
    ) -> Result<Vec<Option<Tensor>>> {
        let Some(g) = &grads[0] else {
            return Ok(vec![None; inputs.len()]);
        };
        let refs: Vec<&Tensor> = inputs.iter().collect();
        let dm = self.dims(&refs)?;
        super::gpu::cube_backward(d, inputs, g, &dm, &self.world_to_env, self.texel_grads)
    }

    fn cpu_forward(&self, inputs: &[&Tensor]) -> Result<Vec<Tensor>> {
        let pz = self.parse(inputs)?;
        let (np, ch) = (pz.pixels, pz.channels);
        let mut out = vec![0.0; pz.batch * ch * np];
        let vals: Vec<Vec<f64>> = (0..pz.batch * np)
            .into_par_iter()
            .map(|p| {
                let lk = pz.lookup(p, &self.world_to_env);
                let fp0 = footprint(lk.face, lk.sc, lk.tc, pz.sizes[lk.l0]);
                let fp1 =
                    (lk.l1 != lk.l0).then(|| footprint(lk.face, lk.sc, lk.tc, pz.sizes[lk.l1]));
                (0..ch)
                    .map(|c| {
                        let v0 = fp0.eval(&pz.tex[lk.l0], c, ch, pz.sizes[lk.l0]).0;
                        match &fp1 {
                            Some(fp1) => {
                                (1.0 - lk.f) * v0
                                    + lk.f * fp1.eval(&pz.tex[lk.l1], c, ch, pz.sizes[lk.l1]).0
                            }
                            None => v0,
                        }
                    })
                    .collect()
            })
            .collect();
        for (p, v) in vals.iter().enumerate() {
            let (b, k) = (p / np, p % np);
            for c in 0..ch {
                out[(b * ch + c) * np + k] = v[c];
            }
        }
        let mut shape = inputs[0].shape().to_vec();
        shape[1] = ch;
        Ok(vec![
            Tensor::from_vec(out, &shape)?.to_dtype(inputs[0].dtype())?
        ])
    }

    fn cpu_backward(
        &self,
        inputs: &[Tensor],
        _outputs: &[Tensor],
        grads: &[Option<Tensor>],
    ) -> Result<Vec<Option<Tensor>>> {
        let n_in = inputs.len();
        let Some(g) = &grads[0] else {
            return Ok(vec![None; n_in]);
        };
        let refs: Vec<&Tensor> = inputs.iter().collect();
        let pz = self.parse(&refs)?;
        let g = g.to_vec_f64()?;
        let (np, ch, m) = (pz.pixels, pz.channels, pz.sizes.len());
        let gout = |p: usize, c: usize| g[((p / np) * ch + c) * np + p % np];
        // Direction and level-coordinate gradients, per pixel in parallel.
        let per_pixel: Vec<([f64; 3], f64)> = (0..pz.batch * np)
            .into_par_iter()
            .map(|p| {
                let lk = pz.lookup(p, &self.world_to_env);
                let mut levels = vec![(lk.l0, 1.0 - lk.f)];
                if lk.l1 != lk.l0 {
                    levels.push((lk.l1, lk.f));
                }
                let (mut g_sc, mut g_tc, mut g_lod) = (0.0, 0.0, 0.0);
                let mut vals = [0.0f64; 2];
                for c in 0..ch {
                    let go = gout(p, c);
                    for (j, &(l, w)) in levels.iter().enumerate() {
                        let fp = footprint(lk.face, lk.sc, lk.tc, pz.sizes[l]);
                        let (v, dsc, dtc) = fp.eval(&pz.tex[l], c, ch, pz.sizes[l]);
                        vals[j] = v;
                        g_sc += go * w * dsc;
                        g_tc += go * w * dtc;
                    }
                    if levels.len() == 2 && lk.lod_inside {
                        g_lod += go * (vals[1] - vals[0]);
                    }
                }
                // sc = a·d[p]/|d[k]|, tc = b·d[q]/|d[k]|.
                let ax = AXES[lk.face];
                let ma = lk.d[ax.k].abs();
                let mut gd = [0.0; 3];
                gd[ax.p] += g_sc * ax.a / ma;
                gd[ax.q] += g_tc * ax.b / ma;
                gd[ax.k] += -(g_sc * lk.sc + g_tc * lk.tc) * ax.sign / ma;
                (mat_t_vec(&self.world_to_env, gd), g_lod)
            })
            .collect();
        let mut gdir = vec![0.0; pz.batch * 3 * np];
        let mut glod = vec![0.0; pz.batch * np];
        for (p, (gd, gl)) in per_pixel.iter().enumerate() {
            let (b, k) = (p / np, p % np);
            for c in 0..3 {
                gdir[(b * 3 + c) * np + k] = gd[c];
            }
            glod[p] = *gl;
        }
        let dt = inputs[0].dtype();
        let mut res = vec![Some(
            Tensor::from_vec(gdir, inputs[0].shape())?.to_dtype(dt)?,
        )];
        if m > 1 {
            res.push(Some(
                Tensor::from_vec(glod, inputs[1].shape())?.to_dtype(dt)?,
            ));
        }
        if !self.texel_grads {
            res.extend(std::iter::repeat_n(None, m));
            return Ok(res);
        }
        // Texel gradients: a sequential scatter, so the sums do not depend on the thread count.
        let mut gtex: Vec<Vec<f64>> = pz.tex.iter().map(|t| vec![0.0; t.len()]).collect();
        for p in 0..pz.batch * np {
            let lk = pz.lookup(p, &self.world_to_env);
            let mut levels = vec![(lk.l0, 1.0 - lk.f)];
            if lk.l1 != lk.l0 {
                levels.push((lk.l1, lk.f));
            }
            for (l, wl) in levels {
                let fp = footprint(lk.face, lk.sc, lk.tc, pz.sizes[l]);
                for (t, w) in fp.weights().into_iter().enumerate() {
                    let (idx, n) = &fp.taps[t];
                    let wt = wl * w / *n as f64;
                    for &i in &idx[..*n] {
                        for c in 0..ch {
                            gtex[l][i * ch + c] += wt * gout(p, c);
                        }
                    }
                }
            }
        }
        let first = n_in - m;
        for (l, gt) in gtex.into_iter().enumerate() {
            res.push(Some(
                Tensor::from_vec(gt, inputs[first + l].shape())?.to_dtype(dt)?,
            ));
        }
        Ok(res)
    }
}

/// Trilinear sample of the cube levels `[6, S_i, S_i, C]` in directions `dirs [B, 3, …]` (world
/// frame, rotated by `world_to_env`) at level coordinate `lod [B, 1, …]` (ignored and may be `None`
/// for a single level). Returns `[B, C, …]`, differentiable in all inputs.
pub fn cube_sample(
    levels: &[Var],
    dirs: &Var,
    lod: Option<&Var>,
    world_to_env: Mat3,
) -> Result<Var> {
    if levels.is_empty() {
        return Err(Error::arg("cube_sample", "no cube levels"));
    }
    let mut inputs: Vec<&Var> = vec![dirs];
    if levels.len() > 1 {
        inputs.push(lod.ok_or_else(|| {
            Error::arg(
                "cube_sample",
                format!("{} levels need a level coordinate", levels.len()),
            )
        })?);
    }
    inputs.extend(levels.iter());
    Ok(apply_custom(
        Arc::new(CubeSampleOp {
            levels: levels.len(),
            world_to_env,
            texel_grads: levels.iter().any(|l| l.is_tracked()),
        }),
        &inputs,
    )?
    .remove(0))
}
