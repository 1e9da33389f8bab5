//! CPU auction reference.
//!
//! The auction algorithm for the min-cost bijection between two equal-size clouds
//! (benefit `-||a_i - b_j||`), written exactly the way the WGSL kernels will run it, so the
//! GPU can be checked against it step by step. Everything is f32 except the reported cost.
//!
//! # Algorithm (Jacobi auction with epsilon scaling)
//!
//! State per cloud, all O(n): `price[n]` (f32, starts at 0, only grows, kept between
//! phases), `a2b[n]` / `b2a[n]` (u32, [`NONE`] = unassigned), `bid_target[n]`,
//! `bid_value[n]` (per bidder), `max_bid_bits[n]`, `winner[n]` (per target).
//!
//! The eps schedule is [`eps_schedule`]: `eps_start`, times `eps_factor` each phase,
//! clamped to and ending at `eps_final` ([`warm_schedule`] from `eps_warm` when the
//! auction starts from given prices, shifted to a minimum of 0). In relative mode (the
//! default) each value is multiplied by the pair's mean nearest-neighbour distance
//! ([`nn_scale`], [`phase_eps`]): a first sweep over the pair on the device. Each phase
//! starts with everyone unassigned ([`start_phase`], prices kept), then repeats rounds
//! until every `a_i` is assigned or `max_rounds` rounds were run in that phase. One round
//! is three passes, one kernel each:
//!
//! 1. [`bid_phase`] (one invocation per unassigned `a_i`, scanning all `b_j`):
//!    `value_j = -dist(a_i, b_j) - price_j`; best `w1` at `j1`, second best `w2`
//!    (`w2 = w1` when n = 1). Ties on the best value are broken by [`tie_key`]`(i, j)`
//!    (lowest key wins), not by lowest j: identical bidders then spread over identical
//!    targets instead of all fighting for the same one (measured: 1/3 fewer bids on
//!    clouds where every point has ~8 copies; key computed only on exact ties). The bid is `price[j1] + (w1 - w2) + eps` (> 0, since
//!    prices are >= 0), stored in `bid_target[i]`, `bid_value[i]`, and
//!    `atomicMax(max_bid_bits[j1], bits(bid))`: non-negative f32 bit patterns order like
//!    u32, so a u32 atomicMax is a float max.
//! 2. [`resolve_phase`] (one invocation per unassigned `a_i`): if
//!    `bits(bid_value[i]) == max_bid_bits[bid_target[i]]`, `atomicMin(winner[j1], i)`:
//!    highest bid wins, ties go to the lowest bidder index (deterministic).
//! 3. [`assign_phase`] (one invocation per target `j`): if `winner[j] != NONE`, evict
//!    `b2a[j]` (its `a2b` becomes NONE), assign the winner, `price[j] = max bid`; then
//!    reset `winner[j] = NONE`, `max_bid_bits[j] = 0` for the next round. No two targets
//!    touch the same `a2b` entry, so there is no race.
//!
//! # Guarantees
//!
//! The result is always a bijection. When `converged` (the final phase, at `eps_final`,
//! assigned everyone within `max_rounds` rounds), eps-complementary slackness holds for
//! every pair, so the total cost is within `n * eps_final` of the optimum (Bertsekas;
//! up to f32 rounding). Measured gaps are far below that bound.
//!
//! A non-final phase that runs out of rounds simply moves on to the next phase (which
//! unassigns everyone anyway; only speed depends on the earlier phases). If the final
//! phase runs out of rounds, the few leftovers are finished by [`repair`]: one shortest
//! augmenting path each (a Jonker-Volgenant step on the host CPU), with the auction's
//! prices as starting duals. That keeps the bijection and, because the prices are
//! eps-optimal, measured gaps stay as small as converged runs (<= 0.05%), but the
//! `n * eps_final` bound is no longer guaranteed: `converged` is then false.
//!
//! Why a cap plus repair: the Jacobi auction has a long serial tail. At n = 2048 a phase
//! takes 300..9000 rounds; after the first few dozen rounds only 1..3% of the points bid,
//! and the last thousands of rounds have 1..5 bidders, each evicting the next. Capping
//! each phase (100 rounds by default) and completing the leftovers on the host is far
//! cheaper than running the tail: in the bench (uniform clouds, n = 2048, lavapipe) the
//! cap of 100 against 1000 took B = 1 from 188 to 84 ms and B = 32 from 3.6 to 1.5 s, with
//! about 7 leftovers a cloud and a smaller gap (2e-5 against 6e-5: the host's augmenting
//! paths are exact). ([`greedy_fill`], nearest free target, is a GPU-only alternative but
//! costs 0.5..13% gap per leftover chain; not used.)
//!
//! Requirements: finite coordinates, equal sizes, `eps_final` well above the f32 ulp of
//! the prices (prices are of the order of the cloud diameter, so `eps_final >= 1e-6 *
//! diameter`), `0 < eps_factor < 1`.
//!
//! Where the rounds go (uniform clouds, n = 2048, uncapped phases: the bench's 1000-round rows):
//! each phase places 3-6 n bids, most of them in its first few dozen rounds, then runs a
//! tail of hundreds to a thousand rounds with 1-3 bidders, each evicting the next (the
//! search for the last free targets, one step a round); a larger eps does not shorten it
//! (a single phase at eps = mnn still takes ~1,800 rounds). Measured and not adopted:
//! keeping the pairs that still satisfy eps-CS at a phase start (mixed: fewer rounds on
//! clustered clouds, more on uniform ones), capping the earlier phases harder (the final
//! phase then does their work at a small eps), lowering free targets' prices before the
//! host completion (no faster), candidate lists of the k nearest targets checked against
//! the lowest price (the check fails for ~94% of the bids: prices span ~0.6 of a unit
//! cube).
//!
//! The GPU version computes `dist` with its own sqrt (WGSL does not require correct
//! rounding), so it matches this reference in cost and gap, not necessarily bit for bit.
//! Its scans keep values only (compares and selects) and find the tie key's choice in a
//! second pass when a bidder tied: the same result as [`bid_phase`].

