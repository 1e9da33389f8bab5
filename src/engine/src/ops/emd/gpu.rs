//! GPU auction (kernel `shaders/emd_auction.wgsl`, reference [`super::cpu`]).
//!
//! One workgroup per cloud pair runs the phases and rounds of the epsilon-scaled Jacobi
//! auction inside the kernel, with barriers between the bid, resolve and assign passes of
//! a round; only the unassigned points bid (a list per cloud). State (prices, owners,
//! bids, lists, progress) lives in storage buffers, 48 bytes per point and cloud plus 64
//! bytes per cloud: O(B * n), no n x n matrix (1.5 MiB at B = 32, n = 2048 besides the
//! inputs and the cost's own tensors).
//!
//! A dispatch stops between two steps (bid batches, resolve + assign, phase starts) once
//! its loop-iteration budget would be passed, and the next dispatch carries on. The budget exists because lavapipe (Mesa's
//! llvmpipe) silently ends all loops of a shader after 65,535 loop iterations in total
//! (per 8-lane chunk; gallivm's loop limiter): without it a phase would stop early and
//! look finished. On GPUs the budget bounds the duration of one dispatch instead (a
//! display watchdog, ~2 s on Windows, would otherwise kill long dispatches at large
//! `max_rounds * n`). The host records a batch of dispatches, reads the per-cloud
//! progress (16 words per cloud), and records more until every cloud is done: a few
//! syncs per call.
//!
//! Clouds whose final phase hit `max_rounds` with points still unassigned are completed
//! on the host exactly as [`super::cpu::auction_cpu`] does ([`super::cpu::repair`]: one
//! shortest augmenting path per leftover, the auction's prices as duals), so the result
//! is always a bijection.

use super::cpu::{eps_schedule, AuctionParams};
use crate::device::{gpu, grid, Kernel};
use crate::error::{shape_err, EngineError, Result};
use crate::kernel;
use crate::tensor::{DType, Tensor};

const AUCTION: Kernel = kernel!("emd_auction.wgsl" + "part_sqdist.wgsl" + "part_share8_none.wgsl", "auction");
/// The auction with its bid scans sharing loads through subgroups (`SHARE`).
const AUCTION_SUBGROUP: Kernel =
    kernel!("emd_auction.wgsl" + "part_sqdist.wgsl" + "part_share8_subgroup.wgsl", "auction");

/// Loop iterations per dispatch on CPU adapters: below lavapipe's 65,535 limit.
pub const CPU_BUDGET: u32 = 60_000;
/// Loop iterations per dispatch (per invocation) on GPUs: some tens of ms at most.
pub const GPU_BUDGET: u32 = 1 << 22;
/// Workgroup size on GPUs (one workgroup per cloud: B workgroups in all).
pub const GPU_WG: u32 = 256;
/// Status words per cloud (see the shader's `ST_*`).
const ST_WORDS: usize = 16;
const ST_PHASE: usize = 0;
const ST_TOTAL: usize = 4;
const ST_LEFT: usize = 6;

/// Workgroup size on CPU adapters: one 8-lane chunk, so a workgroup is one llvmpipe
/// coroutine (barriers cost nothing) and no lane scans for a bidder of another chunk.
pub const CPU_WG: u32 = 8;

/// Worst-case loop iterations of the most a dispatch may have to do before it can stop
/// (the shader's `batch4_cost` / `coop_cost`, `settle_cost(n)`, two `sweep_cost`), so a
/// budget of at least this always makes progress.
pub fn largest_step(n: u32, wg: u32) -> u64 {
    let batch = (n as u64 / 4 + 16).max(n as u64 / 16 + 16 + wg as u64);
    let settle = 8 + 2 * n.div_ceil(wg) as u64;
    let sweep = 4 + 2 * n.div_ceil(wg) as u64;
    batch + settle + 2 * sweep + 16
}

