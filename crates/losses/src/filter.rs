//! Separable 1-D filtering of image planes with a padding rule, and its exact adjoint (the backward
//! of a linear filter is the adjoint filter, border rule included).

/// How a filter sees pixels beyond the border.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Border {
    /// Outside pixels are 0 (torch `F.conv2d(padding=r)`).
    Zero,
    /// Mirror without repeating the edge pixel (torch `'reflect'`, OpenCV `BORDER_REFLECT_101`),
    /// repeated for windows wider than the image.
    Reflect101,
}

/// Source index of tap position `i` (may be outside `0..n`), or `None` for a zero.
#[inline]
pub fn source_index(i: isize, n: usize, border: Border) -> Option<usize> {
    if (0..n as isize).contains(&i) {
        return Some(i as usize);
    }
    match border {
        Border::Zero => None,
        Border::Reflect101 => {
            if n == 1 {
                return Some(0);
            }
            let period = 2 * (n as isize - 1);
            let mut j = i.rem_euclid(period);
            if j >= n as isize {
                j = period - j;
            }
            Some(j as usize)
        }
    }
}

/// The sampled Gaussian window `exp(−x²/2σ²)`, x = −r…r, normalised to sum 1.
pub fn gaussian_window(size: usize, sigma: f64) -> Vec<f64> {
    let r = (size / 2) as f64;
    let w: Vec<f64> = (0..size)
        .map(|i| (-((i as f64 - r).powi(2)) / (2.0 * sigma * sigma)).exp())
        .collect();
    let s: f64 = w.iter().sum();
    w.into_iter().map(|v| v / s).collect()
}

/// `out = K_rows ∘ K_cols (x)` on an `h × w` plane, "same" size.
pub fn filter2d(
    x: &[f64],
    h: usize,
    w: usize,
    taps: &[f64],
    border: Border,
    out: &mut [f64],
    tmp: &mut [f64],
) {
    let r = (taps.len() / 2) as isize;
    // Horizontal pass.
    for y in 0..h {
        let row = &x[y * w..(y + 1) * w];
        for c in 0..w {
            let mut acc = 0.0;
            for (k, &t) in taps.iter().enumerate() {
                if let Some(j) = source_index(c as isize + k as isize - r, w, border) {
                    acc += t * row[j];
                }
            }
            tmp[y * w + c] = acc;
        }
    }
    // Vertical pass.
    for y in 0..h {
        for c in 0..w {
            let mut acc = 0.0;
            for (k, &t) in taps.iter().enumerate() {
                if let Some(j) = source_index(y as isize + k as isize - r, h, border) {
                    acc += t * tmp[j * w + c];
                }
            }
            out[y * w + c] = acc;
        }
    }
}

/// The adjoint of [`filter2d`]: `out = Kᵀ g`.
pub fn filter2d_adjoint(
    g: &[f64],
    h: usize,
    w: usize,
    taps: &[f64],
    border: Border,
    out: &mut [f64],
    tmp: &mut [f64],
) {
    let r = (taps.len() / 2) as isize;
    tmp.iter_mut().for_each(|v| *v = 0.0);
    for y in 0..h {
        for c in 0..w {
            let gv = g[y * w + c];
            for (k, &t) in taps.iter().enumerate() {
                if let Some(j) = source_index(y as isize + k as isize - r, h, border) {
                    tmp[j * w + c] += t * gv;
                }
            }
        }
    }
    out.iter_mut().for_each(|v| *v = 0.0);
    for y in 0..h {
        for c in 0..w {
            let gv = tmp[y * w + c];
            for (k, &t) in taps.iter().enumerate() {
                if let Some(j) = source_index(c as isize + k as isize - r, w, border) {
                    out[y * w + j] += t * gv;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reflect101_mirrors_without_repeating_the_edge() {
        let idx: Vec<usize> = (-4..8)
            .map(|i| source_index(i, 4, Border::Reflect101).unwrap())
            .collect();
        assert_eq!(idx, vec![2, 3, 2, 1, 0, 1, 2, 3, 2, 1, 0, 1]);
    }

    #[test]
    fn adjoint_satisfies_the_dot_product_identity() {
        // <K x, g> = <x, Kᵀ g> for both borders, on a plane smaller than the window.
        for &(h, w) in &[(7usize, 9usize), (3, 4), (1, 5)] {
            for border in [Border::Zero, Border::Reflect101] {
                let taps = gaussian_window(11, 1.5);
                let x: Vec<f64> = (0..h * w)
                    .map(|i| ((i * 37 % 11) as f64 - 5.0) / 3.0)
                    .collect();
                let g: Vec<f64> = (0..h * w)
                    .map(|i| ((i * 17 % 7) as f64 - 3.0) / 2.0)
                    .collect();
                let (mut kx, mut ktg, mut tmp) =
                    (vec![0.0; h * w], vec![0.0; h * w], vec![0.0; h * w]);
                filter2d(&x, h, w, &taps, border, &mut kx, &mut tmp);
                filter2d_adjoint(&g, h, w, &taps, border, &mut ktg, &mut tmp);
                let a: f64 = kx.iter().zip(&g).map(|(a, b)| a * b).sum();
                let b: f64 = x.iter().zip(&ktg).map(|(a, b)| a * b).sum();
                assert!(
                    (a - b).abs() < 1e-12 * a.abs().max(1.0),
                    "{h}x{w} {border:?}: {a} vs {b}"
                );
            }
        }
    }
}
