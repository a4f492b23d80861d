//! Element types. f32 is the compute type; f64 runs everywhere on CPU (finite-difference checks);
//! f16/bf16 store frozen weights and are computed in f32; u32/i64 hold indices.

use half::{bf16, f16};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DType {
    F32,
    F64,
    F16,
    BF16,
    U32,
    I64,
}

impl DType {
    pub fn size_in_bytes(self) -> usize {
        match self {
            DType::F16 | DType::BF16 => 2,
            DType::F32 | DType::U32 => 4,
            DType::F64 | DType::I64 => 8,
        }
    }

    pub fn is_float(self) -> bool {
        matches!(self, DType::F32 | DType::F64 | DType::F16 | DType::BF16)
    }

    /// The type arithmetic on this dtype is carried out in: half types compute in f32.
    pub fn compute_dtype(self) -> DType {
        match self {
            DType::F16 | DType::BF16 => DType::F32,
            d => d,
        }
    }

    /// Whether this is a 16-bit storage type (f16/bf16).
    pub fn is_half(self) -> bool {
        matches!(self, DType::F16 | DType::BF16)
    }

    /// The dtype of an op between operands of `self` and `other`: a half type next to f32/f64
    /// takes the wider type (a frozen weight stored in f16/bf16 meeting f32 activations is widened
    /// for that one op, nothing is kept); any other pair must be equal. `None` for a mismatch.
    pub fn mixed_with(self, other: DType) -> Option<DType> {
        match (self, other) {
            (a, b) if a == b => Some(a),
            (h, w) | (w, h) if h.is_half() && matches!(w, DType::F32 | DType::F64) => Some(w),
            _ => None,
        }
    }

    /// Name as used by the safetensors format.
    pub fn safetensors_name(self) -> &'static str {
        match self {
            DType::F32 => "F32",
            DType::F64 => "F64",
            DType::F16 => "F16",
            DType::BF16 => "BF16",
            DType::U32 => "U32",
            DType::I64 => "I64",
        }
    }

    pub fn from_safetensors_name(name: &str) -> Option<DType> {
        Some(match name {
            "F32" => DType::F32,
            "F64" => DType::F64,
            "F16" => DType::F16,
            "BF16" => DType::BF16,
            "U32" => DType::U32,
            "I64" => DType::I64,
            _ => return None,
        })
    }
}

impl std::fmt::Display for DType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s = match self {
            DType::F32 => "f32",
            DType::F64 => "f64",
            DType::F16 => "f16",
            DType::BF16 => "bf16",
            DType::U32 => "u32",
            DType::I64 => "i64",
        };
        f.write_str(s)
    }
}

/// A Rust type that can live in a tensor.
pub trait Element:
    Copy + Default + Send + Sync + 'static + bytemuck::Pod + std::fmt::Debug + PartialOrd
{
    const DTYPE: DType;
    fn as_f64(self) -> f64;
    /// Round-to-nearest-even conversion, correctly rounded from the exact f64 (float → int
    /// conversions truncate toward zero as `as` does and saturate).
    fn cast_f64(v: f64) -> Self;
    fn zero_elem() -> Self;
    fn one_elem() -> Self;
}

macro_rules! element {
    ($t:ty, $d:expr, $to:expr, $from:expr, $zero:expr, $one:expr) => {
        impl Element for $t {
            const DTYPE: DType = $d;
            #[inline]
            fn as_f64(self) -> f64 {
                let f: fn($t) -> f64 = $to;
                f(self)
            }
            #[inline]
            fn cast_f64(v: f64) -> Self {
                let f: fn(f64) -> $t = $from;
                f(v)
            }
            #[inline]
            fn zero_elem() -> Self {
                $zero
            }
            #[inline]
            fn one_elem() -> Self {
                $one
            }
        }
    };
}

/// `v` rounded to f32 with round-to-odd: an inexact result gets an odd last bit (the f32 next to
/// `v` toward zero, made odd). Rounding that to a format at least 2 bits narrower (f16, bf16) with
/// round-to-nearest-even then gives the correctly rounded value of `v` itself. The `half` crate's
/// own `from_f64` drops the low 32 bits of the f64 mantissa first, so a value just above a tie
/// (e.g. the integer 2^24 + 2^16 + 1 → bf16) would round as the tie.
fn f64_to_f32_round_odd(v: f64) -> f32 {
    let r = v as f32;
    if r as f64 == v || v.is_nan() {
        return r;
    }
    let mut bits = r.to_bits();
    if (r as f64).abs() > v.abs() {
        // Rounded away from zero (overflow to inf included): step back toward zero.
        bits -= 1;
    }
    f32::from_bits(bits | 1)
}

