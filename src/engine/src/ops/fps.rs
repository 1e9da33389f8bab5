//! Farthest-point sampling (PointNet++ set abstraction, step 1). Shader: `shaders/fps.wgsl`.
//!
//! `farthest_point_sample(xyz [B, N, 3] f32, m) -> u32 [B, m]`: the first sample is point
//! 0; each next one is the point with the largest squared distance to the samples chosen
//! so far (distance to a set = the minimum over its points), the lowest index on ties.
//! Not differentiable (indices). `gather_points(xyz, idx)` (ops::group) turns the
//! indices into the sampled coordinates.
//!
//! Squared distances are `dx * dx + dy * dy + dz * dz` with `d = p - q`, every product
//! rounded (the shaders stop drivers from contracting them into fmas), on the GPU and in
//! the CPU reference ([`sq_dist`]), so both pick the same points bit for bit.
//!
//! The whole loop for one cloud is one workgroup of 256 invocations in one dispatch;
//! up to 4,096 points per cloud live in registers, more use a global scratch buffer.

use crate::device::{gpu, Kernel};
use crate::error::{shape_err, Result};
use crate::kernel;
use crate::tensor::{DType, Tensor};

const FPS: Kernel = kernel!("fps.wgsl", "fps");
const FPS_GLOBAL: Kernel = kernel!("fps.wgsl", "fps_global");
/// Largest N the register kernel handles (256 invocations x 16 points).
const REG_POINTS: usize = 256 * 16;

/// `(B, N)` of an f32 point cloud tensor `[B, N, 3]`.
pub(crate) fn cloud_dims(op: &str, t: &Tensor) -> Result<(usize, usize)> {
    if t.dims() != 3 || t.dim(2) != 3 || t.dtype() != DType::F32 {
        return shape_err(op, format!("expects f32 points [B, N, 3], got {:?} {:?}", t.dtype(), t.shape()));
    }
    Ok((t.dim(0), t.dim(1)))
}

/// Squared Euclidean distance exactly as the point-cloud kernels compute it:
/// `(dx * dx + dy * dy) + dz * dz` with `d = a - b`, no fma (Rust never contracts).
#[inline(always)]
pub fn sq_dist(a: &[f32], b: &[f32]) -> f32 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    let dz = a[2] - b[2];
    dx * dx + dy * dy + dz * dz
}

/// Farthest-point sampling: u32 `[B, m]` indices into each cloud of `xyz [B, N, 3]`.
/// Errors when `m > N` (or `N == 0` with `m > 0`).
pub fn farthest_point_sample(xyz: &Tensor, m: usize) -> Result<Tensor> {
    fps_impl(xyz, m, false)
}

/// The same through the any-N kernel (distances in global memory); for tests.
#[doc(hidden)]
pub fn farthest_point_sample_global(xyz: &Tensor, m: usize) -> Result<Tensor> {
    fps_impl(xyz, m, true)
}

fn fps_impl(xyz: &Tensor, m: usize, force_global: bool) -> Result<Tensor> {
    let (b, n) = cloud_dims("farthest_point_sample", xyz)?;
    if m > n {
        return shape_err("farthest_point_sample", format!("{m} samples from clouds of {n} points"));
    }
    let out = Tensor::empty(&[b, m], DType::U32, "fps")?;
    if m == 0 || b == 0 {
        return Ok(out);
    }
    let params = [b as u32, n as u32, m as u32, 0];
    if n <= REG_POINTS && !force_global {
        gpu()?.dispatch(&FPS, &[], &params, &[(1, xyz.buffer()), (2, out.buffer())], [b as u32, 1, 1])?;
    } else {
        let scratch = Tensor::empty(&[b, n], DType::F32, "fps_scratch")?;
        gpu()?.dispatch(
            &FPS_GLOBAL,
            &[],
            &params,
            &[(1, xyz.buffer()), (2, out.buffer()), (3, scratch.buffer())],
            [b as u32, 1, 1],
        )?;
    }
    Ok(out)
}

/// CPU reference of [`farthest_point_sample`] (`xyz` is `[b, n, 3]` row-major); panics
/// when `m > n`.
pub fn fps_cpu(xyz: &[f32], b: usize, n: usize, m: usize) -> Vec<u32> {
    assert!(m <= n, "fps_cpu: {m} samples from {n} points");
    assert_eq!(xyz.len(), b * n * 3, "fps_cpu: xyz length");
    let mut out = vec![0u32; b * m];
    let mut dist = vec![0f32; n];
    for bb in 0..b {
        let pts = &xyz[bb * n * 3..(bb + 1) * n * 3];
        dist.fill(f32::MAX);
        let mut last = 0usize;
        for s in 1..m {
            let c = &pts[last * 3..last * 3 + 3];
            let (mut best_bits, mut best_j) = (0u32, 0usize);
            for j in 0..n {
                let d = sq_dist(&pts[j * 3..j * 3 + 3], c);
                if d < dist[j] {
                    dist[j] = d;
                }
                // Compare bit patterns as the GPU does (non-negative f32 order like u32);
                // scanning upwards with a strict > keeps the lowest index on ties.
                let bits = dist[j].to_bits();
                if j == 0 || bits > best_bits {
                    best_bits = bits;
                    best_j = j;
                }
            }
            last = best_j;
            out[bb * m + s] = last as u32;
        }
    }
    out
}
