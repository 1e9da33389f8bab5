//! LOGAN on the logan-engine compute engine: data, model, training, evaluation, pictures.
//!
//! - [`model`]: the networks and losses, named as in the paper.
//! - [`stage_ae`], [`stage_encode`], [`stage_gan`], [`stage_translate`]: the commands.
//! - [`io`], [`data`]: PLY and mesh files, the domain-pair layout, data-set builders.
//! - [`render`], [`metrics`]: pictures and the paper's image metrics.

pub mod checkpoint;
pub mod config;
pub mod data;
pub mod distances;
pub mod error;
pub mod info;
pub mod io;
pub mod metrics;
pub mod model;
pub mod render;
pub mod run;
pub mod stage_ae;
pub mod stage_encode;
pub mod stage_eval;
pub mod stage_gan;
pub mod stage_translate;
pub mod stage_upsample;

pub use error::{Error, Result};
