//! Op families, one file each: the public op, its CPU kernel and its fused backward kernel live
//! together; wgpu dispatch goes through `crate::wgpu::ops`.

/// Calls `$body` with `$T` bound to `f32` or `f64` for a compute dtype (after `float_compute`);
/// any other dtype returns `Error::DType` naming `$op`.
macro_rules! float_dispatch {
    ($op:expr, $dt:expr, $T:ident => $body:expr) => {
        match $dt {
            $crate::DType::F32 => {
                type $T = f32;
                $body
            }
            $crate::DType::F64 => {
                type $T = f64;
                $body
            }
            d => return Err($crate::Error::dtype($op, d)),
        }
    };
}

/// Defines a CPU kernel whose body is compiled for AVX-512, for AVX2+FMA and for the baseline
/// target, and picks the widest the running CPU supports. The crate builds for baseline x86-64
/// (SSE2), where the autovectoriser only gets 4 f32 lanes; hot elementwise loops written with
/// fixed lane arrays get 8 or 16 here. The body must not depend on the vector width for its
/// results (no `mul_add`, explicit accumulation order), so its arithmetic is bit-identical in all
/// three versions (gemm calls inside choose their kernels themselves, whatever the caller's).
/// Needs Rust ≥ 1.89 (AVX-512 target features).
macro_rules! simd_kernel {
    (
        $(#[$meta:meta])*
        $vis:vis fn $name:ident $(<$T:ident : $B:path>)? ( $($arg:ident : $ty:ty),* $(,)? ) $(-> $ret:ty)? $body:block
    ) => {
        $(#[$meta])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name $(<$T: $B>)? ( $($arg: $ty),* ) $(-> $ret)? {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn imp $(<$T: $B>)? ( $($arg: $ty),* ) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                fn v4 $(<$T: $B>)? ( $($arg: $ty),* ) $(-> $ret)? { imp $(::<$T>)? ( $($arg),* ) }
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                fn v3 $(<$T: $B>)? ( $($arg: $ty),* ) $(-> $ret)? { imp $(::<$T>)? ( $($arg),* ) }
                if std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512vl") {
                    // SAFETY: the CPU supports the features v4 was compiled for (checked above).
                    return unsafe { v4 $(::<$T>)? ( $($arg),* ) };
                }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: as above, for v3.
                    return unsafe { v3 $(::<$T>)? ( $($arg),* ) };
                }
            }
            imp $(::<$T>)? ( $($arg),* )
        }
    };
}

pub mod attention;
pub mod binary;
pub mod conv;
pub mod index;
pub mod matmul;
pub mod norm;
pub mod optim;
pub mod pad;
pub mod pool;
pub mod reduce;
pub mod resample;
pub mod unary;

/// Shared by the op tests: closeness checks that report the worst element, and central finite
/// differences.
#[cfg(test)]
pub(crate) mod test_util {
    use crate::{DType, Device, Tensor};

    /// Asserts `|got − want| ≤ atol + rtol·|want|` elementwise; on failure names the worst element
    /// (largest excess over the tolerance) with its index and both values.
    pub fn assert_close(what: &str, got: &[f64], want: &[f64], rtol: f64, atol: f64) {
        assert_eq!(
            got.len(),
            want.len(),
            "{what}: length {} vs expected {}",
            got.len(),
            want.len()
        );
        let mut worst: Option<(usize, f64)> = None;
        for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
            if g == w || (g.is_nan() && w.is_nan()) {
                continue;
            }
            let excess = (g - w).abs() - (atol + rtol * w.abs());
            // NaN against a number, or infinities of opposite sign, are as bad as it gets.
            let excess = if excess.is_nan() {
                f64::INFINITY
            } else {
                excess
            };
            if excess > 0.0 && worst.is_none_or(|(_, we)| excess > we) {
                worst = Some((i, excess));
            }
        }
        if let Some((i, _)) = worst {
            panic!(
                "{what}: element {i} is {} but expected {} (|diff| {:.3e}, rtol {rtol:e}, atol {atol:e}; {} elements)",
                got[i],
                want[i],
                (got[i] - want[i]).abs(),
                got.len()
            );
        }
    }

    /// Deterministic pseudo-random values in [-1, 1).
    pub fn rand_vec(seed: u64, n: usize) -> Vec<f64> {
        Tensor::rand(seed, -1.0, 1.0, &[n], DType::F64, &Device::Cpu)
            .unwrap()
            .to_vec_f64()
            .unwrap()
    }

    pub fn t64(data: &[f64], shape: &[usize]) -> Tensor {
        Tensor::from_slice(data, shape).unwrap()
    }

    /// Checks `analytic` against the central finite differences of `loss` at `x` (step 1e-6 on
    /// each element in turn).
    pub fn check_grad(what: &str, x: &[f64], analytic: &[f64], loss: impl Fn(&[f64]) -> f64) {
        let h = 1e-6;
        let mut xp = x.to_vec();
        let fd: Vec<f64> = (0..x.len())
            .map(|i| {
                xp[i] = x[i] + h;
                let lp = loss(&xp);
                xp[i] = x[i] - h;
                let lm = loss(&xp);
                xp[i] = x[i];
                (lp - lm) / (2.0 * h)
            })
            .collect();
        assert_close(what, analytic, &fd, 1e-6, 1e-6);
    }

    /// `Σ out·upstream`: the scalar whose gradient a backward kernel computes for `upstream`.
    pub fn dot(out: &Tensor, upstream: &[f64]) -> f64 {
        out.to_vec_f64()
            .unwrap()
            .iter()
            .zip(upstream)
            .map(|(a, b)| a * b)
            .sum()
    }
}
