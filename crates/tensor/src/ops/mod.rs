//! Op families, one file each: the public op, its CPU kernel and its fused backward kernel live
//! together; wgpu dispatch goes through `crate::wgpu::ops`.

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
pub mod index;
pub mod matmul;
pub mod norm;
pub mod reduce;
pub mod unary;
