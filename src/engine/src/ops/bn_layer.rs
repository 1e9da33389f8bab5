//! The fused hidden layer `y = dropout(relu(batch_norm(x W + b)))`: one dispatch forward,
//! one (plus the weight and input products) backward, and a fused second-order rule for
//! the WGAN-GP penalty. Shader: `shaders/bn_layer.wgsl`.
//!
//! Shapes: x `[rows, k]`, W `[k, n]`, b, gamma, beta `[n]`; `k` and `n` multiples of 4.
//! Batch norm normalises by the batch's mean and biased variance ([`BnStats::Batch`]) or
//! by stored ones ([`BnStats::Stored`]); dropout (training only) keeps element `i` where
//! [`crate::ops::elementwise::dropout_keep_cpu`]`(seed, i, p)`, scaled by 1 / (1 - p).
//!
//! On the tape the layer is one op of (x, W, b, gamma, beta). Its backward, with
//! n = (z - mean) inv, inv = 1 / sqrt(var + eps), gh = dy * dropout * [gamma n + beta > 0]:
//!
//!   dgamma = sum_r gh n,  dbeta = sum_r gh,
//!   dz = inv gamma (gh - mean_r gh - n mean_r (gh n))   (stored statistics: inv gamma gh),
//!   dW = x^T dz,  db = sum_r dz,  dx = dz W^T.
//!
//! When the backward is itself taped (`create_graph`, the gradient penalty), z becomes a
//! taped `linear` of (x, W, b) and dz a taped op [`bn_relu_backward`] of (dy, z, gamma,
//! beta) whose own backward is fused too: with u = gh - S1 / R - n S2 / R (so dz =
//! inv gamma u), S1 = sum gh, S2 = sum gh n, and for the adjoint G of dz T = sum G n,
//! SG = sum G, P(v) = v - mean v - n mean(v n) (symmetric):
//!
//!   d dy    = dropout * mask * inv gamma P(G),
//!   d gamma = inv sum G u,
//!   d z     = inv (nhat - mean nhat - n mean(nhat n)) - dinv inv^2 n / R,
//!     nhat  = -gamma inv (gh T + S2 G) / R   (u's dependence on n, through S2),
//!     dinv  = gamma sum G u                  (dz's own factor inv; d inv / d z = -inv^2 n / R),
//!
//! and d beta = 0 (beta only moves the ReLU mask). A third derivative, or a taped
//! backward with respect to gamma or beta, is built from the unfused taped ops instead
//! ([`bn_relu_taped`] differentiated by the tape), so every order stays exact.

use crate::autograd::grad_with_seed;
use crate::device::{gpu, Binding, Gpu, Kernel};
use crate::error::{arg_err, shape_err, Result};
use crate::kernel;
use crate::ops::elementwise::{add_row, affine, dropout, mul, mul_row, relu, rsqrt, sub_row};
use crate::ops::matmul::{matmul, uniform_chunks};
use crate::ops::reduce::{mean_rows, sum_rows};
use crate::tensor::{grad_enabled, DType, Tensor};

// Two compositions: llvmpipe's forward shares x through subgroups and reads W from the
// uniform staging buffer; elsewhere (and in every backward pass) neither.
macro_rules! plain {
    ($entry:literal) => {
        kernel!("bn_layer.wgsl" + "part_share8_none.wgsl" + "part_uniform_none.wgsl" + "part_fma8.wgsl", $entry)
    };
}
const FORWARD: Kernel = plain!("forward");
const FORWARD_SHARE: Kernel =
    kernel!("bn_layer.wgsl" + "part_share8_subgroup.wgsl" + "part_uniform_chunks.wgsl" + "part_fma8.wgsl", "forward");
const BACKWARD: Kernel = plain!("backward");
const BACKWARD2: Kernel = plain!("backward2");
const RUNNING: Kernel = plain!("running");

/// Which statistics normalise the batch.
#[derive(Debug, Clone, Copy)]
pub enum BnStats<'a> {
    /// The batch's own mean and biased variance (training).
    Batch,
    /// Stored statistics `[n]` each (inference).
    Stored { mean: &'a Tensor, var: &'a Tensor },
}

/// The layer's settings beside its tensors.
#[derive(Debug, Clone, Copy)]
pub struct BnLayerCfg {
    pub eps: f32,
    /// (probability, seed) of dropout; applied with batch statistics only.
    pub dropout: Option<(f32, u32)>,
}

