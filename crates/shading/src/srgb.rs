//! The sRGB transfer function (IEC 61966-2-1) on `[0, 1]`: the one implementation in the workspace.
//! Image readers and writers call the scalar maps ([`encode_f32`], [`decode_f32`]); the shading
//! and the losses call the differentiable [`srgb_encode`] / [`srgb_decode`] on a `Var`, whose CPU
//! kernel is the f64 instance of the same scalar map and whose wgpu kernel is its transcription in
//! `shaders/shading.wgsl` (`srgb_encode_d`, `srgb_decode_d`; the wgpu suite checks them against each
//! other).
//!
//! Inputs are clamped to `[0, 1]` first (zero derivative outside, NaN ↦ 0): colours a renderer
//! blends or a network predicts can leave the range by rounding, and the power law is undefined
//! below 0.

use lgaa_autodiff::Var;
use lgaa_tensor::Result;

/// One body for every float type: the constants are written as literals of `$t`, so the f32 maps
/// round exactly as the f32 code they replace did (a generic `T::from(12.92)` would round the f64
/// constant a second time) and the f64 maps are what the CPU op computes.
macro_rules! transfer {
    ($t:ty, $enc:ident, $dec:ident) => {
        /// `(sRGB(x), d/dx)`: `12.92·x` up to 0.0031308, `1.055·x^(1/2.4) − 0.055` above.
        pub fn $enc(x: $t) -> ($t, $t) {
            if !(x > 0.0) {
                (0.0, 0.0)
            } else if x >= 1.0 {
                (1.0, 0.0)
            } else if x <= 0.0031308 {
                (12.92 * x, 12.92)
            } else {
                let p = x.powf(1.0 / 2.4);
                (1.055 * p - 0.055, 1.055 / 2.4 * p / x)
            }
        }

        /// `(sRGB⁻¹(x), d/dx)`: `x/12.92` up to 0.04045, `((x + 0.055)/1.055)^2.4` above.
        pub fn $dec(x: $t) -> ($t, $t) {
            if !(x > 0.0) {
                (0.0, 0.0)
            } else if x >= 1.0 {
                (1.0, 0.0)
            } else if x <= 0.04045 {
                (x / 12.92, 1.0 / 12.92)
            } else {
                let b = (x + 0.055) / 1.055;
                (b.powf(2.4), 2.4 / 1.055 * b.powf(1.4))
            }
        }
    };
}

transfer!(f64, encode_d64, decode_d64);
transfer!(f32, encode_d32, decode_d32);

/// Linear → sRGB-encoded, for image writers (8-bit PNGs quantise this).
pub fn encode_f32(x: f32) -> f32 {
    encode_d32(x).0
}

/// sRGB-encoded → linear, for image readers (G-Objaverse albedo PNGs are stored encoded).
pub fn decode_f32(x: f32) -> f32 {
    decode_d32(x).0
}

/// The sRGB transfer function elementwise on a `Var` (see the module docs), differentiable.
pub fn srgb_encode(x: &Var) -> Result<Var> {
    crate::pointwise("srgb_encode", x, crate::GpuMap::SrgbEncode, encode_d64)
}

/// The inverse of [`srgb_encode`] elementwise on a `Var`, differentiable.
pub fn srgb_decode(x: &Var) -> Result<Var> {
    crate::pointwise("srgb_decode", x, crate::GpuMap::SrgbDecode, decode_d64)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The f32 maps replaced `lgaa_data::synth::{srgb_encode, srgb_decode}`; on `[0, 1]` they must
    /// give the same bits, so synthetic datasets and relit renders are unchanged. The reference is
    /// that code, written out (it clamped the encoder's input and left the decoder's unclamped).
    #[test]
    fn f32_maps_reproduce_the_former_image_code_bit_for_bit() {
        let old_encode = |x: f32| {
            let x = x.clamp(0.0, 1.0);
            if x <= 0.0031308 {
                12.92 * x
            } else {
                1.055 * x.powf(1.0 / 2.4) - 0.055
            }
        };
        let old_decode = |x: f32| {
            if x <= 0.04045 {
                x / 12.92
            } else {
                ((x + 0.055) / 1.055).powf(2.4)
            }
        };
        // Every 8-bit level, and a dense sweep of (0, 1) stepping through the f32 bit patterns.
        let mut xs: Vec<f32> = (0..=255).map(|v| v as f32 / 255.0).collect();
        let (lo, hi) = (1e-9f32.to_bits(), 1f32.to_bits());
        xs.extend((lo..hi).step_by(997).map(f32::from_bits));
        for x in xs {
            let (e, d) = (encode_f32(x), decode_f32(x));
            // 1.0 itself: the former encoder gave 1.055 − 0.055 in f32; 8-bit quantisation agrees.
            if x == 1.0 {
                assert_eq!((e * 255.0).round(), (old_encode(x) * 255.0).round());
                assert_eq!(d, old_decode(x));
                continue;
            }
            assert_eq!(e.to_bits(), old_encode(x).to_bits(), "encode({x:e})");
            assert_eq!(d.to_bits(), old_decode(x).to_bits(), "decode({x:e})");
        }
    }

    /// The scalar maps invert each other and their derivatives match central differences
    /// (away from the kinks at 0.0031308 / 0.04045).
    #[test]
    fn maps_invert_each_other_and_derivatives_match_differences() {
        for i in 1..200 {
            let x = i as f64 / 200.0;
            let (y, dy) = encode_d64(x);
            assert!((decode_d64(y).0 - x).abs() < 1e-12, "decode(encode({x}))");
            let h = 1e-6;
            if (x - 0.0031308).abs() > 2.0 * h {
                let fd = (encode_d64(x + h).0 - encode_d64(x - h).0) / (2.0 * h);
                assert!(
                    (fd - dy).abs() < 1e-6 * dy.abs().max(1.0),
                    "encode'({x}): {dy} vs {fd}"
                );
            }
            if (x - 0.04045).abs() > 2.0 * h {
                let (_, dd) = decode_d64(x);
                let fd = (decode_d64(x + h).0 - decode_d64(x - h).0) / (2.0 * h);
                assert!(
                    (fd - dd).abs() < 1e-6 * dd.abs().max(1.0),
                    "decode'({x}): {dd} vs {fd}"
                );
            }
        }
        assert_eq!(encode_d64(f64::NAN), (0.0, 0.0));
        assert_eq!(decode_d64(-0.5), (0.0, 0.0));
        assert_eq!(decode_d64(1.5), (1.0, 0.0));
    }
}
