//! Layers with parameters: the fully connected layer and batch norm, Xavier init, and
//! the two together with a ReLU and dropout ([`fc_bn_relu`], fused where it fits).

use crate::error::Result;
use crate::ops::bn_layer::{self, BnLayerCfg, BnStats};
use crate::ops::elementwise::{
    add, add_row, affine, dropout, mul, mul_row, relu, rsqrt, sub, sub_row, unary_raw, Unary,
};
use crate::ops::matmul::linear;
use crate::ops::reduce::mean_rows;
use crate::tensor::{no_grad, Tensor};
use rand::{Rng, SeedableRng};

/// Xavier (Glorot) uniform values for a `[fan_in, fan_out]` weight, from a seed.
pub fn xavier_uniform(fan_in: usize, fan_out: usize, rng: &mut impl Rng) -> Vec<f32> {
    let limit = (6.0 / (fan_in + fan_out).max(1) as f64).sqrt() as f32;
    (0..fan_in * fan_out).map(|_| rng.random_range(-limit..=limit)).collect()
}

/// A seeded RNG for parameter init, so the same seed gives the same network.
pub fn init_rng(seed: u64) -> rand::rngs::StdRng {
    rand::rngs::StdRng::seed_from_u64(seed)
}

/// A named parameter, for optimisers and checkpoints.
#[derive(Clone, Debug)]
pub struct Param {
    pub name: String,
    pub tensor: Tensor,
}

/// Fully connected layer y = x W + b, W `[in, out]` Xavier-initialised, b zero.
pub struct Linear {
    pub w: Tensor,
    pub b: Tensor,
    pub name: String,
}

impl Linear {
    pub fn new(name: &str, fan_in: usize, fan_out: usize, rng: &mut impl Rng) -> Result<Linear> {
        Ok(Linear {
            w: Tensor::param(&xavier_uniform(fan_in, fan_out, rng), &[fan_in, fan_out])?,
            b: Tensor::param(&vec![0.0; fan_out], &[fan_out])?,
            name: name.to_string(),
        })
    }
    pub fn forward(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        linear(x, &self.w, &self.b, relu)
    }
    pub fn params(&self) -> Vec<Param> {
        vec![
            Param { name: format!("{}.w", self.name), tensor: self.w.clone() },
            Param { name: format!("{}.b", self.name), tensor: self.b.clone() },
        ]
    }
}

/// Batch norm over the rows of `[rows, features]`.
///
/// Training mode normalises with the batch's own mean and (biased) variance and updates
/// running averages; inference mode uses the running averages. Built from differentiable
/// ops, so its gradient can be differentiated again (needed inside the WGAN-GP critic).
pub struct BatchNorm {
    pub gamma: Tensor,
    pub beta: Tensor,
    pub running_mean: Tensor,
    pub running_var: Tensor,
    /// Batches seen so far (`[1]`): the running averages are plain means of the batch
    /// statistics until `1 / momentum` batches, so short runs get usable statistics.
    pub batches_seen: Tensor,
    pub momentum: f32,
    pub eps: f32,
    pub name: String,
}

impl BatchNorm {
    pub fn new(name: &str, features: usize) -> Result<BatchNorm> {
        Ok(BatchNorm {
            gamma: Tensor::param(&vec![1.0; features], &[features])?,
            beta: Tensor::param(&vec![0.0; features], &[features])?,
            running_mean: Tensor::from_f32(&vec![0.0; features], &[features])?,
            running_var: Tensor::from_f32(&vec![1.0; features], &[features])?,
            batches_seen: Tensor::from_f32(&[0.0], &[1])?,
            momentum: 0.1,
            eps: 1e-5,
            name: name.to_string(),
        })
    }

    pub fn forward(&self, x: &Tensor, training: bool) -> Result<Tensor> {
        if training {
            self.forward_train(x, true)
        } else {
            let inv = no_grad(|| rsqrt(&affine(&self.running_var, 1.0, self.eps)?))?;
            let xn = mul_row(&sub_row(x, &self.running_mean)?, &inv)?;
            add_row(&mul_row(&xn, &self.gamma)?, &self.beta)
        }
    }

    /// Batch statistics; `update` also moves the running averages toward them.
    pub fn forward_train(&self, x: &Tensor, update: bool) -> Result<Tensor> {
        let rows = x.dim(0);
        let mean = mean_rows(x)?;
        let xc = sub_row(x, &mean)?;
        let var = mean_rows(&mul(&xc, &xc)?)?;
        let inv = rsqrt(&affine(&var, 1.0, self.eps)?)?;
        let y = add_row(&mul_row(&mul_row(&xc, &inv)?, &self.gamma)?, &self.beta)?;
        if update {
            no_grad(|| -> Result<()> {
                // m = 1 / min(batches + 1, 1 / momentum), with min(v, c) = c - relu(c - v).
                let cap = 1.0 / self.momentum;
                let seen = affine(&self.batches_seen, 1.0, 1.0)?;
                let capped = affine(&relu(&affine(&seen, -1.0, cap)?)?, -1.0, cap)?;
                let m = unary_raw(&capped, Unary::Recip, 0.0, 0.0)?;
                let unbiased = rows as f32 / (rows.max(2) - 1) as f32;
                let step = |running: &Tensor, batch: &Tensor, scale: f32| -> Result<()> {
                    let delta = sub(&affine(batch, scale, 0.0)?, running)?;
                    copy_into(&add(running, &mul(&delta, &m)?)?, running)
                };
                step(&self.running_mean, &mean.detach(), 1.0)?;
                step(&self.running_var, &var.detach(), unbiased)?;
                copy_into(&seen, &self.batches_seen)
            })?;
        }
        Ok(y)
    }

