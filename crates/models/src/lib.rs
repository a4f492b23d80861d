//! `lgaa-models`: the networks of LGAA, written with PyTorch's module names so checkpoints load by
//! walking a prefix path ([`params::VarBuilder`]).
//!
//! - [`params`]: the parameter store (load/save, frozen vs trainable, random init, shape-only meta
//!   mode, one error for every mismatch);
//! - [`checkpoint`]: PyTorch zip checkpoints read without Python (restricted unpickler).

pub mod checkpoint;
pub mod params;

pub use params::{Init, ParamInfo, ParamStore, Selection, Unused, VarBuilder};
