//! Fused elementwise chains: runs of small ops the training tape repeats, each as one
//! pass (shader: `shaders/chains.wgsl`). Each is the same function as its unfused
//! composition (named beside it, and what the unfused path runs):
//!
//! - [`l1_loss`]: mean |a - b| (`mean_all(abs(sub(a, b)))`): two dispatches, backward one.
//! - [`norm_penalty`]: mean over rows of (||x_r|| - 1)^2, the WGAN-GP penalty of a
//!   gradient (`mean_all(square(affine(row_norm(x), 1, -1)))`): two, backward one.
//! - [`lerp_rows`]: a + alpha_r (b - a) for rows r (`add(a, mul_col(sub(b, a), alpha))`):
//!   one; its backward is the composition's, taped.
//!
//! A backward that is itself taped (`create_graph`) is the composition's, recomputed
//! with taped ops and differentiated by the tape ([`taped_vjp`]), so every order is exact.
//! The kernels bind whole tensors: where one would pass [`crate::device::Gpu::split_binding`]
//! (or a row would loop past llvmpipe's limit) the composition runs instead, its ops
//! splitting their work (`ops/split.rs`).

use crate::autograd::grad_with_seed;
use crate::device::{gpu, grid, Kernel};
use crate::error::{shape_err, Result};
use crate::kernel;
use crate::ops::elementwise::{abs, add, affine, mul_col, square, sub};
use crate::ops::loss::row_norm;
use crate::ops::reduce::{mean_all, sum_scaled_raw};
use crate::tensor::{enable_grad, grad_enabled, DType, Tensor};

const ABSDIFF_SUM: Kernel = kernel!("chains.wgsl", "absdiff_sum");
const ABSDIFF_GRAD: Kernel = kernel!("chains.wgsl", "absdiff_grad");
const ROW_PENALTY: Kernel = kernel!("chains.wgsl", "row_penalty");
const ROW_PENALTY_GRAD: Kernel = kernel!("chains.wgsl", "row_penalty_grad");
const LERP_ROWS: Kernel = kernel!("chains.wgsl", "lerp_rows");

/// Elements per invocation of the L1 loss's first pass.
const CHUNK: usize = 64;

fn check_f32(op: &str, ts: &[&Tensor]) -> Result<()> {
    if ts.iter().any(|t| t.dtype() != DType::F32) {
        return shape_err(op, "expects f32 tensors");
    }
    Ok(())
}

/// Whether the fused kernel may bind every one of `ts` whole.
fn fits(ts: &[&Tensor]) -> Result<bool> {
    let limit = gpu()?.split_binding();
    Ok(ts.iter().all(|t| (t.numel() * 4) as u64 <= limit))
}

/// The gradients of `f(inputs)` for output gradient `g`, with `f` recomputed from taped
/// ops and differentiated by the tape: a fused op's backward where it has no fused rule,
/// or where the backward is itself taped (then so are these gradients).
pub(crate) fn taped_vjp(
    f: impl Fn(&[Tensor]) -> Result<Tensor>,
    inputs: &[Tensor],
    g: &Tensor,
    needs: &[bool],
) -> Result<Vec<Option<Tensor>>> {
    let create_graph = grad_enabled();
    let y = enable_grad(|| f(inputs))?;
    let wrt: Vec<&Tensor> = inputs.iter().collect();
    let gs = grad_with_seed(&y, g, &wrt, create_graph)?;
    Ok(gs.into_iter().zip(needs).map(|(g, &n)| n.then_some(g)).collect())
}

/// The unfused composition of [`l1_loss`].
pub fn l1_loss_composed(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    mean_all(&abs(&sub(a, b)?)?)
}

/// mean |a - b| over all elements (same shapes): `[1]`.
pub fn l1_loss(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    check_f32("l1_loss", &[a, b])?;
    if a.shape() != b.shape() {
        return shape_err("l1_loss", format!("{:?} against {:?}", a.shape(), b.shape()));
    }
    if !fits(&[a, b])? {
        return l1_loss_composed(a, b);
    }
    let n = a.numel();
    let chunks = n.div_ceil(CHUNK).max(1);
    let partial = Tensor::empty(&[chunks], DType::F32, "l1_partial")?;
    let g = gpu()?;
    g.dispatch(
        &ABSDIFF_SUM,
        &[],
        &[n as u32, 0, CHUNK as u32, 0],
        &[(1, a.buffer()), (2, b.buffer()), (3, partial.buffer())],
        grid(chunks as u64, 256),
    )?;
    if n == 0 {
        g.clear_range(partial.buffer(), 0, 4);
    }
    let inv = 1.0 / n.max(1) as f32;
    let loss = sum_scaled_raw(&partial, 1, chunks, 1, inv)?.reshape(&[1])?;
    let (a_, b_) = (a.clone(), b.clone());
    Ok(loss.record_needs(
        "l1_loss",
        vec![a.clone(), b.clone()],
        Box::new(move |_, gl, needs| {
            if grad_enabled() {
                return taped_vjp(|t| l1_loss_composed(&t[0], &t[1]), &[a_.clone(), b_.clone()], gl, needs);
            }
            let da = Tensor::empty(a_.shape(), DType::F32, "l1_grad")?;
            let db = if needs[1] { Some(Tensor::empty(a_.shape(), DType::F32, "l1_grad")?) } else { None };
            gpu()?.dispatch(
                &ABSDIFF_GRAD,
                &[("WITH_B", db.is_some() as u32 as f64)],
                &[n as u32, 0, 0, inv.to_bits()],
                &[
                    (1, a_.buffer()),
                    (2, b_.buffer()),
                    (3, da.buffer()),
                    (4, db.as_ref().unwrap_or(&da).buffer()),
                    (5, gl.buffer()),
                ],
                grid(n as u64, 256),
            )?;
            Ok(vec![needs[0].then_some(da), db])
        }),
    ))
}

