//! Op families, one file each: the public op, its CPU kernel and its fused backward kernel live
//! together; wgpu dispatch goes through `crate::wgpu::ops`.

pub mod binary;
pub mod index;
pub mod matmul;
pub mod reduce;
pub mod unary;
