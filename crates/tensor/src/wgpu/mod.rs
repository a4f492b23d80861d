//! The wgpu device (placeholder until the backend lands).
use crate::DType;

#[derive(Clone)]
pub struct WgpuDevice;
impl WgpuDevice {
    pub fn same(&self, _other: &WgpuDevice) -> bool { true }
    pub fn name(&self) -> String { "unavailable".into() }
}
pub struct WgpuStorage { dtype: DType }
impl WgpuStorage { pub fn dtype(&self) -> DType { self.dtype } }
pub mod ops {
    use super::WgpuDevice;
    use crate::{DType, Error, Result, Tensor};
    fn na(op: &'static str) -> Error { Error::NotOnDevice { op, device: "wgpu".into() } }
    pub fn contiguous(_d: &WgpuDevice, _t: &Tensor) -> Result<Tensor> { Err(na("contiguous")) }
    pub fn to_dtype(_d: &WgpuDevice, _t: &Tensor, _dt: DType) -> Result<Tensor> { Err(na("to_dtype")) }
    pub fn upload(_d: &WgpuDevice, _t: &Tensor) -> Result<Tensor> { Err(na("upload")) }
    pub fn download(_d: &WgpuDevice, _t: &Tensor) -> Result<Tensor> { Err(na("download")) }
    use crate::{BinaryOp, UnaryOp, ops::reduce::ReduceOp};
    pub fn unary(_d: &WgpuDevice, _t: &Tensor, _op: UnaryOp) -> Result<Tensor> { Err(na("unary")) }
    pub fn unary_backward(_d: &WgpuDevice, _t: &Tensor, _op: UnaryOp, _g: &Tensor) -> Result<Tensor> { Err(na("unary_backward")) }
    pub fn binary(_d: &WgpuDevice, _a: &Tensor, _b: &Tensor, _op: BinaryOp) -> Result<Tensor> { Err(na("binary")) }
    pub fn binary_backward(_d: &WgpuDevice, _a: &Tensor, _b: &Tensor, _op: BinaryOp, _g: &Tensor) -> Result<(Tensor, Tensor)> { Err(na("binary_backward")) }
    pub fn reduce(_d: &WgpuDevice, _t: &Tensor, _op: ReduceOp, _axes: &[usize], _k: bool) -> Result<Tensor> { Err(na("reduce")) }
    pub fn softmax(_d: &WgpuDevice, _t: &Tensor, _axis: usize, _log: bool) -> Result<Tensor> { Err(na("softmax")) }
    pub fn softmax_backward(_d: &WgpuDevice, _y: &Tensor, _g: &Tensor, _axis: usize, _log: bool) -> Result<Tensor> { Err(na("softmax_backward")) }
    pub fn matmul(_d: &WgpuDevice, _a: &Tensor, _b: &Tensor, _batch: &[usize]) -> Result<Tensor> { Err(na("matmul")) }
    pub fn cat(_d: &WgpuDevice, _t: &[&Tensor], _dim: usize) -> Result<Tensor> { Err(na("cat")) }
}
pub mod ops_stub_ext {}
