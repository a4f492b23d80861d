//! Kernels from other crates on the engine's wgpu device (the 2DGS rasterizer of `lgaa-render`):
//! a [`Family`] of WGSL entry points compiled with the engine's prelude (`shaders/common.wgsl`),
//! dispatched into the same pending command stream as the engine's own ops (so they are ordered
//! with them without extra synchronisation), plus the buffer and tensor plumbing such a crate
//! needs: zeroed buffers, uploads, one readback, tensors over (parts of) a buffer, and the buffer
//! behind a contiguous tensor.

use super::device::{Bind, DeviceBuffer};
use super::ops::{storage, tensor};
use super::shaders::Shader;
use super::{WgpuDevice, WgpuStorage};
use crate::layout::contiguous_strides;
use crate::{DType, Device, Error, Layout, Result, Storage, Tensor};
use std::sync::Arc;

/// The engine's WGSL prelude (`shaders/common.wgsl`), which every [`Family`] is compiled after;
/// exposed so that other crates' naga validation tests compose their files the same way.
pub const COMMON_WGSL: &str = include_str!("../../../../shaders/common.wgsl");

/// A WGSL kernel family owned by another crate: `name` must be unique among families (it keys the
/// device's module and pipeline caches) and `body` is its source, compiled after [`COMMON_WGSL`].
pub struct Family(Shader);

impl Family {
    pub const fn new(name: &'static str, body: &'static str) -> Family {
        Family(Shader::new(name, body))
    }

    /// The complete module source (prelude + body), as the device compiles it.
    pub fn source(&self) -> String {
        self.0.source()
    }
}

/// A buffer bound to a kernel at `@binding(slot)` of group 0 (slot 0 is the parameter uniform).
pub struct Binding<'a>(pub u32, pub &'a wgpu::Buffer);

impl WgpuDevice {
    /// Records one dispatch of `family::entry` (bindings: the uniform `params` at slot 0, the
    /// read-only storage buffers `reads` and the read-write ones `writes`) into the pending stream.
    pub fn dispatch_family(
        &self,
        family: &Family,
        entry: &'static str,
        params: &[u8],
        reads: &[Binding<'_>],
        writes: &[Binding<'_>],
        groups: [u32; 3],
    ) -> Result<()> {
        let r: Vec<Bind<'_>> = reads.iter().map(|b| Bind(b.0, b.1)).collect();
        let w: Vec<Bind<'_>> = writes.iter().map(|b| Bind(b.0, b.1)).collect();
        self.dispatch(&family.0, entry, params, &r, &w, groups)
    }

    /// A zero-filled storage buffer of at least `bytes` bytes from the device's pool (errors past
    /// the adapter's limits name `op`); it goes back to the pool when dropped.
    pub fn zeroed_buffer(&self, op: &'static str, bytes: usize) -> Result<DeviceBuffer> {
        self.alloc(op, bytes)
    }

    /// A storage buffer holding `bytes`, ordered before any later dispatch.
    pub fn buffer_from_bytes(&self, bytes: &[u8]) -> Result<DeviceBuffer> {
        self.upload(bytes)
    }

    /// `size` bytes at byte `offset` of `buffer`, after all pending work (one synchronisation).
    pub fn read_bytes(&self, buffer: &wgpu::Buffer, offset: u64, size: u64) -> Result<Vec<u8>> {
        self.read(buffer, offset, size)
    }

    /// A 2-D grid of `n` workgroups (`[x, y, 1]`, wrapping at the per-dimension limit).
    pub fn grid_for(&self, n: usize) -> Result<[u32; 3]> {
        self.grid(n)
    }

    /// Whether the device was opened with `SHADER_FLOAT32_ATOMIC` (`atomicAdd` on `atomic<f32>` in
    /// storage buffers); without it, kernels add floats through a compare-and-swap loop.
    pub fn has_float32_atomics(&self) -> bool {
        self.wgpu_device()
            .features()
            .contains(wgpu::Features::SHADER_FLOAT32_ATOMIC)
    }

    /// A contiguous f32/u32 tensor over the whole of `buffer` (`shape` must fit in it).
    pub fn tensor_from_buffer(
        &self,
        buffer: DeviceBuffer,
        dtype: DType,
        shape: &[usize],
    ) -> Tensor {
        tensor(self, buffer, dtype, shape)
    }

    /// Contiguous tensors of `dtype` sharing one buffer: `parts[k] = (element offset, shape)`.
    pub fn tensors_in_buffer(
        &self,
        buffer: DeviceBuffer,
        dtype: DType,
        parts: &[(usize, Vec<usize>)],
    ) -> Result<Vec<Tensor>> {
        let words = buffer.size() as usize / dtype.size_in_bytes();
        let end = parts
            .iter()
            .map(|(o, s)| o + s.iter().product::<usize>())
            .max()
            .unwrap_or(0);
        if end > words {
            return Err(Error::arg(
                "tensors_in_buffer",
                format!("parts end at element {end} of a buffer of {words}"),
            ));
        }
        let st = Arc::new(Storage::Wgpu(WgpuStorage::new(buffer, dtype, words)));
        Ok(parts
            .iter()
            .map(|(offset, shape)| {
                Tensor::from_storage(
                    st.clone(),
                    Layout::new(shape.clone(), contiguous_strides(shape), *offset),
                    Device::Wgpu(self.clone()),
                )
            })
            .collect())
    }
}

/// The buffer of a contiguous tensor on `d` and its element offset (copy with `contiguous` first
/// where the tensor may be a strided view).
pub fn tensor_buffer<'a>(
    d: &WgpuDevice,
    t: &'a Tensor,
    op: &'static str,
) -> Result<(&'a wgpu::Buffer, usize)> {
    if !t.is_contiguous() {
        return Err(Error::arg(op, "expected a contiguous tensor"));
    }
    Ok((storage(d, t, op)?.buffer(), t.layout().offset()))
}

/// How a family's backward kernels scatter gradients into shared cells.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GradScatter {
    /// Float atomics where the adapter has them, else compare-and-swap.
    Auto = 0,
    /// Always the compare-and-swap loop (to test that path on an adapter with float atomics).
    CompareSwap = 1,
}

