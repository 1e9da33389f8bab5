// Earth Mover's Distance by the Jacobi auction with epsilon scaling. One workgroup per
// cloud pair (entry point `auction`) runs the phases and rounds inside the kernel, with
// barriers between the passes of a round; the state lives in storage buffers (O(n) per
// cloud), so a dispatch can stop between two steps and the next dispatch carries on
// where it stopped. Optionally (q.split > 0) the bids of a round with many bidders are
// placed by `auction_bids`, q.split workgroups per cloud, dispatched before each
// `auction` dispatch: the big rounds use many workgroups, the long tail of rounds with a
// few bidders stays in one. Where the workgroup is one subgroup of 8 (llvmpipe; SHARE),
// the rounds of at most 8 bidders, most of a phase's rounds, are run by `auction_tail`
// (bidders in registers), dispatched after each `auction` dispatch.
//
// Why dispatches stop: Mesa's llvmpipe (lavapipe) ends every loop of a shader, silently,
// once the shader (per 8-lane chunk of a workgroup) has run 65,535 loop iterations in
// total, all loops together (gallivm's LP_MAX_TGSI_LOOP_ITERATIONS "loop limiter"). So
// each dispatch has a budget of loop iterations (q.budget: below that limit on CPU
// adapters; on GPUs it bounds a dispatch's duration, for display watchdogs), checks the
// worst case of every step before it takes it, counts what the step used, and stops when
// the next step could pass the budget. The host dispatches again until every cloud
// reports done. Hand-unrolled loops keep the iteration counts down. The host sizes
// q.split so that one `auction_bids` slice fits the budget.
//
// The reference is src/engine/src/ops/emd/cpu.rs (nn_scale, phase_eps, bid_phase,
// resolve_phase, assign_phase): the same f32 arithmetic in the same order, the same tie
// rule (lowest tie_key among the targets of best value), the same conflict rule (highest
// bid by u32 atomicMax on the bits of the non-negative f32 bid, then lowest bidder index
// by atomicMin), so the result does not depend on the order in which invocations run.
// Only unassigned points bid; they are kept in a list per cloud whose order is irrelevant
// (each bid depends only on the bidder and the prices).
//
// Per cloud c (element k of cloud c lives at c * n + k):
//   bp[j]       b_j's coordinates in xyz, its price in w (one 16-byte load per target)
//   a2b[i]      target of a_i or NONE;  b2a[j]  owner of b_j or NONE
//   bid[i]      (target, f32 bits of the bid) of a_i's bid this round; before the first
//               phase, scratch of the nearest-neighbour sweep
//   maxbid[j]   max bid bits on b_j this round (0 = none)
//   winner[j]   lowest bidder index with that max (NONE = none)
//   lists       two lists of n u32 per cloud: the unassigned points of this round / next
//   prices[j]   warm-start prices in (FLAG_WARM), the final prices out
//   st[c * q.st_words + ...] the cloud's progress (ST_*), then per phase its eps (bits),
//               rounds and bids: zeroed by the host, written by invocation 0 only,
//               except ST_NEXT (append cursor) and ST_SPLIT
//
// Steps of a cloud: init (coordinates, prices 0, extent), in relative mode the sweep
// (nearest distance of every a_i, its mean: the eps scale), the eps of every phase and
// the warm prices, then the phases, then the prices out.
//
// One round, for the m points of the current list:
// (1) bids: each point scans all b_j: value = -||a_i - b_j|| - price_j, best and second
//     best, bid = price_best + (best - second) + eps, atomicMax. The scan keeps values
//     only (compares and selects; an exact tie on the best is noted) and a second pass
//     finds the tie key's choice only for batches where a bidder tied. In batches, in
//     uniform control flow: 4 points per lane (one load of b_j for four distances) while
//     more than WG are left, 1 per lane while more than WG / 2 are left (with SHARE:
//     while more than one is left, see one_per_lane), else g = WG / 2^ceil(log2(left))
//     lanes per point, each scanning every g-th target, the partial scans merged in
//     workgroup memory (merge: same result as one sequential scan).
//     A dispatch may stop between two batches: the bids so far stay in bid / maxbid.
// (2) resolve: each point whose bid equals the max takes part in atomicMin on winner;
// (3) assign: the winner of each target evicts the owner (who joins the next list),
//     takes the target, sets price = its bid and resets the target's round state; a
//     loser joins the next list.
// A phase starts with everyone unassigned (prices kept) and ends when the list is empty
// or after max_rounds rounds; ST_LEFT keeps the final phase's leftover count, which the
// host completes (cpu::repair).

// Invocations per workgroup: 8 on lavapipe, 256 on GPUs.
override WG: u32 = 8;
// Full scans share their loads of b_j through subgroup broadcasts (WG = subgroup size =
// 8, llvmpipe, where a storage load all lanes make costs as much as 8 different ones):
// lane l loads b_{j + l} and share8 gives every lane all 8. share8 and SHARE_AVAILABLE
// come from a part the host appends: part_share8_subgroup.wgsl on devices with
// subgroups, part_share8_none.wgsl (SHARE_AVAILABLE = false, so never shared) elsewhere.
// Sharing changes which lane loads what, not the order of the scan: same results.
override SHARE: bool = false;
// With SHARE, the scans read the cloud's targets (coordinates and prices) from a private
// array, lane l holding targets l, l + 8, ... (the host sets PRIV where n <= 8 *
// LANE_TARGETS). On llvmpipe a storage load is a loop over the 8 lanes, which made the
// shared scan's one load per 8 targets cost about as much as a third of the scan; a
// private array indexed by the loop counter is a gather from the stack. The copy is
// loaded at each dispatch's start and after the steps that write coordinates or prices,
// and in each round's assign pass (of `auction` and of `auction_tail`) the lane holding a
// won target takes its new price from a broadcast of the winners. Same values, same
// results.
override PRIV: bool = false;
const LANE_TARGETS: u32 = 256u;
var<private> tgt: array<vec4<f32>, LANE_TARGETS>;

// Group g of 8 targets, as lane l loads it for share8: target 8 g + l.
fn group8(base: u32, g: u32, lid: u32) -> vec4<f32> {
    if PRIV {
        return tgt[g];
    }
    return bp[base + 8u * g + lid];
}

// The private copy's whole groups of 8 targets (PRIV).
fn private_groups() -> u32 {
    return min(q.n / 8u, LANE_TARGETS);
}

// Each lane's winner of this step (won, its target t, the bid's bits), broadcast: the
// lane holding a won target in its copy takes the new price (PRIV).
fn give_won_prices(won: bool, t: u32, bits: u32, lid: u32) {
    let w8 = share8_u32(vec4<u32>(select(0u, 1u, won), t, bits, 0u));
    for (var e = 0u; e < 8u; e++) {
        if w8[e].x == 1u && w8[e].y % 8u == lid && w8[e].y / 8u < private_groups() {
            tgt[w8[e].y / 8u].w = bitcast<f32>(w8[e].z);
        }
    }
}

