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
//! the CPU reference ([`sq_dist`](crate::ops::cloud::sq_dist)), so both pick the same points bit for bit.
//!
//! The whole loop for one cloud is one workgroup (256 invocations on GPUs) in one
//! dispatch; up to 16 points per invocation live in registers (N <= 4,096), larger
//! clouds keep their distances in a global scratch buffer. On lavapipe the loop is split over several dispatches where it would
//! pass llvmpipe's limit on loop trips per invocation ([`loop_trip_limit`](crate::device::loop_trip_limit)).

use crate::device::{check_loop_trips, gpu, loop_trip_limit, Kernel};
use crate::error::{shape_err, Result};
use crate::kernel;
use crate::ops::cloud::{cloud_dims, sq_dist};
use crate::tensor::{DType, Tensor};

const FPS: Kernel = kernel!("fps.wgsl" + "part_sqdist.wgsl", "fps");
const FPS_GLOBAL: Kernel = kernel!("fps.wgsl" + "part_sqdist.wgsl", "fps_global");
/// Points per invocation the register kernel holds (`PT` in the shader).
const REG_PER_INVOCATION: usize = 16;
/// Workgroup size on GPUs (see [`workgroup_size`] for CPU adapters).
const GPU_WG: u32 = 256;

/// Farthest-point sampling: u32 `[B, m]` indices into each cloud of `xyz [B, N, 3]`.
/// Errors when `m > N` (or `N == 0` with `m > 0`).
pub fn farthest_point_sample(xyz: &Tensor, m: usize) -> Result<Tensor> {
    fps_impl(xyz, m, false, None)
}

/// For tests: [`farthest_point_sample`] through the any-N kernel (distances in global
/// memory) when `global`, with at most `max_steps` steps per dispatch when given.
#[doc(hidden)]
pub fn farthest_point_sample_with(xyz: &Tensor, m: usize, global: bool, max_steps: Option<usize>) -> Result<Tensor> {
    fps_impl(xyz, m, global, max_steps)
}

/// Invocations per workgroup for clouds of `n` points (`LOGAN_FPS_WG` overrides it, for
/// tuning: a multiple of 16 up to 256). GPUs: 256. CPU adapters (lavapipe runs a
/// workgroup on one thread, 8 lanes at a time, and every barrier switches between those
/// groups of lanes): the fewest that still hold the cloud in registers, measured there
/// 2.4x (N = 2,048) to 20x (N = 128) faster than 256.
fn workgroup_size(n: usize) -> Result<u32> {
    if let Some(v) = std::env::var("LOGAN_FPS_WG").ok().and_then(|v| v.parse().ok()) {
        return Ok(v);
    }
    if gpu()?.info.device_type != wgpu::DeviceType::Cpu {
        return Ok(GPU_WG);
    }
    let mut wg = 16u32;
    while wg < 256 && n > wg as usize * REG_PER_INVOCATION {
        wg *= 2;
    }
    Ok(wg)
}

fn fps_impl(xyz: &Tensor, m: usize, force_global: bool, max_steps: Option<usize>) -> Result<Tensor> {
    let (b, n) = cloud_dims("farthest_point_sample", xyz)?;
    if m > n {
        return shape_err("farthest_point_sample", format!("{m} samples from clouds of {n} points"));
    }
    let out = Tensor::empty(&[b, m], DType::U32, "fps")?;
    if m == 0 || b == 0 {
        return Ok(out);
    }
    let wg = workgroup_size(n)?;
    let consts = [("WG", wg as f64)];
    let regs = n <= wg as usize * REG_PER_INVOCATION && !force_global;
    let kernel = if regs { &FPS } else { &FPS_GLOBAL };
    // Loop trips per invocation: the owned points once per step (and twice more to load
    // and store them), the two argmax loops and the step loop itself.
    let owned = if regs { REG_PER_INVOCATION } else { n.div_ceil(wg as usize) } as u64;
    let per_step = owned + 15 + wg as u64 / 16 + 2;
    check_loop_trips("farthest_point_sample", 2 * owned + per_step + 64)?;
    let steps = match loop_trip_limit()? {
        Some(limit) => ((limit - 2 * owned - 64) / per_step).max(1) as usize,
        None => m,
    }
    .min(max_steps.unwrap_or(m).max(1));
    let scratch = Tensor::empty(&[b, n], DType::F32, "fps_scratch")?;
    let mut s0 = 0;
    while s0 < m {
        let s1 = (s0 + steps).min(m);
        gpu()?.dispatch(
            kernel,
            &consts,
            &[b as u32, n as u32, m as u32, 0, s0 as u32, s1 as u32],
            &[(1, xyz.buffer()), (2, out.buffer()), (3, scratch.buffer())],
            [b as u32, 1, 1],
        )?;
        s0 = s1;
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
