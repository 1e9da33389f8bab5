//! Helpers of the point-cloud ops (FPS, ball query, group, Chamfer): the shape check of
//! a cloud tensor and the squared distance exactly as their kernels compute it.

use crate::error::{shape_err, Result};
use crate::tensor::{DType, Tensor};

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
