//! Padding of the last two dims of any-rank tensor (torch `F.pad(x, (left, right, top, bottom),
//! mode)` with modes `constant` (zero), `reflect` and `replicate`), with its backward kernel.

use crate::ops::unary::float_compute;
use crate::{bail_shape, Result, Tensor};
use num_traits::Zero;
use rayon::prelude::*;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PadMode {
    /// Zeros outside (torch `constant` with value 0).
    Zero,
    /// Mirror without repeating the edge (torch `reflect`, "reflect-101": `a b c | b a`).
    Reflect,
    /// Repeat the edge (torch `replicate`).
    Replicate,
}

/// Padding amounts in torch's order for the last two dims: `(left, right, top, bottom)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Pad2d {
    pub left: usize,
    pub right: usize,
    pub top: usize,
    pub bottom: usize,
}

/// For each output position along an axis of input length `len`, the input position it copies
/// (`None`: a zero).
pub(crate) fn source_index(
    len: usize,
    before: usize,
    after: usize,
    mode: PadMode,
) -> Vec<Option<usize>> {
    (0..before + len + after)
        .map(|o| {
            let i = o as isize - before as isize;
            let last = len as isize - 1;
            let j = match mode {
                PadMode::Zero => i,
                PadMode::Reflect => {
                    if i < 0 {
                        -i
                    } else if i > last {
                        2 * last - i
                    } else {
                        i
                    }
                }
                PadMode::Replicate => i.clamp(0, last),
            };
            (0..len as isize).contains(&j).then_some(j as usize)
        })
        .collect()
}

fn check(op: &'static str, shape: &[usize], p: Pad2d, mode: PadMode) -> Result<(usize, usize)> {
    if shape.len() < 2 {
        bail_shape!(
            op,
            "input {shape:?} needs at least 2 dims (pads the last two)"
        );
    }
    if shape.contains(&0) {
        bail_shape!(op, "zero-sized input {shape:?}");
    }
    let (h, w) = (shape[shape.len() - 2], shape[shape.len() - 1]);
    // torch: reflect padding must be smaller than the dimension it reflects.
    if mode == PadMode::Reflect && (p.left >= w || p.right >= w || p.top >= h || p.bottom >= h) {
        bail_shape!(op, "reflect padding {p:?} must be smaller than the padded dims (height {h}, width {w}) of input {shape:?}");
    }
    Ok((h, w))
}

impl Tensor {
    /// torch `F.pad(x, (left, right, top, bottom), mode)` on the last two dims (any dtype: the
    /// values are copied).
    pub fn pad2d(
        &self,
        left: usize,
        right: usize,
        top: usize,
        bottom: usize,
        mode: PadMode,
    ) -> Result<Tensor> {
        let op = "pad2d";
        let p = Pad2d {
            left,
            right,
            top,
            bottom,
        };
        check(op, self.shape(), p, mode)?;
        self.device()
            .backend()
            .pad2d(self, [left, right, top, bottom], mode)
    }
}

/// Gradient of [`Tensor::pad2d`]: each input position receives the sum of the output gradients
/// that copied it (a crop for zero padding).
pub fn pad2d_backward(
    grad_out: &Tensor,
    left: usize,
    right: usize,
    top: usize,
    bottom: usize,
    mode: PadMode,
) -> Result<Tensor> {
    let op = "pad2d_backward";
    let s = grad_out.shape();
    if s.len() < 2 {
        bail_shape!(op, "grad_out {s:?} needs at least 2 dims");
    }
    let (oh, ow) = (s[s.len() - 2], s[s.len() - 1]);
    if oh <= top + bottom || ow <= left + right {
        bail_shape!(
            op,
            "grad_out {s:?} is not larger than the padding ({left}, {right}, {top}, {bottom})"
        );
    }
    let (h, w) = (oh - top - bottom, ow - left - right);
    let mut shape = s.to_vec();
    let r = shape.len();
    (shape[r - 2], shape[r - 1]) = (h, w);
    check(
        op,
        &shape,
        Pad2d {
            left,
            right,
            top,
            bottom,
        },
        mode,
    )?;
    grad_out
        .device()
        .backend()
        .pad2d_backward(grad_out, [left, right, top, bottom], mode)
}

