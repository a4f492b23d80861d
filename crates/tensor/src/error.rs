//! Errors name the op, the shapes and the dtypes involved, so a shape bug surfaces at the call site.

use crate::DType;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{op}: shape mismatch: {details}")]
    Shape { op: &'static str, details: String },
    #[error("{op}: unsupported dtype {dtype}{details}")]
    DType {
        op: &'static str,
        dtype: DType,
        details: String,
    },
    #[error("{op}: dtype mismatch: {lhs} vs {rhs}")]
    DTypeMismatch {
        op: &'static str,
        lhs: DType,
        rhs: DType,
    },
    #[error("{op}: device mismatch: {lhs} vs {rhs}")]
    DeviceMismatch {
        op: &'static str,
        lhs: String,
        rhs: String,
    },
    #[error("{op}: not implemented on device {device}")]
    NotOnDevice { op: &'static str, device: String },
    #[error("{op}: invalid argument: {details}")]
    Arg { op: &'static str, details: String },
    #[error("{path}: {details}")]
    File { path: String, details: String },
    #[error("wgpu: {0}")]
    Wgpu(String),
    #[error("{context}: {source}")]
    Io {
        context: String,
        source: std::io::Error,
    },
    /// A kernel would bind a buffer past the adapter's per-binding limit
    /// (`max_storage_buffer_binding_size`). Ops that can split their work catch it and run in
    /// chunks (`wgpu::ops` module docs); it reaches the caller only when one slice is too big.
    #[error(
        "{op}: a storage buffer of {bytes} bytes exceeds the adapter's max_storage_buffer_binding_size \
         of {limit} bytes ({adapter}) and this op cannot split it further: use smaller tensors \
         (e.g. a smaller batch or resolution)"
    )]
    BindingLimit {
        op: String,
        bytes: u64,
        limit: u64,
        adapter: String,
    },
    /// The computation since the last synchronisation ran with a guess (e.g. a buffer capacity)
    /// that turned out too small; the guess has been corrected and running it again succeeds.
    #[error("{op}: {details} (recompute: the guess has been corrected)")]
    Retry { op: &'static str, details: String },
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn shape(op: &'static str, details: impl Into<String>) -> Self {
        Error::Shape {
            op,
            details: details.into(),
        }
    }
    pub fn arg(op: &'static str, details: impl Into<String>) -> Self {
        Error::Arg {
            op,
            details: details.into(),
        }
    }
    pub fn dtype(op: &'static str, dtype: DType) -> Self {
        Error::DType {
            op,
            dtype,
            details: String::new(),
        }
    }
    /// Whether recomputing the work since the last synchronisation will succeed
    /// ([`Error::Retry`]).
    pub fn is_retry(&self) -> bool {
        matches!(self, Error::Retry { .. })
    }
    pub fn file(path: impl std::fmt::Display, details: impl Into<String>) -> Self {
        Error::File {
            path: path.to_string(),
            details: details.into(),
        }
    }
}

/// Shorthand for returning an argument error.
#[macro_export]
macro_rules! bail_arg {
    ($op:expr, $($fmt:tt)*) => {
        return Err($crate::Error::arg($op, format!($($fmt)*)))
    };
}

/// Shorthand for returning a shape error.
#[macro_export]
macro_rules! bail_shape {
    ($op:expr, $($fmt:tt)*) => {
        return Err($crate::Error::shape($op, format!($($fmt)*)))
    };
}