// Index loops on purpose: each loop body is one GPU invocation.
#![allow(clippy::needless_range_loop)]

/// Marks an unassigned point / a target with no bid.
pub const NONE: u32 = u32::MAX;

/// Lower bound for values in the bid scan (the GPU uses the same finite sentinel).
pub const NEG_BIG: f32 = -f32::MAX;

/// Parameters of the epsilon-scaled auction.
///
/// With `relative` (the default) the eps values are multiples of each cloud pair's mean
/// nearest-neighbour distance `mnn = (1/n) sum_i min_j ||a_i - b_j||` ([`nn_scale`]),
/// measured by a first sweep over the pair: the schedule follows the clouds' own scale,
/// and since `n * mnn` is a lower bound of the optimum, a converged run is within
/// `eps_final` (relative) of it. Otherwise they are in cloud units.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AuctionParams {
    /// Epsilon of the first phase.
    pub eps_start: f32,
    /// Epsilon of the last phase; the converged cost is within `n * eps_final` of optimum
    /// (`n * eps_final * mnn` in relative mode: at most `eps_final` relative).
    pub eps_final: f32,
    /// Multiplier of eps from one phase to the next, in (0, 1).
    pub eps_factor: f32,
    /// Round limit per phase (see the module doc for what happens when it is hit).
    pub max_rounds: u32,
    /// Eps values relative to the pair's mean nearest-neighbour distance (see above).
    pub relative: bool,
    /// First eps of an auction started from given prices (a warm start): its phases run
    /// from here down to `eps_final` ([`warm_schedule`]).
    pub eps_warm: f32,
}

impl Default for AuctionParams {
    /// Relative eps: `eps_start = 1`, `eps_final = 0.01`, `eps_factor = 0.25`,
    /// `max_rounds = 100`, `eps_warm = 0.04`.
    fn default() -> Self {
        AuctionParams {
            eps_start: 1.0,
            eps_final: 0.01,
            eps_factor: 0.25,
            max_rounds: 100,
            relative: true,
            eps_warm: 0.04,
        }
    }
}

impl AuctionParams {
    /// Fewer rounds: the default with `eps_final = 0.05`: a bound of 5% of the optimum.
    pub fn fast() -> Self {
        AuctionParams { eps_final: 0.05, eps_warm: 0.05, ..Self::default() }
    }

