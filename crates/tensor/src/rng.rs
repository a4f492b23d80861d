//! Counter-based random numbers: element `i` of a tensor drawn with seed `s` is a pure function of
//! `(s, i)`, so results never depend on thread count or on how work is split.
//!
//! The generator is SplitMix64's finaliser applied to `s·φ + i` (φ the 64-bit golden-ratio constant),
//! i.e. `bits(s, i) = mix64(s * 0x9E3779B97F4A7C15 + i + 1)`. Uniform values are the top 53 bits
//! scaled to [0, 1). Normal values use Box–Muller on the uniform pair at counters `2i` and `2i + 1`
//! (the cosine branch), with the first uniform moved into (0, 1] so the log is finite.

#[inline]
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
    z ^ (z >> 31)
}

#[inline]
pub fn bits(seed: u64, counter: u64) -> u64 {
    mix64(
        seed.wrapping_mul(0x9E3779B97F4A7C15)
            .wrapping_add(counter)
            .wrapping_add(1),
    )
}

/// Uniform in [0, 1).
#[inline]
pub fn uniform(seed: u64, counter: u64) -> f64 {
    (bits(seed, counter) >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Standard normal.
#[inline]
pub fn normal(seed: u64, counter: u64) -> f64 {
    let u1 = 1.0 - uniform(seed, 2 * counter);
    let u2 = uniform(seed, 2 * counter + 1);
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normal_samples_have_unit_moments() {
        let n = 200_000;
        let xs: Vec<f64> = (0..n).map(|i| normal(7, i)).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        // Standard errors: mean 1/sqrt(n) ≈ 0.0022, variance sqrt(2/n) ≈ 0.0032.
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.015, "var {var}");
        let u: Vec<f64> = (0..n).map(|i| uniform(3, i)).collect();
        assert!(u.iter().all(|&x| (0.0..1.0).contains(&x)));
        assert!((u.iter().sum::<f64>() / n as f64 - 0.5).abs() < 0.005);
    }
}
