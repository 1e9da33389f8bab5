//! Sums, means and maxima over one axis, with their adjoints (broadcast, scatter).
//! Shader: `shaders/reduce.wgsl`. Every reduction works on a `[A, K, I]` view and
//! reduces the middle axis K: rows of a matrix are `[1, R, C]`, columns `[R, C, 1]`.

use crate::device::{gpu, grid, Kernel};
use crate::error::{shape_err, Result};
use crate::kernel;
use crate::ops::elementwise::scale;
use crate::tensor::{DType, Tensor};

const SUM_MID: Kernel = kernel!("reduce.wgsl", "sum_mid");
const EXPAND_MID: Kernel = kernel!("reduce.wgsl", "expand_mid");
const ARGMAX_MID: Kernel = kernel!("reduce.wgsl", "argmax_mid");
const GATHER_MID: Kernel = kernel!("reduce.wgsl", "gather_mid");
const SCATTER_MID: Kernel = kernel!("reduce.wgsl", "scatter_mid");

/// Outputs below this count use two passes (chunked partial sums) so a long axis still
/// spreads over many invocations. The summation order is fixed: results are deterministic.
const WIDE: usize = 16384;
const CHUNK: usize = 64;
const MAX_LOOP: usize = 16384;
/// On the fused path an axis this short is summed in one pass whatever the output count
/// (a loop of 1,024 loads costs less than a second dispatch); the unfused path chunks
/// every axis longer than `CHUNK`, as before.
const SERIAL: usize = 1024;

fn check(op: &str, x: &Tensor, a: usize, k: usize, i: usize) -> Result<()> {
    if x.numel() != a * k * i || x.dtype() != DType::F32 {
        return shape_err(op, format!("an f32 tensor of {} elements expected, got {:?}", a * k * i, x.shape()));
    }
    Ok(())
}

fn sum_mid_raw(x: &Tensor, a: usize, k: usize, i: usize, scale: f32) -> Result<Tensor> {
    check("sum", x, a, k, i)?;
    if k == 0 {
        return Tensor::zeros(&[a, i]);
    }
    // Long axes are always chunked: llvmpipe stops an invocation's loops after 65,535
    // trips in all, silently, so no invocation may loop that long.
    let serial = if crate::device::fused() { SERIAL } else { CHUNK };
    let chunk = if a * i < WIDE && k > serial { CHUNK } else { k.min(MAX_LOOP) };
    let chunks = k.div_ceil(chunk);
    let out = Tensor::empty(&[a, chunks, i], DType::F32, "sum")?;
    // The factor goes on the last pass only.
    let pass_scale = if chunks == 1 { scale } else { 1.0 };
    gpu()?.dispatch(
        &SUM_MID,
        &[],
        &[a as u32, k as u32, i as u32, chunk as u32, pass_scale.to_bits()],
        &[(1, x.buffer()), (3, out.buffer())],
        grid((a * chunks * i) as u64, 256),
    )?;
    if chunks == 1 {
        out.reshape(&[a, i])
    } else {
        sum_mid_raw(&out, a, chunks, i, scale)
    }
}

/// `scale` times the sum over the middle axis, not recorded on the tape.
pub(crate) fn sum_scaled_raw(x: &Tensor, a: usize, k: usize, i: usize, scale: f32) -> Result<Tensor> {
    sum_mid_raw(x, a, k, i, scale)
}

/// Sum over the middle axis of `x` viewed as `[a, k, i]`, giving `[a, i]`.
pub fn sum_mid(x: &Tensor, a: usize, k: usize, i: usize) -> Result<Tensor> {
    sum_mid_scaled(x, a, k, i, 1.0)
}