    /// No practical round limit (100,000 per phase): runs every phase to completion, so
    /// `converged` is true and the `n * eps_final` bound holds.
    pub fn exhaustive() -> Self {
        AuctionParams { max_rounds: 100_000, ..Self::default() }
    }

    /// Eps in cloud units (`relative` off), as the original absolute schedule.
    pub fn absolute(eps_start: f32, eps_final: f32, eps_factor: f32, max_rounds: u32) -> Self {
        AuctionParams { eps_start, eps_final, eps_factor, max_rounds, relative: false, eps_warm: eps_final }
    }
}

/// Result of [`auction_cpu`].
#[derive(Clone, Debug, PartialEq)]
pub struct AuctionResult {
    /// `a[i] -> b[assign[i]]`, always a bijection.
    pub assign: Vec<u32>,
    /// Total Euclidean cost of `assign`, in f64 ([`auction_cost`]).
    pub cost: f64,
    /// Rounds run over all phases.
    pub rounds: u32,
    /// True when the final phase assigned everyone within `max_rounds` (no fallback).
    pub converged: bool,
    /// The final prices of the targets (a warm start for a later auction on similar clouds).
    pub prices: Vec<f32>,
    /// Eps of the final phase in cloud units: when converged, `cost` is within
    /// `n * eps_final` of the optimum.
    pub eps_final: f32,
}

/// Per-phase statistics of a run ([`auction_cpu_with_stats`]).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct AuctionStats {
    /// Eps of each phase, in cloud units.
    pub phase_eps: Vec<f32>,
    /// Rounds of each phase.
    pub phase_rounds: Vec<u32>,
    /// Bids placed (= bid-kernel invocations doing an O(n) scan), per phase.
    pub phase_bids: Vec<u64>,
    /// Points left unassigned by the final phase and assigned by [`repair`] (0 when
    /// converged).
    pub fallback_assigned: u32,
}

/// The eps of each phase: `eps_start, eps_start * f, ...` while above `eps_final` (by
/// more than 0.1%, so f32 rounding adds no near-duplicate phase), then exactly
/// `eps_final`. Computed in f32, as the host side of the GPU does.
pub fn eps_schedule(p: &AuctionParams) -> Vec<f32> {
    assert!(p.eps_final > 0.0, "eps_final must be > 0");
    assert!(p.eps_factor > 0.0 && p.eps_factor < 1.0, "eps_factor must be in (0, 1)");
    let mut out = Vec::new();
    let mut eps = p.eps_start;
    while eps > p.eps_final * 1.001 {
        out.push(eps);
        eps *= p.eps_factor;
    }
    out.push(p.eps_final);
    out
}

/// The phases of a warm start ([`auction_cpu_from`] with prices): as [`eps_schedule`]
/// from `eps_warm` (when above `eps_final`) instead of `eps_start`.
pub fn warm_schedule(p: &AuctionParams) -> Vec<f32> {
    eps_schedule(&AuctionParams { eps_start: p.eps_warm, ..*p })
}

/// Points per block of the nearest-distance sum (a fixed order, whatever the workgroup
/// size on the device).
pub const NN_BLOCK: usize = 64;

/// The eps scale of a pair in relative mode and the clouds' extent, as the kernel's sweep
/// computes them: `(mnn, ext)`, with `mnn` the mean over `a_i` of the f32 distance to the
/// nearest `b_j` (summed in f32 in blocks of [`NN_BLOCK`], then the blocks in order, times
/// the f32 `1 / n`) and `ext` the largest `|coordinate|` of both clouds.
pub fn nn_scale(a: &[[f32; 3]], b: &[[f32; 3]]) -> (f32, f32) {
    let n = a.len();
    let nn: Vec<f32> = a.iter().map(|p| b.iter().map(|q| dist_f32(p, q)).fold(f32::INFINITY, f32::min)).collect();
    let mut total = 0.0f32;
    for block in nn.chunks(NN_BLOCK) {
        let mut sum = 0.0f32;
        for &d in block {
            sum += d;
        }
        total += sum;
    }
    let ext = a.iter().chain(b).flatten().fold(0.0f32, |m, x| m.max(x.abs()));
    (total * (1.0 / n as f32), ext)
}

