//! GPU auction (kernel `shaders/emd_auction.wgsl`, reference [`super::cpu`]).
//!
//! One workgroup per cloud pair runs the steps of the epsilon-scaled Jacobi auction
//! inside the kernel: in relative mode a nearest-neighbour sweep (the eps scale), the warm
//! prices, then phases of rounds, with barriers between the bid, resolve and assign passes
//! of a round; only the unassigned points bid (a list per cloud). State (prices, owners,
//! bids, lists, progress) lives in storage buffers, 52 bytes per point and cloud plus
//! `4 * (16 + 3 * phases)` bytes per cloud: O(B * n), no n x n matrix. With the split
//! layout ([`Launch::split`]) the bids of the big rounds are placed by a second entry point,
//! several workgroups per cloud, dispatched before each auction dispatch. Where a
//! workgroup is one subgroup of 8 lanes (llvmpipe), the rounds of at most 8 bidders are
//! run by a third entry point, `auction_tail`, dispatched after each auction dispatch: its
//! lanes hold the bidders in registers from round to round, where the general round
//! (whose every branch llvmpipe runs under masks) cost about as much for 1 bidder as for
//! many. There, for clouds of up to 2,048 points, the scans of all three read a private
//! copy of the targets (`PRIV`), not the storage buffer, whose every load llvmpipe runs as
//! a loop over the lanes. The same rounds and results, bit for bit.
//!
//! A dispatch stops between two steps (bid batches, resolve + assign, phase starts) once
//! its loop-iteration budget would be passed, and the next dispatch carries on. The budget
//! exists because lavapipe (Mesa's llvmpipe) silently ends all loops of a shader after
//! 65,535 loop iterations in total (per 8-lane chunk; gallivm's loop limiter): without it
//! a phase would stop early and look finished. On GPUs the budget bounds the duration of
//! one dispatch instead (a display watchdog, ~2 s on Windows, would otherwise kill long
//! dispatches at large `max_rounds * n`). The host records a batch of dispatches, reads
//! the per-cloud progress, and records more until every cloud is done: a few syncs per
//! call. On llvmpipe the parameters are bound as storage, like every kernel's there
//! ([`crate::device::Gpu`]'s `params_in_storage`): lavapipe recompiled this kernel at
//! every dispatch while they came from a uniform (~0.5 s each, measured).
//!
//! Clouds whose final phase hit `max_rounds` with points still unassigned are completed
//! on the host exactly as [`super::cpu::auction_cpu`] does ([`super::cpu::repair`]: one
//! shortest augmenting path per leftover, the auction's prices as duals,
//! [`super::exact::complete_assignment`]: in f32 from 1,024 points on), so the result is
//! always a bijection.

use super::cpu::{eps_schedule, warm_schedule, AuctionParams};
use super::EmdStats;
use crate::device::{gpu, grid, Kernel};
use crate::error::{arg_err, shape_err, EngineError, Result};
use crate::kernel;
use crate::tensor::{DType, Tensor};

const AUCTION: Kernel = kernel!("emd_auction.wgsl" + "part_sqdist.wgsl" + "part_share8_none.wgsl", "auction");
/// The auction with its bid scans sharing loads through subgroups (`SHARE`).
const AUCTION_SUBGROUP: Kernel =
    kernel!("emd_auction.wgsl" + "part_sqdist.wgsl" + "part_share8_subgroup.wgsl", "auction");
/// Bids of the big rounds, several workgroups per cloud (the split layout).
const BIDS: Kernel = kernel!("emd_auction.wgsl" + "part_sqdist.wgsl" + "part_share8_none.wgsl", "auction_bids");
const BIDS_SUBGROUP: Kernel =
    kernel!("emd_auction.wgsl" + "part_sqdist.wgsl" + "part_share8_subgroup.wgsl", "auction_bids");
/// The rounds of at most 8 bidders, bidders in registers (with `SHARE` only).
const TAIL_SUBGROUP: Kernel =
    kernel!("emd_auction.wgsl" + "part_sqdist.wgsl" + "part_share8_subgroup.wgsl", "auction_tail");

