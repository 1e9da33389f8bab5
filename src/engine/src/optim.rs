//! Adam over arenas: one dispatch updates every parameter of an optimiser (shader:
//! `shaders/adam.wgsl`).
//!
//! The first and second moments live in one buffer each, every parameter's at an offset
//! aligned to 64 values; `m[i]` and `v[i]` are views of them (for checkpoints). A step
//! copies each parameter into a third arena, each gradient contribution into slot `s`
//! of a gradient arena (`slots` times as long; missing contributions zero-filled), runs
//! one dispatch that sums the slots in order and applies the update, and copies the
//! parameters back. Copies cost about a microsecond each on lavapipe, against tens for a
//! dispatch (benches/, `--only dispatch`), and the sum in slot order is the sum
//! [`crate::grad`] makes, so the result is the same as one dispatch per parameter.
//! The unfused path ([`crate::fused`] off) does exactly that: summed gradients, one
//! dispatch per parameter over its range of the arenas. Where the slots would pass one
//! binding ([`crate::device::Gpu::split_binding`]) the contributions are summed first,
//! and arenas larger than a binding are updated in pieces (`ops/split.rs`).

use crate::autograd::{grad, grad_parts};
use crate::device::{fused, gpu, grid, Kernel};
use crate::error::{shape_err, Result};
use crate::kernel;
use crate::nn::Param;
use crate::ops::split::{for_each_piece, Cut, Operand};
use crate::tensor::{DType, Tensor};

const ADAM: Kernel = kernel!("adam.wgsl", "adam");

/// Arena offsets are multiples of this many values: whole vec4s and 256-byte copies.
const ALIGN: usize = 64;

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
    /// First and second moments of `params[i]`: views of the moment arenas.
    pub m: Vec<Tensor>,
    pub v: Vec<Tensor>,
    pub step: u64,
    offsets: Vec<usize>,
    total: usize,
    arena_p: Tensor,
    arena_m: Tensor,
    arena_v: Tensor,
}

impl Adam {
    pub fn new(params: Vec<Param>, cfg: AdamConfig) -> Result<Adam> {
        let mut offsets = Vec::with_capacity(params.len());
        let mut total = 0;
        for p in &params {
            offsets.push(total);
            total += p.tensor.numel().div_ceil(ALIGN) * ALIGN;
        }
        let arena = |name: &str| -> Result<Tensor> {
            let t = Tensor::empty(&[total.max(ALIGN)], DType::F32, name)?;
            gpu()?.clear(t.buffer());
            Ok(t)
        };
        let (arena_p, arena_m, arena_v) = (arena("adam-params")?, arena("adam-m")?, arena("adam-v")?);
        let views = |a: &Tensor| -> Result<Vec<Tensor>> {
            params.iter().zip(&offsets).map(|(p, &o)| a.view(o, p.tensor.shape())).collect()
        };
        let (m, v) = (views(&arena_m)?, views(&arena_v)?);
        Ok(Adam { cfg, params, m, v, step: 0, offsets, total, arena_p, arena_m, arena_v })
    }

    /// One update with `grads[i]` for `params[i]`.
    pub fn step(&mut self, grads: &[Tensor]) -> Result<()> {
        let parts: Vec<Vec<Tensor>> = grads.iter().map(|g| vec![g.clone()]).collect();
        self.step_parts(&parts)
    }

    /// One update minimising `loss`: its gradient with respect to every parameter, each
    /// parameter's contributions summed inside the update's one dispatch.
    pub fn minimise(&mut self, loss: &Tensor) -> Result<()> {
        self.minimise_phased(loss, &mut |_| Ok(()))
    }

