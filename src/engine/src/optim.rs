//! Adam, one fused kernel per parameter tensor (shader: `shaders/adam.wgsl`).

use crate::device::{gpu, grid, Kernel};
use crate::error::{shape_err, Result};
use crate::kernel;
use crate::nn::Param;
use crate::tensor::Tensor;

const ADAM: Kernel = kernel!("adam.wgsl", "adam");

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig { lr: 1e-3, beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }
}

/// Adam over one parameter group sharing its settings.
pub struct Adam {
    pub cfg: AdamConfig,
    pub params: Vec<Param>,
    pub m: Vec<Tensor>,
    pub v: Vec<Tensor>,
    pub step: u64,
}

impl Adam {
    pub fn new(params: Vec<Param>, cfg: AdamConfig) -> Result<Adam> {
        let m = params.iter().map(|p| Tensor::zeros(p.tensor.shape())).collect::<Result<_>>()?;
        let v = params.iter().map(|p| Tensor::zeros(p.tensor.shape())).collect::<Result<_>>()?;
        Ok(Adam { cfg, params, m, v, step: 0 })
    }

    /// One update with `grads[i]` for `params[i]`.
    pub fn step(&mut self, grads: &[Tensor]) -> Result<()> {
        if grads.len() != self.params.len() {
            return shape_err("adam", format!("{} gradients for {} parameters", grads.len(), self.params.len()));
        }
        self.step += 1;
        let t = self.step as i32;
        let bc1 = 1.0 - (self.cfg.beta1 as f64).powi(t);
        let bc2 = 1.0 - (self.cfg.beta2 as f64).powi(t);
        for ((p, g), (m, v)) in self.params.iter().zip(grads).zip(self.m.iter().zip(&self.v)) {
            if g.shape() != p.tensor.shape() {
                return shape_err(
                    "adam",
                    format!("gradient {:?} for parameter '{}' {:?}", g.shape(), p.name, p.tensor.shape()),
                );
            }
            let n = p.tensor.numel();
            gpu()?.dispatch(
                &ADAM,
                &[],
                &[
                    n as u32,
                    self.cfg.lr.to_bits(),
                    self.cfg.beta1.to_bits(),
                    self.cfg.beta2.to_bits(),
                    self.cfg.eps.to_bits(),
                    (bc1 as f32).to_bits(),
                    (bc2 as f32).to_bits(),
                ],
                &[(1, g.buffer()), (2, p.tensor.buffer()), (3, m.buffer()), (4, v.buffer())],
                grid(n as u64, 256),
            )?;
        }
        Ok(())
    }
}

/// CPU reference of one Adam step (the kernel's arithmetic, in f64).
pub fn adam_cpu(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], cfg: AdamConfig, step: u64) {
    let bc1 = 1.0 - (cfg.beta1 as f64).powi(step as i32);
    let bc2 = 1.0 - (cfg.beta2 as f64).powi(step as i32);
    for i in 0..p.len() {
        let gi = g[i] as f64;
        let mi = cfg.beta1 as f64 * m[i] as f64 + (1.0 - cfg.beta1 as f64) * gi;
        let vi = cfg.beta2 as f64 * v[i] as f64 + (1.0 - cfg.beta2 as f64) * gi * gi;
        m[i] = mi as f32;
        v[i] = vi as f32;
        p[i] -= (cfg.lr as f64 * (mi / bc1) / ((vi / bc2).sqrt() + cfg.eps as f64)) as f32;
    }
}
