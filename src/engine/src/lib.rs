//! logan-engine: a small compute engine on wgpu with tape-based autodiff.
//!
//! - [`device`]: the process's one device, pipelines, buffer pool, batched submission.
//! - [`tensor`]: device tensors and the tape they carry.
//! - [`autograd`]: reverse-mode gradients (and gradients of gradients).
//! - [`ops`]: every op, each with forward, backward, CPU reference and shader.
//! - [`nn`]: layers with parameters; [`optim`]: Adam.

pub mod autograd;
pub mod device;
pub mod error;
pub mod nn;
pub mod ops;
pub mod optim;
pub mod tensor;

pub use autograd::grad;
pub use device::{fused, gpu, init, set_fused, DeviceOptions};
pub use error::{EngineError, Result};
pub use tensor::{no_grad, DType, Tensor};