/// Loop iterations per dispatch on CPU adapters, as the shader charges them: half of
/// lavapipe's 65,535 limit. The charges are per-loop worst cases, yet llvmpipe's own
/// count (its loop limiter: every loop iteration of the 8-lane chunk, until the last lane
/// leaves) came out higher: a dispatch charged 58,900 ran past the limit (measured), so
/// the budget keeps a factor of two.
pub const CPU_BUDGET: u32 = 32_000;
/// Loop iterations per dispatch (per invocation) on GPUs: some tens of ms at most.
pub const GPU_BUDGET: u32 = 1 << 22;
/// Workgroup size on GPUs.
pub const GPU_WG: u32 = 256;
/// Workgroups of the bid dispatch the split layout aims at on GPUs (B clouds times
/// `split` workgroups each): enough to fill a large GPU.
pub const GPU_SPLIT_TARGET: u32 = 1024;
/// Targets per lane that the scans can hold in their private copy (the shader's
/// LANE_TARGETS, `PRIV`): clouds of up to 8 times this many points.
const LANE_TARGETS: usize = 256;

/// Whether a cloud of `n` points fits the scans' private copy of the targets (`PRIV`).
fn fits_private(n: usize) -> bool {
    n <= 8 * LANE_TARGETS
}
/// Fixed status words per cloud (the shader's `ST_*`), then eps, rounds and bids per phase.
const ST_FIXED: usize = 16;
const ST_STEP: usize = 9;
const ST_TOTAL: usize = 4;
const ST_LEFT: usize = 6;
const STEP_DONE: u32 = 4;
const FLAG_RELATIVE: u32 = 1;
const FLAG_WARM: u32 = 2;

/// Workgroup size on CPU adapters: one 8-lane chunk, so a workgroup is one llvmpipe
/// coroutine (barriers cost nothing) and no lane scans for a bidder of another chunk.
pub const CPU_WG: u32 = 8;

/// Worst-case loop iterations of the most a dispatch may have to do before it can stop
/// (the shader's batch_worst, settle_cost(n), the sweeps and the steps before the
/// phases), so a budget of at least this always makes progress.
pub fn largest_step(n: u32, wg: u32) -> u64 {
    let n = n as u64;
    let wg = wg as u64;
    let sweep = 4 + 2 * n.div_ceil(wg);
    let batch = (n / 4 + 12) + (n / 4 + 8) + 16;
    // The private copy (`PRIV`): its loads at the start and after two steps, and the
    // assign pass's price broadcasts (the shader's settle_cost).
    let reloads = if fits_private(n as usize) { 3 * (n / 8 + 4) + 9 * n.div_ceil(wg) + 4 } else { 0 };
    let coop = 2 * (n / 16 + 16 + wg) + 16;
    let blocks = n.div_ceil(64);
    let scale = 8 + blocks.div_ceil(wg) * 64 + blocks + 64;
    let before = (2 * sweep + 8 + wg + 64).max(scale).max(sweep + 8 + wg);
    let settle = 8 + 2 * n.div_ceil(wg);
    batch.max(coop).max(before) + settle + 2 * sweep + 16 + reloads
}

/// Worst-case loop iterations of one `auction_bids` slice of `chunk` list entries: one
/// batch per 4 * wg entries (the last one takes whatever is left), each at most the worst
/// batch (the shader's batch_worst).
fn slice_cost(n: u32, wg: u32, chunk: u32) -> u64 {
    let batch = (n as u64 / 4 + 12) + (n as u64 / 4 + 8) + 16;
    let coop = 2 * (n as u64 / 16 + 16 + wg as u64) + 16;
    // + the private copy's load (`PRIV`).
    let reload = if fits_private(n as usize) { n as u64 / 8 + 4 } else { 0 };
    chunk.div_ceil(4 * wg) as u64 * batch.max(coop) + 16 + reload
}

/// How the auction is launched; the defaults suit the adapter. For tests and tuning.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Launch {
    /// Invocations per workgroup: [`CPU_WG`] on CPU adapters, [`GPU_WG`] otherwise.
    pub workgroup: Option<u32>,
    /// Loop iterations per dispatch: [`CPU_BUDGET`] on CPU adapters, [`GPU_BUDGET`]
    /// otherwise. Must be at least [`largest_step`]; more than 65,535 on lavapipe gives
    /// wrong results (its loop limit).
    pub budget: Option<u32>,
    /// The split layout: this many workgroups per cloud place the bids of every round
    /// with at least `split_min` bidders (0: off, one workgroup per cloud does all). Each
    /// such round costs two dispatches. By default off on CPU adapters (lavapipe, B = 1,
    /// n = 2048: 194 ms against 173 ms with one workgroup, measured; its cores are busy
    /// with one cloud each from B = 2 on) and, on GPUs, from n = 2048 and B < 128, enough workgroups to give the
    /// bid dispatch about [`GPU_SPLIT_TARGET`]. Raised where one workgroup's slice would
    /// pass the loop budget.
    pub split: Option<u32>,
    /// Smallest list that the split layout bids for (default: `split` times the
    /// workgroup size, one bidder per lane at least).
    pub split_min: Option<u32>,
}

