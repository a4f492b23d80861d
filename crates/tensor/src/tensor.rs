//! The `Tensor` handle: shared storage + layout. Cloning is an `Arc` bump; views share storage.

use crate::layout::{numel, Layout};
use crate::storage::{CpuStorage, Storage};
use crate::{rng, DType, Device, Element, Error, Result};
use half::{bf16, f16};
use std::borrow::Cow;
use std::sync::Arc;

#[derive(Clone)]
pub struct Tensor(Arc<Inner>);

struct Inner {
    storage: Arc<Storage>,
    layout: Layout,
    device: Device,
}

/// Calls `$body` with `$T` bound to the Rust type of a dtype.
#[macro_export]
macro_rules! with_dtype {
    ($dt:expr, $T:ident => $body:expr) => {
        match $dt {
            $crate::DType::F32 => {
                type $T = f32;
                $body
            }
            $crate::DType::F64 => {
                type $T = f64;
                $body
            }
            $crate::DType::F16 => {
                type $T = $crate::half::f16;
                $body
            }
            $crate::DType::BF16 => {
                type $T = $crate::half::bf16;
                $body
            }
            $crate::DType::U32 => {
                type $T = u32;
                $body
            }
            $crate::DType::I64 => {
                type $T = i64;
                $body
            }
        }
    };
}

impl std::fmt::Debug for Tensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Tensor[{:?}, {}, {}]",
            self.shape(),
            self.dtype(),
            self.device()
        )
    }
}

impl Tensor {
    pub fn from_storage(storage: Arc<Storage>, layout: Layout, device: Device) -> Tensor {
        Tensor(Arc::new(Inner {
            storage,
            layout,
            device,
        }))
    }

    pub(crate) fn from_cpu(storage: CpuStorage, shape: &[usize]) -> Tensor {
        Tensor::from_storage(
            Arc::new(Storage::Cpu(storage)),
            Layout::contiguous(shape),
            Device::Cpu,
        )
    }

    /// A contiguous CPU tensor from a vector, which must hold exactly `shape`'s element count.
    pub fn from_vec<T: Element>(data: Vec<T>, shape: &[usize]) -> Result<Tensor> {
        if data.len() != numel(shape) {
            return Err(Error::shape(
                "from_vec",
                format!("{} elements for shape {shape:?}", data.len()),
            ));
        }
        Ok(Tensor::from_cpu(CpuStorage::from_vec(data), shape))
    }

    pub fn from_slice<T: Element>(data: &[T], shape: &[usize]) -> Result<Tensor> {
        Tensor::from_vec(data.to_vec(), shape)
    }

    pub fn scalar<T: Element>(v: T) -> Tensor {
        Tensor::from_cpu(CpuStorage::from_vec(vec![v]), &[])
    }

    pub fn full(value: f64, shape: &[usize], dtype: DType, device: &Device) -> Result<Tensor> {
        let n = numel(shape);
        let t = with_dtype!(dtype, T => Tensor::from_cpu(CpuStorage::from_vec(vec![T::cast_f64(value); n]), shape));
        t.to_device(device)
    }

    pub fn zeros(shape: &[usize], dtype: DType, device: &Device) -> Result<Tensor> {
        Tensor::full(0.0, shape, dtype, device)
    }

    pub fn ones(shape: &[usize], dtype: DType, device: &Device) -> Result<Tensor> {
        Tensor::full(1.0, shape, dtype, device)
    }

    pub fn zeros_like(&self) -> Result<Tensor> {
        Tensor::zeros(self.shape(), self.dtype(), self.device())
    }

    pub fn ones_like(&self) -> Result<Tensor> {
        Tensor::ones(self.shape(), self.dtype(), self.device())
    }

    /// `start, start + step, …` up to (excluding) `end`.
    pub fn arange(
        start: f64,
        end: f64,
        step: f64,
        dtype: DType,
        device: &Device,
    ) -> Result<Tensor> {
        if step == 0.0 || !step.is_finite() || !start.is_finite() || !end.is_finite() {
            return Err(Error::arg(
                "arange",
                format!("start {start}, end {end}, step {step}"),
            ));
        }
        let n = ((end - start) / step).ceil().max(0.0) as usize;
        let t = with_dtype!(dtype, T => {
            let v: Vec<T> = (0..n).map(|i| T::cast_f64(start + i as f64 * step)).collect();
            Tensor::from_cpu(CpuStorage::from_vec(v), &[n])
        });
        t.to_device(device)
    }

    /// Uniform in [lo, hi), counter-based (see `rng`): independent of thread count.
    pub fn rand(
        seed: u64,
        lo: f64,
        hi: f64,
        shape: &[usize],
        dtype: DType,
        device: &Device,
    ) -> Result<Tensor> {
        Tensor::generate(shape, dtype, device, |i| {
            lo + (hi - lo) * rng::uniform(seed, i)
        })
    }