/// How the auction is launched; the defaults suit the adapter. For tests and tuning.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Launch {
    /// Invocations per workgroup (one workgroup per cloud): [`CPU_WG`] on CPU adapters,
    /// [`GPU_WG`] otherwise.
    pub workgroup: Option<u32>,
    /// Loop iterations per dispatch: [`CPU_BUDGET`] on CPU adapters, [`GPU_BUDGET`]
    /// otherwise. Must be at least [`largest_step`]; more than 65,535 on lavapipe gives
    /// wrong results (its loop limit).
    pub budget: Option<u32>,
}

/// Workgroup size and per-dispatch budget for clouds of `n` points.
fn launch_shape(n: usize, launch: &Launch) -> Result<(u32, u32)> {
    let g = gpu()?;
    let max_wg = g.limits.max_compute_invocations_per_workgroup.min(g.limits.max_compute_workgroup_size_x);
    let cpu = g.info.device_type == wgpu::DeviceType::Cpu;
    let (wg, budget) = if cpu { (CPU_WG, CPU_BUDGET) } else { (GPU_WG, GPU_BUDGET) };
    let mut wg = launch.workgroup.unwrap_or(wg).clamp(1, max_wg);
    if let Some(b) = launch.budget {
        if (b as u64) < largest_step(n as u32, wg) {
            return shape_err(
                "emd",
                format!("loop budget {b} is below the {} one step needs at n = {n}", largest_step(n as u32, wg)),
            );
        }
        return Ok((wg, b));
    }
    // A step should take at most half the budget, so a dispatch does a fair amount of work.
    while largest_step(n as u32, wg) > (budget / 2) as u64 {
        if wg >= max_wg || launch.workgroup.is_some() {
            return shape_err("emd", format!("clouds of {n} points are too large for this adapter's loop limit"));
        }
        wg = (wg * 2).min(max_wg);
    }
    Ok((wg, budget))
}

/// Result of [`auction_gpu`].
pub struct GpuAuction {
    /// u32 `[B, n]`: `a[c, i]` is matched to `b[c, assign[c, i]]`, a bijection per cloud.
    pub assign: Tensor,
    /// Rounds run per cloud, over all phases.
    pub rounds: Vec<u32>,
    /// Points per cloud left unassigned by the final phase and completed on the host
    /// (0 for every cloud whose final phase converged).
    pub repaired: Vec<u32>,
    /// Auction dispatches recorded (all clouds together).
    pub dispatches: u32,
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
            format!("bad auction parameters {params:?}: need finite eps_start, eps_final > 0 and 0 < eps_factor < 1"),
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
    auction_gpu_with(a, b, params, &Launch::default())
}