/// The resolved launch: workgroup size, budget, split, split_min.
struct Shape {
    wg: u32,
    budget: u32,
    split: u32,
    split_min: u32,
}

/// Workgroup size, per-dispatch budget and split layout for `batch` clouds of `n` points.
fn launch_shape(batch: usize, n: usize, launch: &Launch) -> Result<Shape> {
    let g = gpu()?;
    let max_wg = g.limits.max_compute_invocations_per_workgroup.min(g.limits.max_compute_workgroup_size_x);
    let cpu = g.info.device_type == wgpu::DeviceType::Cpu;
    let (wg, budget) = if cpu { (CPU_WG, CPU_BUDGET) } else { (GPU_WG, GPU_BUDGET) };
    let mut wg = launch.workgroup.unwrap_or(wg).clamp(1, max_wg);
    let budget = match launch.budget {
        Some(b) => {
            if (b as u64) < largest_step(n as u32, wg) {
                return arg_err(
                    "emd",
                    format!("loop budget {b} is below the {} one step needs at n = {n}", largest_step(n as u32, wg)),
                );
            }
            b
        }
        None => {
            // A step should take at most half the budget, so a dispatch does a fair amount of work.
            while largest_step(n as u32, wg) > (budget / 2) as u64 {
                if wg >= max_wg || launch.workgroup.is_some() {
                    return shape_err(
                        "emd",
                        format!("clouds of {n} points are too large for this adapter's loop limit"),
                    );
                }
                wg = (wg * 2).min(max_wg);
            }
            budget
        }
    };
    // Unmeasured on GPUs (none here): on when B workgroups clearly leave a large GPU idle.
    let default_split =
        if cpu || n < 2048 || batch >= 128 { 0 } else { GPU_SPLIT_TARGET.div_ceil(batch.max(1) as u32) };
    let mut split = launch.split.unwrap_or(default_split).min(n.max(1) as u32);
    if split > 0 {
        while slice_cost(n as u32, wg, (n as u32).div_ceil(split)) > budget as u64 {
            if split >= n as u32 {
                return shape_err("emd", format!("clouds of {n} points are too large for this loop budget"));
            }
            split += 1;
        }
    }
    let grid_max = g.limits.max_compute_workgroups_per_dimension;
    if split > grid_max {
        return shape_err("emd", format!("{split} workgroups per cloud exceed the adapter's grid limit"));
    }
    let split_min = launch.split_min.unwrap_or(split * wg).max(1);
    Ok(Shape { wg, budget, split, split_min })
}

/// Result of [`auction_gpu`].
pub struct GpuAuction {
    /// u32 `[B, n]`: `a[c, i]` is matched to `b[c, assign[c, i]]`, a bijection per cloud.
    pub assign: Tensor,
    /// f32 `[B, n]`: the final prices of the targets (a warm start for similar clouds).
    pub prices: Tensor,
    /// Rounds, host repairs, dispatches and per-phase counts, as [`super::emd_with_stats`]
    /// reports them.
    pub stats: EmdStats,
}

