//! `lgaa-autodiff`: reverse-mode autodiff over `lgaa-tensor`.
//!
//! - [`Var`]: a tensor that may be tracked; `Var::param` makes a trainable leaf, `Var::constant` an
//!   untracked (frozen) value that gradients flow around.
//! - [`no_grad`] for passes that need no graph; [`Var::backward`] / [`Var::backward_into`] (gradient
//!   accumulation) return [`Gradients`] looked up by value.
//! - [`recompute::checkpoint`] for gradient checkpointing, [`custom::CustomOp`] for fused ops with
//!   their own kernels, [`gradcheck::gradcheck`] for finite-difference checks.

pub mod custom;
pub mod gradcheck;
mod graph;
pub mod ops;
pub mod recompute;

pub use custom::{apply_custom, CustomOp};
pub use gradcheck::{gradcheck, GradcheckReport};
pub use graph::{is_grad_enabled, no_grad, BackwardFn, GradModeGuard, Gradients, Var};
pub use recompute::{checkpoint, checkpoint_one};
