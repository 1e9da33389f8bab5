//! Losses and norms built from the elementwise and reduction ops (so they are
//! differentiable to any order those are).

use crate::error::Result;
use crate::ops::elementwise::{abs, mul, mul_col, safe_recip, sub, unary_raw, Unary};
use crate::ops::reduce::{mean_all, sum_cols};
use crate::tensor::Tensor;

/// mean |a - b| over all elements (fused on the fused path: `ops::chains`).
pub fn l1_loss(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    if crate::device::fused() {
        return crate::ops::chains::l1_loss(a, b);
    }
    mean_all(&abs(&sub(a, b)?)?)
}

/// mean over the rows of `x` of (||x_r|| - 1)^2, the WGAN-GP penalty of an input
/// gradient (fused on the fused path: `ops::chains`).
pub fn norm_penalty(x: &Tensor) -> Result<Tensor> {
    if crate::device::fused() {
        return crate::ops::chains::norm_penalty(x);
    }
    crate::ops::chains::norm_penalty_composed(x)
}

/// a + alpha_r (b - a) for the rows r of `[rows, cols]` a, b (one kernel on the fused
/// path: `ops::chains`).
pub fn lerp_rows(a: &Tensor, b: &Tensor, alpha: &Tensor) -> Result<Tensor> {
    if crate::device::fused() {
        return crate::ops::chains::lerp_rows(a, b, alpha);
    }
    crate::ops::chains::lerp_rows_composed(a, b, alpha)
}

/// Euclidean norm of each row of `[rows, cols]`: `[rows]`. Its gradient x / ||x|| is
/// taken as zero for a zero row (where the norm has no derivative).
pub fn row_norm(x: &Tensor) -> Result<Tensor> {
    let sq = crate::tensor::no_grad(|| sum_cols(&unary_raw(x, Unary::Square, 0.0, 0.0)?))?;
    let out = unary_raw(&sq, Unary::Sqrt, 0.0, 0.0)?;
    let xs = x.clone();
    Ok(out.record(
        "row_norm",
        vec![x.clone()],
        Box::new(move |n, g| {
            let w = mul(g, &safe_recip(n)?)?;
            Ok(vec![Some(mul_col(&xs, &w)?)])
        }),
    ))
}

/// mean (a - b)^2.
pub fn mse_loss(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let d = sub(a, b)?;
    mean_all(&mul(&d, &d)?)
}

/// CPU reference of [`row_norm`] in f64: the Euclidean norm of each row of `x [rows, cols]`.
pub fn row_norm_cpu(x: &[f64], rows: usize, cols: usize) -> Vec<f64> {
    (0..rows).map(|i| x[i * cols..(i + 1) * cols].iter().map(|e| e * e).sum::<f64>().sqrt()).collect()
}
