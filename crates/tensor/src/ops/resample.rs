//! Spatial resampling of `[N, C, H, W]`: nearest 2× upsampling and bilinear resizing with torch's
//! `align_corners=False` convention (no antialias), with their backward kernels.

use crate::dtype::FloatElem;
use crate::ops::unary::float_compute;
use crate::{bail_shape, Result, Tensor};
use num_traits::Zero;
use rayon::prelude::*;

fn check_nchw(op: &'static str, what: &str, shape: &[usize]) -> Result<()> {
    if shape.len() != 4 {
        bail_shape!(op, "{what} {shape:?} must be [N, C, H, W]");
    }
    if shape.contains(&0) {
        bail_shape!(op, "zero-sized {what} {shape:?}");
    }
    Ok(())
}

/// Two source taps along one axis and their weights: `value = v[i0]·l0 + v[i1]·l1`.
#[derive(Clone, Copy, Debug)]
struct Taps<T> {
    i0: usize,
    i1: usize,
    l0: T,
    l1: T,
}

/// torch's `align_corners=False` source positions: `src = (dst + ½)·in/out − ½`, clamped at 0;
/// the second tap is clamped to the last pixel. Computed in `T` as torch does for its dtype.
fn linear_taps<T: FloatElem>(len_in: usize, len_out: usize) -> Vec<Taps<T>> {
    let scale = T::cast_f64(len_in as f64) / T::cast_f64(len_out as f64);
    let half = T::cast_f64(0.5);
    (0..len_out)
        .map(|d| {
            let src = (scale * (T::cast_f64(d as f64) + half) - half).max(T::zero());
            let i0 = (src.to_usize().unwrap_or(0)).min(len_in - 1);
            let i1 = if i0 < len_in - 1 { i0 + 1 } else { i0 };
            let l1 = (src - T::cast_f64(i0 as f64)).max(T::zero()).min(T::one());
            Taps {
                i0,
                i1,
                l0: T::one() - l1,
                l1,
            }
        })
        .collect()
}

/// One axis of a separable resampling as a table (the wgpu kernels' input, see
/// shaders/resample.wgsl): destination position `d` reads source positions
/// `src[off[d]..off[d + 1]]` with weights `w[..]`, in that order.
#[cfg(feature = "wgpu")]
#[derive(Clone, Debug, Default)]
pub(crate) struct AxisTaps {
    pub off: Vec<u32>,
    pub src: Vec<u32>,
    pub w: Vec<f32>,
    /// Source length along the axis.
    pub src_len: usize,
}

#[cfg(feature = "wgpu")]
impl AxisTaps {
    fn build(src_len: usize, per_dst: impl Iterator<Item = Vec<(usize, f32)>>) -> AxisTaps {
        let mut t = AxisTaps {
            off: vec![0],
            src_len,
            ..Default::default()
        };
        for taps in per_dst {
            for (s, w) in taps {
                t.src.push(s as u32);
                t.w.push(w);
            }
            t.off.push(t.src.len() as u32);
        }
        t
    }

    /// Destination length.
    pub fn len(&self) -> usize {
        self.off.len() - 1
    }

    /// Unit taps from a source map (`None`: no tap, a zero), e.g. padding.
    pub fn from_sources(src_len: usize, map: &[Option<usize>]) -> AxisTaps {
        AxisTaps::build(
            src_len,
            map.iter()
                .map(|m| m.map(|s| (s, 1.0)).into_iter().collect()),
        )
    }

    /// Nearest 2× upsampling of an axis of `len`.
    pub fn nearest2x(len: usize) -> AxisTaps {
        AxisTaps::build(len, (0..2 * len).map(|d| vec![(d / 2, 1.0)]))
    }

    /// Bilinear taps, exactly those of the CPU kernel.
    pub fn bilinear(len_in: usize, len_out: usize) -> AxisTaps {
        let taps = linear_taps::<f32>(len_in, len_out);
        AxisTaps::build(
            len_in,
            taps.iter().map(|t| vec![(t.i0, t.l0), (t.i1, t.l1)]),
        )
    }

    /// The adjoint table: each source position lists the destinations that read it, in
    /// increasing destination order, with the same weights.
    pub fn transpose(&self) -> AxisTaps {
        let mut per: Vec<Vec<(usize, f32)>> = vec![vec![]; self.src_len];
        for d in 0..self.len() {
            for k in self.off[d] as usize..self.off[d + 1] as usize {
                per[self.src[k] as usize].push((d, self.w[k]));
            }
        }
        AxisTaps::build(self.len(), per.into_iter())
    }
}