    /// Normal with the given mean and standard deviation, counter-based (see `rng`).
    pub fn randn(
        seed: u64,
        mean: f64,
        std: f64,
        shape: &[usize],
        dtype: DType,
        device: &Device,
    ) -> Result<Tensor> {
        Tensor::generate(shape, dtype, device, |i| mean + std * rng::normal(seed, i))
    }

    fn generate(
        shape: &[usize],
        dtype: DType,
        device: &Device,
        f: impl Fn(u64) -> f64 + Sync,
    ) -> Result<Tensor> {
        use rayon::prelude::*;
        if !dtype.is_float() {
            return Err(Error::dtype("rand", dtype));
        }
        let n = numel(shape);
        let t = with_dtype!(dtype, T => {
            let v: Vec<T> = (0..n as u64).into_par_iter().map(|i| T::cast_f64(f(i))).collect();
            Tensor::from_cpu(CpuStorage::from_vec(v), shape)
        });
        t.to_device(device)
    }

    // ----- accessors -------------------------------------------------------------------------

    pub fn shape(&self) -> &[usize] {
        self.0.layout.shape()
    }
    pub fn dims(&self) -> &[usize] {
        self.shape()
    }
    pub fn dim(&self, d: usize) -> Result<usize> {
        self.shape()
            .get(d)
            .copied()
            .ok_or_else(|| Error::shape("dim", format!("dim {d} of shape {:?}", self.shape())))
    }
    pub fn rank(&self) -> usize {
        self.shape().len()
    }
    pub fn numel(&self) -> usize {
        self.0.layout.numel()
    }
    pub fn dtype(&self) -> DType {
        self.0.storage.dtype()
    }
    pub fn device(&self) -> &Device {
        &self.0.device
    }
    pub fn layout(&self) -> &Layout {
        &self.0.layout
    }
    pub fn storage(&self) -> &Arc<Storage> {
        &self.0.storage
    }
    pub fn is_contiguous(&self) -> bool {
        self.0.layout.is_contiguous()
    }
    /// Whether two tensors share storage (views of one another).
    pub fn same_storage(&self, other: &Tensor) -> bool {
        Arc::ptr_eq(&self.0.storage, &other.0.storage)
    }

    pub(crate) fn cpu(&self, op: &'static str) -> Result<&CpuStorage> {
        match &*self.0.storage {
            Storage::Cpu(s) => Ok(s),
            #[allow(unreachable_patterns)]
            _ => Err(Error::NotOnDevice {
                op,
                device: self.device().to_string(),
            }),
        }
    }

    /// Resolve a possibly negative axis.
    pub fn axis(&self, op: &'static str, d: isize) -> Result<usize> {
        let r = self.rank() as isize;
        let a = if d < 0 { d + r } else { d };
        if a < 0 || a >= r.max(1) {
            return Err(Error::shape(
                op,
                format!("axis {d} out of range for shape {:?}", self.shape()),
            ));
        }
        Ok(a as usize)
    }

    // ----- views -----------------------------------------------------------------------------

    fn with_layout(&self, layout: Layout) -> Tensor {
        Tensor::from_storage(self.0.storage.clone(), layout, self.0.device.clone())
    }

    pub fn permute(&self, dims: &[usize]) -> Result<Tensor> {
        Ok(self.with_layout(self.layout().permute(dims)?))
    }

    pub fn transpose(&self, a: usize, b: usize) -> Result<Tensor> {
        let mut dims: Vec<usize> = (0..self.rank()).collect();
        if a >= dims.len() || b >= dims.len() {
            return Err(Error::shape(
                "transpose",
                format!("dims {a}, {b} of shape {:?}", self.shape()),
            ));
        }
        dims.swap(a, b);
        self.permute(&dims)
    }

    /// Swap the last two dimensions.
    pub fn t(&self) -> Result<Tensor> {
        let r = self.rank();
        if r < 2 {
            return Err(Error::shape(
                "t",
                format!("needs rank ≥ 2, got {:?}", self.shape()),
            ));
        }
        self.transpose(r - 2, r - 1)
    }

    pub fn narrow(&self, dim: usize, start: usize, len: usize) -> Result<Tensor> {
        Ok(self.with_layout(self.layout().narrow(dim, start, len)?))
    }

    pub fn broadcast_to(&self, shape: &[usize]) -> Result<Tensor> {
        Ok(self.with_layout(self.layout().broadcast_to(shape)?))
    }

