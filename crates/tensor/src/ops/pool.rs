//! 2-D max and average pooling over the last two dims of `[N, C, H, W]`, torch semantics
//! (`ceil_mode=False`, no dilation), with their backward kernels.
//!
//! Max pooling recomputes the argmax in the backward pass instead of saving indices: the window
//! scan is cheap next to the memory an index tensor would hold. Ties go to the first maximum in
//! window order (row-major), and NaN wins over numbers, as torch's CPU kernel.

use crate::dtype::FloatElem;
use crate::ops::unary::float_compute;
use crate::{bail_shape, Result, Tensor};
use num_traits::Zero;
use rayon::prelude::*;

/// `(height, width)` pairs of torch `max_pool2d` / `avg_pool2d`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Pool2dParams {
    pub kernel: (usize, usize),
    pub stride: (usize, usize),
    pub padding: (usize, usize),
}

impl Pool2dParams {
    /// Non-overlapping `k×k` windows (stride = kernel, no padding): torch's default stride.
    pub fn square(k: usize) -> Self {
        Pool2dParams {
            kernel: (k, k),
            stride: (k, k),
            padding: (0, 0),
        }
    }
}

#[derive(Clone, Copy, Debug)]
pub(crate) struct PoolGeom {
    h: usize,
    w: usize,
    pub(crate) oh: usize,
    pub(crate) ow: usize,
    p: Pool2dParams,
}

impl PoolGeom {
    /// Window rows (and columns) of output row `y` (column `x`) in padded coordinates, before
    /// clipping to the image: `start .. start + kernel` shifted by `-padding`.
    #[inline]
    fn window(&self, y: usize, x: usize) -> Window {
        let (ph, pw) = self.p.padding;
        let hs = (y * self.p.stride.0) as isize - ph as isize;
        let ws = (x * self.p.stride.1) as isize - pw as isize;
        let he = (hs + self.p.kernel.0 as isize).min((self.h + ph) as isize);
        let we = (ws + self.p.kernel.1 as isize).min((self.w + pw) as isize);
        // torch's `count_include_pad` divisor counts padding but not positions past it.
        let padded = ((he - hs) * (we - ws)) as usize;
        let clip = |v: isize, hi: usize| v.clamp(0, hi as isize) as usize;
        Window {
            h0: clip(hs, self.h),
            h1: clip(he, self.h),
            w0: clip(ws, self.w),
            w1: clip(we, self.w),
            padded,
        }
    }
}

#[derive(Clone, Copy, Debug)]
struct Window {
    h0: usize,
    h1: usize,
    w0: usize,
    w1: usize,
    padded: usize,
}

pub(crate) fn pool_geom(op: &'static str, shape: &[usize], p: Pool2dParams) -> Result<PoolGeom> {
    if shape.len() != 4 {
        bail_shape!(op, "input {shape:?} must be [N, C, H, W]");
    }
    if shape.contains(&0) {
        bail_shape!(op, "zero-sized input {shape:?}");
    }
    let (k, s, pad) = (p.kernel, p.stride, p.padding);
    if k.0 == 0 || k.1 == 0 || s.0 == 0 || s.1 == 0 {
        crate::bail_arg!(op, "kernel {k:?} and stride {s:?} must be positive");
    }
    // torch: "pad should be at most half of effective kernel size".
    if 2 * pad.0 > k.0 || 2 * pad.1 > k.1 {
        crate::bail_arg!(op, "padding {pad:?} must be at most half the kernel {k:?}");
    }
    let (h, w) = (shape[2], shape[3]);
    if h + 2 * pad.0 < k.0 || w + 2 * pad.1 < k.1 {
        bail_shape!(
            op,
            "kernel {k:?} is larger than the padded input {:?} (input {shape:?}, padding {pad:?})",
            (h + 2 * pad.0, w + 2 * pad.1)
        );
    }
    let (oh, ow) = (
        (h + 2 * pad.0 - k.0) / s.0 + 1,
        (w + 2 * pad.1 - k.1) / s.1 + 1,
    );
    Ok(PoolGeom { h, w, oh, ow, p })
}

