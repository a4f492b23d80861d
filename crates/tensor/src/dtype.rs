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
    /// Round-to-nearest-even conversion (the `half` crate's conversions are RNE; float → int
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

element!(f32, DType::F32, |x| x as f64, |v| v as f32, 0.0, 1.0);
element!(f64, DType::F64, |x| x, |v| v, 0.0, 1.0);
element!(
    f16,
    DType::F16,
    |x| x.to_f64(),
    f16::from_f64,
    f16::ZERO,
    f16::ONE
);
element!(
    bf16,
    DType::BF16,
    |x| x.to_f64(),
    bf16::from_f64,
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
}
