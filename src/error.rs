//! Library errors.

use thiserror::Error;

/// Errors of the TRIAGE library; each message names the problem and, where there is one, the fix.
#[derive(Debug, Error)]
pub enum TriageError {
    #[error("shape mismatch: {0}")]
    Shape(String),
    #[error("numeric problem: {0}")]
    Numeric(String),
    #[error("configuration error: {0}")]
    Config(String),
    #[error("no GPU adapter: {0}")]
    NoAdapter(String),
    #[error("GPU error: {0}")]
    Gpu(String),
    /// The GPU device stopped answering: a driver reset, a GPU removed or hung.
    #[error(
        "the GPU device was lost ({0}): rerun with `--backend cpu`, or `--backend auto` (a GPU where one opens, \
         else the CPU); `evaluate --resume` keeps the cells already finished. `triage adapters` lists the GPUs this machine sees"
    )]
    DeviceLost(String),
    #[error("batch of {requested} environments exceeds the backend's capacity of {capacity}; create the backend with a larger capacity")]
    Capacity { requested: usize, capacity: usize },
    #[error("worker error: {0}")]
    Worker(String),
    /// The OS's reason is in the message, and not also the error's `source`: a chain printed in
    /// full (`{:#}`) would give it twice.
    #[error("I/O error on {path}: {reason}")]
    Io { path: String, reason: std::io::Error },
    /// An error with what was being done when it happened (the inner error's message follows).
    #[error("{what}: {inner}")]
    During { what: String, inner: Box<TriageError> },
}

impl TriageError {
    /// This error, prefixed by what was being done (`cell 3/20 vanilla / sensor / alpha 0.3`).
    pub fn context(self, what: &str) -> TriageError {
        TriageError::During { what: what.to_string(), inner: Box::new(self) }
    }
}

/// Library result type.
pub type Result<T, E = TriageError> = std::result::Result<T, E>;