/// The forward's output and the statistics it normalised by, `[2, n]`: mean, biased
/// variance (for the running averages).
pub struct BnLayerOut {
    pub y: Tensor,
    pub stats: Tensor,
}

/// Invocations a workgroup (one 8-wide subgroup on llvmpipe) and whether the forward
/// shares x through subgroup broadcasts (llvmpipe's composition, [`FORWARD_SHARE`], which
/// also needs the uniform staging buffer).
fn geometry(g: &Gpu) -> (u32, bool) {
    let eight = g.info.subgroup_min_size == 8 && g.info.subgroup_max_size == 8;
    if g.info.device_type == wgpu::DeviceType::Cpu && eight {
        (8, g.features.contains(wgpu::Features::SUBGROUP) && g.uniform_staging().is_some())
    } else {
        (64, false)
    }
}

/// The forward's column groups per invocation and uniform chunks of W (None: W from
/// storage). Both only with sharing (llvmpipe): there a broadcast of x feeding two
/// column groups and W from uniforms took a 128 x 256 -> 256 product from about 2.5 to
/// 1.0 ms, as they do in `matmul_sg.wgsl`. Two groups need n >= 64 to leave each
/// workgroup whole columns to do.
fn forward_plan(share: bool, k: usize, n: usize) -> (u32, Option<u32>) {
    if !share {
        return (1, None);
    }
    let tq = if n >= 64 { 2 } else { 1 };
    (tq, uniform_chunks(n, k, false, tq))
}

/// Whether the fused kernels take this layer on this device: aligned widths, a batch,
/// eight storage bindings (nine where the parameters are one), every binding within
/// [`Gpu::split_binding`] (the kernels bind whole tensors; a layer past it is left to the
/// unfused ops, which split their work), and loops within llvmpipe's trip limit (an invocation of the forward loops rows k / 64
/// times over k, rows / 16 over row blocks, rows storing z and twice rows over z; the
/// backward passes twice rows).
pub fn fits(x: &Tensor, w: &Tensor) -> Result<bool> {
    let g = gpu()?;
    if x.dims() != 2 || w.dims() != 2 || x.dim(1) != w.dim(0) || x.dtype() != DType::F32 {
        return Ok(false);
    }
    let (rows, k, n) = (x.dim(0), w.dim(0), w.dim(1));
    let trips = (rows * k / 64 + rows / 16 + 3 * rows + 64) as u64;
    let within = crate::device::loop_trip_limit()?.is_none_or(|l| trips < l);
    Ok(rows > 0
        && k > 0
        && n > 0
        && k.is_multiple_of(4)
        && n.is_multiple_of(4)
        && g.limits.max_storage_buffers_per_shader_stage >= 8 + g.params_in_storage() as u32
        && [rows * k, k * n, 2 * rows * n + n].iter().all(|&v| (v * 4) as u64 <= g.split_binding())
        && within)
}

#[allow(clippy::too_many_arguments)]
fn params(rows: usize, k: usize, n: usize, cfg: &BnLayerCfg, cap: f32, unbiased: f32) -> [u32; 8] {
    let (p, seed) = cfg.dropout.unwrap_or((0.0, 0));
    // The order of `Params` in bn_layer.wgsl (the seed last: see there).
    [rows as u32, k as u32, n as u32, p.to_bits(), cfg.eps.to_bits(), cap.to_bits(), unbiased.to_bits(), seed]
}