/// The CPU kernel of [`Tensor::pad2d`].
pub(crate) fn pad2d_cpu(
    t: &Tensor,
    [left, right, top, bottom]: [usize; 4],
    mode: PadMode,
) -> Result<Tensor> {
    let op = "pad2d";
    let r = t.rank();
    let (h, w) = (t.shape()[r - 2], t.shape()[r - 1]);
    let (rows, cols) = (
        source_index(h, top, bottom, mode),
        source_index(w, left, right, mode),
    );
    let (oh, ow) = (rows.len(), cols.len());
    let mut shape = t.shape().to_vec();
    let r = shape.len();
    (shape[r - 2], shape[r - 1]) = (oh, ow);
    let out = crate::with_dtype!(t.dtype(), T => {
        let x = t.cpu_data::<T>(op)?;
        let mut y = vec![T::default(); x.len() / (h * w) * oh * ow];
        y.par_chunks_mut(oh * ow).zip(x.par_chunks(h * w)).for_each(|(yp, xp)| {
            for (row, ri) in yp.chunks_mut(ow).zip(&rows) {
                let Some(ri) = ri else { continue };
                let src = &xp[ri * w..][..w];
                row[..left].iter_mut().zip(&cols[..left]).for_each(|(v, c)| *v = c.map_or(T::default(), |c| src[c]));
                row[left..left + w].copy_from_slice(src);
                row[left + w..].iter_mut().zip(&cols[left + w..]).for_each(|(v, c)| *v = c.map_or(T::default(), |c| src[c]));
            }
        });
        Tensor::from_vec(y, &shape)?
    });
    Ok(out)
}