/// A process-wide [`GradScatter`] choice for one kernel family (a `static` in its crate; default
/// [`GradScatter::Auto`]).
pub struct ScatterChoice(std::sync::atomic::AtomicU8);

impl ScatterChoice {
    pub const fn new() -> ScatterChoice {
        ScatterChoice(std::sync::atomic::AtomicU8::new(GradScatter::Auto as u8))
    }

    pub fn set(&self, mode: GradScatter) {
        self.0
            .store(mode as u8, std::sync::atomic::Ordering::Relaxed);
    }

    /// Whether the next backward on `d` uses float atomics.
    pub fn uses_float_atomics(&self, d: &WgpuDevice) -> bool {
        self.0.load(std::sync::atomic::Ordering::Relaxed) == GradScatter::Auto as u8
            && d.has_float32_atomics()
    }
}

impl Default for ScatterChoice {
    fn default() -> ScatterChoice {
        ScatterChoice::new()
    }
}

/// Parses and validates a composed WGSL source (e.g. one of a crate's [`Family`] compositions)
/// with naga and checks that it has every entry point of `entries`: the problems found, each
/// naming `name`; empty when it is sound. No GPU needed (for validation tests).
pub fn validate_wgsl(name: &str, source: &str, entries: &[&str]) -> Vec<String> {
    let module = match naga::front::wgsl::parse_str(source) {
        Ok(m) => m,
        Err(e) => {
            return vec![format!(
                "{name}: parse error:\n{}",
                e.emit_to_string(source)
            )]
        }
    };
    if let Err(e) = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    )
    .validate(&module)
    {
        return vec![format!(
            "{name}: validation error:\n{}",
            e.emit_to_string(source)
        )];
    }
    entries
        .iter()
        .filter(|entry| !module.entry_points.iter().any(|e| e.name == **entry))
        .map(|entry| format!("{name}: no entry point {entry}"))
        .collect()
}