    /// [`Self::minimise`], calling `end("backward")` once the gradients are recorded and
    /// `end("Adam")` after the update: where a bench syncs to time the two phases.
    pub fn minimise_phased(&mut self, loss: &Tensor, end: &mut dyn FnMut(&'static str) -> Result<()>) -> Result<()> {
        let wrt: Vec<&Tensor> = self.params.iter().map(|p| &p.tensor).collect();
        if fused() {
            let parts = grad_parts(loss, &wrt)?;
            end("backward")?;
            self.step_parts(&parts)?;
        } else {
            let grads = grad(loss, &wrt, false)?;
            end("backward")?;
            self.step(&grads)?;
        }
        end("Adam")
    }

    /// One update whose gradient for `params[i]` is the sum of `parts[i]` (none: zero).
    pub fn step_parts(&mut self, parts: &[Vec<Tensor>]) -> Result<()> {
        if parts.len() != self.params.len() {
            return shape_err("adam", format!("{} gradients for {} parameters", parts.len(), self.params.len()));
        }
        for (p, ps) in self.params.iter().zip(parts) {
            if let Some(g) = ps.iter().find(|g| g.shape() != p.tensor.shape()) {
                return shape_err(
                    "adam",
                    format!("gradient {:?} for parameter '{}' {:?}", g.shape(), p.name, p.tensor.shape()),
                );
            }
        }
        let g = gpu()?;
        let fused = fused();
        // Slots of the gradient arena: the most contributions of any parameter, unless
        // that would not fit one binding; then (and on the unfused path) sums first.
        let most = parts.iter().map(|p| p.len()).max().unwrap_or(0).max(1);
        let fits = (most * self.total * 4) as u64 <= g.split_binding();
        let summed: Vec<Vec<Tensor>>;
        let parts = if fused && fits {
            parts
        } else {
            summed = parts.iter().map(|p| sum_parts(p)).collect::<Result<_>>()?;
            &summed
        };
        let slots = if fused && fits { most } else { 1 };
        let grads = Tensor::empty(&[slots * self.total.max(ALIGN)], DType::F32, "adam-grads")?;
        for ((p, ps), &off) in self.params.iter().zip(parts).zip(&self.offsets) {
            let bytes = p.tensor.numel() as u64 * 4;
            g.copy_at(p.tensor.buffer(), 0, self.arena_p.buffer(), off as u64 * 4, bytes);
            for s in 0..slots {
                let at = ((s * self.total + off) * 4) as u64;
                match ps.get(s) {
                    Some(part) => g.copy_at(part.buffer(), 0, grads.buffer(), at, bytes),
                    None => g.clear_range(grads.buffer(), at, bytes),
                }
            }
        }
        // Padding between parameters reads as zero gradients on zero moments and
        // parameters: it stays zero.
        if self.total > 0 {
            let pad_ends: Vec<(usize, usize)> = self
                .params
                .iter()
                .zip(&self.offsets)
                .map(|(p, &o)| (o + p.tensor.numel(), o + p.tensor.numel().div_ceil(ALIGN) * ALIGN))
                .filter(|(a, b)| a < b)
                .collect();
            for s in 0..slots {
                for &(a, b) in &pad_ends {
                    g.clear_range(grads.buffer(), ((s * self.total + a) * 4) as u64, ((b - a) * 4) as u64);
                }
            }
        }
        self.step += 1;
        let t = self.step as i32;
        let bc1 = 1.0 - (self.cfg.beta1 as f64).powi(t);
        let bc2 = 1.0 - (self.cfg.beta2 as f64).powi(t);
        let ranges: Vec<(usize, usize)> = if fused {
            vec![(0, self.total)]
        } else {
            self.params.iter().zip(&self.offsets).map(|(p, &o)| (o, p.tensor.numel().div_ceil(4) * 4)).collect()
        };
        let words = |start4: usize, n4: usize| {
            [
                start4 as u32,
                n4 as u32,
                (self.total / 4) as u32,
                slots as u32,
                self.cfg.lr.to_bits(),
                self.cfg.beta1.to_bits(),
                self.cfg.beta2.to_bits(),
                self.cfg.eps.to_bits(),
                (bc1 as f32).to_bits(),
                (bc2 as f32).to_bits(),
            ]
        };
        if slots > 1 {
            // Several slots: the arenas fit one binding (checked above), one dispatch.
            g.dispatch(
                &ADAM,
                &[],
                &words(0, self.total / 4),
                &[
                    (1, grads.buffer()),
                    (2, self.arena_p.buffer()),
                    (3, self.arena_m.buffer()),
                    (4, self.arena_v.buffer()),
                ],
                grid((self.total / 4) as u64, 256),
            )?;
        } else {
            // One slot: the four arenas share their layout, so a range is bound from its
            // start in each, in pieces of vec4s where it would pass a binding
            // (ops/split.rs); a range that fits is one dispatch as above.
            for (start, len) in ranges {
                let operands = [
                    Operand::rows(grads.buffer(), 4, len, &[1]).at(start),
                    Operand::rows_out(self.arena_p.buffer(), 4, len, &[2]).at(start),
                    Operand::rows_out(self.arena_m.buffer(), 4, len, &[3]).at(start),
                    Operand::rows_out(self.arena_v.buffer(), 4, len, &[4]).at(start),
                ];
                for_each_piece("adam", len / 4, Cut::ANY, &operands, |p, binds| {
                    g.dispatch_bound(&ADAM, &[], &words(0, p.rows), binds, grid(p.rows as u64, 256))
                })?;
            }
        }
        for (p, &off) in self.params.iter().zip(&self.offsets) {
            g.copy_at(self.arena_p.buffer(), off as u64 * 4, p.tensor.buffer(), 0, p.tensor.numel() as u64 * 4);
        }
        Ok(())
    }
}

/// One tensor holding the sum of `parts` (added in order), or none.
fn sum_parts(parts: &[Tensor]) -> Result<Vec<Tensor>> {
    let mut it = parts.iter();
    let Some(first) = it.next() else { return Ok(Vec::new()) };
    let mut acc = first.clone();
    for p in it {
        acc = crate::ops::elementwise::add(&acc, p)?;
    }
    Ok(vec![acc])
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
