//! `lgaa-tensor`: the tensor engine under LGAA. A [`Tensor`] is a cheap handle to shared storage
//! plus a [`Layout`]; ops return `Result` with errors that name the op, shapes and dtypes. CPU kernels
//! use `gemm` and rayon (thread count from `RAYON_NUM_THREADS`, SIMD chosen at run time); the wgpu
//! device runs WGSL kernels from `shaders/`.

pub mod backend;
pub mod cpu;
pub mod device;
pub mod dtype;
pub mod error;
#[doc(hidden)]
pub mod fuzz;
pub mod layout;
pub mod memory;
pub mod ops;
pub mod pickle;
pub mod rng;
pub mod safetensors;
pub mod storage;
pub mod tensor;
#[cfg(feature = "wgpu")]
pub mod wgpu;

pub use backend::Backend;
pub use device::Device;
pub use dtype::{DType, Element, FloatElem};
pub use error::{Error, Result};
/// Re-exported so `with_dtype!` works in crates that do not depend on `half` themselves.
pub use half;
pub use layout::Layout;
pub use ops::attention::{sdpa, sdpa_backward, sdpa_fwd};
pub use ops::binary::{BinaryOp, CmpOp};
pub use ops::conv::{Conv2dParams, ConvTranspose2dParams};
pub use ops::norm::NormGrads;
pub use ops::pad::PadMode;
pub use ops::pool::Pool2dParams;
pub use ops::unary::UnaryOp;
pub use storage::{CpuStorage, Storage};
pub use tensor::Tensor;
