//! Sums, means and maxima over one axis, with their adjoints (broadcast, scatter).
//! Shader: `shaders/reduce.wgsl`. Every reduction works on a `[A, K, I]` view and
//! reduces the middle axis K: rows of a matrix are `[1, R, C]`, columns `[R, C, 1]`.

use crate::device::{gpu, grid, Binding, Kernel};
use crate::error::{shape_err, Result};
use crate::kernel;
use crate::ops::elementwise::scale;
use crate::ops::split::{for_each_piece, Cut, Operand};
use crate::ops::Real;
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

/// Whether the kernels take 4 consecutive i per invocation (the V4 form: vec4 loads).
fn v4(i: usize) -> bool {
    i.is_multiple_of(4)
}

/// Scalar and vector binding slots of each operand (the kernels declare both views).
const X: &[u32] = &[1, 5];
const IDX: &[u32] = &[2, 7];
const OUT: &[u32] = &[3, 6];
const OUT_IDX: &[u32] = &[4, 8];

/// Records `kernel` on `[a, k, i]` in pieces of whole slabs of `a` (every operand split
/// along `a`), `per_slab` elements a slab (an invocation each, or each 4 in the V4 form),
/// `scale` as the kernel's factor (expand).
fn record_slabs(
    op: &str,
    kernel: &Kernel,
    (a, k, i): (usize, usize, usize),
    per_slab: usize,
    scale: f32,
    operands: &[Operand],
) -> Result<()> {
    let g = gpu()?;
    let lanes = if v4(i) { per_slab / 4 } else { per_slab };
    for_each_piece(op, a, Cut::ANY, operands, |p, binds| {
        g.dispatch_bound(
            kernel,
            &[("V4", v4(i) as u32 as f64)],
            &[p.rows as u32, k as u32, i as u32, 0, scale.to_bits()],
            binds,
            grid((p.rows * lanes) as u64, 256),
        )
    })
}

fn sum_mid_raw(x: &Tensor, a: usize, k: usize, i: usize, scale: f32) -> Result<Tensor> {
    check("sum", x, a, k, i)?;
    if k == 0 {
        return Tensor::zeros(&[a, i]);
    }
    // Long axes are always chunked: llvmpipe stops an invocation's loops after 65,535
    // trips in all, silently, so no invocation may loop that long. A chunk of rows must
    // also fit one binding (only very wide rows make it smaller).
    let g = gpu()?;
    let serial = if crate::device::fused() { SERIAL } else { CHUNK };
    let chunk = if a * i < WIDE && k > serial { CHUNK } else { k.min(MAX_LOOP) };
    // (At least 2 rows a chunk, so that each pass shortens the axis.)
    let chunk = chunk.min((g.split_binding() as usize / 4 / i.max(1)).max(2));
    let chunks = k.div_ceil(chunk);
    let out = Tensor::empty(&[a, chunks, i], DType::F32, "sum")?;
    // The factor goes on the last pass only.
    let pass_scale = if chunks == 1 { scale } else { 1.0 };
    let record = |a: usize, binds: &[(u32, Binding)], k: usize| {
        let chunks = k.div_ceil(chunk);
        g.dispatch_bound(
            &SUM_MID,
            &[("V4", v4(i) as u32 as f64)],
            &[a as u32, k as u32, i as u32, chunk as u32, pass_scale.to_bits()],
            binds,
            grid((a * chunks * if v4(i) { i / 4 } else { i }) as u64, 256),
        )
    };
    // Pieces of whole chunks of one [k, i] slab (each chunk sums in the same order as in
    // one dispatch), the slab `base` values into x.
    let by_chunks = |xb: usize, ob: usize| {
        let operands = [
            Operand::rows(x.buffer(), chunk * i, k * i, X).at(xb),
            Operand::rows_out(out.buffer(), i, chunks * i, OUT).at(ob),
        ];
        for_each_piece("sum", chunks, Cut::ANY, &operands, |p, binds| {
            record(1, binds, (k - p.row0 * chunk).min(p.rows * chunk))
        })
    };
    if a == 1 {
        by_chunks(0, 0)?;
    } else if (k * i * 4) as u64 <= g.split_binding() {
        // Pieces of whole slabs.
        let operands = [
            Operand::rows(x.buffer(), k * i, a * k * i, X),
            Operand::rows_out(out.buffer(), chunks * i, a * chunks * i, OUT),
        ];
        for_each_piece("sum", a, Cut::ANY, &operands, |p, binds| record(p.rows, binds, k))?;
    } else {
        // Slabs larger than a binding: each on its own, in chunks.
        for aa in 0..a {
            by_chunks(aa * k * i, aa * chunks * i)?;
        }
    }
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
    let g = gpu()?;
    if a > 1 {
        let operands = [Operand::rows(x.buffer(), i, a * i, X), Operand::rows_out(out.buffer(), k * i, a * k * i, OUT)];
        record_slabs("expand", &EXPAND_MID, (a, k, i), k * i, scale, &operands)?;
    } else {
        // One row repeated: pieces of the copies.
        let operands = [Operand::whole(x.buffer(), X), Operand::rows_out(out.buffer(), i, k * i, OUT)];
        for_each_piece("expand", k, Cut::ANY, &operands, |p, binds| {
            g.dispatch_bound(
                &EXPAND_MID,
                &[("V4", v4(i) as u32 as f64)],
                &[1, p.rows as u32, i as u32, 0, scale.to_bits()],
                binds,
                grid((p.rows * if v4(i) { i / 4 } else { i }) as u64, 256),
            )
        })?;
    }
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
    let operands = [Operand::rows(x.buffer(), k * i, a * k * i, X), Operand::rows_out(out.buffer(), i, a * i, OUT_IDX)];
    record_slabs("argmax", &ARGMAX_MID, (a, k, i), i, 1.0, &operands)?;
    Ok(out)
}