impl Tensor {
    /// torch `interpolate(x, scale_factor=2, mode="nearest")` on `[N, C, H, W]`.
    pub fn upsample_nearest2x(&self) -> Result<Tensor> {
        let op = "upsample_nearest2x";
        check_nchw(op, "input", self.shape())?;
        self.device().backend().upsample_nearest2x(self)
    }

    /// torch `interpolate(x, size=(out_h, out_w), mode="bilinear", align_corners=False)` on
    /// `[N, C, H, W]` (no antialias).
    pub fn resize_bilinear(&self, out_h: usize, out_w: usize) -> Result<Tensor> {
        let op = "resize_bilinear";
        check_nchw(op, "input", self.shape())?;
        if out_h == 0 || out_w == 0 {
            bail_shape!(
                op,
                "output size ({out_h}, {out_w}) must be positive (input {:?})",
                self.shape()
            );
        }
        self.device().backend().resize_bilinear(self, out_h, out_w)
    }
}

/// Gradient of [`Tensor::upsample_nearest2x`]: the sum of each 2×2 block of `grad_out`
/// (`[N, C, 2H, 2W]` → `[N, C, H, W]`).
pub fn upsample_nearest2x_backward(grad_out: &Tensor) -> Result<Tensor> {
    let op = "upsample_nearest2x_backward";
    check_nchw(op, "grad_out", grad_out.shape())?;
    let s = grad_out.shape();
    if s[2] % 2 != 0 || s[3] % 2 != 0 {
        bail_shape!(op, "grad_out {s:?} must have even height and width");
    }
    grad_out
        .device()
        .backend()
        .upsample_nearest2x_backward(grad_out)
}

/// Gradient of [`Tensor::resize_bilinear`] back to an input of shape `input_shape`: each output
/// gradient is spread over its four source pixels with the forward weights.
pub fn resize_bilinear_backward(input_shape: &[usize], grad_out: &Tensor) -> Result<Tensor> {
    let op = "resize_bilinear_backward";
    check_nchw(op, "input", input_shape)?;
    check_nchw(op, "grad_out", grad_out.shape())?;
    let s = grad_out.shape();
    if s[..2] != input_shape[..2] {
        bail_shape!(
            op,
            "grad_out {s:?} and input {input_shape:?} differ in batch or channels"
        );
    }
    grad_out
        .device()
        .backend()
        .resize_bilinear_backward(input_shape, grad_out)
}

/// The CPU kernel of [`Tensor::upsample_nearest2x`].
pub(crate) fn upsample_nearest2x_cpu(t: &Tensor) -> Result<Tensor> {
    let op = "upsample_nearest2x";
    let (h, w) = (t.shape()[2], t.shape()[3]);
    let out = crate::with_dtype!(t.dtype(), T => {
        let x = t.cpu_data::<T>(op)?;
        let mut y = vec![T::default(); x.len() * 4];
        y.par_chunks_mut(4 * h * w).zip(x.par_chunks(h * w)).for_each(|(yp, xp)| {
            for (r, row) in yp.chunks_mut(2 * w).enumerate() {
                let src = &xp[(r / 2) * w..][..w];
                row.iter_mut().enumerate().for_each(|(c, v)| *v = src[c / 2]);
            }
        });
        Tensor::from_vec(y, &[t.shape()[0], t.shape()[1], 2 * h, 2 * w])?
    });
    Ok(out)
}

/// The CPU kernel of [`Tensor::resize_bilinear`].
pub(crate) fn resize_bilinear_cpu(t: &Tensor, out_h: usize, out_w: usize) -> Result<Tensor> {
    let op = "resize_bilinear";
    let (h, w) = (t.shape()[2], t.shape()[3]);
    let (x, dt) = float_compute(op, t)?;
    let out = float_dispatch!(op, x.dtype(), T => {
        let (th, tw) = (linear_taps::<T>(h, out_h), linear_taps::<T>(w, out_w));
        let xd = x.cpu_data::<T>(op)?;
        let mut y = vec![T::zero(); xd.len() / (h * w) * out_h * out_w];
        y.par_chunks_mut(out_h * out_w).zip(xd.par_chunks(h * w)).for_each(|(yp, xp)| {
            for (row, a) in yp.chunks_mut(out_w).zip(&th) {
                let (r0, r1) = (&xp[a.i0 * w..][..w], &xp[a.i1 * w..][..w]);
                for (v, b) in row.iter_mut().zip(&tw) {
                    // torch's order: interpolate along W within each source row, then along H.
                    let top = r0[b.i0] * b.l0 + r0[b.i1] * b.l1;
                    let bottom = r1[b.i0] * b.l0 + r1[b.i1] * b.l1;
                    *v = top * a.l0 + bottom * a.l1;
                }
            }
        });
        Tensor::from_vec(y, &[t.shape()[0], t.shape()[1], out_h, out_w])?
    });
    out.to_dtype(dt)
}

