//! The wgpu device: WGSL kernels from `shaders/` (one file per family, see `shaders.rs`), dispatched
//! through `WgpuDevice` (device.rs); `ops` holds the host side of each family and is what the
//! device-generic ops in `crate::ops` dispatch to.
//!
//! Dtypes: f32 computes; u32 is stored (indices, masks) and converted; f16 and bf16 are stored packed
//! two per 32-bit word and computed in f32 (widened by `to_dtype`, as the CPU does). f64 and i64 are
//! CPU-only: moving them to wgpu is an error naming the dtype.

mod backend;
pub(crate) mod device;
pub mod external;
pub mod ops;
mod shaders;

pub use device::{DeviceBuffer, KernelTime, MemoryStats, Verdict, WgpuDevice};
pub use external::{
    tensor_buffer, validate_wgsl, Binding, Family, GradScatter, ScatterChoice, COMMON_WGSL,
};

use crate::DType;

/// A tensor's elements in a GPU buffer: `len` elements of `dtype`, 16-bit types packed two per
/// word (element 2w in the low half of word w, which is the little-endian host layout). The
/// buffer goes back to its device's pool when the storage is dropped.
pub struct WgpuStorage {
    buffer: device::DeviceBuffer,
    dtype: DType,
    len: usize,
}

impl WgpuStorage {
    pub(crate) fn new(buffer: device::DeviceBuffer, dtype: DType, len: usize) -> Self {
        WgpuStorage { buffer, dtype, len }
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Element count.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn buffer(&self) -> &wgpu::Buffer {
        &self.buffer
    }
}
