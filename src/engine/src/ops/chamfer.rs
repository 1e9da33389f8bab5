//! Chamfer distance. Shader: `shaders/chamfer.wgsl` (the nearest-neighbour search).
//!
//! `chamfer(a [B, N, 3], b [B, M, 3]) -> [B]`:
//! `mean_i min_j |a_i - b_j|^2 + mean_j min_i |b_j - a_i|^2` per cloud (squared
//! Euclidean distances, each direction averaged over its own points; no square root).
//!
//! The nearest neighbours come from [`nn_index`] (not differentiable; ties go to the
//! lowest index); the loss is then built from differentiable ops (gather_points of the
//! neighbours, sub, square, sums, scale), so gradients reach both clouds with the
//! assignment held fixed, as in every Chamfer implementation.

use crate::device::check_loop_trips;
use crate::device::{gpu, grid, Kernel};
use crate::error::{shape_err, Result};
use crate::kernel;
use crate::ops::cloud::{cloud_dims, sq_dist};
use crate::ops::elementwise::{add, scale, square, sub};
use crate::ops::group::gather_points;
use crate::ops::reduce::sum_mid;
use crate::tensor::{DType, Tensor};

const NN_INDEX: Kernel = kernel!("chamfer.wgsl" + "part_sqdist.wgsl", "nn_index");

fn pair_dims(op: &str, a: &Tensor, b: &Tensor) -> Result<(usize, usize, usize)> {
    let (ba, n) = cloud_dims(op, a)?;
    let (bb, m) = cloud_dims(op, b)?;
    if ba != bb {
        return shape_err(op, format!("{ba} clouds against {bb}"));
    }
    if m == 0 && n > 0 {
        return shape_err(op, "no target points to search");
    }
    Ok((ba, n, m))
}

/// For each point of `a [B, N, 3]`, the index of its nearest point (squared distance
/// [`sq_dist`], lowest index on ties) in the same cloud of `b [B, M, 3]`: u32 `[B, N]`.
pub fn nn_index(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let (bsz, n, m) = pair_dims("nn_index", a, b)?;
    check_loop_trips("nn_index", m as u64)?;
    let out = Tensor::empty(&[bsz, n], DType::U32, "nn_index")?;
    gpu()?.dispatch(
        &NN_INDEX,
        &[],
        &[bsz as u32, n as u32, m as u32, 0],
        &[(1, a.buffer()), (2, b.buffer()), (3, out.buffer())],
        grid((bsz * n) as u64, 64),
    )?;
    Ok(out)
}

/// Chamfer distance per cloud, `[B]` (see the module doc); differentiable in `a` and `b`.
pub fn chamfer(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let (bsz, n, m) = pair_dims("chamfer", a, b)?;
    if n == 0 || m == 0 {
        return shape_err("chamfer", "empty clouds");
    }
    let term = |p: &Tensor, q: &Tensor, cnt: usize| -> Result<Tensor> {
        let nn = nn_index(p, q)?;
        let d = square(&sub(p, &gather_points(q, &nn)?)?)?;
        scale(&sum_mid(&d, bsz, cnt * 3, 1)?.reshape(&[bsz])?, 1.0 / cnt as f32)
    };
    add(&term(a, b, n)?, &term(b, a, m)?)
}

/// CPU reference of [`nn_index`].
pub fn nn_index_cpu(a: &[f32], b: &[f32], bsz: usize, n: usize, m: usize) -> Vec<u32> {
    assert_eq!(a.len(), bsz * n * 3, "nn_index_cpu: a length");
    assert_eq!(b.len(), bsz * m * 3, "nn_index_cpu: b length");
    let mut out = vec![0u32; bsz * n];
    for c in 0..bsz {
        for i in 0..n {
            let q = &a[(c * n + i) * 3..(c * n + i) * 3 + 3];
            let (mut best, mut arg) = (f32::INFINITY, 0usize);
            for j in 0..m {
                let d = sq_dist(q, &b[(c * m + j) * 3..(c * m + j) * 3 + 3]);
                if d < best {
                    best = d;
                    arg = j;
                }
            }
            out[c * n + i] = arg as u32;
        }
    }
    out
}

/// CPU reference of [`chamfer`] (f64 means of the f32 squared distances): `[bsz]`.
pub fn chamfer_cpu(a: &[f32], b: &[f32], bsz: usize, n: usize, m: usize) -> Vec<f32> {
    chamfer_with_grad_cpu(a, b, bsz, n, m, None).0
}

/// One direction of [`chamfer_with_grad_cpu`] for cloud `c`: the f64 sum over the `ns`
/// points of `src` of the squared distance to their nearest `nn` among the `nd` of
/// `dst`; with the upstream gradient `g`, its gradients added to `gs` and `gd`.
#[allow(clippy::too_many_arguments)]
fn chamfer_term_cpu(
    src: &[f32],
    dst: &[f32],
    nn: &[u32],
    c: usize,
    ns: usize,
    nd: usize,
    g: Option<f32>,
    gs: &mut [f32],
    gd: &mut [f32],
) -> f64 {
    let mut s = 0f64;
    for i in 0..ns {
        let p = (c * ns + i) * 3;
        let q = (c * nd + nn[c * ns + i] as usize) * 3;
        s += sq_dist(&src[p..p + 3], &dst[q..q + 3]) as f64;
        if let Some(g) = g {
            let w = 2.0 * g / ns as f32;
            for d in 0..3 {
                let diff = src[p + d] - dst[q + d];
                gs[p + d] += w * diff;
                gd[q + d] -= w * diff;
            }
        }
    }
    s
}

/// CPU reference of the loss and, given the upstream gradient `g [bsz]`, its gradients
/// with respect to `a [bsz, n, 3]` and `b [bsz, m, 3]` (empty when `g` is `None`).
pub fn chamfer_with_grad_cpu(
    a: &[f32],
    b: &[f32],
    bsz: usize,
    n: usize,
    m: usize,
    g: Option<&[f32]>,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let ab = nn_index_cpu(a, b, bsz, n, m);
    let ba = nn_index_cpu(b, a, bsz, m, n);
    let mut loss = vec![0f32; bsz];
    let (mut ga, mut gb) =
        if g.is_some() { (vec![0f32; a.len()], vec![0f32; b.len()]) } else { (Vec::new(), Vec::new()) };
    for c in 0..bsz {
        let gc = g.map(|g| g[c]);
        let s1 = chamfer_term_cpu(a, b, &ab, c, n, m, gc, &mut ga, &mut gb);
        let s2 = chamfer_term_cpu(b, a, &ba, c, m, n, gc, &mut gb, &mut ga);
        loss[c] = (s1 / n as f64 + s2 / m as f64) as f32;
    }
    (loss, ga, gb)
}
