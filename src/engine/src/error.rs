//! Engine errors: every device failure becomes a value naming the op or tensor.

use std::fmt;

#[derive(Debug, Clone, PartialEq)]
pub enum EngineError {
    /// No adapter could be found (or none matched the requested name).
    NoAdapter(String),
    /// A wgpu validation, out-of-memory or internal error, with the op that raised it.
    Device { op: String, msg: String },
    /// The device was lost (driver reset, GPU removed).
    DeviceLost(String),
    /// A tensor larger than the adapter allows.
    TooLarge { tensor: String, bytes: u64, limit: u64 },
    /// Wrong shapes for an op.
    Shape { op: String, msg: String },
    /// An argument outside the range an op takes (a probability, auction parameters).
    Argument { op: String, msg: String },
    /// A kernel's invocations would loop more often than the adapter lets them.
    LoopLimit { op: String, trips: u64, limit: u64 },
}

pub type Result<T> = std::result::Result<T, EngineError>;

impl fmt::Display for EngineError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            EngineError::NoAdapter(m) => write!(f, "{m}"),
            EngineError::Device { op, msg } => {
                write!(f, "device error in {op}: {}", msg.replace('\n', " "))
            }
            EngineError::DeviceLost(m) => write!(f, "GPU device lost: {}", m.replace('\n', " ")),
            EngineError::TooLarge { tensor, bytes, limit } => write!(
                f,
                "tensor '{tensor}' needs {bytes} bytes, more than the adapter's limit of {limit} bytes per buffer (use a smaller batch or point count)"
            ),
            EngineError::Shape { op, msg } | EngineError::Argument { op, msg } => write!(f, "{op}: {msg}"),
            EngineError::LoopLimit { op, trips, limit } => write!(
                f,
                "{op}: needs {trips} loop trips per invocation; this adapter (llvmpipe) silently stops loops after {limit}"
            ),
        }
    }
}

impl std::error::Error for EngineError {}

/// Shorthand for a shape error.
pub fn shape_err<T>(op: &str, msg: impl Into<String>) -> Result<T> {
    Err(EngineError::Shape { op: op.to_string(), msg: msg.into() })
}

/// Shorthand for an argument error.
pub fn arg_err<T>(op: &str, msg: impl Into<String>) -> Result<T> {
    Err(EngineError::Argument { op: op.to_string(), msg: msg.into() })
}
