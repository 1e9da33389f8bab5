//! Stage 1: the multi-scale overcomplete autoencoder.
//!
//! Encoder: four chained set-abstraction (SA) layers. SA k samples `npoint` centroids by
//! farthest-point sampling, groups the first `nsample` neighbours within `radius` as
//! [neighbour xyz - centroid xyz, neighbour features], runs a shared MLP (1x1 conv +
//! ReLU, no batch norm) and max-pools each ball. Each SA output goes through a branch
//! head (per-point MLP with batch norm + ReLU, then a max over points) to a 64-d z_k.
//! z = [z1, z2, z3, z4].
//!
//! Decoder: FC 256-256-512-1024-(points x 3), ReLU on hidden layers, shared by the five
//! inputs pad(z1) .. pad(z4) and z. Loss: EMD(D(z), X) + lambda_1 sum_k EMD(D(pad z_k), X).

use super::BnLayer;
use crate::config::{AeConfig, SaConfig};
use logan_engine::nn::{Linear, Param};
use logan_engine::ops::{self, ball_query, chamfer, emd, fps, group};
use logan_engine::{Result, Tensor};

/// Called with a phase's name where it ends (the same name may end several times: the
/// encoder's phases once per SA layer). Training passes a no-op; the bench syncs there
/// and times the phases of the step training runs, so the two cannot drift apart.
pub type PhaseEnd<'a> = &'a mut dyn FnMut(&'static str) -> Result<()>;

/// One SA layer's shared MLP.
pub struct SetAbstraction {
    pub cfg: SaConfig,
    pub mlp: Vec<Linear>,
}

/// A branch head: per-point BN MLP, then max over the layer's points.
pub struct BranchHead {
    pub layers: Vec<BnLayer>,
}

pub struct Encoder {
    pub sa: Vec<SetAbstraction>,
    pub heads: Vec<BranchHead>,
}

pub struct Decoder {
    pub layers: Vec<Linear>,
    pub points: usize,
}

pub struct Autoencoder {
    pub cfg: AeConfig,
    pub encoder: Encoder,
    pub decoder: Decoder,
}

/// The codes of a batch: z `[B, code]` and the four sub-codes `[B, 64]`.
pub struct Codes {
    pub z: Tensor,
    pub parts: Vec<Tensor>,
}

impl Encoder {
    pub fn new(cfg: &AeConfig, rng: &mut impl rand::Rng) -> Result<Encoder> {
        let mut sa = Vec::new();
        let mut heads = Vec::new();
        let mut feat = 0;
        for (i, s) in cfg.sa.iter().enumerate() {
            let mut mlp = Vec::new();
            let mut width = 3 + feat;
            for (j, &w) in s.mlp.iter().enumerate() {
                mlp.push(Linear::new(&format!("enc.sa{}.mlp{j}", i + 1), width, w, rng)?);
                width = w;
            }
            feat = width;
            let mut layers = Vec::new();
            for (j, &w) in s.head.iter().enumerate() {
                layers.push(BnLayer::new(&format!("enc.head{}.{j}", i + 1), width, w, rng)?);
                width = w;
            }
            sa.push(SetAbstraction { cfg: s.clone(), mlp });
            heads.push(BranchHead { layers });
        }
        Ok(Encoder { sa, heads })
    }

    /// Encodes clouds `[B, N, 3]`.
    pub fn forward(&self, xyz: &Tensor, training: bool) -> Result<Codes> {
        self.forward_phased(xyz, training, &mut |_| Ok(()))
    }

    /// [`Self::forward`], calling `end(phase)` at the end of each phase (see [`PhaseEnd`]).
    pub fn forward_phased(&self, xyz: &Tensor, training: bool, end: PhaseEnd) -> Result<Codes> {
        let b = xyz.dim(0);
        let mut xyz = xyz.clone();
        let mut feats: Option<Tensor> = None;
        let mut parts = Vec::new();
        for (sa, head) in self.sa.iter().zip(&self.heads) {
            let c = &sa.cfg;
            let centre_idx = fps::farthest_point_sample(&xyz, c.npoint)?;
            let centres = group::gather_points(&xyz, &centre_idx)?;
            end("enc fps+gather")?;
            let ball = ball_query::ball_query(&xyz, &centres, c.radius, c.nsample)?;
            end("enc ball query")?;
            // The grouped rows come as [features | xyz - centre | 0], 4-aligned for the
            // products; the first layer's weight rows ([xyz | features]) are reordered to
            // match (group::aligned_weight): the same layer.
            let mut h = group::group_aligned(&xyz, feats.as_ref(), &centres, &ball)?;
            end("enc group")?;
            for (j, fc) in sa.mlp.iter().enumerate() {
                h = if j == 0 {
                    ops::linear(&h, &group::aligned_weight(&fc.w)?, &fc.b, true)?
                } else {
                    fc.forward(&h, true)?
                };
            }
            end("enc shared MLP")?;
            let width = h.dim(1);
            let (pooled, _) = ops::max_mid(&h, b * c.npoint, c.nsample, width)?;
            end("enc max-pool")?;
            // Branch head on the layer's points, then max over them.
            let mut g = pooled.clone();
            for layer in &head.layers {
                g = layer.forward(&g, training, None)?;
            }
            let gw = g.dim(1);
            let (z_k, _) = ops::max_mid(&g, b, c.npoint, gw)?;
            parts.push(z_k);
            feats = Some(pooled.reshape(&[b, c.npoint, width])?);
            xyz = centres;
            end("enc heads+concat")?;
        }
        let refs: Vec<&Tensor> = parts.iter().collect();
        let z = ops::concat_cols(&refs)?;
        end("enc heads+concat")?;
        Ok(Codes { z, parts })
    }

    pub fn params(&self) -> Vec<Param> {
        let mut p = Vec::new();
        for sa in &self.sa {
            sa.mlp.iter().for_each(|l| p.extend(l.params()));
        }
        for h in &self.heads {
            h.layers.iter().for_each(|l| p.extend(l.params()));
        }
        p
    }

    pub fn buffers(&self) -> Vec<Param> {
        self.heads.iter().flat_map(|h| h.layers.iter().flat_map(|l| l.buffers())).collect()
    }
}

impl Decoder {
    pub fn new(cfg: &AeConfig, rng: &mut impl rand::Rng) -> Result<Decoder> {
        let mut layers = Vec::new();
        let mut width = cfg.code_dim();
        for (i, &w) in cfg.decoder.iter().chain(std::iter::once(&(cfg.points * 3))).enumerate() {
            layers.push(Linear::new(&format!("dec.fc{i}"), width, w, rng)?);
            width = w;
        }
        Ok(Decoder { layers, points: cfg.points })
    }

    /// Codes `[B, code]` to clouds `[B, points, 3]`.
    pub fn forward(&self, z: &Tensor) -> Result<Tensor> {
        let mut h = z.clone();
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h, i != last)?;
        }
        h.reshape(&[z.dim(0), self.points, 3])
    }

    /// The decoder's second-to-last activations `[B, width]` and its output, for the
    /// upsampling layer.
    pub fn forward_with_features(&self, z: &Tensor) -> Result<(Tensor, Tensor)> {
        let mut h = z.clone();
        let last = self.layers.len() - 1;
        for l in &self.layers[..last] {
            h = l.forward(&h, true)?;
        }
        let out = self.layers[last].forward(&h, false)?.reshape(&[z.dim(0), self.points, 3])?;
        Ok((h, out))
    }

    pub fn params(&self) -> Vec<Param> {
        self.layers.iter().flat_map(|l| l.params()).collect()
    }
}

