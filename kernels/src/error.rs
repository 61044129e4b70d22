//! Errors of the kernel layer. Every GPU failure (validation, out of memory,
//! device loss) and every bad argument becomes one of these; nothing here
//! panics on user input.

use thiserror::Error;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum Error {
    #[error("no GPU adapter found{}: {detail}", backend.as_ref().map(|b| format!(" for backend {b}")).unwrap_or_default())]
    NoAdapter {
        backend: Option<String>,
        detail: String,
    },
    #[error("could not open a device on adapter '{adapter}': {reason}")]
    RequestDevice { adapter: String, reason: String },
    #[error("GPU validation error in {context}: {message}")]
    Validation { context: String, message: String },
    #[error("GPU out of memory in {context}")]
    OutOfMemory { context: String },
    #[error("GPU internal error in {context}: {message}")]
    Internal { context: String, message: String },
    #[error("GPU device lost: {0}")]
    DeviceLost(String),
    #[error("{op}: shape mismatch: {detail}")]
    Shape { op: &'static str, detail: String },
    #[error("{op}: dtype mismatch: expected {expected}, found {found}")]
    DType {
        op: &'static str,
        expected: String,
        found: String,
    },
    #[error(
        "{what} needs {needed} bytes in one binding, above the adapter's limit of {limit} bytes"
    )]
    TooLarge {
        what: String,
        needed: u64,
        limit: u64,
    },
    #[error("{op}: {detail}")]
    Invalid { op: &'static str, detail: String },
    #[error("reading back from the GPU failed: {0}")]
    Readback(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// A version [`crate::KernelChoice`] was told to run (through
    /// `D2VLA_KERNELS` or [`crate::Kernels::with_choice`]) that `family`
    /// does not have.
    pub(crate) fn version(family: &str, detail: impl std::fmt::Display) -> Self {
        Error::Invalid {
            op: "D2VLA_KERNELS",
            detail: format!("{family}: {detail}"),
        }
    }

    pub(crate) fn shape(op: &'static str, detail: impl Into<String>) -> Self {
        Error::Shape {
            op,
            detail: detail.into(),
        }
    }
}