    /// Reshape; a view for contiguous data, a copy otherwise (as torch `reshape`).
    pub fn reshape(&self, shape: &[usize]) -> Result<Tensor> {
        if numel(shape) != self.numel() {
            return Err(Error::shape(
                "reshape",
                format!(
                    "{:?} ({} elements) to {shape:?}",
                    self.shape(),
                    self.numel()
                ),
            ));
        }
        match self.layout().reshape(shape) {
            Some(l) => Ok(self.with_layout(l)),
            None => self.contiguous()?.reshape(shape),
        }
    }

    pub fn flatten_all(&self) -> Result<Tensor> {
        self.reshape(&[self.numel()])
    }

    pub fn unsqueeze(&self, dim: usize) -> Result<Tensor> {
        if dim > self.rank() {
            return Err(Error::shape(
                "unsqueeze",
                format!("dim {dim} for shape {:?}", self.shape()),
            ));
        }
        let mut shape = self.shape().to_vec();
        let mut strides = self.layout().strides().to_vec();
        let s = if dim < shape.len() {
            shape[dim] * strides[dim]
        } else {
            1
        };
        shape.insert(dim, 1);
        strides.insert(dim, s);
        Ok(self.with_layout(Layout::new(shape, strides, self.layout().offset())))
    }

    pub fn squeeze(&self, dim: usize) -> Result<Tensor> {
        if dim >= self.rank() || self.shape()[dim] != 1 {
            return Err(Error::shape(
                "squeeze",
                format!("dim {dim} of shape {:?} is not 1", self.shape()),
            ));
        }
        let mut shape = self.shape().to_vec();
        let mut strides = self.layout().strides().to_vec();
        shape.remove(dim);
        strides.remove(dim);
        Ok(self.with_layout(Layout::new(shape, strides, self.layout().offset())))
    }

    // ----- data movement -----------------------------------------------------------------------

    /// A contiguous tensor with the same values (the same handle when already contiguous).
    pub fn contiguous(&self) -> Result<Tensor> {
        if self.is_contiguous() {
            return Ok(self.clone());
        }
        self.device().backend().contiguous(self)
    }

    /// Row-major copy of a CPU tensor's elements.
    fn gather_cpu<T: Element>(&self, op: &'static str) -> Result<Vec<T>> {
        let src = self.cpu(op)?.slice::<T>()?;
        let mut out = Vec::with_capacity(self.numel());
        self.layout().for_each_run(|start, len, stride| {
            if stride == 1 {
                out.extend_from_slice(&src[start..start + len]);
            } else {
                out.extend((0..len).map(|i| src[start + i * stride]));
            }
        });
        Ok(out)
    }