/// Overrides of a pass over `rows` rows (the forward's plan: [`forward_plan`]; the
/// backward passes have no product). The forward's product holds 32 rows at a time
/// where there are that many (about 15% faster than 16 at 128 x 256 -> 256 on
/// llvmpipe: fewer loads of W per FMA).
fn constants(
    wg: u32,
    share: bool,
    batch: bool,
    cfg: &BnLayerCfg,
    rows: usize,
    (tq, chunks): (u32, Option<u32>),
) -> [(&'static str, f64); 8] {
    let drop = batch && cfg.dropout.is_some_and(|(p, _)| p > 0.0);
    let rb = if rows >= 32 { 4.0 } else { 2.0 };
    [
        ("WG", wg as f64),
        ("SHARE", share as u32 as f64),
        ("BATCH", batch as u32 as f64),
        ("DROPOUT", drop as u32 as f64),
        ("RB", rb),
        ("TQ", tq as f64),
        ("UBO", chunks.is_some() as u32 as f64),
        ("UB", chunks.unwrap_or(1) as f64),
    ]
}

/// The layer forward, one dispatch (the caller checks [`fits`]). Recorded on the tape as
/// one op of (x, W, b, gamma, beta).
pub fn fc_bn_relu(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    stats_from: BnStats,
    cfg: BnLayerCfg,
) -> Result<BnLayerOut> {
    if !fits(x, w)? {
        return shape_err("fc_bn_relu", format!("the fused layer does not take {:?} x {:?}", x.shape(), w.shape()));
    }
    let (rows, k, n) = (x.dim(0), w.dim(0), w.dim(1));
    for (name, t) in [("bias", b), ("gamma", gamma), ("beta", beta)] {
        if t.numel() != n {
            return shape_err("fc_bn_relu", format!("{name} of {} values for {n} outputs", t.numel()));
        }
    }
    let cfg = BnLayerCfg { dropout: cfg.dropout.filter(|(p, _)| *p > 0.0), ..cfg };
    if let Some((p, _)) = cfg.dropout {
        if !(0.0..1.0).contains(&p) {
            return arg_err("fc_bn_relu", format!("dropout probability {p} not in [0, 1)"));
        }
    }
    let g = gpu()?;
    let batch = matches!(stats_from, BnStats::Batch);
    let cfg = if batch { cfg } else { BnLayerCfg { dropout: None, ..cfg } };
    let stats = Tensor::empty(&[2, n], DType::F32, "bn_stats")?;
    if let BnStats::Stored { mean, var } = stats_from {
        if mean.numel() != n || var.numel() != n {
            return shape_err(
                "fc_bn_relu",
                format!("stored statistics of {} and {} values", mean.numel(), var.numel()),
            );
        }
        g.copy_at(mean.storage_buffer(), mean.byte_offset(), stats.buffer(), 0, n as u64 * 4);
        g.copy_at(var.storage_buffer(), var.byte_offset(), stats.buffer(), n as u64 * 4, n as u64 * 4);
    }
    let y = Tensor::empty(&[rows, n], DType::F32, "fc_bn_relu")?;
    let z = Tensor::empty(&[rows, n], DType::F32, "fc_bn_relu.z")?;
    let (wg, share) = geometry(g);
    let (tq, chunks) = forward_plan(share, k, n);
    let mut binds: Vec<(u32, Binding)> = [
        (1, x.buffer()),
        (2, w.buffer()),
        (3, b.buffer()),
        (4, gamma.buffer()),
        (5, beta.buffer()),
        (6, stats.buffer()),
        (7, y.buffer()),
        (18, z.buffer()),
    ]
    .into_iter()
    .map(|(i, b)| (i, Binding::whole(b)))
    .collect();
    let kernel = if share { &FORWARD_SHARE } else { &FORWARD };
    let mut copy = None;
    if share {
        // The shared composition declares the chunks whether or not this plan reads them.
        let Some(staging) = g.uniform_staging() else {
            return arg_err("fc_bn_relu", "the shared forward needs the uniform staging buffer");
        };
        binds.extend(g.uniform_chunk_bindings(staging));
        copy = chunks.map(|_| (Binding::whole(w.buffer()), staging, (k * n * 4) as u64));
    }
    g.dispatch_after_copy(
        kernel,
        &constants(wg, share, batch, &cfg, rows, (tq, chunks)),
        &params(rows, k, n, &cfg, 0.0, 0.0),
        &binds,
        [(n / 4).div_ceil(wg as usize * tq as usize) as u32, 1, 1],
        copy,
    )?;
    let saved = Saved { z, stats: stats.clone(), cfg, batch };
    let inputs = [x.clone(), w.clone(), b.clone(), gamma.clone(), beta.clone()];
    let y = y.record_needs(
        "fc_bn_relu",
        inputs.to_vec(),
        Box::new(move |_, dy, needs| layer_backward(&saved, &inputs, dy, needs)),
    );
    Ok(BnLayerOut { y, stats })
}

/// What the backward needs of the forward: z = x W + b and the statistics.
#[derive(Clone)]
struct Saved {
    z: Tensor,
    stats: Tensor,
    cfg: BnLayerCfg,
    batch: bool,
}

impl Saved {
    /// Row `i` of the statistics as its own tensor (0: mean, 1: variance).
    fn stat(&self, i: usize) -> Result<Tensor> {
        let n = self.z.dim(1);
        let t = Tensor::empty(&[n], DType::F32, "bn_stats")?;
        gpu()?.copy_at(self.stats.buffer(), (i * n * 4) as u64, t.buffer(), 0, n as u64 * 4);
        Ok(t)
    }
}

/// The first backward: one dispatch for dz and the column sums, then the products.
/// `t`: (x, W, b, gamma, beta).
fn layer_backward(s: &Saved, t: &[Tensor; 5], dy: &Tensor, needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
    if grad_enabled() {
        return layer_backward_taped(s, t, dy, needs);
    }
    let [x, w, _, gamma, beta] = t;
    let n = w.dim(1);
    let (dz, dsum) = backward_kernel(s, gamma, beta, dy)?;
    let g = gpu()?;
    let part = |i: usize| -> Result<Tensor> {
        let t = Tensor::empty(&[n], DType::F32, "fc_bn_relu.d")?;
        g.copy_at(dsum.buffer(), (i * n * 4) as u64, t.buffer(), 0, n as u64 * 4);
        Ok(t)
    };
    Ok(vec![
        needs[0].then(|| matmul(&dz, w, false, true)).transpose()?,
        needs[1].then(|| matmul(x, &dz, true, false)).transpose()?,
        needs[2].then(|| part(2)).transpose()?,
        needs[3].then(|| part(0)).transpose()?,
        needs[4].then(|| part(1)).transpose()?,
    ])
}

/// dz `[rows, n]` and [dgamma | dbeta | db] `[3, n]` from dy, in one dispatch.
fn backward_kernel(s: &Saved, gamma: &Tensor, beta: &Tensor, dy: &Tensor) -> Result<(Tensor, Tensor)> {
    let (rows, n) = (s.z.dim(0), s.z.dim(1));
    let dz = Tensor::empty(&[rows, n], DType::F32, "fc_bn_relu.dz")?;
    let dsum = Tensor::empty(&[3, n], DType::F32, "fc_bn_relu.dsum")?;
    column_pass(&BACKWARD, s, s.batch, gamma, beta, dy, &[(21, dz.buffer()), (12, dsum.buffer())])?;
    Ok((dz, dsum))
}

/// One of the passes after the forward (backward, backward2): an invocation a vec4 of
/// columns, over every row of dy and the saved z and statistics, with `outputs` bound.
#[allow(clippy::too_many_arguments)]
fn column_pass(
    k: &Kernel,
    s: &Saved,
    batch: bool,
    gamma: &Tensor,
    beta: &Tensor,
    dy: &Tensor,
    outputs: &[(u32, &wgpu::Buffer)],
) -> Result<()> {
    let (rows, n) = (s.z.dim(0), s.z.dim(1));
    let g = gpu()?;
    let (wg, _) = geometry(g);
    let mut buffers =
        vec![(4, gamma.buffer()), (5, beta.buffer()), (6, s.stats.buffer()), (19, dy.buffer()), (20, s.z.buffer())];
    buffers.extend_from_slice(outputs);
    g.dispatch(
        k,
        &constants(wg, false, batch, &s.cfg, rows, (1, None)),
        &params(rows, 0, n, &s.cfg, 0.0, 0.0),
        &buffers,
        [(n / 4).div_ceil(wg as usize) as u32, 1, 1],
    )
}

/// The backward recorded on the tape (`create_graph`): z as a taped linear of (x, W, b);
/// dz the fused [`bn_relu_backward`] where only it is needed (the gradient penalty's
/// input gradient), else the unfused ops differentiated by the tape.
fn layer_backward_taped(s: &Saved, t: &[Tensor; 5], dy: &Tensor, needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
    let [x, w, b, gamma, beta] = t;
    let (x_, w_) = (x.clone(), w.clone());
    let z = s.z.detach().record_needs(
        "linear",
        vec![x.clone(), w.clone(), b.clone()],
        Box::new(move |_, g, needs| {
            Ok(vec![
                needs[0].then(|| matmul(g, &w_, false, true)).transpose()?,
                needs[1].then(|| matmul(&x_, g, true, false)).transpose()?,
                needs[2].then(|| sum_rows(g)).transpose()?,
            ])
        }),
    );
    let (dz, dgamma, dbeta) = if s.batch && !needs[3] && !needs[4] {
        (bn_relu_backward(s, dy, &z, gamma, beta)?, None, None)
    } else {
        let (mean, var) = (s.stat(0)?, s.stat(1)?);
        let from = if s.batch { BnStats::Batch } else { BnStats::Stored { mean: &mean, var: &var } };
        let y = bn_relu_taped(&z, gamma, beta, from, s.cfg)?;
        let mut gs = grad_with_seed(&y, dy, &[&z, gamma, beta], true)?.into_iter();
        let (dz, dg, db) = (gs.next(), gs.next(), gs.next());
        (dz.expect("one gradient per tensor"), dg.filter(|_| needs[3]), db.filter(|_| needs[4]))
    };
    Ok(vec![
        needs[0].then(|| matmul(&dz, w, false, true)).transpose()?,
        needs[1].then(|| matmul(x, &dz, true, false)).transpose()?,
        needs[2].then(|| sum_rows(&dz)).transpose()?,
        dgamma,
        dbeta,
    ])
}

/// dz of the layer (batch statistics) as a taped op of (dy, z, gamma, beta), one
/// dispatch, with the fused second-order rule of the module docs as its backward.
fn bn_relu_backward(s: &Saved, dy: &Tensor, z: &Tensor, gamma: &Tensor, beta: &Tensor) -> Result<Tensor> {
    let (dz, _) = backward_kernel(s, gamma, beta, dy)?;
    let s = s.clone();
    let inputs = [dy.clone(), z.clone(), gamma.clone(), beta.clone()];
    Ok(dz.record_needs(
        "bn_relu_backward",
        inputs.to_vec(),
        Box::new(move |_, gg, needs| {
            let [dy, z, gamma, beta] = &inputs;
            if grad_enabled() {
                // A third derivative: the unfused ops, differentiated twice by the tape.
                let y = bn_relu_taped(z, gamma, beta, BnStats::Batch, s.cfg)?;
                let dz = grad_with_seed(&y, dy, &[z], true)?.remove(0);
                let gs = grad_with_seed(&dz, gg, &[dy, z, gamma, beta], true)?;
                return Ok(gs.into_iter().zip(needs).map(|(g, &n)| n.then_some(g)).collect());
            }
            let (d_dy, d_z, d_gamma) = backward2_kernel(&s, gg, dy, gamma, beta)?;
            Ok(vec![
                needs[0].then_some(d_dy),
                needs[1].then_some(d_z),
                needs[2].then_some(d_gamma),
                needs[3].then(|| Tensor::zeros(beta.shape())).transpose()?,
            ])
        }),
    ))
}

/// The adjoint of [`bn_relu_backward`]'s dz (gg) to (dy, z, gamma), one dispatch.
fn backward2_kernel(
    s: &Saved,
    gg: &Tensor,
    dy: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
) -> Result<(Tensor, Tensor, Tensor)> {
    let (rows, n) = (s.z.dim(0), s.z.dim(1));
    let out = Tensor::empty(&[2 * rows * n + n], DType::F32, "bn_relu_backward2")?;
    column_pass(&BACKWARD2, s, true, gamma, beta, dy, &[(13, gg.buffer()), (14, out.buffer())])?;
    let g = gpu()?;
    let piece = |shape: &[usize], at: usize| -> Result<Tensor> {
        let t = Tensor::empty(shape, DType::F32, "bn_relu_backward2")?;
        g.copy_at(out.buffer(), (at * 4) as u64, t.buffer(), 0, (t.numel() * 4) as u64);
        Ok(t)
    };
    Ok((piece(&[rows, n], 0)?, piece(&[rows, n], rows * n)?, piece(&[n], 2 * rows * n)?))
}

/// Moves running averages toward the batch statistics `stats` `[2, n]` of `rows` rows
/// (as `nn::BatchNorm` does: m = 1 / min(seen + 1, 1 / momentum), the variance unbiased),
/// and counts the batch in `seen`, in one dispatch.
pub fn update_running(
    stats: &Tensor,
    rows: usize,
    mean: &Tensor,
    var: &Tensor,
    seen: &Tensor,
    momentum: f32,
) -> Result<()> {
    let n = mean.numel();
    if stats.numel() != 2 * n || var.numel() != n || seen.numel() != 1 || !n.is_multiple_of(4) {
        return shape_err("update_running", format!("statistics {:?} for {n} features", stats.shape()));
    }
    let unbiased = rows as f32 / (rows.max(2) - 1) as f32;
    let cfg = BnLayerCfg { eps: 0.0, dropout: None };
    let g = gpu()?;
    g.dispatch(
        &RUNNING,
        &[],
        &params(rows, 0, n, &cfg, 1.0 / momentum, unbiased),
        &[(6, stats.buffer()), (15, mean.buffer()), (16, var.buffer()), (17, seen.buffer())],
        [1, 1, 1],
    )
}

/// Reference composition of the layer after z, from the unfused taped ops (the unfused
/// path's arithmetic): normalisation, gamma, beta, ReLU, dropout.
pub fn bn_relu_taped(
    z: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    stats_from: BnStats,
    cfg: BnLayerCfg,
) -> Result<Tensor> {
    let (xn, batch) = match stats_from {
        BnStats::Batch => {
            let mean = mean_rows(z)?;
            let xc = sub_row(z, &mean)?;
            let var = mean_rows(&mul(&xc, &xc)?)?;
            (mul_row(&xc, &rsqrt(&affine(&var, 1.0, cfg.eps)?)?)?, true)
        }
        BnStats::Stored { mean, var } => {
            let inv = crate::tensor::no_grad(|| rsqrt(&affine(var, 1.0, cfg.eps)?))?;
            (mul_row(&sub_row(z, &mean.detach())?, &inv)?, false)
        }
    };
    let h = relu(&add_row(&mul_row(&xn, gamma)?, beta)?)?;
    match cfg.dropout {
        Some((p, seed)) if batch && p > 0.0 => dropout(&h, p, seed),
        _ => Ok(h),
    }
}

/// The layer forward on the CPU, in f64.
pub struct LayerCpu {
    pub y: Vec<f64>,
    pub z: Vec<f64>,
    /// The statistics normalised by (the batch's, or the stored ones): mean, variance.
    pub mean: Vec<f64>,
    pub var: Vec<f64>,
}

/// Shapes and settings of the CPU references: `rows x n` outputs of `k` inputs.
#[derive(Debug, Clone, Copy)]
pub struct CpuLayer {
    pub rows: usize,
    pub k: usize,
    pub n: usize,
    pub eps: f64,
    /// (probability, seed); with batch statistics only.
    pub dropout: Option<(f32, u32)>,
}

impl CpuLayer {
    /// Dropout's factor for flat element `i` (1 without dropout).
    fn keep(&self, i: usize, batch: bool) -> f64 {
        match self.dropout {
            Some((p, seed)) if batch && p > 0.0 => {
                if crate::ops::elementwise::dropout_keep_cpu(seed, i as u32, p) {
                    1.0 / (1.0 - p as f64)
                } else {
                    0.0
                }
            }
            _ => 1.0,
        }
    }

    /// Mean and biased variance of each column of z.
    fn batch_stats(&self, z: &[f64]) -> (Vec<f64>, Vec<f64>) {
        crate::nn::batch_stats_cpu(z, self.rows, self.n)
    }

    /// y = dropout(relu(gamma n + beta)), z = x W + b; `stored`: (mean, var) to normalise
    /// by instead of the batch's.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        x: &[f64],
        w: &[f64],
        b: &[f64],
        gamma: &[f64],
        beta: &[f64],
        stored: Option<(&[f64], &[f64])>,
    ) -> LayerCpu {
        let (r, k, n) = (self.rows, self.k, self.n);
        let mut z = vec![0.0; r * n];
        for i in 0..r {
            for j in 0..n {
                z[i * n + j] = b[j] + (0..k).map(|kk| x[i * k + kk] * w[kk * n + j]).sum::<f64>();
            }
        }
        let (mean, var) = match stored {
            Some((m, v)) => (m.to_vec(), v.to_vec()),
            None => self.batch_stats(&z),
        };
        let batch = stored.is_none();
        let y = (0..r * n)
            .map(|e| {
                let j = e % n;
                let nv = (z[e] - mean[j]) / (var[j] + self.eps).sqrt();
                (gamma[j] * nv + beta[j]).max(0.0) * self.keep(e, batch)
            })
            .collect();
        LayerCpu { y, z, mean, var }
    }

    /// The backward from z: (dz, dgamma, dbeta, db) for output gradient dy, the statistics
    /// those of z (batch) or `stored`.
    pub fn backward(
        &self,
        dy: &[f64],
        z: &[f64],
        gamma: &[f64],
        beta: &[f64],
        stored: Option<(&[f64], &[f64])>,
    ) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
        let (r, n) = (self.rows, self.n);
        let (mean, var) = match stored {
            Some((m, v)) => (m.to_vec(), v.to_vec()),
            None => self.batch_stats(z),
        };
        let batch = stored.is_none();
        let mut dz = vec![0.0; r * n];
        let (mut dg, mut dbeta, mut db) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        for j in 0..n {
            let inv = 1.0 / (var[j] + self.eps).sqrt();
            let nv: Vec<f64> = (0..r).map(|i| (z[i * n + j] - mean[j]) * inv).collect();
            let gh: Vec<f64> = (0..r)
                .map(|i| {
                    let e = i * n + j;
                    let mask = if gamma[j] * nv[i] + beta[j] > 0.0 { 1.0 } else { 0.0 };
                    dy[e] * self.keep(e, batch) * mask
                })
                .collect();
            let s1: f64 = gh.iter().sum();
            let s2: f64 = gh.iter().zip(&nv).map(|(g, v)| g * v).sum();
            dg[j] = s2;
            dbeta[j] = s1;
            for i in 0..r {
                let d = if batch {
                    inv * gamma[j] * (gh[i] - s1 / r as f64 - nv[i] * s2 / r as f64)
                } else {
                    inv * gamma[j] * gh[i]
                };
                dz[i * n + j] = d;
                db[j] += d;
            }
        }
        (dz, dg, dbeta, db)
    }

    /// The adjoint of [`CpuLayer::backward`]'s dz (batch statistics of z) for `gg`:
    /// (d dy, d z, d gamma), by the formulas of the module docs.
    pub fn backward2(
        &self,
        gg: &[f64],
        dy: &[f64],
        z: &[f64],
        gamma: &[f64],
        beta: &[f64],
    ) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let (r, n) = (self.rows, self.n);
        let rf = r as f64;
        let (mean, var) = self.batch_stats(z);
        let (mut d_dy, mut d_z, mut d_gamma) = (vec![0.0; r * n], vec![0.0; r * n], vec![0.0; n]);
        for j in 0..n {
            let inv = 1.0 / (var[j] + self.eps).sqrt();
            let nv: Vec<f64> = (0..r).map(|i| (z[i * n + j] - mean[j]) * inv).collect();
            let keep_mask = |i: usize| {
                let e = i * n + j;
                let mask = if gamma[j] * nv[i] + beta[j] > 0.0 { 1.0 } else { 0.0 };
                self.keep(e, true) * mask
            };
            let gh: Vec<f64> = (0..r).map(|i| dy[i * n + j] * keep_mask(i)).collect();
            let g: Vec<f64> = (0..r).map(|i| gg[i * n + j]).collect();
            let s1: f64 = gh.iter().sum();
            let s2: f64 = gh.iter().zip(&nv).map(|(a, b)| a * b).sum();
            let t: f64 = g.iter().zip(&nv).map(|(a, b)| a * b).sum();
            let sg: f64 = g.iter().sum();
            let sgu: f64 = (0..r).map(|i| g[i] * (gh[i] - s1 / rf - nv[i] * s2 / rf)).sum();
            d_gamma[j] = inv * sgu;
            let dinv = gamma[j] * sgu;
            let gi = gamma[j] * inv;
            let nhat: Vec<f64> = (0..r).map(|i| -gi * (gh[i] * t + s2 * g[i]) / rf).collect();
            let m_nhat = nhat.iter().sum::<f64>() / rf;
            let m_nhat_n = nhat.iter().zip(&nv).map(|(a, b)| a * b).sum::<f64>() / rf;
            for i in 0..r {
                let e = i * n + j;
                d_dy[e] = keep_mask(i) * gi * (g[i] - sg / rf - nv[i] * t / rf);
                d_z[e] = inv * (nhat[i] - m_nhat - nv[i] * m_nhat_n) - dinv * inv * inv * nv[i] / rf;
            }
        }
        (d_dy, d_z, d_gamma)
    }
}
