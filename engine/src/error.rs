//! Errors of the engine: every bad config, checkpoint or input is one of
//! these, naming what is wrong; GPU failures come through from the kernels.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum EngineError {
    #[error("config: {0}")]
    Config(String),
    /// A checkpoint problem tied to one tensor (missing, shape, dtype, data).
    #[error("checkpoint {path}: tensor {tensor}: {detail}")]
    Tensor {
        path: String,
        tensor: String,
        detail: String,
    },
    /// A checkpoint problem of the file as a whole (unreadable, corrupt header, metadata).
    #[error("checkpoint {path}: {detail}")]
    Checkpoint { path: String, detail: String },
    #[error("I/O on {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("input: {0}")]
    Input(String),
    /// A pass produced non-finite values (diverging weights, a corrupt
    /// checkpoint): reported instead of returning them.
    #[error("numerics: {0}")]
    Numerics(String),
    /// A broken invariant of d2vla itself (a bug, not the caller's input).
    #[error("internal: {0}")]
    Internal(String),
    #[error(transparent)]
    Gpu(#[from] d2vla_kernels::Error),
}

pub type Result<T, E = EngineError> = std::result::Result<T, E>;