element!(f32, DType::F32, |x| x as f64, |v| v as f32, 0.0, 1.0);
element!(f64, DType::F64, |x| x, |v| v, 0.0, 1.0);
element!(
    f16,
    DType::F16,
    |x| x.to_f64(),
    |v| f16::from_f32(f64_to_f32_round_odd(v)),
    f16::ZERO,
    f16::ONE
);
element!(
    bf16,
    DType::BF16,
    |x| x.to_f64(),
    |v| bf16::from_f32(f64_to_f32_round_odd(v)),
    bf16::ZERO,
    bf16::ONE
);
element!(u32, DType::U32, |x| x as f64, |v| v as u32, 0, 1);
element!(i64, DType::I64, |x| x as f64, |v| v as i64, 0, 1);

/// Float types the CPU kernels compute in.
pub trait FloatElem: Element + num_traits::Float + std::iter::Sum + std::ops::AddAssign {
    fn from_f32(v: f32) -> Self;
    fn as_f32(self) -> f32;
}

impl FloatElem for f32 {
    #[inline]
    fn from_f32(v: f32) -> Self {
        v
    }
    #[inline]
    fn as_f32(self) -> f32 {
        self
    }
}

impl FloatElem for f64 {
    #[inline]
    fn from_f32(v: f32) -> Self {
        v as f64
    }
    #[inline]
    fn as_f32(self) -> f32 {
        self as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn half_casts_round_to_nearest_even() {
        // 1 + 2^-11 lies exactly halfway between two f16 values: ties go to the even mantissa (1.0).
        assert_eq!(f16::from_f64(1.0 + 2f64.powi(-11)).to_f64(), 1.0);
        // 1 + 3·2^-11 is halfway between 1+2^-10 and 1+2^-9: the even one is 1 + 2^-9.
        assert_eq!(
            f16::from_f64(1.0 + 3.0 * 2f64.powi(-11)).to_f64(),
            1.0 + 2f64.powi(-9)
        );
        // bf16 has 7 mantissa bits: 1 + 2^-8 ties to 1.0.
        assert_eq!(bf16::from_f64(1.0 + 2f64.powi(-8)).to_f64(), 1.0);
    }

    #[test]
    fn casts_to_half_types_round_the_exact_value_once() {
        let h = |v: f64| <f16 as Element>::cast_f64(v).to_f64();
        let b = |v: f64| <bf16 as Element>::cast_f64(v).to_f64();
        // Ties still go to even.
        assert_eq!(h(1.0 + 2f64.powi(-11)), 1.0);
        assert_eq!(h(1.0 + 3.0 * 2f64.powi(-11)), 1.0 + 2f64.powi(-9));
        assert_eq!(b(1.0 + 2f64.powi(-8)), 1.0);
        // Just above a tie, by less than f32 (or the top half of an f64) can hold: round up.
        assert_eq!(
            h(1.0 + 2f64.powi(-11) + 2f64.powi(-40)),
            1.0 + 2f64.powi(-10)
        );
        assert_eq!(b(1.0 + 2f64.powi(-8) + 2f64.powi(-40)), 1.0 + 2f64.powi(-7));
        assert_eq!(
            b(-(1.0 + 2f64.powi(-8) + 2f64.powi(-40))),
            -(1.0 + 2f64.powi(-7))
        );
        // Integers above 2^24: bf16 spacing at 2^24 is 2^17; 2^16 + 1 is past the midpoint.
        let i = |v: u32| b(v as f64);
        assert_eq!(i((1 << 24) + (1 << 16) + 1), ((1 << 24) + (1 << 17)) as f64);
        assert_eq!(i((1 << 24) + (1 << 16)), (1u32 << 24) as f64);
        assert_eq!(i((1 << 25) + (1 << 17) + 2), ((1 << 25) + (1 << 18)) as f64);
        assert_eq!(i(0xff7f_ffff), 0xff00_0000u32 as f64);
        // Overflow, underflow and NaN.
        assert_eq!(h(65520.0), f64::INFINITY);
        assert_eq!(h(65519.99), 65504.0);
        assert_eq!(b(1e300), f64::INFINITY);
        assert_eq!(b(-1e300), f64::NEG_INFINITY);
        assert_eq!(h(1e-300), 0.0);
        assert!(h(-1e-300).is_sign_negative());
        assert!(b(f64::NAN).is_nan());
        // The smallest f16 subnormal is 2^-24; just above half of it rounds up to it.
        assert_eq!(h(2f64.powi(-25) + 2f64.powi(-60)), 2f64.powi(-24));
        assert_eq!(h(2f64.powi(-25)), 0.0);
    }
}