/// The eps of each phase in cloud units: `schedule` as it is, or in relative mode each
/// value times `mnn`, at least `max(ext * 2^-16, 1e-30)` (clouds that coincide have
/// `mnn = 0`; the floor keeps the increments above the prices' rounding).
pub fn phase_eps(schedule: &[f32], relative: bool, mnn: f32, ext: f32) -> Vec<f32> {
    if !relative {
        return schedule.to_vec();
    }
    let floor = (ext * 1.525_878_9e-5).max(1e-30);
    schedule.iter().map(|&e| (e * mnn).max(floor)).collect()
}

/// Deterministic per-(bidder, target) key breaking ties between equal best values in the
/// bid scan (lower key wins). Plain u32 wrapping arithmetic, same in WGSL.
#[inline(always)]
pub fn tie_key(i: u32, j: u32) -> u32 {
    let mut x = j ^ i.wrapping_mul(0x9E37_79B9);
    x ^= x >> 16;
    x = x.wrapping_mul(0x7FEB_352D);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846C_A68B);
    x ^= x >> 16;
    x
}

/// f32 distance, written as the kernel writes it.
#[inline(always)]
pub fn dist_f32(p: &[f32; 3], q: &[f32; 3]) -> f32 {
    let dx = p[0] - q[0];
    let dy = p[1] - q[1];
    let dz = p[2] - q[2];
    (dx * dx + dy * dy + dz * dz).sqrt()
}

/// The auction's buffers for one cloud pair (each maps to one GPU storage buffer).
#[derive(Clone, Debug)]
pub struct AuctionState {
    /// Object prices, >= 0, kept across phases.
    pub price: Vec<f32>,
    /// a -> b, or NONE.
    pub a2b: Vec<u32>,
    /// b -> a, or NONE.
    pub b2a: Vec<u32>,
    /// Target of each bidder's last bid.
    pub bid_target: Vec<u32>,
    /// Value of each bidder's last bid.
    pub bid_value: Vec<f32>,
    /// Per target, max of the f32 bits of the bids of this round (0 = none).
    pub max_bid_bits: Vec<u32>,
    /// Per target, the winning bidder of this round, or NONE.
    pub winner: Vec<u32>,
}

impl AuctionState {
    /// Fresh state for n points: prices 0, no assignment, no bids.
    pub fn new(n: usize) -> Self {
        AuctionState {
            price: vec![0.0; n],
            a2b: vec![NONE; n],
            b2a: vec![NONE; n],
            bid_target: vec![NONE; n],
            bid_value: vec![0.0; n],
            max_bid_bits: vec![0; n],
            winner: vec![NONE; n],
        }
    }
}

/// Phase start: everyone unassigned, prices kept.
pub fn start_phase(s: &mut AuctionState) {
    s.a2b.fill(NONE);
    s.b2a.fill(NONE);
}

/// Bid kernel. For each unassigned `a_i`, scan all targets, place the bid and do the
/// atomicMax on `max_bid_bits`. Returns the number of bidders.
pub fn bid_phase(a: &[[f32; 3]], b: &[[f32; 3]], s: &mut AuctionState, eps: f32) -> u32 {
    let n = a.len();
    let mut bidders = 0;
    for i in 0..n {
        if s.a2b[i] != NONE {
            continue;
        }
        bidders += 1;
        let p = &a[i];
        let mut best = NEG_BIG;
        let mut second = NEG_BIG;
        let mut bj = 0u32;
        for (j, q) in b.iter().enumerate() {
            let v = -dist_f32(p, q) - s.price[j];
            if v > best || (v == best && tie_key(i as u32, j as u32) < tie_key(i as u32, bj)) {
                second = best;
                best = v;
                bj = j as u32;
            } else if v > second {
                second = v;
            }
        }
        if second == NEG_BIG {
            second = best; // n == 1: increment is eps
        }
        let bid = s.price[bj as usize] + (best - second) + eps;
        s.bid_target[i] = bj;
        s.bid_value[i] = bid;
        let m = &mut s.max_bid_bits[bj as usize];
        *m = (*m).max(bid.to_bits()); // atomicMax on u32
    }
    bidders
}

