//! Ball query (PointNet++ set abstraction, step 2). Shader: `shaders/ball_query.wgsl`.
//!
//! `ball_query(xyz [B, N, 3], centroids [B, M, 3], radius, k) -> u32 [B, M, k]`: for each
//! centroid, the first `k` point indices of its cloud, in index order, whose squared
//! distance ([`sq_dist`], the unfused formula shared with FPS) is strictly below
//! `radius * radius` (rounded to f32). A ball with fewer than `k` points is padded with
//! its first index found; an empty ball (impossible when centroids are cloud points)
//! with 0. One invocation per centroid. Not differentiable (indices).

use crate::device::check_loop_trips;
use crate::device::{gpu, grid, Kernel};
use crate::error::{shape_err, Result};
use crate::kernel;
use crate::ops::cloud::{cloud_dims, sq_dist};
use crate::tensor::{DType, Tensor};

const BALL_QUERY: Kernel = kernel!("ball_query.wgsl" + "part_sqdist.wgsl", "ball_query");

/// The first `k` neighbours within `radius` of each centroid: u32 `[B, M, k]`.
pub fn ball_query(xyz: &Tensor, centroids: &Tensor, radius: f32, k: usize) -> Result<Tensor> {
    let (b, n) = cloud_dims("ball_query", xyz)?;
    let (b2, m) = cloud_dims("ball_query", centroids)?;
    if b != b2 {
        return shape_err("ball_query", format!("{b} clouds but {b2} centroid sets"));
    }
    // One invocation scans up to all N points, then pads up to k slots.
    check_loop_trips("ball_query", (n + k) as u64)?;
    let out = Tensor::empty(&[b, m, k], DType::U32, "ball_query")?;
    let r2 = radius * radius;
    gpu()?.dispatch(
        &BALL_QUERY,
        &[],
        &[b as u32, n as u32, m as u32, k as u32, r2.to_bits(), 0],
        &[(1, xyz.buffer()), (2, centroids.buffer()), (3, out.buffer())],
        grid(if k == 0 { 0 } else { (b * m) as u64 }, 64),
    )?;
    Ok(out)
}

/// CPU reference of [`ball_query`] (`xyz [b, n, 3]`, `centroids [b, m, 3]`).
pub fn ball_query_cpu(xyz: &[f32], centroids: &[f32], b: usize, n: usize, m: usize, radius: f32, k: usize) -> Vec<u32> {
    assert_eq!(xyz.len(), b * n * 3, "ball_query_cpu: xyz length");
    assert_eq!(centroids.len(), b * m * 3, "ball_query_cpu: centroids length");
    let r2 = radius * radius;
    let mut out = vec![0u32; b * m * k];
    for bb in 0..b {
        for c in 0..m {
            let cen = &centroids[(bb * m + c) * 3..(bb * m + c) * 3 + 3];
            let row = &mut out[(bb * m + c) * k..(bb * m + c + 1) * k];
            let mut cnt = 0;
            for j in 0..n {
                if cnt == k {
                    break;
                }
                let q = (bb * n + j) * 3;
                if sq_dist(&xyz[q..q + 3], cen) < r2 {
                    row[cnt] = j as u32;
                    cnt += 1;
                }
            }
            let first = if cnt > 0 { row[0] } else { 0 };
            row[cnt..].fill(first);
        }
    }
    out
}
