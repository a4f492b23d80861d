//! Differentiable ops on `Var`, one file per family mirroring `lgaa_tensor::ops`.

pub mod conv;
pub mod elementwise;
pub mod matmul;
pub mod norm;
pub mod reduce;
pub mod shape;