/// The CPU kernel of [`upsample_nearest2x_backward`].
pub(crate) fn upsample_nearest2x_backward_cpu(grad_out: &Tensor) -> Result<Tensor> {
    let op = "upsample_nearest2x_backward";
    let s = grad_out.shape();
    let (h, w) = (s[2] / 2, s[3] / 2);
    let (g, dt) = float_compute(op, grad_out)?;
    let out = float_dispatch!(op, g.dtype(), T => {
        let gd = g.cpu_data::<T>(op)?;
        let mut dx = vec![T::zero(); gd.len() / 4];
        dx.par_chunks_mut(h * w).zip(gd.par_chunks(4 * h * w)).for_each(|(dp, gp)| {
            for (r, row) in dp.chunks_mut(w).enumerate() {
                let (a, b) = (&gp[2 * r * 2 * w..][..2 * w], &gp[(2 * r + 1) * 2 * w..][..2 * w]);
                for (c, v) in row.iter_mut().enumerate() {
                    *v = (a[2 * c] + a[2 * c + 1]) + (b[2 * c] + b[2 * c + 1]);
                }
            }
        });
        Tensor::from_vec(dx, &[s[0], s[1], h, w])?
    });
    out.to_dtype(dt)
}

/// The CPU kernel of [`resize_bilinear_backward`].
pub(crate) fn resize_bilinear_backward_cpu(
    input_shape: &[usize],
    grad_out: &Tensor,
) -> Result<Tensor> {
    let op = "resize_bilinear_backward";
    let s = grad_out.shape();
    let (h, w, oh, ow) = (input_shape[2], input_shape[3], s[2], s[3]);
    let (g, dt) = float_compute(op, grad_out)?;
    let out = float_dispatch!(op, g.dtype(), T => {
        let (th, tw) = (linear_taps::<T>(h, oh), linear_taps::<T>(w, ow));
        let gd = g.cpu_data::<T>(op)?;
        let mut dx = vec![T::zero(); gd.len() / (oh * ow) * h * w];
        dx.par_chunks_mut(h * w).zip(gd.par_chunks(oh * ow)).for_each(|(dp, gp)| {
            for (row, a) in gp.chunks(ow).zip(&th) {
                for (&v, b) in row.iter().zip(&tw) {
                    let (top, bottom) = (v * a.l0, v * a.l1);
                    dp[a.i0 * w + b.i0] += top * b.l0;
                    dp[a.i0 * w + b.i1] += top * b.l1;
                    dp[a.i1 * w + b.i0] += bottom * b.l0;
                    dp[a.i1 * w + b.i1] += bottom * b.l1;
                }
            }
        });
        Tensor::from_vec(dx, input_shape)?
    });
    out.to_dtype(dt)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::test_util::{assert_close, check_grad, dot, rand_vec, t64};
    use crate::DType;

    /// Bilinear resize written from torch's definition in f64: source coordinate
    /// `(d + 0.5)·in/out − 0.5` clamped to `[0, in − 1]`, blend of the two neighbours.
    fn naive_bilinear(x: &[f64], s: [usize; 4], oh: usize, ow: usize) -> Vec<f64> {
        let [n, c, h, w] = s;
        let coord = |d: usize, len_in: usize, len_out: usize| {
            let src = ((d as f64 + 0.5) * len_in as f64 / len_out as f64 - 0.5).max(0.0);
            let i0 = (src.floor() as usize).min(len_in - 1);
            let i1 = (i0 + 1).min(len_in - 1);
            (i0, i1, src - i0 as f64)
        };
        let mut out = Vec::with_capacity(n * c * oh * ow);
        for pl in 0..n * c {
            for y in 0..oh {
                let (y0, y1, fy) = coord(y, h, oh);
                for xo in 0..ow {
                    let (x0, x1, fx) = coord(xo, w, ow);
                    let at = |r: usize, q: usize| x[(pl * h + r) * w + q];
                    let top = at(y0, x0) * (1.0 - fx) + at(y0, x1) * fx;
                    let bot = at(y1, x0) * (1.0 - fx) + at(y1, x1) * fx;
                    out.push(top * (1.0 - fy) + bot * fy);
                }
            }
        }
        out
    }

    #[test]
    fn upsample_nearest2x_repeats_each_pixel_and_its_gradient_sums_blocks() {
        let s = [2, 3, 4, 5];
        let x = rand_vec(1, 120);
        // A permuted view exercises the strided read.
        let v = t64(&x, &[2, 4, 3, 5]).permute(&[0, 2, 1, 3]).unwrap();
        let xv = v.contiguous().unwrap().to_vec_f64().unwrap();
        let y = v.upsample_nearest2x().unwrap();
        assert_eq!(y.shape(), [2, 3, 8, 10]);
        let want: Vec<f64> = (0..y.numel())
            .map(|i| {
                let (pl, r, c) = (i / 80, (i / 10) % 8, i % 10);
                xv[(pl * 4 + r / 2) * 5 + c / 2]
            })
            .collect();
        assert_close(
            "upsample_nearest2x",
            &y.to_vec_f64().unwrap(),
            &want,
            0.0,
            0.0,
        );
        let up = rand_vec(2, y.numel());
        let dx = upsample_nearest2x_backward(&t64(&up, y.shape()))
            .unwrap()
            .to_vec_f64()
            .unwrap();
        check_grad("upsample_nearest2x dx", &x, &dx, |v| {
            dot(&t64(v, &s).upsample_nearest2x().unwrap(), &up)
        });
        let y16 = t64(&x, &s)
            .to_dtype(DType::F16)
            .unwrap()
            .upsample_nearest2x()
            .unwrap();
        assert_eq!(y16.dtype(), DType::F16);
    }

    #[test]
    fn resize_bilinear_matches_torch_definition() {
        let s = [2, 2, 6, 7];
        let x = rand_vec(3, 168);
        for (oh, ow) in [(7, 9), (3, 4), (16, 5), (6, 7), (1, 1), (12, 14)] {
            let got = t64(&x, &s).resize_bilinear(oh, ow).unwrap();
            assert_eq!(got.shape(), [2, 2, oh, ow]);
            let want = naive_bilinear(&x, s, oh, ow);
            assert_close(
                &format!("resize_bilinear {oh}x{ow}"),
                &got.to_vec_f64().unwrap(),
                &want,
                1e-14,
                1e-14,
            );
            let g32 = t64(&x, &s)
                .to_dtype(DType::F32)
                .unwrap()
                .resize_bilinear(oh, ow)
                .unwrap();
            assert_close(
                &format!("resize_bilinear f32 {oh}x{ow}"),
                &g32.to_vec_f64().unwrap(),
                &want,
                1e-5,
                1e-5,
            );
        }
        // Same size is the identity.
        assert_close(
            "resize to same size",
            &t64(&x, &s)
                .resize_bilinear(6, 7)
                .unwrap()
                .to_vec_f64()
                .unwrap(),
            &x,
            0.0,
            0.0,
        );
    }

    #[test]
    fn resize_bilinear_backward_matches_finite_differences() {
        let s = [1, 2, 4, 5];
        let x = rand_vec(4, 40);
        for (oh, ow) in [(7, 9), (3, 2), (8, 10), (1, 6)] {
            let up = rand_vec(5, 2 * oh * ow);
            let dx = resize_bilinear_backward(&s, &t64(&up, &[1, 2, oh, ow]))
                .unwrap()
                .to_vec_f64()
                .unwrap();
            check_grad(&format!("resize_bilinear {oh}x{ow} dx"), &x, &dx, |v| {
                dot(&t64(v, &s).resize_bilinear(oh, ow).unwrap(), &up)
            });
        }
    }

    #[test]
    fn bad_resample_arguments_are_errors() {
        let x = Tensor::zeros(&[1, 2, 5], DType::F32, &crate::Device::Cpu).unwrap();
        assert!(x
            .upsample_nearest2x()
            .unwrap_err()
            .to_string()
            .contains("upsample_nearest2x"));
        let x = Tensor::zeros(&[1, 2, 5, 5], DType::F32, &crate::Device::Cpu).unwrap();
        assert!(x
            .resize_bilinear(0, 3)
            .unwrap_err()
            .to_string()
            .contains("positive"));
        assert!(upsample_nearest2x_backward(&x)
            .unwrap_err()
            .to_string()
            .contains("even"));
        let g = Tensor::zeros(&[1, 3, 4, 4], DType::F32, &crate::Device::Cpu).unwrap();
        assert!(resize_bilinear_backward(&[1, 2, 5, 5], &g)
            .unwrap_err()
            .to_string()
            .contains("channels"));
    }
}
