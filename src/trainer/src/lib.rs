//! LOGAN on the logan-engine compute engine: data, model, training, evaluation, pictures.

pub mod error;
pub mod io;
pub mod data;
pub mod render;

pub use error::{Error, Result};