fn reload_targets(base: u32, lid: u32) -> u32 {
    let groups = private_groups();
    for (var t = 0u; t < groups; t++) {
        tgt[t] = bp[base + 8u * t + lid];
    }
    return groups + 4u;
}

const NONE: u32 = 0xffffffffu;
const NEG_BIG: f32 = -3.40282347e+38;
// Nearest distances are summed in blocks of this many points, then the blocks in order:
// a fixed order whatever the workgroup size (cpu::nn_scale does the same).
const BLOCK: u32 = 64u;

const ST_PHASE: u32 = 0u;  // current phase; == q.phases when the phases are done
const ST_STARTED: u32 = 1u; // 1: the current phase has started
const ST_M: u32 = 2u;      // size of the current list
const ST_ROUNDS: u32 = 3u; // rounds run in the current phase
const ST_TOTAL: u32 = 4u;  // rounds run in all phases
const ST_PARITY: u32 = 5u; // which of the two lists is current
const ST_LEFT: u32 = 6u;   // points left unassigned when the last phase ended
const ST_NEXT: u32 = 7u;   // append cursor of the next list (during a round)
const ST_BIDPOS: u32 = 8u; // list entries of this round whose bids are placed (sweep: bidders done)
const ST_STEP: u32 = 9u;   // STEP_*: where the cloud is
const ST_SPLIT: u32 = 10u; // auction_bids workgroups done with the bids of the round
const ST_MNN: u32 = 11u;   // f32 bits: mean nearest-neighbour distance (relative mode)
const ST_EXT: u32 = 12u;   // f32 bits: largest |coordinate| of both clouds
const ST_BIDS: u32 = 13u;  // bids placed in the current phase
const ST_FIXED: u32 = 16u; // then eps bits [phases], rounds [phases], bids [phases]

const STEP_INIT: u32 = 0u;  // nothing done yet
const STEP_SWEEP: u32 = 1u; // coordinates loaded; nearest-neighbour sweep (relative mode)
const STEP_EPS: u32 = 2u;   // eps of the phases and the warm prices next
const STEP_RUN: u32 = 3u;   // phases
const STEP_DONE: u32 = 4u;  // prices written out: the host may read everything

const FLAG_RELATIVE: u32 = 1u; // eps_schedule holds multiples of the mean nearest distance
const FLAG_WARM: u32 = 2u;     // start from `prices` (shifted to a minimum of 0)

const MODE_BID: u32 = 0u;
const MODE_SWEEP: u32 = 1u;

