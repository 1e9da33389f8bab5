//! The networks of LOGAN, named as in the paper.
//!
//! - [`autoencoder`]: `Encoder` (four PointNet++ set-abstraction branches, each with a
//!   head to a 64-d sub-code), `Decoder` (an MLP to `points x 3`), and the
//!   overcomplete reconstruction loss.
//! - [`translator`]: `Translator` and `Critic` MLPs on latent codes and the WGAN-GP,
//!   feature-preservation and cycle losses.

pub mod autoencoder;
pub mod translator;
pub mod upsampler;

use logan_engine::nn::{BatchNorm, Linear, Param};
use logan_engine::{Result, Tensor};

/// How a batch-norm layer normalises (training by the batch's statistics, with or
/// without moving the running averages, or inference by the stored ones).
pub use logan_engine::nn::BnMode as Norm;

/// Linear -> batch norm -> ReLU (-> dropout), the hidden layer of heads, translators
/// and critics.
pub struct BnLayer {
    pub fc: Linear,
    pub bn: BatchNorm,
}

impl BnLayer {
    pub fn new(name: &str, fan_in: usize, fan_out: usize, rng: &mut impl rand::Rng) -> Result<BnLayer> {
        Ok(BnLayer {
            fc: Linear::new(&format!("{name}.fc"), fan_in, fan_out, rng)?,
            bn: BatchNorm::new(&format!("{name}.bn"), fan_out)?,
        })
    }

    /// `dropout`: (probability, seed) when training with dropout. Training mode normalises
    /// with the batch's statistics and moves the running averages toward them.
    pub fn forward(&self, x: &Tensor, training: bool, dropout: Option<(f32, u32)>) -> Result<Tensor> {
        self.forward_with(x, if training { Norm::Batch { update: true } } else { Norm::Running }, dropout)
    }

    /// [`Self::forward`] with the normalisation chosen explicitly; dropout applies only to
    /// batch-normalised (training) calls.
    pub fn forward_with(&self, x: &Tensor, norm: Norm, dropout: Option<(f32, u32)>) -> Result<Tensor> {
        logan_engine::nn::fc_bn_relu(&self.fc, &self.bn, x, norm, dropout)
    }

    pub fn params(&self) -> Vec<Param> {
        let mut p = self.fc.params();
        p.extend(self.bn.params());
        p
    }

    pub fn buffers(&self) -> Vec<Param> {
        self.bn.buffers()
    }
}