/// `out[a, i] = x[a, idx[a, i], i]`; its adjoint is [`scatter_mid`].
pub fn gather_mid(x: &Tensor, idx: &Tensor, a: usize, k: usize, i: usize) -> Result<Tensor> {
    check("gather_mid", x, a, k, i)?;
    let out = Tensor::empty(&[a, i], DType::F32, "gather_mid")?;
    let operands = [
        // (Its V4 form reads x by element: each of the 4 has its own k.)
        Operand::rows(x.buffer(), k * i, a * k * i, &[1]),
        Operand::rows(idx.buffer(), i, a * i, IDX),
        Operand::rows_out(out.buffer(), i, a * i, OUT),
    ];
    record_slabs("gather_mid", &GATHER_MID, (a, k, i), i, 1.0, &operands)?;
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
    let operands = [
        Operand::rows(x.buffer(), i, a * i, X),
        Operand::rows(idx.buffer(), i, a * i, IDX),
        Operand::rows_out(out.buffer(), k * i, a * k * i, OUT),
    ];
    record_slabs("scatter_mid", &SCATTER_MID, (a, k, i), k * i, 1.0, &operands)?;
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

/// CPU reference of the sum over the middle axis of `[a, k, i]` (f64 accumulation).
pub fn sum_mid_cpu<T: Real>(x: &[T], a: usize, k: usize, i: usize) -> Vec<T> {
    (0..a * i).map(|s| T::from_f64((0..k).map(|kk| x[((s / i) * k + kk) * i + s % i].to_f64()).sum())).collect()
}

/// CPU reference of the max over the middle axis: (values, first argmax).
pub fn max_mid_cpu<T: Real>(x: &[T], a: usize, k: usize, i: usize) -> (Vec<T>, Vec<u32>) {
    let mut vals = vec![T::ZERO; a * i];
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

/// CPU reference of [`expand_mid`]: `[a, i]` repeated along a middle axis of `k`.
pub fn expand_mid_cpu<T: Real>(x: &[T], a: usize, k: usize, i: usize) -> Vec<T> {
    (0..a * k * i).map(|t| x[(t / (k * i)) * i + t % i]).collect()
}

/// CPU reference of [`gather_mid`]: `x [a, k, i]` at `idx [a, i]` along the middle axis.
pub fn gather_mid_cpu<T: Real>(x: &[T], idx: &[u32], a: usize, k: usize, i: usize) -> Vec<T> {
    (0..a * i).map(|s| x[((s / i) * k + idx[s] as usize) * i + s % i]).collect()
}

/// CPU reference of [`scatter_mid`]: `y [a, i]` placed at `idx` in zeros `[a, k, i]`.
pub fn scatter_mid_cpu<T: Real>(y: &[T], idx: &[u32], a: usize, k: usize, i: usize) -> Vec<T> {
    (0..a * k * i)
        .map(|t| {
            let (aa, kk, ii) = (t / (k * i), (t / i) % k, t % i);
            if idx[aa * i + ii] as usize == kk {
                y[aa * i + ii]
            } else {
                T::ZERO
            }
        })
        .collect()
}