struct Params {
    n: u32,          // points per cloud
    clouds: u32,     // B
    max_rounds: u32, // round cap per phase
    phases: u32,     // length of the eps schedule
    budget: u32,     // loop iterations a dispatch may use (per 8-lane chunk)
    zero: u32,       // always 0; stops fma contraction (see dist)
    flags: u32,      // FLAG_*
    split: u32,      // workgroups per cloud of auction_bids; 0: auction places every bid
    split_min: u32,  // list size from which a round's bids are left to auction_bids
    st_words: u32,   // status words per cloud: ST_FIXED + 3 * phases
    inv_n: f32,      // 1 / n in f32 (computed by the host)
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> xa: array<f32>; // [B, n, 3]
@group(0) @binding(2) var<storage, read> xb: array<f32>; // [B, n, 3]
@group(0) @binding(3) var<storage, read_write> bp: array<vec4<f32>>; // [B, n]
@group(0) @binding(4) var<storage, read_write> a2b: array<u32>; // [B, n]
@group(0) @binding(5) var<storage, read_write> b2a: array<u32>; // [B, n]
@group(0) @binding(6) var<storage, read_write> bid: array<vec2<u32>>; // [B, n]
@group(0) @binding(7) var<storage, read_write> maxbid: array<atomic<u32>>; // [B, n]
@group(0) @binding(8) var<storage, read_write> winner: array<atomic<u32>>; // [B, n]
@group(0) @binding(9) var<storage, read_write> lists: array<u32>; // [B, 2, n]
@group(0) @binding(10) var<storage, read_write> st: array<atomic<u32>>; // [B, st_words], zeroed by the host
@group(0) @binding(11) var<storage, read> eps_schedule: array<f32>; // [phases]
@group(0) @binding(12) var<storage, read_write> prices: array<f32>; // [B, n]
// A private copy of the parameters, read once per invocation. (On llvmpipe the device
// binds them as storage: lavapipe recompiled this kernel at every dispatch while its
// loop-steering words came from a uniform, ~0.5 s each; see Gpu::params_in_storage.)
var<private> q: Params;

fn load_params() {
    q = p;
    sqdist_init();
}

// Workgroup copies of the cloud's progress (uniform through workgroupUniformLoad).
struct State {
    phase: u32,
    started: u32,
    m: u32,
    rounds: u32,
    total: u32,
    parity: u32,
    left: u32,
    bidpos: u32,
    step: u32,
    bids: u32,
    split: u32,
}
var<workgroup> state: State;

// One batch of bids (or of the sweep): list entries [start, min(start + 4 WG, end));
// every field uniform.
struct Job {
    base: u32,  // c * n
    cur: u32,   // offset of the current list
    start: u32,
    end: u32,
    eps: f32,
    mode: u32,  // MODE_*
}
// Set when a bidder of the batch tied on its best value (atomicOr), read uniformly.
var<workgroup> tie_any: atomic<u32>;
var<workgroup> tie_flag: u32;
// Partial scans of the cooperative batches; reductions.
var<workgroup> part_best: array<f32, WG>;
var<workgroup> part_second: array<f32, WG>;
var<workgroup> part_bj: array<u32, WG>;
var<workgroup> part_tie: array<u32, WG>;

// ||a - b|| as cpu::dist_f32 computes it: each product rounded on its own (sqdist, from
// part_sqdist.wgsl, so no driver contracts a * b + c into an fma).
// With a correctly rounded sqrt (lavapipe) the GPU then reproduces the CPU reference bit
// for bit; WGSL does not require that of sqrt, so other devices may differ in the last
// bit and follow a slightly different (equally good) auction path.
fn dist(pa: vec3<f32>, q: vec3<f32>) -> f32 {
    return sqrt(sqdist(pa.x, pa.y, pa.z, q.x, q.y, q.z));
}

// Same as cpu::tie_key (u32 arithmetic wraps in WGSL as in Rust's wrapping_mul).
fn tie_key(i: u32, j: u32) -> u32 {
    var x = j ^ (i * 0x9E3779B9u);
    x ^= x >> 16u;
    x *= 0x7FEB352Du;
    x ^= x >> 15u;
    x *= 0x846CA68Bu;
    x ^= x >> 16u;
    return x;
}

// A bidder's scan so far: best value, second best, the first target of the best value,
// and tie = 1 when another target has that same best value (then the tie key picks).
struct Scan {
    best: f32,
    second: f32,
    bj: u32,
    tie: u32,
}

fn scan0() -> Scan {
    return Scan(NEG_BIG, NEG_BIG, 0u, 0u);
}

// Target j of value v: the best and second best values of a sequential scan
// (cpu::bid_phase) by compares and selects, no branch and no tie key. Selects, not
// max / min: llvmpipe gives WGSL's max and min their NaN rules (two more instructions
// each), and the values here are finite, where both forms agree.
// The tie flag is not kept here but derived once the scan is done (with_tie): a target
// of the same best value always leaves second == best, and no other target does (values
// are finite), so the flag costs a compare per scan instead of three operations a target.
fn take(s: Scan, j: u32, v: f32) -> Scan {
    let gt = v > s.best;
    let second = select(s.second, v, v > s.second);
    return Scan(select(s.best, v, gt), select(second, s.best, gt), select(s.bj, j, gt), s.tie);
}

// A finished scan with its tie flag: set when another target has the best value. (An
// empty scan, NEG_BIG twice, is flagged too, as merging two empty scans always did.)
fn with_tie(s: Scan) -> Scan {
    return Scan(s.best, s.second, s.bj, select(0u, 1u, s.second == s.best));
}

// The scans of two disjoint parts of the targets, combined: the same best and second best
// as one sequential scan; equal bests are a tie.
fn merge(a: Scan, b: Scan) -> Scan {
    if b.best > a.best {
        return Scan(b.best, max(b.second, a.best), b.bj, b.tie);
    }
    if a.best > b.best {
        return Scan(a.best, max(a.second, b.best), a.bj, a.tie);
    }
    return Scan(a.best, a.best, a.bj, 1u);
}

fn value(pa: vec3<f32>, base: u32, j: u32) -> f32 {
    let q = bp[base + j];
    return -dist(pa, q.xyz) - q.w;
}

// Scan of targets j0, j0 + g, j0 + 2g, ... < n for a bidder at pa.
fn scan_strided(pa: vec3<f32>, base: u32, j0: u32, g: u32) -> Scan {
    let n = q.n;
    var sc = scan0();
    var j = j0;
    for (; j + 7u * g < n; j += 8u * g) {
        sc = take(sc, j, value(pa, base, j));
        sc = take(sc, j + g, value(pa, base, j + g));
        sc = take(sc, j + 2u * g, value(pa, base, j + 2u * g));
        sc = take(sc, j + 3u * g, value(pa, base, j + 3u * g));
        sc = take(sc, j + 4u * g, value(pa, base, j + 4u * g));
        sc = take(sc, j + 5u * g, value(pa, base, j + 5u * g));
        sc = take(sc, j + 6u * g, value(pa, base, j + 6u * g));
        sc = take(sc, j + 7u * g, value(pa, base, j + 7u * g));
    }
    for (; j < n; j += g) {
        sc = take(sc, j, value(pa, base, j));
    }
    return with_tie(sc);
}

// Scan of all targets, every lane its own bidder: lane l loads b_{j + l} (from the
// private copy with PRIV, see group8) and the broadcasts give every lane all 8 (same
// order, same result as scan_strided).
fn scan_shared(pa: vec3<f32>, base: u32, lane: u32) -> Scan {
    let n = q.n;
    var sc = scan0();
    var j = 0u;
    for (; j + 8u <= n; j += 8u) {
        let w = share8(group8(base, j / 8u, lane));
        sc = take(sc, j, -dist(pa, w[0].xyz) - w[0].w);
        sc = take(sc, j + 1u, -dist(pa, w[1].xyz) - w[1].w);
        sc = take(sc, j + 2u, -dist(pa, w[2].xyz) - w[2].w);
        sc = take(sc, j + 3u, -dist(pa, w[3].xyz) - w[3].w);
        sc = take(sc, j + 4u, -dist(pa, w[4].xyz) - w[4].w);
        sc = take(sc, j + 5u, -dist(pa, w[5].xyz) - w[5].w);
        sc = take(sc, j + 6u, -dist(pa, w[6].xyz) - w[6].w);
        sc = take(sc, j + 7u, -dist(pa, w[7].xyz) - w[7].w);
    }
    for (; j < n; j++) {
        sc = take(sc, j, value(pa, base, j));
    }
    return with_tie(sc);
}

// The tie key's choice among the targets of value `best`: the running (key, target)
// with target NONE while none is found; tie keys are distinct for one bidder (tie_key
// is a bijection of j), so the choice does not depend on the order.
fn key_take(kb: vec2<u32>, i: u32, j: u32, v: f32, best: f32) -> vec2<u32> {
    if v == best {
        let k = tie_key(i, j);
        if kb.y == NONE || k < kb.x {
            return vec2<u32>(k, j);
        }
    }
    return kb;
}

fn key_merge(a: vec2<u32>, b: vec2<u32>) -> vec2<u32> {
    if b.y != NONE && (a.y == NONE || b.x < a.x) {
        return b;
    }
    return a;
}

// Targets j0, j0 + g, ... for the tie key's choice (see key_take); unrolled as
// scan_strided.
fn key_strided(pa: vec3<f32>, i: u32, base: u32, best: f32, j0: u32, g: u32) -> vec2<u32> {
    let n = q.n;
    var kb = vec2<u32>(0u, NONE);
    var j = j0;
    for (; j + 7u * g < n; j += 8u * g) {
        kb = key_take(kb, i, j, value(pa, base, j), best);
        kb = key_take(kb, i, j + g, value(pa, base, j + g), best);
        kb = key_take(kb, i, j + 2u * g, value(pa, base, j + 2u * g), best);
        kb = key_take(kb, i, j + 3u * g, value(pa, base, j + 3u * g), best);
        kb = key_take(kb, i, j + 4u * g, value(pa, base, j + 4u * g), best);
        kb = key_take(kb, i, j + 5u * g, value(pa, base, j + 5u * g), best);
        kb = key_take(kb, i, j + 6u * g, value(pa, base, j + 6u * g), best);
        kb = key_take(kb, i, j + 7u * g, value(pa, base, j + 7u * g), best);
    }
    for (; j < n; j += g) {
        kb = key_take(kb, i, j, value(pa, base, j), best);
    }
    return kb;
}

fn point_a(base: u32, i: u32) -> vec3<f32> {
    let k = (base + i) * 3u;
    return vec3<f32>(xa[k], xa[k + 1u], xa[k + 2u]);
}

// Bidder i's bid from its finished scan (ties resolved), or in the sweep its nearest
// distance (prices are 0 then, so -best is the distance itself).
fn finish(jb: Job, i: u32, sc: Scan) {
    if jb.mode == MODE_SWEEP {
        bid[jb.base + i].y = bitcast<u32>(-sc.best);
        return;
    }
    var second = sc.second;
    if second == NEG_BIG {
        second = sc.best; // n == 1: the increment is eps
    }
    let bidv = bp[jb.base + sc.bj].w + (sc.best - second) + jb.eps;
    let bits = bitcast<u32>(bidv);
    bid[jb.base + i] = vec2<u32>(sc.bj, bits);
    atomicMax(&maxbid[jb.base + sc.bj], bits);
}

// Whether any lane reported a tie (1u): uniform. One subgroup vote where the workgroup
// is one subgroup (SHARE), else through workgroup memory.
fn any_tie(mine: u32, lid: u32) -> u32 {
    if SHARE && SHARE_AVAILABLE {
        return select(0u, 1u, share_any(mine != 0u));
    }
    if lid == 0u {
        atomicStore(&tie_any, 0u);
    }
    workgroupBarrier();
    if mine != 0u {
        atomicOr(&tie_any, 1u);
    }
    workgroupBarrier();
    if lid == 0u {
        tie_flag = atomicLoad(&tie_any);
    }
    return workgroupUniformLoad(&tie_flag);
}

struct Scan4 {
    s0: Scan,
    s1: Scan,
    s2: Scan,
    s3: Scan,
}

// Target j (q = bp[j]) for four bidders: one load of b_j for four distances.
// (-w) - d is -dist - w bit for bit (both are -(d + w) rounded once), with one negation
// for the four bidders instead of one each.
fn take4(r: Scan4, p0: vec3<f32>, p1: vec3<f32>, p2: vec3<f32>, p3: vec3<f32>, j: u32, q: vec4<f32>) -> Scan4 {
    let nw = -q.w;
    return Scan4(
        take(r.s0, j, nw - dist(p0, q.xyz)),
        take(r.s1, j, nw - dist(p1, q.xyz)),
        take(r.s2, j, nw - dist(p2, q.xyz)),
        take(r.s3, j, nw - dist(p3, q.xyz)),
    );
}

// The same four bidders' tie-key choices (only those with tie set search).
fn key4(k: array<vec2<u32>, 4>, p0: vec3<f32>, p1: vec3<f32>, p2: vec3<f32>, p3: vec3<f32>, i: vec4<u32>, r: Scan4, j: u32, q: vec4<f32>) -> array<vec2<u32>, 4> {
    var o = k;
    if r.s0.tie != 0u {
        o[0] = key_take(o[0], i.x, j, -dist(p0, q.xyz) - q.w, r.s0.best);
    }
    if r.s1.tie != 0u {
        o[1] = key_take(o[1], i.y, j, -dist(p1, q.xyz) - q.w, r.s1.best);
    }
    if r.s2.tie != 0u {
        o[2] = key_take(o[2], i.z, j, -dist(p2, q.xyz) - q.w, r.s2.best);
    }
    if r.s3.tie != 0u {
        o[3] = key_take(o[3], i.w, j, -dist(p3, q.xyz) - q.w, r.s3.best);
    }
    return o;
}

fn entry(jb: Job, k: u32) -> u32 {
    if jb.mode == MODE_SWEEP {
        return k;
    }
    return lists[jb.cur + k];
}

// Loop iterations (per 8-lane chunk) of one scan of all targets by 4 bidders per lane
// (shared loads or not), by 1 per lane, by g lanes per bidder (the tie pass of a batch
// costs the same, except key4_cost for 4 per lane), and the worst case of a batch: both
// passes plus its barriers and merges.
fn scan4_cost() -> u32 {
    if SHARE && SHARE_AVAILABLE {
        return q.n / 8u + 12u;
    }
    return q.n / 4u + 12u;
}

fn key4_cost() -> u32 {
    return q.n / 4u + 8u;
}

fn scang_cost(g: u32) -> u32 {
    return q.n / (8u * g) + 16u + g;
}

// Lanes per bidder of a cooperative batch of rem <= WG / 2 entries.
fn coop_lanes(rem: u32) -> u32 {
    return WG >> (32u - countLeadingZeros(rem - 1u));
}

// Whether a batch of rem <= WG entries scans one entry per lane (lanes past rem repeat the
// last entry). With SHARE (llvmpipe) from 2 entries on: there every storage load is a
// loop over the 8 lanes, costing about as much as 11 distances (JIT code under perf), and
// the shared scan loads once per 8 targets for all its bidders, where g lanes per entry
// load once per g targets of each entry.
fn one_per_lane(rem: u32) -> bool {
    return 2u * rem > WG || (SHARE && SHARE_AVAILABLE && rem > 1u);
}

// Whether a batch of rem entries takes 4 per lane: always with SHARE (llvmpipe), where
// the other two layouts would then be dead code, folded away at compile time. There every
// branch runs under masks and a round's cost followed the size of its code (rounds of
// few bidders go to auction_tail there, so only a round's last batch and the sweep's
// take a few entries here).
fn four_per_lane(rem: u32) -> bool {
    return rem > WG || (SHARE && SHARE_AVAILABLE);
}

fn batch_worst(start: u32, end: u32) -> u32 {
    let rem = end - start;
    if four_per_lane(rem) {
        return scan4_cost() + key4_cost() + 16u;
    }
    if one_per_lane(rem) {
        return 2u * scang_cost(1u) + 16u;
    }
    return 2u * scang_cost(coop_lanes(rem)) + 16u;
}

// Entries the next batch of [start, end) takes.
fn batch_span(start: u32, end: u32) -> u32 {
    return min(end - start, 4u * WG);
}

// The butterfly merge of the partial scans of g lanes (a power of two), in registers
// (SHARE: the workgroup is one subgroup): every lane of the group ends with the group's
// best, second and tie (bj may differ between lanes only when tie is set).
fn merge_lanes(sc: Scan, g: u32) -> Scan {
    var acc = sc;
    for (var mask = 1u; mask < g; mask <<= 1u) {
        let o = Scan(share_xor_f32(acc.best, mask), share_xor_f32(acc.second, mask), share_xor_u32(acc.bj, mask), share_xor_u32(acc.tie, mask));
        acc = merge(acc, o);
    }
    return acc;
}

fn key_lanes(kb: vec2<u32>, g: u32) -> vec2<u32> {
    var acc = kb;
    for (var mask = 1u; mask < g; mask <<= 1u) {
        acc = key_merge(acc, vec2<u32>(share_xor_u32(acc.x, mask), share_xor_u32(acc.y, mask)));
    }
    return acc;
}

// One batch of the job jb: batch_span entries. Returns the loop iterations it used.
fn batch(jb: Job, lid: u32) -> u32 {
    let n = q.n;
    let base = jb.base;
    let rem = jb.end - jb.start;
    let bidding = jb.mode == MODE_BID;
    if four_per_lane(rem) {
        // 4 entries per lane; entries past the end (rem < 4 WG) repeat the last one and
        // bid nothing.
        let k = jb.start + lid;
        let last = jb.end - 1u;
        let i = vec4<u32>(entry(jb, min(k, last)), entry(jb, min(k + WG, last)), entry(jb, min(k + 2u * WG, last)), entry(jb, min(k + 3u * WG, last)));
        let p0 = point_a(base, i.x);
        let p1 = point_a(base, i.y);
        let p2 = point_a(base, i.z);
        let p3 = point_a(base, i.w);
        var r = Scan4(scan0(), scan0(), scan0(), scan0());
        var j = 0u;
        if SHARE && SHARE_AVAILABLE {
            // Lane l loads b_{j + l}; the broadcasts give every lane all 8.
            for (; j + 8u <= n; j += 8u) {
                let w = share8(group8(base, j / 8u, lid));
                r = take4(r, p0, p1, p2, p3, j, w[0]);
                r = take4(r, p0, p1, p2, p3, j + 1u, w[1]);
                r = take4(r, p0, p1, p2, p3, j + 2u, w[2]);
                r = take4(r, p0, p1, p2, p3, j + 3u, w[3]);
                r = take4(r, p0, p1, p2, p3, j + 4u, w[4]);
                r = take4(r, p0, p1, p2, p3, j + 5u, w[5]);
                r = take4(r, p0, p1, p2, p3, j + 6u, w[6]);
                r = take4(r, p0, p1, p2, p3, j + 7u, w[7]);
            }
        }
        // Manually unrolled (a loop would count against llvmpipe's limit).
        for (; j + 4u <= n; j += 4u) {
            r = take4(r, p0, p1, p2, p3, j, bp[base + j]);
            r = take4(r, p0, p1, p2, p3, j + 1u, bp[base + j + 1u]);
            r = take4(r, p0, p1, p2, p3, j + 2u, bp[base + j + 2u]);
            r = take4(r, p0, p1, p2, p3, j + 3u, bp[base + j + 3u]);
        }
        for (; j < n; j++) {
            r = take4(r, p0, p1, p2, p3, j, bp[base + j]);
        }
        r = Scan4(with_tie(r.s0), with_tie(r.s1), with_tie(r.s2), with_tie(r.s3));
        var used = scan4_cost() + 8u;
        let v0 = k < jb.end;
        let v1 = k + WG < jb.end;
        let v2 = k + 2u * WG < jb.end;
        let v3 = k + 3u * WG < jb.end;
        if bidding {
            // Clones of the last entry never need the tie pass.
            r.s0.tie = select(0u, r.s0.tie, v0);
            r.s1.tie = select(0u, r.s1.tie, v1);
            r.s2.tie = select(0u, r.s2.tie, v2);
            r.s3.tie = select(0u, r.s3.tie, v3);
            if any_tie(r.s0.tie | r.s1.tie | r.s2.tie | r.s3.tie, lid) != 0u {
                var kb = array<vec2<u32>, 4>(vec2<u32>(0u, NONE), vec2<u32>(0u, NONE), vec2<u32>(0u, NONE), vec2<u32>(0u, NONE));
                var t = 0u;
                for (; t + 4u <= n; t += 4u) {
                    kb = key4(kb, p0, p1, p2, p3, i, r, t, bp[base + t]);
                    kb = key4(kb, p0, p1, p2, p3, i, r, t + 1u, bp[base + t + 1u]);
                    kb = key4(kb, p0, p1, p2, p3, i, r, t + 2u, bp[base + t + 2u]);
                    kb = key4(kb, p0, p1, p2, p3, i, r, t + 3u, bp[base + t + 3u]);
                }
                for (; t < n; t++) {
                    kb = key4(kb, p0, p1, p2, p3, i, r, t, bp[base + t]);
                }
                r.s0.bj = select(r.s0.bj, kb[0].y, r.s0.tie != 0u);
                r.s1.bj = select(r.s1.bj, kb[1].y, r.s1.tie != 0u);
                r.s2.bj = select(r.s2.bj, kb[2].y, r.s2.tie != 0u);
                r.s3.bj = select(r.s3.bj, kb[3].y, r.s3.tie != 0u);
                used += key4_cost();
            }
        }
        if v0 {
            finish(jb, i.x, r.s0);
        }
        if v1 {
            finish(jb, i.y, r.s1);
        }
        if v2 {
            finish(jb, i.z, r.s2);
        }
        if v3 {
            finish(jb, i.w, r.s3);
        }
        return used;
    }
    if one_per_lane(rem) {
        // One entry per lane.
        let k = jb.start + lid;
        let i = entry(jb, min(k, jb.end - 1u));
        let pa = point_a(base, i);
        var sc: Scan;
        if SHARE && SHARE_AVAILABLE {
            sc = scan_shared(pa, base, lid);
        } else {
            sc = scan_strided(pa, base, 0u, 1u);
        }
        var used = scang_cost(1u) + 8u;
        if bidding {
            sc.tie = select(0u, sc.tie, k < jb.end);
            if any_tie(sc.tie, lid) != 0u {
                if sc.tie != 0u {
                    sc.bj = key_strided(pa, i, base, sc.best, 0u, 1u).y;
                }
                used += scang_cost(1u);
            }
        }
        if k < jb.end {
            finish(jb, i, sc);
        }
        return used;
    }
    // rem <= WG / 2 (with SHARE: rem = 1): g >= 2 lanes per entry.
    let g = coop_lanes(rem);
    let slot = lid / g;
    let lane = lid % g;
    let i = entry(jb, jb.start + min(slot, rem - 1u));
    let pa = point_a(base, i);
    let sc = scan_strided(pa, base, lane, g);
    var used = scang_cost(g) + 8u;
    if SHARE && SHARE_AVAILABLE {
        var acc = merge_lanes(sc, g);
        var mine = 0u;
        if bidding {
            mine = select(0u, acc.tie, slot < rem);
        }
        if any_tie(mine, lid) != 0u {
            var kb = vec2<u32>(0u, NONE);
            if acc.tie != 0u {
                kb = key_strided(pa, i, base, acc.best, lane, g);
            }
            kb = key_lanes(kb, g);
            if acc.tie != 0u {
                acc.bj = kb.y;
            }
            used += scang_cost(g);
        }
        if lane == 0u && slot < rem {
            finish(jb, i, acc);
        }
        return used;
    }
    part_best[lid] = sc.best;
    part_second[lid] = sc.second;
    part_bj[lid] = sc.bj;
    part_tie[lid] = sc.tie;
    workgroupBarrier();
    // Merge in two levels: groups of up to 8 lanes, then the group results; the slot's
    // result ends in its first lane.
    let leaf = min(g, 8u);
    var acc = sc;
    if lane % leaf == 0u {
        for (var q = 1u; q < leaf; q++) {
            acc = merge(acc, Scan(part_best[lid + q], part_second[lid + q], part_bj[lid + q], part_tie[lid + q]));
        }
    }
    workgroupBarrier();
    if lane % leaf == 0u {
        part_best[lid] = acc.best; // only this lane reads or writes its own slot now
        part_second[lid] = acc.second;
        part_bj[lid] = acc.bj;
        part_tie[lid] = acc.tie;
    }
    workgroupBarrier();
    if lane == 0u {
        for (var q = 8u; q < g; q += 8u) {
            acc = merge(acc, Scan(part_best[lid + q], part_second[lid + q], part_bj[lid + q], part_tie[lid + q]));
        }
    }
    workgroupBarrier();
    if lane == 0u {
        part_best[lid] = acc.best;
        part_second[lid] = acc.second;
        part_bj[lid] = acc.bj;
        part_tie[lid] = acc.tie;
    }
    // Every lane of a tied slot searches its targets for the tie key's choice.
    var mine = 0u;
    if bidding {
        mine = select(0u, acc.tie, lane == 0u && slot < rem);
    }
    if any_tie(mine, lid) != 0u {
        let lead = Scan(part_best[lid - lane], part_second[lid - lane], part_bj[lid - lane], part_tie[lid - lane]);
        var kb = vec2<u32>(0u, NONE);
        if lead.tie != 0u {
            kb = key_strided(pa, i, base, lead.best, lane, g);
        }
        workgroupBarrier();
        part_tie[lid] = kb.x;
        part_bj[lid] = kb.y;
        workgroupBarrier();
        if lane == 0u && lead.tie != 0u {
            for (var q = 1u; q < g; q++) {
                kb = key_merge(kb, vec2<u32>(part_tie[lid + q], part_bj[lid + q]));
            }
            acc.bj = kb.y;
        }
        used += scang_cost(g);
    }
    if lane == 0u && slot < rem {
        finish(jb, i, acc);
    }
    workgroupBarrier();
    return used;
}

// Resolve and assign passes, worst case; plain sweeps over a cloud's targets.
fn settle_cost(m: u32) -> u32 {
    var cost = 8u + 2u * ((m + WG - 1u) / WG);
    if PRIV {
        cost += 9u * ((m + WG - 1u) / WG) + 4u; // the assign pass's price broadcasts
    }
    return cost;
}

fn sweep_cost() -> u32 {
    return 4u + 2u * ((q.n + WG - 1u) / WG);
}

// The block sums and the eps of every phase, after the sweep.
fn scale_cost() -> u32 {
    let blocks = (q.n + BLOCK - 1u) / BLOCK;
    return 8u + ((blocks + WG - 1u) / WG) * BLOCK + blocks + q.phases;
}

fn reduce_cost() -> u32 {
    return 8u + WG;
}

fn sidx(c: u32, w: u32) -> u32 {
    return c * q.st_words + w;
}

fn save(c: u32) {
    atomicStore(&st[sidx(c, ST_PHASE)], state.phase);
    atomicStore(&st[sidx(c, ST_STARTED)], state.started);
    atomicStore(&st[sidx(c, ST_M)], state.m);
    atomicStore(&st[sidx(c, ST_ROUNDS)], state.rounds);
    atomicStore(&st[sidx(c, ST_TOTAL)], state.total);
    atomicStore(&st[sidx(c, ST_PARITY)], state.parity);
    atomicStore(&st[sidx(c, ST_LEFT)], state.left);
    atomicStore(&st[sidx(c, ST_BIDPOS)], state.bidpos);
    atomicStore(&st[sidx(c, ST_STEP)], state.step);
    atomicStore(&st[sidx(c, ST_BIDS)], state.bids);
}

fn load(c: u32) {
    state.phase = atomicLoad(&st[sidx(c, ST_PHASE)]);
    state.started = atomicLoad(&st[sidx(c, ST_STARTED)]);
    state.m = atomicLoad(&st[sidx(c, ST_M)]);
    state.rounds = atomicLoad(&st[sidx(c, ST_ROUNDS)]);
    state.total = atomicLoad(&st[sidx(c, ST_TOTAL)]);
    state.parity = atomicLoad(&st[sidx(c, ST_PARITY)]);
    state.left = atomicLoad(&st[sidx(c, ST_LEFT)]);
    state.bidpos = atomicLoad(&st[sidx(c, ST_BIDPOS)]);
    state.step = atomicLoad(&st[sidx(c, ST_STEP)]);
    state.bids = atomicLoad(&st[sidx(c, ST_BIDS)]);
    state.split = atomicLoad(&st[sidx(c, ST_SPLIT)]);
}

// Cloud c's progress, the same in every lane (entry points call it first).
fn load_state(c: u32, lid: u32) -> State {
    if lid == 0u {
        load(c);
    }
    return workgroupUniformLoad(&state);
}

fn phase_eps(c: u32, phase: u32) -> f32 {
    return bitcast<f32>(atomicLoad(&st[sidx(c, ST_FIXED + phase)]));
}

// Largest of the WG values in part_best (after a barrier), by lane 0.
fn part_max() -> f32 {
    var m = part_best[0];
    for (var q = 1u; q < WG; q++) {
        m = max(m, part_best[q]);
    }
    return m;
}

fn part_min() -> f32 {
    var m = part_best[0];
    for (var q = 1u; q < WG; q++) {
        m = min(m, part_best[q]);
    }
    return m;
}

@compute @workgroup_size(WG)
fn auction(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    load_params();
    let c = wid.x + wid.y * nwg.x;
    if c >= q.clouds {
        return; // the whole workgroup leaves together (c is uniform)
    }
    let n = q.n;
    let base = c * n;
    var s = load_state(c, lid);
    if s.step == STEP_DONE {
        return;
    }
    var used = 0u;
    var stop = false;
    if PRIV {
        used += reload_targets(base, lid);
    }

    // First dispatch: coordinates and zero prices, clean round state, the extent.
    if s.step == STEP_INIT {
        var ext = 0.0;
        for (var j = lid; j < n; j += WG) {
            let k = (base + j) * 3u;
            bp[base + j] = vec4<f32>(xb[k], xb[k + 1u], xb[k + 2u], 0.0);
            atomicStore(&maxbid[base + j], 0u);
            atomicStore(&winner[base + j], NONE);
            ext = max(ext, max(max(abs(xa[k]), abs(xa[k + 1u])), max(abs(xa[k + 2u]), abs(xb[k]))));
            ext = max(ext, max(abs(xb[k + 1u]), abs(xb[k + 2u])));
        }
        part_best[lid] = ext;
        workgroupBarrier();
        if lid == 0u {
            atomicStore(&st[sidx(c, ST_EXT)], bitcast<u32>(part_max()));
        }
        used += sweep_cost() + reduce_cost();
        s.bidpos = 0u;
        s.step = select(STEP_EPS, STEP_SWEEP, (q.flags & FLAG_RELATIVE) != 0u);
        storageBarrier();
        if PRIV {
            used += reload_targets(base, lid);
        }
    }

    // Relative mode: the nearest distance of every a_i (prices are all 0 now), in bid
    // batches of bidders 0..n, then their mean in a fixed order.
    if s.step == STEP_SWEEP {
        loop {
            if s.bidpos >= n {
                break;
            }
            if used + batch_worst(s.bidpos, n) > q.budget {
                stop = true;
                break;
            }
            used += batch(Job(base, 0u, s.bidpos, n, 0.0, MODE_SWEEP), lid);
            s.bidpos += batch_span(s.bidpos, n);
        }
        if !stop && used + scale_cost() > q.budget {
            stop = true;
        }
        if !stop {
            storageBarrier();
            let blocks = (n + BLOCK - 1u) / BLOCK;
            for (var b = lid; b < blocks; b += WG) {
                var sum = 0.0;
                for (var i = b * BLOCK; i < min(n, (b + 1u) * BLOCK); i++) {
                    sum += bitcast<f32>(bid[base + i].y);
                }
                bid[base + b].x = bitcast<u32>(sum);
            }
            storageBarrier();
            if lid == 0u {
                var total = 0.0;
                for (var b = 0u; b < blocks; b++) {
                    total += bitcast<f32>(bid[base + b].x);
                }
                atomicStore(&st[sidx(c, ST_MNN)], bitcast<u32>(total * q.inv_n));
            }
            used += scale_cost();
            s.bidpos = 0u;
            s.step = STEP_EPS;
            storageBarrier();
        }
    }

    // The eps of every phase (cpu::phase_eps) and the warm prices, shifted so that their
    // minimum is 0 (bids must stay non-negative for the u32 atomicMax).
    if !stop && s.step == STEP_EPS {
        if used + 2u * sweep_cost() + reduce_cost() + q.phases + 8u > q.budget {
            stop = true;
        } else {
            if lid == 0u {
                let relative = (q.flags & FLAG_RELATIVE) != 0u;
                let mnn = bitcast<f32>(atomicLoad(&st[sidx(c, ST_MNN)]));
                let floor = max(bitcast<f32>(atomicLoad(&st[sidx(c, ST_EXT)])) * 1.52587890625e-5, 1e-30);
                for (var ph = 0u; ph < q.phases; ph++) {
                    var e = eps_schedule[ph];
                    if relative {
                        e = max(e * mnn, floor);
                    }
                    atomicStore(&st[sidx(c, ST_FIXED + ph)], bitcast<u32>(e));
                }
            }
            if (q.flags & FLAG_WARM) != 0u {
                var lo = 3.40282347e+38;
                for (var j = lid; j < n; j += WG) {
                    lo = min(lo, prices[base + j]);
                }
                part_best[lid] = lo;
                workgroupBarrier();
                let shift = part_min();
                for (var j = lid; j < n; j += WG) {
                    bp[base + j].w = prices[base + j] - shift;
                }
            }
            used += 2u * sweep_cost() + reduce_cost() + q.phases + 8u;
            s.step = STEP_RUN;
            storageBarrier();
            if PRIV {
                used += reload_targets(base, lid);
            }
        }
    }

    loop {
        if stop || s.step != STEP_RUN {
            break;
        }
        if s.phase >= q.phases {
            // Done: the prices out.
            if used + sweep_cost() > q.budget {
                break;
            }
            for (var j = lid; j < n; j += WG) {
                prices[base + j] = bp[base + j].w;
            }
            used += sweep_cost();
            s.step = STEP_DONE;
            break;
        }
        if s.started == 0u {
            // Phase start: everyone unassigned (prices kept), the list is 0..n.
            if used + sweep_cost() > q.budget {
                break;
            }
            let list = base * 2u + s.parity * n;
            for (var j = lid; j < n; j += WG) {
                a2b[base + j] = NONE;
                b2a[base + j] = NONE;
                lists[list + j] = j;
            }
            used += sweep_cost();
            s.started = 1u;
            s.m = n;
            s.rounds = 0u;
            s.bidpos = 0u;
            s.bids = 0u;
            storageBarrier();
        }
        if s.m == 0u || s.rounds >= q.max_rounds {
            if lid == 0u {
                atomicStore(&st[sidx(c, ST_FIXED + q.phases + s.phase)], s.rounds);
                atomicStore(&st[sidx(c, ST_FIXED + 2u * q.phases + s.phase)], s.bids);
            }
            s.left = s.m;
            s.phase += 1u;
            s.started = 0u;
            used += 2u;
            continue;
        }
        if tail_round(s.m) && s.bidpos == 0u {
            break; // auction_tail runs this phase's remaining rounds
        }
        let eps = phase_eps(c, s.phase);
        let cur = base * 2u + s.parity * n;
        let nxt = base * 2u + (1u - s.parity) * n;
        let m = s.m;

        // (1) Bids, in batches (see batch), or all at once by auction_bids.
        if q.split > 0u && m >= q.split_min && s.bidpos == 0u {
            if lid == 0u {
                state.split = atomicLoad(&st[sidx(c, ST_SPLIT)]);
            }
            if workgroupUniformLoad(&state.split) >= q.split {
                s.bidpos = m;
                if lid == 0u {
                    atomicStore(&st[sidx(c, ST_SPLIT)], 0u);
                }
            } else {
                break; // auction_bids places them before the next dispatch
            }
        }
        loop {
            if s.bidpos >= m {
                break;
            }
            if used + batch_worst(s.bidpos, m) > q.budget {
                stop = true;
                break;
            }
            used += batch(Job(base, cur, s.bidpos, m, eps, MODE_BID), lid);
            s.bidpos += batch_span(s.bidpos, m);
        }
        if stop {
            break;
        }
        if used + settle_cost(m) > q.budget {
            break; // resolve in the next dispatch
        }
        used += settle_cost(m);
        storageBarrier();

        // (2) Highest bid wins, ties to the lowest bidder index.
        for (var k = lid; k < m; k += WG) {
            let i = lists[cur + k];
            let bd = bid[base + i];
            if bd.y == atomicLoad(&maxbid[base + bd.x]) {
                atomicMin(&winner[base + bd.x], i);
            }
        }
        storageBarrier();

        // (3) Each target's winner takes it (evicting the owner) and resets the target's
        // round state; evicted owners and losers form the next list. Losers may read
        // winner[t] after the winner reset it: they see NONE, not themselves, as they
        // should. Winners were unassigned and evicted owners assigned, so no two
        // invocations write the same a2b entry.
        // (The trip count is the same for every lane, for the broadcast under PRIV.)
        for (var k0 = 0u; k0 < m; k0 += WG) {
            let k = k0 + lid;
            var won = false;
            var bd = vec2<u32>(0u);
            if k < m {
                let i = lists[cur + k];
                bd = bid[base + i];
                let t = base + bd.x;
                if atomicLoad(&winner[t]) == i {
                    let prev = b2a[t];
                    if prev != NONE {
                        a2b[base + prev] = NONE;
                        lists[nxt + atomicAdd(&st[sidx(c, ST_NEXT)], 1u)] = prev;
                    }
                    b2a[t] = i;
                    a2b[base + i] = bd.x;
                    bp[t].w = bitcast<f32>(bd.y);
                    atomicStore(&winner[t], NONE);
                    atomicStore(&maxbid[t], 0u);
                    won = true;
                } else {
                    lists[nxt + atomicAdd(&st[sidx(c, ST_NEXT)], 1u)] = i;
                }
            }
            if PRIV {
                give_won_prices(won, bd.x, bd.y, lid);
            }
        }
        storageBarrier();
        if SHARE && SHARE_AVAILABLE {
            // Lane 0's exchange, broadcast in registers.
            var next = 0u;
            if lid == 0u {
                next = atomicExchange(&st[sidx(c, ST_NEXT)], 0u);
            }
            s.m = share_first_u32(next);
        } else {
            if lid == 0u {
                state.m = atomicExchange(&st[sidx(c, ST_NEXT)], 0u);
            }
            s.m = workgroupUniformLoad(&state.m);
        }
        s.parity = 1u - s.parity;
        s.bidpos = 0u;
        s.rounds += 1u;
        s.total += 1u;
        s.bids += m;
    }
    if lid == 0u {
        state = s;
        save(c);
    }
}

// Bids of one round for the clouds whose auction waits for them (a list of at least
// q.split_min, no bid placed yet): workgroup wid.x of q.split places the bids of its
// slice of the list. Grid [q.split, B] (B over y and z). The host alternates these
// dispatches with `auction` ones, so a round is bid for once.
@compute @workgroup_size(WG)
fn auction_bids(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    load_params();
    let c = wid.y + wid.z * nwg.y;
    if c >= q.clouds {
        return;
    }
    let s = load_state(c, lid);
    // (Not ST_SPLIT: the workgroups that finished first have counted themselves there.)
    let waiting = round_pending(s) && s.m >= q.split_min && !tail_round(s.m);
    if !waiting {
        return;
    }
    let base = c * q.n;
    if PRIV {
        reload_targets(base, lid);
    }
    let chunk = (s.m + q.split - 1u) / q.split;
    let start = min(s.m, wid.x * chunk);
    let end = min(s.m, start + chunk);
    let eps = phase_eps(c, s.phase);
    let cur = base * 2u + s.parity * q.n;
    var pos = start;
    loop {
        if pos >= end {
            break;
        }
        batch(Job(base, cur, pos, end, eps, MODE_BID), lid);
        pos += batch_span(pos, end);
    }
    // The auction dispatch after this one resolves the round once all have counted.
    if lid == 0u {
        atomicAdd(&st[sidx(c, ST_SPLIT)], 1u);
    }
}

// Whether the cloud of state s is at the start of a round that has bidders (no bid placed).
fn round_pending(s: State) -> bool {
    return s.step == STEP_RUN && s.phase < q.phases && s.started == 1u && s.m > 0u && s.rounds < q.max_rounds
        && s.bidpos == 0u;
}

// Whether a round of m bidders is auction_tail's (with SHARE, where the host dispatches it).
fn tail_round(m: u32) -> bool {
    return SHARE && SHARE_AVAILABLE && m <= WG;
}

// Loop iterations (per 8-lane chunk) of one auction_tail round, worst case: the shared
// scan, the tie pass, the round itself.
fn tail_cost() -> u32 {
    return 2u * (q.n / 8u + 8u) + 16u;
}

// Whether bidder o (x: index, NONE = none; y: target; z: bid bits) beats bidder i's bid
// `bits` on target t: the rule of resolve (highest bid, then lowest index).
fn beaten(o: vec4<u32>, i: u32, t: u32, bits: u32) -> bool {
    return o.x != NONE && o.y == t && (o.z > bits || (o.z == bits && o.x < i));
}

// The rounds of a phase once at most WG points are unassigned (SHARE only: the
// workgroup is one subgroup of 8). These are most of a phase's rounds (its tail of 1-3
// bidders, each evicting the next), and llvmpipe runs every branch of `auction` under
// masks, so there a round of 1 bidder cost as much code as a big one (about 20 us). Here
// each lane holds one bidder in registers from round to round: the scan is the shared one,
// bids are resolved by broadcasts (the same rule as resolve: highest bid, then lowest
// index) and a winner's evicted owner becomes its lane's next bidder. The same rounds,
// bids and prices as `auction`'s, bit for bit (a Jacobi round does not depend on the
// order of its bidders). Ends with the phase (list empty or max_rounds) or at the budget;
// the list is written back for `auction`.
@compute @workgroup_size(WG)
fn auction_tail(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    load_params();
    let c = wid.x + wid.y * nwg.x;
    if c >= q.clouds {
        return;
    }
    var s = load_state(c, lid);
    let waiting = round_pending(s) && tail_round(s.m);
    if !waiting {
        return;
    }
    let n = q.n;
    let base = c * n;
    let eps = phase_eps(c, s.phase);
    let cur = base * 2u + s.parity * n;
    var me = NONE;
    if lid < s.m {
        me = lists[cur + lid];
    }
    var used = 8u;
    if PRIV {
        // This dispatch's copy of the targets (auction's rounds moved prices since).
        used += reload_targets(base, lid);
    }
    loop {
        if s.m == 0u || s.rounds >= q.max_rounds || used + tail_cost() > q.budget {
            break;
        }
        let bidding = me != NONE;
        let pa = point_a(base, select(0u, me, bidding));
        var sc = scan_shared(pa, base, lid);
        sc.tie = select(0u, sc.tie, bidding);
        if share_any(sc.tie != 0u) {
            if sc.tie != 0u {
                sc.bj = key_strided(pa, me, base, sc.best, 0u, 1u).y;
            }
        }
        var second = sc.second;
        if second == NEG_BIG {
            second = sc.best; // n == 1: the increment is eps
        }
        let bits = bitcast<u32>(bp[base + sc.bj].w + (sc.best - second) + eps);
        let o = share8_u32(vec4<u32>(me, sc.bj, bits, 0u));
        let lost = beaten(o[0], me, sc.bj, bits) || beaten(o[1], me, sc.bj, bits) || beaten(o[2], me, sc.bj, bits)
            || beaten(o[3], me, sc.bj, bits) || beaten(o[4], me, sc.bj, bits) || beaten(o[5], me, sc.bj, bits)
            || beaten(o[6], me, sc.bj, bits) || beaten(o[7], me, sc.bj, bits);
        if bidding && !lost {
            // Winners hold distinct targets, and their owners are distinct: no races.
            let t = base + sc.bj;
            let prev = b2a[t];
            if prev != NONE {
                a2b[base + prev] = NONE;
            }
            b2a[t] = me;
            a2b[base + me] = sc.bj;
            bp[t].w = bitcast<f32>(bits);
            me = prev;
        }
        if PRIV {
            give_won_prices(bidding && !lost, sc.bj, bits, lid);
        }
        storageBarrier();
        s.bids += s.m;
        s.m = share_sum_u32(select(0u, 1u, me != NONE));
        s.rounds += 1u;
        s.total += 1u;
        used += tail_cost();
    }
    // The list back, in lane order, for auction (or the next auction_tail).
    let pos = share_prefix_u32(select(0u, 1u, me != NONE));
    if me != NONE {
        lists[cur + pos] = me;
    }
    if lid == 0u {
        state = s;
        save(c);
    }
}
