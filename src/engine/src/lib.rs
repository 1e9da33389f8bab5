//! logan-engine: a small compute engine on wgpu with tape-based autodiff.

pub mod error;

pub use error::{EngineError, Result};
