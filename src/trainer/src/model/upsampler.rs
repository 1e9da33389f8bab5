//! The upsampling layer (paper, "Training details and point upsampling").
//!
//! One fully connected layer from the decoder's second-to-last activations (1024-d by
//! default; generally the last hidden width) to `n * m * 3` values, a sigmoid, scaled to
//! `[-bound, bound]` (0.05): `m` displacement vectors per decoded point. The dense cloud
//! holds, for each decoded point `i` and displacement `j`, the point `base[i] + d[i, j]`
//! at row `i * m + j`: `n * m` points in all.
//!
//! The layer is trained alone after translation: the decoder runs without gradient and
//! its features are detached, so nothing flows back into the autoencoder.

use super::autoencoder::Decoder;
use crate::config::UpsamplerConfig;
use logan_engine::nn::{Linear, Param};
use logan_engine::{ops, Result, Tensor};

pub struct Upsampler {
    pub cfg: UpsamplerConfig,
    pub fc: Linear,
    /// Points of the sparse (decoded) cloud.
    pub points: usize,
    /// Width of the decoder features it reads.
    pub features: usize,
}

impl Upsampler {
    /// A fresh layer for a decoder with `features`-wide last hidden layer and `points` outputs.
    pub fn new(cfg: &UpsamplerConfig, features: usize, points: usize, seed: u64) -> Result<Upsampler> {
        let mut rng = logan_engine::nn::init_rng(seed ^ 0x0005_a3b1);
        Ok(Upsampler {
            cfg: cfg.clone(),
            fc: Linear::new("up.fc", features, points * cfg.m * 3, &mut rng)?,
            points,
            features,
        })
    }

    /// A layer sized for `decoder`.
    pub fn for_decoder(cfg: &UpsamplerConfig, decoder: &Decoder, seed: u64) -> Result<Upsampler> {
        let last = decoder.layers.len() - 1;
        let features = decoder.layers[last].w.dim(0);
        Upsampler::new(cfg, features, decoder.points, seed)
    }

    /// Points of the dense cloud: `points * m`.
    pub fn dense_points(&self) -> usize {
        self.points * self.cfg.m
    }

    /// Displacements `[B, n * m, 3]` in `[-bound, bound]` from features `[B, features]`.
    pub fn displacements(&self, feats: &Tensor) -> Result<Tensor> {
        let b = feats.dim(0);
        let s = ops::sigmoid(&self.fc.forward(feats, false)?)?;
        ops::affine(&s, 2.0 * self.cfg.bound, -self.cfg.bound)?.reshape(&[b, self.dense_points(), 3])
    }

    /// The dense cloud `[B, n * m, 3]`: each point of `base` `[B, n, 3]` plus its `m`
    /// displacements.
    pub fn densify(&self, feats: &Tensor, base: &Tensor) -> Result<Tensor> {
        let (b, n, m) = (base.dim(0), self.points, self.cfg.m);
        let rep = ops::expand_mid(&base.reshape(&[b * n, 3])?, b * n, m, 3)?.reshape(&[b, n * m, 3])?;
        ops::add(&rep, &self.displacements(feats)?)
    }

    /// Decodes codes `[B, code]` (the decoder frozen, its features detached) and returns
    /// (dense `[B, n * m, 3]`, sparse `[B, n, 3]`). Differentiable in this layer only.
    pub fn forward(&self, decoder: &Decoder, z: &Tensor) -> Result<(Tensor, Tensor)> {
        let (h, base) = logan_engine::no_grad(|| decoder.forward_with_features(z))?;
        let (h, base) = (h.detach(), base.detach());
        Ok((self.densify(&h, &base)?, base))
    }

    pub fn params(&self) -> Vec<Param> {
        self.fc.params()
    }
}