/// Checks the parameters [`eps_schedule`] would assert on, as an error.
pub fn check_params(params: &AuctionParams) -> Result<()> {
    let ok = params.eps_final > 0.0
        && params.eps_final.is_finite()
        && params.eps_start.is_finite()
        && params.eps_warm.is_finite()
        && params.eps_factor > 0.0
        && params.eps_factor < 1.0;
    if !ok {
        return arg_err(
            "emd",
            format!(
                "bad auction parameters {params:?}: need finite eps_start and eps_warm, eps_final > 0 and 0 < eps_factor < 1"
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
    auction_gpu_from(a, b, params, None, &Launch::default())
}

/// [`auction_gpu`] with an explicit launch.
pub fn auction_gpu_with(a: &Tensor, b: &Tensor, params: &AuctionParams, launch: &Launch) -> Result<GpuAuction> {
    auction_gpu_from(a, b, params, None, launch)
}

/// The auction cold (`warm = None`) or started from the prices `warm` (f32 `[B, n]`,
/// finite; see [`super::cpu::auction_cpu_from`]), with an explicit launch.
pub fn auction_gpu_from(
    a: &Tensor,
    b: &Tensor,
    params: &AuctionParams,
    warm: Option<&Tensor>,
    launch: &Launch,
) -> Result<GpuAuction> {
    let (batch, n) = pair_dims(a, b)?;
    check_params(params)?;
    if let Some(w) = warm {
        if w.shape() != [batch, n] || w.dtype() != DType::F32 {
            return shape_err(
                "emd",
                format!(
                    "warm prices must be f32 [{batch}, {n}] for clouds {:?}; got {:?} {:?}",
                    a.shape(),
                    w.dtype(),
                    w.shape()
                ),
            );
        }
    }
    if batch == 0 || n == 0 {
        return Ok(GpuAuction {
            assign: Tensor::empty(&[batch, n], DType::U32, "emd_assign")?,
            prices: Tensor::zeros(&[batch, n])?,
            stats: EmdStats {
                rounds: vec![0; batch],
                repaired: vec![0; batch],
                dispatches: 0,
                phase_eps: vec![Vec::new(); batch],
                phase_rounds: vec![Vec::new(); batch],
                phase_bids: vec![Vec::new(); batch],
            },
        });
    }
    if (batch * n) as u64 >= u32::MAX as u64 / 4 {
        return shape_err("emd", format!("{batch} clouds of {n} points is too many for 32-bit indices"));
    }
    let g = gpu()?;
    let m = batch * n;
    let schedule = if warm.is_some() { warm_schedule(params) } else { eps_schedule(params) };
    let phases = schedule.len();
    let st_words = ST_FIXED + 3 * phases;
    let eps = Tensor::from_f32(&schedule, &[phases])?;
    let bp = Tensor::empty(&[m, 4], DType::F32, "emd_bp")?;
    let a2b = Tensor::empty(&[batch, n], DType::U32, "emd_assign")?;
    let b2a = Tensor::empty(&[m], DType::U32, "emd_b2a")?;
    let bid = Tensor::empty(&[m, 2], DType::U32, "emd_bid")?;
    let maxbid = Tensor::empty(&[m], DType::U32, "emd_maxbid")?;
    let winner = Tensor::empty(&[m], DType::U32, "emd_winner")?;
    let lists = Tensor::empty(&[batch, 2, n], DType::U32, "emd_lists")?;
    let status = Tensor::empty(&[batch, st_words], DType::U32, "emd_status")?;
    let prices = Tensor::empty(&[batch, n], DType::F32, "emd_prices")?;
    if let Some(w) = warm {
        g.copy_at(w.buffer(), 0, prices.buffer(), 0, (m * 4) as u64);
    }
    g.clear(status.buffer());
    let shape = launch_shape(batch, n, launch)?;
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
        (12, prices.buffer()),
    ];
    // Subgroups where the device has them (the module needs the feature); the scans share
    // loads where a workgroup is one 8-wide subgroup (llvmpipe: about 1.7x faster).
    let subgroups = g.features.contains(wgpu::Features::SUBGROUP);
    let (kernel, bids) = if subgroups { (&AUCTION_SUBGROUP, &BIDS_SUBGROUP) } else { (&AUCTION, &BIDS) };
    let share = subgroups && shape.wg == 8 && g.info.subgroup_min_size == 8 && g.info.subgroup_max_size == 8;
    let flags = if params.relative { FLAG_RELATIVE } else { 0 } | if warm.is_some() { FLAG_WARM } else { 0 };
    let p = [
        n as u32,
        batch as u32,
        params.max_rounds,
        phases as u32,
        shape.budget,
        0,
        flags,
        shape.split,
        shape.split_min,
        st_words as u32,
        (1.0 / n as f32).to_bits(),
    ];
    // auction_bids binds only what it uses (wgpu's layout from the shader leaves the rest out).
    let bid_buffers: Vec<(u32, &wgpu::Buffer)> =
        buffers.iter().filter(|(k, _)| [1, 3, 6, 7, 9, 10].contains(k)).copied().collect();
    let tail_buffers: Vec<(u32, &wgpu::Buffer)> =
        buffers.iter().filter(|(k, _)| [1, 3, 4, 5, 9, 10].contains(k)).copied().collect();
    // The scans read a private copy of the targets where it fits (the shader's
    // LANE_TARGETS vec4 a lane) and the loads are shared (llvmpipe).
    let private = share && fits_private(n);
    let constants = [("WG", shape.wg as f64), ("SHARE", share as u32 as f64), ("PRIV", private as u32 as f64)];
    let groups = grid(batch as u64, 1);
    let split_groups = {
        let y = batch.min(65535);
        [shape.split, y as u32, batch.div_ceil(y) as u32]
    };
    // First batch: one dispatch per phase and step (enough on GPUs, and for small clouds
    // on CPUs), then twice as many each time progress is checked.
    let mut count = phases + 2;
    let mut last: Vec<u32> = Vec::new();
    let mut dispatches = 0u32;
    let st = loop {
        for _ in 0..count {
            if shape.split > 0 {
                g.dispatch(bids, &constants, &p, &bid_buffers, split_groups)?;
                dispatches += 1;
            }
            g.dispatch(kernel, &constants, &p, &buffers, groups)?;
            dispatches += 1;
            // With SHARE the auction leaves its rounds of at most 8 bidders to this one.
            if share {
                g.dispatch(&TAIL_SUBGROUP, &constants, &p, &tail_buffers, groups)?;
                dispatches += 1;
            }
        }
        let st = status.to_vec_u32()?;
        if st.chunks_exact(st_words).all(|s| s[ST_STEP] == STEP_DONE) {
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
    let clouds: Vec<&[u32]> = st.chunks_exact(st_words).collect();
    let left: Vec<u32> = clouds.iter().map(|s| s[ST_LEFT]).collect();
    let rounds: Vec<u32> = clouds.iter().map(|s| s[ST_TOTAL]).collect();
    let per = |k: usize| -> Vec<Vec<u32>> {
        clouds.iter().map(|s| s[ST_FIXED + k * phases..ST_FIXED + (k + 1) * phases].to_vec()).collect()
    };
    let phase_eps: Vec<Vec<f32>> = per(0).iter().map(|v| v.iter().map(|&x| f32::from_bits(x)).collect()).collect();
    let (phase_rounds, phase_bids) = (per(1), per(2));
    let stats = EmdStats { rounds, repaired: left.clone(), dispatches, phase_eps, phase_rounds, phase_bids };
    let done = |assign: Tensor| GpuAuction { assign, prices: prices.clone(), stats: stats.clone() };
    if left.iter().all(|&l| l == 0) {
        return Ok(done(a2b));
    }
    // Host completion of the clouds whose final phase ran out of rounds, on all cores.
    let mut assign = a2b.to_vec_u32()?;
    let pv = prices.to_vec_f32()?;
    let (av, bv) = (a.to_vec_f32()?, b.to_vec_f32()?);
    let pts = |v: &[f32], c: usize| -> Vec<[f32; 3]> {
        v[c * n * 3..(c + 1) * n * 3].chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect()
    };
    for c in (0..batch).filter(|&c| left[c] > 0) {
        if av[c * n * 3..(c + 1) * n * 3].iter().chain(&bv[c * n * 3..(c + 1) * n * 3]).any(|x| !x.is_finite()) {
            return Err(EngineError::Argument {
                op: "emd".into(),
                msg: format!("cloud {c} has non-finite coordinates"),
            });
        }
    }
    let mut todo: Vec<(usize, &mut [u32])> = assign.chunks_mut(n).enumerate().filter(|(c, _)| left[*c] > 0).collect();
    let threads = std::thread::available_parallelism().map_or(1, |t| t.get()).min(todo.len()).max(1);
    let per_thread = todo.len().div_ceil(threads);
    std::thread::scope(|scope| {
        for part in todo.chunks_mut(per_thread) {
            let (av, bv, pv, pts) = (&av, &bv, &pv, &pts);
            scope.spawn(move || {
                for (c, asg) in part.iter_mut() {
                    super::exact::complete_assignment(&pts(av, *c), &pts(bv, *c), asg, &pv[*c * n..(*c + 1) * n]);
                }
            });
        }
    });
    Ok(done(Tensor::from_u32(&assign, &[batch, n])?))
}