/// The unfused composition of [`norm_penalty`].
pub fn norm_penalty_composed(x: &Tensor) -> Result<Tensor> {
    mean_all(&square(&affine(&row_norm(x)?, 1.0, -1.0)?)?)
}

/// mean over the rows of `x` `[rows, cols]` of (||x_r|| - 1)^2: `[1]`. Its gradient
/// through a zero row's norm is taken as 0, as [`row_norm`]'s is.
pub fn norm_penalty(x: &Tensor) -> Result<Tensor> {
    check_f32("norm_penalty", &[x])?;
    if x.dims() != 2 || x.dim(0) == 0 {
        return shape_err("norm_penalty", format!("expects a matrix with rows, got {:?}", x.shape()));
    }
    let (rows, cols) = (x.dim(0), x.dim(1));
    // An invocation loops over its row's columns.
    let long_rows = crate::device::loop_trip_limit()?.is_some_and(|l| cols as u64 + 64 >= l);
    if long_rows || !fits(&[x])? {
        return norm_penalty_composed(x);
    }
    let per_row = Tensor::empty(&[rows], DType::F32, "norm_penalty")?;
    let norms = Tensor::empty(&[rows], DType::F32, "norm_penalty.norms")?;
    gpu()?.dispatch(
        &ROW_PENALTY,
        &[],
        &[rows as u32, cols as u32, 0, 0],
        &[(1, x.buffer()), (3, per_row.buffer()), (4, norms.buffer())],
        grid(rows as u64, 256),
    )?;
    let inv = 1.0 / rows as f32;
    let pen = sum_scaled_raw(&per_row, 1, rows, 1, inv)?.reshape(&[1])?;
    let x_ = x.clone();
    Ok(pen.record_needs(
        "norm_penalty",
        vec![x.clone()],
        Box::new(move |_, gp, needs| {
            if grad_enabled() {
                return taped_vjp(|t| norm_penalty_composed(&t[0]), std::slice::from_ref(&x_), gp, needs);
            }
            let dx = Tensor::empty(x_.shape(), DType::F32, "norm_penalty_grad")?;
            gpu()?.dispatch(
                &ROW_PENALTY_GRAD,
                &[],
                &[(rows * cols) as u32, cols as u32, 0, inv.to_bits()],
                &[(1, x_.buffer()), (3, dx.buffer()), (5, gp.buffer()), (6, norms.buffer())],
                grid((rows * cols) as u64, 256),
            )?;
            Ok(vec![Some(dx)])
        }),
    ))
}

/// The unfused composition of [`lerp_rows`].
pub fn lerp_rows_composed(a: &Tensor, b: &Tensor, alpha: &Tensor) -> Result<Tensor> {
    add(a, &mul_col(&sub(b, a)?, alpha)?)
}

/// a + alpha_r (b - a) for `[rows, cols]` a and b and `[rows]` alpha.
pub fn lerp_rows(a: &Tensor, b: &Tensor, alpha: &Tensor) -> Result<Tensor> {
    check_f32("lerp_rows", &[a, b, alpha])?;
    if a.shape() != b.shape() || a.dims() != 2 || alpha.numel() != a.dim(0) {
        return shape_err("lerp_rows", format!("{:?}, {:?} and {:?}", a.shape(), b.shape(), alpha.shape()));
    }
    if !fits(&[a, b])? {
        return lerp_rows_composed(a, b, alpha);
    }
    let out = Tensor::empty(a.shape(), DType::F32, "lerp_rows")?;
    let n = a.numel();
    gpu()?.dispatch(
        &LERP_ROWS,
        &[],
        &[n as u32, a.dim(1).max(1) as u32, 0, 0],
        &[(1, a.buffer()), (2, b.buffer()), (3, out.buffer()), (6, alpha.buffer())],
        grid(n as u64, 256),
    )?;
    let inputs = [a.clone(), b.clone(), alpha.clone()];
    Ok(out.record_needs(
        "lerp_rows",
        inputs.to_vec(),
        Box::new(move |_, g, needs| taped_vjp(|t| lerp_rows_composed(&t[0], &t[1], &t[2]), &inputs, g, needs)),
    ))
}

/// CPU reference of [`l1_loss`] in f64.
pub fn l1_loss_cpu(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).sum::<f64>() / a.len().max(1) as f64
}

/// CPU reference of [`norm_penalty`] in f64, for `x` of rows of `cols` values.
pub fn norm_penalty_cpu(x: &[f64], cols: usize) -> f64 {
    let rows = x.len() / cols.max(1);
    x.chunks(cols.max(1)).map(|r| (r.iter().map(|v| v * v).sum::<f64>().sqrt() - 1.0).powi(2)).sum::<f64>()
        / rows.max(1) as f64
}

/// CPU reference of [`lerp_rows`] in f64.
pub fn lerp_rows_cpu(a: &[f64], b: &[f64], alpha: &[f64], cols: usize) -> Vec<f64> {
    (0..a.len()).map(|e| a[e] + (b[e] - a[e]) * alpha[e / cols.max(1)]).collect()
}