    /// Sets the stored statistics to those of `x` `[rows, features]`: its mean and biased
    /// variance, as a batch of all of `x` would be normalised in training.
    pub fn set_statistics(&self, x: &Tensor) -> Result<()> {
        no_grad(|| {
            let mean = mean_rows(x)?;
            let xc = sub_row(x, &mean)?;
            copy_into(&mean_rows(&mul(&xc, &xc)?)?, &self.running_var)?;
            copy_into(&mean, &self.running_mean)
        })
    }

    pub fn params(&self) -> Vec<Param> {
        vec![
            Param { name: format!("{}.gamma", self.name), tensor: self.gamma.clone() },
            Param { name: format!("{}.beta", self.name), tensor: self.beta.clone() },
        ]
    }

    /// Running statistics: state saved in checkpoints but not trained.
    pub fn buffers(&self) -> Vec<Param> {
        vec![
            Param { name: format!("{}.running_mean", self.name), tensor: self.running_mean.clone() },
            Param { name: format!("{}.running_var", self.name), tensor: self.running_var.clone() },
            Param { name: format!("{}.batches_seen", self.name), tensor: self.batches_seen.clone() },
        ]
    }
}

/// How a batch-norm layer normalises.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BnMode {
    /// The batch's own statistics (training); `update` also moves the running averages.
    Batch { update: bool },
    /// The stored (running or population) statistics: rows are independent (inference).
    Running,
}

/// Mean and biased variance of each column of `x [rows, cols]`, in f64.
pub fn batch_stats_cpu(x: &[f64], rows: usize, cols: usize) -> (Vec<f64>, Vec<f64>) {
    let mean: Vec<f64> = (0..cols).map(|j| (0..rows).map(|i| x[i * cols + j]).sum::<f64>() / rows as f64).collect();
    let var =
        (0..cols).map(|j| (0..rows).map(|i| (x[i * cols + j] - mean[j]).powi(2)).sum::<f64>() / rows as f64).collect();
    (mean, var)
}

/// CPU reference of [`BatchNorm::forward_train`] in f64: (y, batch mean, biased batch
/// variance) of `x [rows, cols]`.
pub fn batch_norm_cpu(
    x: &[f64],
    rows: usize,
    cols: usize,
    gamma: &[f64],
    beta: &[f64],
    eps: f64,
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let (mean, var) = batch_stats_cpu(x, rows, cols);
    let y = (0..rows * cols)
        .map(|e| {
            let j = e % cols;
            (x[e] - mean[j]) / (var[j] + eps).sqrt() * gamma[j] + beta[j]
        })
        .collect();
    (y, mean, var)
}

/// Linear -> batch norm -> ReLU (-> dropout, (probability, seed), with batch statistics
/// only): the hidden layer of heads, translators and critics. One fused dispatch
/// (`ops::bn_layer`) where the layer fits it and the fused path is on (plus one for the
/// running averages when `update`), else the unfused ops.
pub fn fc_bn_relu(fc: &Linear, bn: &BatchNorm, x: &Tensor, mode: BnMode, drop: Option<(f32, u32)>) -> Result<Tensor> {
    let drop = drop.filter(|(p, _)| *p > 0.0);
    let training = matches!(mode, BnMode::Batch { .. });
    if crate::device::fused() && bn_layer::fits(x, &fc.w)? {
        let cfg = BnLayerCfg { eps: bn.eps, dropout: drop };
        let from =
            if training { BnStats::Batch } else { BnStats::Stored { mean: &bn.running_mean, var: &bn.running_var } };
        let out = bn_layer::fc_bn_relu(x, &fc.w, &fc.b, &bn.gamma, &bn.beta, from, cfg)?;
        if mode == (BnMode::Batch { update: true }) {
            no_grad(|| {
                bn_layer::update_running(
                    &out.stats,
                    x.dim(0),
                    &bn.running_mean,
                    &bn.running_var,
                    &bn.batches_seen,
                    bn.momentum,
                )
            })?;
        }
        return Ok(out.y);
    }
    let z = fc.forward(x, false)?;
    let h = relu(&match mode {
        BnMode::Batch { update } => bn.forward_train(&z, update)?,
        BnMode::Running => bn.forward(&z, false)?,
    })?;
    match drop {
        Some((p, seed)) if training => dropout(&h, p, seed),
        _ => Ok(h),
    }
}

/// Copies `src` into `dst`'s buffer (same size), recorded in order with other work.
pub fn copy_into(src: &Tensor, dst: &Tensor) -> Result<()> {
    if src.numel() != dst.numel() {
        return crate::error::shape_err("copy_into", format!("{:?} into {:?}", src.shape(), dst.shape()));
    }
    crate::device::gpu()?.copy_at(
        src.storage_buffer(),
        src.byte_offset(),
        dst.storage_buffer(),
        dst.byte_offset(),
        src.numel() as u64 * 4,
    );
    Ok(())
}