/// `scale` times [`sum_mid`], in the same dispatches (a mean with scale = 1 / k).
pub fn sum_mid_scaled(x: &Tensor, a: usize, k: usize, i: usize, scale: f32) -> Result<Tensor> {
    let out = sum_mid_raw(x, a, k, i, scale)?;
    let shape = x.shape().to_vec();
    Ok(out.record(
        "sum",
        vec![x.clone()],
        Box::new(move |_, g| Ok(vec![Some(expand_mid_scaled(g, a, k, i, scale)?.reshape(&shape)?)])),
    ))
}

/// Broadcast `x` (`[a, i]`) along a new middle axis of length `k`: `[a, k, i]`.
pub fn expand_mid(x: &Tensor, a: usize, k: usize, i: usize) -> Result<Tensor> {
    expand_mid_scaled(x, a, k, i, 1.0)
}

/// `scale` times [`expand_mid`], in its one dispatch.
pub fn expand_mid_scaled(x: &Tensor, a: usize, k: usize, i: usize, scale: f32) -> Result<Tensor> {
    check("expand", x, a, 1, i)?;
    let out = Tensor::empty(&[a, k, i], DType::F32, "expand")?;
    gpu()?.dispatch(
        &EXPAND_MID,
        &[],
        &[a as u32, k as u32, i as u32, 0, scale.to_bits()],
        &[(1, x.buffer()), (3, out.buffer())],
        grid((a * k * i) as u64, 256),
    )?;
    let shape = x.shape().to_vec();
    Ok(out.record(
        "expand",
        vec![x.clone()],
        Box::new(move |_, g| Ok(vec![Some(sum_mid_scaled(g, a, k, i, scale)?.reshape(&shape)?)])),
    ))
}

/// Sum of each column of `[rows, cols]`: `[cols]`.
pub fn sum_rows(x: &Tensor) -> Result<Tensor> {
    let (r, c) = dims2("sum_rows", x)?;
    sum_mid(x, 1, r, c)?.reshape(&[c])
}

/// Sum of each row of `[rows, cols]`: `[rows]`.
pub fn sum_cols(x: &Tensor) -> Result<Tensor> {
    let (r, c) = dims2("sum_cols", x)?;
    sum_mid(x, r, c, 1)?.reshape(&[r])
}

/// Sum of all elements: `[1]`.
pub fn sum_all(x: &Tensor) -> Result<Tensor> {
    sum_mid(x, 1, x.numel(), 1)?.reshape(&[1])
}

/// The mean of all elements: `[1]` (on the fused path the factor rides on the sum's
/// last pass, and on the broadcast of its backward).
pub fn mean_all(x: &Tensor) -> Result<Tensor> {
    let inv = 1.0 / x.numel().max(1) as f32;
    if crate::device::fused() {
        return sum_mid_scaled(x, 1, x.numel(), 1, inv)?.reshape(&[1]);
    }
    scale(&sum_all(x)?, inv)
}

/// The mean of each column of `[rows, cols]`: `[cols]`.
pub fn mean_rows(x: &Tensor) -> Result<Tensor> {
    let (r, c) = dims2("mean_rows", x)?;
    let inv = 1.0 / r.max(1) as f32;
    if crate::device::fused() {
        return sum_mid_scaled(x, 1, r, c, inv)?.reshape(&[c]);
    }
    scale(&sum_rows(x)?, inv)
}

/// Broadcast a row `[cols]` to `[rows, cols]`.
pub fn repeat_rows(x: &Tensor, rows: usize) -> Result<Tensor> {
    expand_mid(x, 1, rows, x.numel())?.reshape(&[rows, x.numel()])
}

pub(crate) fn dims2(op: &str, x: &Tensor) -> Result<(usize, usize)> {
    if x.dims() != 2 {
        return shape_err(op, format!("expects a matrix, got {:?}", x.shape()));
    }
    Ok((x.dim(0), x.dim(1)))
}