/// [`auction_gpu`] with an explicit workgroup size and loop budget.
pub fn auction_gpu_with(a: &Tensor, b: &Tensor, params: &AuctionParams, launch: &Launch) -> Result<GpuAuction> {
    let (batch, n) = pair_dims(a, b)?;
    check_params(params)?;
    if batch == 0 || n == 0 {
        return Ok(GpuAuction {
            assign: Tensor::empty(&[batch, n], DType::U32, "emd_assign")?,
            rounds: vec![0; batch],
            repaired: vec![0; batch],
            dispatches: 0,
        });
    }
    if (batch * n) as u64 >= u32::MAX as u64 / 4 {
        return shape_err("emd", format!("{batch} clouds of {n} points is too many for 32-bit indices"));
    }
    let g = gpu()?;
    let m = batch * n;
    let schedule = eps_schedule(params);
    let eps = Tensor::from_f32(&schedule, &[schedule.len()])?;
    let bp = Tensor::empty(&[m, 4], DType::F32, "emd_bp")?;
    let a2b = Tensor::empty(&[batch, n], DType::U32, "emd_assign")?;
    let b2a = Tensor::empty(&[m], DType::U32, "emd_b2a")?;
    let bid = Tensor::empty(&[m, 2], DType::U32, "emd_bid")?;
    let maxbid = Tensor::empty(&[m], DType::U32, "emd_maxbid")?;
    let winner = Tensor::empty(&[m], DType::U32, "emd_winner")?;
    let lists = Tensor::empty(&[batch, 2, n], DType::U32, "emd_lists")?;
    let status = Tensor::empty(&[batch, ST_WORDS], DType::U32, "emd_status")?;
    g.clear(status.buffer());
    let (wg, budget) = launch_shape(n, launch)?;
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
        (9, lists.buffer()),
        (10, status.buffer()),
        (11, eps.buffer()),
    ];
    // Subgroups where the device has them (the module needs the feature); the scans share
    // loads where a workgroup is one 8-wide subgroup (llvmpipe: about 1.7x faster).
    let subgroups = g.features.contains(wgpu::Features::SUBGROUP);
    let kernel = if subgroups { &AUCTION_SUBGROUP } else { &AUCTION };
    let share = subgroups && wg == 8 && g.info.subgroup_min_size == 8 && g.info.subgroup_max_size == 8;
    let p = [n as u32, batch as u32, params.max_rounds, schedule.len() as u32, budget, 0];
    let phases = schedule.len() as u32;
    // First batch: one dispatch per phase (enough on GPUs, and for small clouds on CPUs),
    // then twice as many each time progress is checked.
    let mut count = phases as usize;
    let mut last: Vec<u32> = Vec::new();
    let mut dispatches = 0u32;
    let st = loop {
        dispatches += count as u32;
        for _ in 0..count {
            g.dispatch(kernel, &[("WG", wg as f64), ("SHARE", share as u32 as f64)], &p, &buffers, groups)?;
        }
        let st = status.to_vec_u32()?;
        if st.chunks_exact(ST_WORDS).all(|s| s[ST_PHASE] >= phases) {
            break st;
        }
        if st == last {
            return Err(EngineError::Device {
                op: "emd".into(),
                msg: "the auction kernel made no progress (loop budget too small for one round)".into(),
            });
        }
        last = st;
        count = (count * 2).min(512);
    };
    let left: Vec<u32> = st.chunks_exact(ST_WORDS).map(|s| s[ST_LEFT]).collect();
    let rounds: Vec<u32> = st.chunks_exact(ST_WORDS).map(|s| s[ST_TOTAL]).collect();
    if left.iter().all(|&l| l == 0) {
        return Ok(GpuAuction { assign: a2b, rounds, repaired: left, dispatches });
    }
    // Host completion of the clouds whose final phase ran out of rounds, on all cores.
    let mut assign = a2b.to_vec_u32()?;
    let bpv = bp.to_vec_f32()?;
    let (av, bv) = (a.to_vec_f32()?, b.to_vec_f32()?);
    let pts = |v: &[f32], c: usize| -> Vec<[f32; 3]> {
        v[c * n * 3..(c + 1) * n * 3].chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect()
    };
    for c in (0..batch).filter(|&c| left[c] > 0) {
        if av[c * n * 3..(c + 1) * n * 3].iter().chain(&bv[c * n * 3..(c + 1) * n * 3]).any(|x| !x.is_finite()) {
            return Err(EngineError::Shape { op: "emd".into(), msg: format!("cloud {c} has non-finite coordinates") });
        }
    }
    let mut todo: Vec<(usize, &mut [u32])> = assign.chunks_mut(n).enumerate().filter(|(c, _)| left[*c] > 0).collect();
    let threads = std::thread::available_parallelism().map_or(1, |t| t.get()).min(todo.len()).max(1);
    let per = todo.len().div_ceil(threads);
    std::thread::scope(|scope| {
        for part in todo.chunks_mut(per) {
            let (av, bv, bpv, pts) = (&av, &bv, &bpv, &pts);
            scope.spawn(move || {
                for (c, asg) in part.iter_mut() {
                    let price: Vec<f32> = (0..n).map(|j| bpv[(*c * n + j) * 4 + 3]).collect();
                    super::exact::complete_assignment(&pts(av, *c), &pts(bv, *c), asg, &price);
                }
            });
        }
    });
    Ok(GpuAuction { assign: Tensor::from_u32(&assign, &[batch, n])?, rounds, repaired: left, dispatches })
}