/// Resolve kernel. Each unassigned bidder whose bid equals its target's max does
/// atomicMin on the target's winner: ties go to the lowest bidder index.
pub fn resolve_phase(s: &mut AuctionState) {
    for i in 0..s.a2b.len() {
        if s.a2b[i] != NONE {
            continue;
        }
        let j = s.bid_target[i] as usize;
        if s.bid_value[i].to_bits() == s.max_bid_bits[j] {
            let w = &mut s.winner[j];
            *w = (*w).min(i as u32); // atomicMin on u32
        }
    }
}

/// Assign kernel, one invocation per target. Returns how many targets changed owner.
pub fn assign_phase(s: &mut AuctionState) -> u32 {
    let mut changed = 0;
    for j in 0..s.b2a.len() {
        let w = s.winner[j];
        if w != NONE {
            let prev = s.b2a[j];
            if prev != NONE {
                s.a2b[prev as usize] = NONE;
            }
            s.b2a[j] = w;
            s.a2b[w as usize] = j as u32;
            s.price[j] = f32::from_bits(s.max_bid_bits[j]);
            changed += 1;
        }
        s.winner[j] = NONE;
        s.max_bid_bits[j] = 0;
    }
    changed
}

/// Cheap alternative fallback (not used by [`auction_cpu`]): each unassigned `a_i` in
/// increasing i takes the nearest free target (f32 distance, lowest j on ties). Keeps a
/// bijection, but one leftover can cost a long edge (0.5..13% gap measured). Returns the
/// number of points it assigned.
pub fn greedy_fill(a: &[[f32; 3]], b: &[[f32; 3]], s: &mut AuctionState) -> u32 {
    let mut count = 0;
    for i in 0..a.len() {
        if s.a2b[i] != NONE {
            continue;
        }
        let mut bd = f32::INFINITY;
        let mut bj = NONE;
        for (j, q) in b.iter().enumerate() {
            if s.b2a[j] == NONE {
                let d = dist_f32(&a[i], q);
                if d < bd {
                    bd = d;
                    bj = j as u32;
                }
            }
        }
        // Free targets exist: #free targets == #unassigned points.
        s.a2b[i] = bj;
        s.b2a[bj as usize] = i as u32;
        count += 1;
    }
    count
}

/// One round: bid, resolve, assign. Returns (bidders, unassigned after the round).
/// The GPU gets the unassigned count from the assign pass (atomicAdd) or a reduction.
pub fn round(a: &[[f32; 3]], b: &[[f32; 3]], s: &mut AuctionState, eps: f32) -> (u32, u32) {
    let bidders = bid_phase(a, b, s, eps);
    resolve_phase(s);
    assign_phase(s);
    let left = s.a2b.iter().filter(|&&x| x == NONE).count() as u32;
    (bidders, left)
}

/// Fallback after the final phase ran out of rounds (host side, CPU): completes the
/// assignment by one shortest augmenting path per leftover point (Jonker-Volgenant step,
/// [`exact::complete_assignment`](super::exact::complete_assignment)) starting from the
/// auction's prices as duals. Keeps a bijection; since the prices are eps-optimal, the
/// result stays close to the optimum (measured: gaps like a converged run even when
/// phases are cut at a few hundred rounds). Cost O(k * n * rows visited) for k leftovers
/// (each search settles most rows: 7-14 ms a leftover at n = 2048 on 2 CI-class cores);
/// O(n) memory. Updates `a2b` and `b2a` (prices untouched). Returns k.
pub fn repair(a: &[[f32; 3]], b: &[[f32; 3]], s: &mut AuctionState) -> u32 {
    let k = super::exact::complete_assignment(a, b, &mut s.a2b, &s.price) as u32;
    s.b2a.fill(NONE);
    for (i, &j) in s.a2b.iter().enumerate() {
        s.b2a[j as usize] = i as u32;
    }
    k
}

/// Epsilon-scaled Jacobi auction (see the module doc). Always returns a bijection.
pub fn auction_cpu(a: &[[f32; 3]], b: &[[f32; 3]], params: AuctionParams) -> AuctionResult {
    auction_cpu_from(a, b, params, None).0
}

/// [`auction_cpu`] plus per-phase statistics.
pub fn auction_cpu_with_stats(a: &[[f32; 3]], b: &[[f32; 3]], params: AuctionParams) -> (AuctionResult, AuctionStats) {
    auction_cpu_from(a, b, params, None)
}

