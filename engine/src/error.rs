//! Errors of the engine: every bad config, checkpoint or input is one of
//! these, naming what is wrong; GPU failures come through from the kernels.
//! The kind says whose the problem is: the caller's (`Config`, `Tensor`,
//! `Checkpoint`, `Io`, `Input`), the numbers' (`Numerics`), the device's
//! (`Gpu`) or d2vla's own (`Internal`).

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
    /// The caller's input is wrong (a shape, a value, a call out of turn).
    #[error("input: {0}")]
    Input(String),
    /// A pass produced non-finite values (diverging weights, a corrupt
    /// checkpoint): reported instead of returning them.
    #[error("numerics: {0}")]
    Numerics(String),
    #[error(transparent)]
    Gpu(#[from] d2vla_kernels::Error),
    /// An invariant of d2vla's own broke: a bug in d2vla, not in the
    /// caller's input or files (report it; retrying the same input gives the
    /// same error).
    #[error("internal error (a bug in d2vla): {0}")]
    Internal(String),
}

impl EngineError {
    /// The same error with `what` (say `"call 3"`) before its message, of
    /// the same kind: a lost device stays a GPU error, bad input stays
    /// input. GPU and I/O errors carry their source's own message and are
    /// returned as they are.
    pub fn context(self, what: impl std::fmt::Display) -> Self {
        use EngineError::*;
        match self {
            Config(m) => Config(format!("{what}: {m}")),
            Tensor {
                path,
                tensor,
                detail,
            } => Tensor {
                path,
                tensor,
                detail: format!("{what}: {detail}"),
            },
            Checkpoint { path, detail } => Checkpoint {
                path,
                detail: format!("{what}: {detail}"),
            },
            Input(m) => Input(format!("{what}: {m}")),
            Numerics(m) => Numerics(format!("{what}: {m}")),
            Internal(m) => Internal(format!("{what}: {m}")),
            e @ (Io { .. } | Gpu(_)) => e,
        }
    }
}

pub type Result<T, E = EngineError> = std::result::Result<T, E>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn context_keeps_the_kind() {
        let lost = EngineError::Gpu(d2vla_kernels::Error::DeviceLost("destroyed".into()));
        assert!(matches!(lost.context("call 1"), EngineError::Gpu(_)));
        let e = EngineError::Input("state must have 32 values".into()).context("call 2");
        assert!(
            matches!(&e, EngineError::Input(m) if m == "call 2: state must have 32 values"),
            "{e}"
        );
        let e = EngineError::Numerics("NaN".into()).context("call 3");
        assert!(
            matches!(&e, EngineError::Numerics(m) if m.starts_with("call 3")),
            "{e}"
        );
    }
}