/// Index of the first maximum along the middle axis of `[a, k, i]` (u32 `[a, i]`).
pub fn argmax_mid(x: &Tensor, a: usize, k: usize, i: usize) -> Result<Tensor> {
    check("argmax", x, a, k, i)?;
    if k == 0 {
        return shape_err("argmax", "empty axis");
    }
    let out = Tensor::empty(&[a, i], DType::U32, "argmax")?;
    gpu()?.dispatch(
        &ARGMAX_MID,
        &[],
        &[a as u32, k as u32, i as u32, 0],
        &[(1, x.buffer()), (4, out.buffer())],
        grid((a * i) as u64, 256),
    )?;
    Ok(out)
}

/// `out[a, i] = x[a, idx[a, i], i]`; its adjoint is [`scatter_mid`].
pub fn gather_mid(x: &Tensor, idx: &Tensor, a: usize, k: usize, i: usize) -> Result<Tensor> {
    check("gather_mid", x, a, k, i)?;
    let out = Tensor::empty(&[a, i], DType::F32, "gather_mid")?;
    gpu()?.dispatch(
        &GATHER_MID,
        &[],
        &[a as u32, k as u32, i as u32, 0],
        &[(1, x.buffer()), (2, idx.buffer()), (3, out.buffer())],
        grid((a * i) as u64, 256),
    )?;
    let (idx, shape) = (idx.clone(), x.shape().to_vec());
    Ok(out.record(
        "gather_mid",
        vec![x.clone()],
        Box::new(move |_, g| Ok(vec![Some(scatter_mid(g, &idx, a, k, i)?.reshape(&shape)?)])),
    ))
}

/// `out[a, k, i] = x[a, i]` where `idx[a, i] == k`, else 0.
pub fn scatter_mid(x: &Tensor, idx: &Tensor, a: usize, k: usize, i: usize) -> Result<Tensor> {
    check("scatter_mid", x, a, 1, i)?;
    let out = Tensor::empty(&[a, k, i], DType::F32, "scatter_mid")?;
    gpu()?.dispatch(
        &SCATTER_MID,
        &[],
        &[a as u32, k as u32, i as u32, 0],
        &[(1, x.buffer()), (2, idx.buffer()), (3, out.buffer())],
        grid((a * k * i) as u64, 256),
    )?;
    let (idx, shape) = (idx.clone(), x.shape().to_vec());
    Ok(out.record(
        "scatter_mid",
        vec![x.clone()],
        Box::new(move |_, g| Ok(vec![Some(gather_mid(g, &idx, a, k, i)?.reshape(&shape)?)])),
    ))
}

/// Max over the middle axis of `[a, k, i]`: values `[a, i]` (differentiable, the gradient
/// goes to the first maximum) and the argmax.
pub fn max_mid(x: &Tensor, a: usize, k: usize, i: usize) -> Result<(Tensor, Tensor)> {
    let idx = argmax_mid(x, a, k, i)?;
    Ok((gather_mid(x, &idx, a, k, i)?, idx))
}

/// CPU reference of the sum over the middle axis (f64 accumulation).
pub fn sum_mid_cpu(x: &[f32], a: usize, k: usize, i: usize) -> Vec<f32> {
    let mut out = vec![0f32; a * i];
    for aa in 0..a {
        for ii in 0..i {
            out[aa * i + ii] = (0..k).map(|kk| x[(aa * k + kk) * i + ii] as f64).sum::<f64>() as f32;
        }
    }
    out
}

/// CPU reference of the max over the middle axis: (values, first argmax).
pub fn max_mid_cpu(x: &[f32], a: usize, k: usize, i: usize) -> (Vec<f32>, Vec<u32>) {
    let mut vals = vec![0f32; a * i];
    let mut args = vec![0u32; a * i];
    for aa in 0..a {
        for ii in 0..i {
            let mut best = x[aa * k * i + ii];
            let mut arg = 0;
            for kk in 1..k {
                let v = x[(aa * k + kk) * i + ii];
                if v > best {
                    best = v;
                    arg = kk;
                }
            }
            vals[aa * i + ii] = best;
            args[aa * i + ii] = arg as u32;
        }
    }
    (vals, args)
}