/// The first maximum of the window (NaN wins) as `(value, index in the plane)`; torch starts
/// from the first in-image position with value −∞.
#[inline]
fn window_max<T: FloatElem>(plane: &[T], g: &PoolGeom, win: Window) -> (T, usize) {
    let (mut m, mut at) = (T::neg_infinity(), win.h0 * g.w + win.w0);
    for ih in win.h0..win.h1 {
        for iw in win.w0..win.w1 {
            let v = plane[ih * g.w + iw];
            if v > m || v.is_nan() {
                m = v;
                at = ih * g.w + iw;
            }
        }
    }
    (m, at)
}

/// Applies `f(input plane, output plane)` to each `(n, c)` plane in parallel.
fn per_plane<T: Send + Sync, U: Send + Default + Clone>(
    x: &[T],
    in_plane: usize,
    out_plane: usize,
    f: impl Fn(&[T], &mut [U]) + Sync,
) -> Vec<U> {
    let mut out = vec![U::default(); x.len() / in_plane * out_plane];
    out.par_chunks_mut(out_plane)
        .zip(x.par_chunks(in_plane))
        .for_each(|(o, i)| f(i, o));
    out
}

fn check_grad_out(op: &'static str, g: &PoolGeom, shape: &[usize], grad: &Tensor) -> Result<()> {
    let want = [shape[0], shape[1], g.oh, g.ow];
    if grad.shape() != want {
        bail_shape!(
            op,
            "grad_out {:?} must be the output shape {want:?} (input {shape:?})",
            grad.shape()
        );
    }
    Ok(())
}

impl Tensor {
    /// torch `max_pool2d(x, kernel, stride, padding)`: `[N, C, H, W] → [N, C, OH, OW]`,
    /// `OH = ⌊(H + 2·pad − k) / stride⌋ + 1`; padding never wins the max.
    pub fn max_pool2d(&self, p: Pool2dParams) -> Result<Tensor> {
        pool_geom("max_pool2d", self.shape(), p)?;
        self.device().backend().max_pool2d(self, p)
    }

    /// torch `avg_pool2d(x, kernel, stride, padding, count_include_pad=…)` (no `ceil_mode`, no
    /// divisor override). With `count_include_pad` the divisor counts the padding inside the
    /// window; without it, only the positions inside the image.
    pub fn avg_pool2d(&self, p: Pool2dParams, count_include_pad: bool) -> Result<Tensor> {
        pool_geom("avg_pool2d", self.shape(), p)?;
        self.device()
            .backend()
            .avg_pool2d(self, p, count_include_pad)
    }
}

fn avg_divisor<T: FloatElem>(win: Window, count_include_pad: bool) -> T {
    let n = if count_include_pad {
        win.padded
    } else {
        (win.h1 - win.h0) * (win.w1 - win.w0)
    };
    T::cast_f64(n as f64)
}

/// Gradient of [`Tensor::max_pool2d`]: each output gradient goes to the first maximum of its
/// window (recomputed from `x`); overlapping windows add up.
pub fn max_pool2d_backward(x: &Tensor, grad_out: &Tensor, p: Pool2dParams) -> Result<Tensor> {
    let op = "max_pool2d_backward";
    let g = pool_geom(op, x.shape(), p)?;
    check_grad_out(op, &g, x.shape(), grad_out)?;
    crate::backend::dispatch(op, &[x, grad_out])?.max_pool2d_backward(x, grad_out, p)
}

/// Gradient of [`Tensor::avg_pool2d`] for an input of shape `input_shape`: each output gradient
/// spreads evenly (by the forward divisor) over the in-image part of its window.
pub fn avg_pool2d_backward(
    input_shape: &[usize],
    grad_out: &Tensor,
    p: Pool2dParams,
    count_include_pad: bool,
) -> Result<Tensor> {
    let op = "avg_pool2d_backward";
    let g = pool_geom(op, input_shape, p)?;
    check_grad_out(op, &g, input_shape, grad_out)?;
    grad_out
        .device()
        .backend()
        .avg_pool2d_backward(input_shape, grad_out, p, count_include_pad)
}