/// The auction, cold (`warm = None`: prices 0, [`eps_schedule`]) or started from given
/// prices of the targets (shifted so that their minimum is 0; [`warm_schedule`]), with
/// per-phase statistics. The GPU does exactly this (`gpu::auction_gpu_from`).
pub fn auction_cpu_from(
    a: &[[f32; 3]],
    b: &[[f32; 3]],
    params: AuctionParams,
    warm: Option<&[f32]>,
) -> (AuctionResult, AuctionStats) {
    assert_eq!(a.len(), b.len(), "auction_cpu: clouds must have equal size");
    if a.is_empty() {
        let r = AuctionResult {
            assign: Vec::new(),
            cost: 0.0,
            rounds: 0,
            converged: true,
            prices: Vec::new(),
            eps_final: 0.0,
        };
        return (r, AuctionStats::default());
    }
    let (mut s, mut stats) = run_phases(a, b, params, warm);
    let rounds = stats.phase_rounds.iter().sum();
    let eps_final = *stats.phase_eps.last().expect("a phase");
    // The final phase's leftovers, if any, are completed on the host.
    let converged = s.a2b.iter().all(|&j| j != NONE);
    if !converged {
        stats.fallback_assigned = repair(a, b, &mut s);
    }
    let cost = auction_cost(a, b, &s.a2b);
    let r = AuctionResult { assign: s.a2b, cost, rounds, converged, prices: s.price, eps_final };
    (r, stats)
}

/// The phases of [`auction_cpu_from`] without its host completion ([`repair`]): the state
/// when the final phase ends (converged, or out of rounds with leftovers), and the
/// per-phase statistics. For `n >= 1`.
pub fn run_phases(
    a: &[[f32; 3]],
    b: &[[f32; 3]],
    params: AuctionParams,
    warm: Option<&[f32]>,
) -> (AuctionState, AuctionStats) {
    let n = a.len();
    let schedule = if warm.is_some() { warm_schedule(&params) } else { eps_schedule(&params) };
    let mut stats = AuctionStats::default();
    let (mnn, ext) = if params.relative { nn_scale(a, b) } else { (0.0, 0.0) };
    let mut s = AuctionState::new(n);
    if let Some(p) = warm {
        assert_eq!(p.len(), n, "auction_cpu: one warm price per target");
        let low = p.iter().fold(f32::MAX, |m, &x| m.min(x));
        for (d, &x) in s.price.iter_mut().zip(p) {
            *d = x - low;
        }
    }
    for eps in phase_eps(&schedule, params.relative, mnn, ext) {
        start_phase(&mut s);
        let mut unassigned = n as u32;
        let mut phase_rounds = 0u32;
        let mut phase_bids = 0u64;
        while unassigned > 0 && phase_rounds < params.max_rounds {
            let (bidders, left) = round(a, b, &mut s, eps);
            phase_bids += bidders as u64;
            unassigned = left;
            phase_rounds += 1;
        }
        stats.phase_eps.push(eps);
        stats.phase_rounds.push(phase_rounds);
        stats.phase_bids.push(phase_bids);
    }
    (s, stats)
}

/// Total Euclidean cost `sum_i ||a[i] - b[assign[i]]||` in f64.
pub fn auction_cost(a: &[[f32; 3]], b: &[[f32; 3]], assign: &[u32]) -> f64 {
    assert_eq!(a.len(), assign.len());
    a.iter()
        .zip(assign)
        .map(|(p, &j)| {
            let q = &b[j as usize];
            let dx = p[0] as f64 - q[0] as f64;
            let dy = p[1] as f64 - q[1] as f64;
            let dz = p[2] as f64 - q[2] as f64;
            (dx * dx + dy * dy + dz * dz).sqrt()
        })
        .sum()
}

/// True when `assign` (length n) is a permutation of `0..n`.
pub fn is_bijection(assign: &[u32], n: usize) -> bool {
    if assign.len() != n {
        return false;
    }
    let mut seen = vec![false; n];
    for &j in assign {
        let j = j as usize;
        if j >= n || seen[j] {
            return false;
        }
        seen[j] = true;
    }
    true
}