/// Per-shape reconstruction terms of a batch.
pub struct AeLoss {
    /// The batch loss: mean over shapes of EMD(D(z)) + lambda_1 sum_k EMD(D(pad z_k)).
    pub loss: Tensor,
    /// EMD (total match cost) of every decoder input `[B * 5]`: row 5b is D(z) of
    /// shape b, rows 5b+1.. are D(pad z_k).
    pub costs: Tensor,
}

impl Autoencoder {
    pub fn new(cfg: &AeConfig, seed: u64) -> Result<Autoencoder> {
        let mut rng = logan_engine::nn::init_rng(seed);
        Ok(Autoencoder {
            cfg: cfg.clone(),
            encoder: Encoder::new(cfg, &mut rng)?,
            decoder: Decoder::new(cfg, &mut rng)?,
        })
    }

    /// The five decoder inputs of each shape, interleaved: rows 5b .. 5b+4 are
    /// z, pad(z1), .., pad(z4) of shape b.
    pub fn decoder_inputs(&self, codes: &Codes) -> Result<Tensor> {
        let dim = self.cfg.code_dim();
        let mut cols = vec![codes.z.clone()];
        let mut off = 0;
        for p in &codes.parts {
            cols.push(ops::pad_cols(p, off, dim)?);
            off += p.dim(1);
        }
        let refs: Vec<&Tensor> = cols.iter().collect();
        let b = codes.z.dim(0);
        ops::concat_cols(&refs)?.reshape(&[b * (1 + codes.parts.len()), dim])
    }