/// The CPU kernel of [`Tensor::max_pool2d`].
pub(crate) fn max_pool2d_cpu(t: &Tensor, p: Pool2dParams) -> Result<Tensor> {
    let op = "max_pool2d";
    let g = pool_geom(op, t.shape(), p)?;
    let (x, dt) = float_compute(op, t)?;
    let out = float_dispatch!(op, x.dtype(), T => {
        let y = per_plane(&x.cpu_data::<T>(op)?, g.h * g.w, g.oh * g.ow, |xp, yp: &mut [T]| {
            for y in 0..g.oh {
                for xo in 0..g.ow {
                    yp[y * g.ow + xo] = window_max(xp, &g, g.window(y, xo)).0;
                }
            }
        });
        Tensor::from_vec(y, &[t.shape()[0], t.shape()[1], g.oh, g.ow])?
    });
    out.to_dtype(dt)
}

/// The CPU kernel of [`Tensor::avg_pool2d`].
pub(crate) fn avg_pool2d_cpu(
    t: &Tensor,
    p: Pool2dParams,
    count_include_pad: bool,
) -> Result<Tensor> {
    let op = "avg_pool2d";
    let g = pool_geom(op, t.shape(), p)?;
    let (x, dt) = float_compute(op, t)?;
    let out = float_dispatch!(op, x.dtype(), T => {
        let y = per_plane(&x.cpu_data::<T>(op)?, g.h * g.w, g.oh * g.ow, |xp, yp: &mut [T]| {
            for y in 0..g.oh {
                for xo in 0..g.ow {
                    let win = g.window(y, xo);
                    let mut s = T::zero();
                    for ih in win.h0..win.h1 {
                        xp[ih * g.w + win.w0..ih * g.w + win.w1].iter().for_each(|&v| s += v);
                    }
                    yp[y * g.ow + xo] = s / avg_divisor::<T>(win, count_include_pad);
                }
            }
        });
        Tensor::from_vec(y, &[t.shape()[0], t.shape()[1], g.oh, g.ow])?
    });
    out.to_dtype(dt)
}

/// The CPU kernel of [`max_pool2d_backward`].
pub(crate) fn max_pool2d_backward_cpu(
    x: &Tensor,
    grad_out: &Tensor,
    p: Pool2dParams,
) -> Result<Tensor> {
    let op = "max_pool2d_backward";
    let g = pool_geom(op, x.shape(), p)?;
    let (xc, dt) = float_compute(op, x)?;
    let gy = grad_out.to_dtype(xc.dtype())?;
    let out = float_dispatch!(op, xc.dtype(), T => {
        let (xd, gd) = (xc.cpu_data::<T>(op)?, gy.cpu_data::<T>(op)?);
        let mut dx = vec![T::zero(); xd.len()];
        let (ip, opl) = (g.h * g.w, g.oh * g.ow);
        dx.par_chunks_mut(ip).zip(xd.par_chunks(ip).zip(gd.par_chunks(opl))).for_each(|(dxp, (xp, gp))| {
            for y in 0..g.oh {
                for xo in 0..g.ow {
                    let (_, at) = window_max(xp, &g, g.window(y, xo));
                    dxp[at] += gp[y * g.ow + xo];
                }
            }
        });
        Tensor::from_vec(dx, x.shape())?
    });
    out.to_dtype(dt)
}