    /// Contiguous elements of a CPU tensor of dtype `T`, borrowed when possible.
    pub fn cpu_data<T: Element>(&self, op: &'static str) -> Result<Cow<'_, [T]>> {
        let s = self.cpu(op)?;
        if s.dtype() != T::DTYPE {
            return Err(Error::DType {
                op,
                dtype: s.dtype(),
                details: format!(" (expected {})", T::DTYPE),
            });
        }
        if self.is_contiguous() {
            let o = self.layout().offset();
            return Ok(Cow::Borrowed(&s.slice::<T>()?[o..o + self.numel()]));
        }
        Ok(Cow::Owned(self.gather_cpu::<T>(op)?))
    }

    /// Copy the elements to the host as `T`, casting from the tensor's dtype.
    pub fn to_vec<T: Element>(&self) -> Result<Vec<T>> {
        let t = self.to_device(&Device::Cpu)?.to_dtype(T::DTYPE)?;
        Ok(t.cpu_data::<T>("to_vec")?.into_owned())
    }

    pub fn to_vec_f64(&self) -> Result<Vec<f64>> {
        self.to_vec::<f64>()
    }

    /// The single value of a one-element tensor.
    pub fn to_scalar_f64(&self) -> Result<f64> {
        if self.numel() != 1 {
            return Err(Error::shape(
                "to_scalar",
                format!("shape {:?} has {} elements", self.shape(), self.numel()),
            ));
        }
        Ok(self.to_vec_f64()?[0])
    }

    /// Cast with round-to-nearest-even (float → float) or truncation toward zero (float → int).
    pub fn to_dtype(&self, dtype: DType) -> Result<Tensor> {
        if dtype == self.dtype() {
            return Ok(self.clone());
        }
        self.device().backend().to_dtype(self, dtype)
    }

    /// The operands of one op in their common dtype ([`DType::mixed_with`]): half-precision
    /// operands next to f32/f64 ones are converted for this call only (the caller's tensors keep
    /// their storage); equal dtypes are returned as they are (`Arc` clones). A pair that does not
    /// mix is returned unchanged, for the op's own dtype check to report.
    pub fn widen_mixed<const K: usize>(ts: [&Tensor; K]) -> Result<[Tensor; K]> {
        let common = ts
            .iter()
            .try_fold(ts[0].dtype(), |d, t| d.mixed_with(t.dtype()));
        let mut out: [Tensor; K] = ts.map(|t| t.clone());
        if let Some(dt) = common {
            for t in out.iter_mut() {
                if t.dtype() != dt {
                    *t = t.widened(dt)?;
                }
            }
        }
        Ok(out)
    }

    /// `to_dtype(dt)` that keeps a CPU view's layout (a transposed weight stays transposed), so an
    /// op sees the same strides as for a tensor stored in `dt` and computes bit-identically; views
    /// of much larger storage are gathered instead.
    fn widened(&self, dt: DType) -> Result<Tensor> {
        if let Storage::Cpu(s) = &*self.0.storage {
            let len = s.len();
            if len <= 2 * self.numel() {
                let whole = Tensor::from_storage(
                    self.0.storage.clone(),
                    Layout::contiguous(&[len]),
                    Device::Cpu,
                )
                .to_dtype(dt)?;
                return Ok(whole.with_layout(self.layout().clone()));
            }
        }
        self.to_dtype(dt)
    }

    /// This tensor on `device`: the only way data moves between devices (a download by the
    /// source's backend, then an upload by the target's).
    pub fn to_device(&self, device: &Device) -> Result<Tensor> {
        if self.device().same(device) {
            return Ok(self.clone());
        }
        let host = self.device().backend().download(self)?;
        device.backend().upload(&host.contiguous()?)
    }

    /// Mutable access to the elements when this handle owns its storage exclusively and covers it
    /// contiguously (the optimizer's in-place update path); `None` otherwise.
    pub fn cpu_data_mut<T: Element>(&mut self) -> Option<&mut [T]> {
        if !self.is_contiguous() || self.layout().offset() != 0 {
            return None;
        }
        let n = self.numel();
        let inner = Arc::get_mut(&mut self.0)?;
        match Arc::get_mut(&mut inner.storage)? {
            Storage::Cpu(s) if s.len() == n => s.slice_mut::<T>().ok(),
            _ => None,
        }
    }
}

/// The CPU kernel of [`Tensor::contiguous`].
pub(crate) fn contiguous_cpu(t: &Tensor) -> Result<Tensor> {
    with_dtype!(t.dtype(), T => Tensor::from_vec(t.gather_cpu::<T>("contiguous")?, t.shape()))
}

/// The CPU kernel of [`Tensor::to_dtype`].
pub(crate) fn to_dtype_cpu(t: &Tensor, dtype: DType) -> Result<Tensor> {
    let src = t.dtype();
    let out = with_dtype!(src, S => {
        let data = t.cpu_data::<S>("to_dtype")?;
        with_dtype!(dtype, D => {
            let v: Vec<D> = cast_slice::<S, D>(&data);
            Tensor::from_vec(v, t.shape())?
        })
    });
    Ok(out)
}

/// Elementwise dtype conversion. Float → half uses the `half` crate's round-to-nearest-even;
/// f64 → f32 is the hardware RNE conversion.
pub(crate) fn cast_slice<S: Element, D: Element>(src: &[S]) -> Vec<D> {
    use std::any::TypeId;
    let (s, d) = (TypeId::of::<S>(), TypeId::of::<D>());
    if s == TypeId::of::<f32>() && d == TypeId::of::<f16>() {
        let x: &[f32] = bytemuck::cast_slice(src);
        let v: Vec<f16> = x.iter().map(|&v| f16::from_f32(v)).collect();
        return bytemuck::cast_vec(v);
    }
    if s == TypeId::of::<f32>() && d == TypeId::of::<bf16>() {
        let x: &[f32] = bytemuck::cast_slice(src);
        let v: Vec<bf16> = x.iter().map(|&v| bf16::from_f32(v)).collect();
        return bytemuck::cast_vec(v);
    }
    if s == TypeId::of::<f16>() && d == TypeId::of::<f32>() {
        let x: &[f16] = bytemuck::cast_slice(src);
        let v: Vec<f32> = x.iter().map(|&v| v.to_f32()).collect();
        return bytemuck::cast_vec(v);
    }
    if s == TypeId::of::<bf16>() && d == TypeId::of::<f32>() {
        let x: &[bf16] = bytemuck::cast_slice(src);
        let v: Vec<f32> = x.iter().map(|&v| v.to_f32()).collect();
        return bytemuck::cast_vec(v);
    }
    // i64 ↔ f64 through f64 loses integers above 2^53; indices never get there.
    src.iter().map(|&v| D::cast_f64(v.as_f64())).collect()
}
