//! GPU auction (kernel `shaders/emd_auction.wgsl`, reference [`super::cpu`]).
//!
//! One workgroup per cloud pair; one dispatch per epsilon phase, each running all the
//! rounds of its phase inside the kernel (barriers between the bid, resolve and assign
//! passes, the unassigned count in a storage atomic read back into workgroup memory).
//! The dispatches of all phases go into one command buffer with no readback between
//! them; state (prices, owners, bids) lives in storage buffers, 28 bytes per point and
//! cloud, plus 8 bytes of status per cloud: O(B * n), no n x n matrix.
//!
//! After the last phase the host reads the per-cloud status (2 words per cloud). Clouds
//! whose final phase hit `max_rounds` with points still unassigned are completed on the
//! host exactly as [`super::cpu::auction_cpu`] does ([`super::cpu::repair`]: one shortest
//! augmenting path per leftover, the auction's prices as duals), so the result is always
//! a bijection. That status read is a sync point: `emd` waits for the device once per
//! call.
//!
//! Work per dispatch: at most `max_rounds` rounds of O(n^2 / WG) per invocation. On
//! lavapipe there is no watchdog; on desktop GPUs with a display watchdog (~2 s on
//! Windows TDR) keep `max_rounds * n` moderate: the default (1000 rounds) at n = 4096 is
//! far below that limit on any discrete GPU, since after the first rounds only a few
//! percent of the points bid.

use super::cpu::{eps_schedule, AuctionParams};
use crate::device::{gpu, grid, Kernel};
use crate::error::{shape_err, EngineError, Result};
use crate::kernel;
use crate::tensor::{DType, Tensor};

const AUCTION: Kernel = kernel!("emd_auction.wgsl", "auction_phase");

/// Invocations per workgroup (one workgroup per cloud). lavapipe runs a workgroup as one
/// CPU thread, 8 lanes at a time, so a small group keeps barriers cheap there; GPUs want
/// more threads per cloud.
fn workgroup_size() -> Result<u32> {
    let g = gpu()?;
    let mut want = if g.info.device_type == wgpu::DeviceType::Cpu { CPU_WG } else { GPU_WG };
    if let Some(w) = std::env::var("LOGAN_EMD_WG").ok().and_then(|v| v.parse().ok()) {
        want = w;
    }
    Ok(want.min(g.limits.max_compute_invocations_per_workgroup).min(g.limits.max_compute_workgroup_size_x).max(1))
}

/// Workgroup size on CPU adapters (lavapipe), measured.
pub const CPU_WG: u32 = 64;
/// Workgroup size on GPUs.
pub const GPU_WG: u32 = 256;

/// Result of [`auction_gpu`].
pub struct GpuAuction {
    /// u32 `[B, n]`: `a[c, i]` is matched to `b[c, assign[c, i]]`, a bijection per cloud.
    pub assign: Tensor,
    /// Rounds run per cloud, over all phases.
    pub rounds: Vec<u32>,
    /// Points per cloud left unassigned by the final phase and completed on the host
    /// (0 for every cloud whose final phase converged).
    pub repaired: Vec<u32>,
}

/// Checks the parameters [`eps_schedule`] would assert on, as an error.
pub fn check_params(params: &AuctionParams) -> Result<()> {
    let ok = params.eps_final > 0.0
        && params.eps_final.is_finite()
        && params.eps_start.is_finite()
        && params.eps_factor > 0.0
        && params.eps_factor < 1.0;
    if !ok {
        return shape_err(
            "emd",
            format!(
                "bad auction parameters {params:?}: need finite eps_start, eps_final > 0 and 0 < eps_factor < 1"
            ),
        );
    }
    Ok(())
}

/// `(B, n)` of two clouds `[B, n, 3]` of the same shape, or an error naming both shapes.
pub fn pair_dims(a: &Tensor, b: &Tensor) -> Result<(usize, usize)> {
    let ok = |t: &Tensor| t.dims() == 3 && t.dim(2) == 3 && t.dtype() == DType::F32;
    if !ok(a) || !ok(b) || a.shape() != b.shape() {
        return shape_err(
            "emd",
            format!(
                "expects two f32 clouds of the same shape [B, n, 3]; got a {:?} {:?} and b {:?} {:?}",
                a.dtype(),
                a.shape(),
                b.dtype(),
                b.shape()
            ),
        );
    }
    Ok((a.dim(0), a.dim(1)))
}