/// The CPU kernel of [`avg_pool2d_backward`].
pub(crate) fn avg_pool2d_backward_cpu(
    input_shape: &[usize],
    grad_out: &Tensor,
    p: Pool2dParams,
    count_include_pad: bool,
) -> Result<Tensor> {
    let op = "avg_pool2d_backward";
    let g = pool_geom(op, input_shape, p)?;
    let (gy, dt) = float_compute(op, grad_out)?;
    let out = float_dispatch!(op, gy.dtype(), T => {
        let dx = per_plane(&gy.cpu_data::<T>(op)?, g.oh * g.ow, g.h * g.w, |gp, dxp: &mut [T]| {
            for y in 0..g.oh {
                for xo in 0..g.ow {
                    let win = g.window(y, xo);
                    let v = gp[y * g.ow + xo] / avg_divisor::<T>(win, count_include_pad);
                    for ih in win.h0..win.h1 {
                        dxp[ih * g.w + win.w0..ih * g.w + win.w1].iter_mut().for_each(|d| *d += v);
                    }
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

    fn pp(k: usize, s: usize, p: usize) -> Pool2dParams {
        Pool2dParams {
            kernel: (k, k),
            stride: (s, s),
            padding: (p, p),
        }
    }

    /// Direct pooling over padded windows in f64: `max` or the average with torch's divisors.
    /// Returns the output and, for max, the flat input index of each window's first maximum.
    fn naive(
        x: &[f64],
        s: [usize; 4],
        p: Pool2dParams,
        avg: Option<bool>,
    ) -> (Vec<f64>, Vec<usize>) {
        let [n, c, h, w] = s;
        let (kh, kw) = p.kernel;
        let oh = (h + 2 * p.padding.0 - kh) / p.stride.0 + 1;
        let ow = (w + 2 * p.padding.1 - kw) / p.stride.1 + 1;
        let (mut out, mut arg) = (vec![], vec![]);
        for pl in 0..n * c {
            for y in 0..oh {
                for xo in 0..ow {
                    let (mut m, mut at, mut sum, mut cnt, mut padded) =
                        (f64::NEG_INFINITY, usize::MAX, 0.0, 0, 0);
                    for ki in 0..kh {
                        for kj in 0..kw {
                            let ih = (y * p.stride.0 + ki) as isize - p.padding.0 as isize;
                            let iw = (xo * p.stride.1 + kj) as isize - p.padding.1 as isize;
                            if ih < (h + p.padding.0) as isize && iw < (w + p.padding.1) as isize {
                                padded += 1;
                            }
                            if ih < 0 || iw < 0 || ih >= h as isize || iw >= w as isize {
                                continue;
                            }
                            let i = (pl * h + ih as usize) * w + iw as usize;
                            if at == usize::MAX || x[i] > m {
                                m = x[i];
                                at = i;
                            }
                            sum += x[i];
                            cnt += 1;
                        }
                    }
                    out.push(match avg {
                        None => m,
                        Some(true) => sum / padded as f64,
                        Some(false) => sum / cnt as f64,
                    });
                    arg.push(at);
                }
            }
        }
        (out, arg)
    }

    fn cases() -> Vec<([usize; 4], Pool2dParams)> {
        vec![
            ([2, 3, 9, 10], pp(3, 2, 1)),
            ([2, 3, 9, 10], pp(2, 2, 0)),
            (
                [1, 2, 7, 5],
                Pool2dParams {
                    kernel: (3, 2),
                    stride: (1, 3),
                    padding: (1, 1),
                },
            ),
            ([1, 1, 4, 4], pp(4, 1, 2)),
            ([3, 1, 5, 6], pp(1, 1, 0)),
        ]
    }

    #[test]
    fn pooling_matches_direct_windows() {
        for (i, (s, p)) in cases().into_iter().enumerate() {
            let x = rand_vec(i as u64, s.iter().product());
            let t = t64(&x, &s);
            let name = format!("case {i} {s:?} {p:?}");
            assert_close(
                &format!("max_pool2d {name}"),
                &t.max_pool2d(p).unwrap().to_vec_f64().unwrap(),
                &naive(&x, s, p, None).0,
                0.0,
                0.0,
            );
            for cip in [true, false] {
                let got = t.avg_pool2d(p, cip).unwrap().to_vec_f64().unwrap();
                assert_close(
                    &format!("avg_pool2d cip={cip} {name}"),
                    &got,
                    &naive(&x, s, p, Some(cip)).0,
                    1e-14,
                    1e-14,
                );
            }
            // f32 and a permuted (non-contiguous) view.
            let v = t64(&x, &[s[0], s[2], s[1], s[3]])
                .permute(&[0, 2, 1, 3])
                .unwrap();
            let xv = v.contiguous().unwrap().to_vec_f64().unwrap();
            let got = v.to_dtype(DType::F32).unwrap().max_pool2d(p).unwrap();
            assert_eq!(got.dtype(), DType::F32);
            assert_close(
                &format!("max_pool2d f32 view {name}"),
                &got.to_vec_f64().unwrap(),
                &naive(&xv, s, p, None).0,
                1e-6,
                1e-6,
            );
        }
    }

    #[test]
    fn max_pool2d_gradient_goes_to_the_first_maximum() {
        // Ties: all-equal input routes each window's gradient to its first (top-left) element.
        let s = [1, 1, 4, 4];
        let x = t64(&[1.0; 16], &s);
        let p = pp(2, 1, 0);
        let g = t64(&[1.0; 9], &[1, 1, 3, 3]);
        let dx = max_pool2d_backward(&x, &g, p)
            .unwrap()
            .to_vec_f64()
            .unwrap();
        let (_, arg) = naive(&[1.0; 16], s, p, None);
        let mut want = vec![0.0; 16];
        arg.iter().for_each(|&a| want[a] += 1.0);
        assert_close("max_pool2d tie routing", &dx, &want, 0.0, 0.0);
        assert_eq!(dx[0], 1.0);
    }

    #[test]
    fn pooling_backward_matches_finite_differences() {
        for (i, (s, p)) in cases().into_iter().enumerate() {
            let x = rand_vec(50 + i as u64, s.iter().product());
            let t = t64(&x, &s);
            let y = t.max_pool2d(p).unwrap();
            let up = rand_vec(60 + i as u64, y.numel());
            let gy = t64(&up, y.shape());
            let name = format!("case {i} {s:?} {p:?}");
            let dx = max_pool2d_backward(&t, &gy, p)
                .unwrap()
                .to_vec_f64()
                .unwrap();
            check_grad(&format!("max_pool2d dx {name}"), &x, &dx, |v| {
                dot(&t64(v, &s).max_pool2d(p).unwrap(), &up)
            });
            for cip in [true, false] {
                let dx = avg_pool2d_backward(&s, &gy, p, cip)
                    .unwrap()
                    .to_vec_f64()
                    .unwrap();
                check_grad(&format!("avg_pool2d cip={cip} dx {name}"), &x, &dx, |v| {
                    dot(&t64(v, &s).avg_pool2d(p, cip).unwrap(), &up)
                });
            }
        }
    }

    #[test]
    fn bad_pooling_arguments_are_errors() {
        let x = Tensor::zeros(&[1, 2, 5, 5], DType::F32, &crate::Device::Cpu).unwrap();
        let err = |r: Result<Tensor>| r.unwrap_err().to_string();
        assert!(
            err(x.reshape(&[2, 5, 5]).unwrap().max_pool2d(pp(2, 2, 0))).contains("[N, C, H, W]")
        );
        assert!(err(x.max_pool2d(pp(6, 1, 0))).contains("larger than the padded input"));
        assert!(err(x.avg_pool2d(pp(3, 1, 2), true)).contains("half the kernel"));
        assert!(err(x.max_pool2d(pp(2, 0, 0))).contains("stride"));
        assert!(err(
            Tensor::zeros(&[1, 0, 5, 5], DType::F32, &crate::Device::Cpu)
                .unwrap()
                .max_pool2d(pp(2, 2, 0))
        )
        .contains("zero-sized"));
        let g = Tensor::zeros(&[1, 2, 3, 3], DType::F32, &crate::Device::Cpu).unwrap();
        assert!(max_pool2d_backward(&x, &g, pp(2, 2, 0))
            .unwrap_err()
            .to_string()
            .contains("grad_out"));
        assert!(avg_pool2d_backward(&[1, 2, 5, 5], &g, pp(2, 2, 0), true)
            .unwrap_err()
            .to_string()
            .contains("grad_out"));
    }
}
