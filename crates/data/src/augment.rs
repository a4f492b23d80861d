//! Grid distortion of the input views, as LGM's `grid_distortion`: a separable, monotone,
//! piecewise-linear warp. The image is cut into `n − 1` bands per axis (`n` uniform in 8…16); the band
//! edges are jittered by up to `±strength/2` of a band, and each jittered band is stretched linearly
//! onto its uniform band of the source. The warp is continuous, keeps the borders fixed, and only
//! changes the network's input images, never the supervision (LGM applies it to the inputs only).

use lgaa_tensor::rng;

use crate::image_ops::Image;

/// The piecewise-linear map from output coordinate `t ∈ [0, 1]` to source coordinate, given jittered
/// knots (`knots[0] = 0`, `knots[n−1] = 1`, non-decreasing).
fn warp(knots: &[f64], t: f64) -> f64 {
    let n = knots.len();
    let k = knots.partition_point(|&x| x <= t).clamp(1, n - 1) - 1;
    let span = knots[k + 1] - knots[k];
    let f = if span > 0.0 {
        ((t - knots[k]) / span).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (k as f64 + f) / (n - 1) as f64
}

/// Jittered knots for one axis from the counter-based stream `(seed, counter..)`.
fn knots(seed: u64, counter: u64, n: usize, strength: f64) -> Vec<f64> {
    let mut ks: Vec<f64> = (0..n)
        .map(|i| {
            let base = i as f64 / (n - 1) as f64;
            (base + strength * (rng::uniform(seed, counter + i as u64) - 0.5) / (n - 1) as f64)
                .clamp(0.0, 1.0)
        })
        .collect();
    ks[0] = 0.0;
    ks[n - 1] = 1.0;
    // Jitter of at most half a band per knot keeps the order for strength ≤ 1; enforce it for larger.
    for i in 1..n {
        ks[i] = ks[i].max(ks[i - 1]);
    }
    ks
}

/// Applies a random grid distortion of the given strength (LGM uses 0.5), deterministic in
/// `(seed, counter)`; uses counters `counter .. counter + 40`.
pub fn grid_distortion(img: &Image, strength: f64, seed: u64, counter: u64) -> Image {
    let n = 8 + (rng::bits(seed, counter) % 9) as usize;
    let kx = knots(seed, counter + 1, n, strength);
    let ky = knots(seed, counter + 1 + 17, n, strength);
    let (w, h) = (img.width, img.height);
    let sx: Vec<f32> = (0..w)
        .map(|x| (warp(&kx, (x as f64 + 0.5) / w as f64) * w as f64) as f32)
        .collect();
    let sy: Vec<f32> = (0..h)
        .map(|y| (warp(&ky, (y as f64 + 0.5) / h as f64) * h as f64) as f32)
        .collect();
    let mut out = Image::zeros(w, h, img.channels);
    let mut px = vec![0.0; img.channels];
    for (y, &v) in sy.iter().enumerate() {
        for (x, &u) in sx.iter().enumerate() {
            img.sample_bilinear(u, v, &mut px);
            out.pixel_mut(x, y).copy_from_slice(&px);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warp_is_monotone_and_fixes_the_borders() {
        let ks = knots(3, 0, 11, 0.9);
        assert_eq!(warp(&ks, 0.0), 0.0);
        assert!((warp(&ks, 1.0) - 1.0).abs() < 1e-12);
        let mut prev = -1.0;
        for i in 0..=1000 {
            let v = warp(&ks, i as f64 / 1000.0);
            assert!(v >= prev, "warp decreases at {i}: {v} < {prev}");
            prev = v;
        }
    }

    #[test]
    fn zero_strength_is_the_identity_and_distortion_is_deterministic() {
        let img = Image {
            width: 16,
            height: 8,
            channels: 1,
            data: (0..128).map(|i| i as f32).collect(),
        };
        let same = grid_distortion(&img, 0.0, 1, 0);
        for (a, b) in same.data.iter().zip(&img.data) {
            assert!((a - b).abs() < 1e-3, "{a} vs {b}");
        }
        let d1 = grid_distortion(&img, 0.5, 9, 100);
        assert_eq!(d1, grid_distortion(&img, 0.5, 9, 100));
        assert_ne!(d1, img);
    }
}