/// The CPU kernel of [`pad2d_backward`].
pub(crate) fn pad2d_backward_cpu(
    grad_out: &Tensor,
    [left, right, top, bottom]: [usize; 4],
    mode: PadMode,
) -> Result<Tensor> {
    let op = "pad2d_backward";
    let s = grad_out.shape();
    let (oh, ow) = (s[s.len() - 2], s[s.len() - 1]);
    let (h, w) = (oh - top - bottom, ow - left - right);
    let mut shape = s.to_vec();
    let r = shape.len();
    (shape[r - 2], shape[r - 1]) = (h, w);
    let (rows, cols) = (
        source_index(h, top, bottom, mode),
        source_index(w, left, right, mode),
    );
    let (g, dt) = float_compute(op, grad_out)?;
    let out = float_dispatch!(op, g.dtype(), T => {
        let gd = g.cpu_data::<T>(op)?;
        let mut dx = vec![T::zero(); gd.len() / (oh * ow) * h * w];
        dx.par_chunks_mut(h * w).zip(gd.par_chunks(oh * ow)).for_each(|(dp, gp)| {
            for (grow, ri) in gp.chunks(ow).zip(&rows) {
                let Some(ri) = ri else { continue };
                let drow = &mut dp[ri * w..][..w];
                for (&v, c) in grow.iter().zip(&cols) {
                    if let Some(c) = c {
                        drow[*c] += v;
                    }
                }
            }
        });
        Tensor::from_vec(dx, &shape)?
    });
    out.to_dtype(dt)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::test_util::{assert_close, check_grad, dot, rand_vec, t64};
    use crate::DType;

    /// numpy-style padding written independently: `reflect` mirrors about the edge pixel,
    /// `replicate` clamps, `zero` fills.
    fn naive(x: &[f64], s: &[usize], p: Pad2d, mode: PadMode) -> Vec<f64> {
        let (h, w) = (s[s.len() - 2], s[s.len() - 1]);
        let planes = x.len() / (h * w);
        let (oh, ow) = (h + p.top + p.bottom, w + p.left + p.right);
        let fold = |i: isize, n: usize| -> Option<usize> {
            let n = n as isize;
            match mode {
                PadMode::Zero => (0..n).contains(&i).then_some(i as usize),
                PadMode::Replicate => Some(i.max(0).min(n - 1) as usize),
                PadMode::Reflect => {
                    let period = 2 * (n - 1);
                    let m = if period == 0 { 0 } else { i.rem_euclid(period) };
                    Some(if m < n { m } else { period - m } as usize)
                }
            }
        };
        let mut out = vec![];
        for pl in 0..planes {
            for r in 0..oh {
                for c in 0..ow {
                    let (i, j) = (
                        fold(r as isize - p.top as isize, h),
                        fold(c as isize - p.left as isize, w),
                    );
                    out.push(match (i, j) {
                        (Some(i), Some(j)) => x[(pl * h + i) * w + j],
                        _ => 0.0,
                    });
                }
            }
        }
        out
    }

    #[test]
    fn pad2d_matches_numpy_style_padding_and_its_gradient() {
        let modes = [PadMode::Zero, PadMode::Reflect, PadMode::Replicate];
        let cases: [(&[usize], Pad2d); 4] = [
            (
                &[2, 3, 5, 6],
                Pad2d {
                    left: 2,
                    right: 1,
                    top: 3,
                    bottom: 0,
                },
            ),
            (
                &[4, 3],
                Pad2d {
                    left: 2,
                    right: 2,
                    top: 1,
                    bottom: 2,
                },
            ),
            (
                &[2, 1, 2, 3, 4],
                Pad2d {
                    left: 0,
                    right: 3,
                    top: 0,
                    bottom: 1,
                },
            ),
            (
                &[1, 2, 3],
                Pad2d {
                    left: 1,
                    right: 1,
                    top: 1,
                    bottom: 1,
                },
            ),
        ];
        for (i, (s, p)) in cases.into_iter().enumerate() {
            let x = rand_vec(i as u64, s.iter().product());
            for mode in modes {
                let name = format!("case {i} {s:?} {p:?} {mode:?}");
                let y = t64(&x, s)
                    .pad2d(p.left, p.right, p.top, p.bottom, mode)
                    .unwrap();
                assert_close(
                    &format!("pad2d {name}"),
                    &y.to_vec_f64().unwrap(),
                    &naive(&x, s, p, mode),
                    0.0,
                    0.0,
                );
                let up = rand_vec(100 + i as u64, y.numel());
                let dx =
                    pad2d_backward(&t64(&up, y.shape()), p.left, p.right, p.top, p.bottom, mode)
                        .unwrap();
                assert_eq!(dx.shape(), s);
                check_grad(
                    &format!("pad2d dx {name}"),
                    &x,
                    &dx.to_vec_f64().unwrap(),
                    |v| {
                        dot(
                            &t64(v, s)
                                .pad2d(p.left, p.right, p.top, p.bottom, mode)
                                .unwrap(),
                            &up,
                        )
                    },
                );
            }
        }
    }

    #[test]
    fn pad2d_reads_views_and_keeps_the_dtype() {
        let x = rand_vec(9, 24);
        let v = t64(&x, &[4, 6]).t().unwrap();
        let xv = v.contiguous().unwrap().to_vec_f64().unwrap();
        let p = Pad2d {
            left: 1,
            right: 2,
            top: 2,
            bottom: 1,
        };
        let y = v
            .to_dtype(DType::BF16)
            .unwrap()
            .pad2d(1, 2, 2, 1, PadMode::Reflect)
            .unwrap();
        assert_eq!(y.dtype(), DType::BF16);
        let want = naive(
            &t64(&xv, &[6, 4])
                .to_dtype(DType::BF16)
                .unwrap()
                .to_vec_f64()
                .unwrap(),
            &[6, 4],
            p,
            PadMode::Reflect,
        );
        assert_close("pad2d bf16 view", &y.to_vec_f64().unwrap(), &want, 0.0, 0.0);
    }

    #[test]
    fn bad_padding_is_an_error() {
        let x = Tensor::zeros(&[2, 3, 4], DType::F32, &crate::Device::Cpu).unwrap();
        assert!(x
            .pad2d(4, 0, 0, 0, PadMode::Reflect)
            .unwrap_err()
            .to_string()
            .contains("reflect"));
        assert!(x
            .pad2d(0, 0, 3, 0, PadMode::Reflect)
            .unwrap_err()
            .to_string()
            .contains("reflect"));
        assert!(x.pad2d(9, 9, 9, 9, PadMode::Replicate).is_ok());
        assert!(Tensor::zeros(&[4], DType::F32, &crate::Device::Cpu)
            .unwrap()
            .pad2d(1, 1, 1, 1, PadMode::Zero)
            .is_err());
        assert!(Tensor::zeros(&[2, 0, 4], DType::F32, &crate::Device::Cpu)
            .unwrap()
            .pad2d(1, 1, 1, 1, PadMode::Zero)
            .unwrap_err()
            .to_string()
            .contains("zero-sized"));
        assert!(pad2d_backward(&x, 2, 2, 0, 0, PadMode::Zero)
            .unwrap_err()
            .to_string()
            .contains("pad2d_backward"));
    }
}