    /// The autoencoder loss of a batch of clouds `[B, points, 3]`.
    pub fn loss(&self, x: &Tensor, emd_params: &emd::AuctionParams) -> Result<AeLoss> {
        self.loss_with(x, emd_params, 0.0)
    }

    /// [`Self::loss`] with `chamfer_weight * points * Chamfer` added to each decoding's EMD
    /// (`AeTrainConfig::chamfer_weight`); `costs` stays the EMD alone.
    pub fn loss_with(&self, x: &Tensor, emd_params: &emd::AuctionParams, chamfer_weight: f32) -> Result<AeLoss> {
        self.loss_phased(x, emd_params, chamfer_weight, &mut |_| Ok(()))
    }

    /// [`Self::loss_with`], calling `end(phase)` at the end of each phase (see
    /// [`PhaseEnd`]): the encoder's, "decoder" and "EMD+loss".
    pub fn loss_phased(
        &self,
        x: &Tensor,
        emd_params: &emd::AuctionParams,
        chamfer_weight: f32,
        end: PhaseEnd,
    ) -> Result<AeLoss> {
        let b = x.dim(0);
        let n = self.cfg.points;
        let codes = self.encoder.forward_phased(x, true, end)?;
        let k = 1 + codes.parts.len();
        let recon = self.decoder.forward(&self.decoder_inputs(&codes)?)?; // [B*k, n, 3]
        end("decoder")?;
        let target = ops::expand_mid(&x.reshape(&[b, 1, n * 3])?, b, k, n * 3)?.reshape(&[b * k, n, 3])?;
        let cost = emd::emd(&recon, &target, emd_params)?.cost; // [B*k]
        let mut w = vec![self.cfg.lambda1; b * k];
        for i in 0..b {
            w[i * k] = 1.0;
        }
        let weights = Tensor::from_f32(&w, &[b * k])?;
        let per_decoding = if chamfer_weight > 0.0 {
            let ch = chamfer::chamfer(&recon, &target)?;
            ops::add(&cost, &ops::scale(&ch, chamfer_weight * n as f32)?)?
        } else {
            cost.clone()
        };
        let loss = ops::scale(&ops::sum_all(&ops::mul(&per_decoding, &weights)?)?, 1.0 / b as f32)?;
        end("EMD+loss")?;
        Ok(AeLoss { loss, costs: cost })
    }

    /// Codes of clouds in inference mode (running batch-norm statistics).
    pub fn encode(&self, x: &Tensor) -> Result<Codes> {
        logan_engine::no_grad(|| self.encoder.forward(x, false))
    }

    /// Reconstruction error of a batch: EMD/n and Chamfer per shape.
    pub fn eval_errors(&self, x: &Tensor, emd_params: &emd::AuctionParams) -> Result<(Vec<f32>, Vec<f32>)> {
        logan_engine::no_grad(|| {
            let codes = self.encoder.forward(x, false)?;
            let y = self.decoder.forward(&codes.z)?;
            let e = emd::emd(&y, x, emd_params)?.cost.to_vec_f32()?;
            let c = chamfer::chamfer(&y, x)?.to_vec_f32()?;
            Ok((e.iter().map(|v| v / self.cfg.points as f32).collect(), c))
        })
    }

    pub fn params(&self) -> Vec<Param> {
        let mut p = self.encoder.params();
        p.extend(self.decoder.params());
        p
    }

    pub fn buffers(&self) -> Vec<Param> {
        self.encoder.buffers()
    }
}
