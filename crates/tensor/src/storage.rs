//! Device storage. CPU storage is a typed vector or an aligned window into a memory-mapped file
//! (zero-copy safetensors loading); wgpu storage is a GPU buffer.

use crate::memory;
use crate::{DType, Element, Error, Result};
use half::{bf16, f16};
use std::sync::Arc;

pub enum CpuData {
    F32(Vec<f32>),
    F64(Vec<f64>),
    F16(Vec<f16>),
    BF16(Vec<bf16>),
    U32(Vec<u32>),
    I64(Vec<i64>),
    /// `len` elements of `dtype` starting at byte `start` of a mapped file; `start` is aligned to the
    /// element size (checked when the view is built).
    Mapped {
        map: Arc<memmap2::Mmap>,
        start: usize,
        len: usize,
        dtype: DType,
    },
}

pub struct CpuStorage {
    data: CpuData,
}

impl CpuStorage {
    pub fn from_vec<T: Element>(v: Vec<T>) -> Self {
        let bytes = v.len() * std::mem::size_of::<T>();
        memory::on_alloc(bytes);
        let any: Box<dyn std::any::Any> = Box::new(v);
        let data = match T::DTYPE {
            DType::F32 => CpuData::F32(*any.downcast().unwrap()), // invariant: T::DTYPE names T
            DType::F64 => CpuData::F64(*any.downcast().unwrap()),
            DType::F16 => CpuData::F16(*any.downcast().unwrap()),
            DType::BF16 => CpuData::BF16(*any.downcast().unwrap()),
            DType::U32 => CpuData::U32(*any.downcast().unwrap()),
            DType::I64 => CpuData::I64(*any.downcast().unwrap()),
        };
        CpuStorage { data }
    }

    pub fn mapped(map: Arc<memmap2::Mmap>, start: usize, len: usize, dtype: DType) -> Result<Self> {
        let base = map.as_ptr() as usize;
        if (base + start) % dtype.size_in_bytes() != 0
            || start + len * dtype.size_in_bytes() > map.len()
        {
            return Err(Error::arg(
                "CpuStorage::mapped",
                "unaligned or out-of-range window",
            ));
        }
        Ok(CpuStorage {
            data: CpuData::Mapped {
                map,
                start,
                len,
                dtype,
            },
        })
    }

    pub fn dtype(&self) -> DType {
        match &self.data {
            CpuData::F32(_) => DType::F32,
            CpuData::F64(_) => DType::F64,
            CpuData::F16(_) => DType::F16,
            CpuData::BF16(_) => DType::BF16,
            CpuData::U32(_) => DType::U32,
            CpuData::I64(_) => DType::I64,
            CpuData::Mapped { dtype, .. } => *dtype,
        }
    }

    pub fn len(&self) -> usize {
        match &self.data {
            CpuData::F32(v) => v.len(),
            CpuData::F64(v) => v.len(),
            CpuData::F16(v) => v.len(),
            CpuData::BF16(v) => v.len(),
            CpuData::U32(v) => v.len(),
            CpuData::I64(v) => v.len(),
            CpuData::Mapped { len, .. } => *len,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn is_mapped(&self) -> bool {
        matches!(self.data, CpuData::Mapped { .. })
    }

    /// Typed view of the whole storage. Errors if `T` is not the storage dtype.
    pub fn slice<T: Element>(&self) -> Result<&[T]> {
        let dt = self.dtype();
        if dt != T::DTYPE {
            return Err(Error::DTypeMismatch {
                op: "storage access",
                lhs: dt,
                rhs: T::DTYPE,
            });
        }
        let bytes: &[u8] = match &self.data {
            CpuData::F32(v) => bytemuck::cast_slice(v),
            CpuData::F64(v) => bytemuck::cast_slice(v),
            CpuData::F16(v) => bytemuck::cast_slice(v),
            CpuData::BF16(v) => bytemuck::cast_slice(v),
            CpuData::U32(v) => bytemuck::cast_slice(v),
            CpuData::I64(v) => bytemuck::cast_slice(v),
            CpuData::Mapped {
                map,
                start,
                len,
                dtype,
            } => &map[*start..*start + len * dtype.size_in_bytes()],
        };
        // invariant: alignment checked at construction, dtype checked above.
        Ok(bytemuck::cast_slice(bytes))
    }

    /// Mutable typed view; mapped storage is read-only and is copied into an owned vector first.
    pub fn slice_mut<T: Element>(&mut self) -> Result<&mut [T]> {
        if let CpuData::Mapped { .. } = self.data {
            let owned: Vec<T> = self.slice::<T>()?.to_vec();
            *self = CpuStorage::from_vec(owned);
        }
        let dt = self.dtype();
        if dt != T::DTYPE {
            return Err(Error::DTypeMismatch {
                op: "storage access",
                lhs: dt,
                rhs: T::DTYPE,
            });
        }
        let bytes: &mut [u8] = match &mut self.data {
            CpuData::F32(v) => bytemuck::cast_slice_mut(v),
            CpuData::F64(v) => bytemuck::cast_slice_mut(v),
            CpuData::F16(v) => bytemuck::cast_slice_mut(v),
            CpuData::BF16(v) => bytemuck::cast_slice_mut(v),
            CpuData::U32(v) => bytemuck::cast_slice_mut(v),
            CpuData::I64(v) => bytemuck::cast_slice_mut(v),
            CpuData::Mapped { .. } => unreachable!("converted to owned above"),
        };
        Ok(bytemuck::cast_slice_mut(bytes))
    }

    pub fn bytes(&self) -> &[u8] {
        match &self.data {
            CpuData::F32(v) => bytemuck::cast_slice(v),
            CpuData::F64(v) => bytemuck::cast_slice(v),
            CpuData::F16(v) => bytemuck::cast_slice(v),
            CpuData::BF16(v) => bytemuck::cast_slice(v),
            CpuData::U32(v) => bytemuck::cast_slice(v),
            CpuData::I64(v) => bytemuck::cast_slice(v),
            CpuData::Mapped {
                map,
                start,
                len,
                dtype,
            } => &map[*start..*start + len * dtype.size_in_bytes()],
        }
    }
}

impl Drop for CpuStorage {
    fn drop(&mut self) {
        if !self.is_mapped() {
            memory::on_free(self.len() * self.dtype().size_in_bytes());
        }
    }
}

pub enum Storage {
    Cpu(CpuStorage),
    #[cfg(feature = "wgpu")]
    Wgpu(crate::wgpu::WgpuStorage),
}

impl Storage {
    pub fn dtype(&self) -> DType {
        match self {
            Storage::Cpu(s) => s.dtype(),
            #[cfg(feature = "wgpu")]
            Storage::Wgpu(s) => s.dtype(),
        }
    }
}