/// The epsilon-scaled auction on the device for every cloud pair of `a`, `b`
/// (`[B, n, 3]` each). Always a bijection per cloud; deterministic.
pub fn auction_gpu(a: &Tensor, b: &Tensor, params: &AuctionParams) -> Result<GpuAuction> {
    let (batch, n) = pair_dims(a, b)?;
    check_params(params)?;
    if batch == 0 || n == 0 {
        return Ok(GpuAuction {
            assign: Tensor::empty(&[batch, n], DType::U32, "emd_assign")?,
            rounds: vec![0; batch],
            repaired: vec![0; batch],
        });
    }
    if (batch * n) as u64 >= u32::MAX as u64 / 4 {
        return shape_err("emd", format!("{batch} clouds of {n} points is too many for 32-bit indices"));
    }
    let g = gpu()?;
    let m = batch * n;
    let bp = Tensor::empty(&[m, 4], DType::F32, "emd_bp")?;
    let a2b = Tensor::empty(&[batch, n], DType::U32, "emd_assign")?;
    let b2a = Tensor::empty(&[m], DType::U32, "emd_b2a")?;
    let bid = Tensor::empty(&[m, 2], DType::U32, "emd_bid")?;
    let maxbid = Tensor::empty(&[m], DType::U32, "emd_maxbid")?;
    let winner = Tensor::empty(&[m], DType::U32, "emd_winner")?;
    let status = Tensor::empty(&[batch, 2], DType::U32, "emd_status")?;
    let wg = workgroup_size()?;
    let groups = grid(batch as u64, 1);
    let buffers = [
        (1, a.buffer()),
        (2, b.buffer()),
        (3, bp.buffer()),
        (4, a2b.buffer()),
        (5, b2a.buffer()),
        (6, bid.buffer()),
        (7, maxbid.buffer()),
        (8, winner.buffer()),
        (9, status.buffer()),
    ];
    for (k, eps) in eps_schedule(params).into_iter().enumerate() {
        let p = [n as u32, batch as u32, params.max_rounds, (k == 0) as u32, eps.to_bits(), 0];
        g.dispatch(&AUCTION, &[("WG", wg as f64)], &p, &buffers, groups)?;
    }
    let st = status.to_vec_u32()?;
    let left: Vec<u32> = st.iter().step_by(2).copied().collect();
    let rounds: Vec<u32> = st.iter().skip(1).step_by(2).copied().collect();
    if left.iter().all(|&l| l == 0) {
        return Ok(GpuAuction { assign: a2b, rounds, repaired: left });
    }
    // Host completion of the clouds whose final phase ran out of rounds.
    let mut assign = a2b.to_vec_u32()?;
    let bpv = bp.to_vec_f32()?;
    let av = a.to_vec_f32()?;
    let bv = b.to_vec_f32()?;
    for c in 0..batch {
        if left[c] == 0 {
            continue;
        }
        let pts = |v: &[f32]| -> Vec<[f32; 3]> {
            v[c * n * 3..(c + 1) * n * 3].chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect()
        };
        let (pa, pb) = (pts(&av), pts(&bv));
        if pa.iter().chain(&pb).flatten().any(|x| !x.is_finite()) {
            return Err(EngineError::Shape { op: "emd".into(), msg: format!("cloud {c} has non-finite coordinates") });
        }
        let price: Vec<f32> = (0..n).map(|j| bpv[(c * n + j) * 4 + 3]).collect();
        super::exact::complete_assignment(&pa, &pb, &mut assign[c * n..(c + 1) * n], &price);
    }
    Ok(GpuAuction { assign: Tensor::from_u32(&assign, &[batch, n])?, rounds, repaired: left })
}
