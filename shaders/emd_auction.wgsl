// Earth Mover's Distance by the Jacobi auction with epsilon scaling. One workgroup per
// cloud pair runs phases and rounds inside the kernel, with barriers between the passes
// of a round; the state lives in storage buffers (O(n) per cloud), so a dispatch can stop
// between two steps and the next dispatch carries on where it stopped.
//
// Why dispatches stop: Mesa's llvmpipe (lavapipe) ends every loop of a shader, silently,
// once the shader (per 8-lane chunk of a workgroup) has run 65,535 loop iterations in
// total, all loops together (gallivm's LP_MAX_TGSI_LOOP_ITERATIONS "loop limiter"). So
// each dispatch has a budget of loop iterations (p.budget: below that limit on CPU
// adapters; on GPUs it bounds a dispatch's duration, for display watchdogs), counts the
// worst case of every step before it takes it, and stops when the next step would pass
// the budget. The host dispatches again until every cloud reports all phases done.
// Hand-unrolled loops (scan_strided, scan4) keep the iteration counts down.
//
// The reference is src/engine/src/ops/emd/cpu.rs (bid_phase / resolve_phase /
// assign_phase): the same f32 arithmetic in the same order, the same tie key, the same
// conflict rule (highest bid by u32 atomicMax on the bits of the non-negative f32 bid,
// then lowest bidder index by atomicMin), so the result does not depend on the order in
// which invocations run. Only unassigned points bid; they are kept in a list per cloud
// whose order is irrelevant (each bid depends only on the bidder and the prices).
//
// Per cloud c (element k of cloud c lives at c * n + k):
//   bp[j]       b_j's coordinates in xyz, its price in w (one 16-byte load per target)
//   a2b[i]      target of a_i or NONE;  b2a[j]  owner of b_j or NONE
//   bid[i]      (target, f32 bits of the bid) of a_i's bid this round
//   maxbid[j]   max bid bits on b_j this round (0 = none)
//   winner[j]   lowest bidder index with that max (NONE = none)
//   lists       two lists of n u32 per cloud: the unassigned points of this round / next
//   st[c * ST_WORDS + ...] the cloud's progress (ST_*): zeroed by the host, read and
//               written by invocation 0 only, except ST_NEXT (append cursor)
//
// One round, for the m points of the current list:
// (1) bids: each point scans all b_j: value = -||a_i - b_j|| - price_j, best and second
//     best, bid = price_best + (best - second) + eps, atomicMax. In batches, in uniform
//     control flow: 4 points per lane (one load of b_j for four distances) while more
//     than WG are left, 1 per lane while more than WG / 2 are left, else g = WG /
//     2^ceil(log2(left)) lanes per point, each scanning every g-th target, the partial
//     scans merged in workgroup memory (merge: same result as one sequential scan).
//     A dispatch may stop between two batches: the bids so far stay in bid / maxbid.
// (2) resolve: each point whose bid equals the max takes part in atomicMin on winner;
// (3) assign: the winner of each target evicts the owner (who joins the next list),
//     takes the target, sets price = its bid and resets the target's round state; a
//     loser joins the next list.
// A phase starts with everyone unassigned (prices kept) and ends when the list is empty
// or after max_rounds rounds; ST_LEFT keeps the final phase's leftover count, which the
// host completes (cpu::repair).

// Invocations per workgroup (one workgroup per cloud): 8 on lavapipe, 256 on GPUs.
override WG: u32 = 8;
// Full scans share their loads of b_j through subgroup broadcasts (WG = subgroup size =
// 8, llvmpipe, where a storage load all lanes make costs as much as 8 different ones):
// lane l loads b_{j + l} and share8 gives every lane all 8. share8 and SHARE_AVAILABLE
// come from a part the host appends: part_share8_subgroup.wgsl on devices with
// subgroups, part_share8_none.wgsl (SHARE_AVAILABLE = false, so never shared) elsewhere.
// Sharing changes which lane loads what, not the order of the scan: same results.
override SHARE: bool = false;

const NONE: u32 = 0xffffffffu;
const NEG_BIG: f32 = -3.40282347e+38;

const ST_PHASE: u32 = 0u;  // current phase; == p.phases when the cloud is done
const ST_STARTED: u32 = 1u; // 1: the current phase has started
const ST_M: u32 = 2u;      // size of the current list
const ST_ROUNDS: u32 = 3u; // rounds run in the current phase
const ST_TOTAL: u32 = 4u;  // rounds run in all phases
const ST_PARITY: u32 = 5u; // which of the two lists is current
const ST_LEFT: u32 = 6u;   // points left unassigned when the last phase ended
const ST_NEXT: u32 = 7u;   // append cursor of the next list (during a round)
const ST_BIDPOS: u32 = 8u; // list entries of this round whose bids are placed
const ST_WORDS: u32 = 16u;

struct Params {
    n: u32,          // points per cloud
    clouds: u32,     // B
    max_rounds: u32, // round cap per phase
    phases: u32,     // length of the eps schedule
    budget: u32,     // loop iterations this dispatch may use (per 8-lane chunk)
    zero: u32,       // always 0; stops fma contraction (see dist)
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
@group(0) @binding(10) var<storage, read_write> st: array<atomic<u32>>; // [B, ST_WORDS], zeroed by the host
@group(0) @binding(11) var<storage, read> eps_schedule: array<f32>; // [phases]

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
}
var<workgroup> state: State;
// Partial scans of the cooperative bid batches.
var<workgroup> part_best: array<f32, WG>;
var<workgroup> part_second: array<f32, WG>;
var<workgroup> part_bj: array<u32, WG>;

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

// Best value, second best, argmax of one bidder's scan so far.
struct Scan {
    best: f32,
    second: f32,
    bj: u32,
}

fn consider(s: Scan, i: u32, j: u32, v: f32) -> Scan {
    var r = s;
    if v > r.best || (v == r.best && tie_key(i, j) < tie_key(i, r.bj)) {
        r.second = r.best;
        r.best = v;
        r.bj = j;
    } else if v > r.second {
        r.second = v;
    }
    return r;
}

fn value(pa: vec3<f32>, base: u32, j: u32) -> f32 {
    let q = bp[base + j];
    return -dist(pa, q.xyz) - q.w;
}

// The scan of two disjoint parts of the targets, combined: the same best, second best
// and argmax as one sequential scan (the best is unique by the tie key, which is a
// bijection of j; the second best is the largest of the other values).
fn merge(a: Scan, b: Scan, i: u32) -> Scan {
    if b.best > a.best || (b.best == a.best && tie_key(i, b.bj) < tie_key(i, a.bj)) {
        return Scan(b.best, max(b.second, a.best), b.bj);
    }
    return Scan(a.best, max(a.second, b.best), a.bj);
}

// Scan of targets j0, j0 + g, j0 + 2g, ... < n for bidder i at pa.
fn scan_strided(pa: vec3<f32>, i: u32, base: u32, j0: u32, g: u32) -> Scan {
    let n = p.n;
    var sc = Scan(NEG_BIG, NEG_BIG, 0u);
    var j = j0;
    for (; j + 7u * g < n; j += 8u * g) {
        sc = consider(sc, i, j, value(pa, base, j));
        sc = consider(sc, i, j + g, value(pa, base, j + g));
        sc = consider(sc, i, j + 2u * g, value(pa, base, j + 2u * g));
        sc = consider(sc, i, j + 3u * g, value(pa, base, j + 3u * g));
        sc = consider(sc, i, j + 4u * g, value(pa, base, j + 4u * g));
        sc = consider(sc, i, j + 5u * g, value(pa, base, j + 5u * g));
        sc = consider(sc, i, j + 6u * g, value(pa, base, j + 6u * g));
        sc = consider(sc, i, j + 7u * g, value(pa, base, j + 7u * g));
    }
    for (; j < n; j += g) {
        sc = consider(sc, i, j, value(pa, base, j));
    }
    return sc;
}

// Scan of all targets for bidder i, every lane its own bidder: lane l loads b_{j + l}
// and the broadcasts give every lane all 8 (same order, same result as scan_strided).
fn scan_shared(pa: vec3<f32>, i: u32, base: u32, lane: u32) -> Scan {
    let n = p.n;
    var sc = Scan(NEG_BIG, NEG_BIG, 0u);
    var j = 0u;
    for (; j + 8u <= n; j += 8u) {
        let w = share8(bp[base + j + lane]);
        sc = consider(sc, i, j, -dist(pa, w[0].xyz) - w[0].w);
        sc = consider(sc, i, j + 1u, -dist(pa, w[1].xyz) - w[1].w);
        sc = consider(sc, i, j + 2u, -dist(pa, w[2].xyz) - w[2].w);
        sc = consider(sc, i, j + 3u, -dist(pa, w[3].xyz) - w[3].w);
        sc = consider(sc, i, j + 4u, -dist(pa, w[4].xyz) - w[4].w);
        sc = consider(sc, i, j + 5u, -dist(pa, w[5].xyz) - w[5].w);
        sc = consider(sc, i, j + 6u, -dist(pa, w[6].xyz) - w[6].w);
        sc = consider(sc, i, j + 7u, -dist(pa, w[7].xyz) - w[7].w);
    }
    for (; j < n; j++) {
        sc = consider(sc, i, j, value(pa, base, j));
    }
    return sc;
}

struct Scan4 {
    s0: Scan,
    s1: Scan,
    s2: Scan,
    s3: Scan,
}

// Target j for four bidders: one load of b_j for four distances.
fn scan4(r: Scan4, p0: vec3<f32>, p1: vec3<f32>, p2: vec3<f32>, p3: vec3<f32>, i0: u32, i1: u32, i2: u32, i3: u32, base: u32, j: u32) -> Scan4 {
    return scan4q(r, p0, p1, p2, p3, i0, i1, i2, i3, j, bp[base + j]);
}

// Target j (q = bp[j]) for four bidders.
fn scan4q(r: Scan4, p0: vec3<f32>, p1: vec3<f32>, p2: vec3<f32>, p3: vec3<f32>, i0: u32, i1: u32, i2: u32, i3: u32, j: u32, q: vec4<f32>) -> Scan4 {
    return Scan4(
        consider(r.s0, i0, j, -dist(p0, q.xyz) - q.w),
        consider(r.s1, i1, j, -dist(p1, q.xyz) - q.w),
        consider(r.s2, i2, j, -dist(p2, q.xyz) - q.w),
        consider(r.s3, i3, j, -dist(p3, q.xyz) - q.w),
    );
}

fn point_a(base: u32, i: u32) -> vec3<f32> {
    let k = (base + i) * 3u;
    return vec3<f32>(xa[k], xa[k + 1u], xa[k + 2u]);
}

// Places bidder i's bid from its finished scan.
fn place_bid(base: u32, i: u32, sc: Scan, eps: f32) {
    var second = sc.second;
    if second == NEG_BIG {
        second = sc.best; // n == 1: the increment is eps
    }
    let bidv = bp[base + sc.bj].w + (sc.best - second) + eps;
    let bits = bitcast<u32>(bidv);
    bid[base + i] = vec2<u32>(sc.bj, bits);
    atomicMax(&maxbid[base + sc.bj], bits);
}

// Worst-case loop iterations (per 8-lane chunk) of one batch of the bid pass: 4 bidders
// per lane, 1 per lane, or g lanes per bidder; and of the resolve and assign passes.
fn batch4_cost() -> u32 {
    if SHARE && SHARE_AVAILABLE {
        return p.n / 8u + 12u;
    }
    return p.n / 4u + 12u;
}

fn batch1_cost() -> u32 {
    return p.n / 8u + 16u;
}

fn coop_cost(g: u32) -> u32 {
    return p.n / (8u * g) + 16u + g;
}

fn settle_cost(m: u32) -> u32 {
    return 8u + 2u * ((m + WG - 1u) / WG);
}

fn sweep_cost() -> u32 {
    return 4u + 2u * ((p.n + WG - 1u) / WG);
}

fn save(c: u32) {
    atomicStore(&st[c * ST_WORDS + ST_PHASE], state.phase);
    atomicStore(&st[c * ST_WORDS + ST_STARTED], state.started);
    atomicStore(&st[c * ST_WORDS + ST_M], state.m);
    atomicStore(&st[c * ST_WORDS + ST_ROUNDS], state.rounds);
    atomicStore(&st[c * ST_WORDS + ST_TOTAL], state.total);
    atomicStore(&st[c * ST_WORDS + ST_PARITY], state.parity);
    atomicStore(&st[c * ST_WORDS + ST_LEFT], state.left);
    atomicStore(&st[c * ST_WORDS + ST_BIDPOS], state.bidpos);
}

@compute @workgroup_size(WG)
fn auction(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let c = wid.x + wid.y * nwg.x;
    if c >= p.clouds {
        return; // the whole workgroup leaves together (c is uniform)
    }
    let n = p.n;
    let base = c * n;
    if lid == 0u {
        state.phase = atomicLoad(&st[c * ST_WORDS + ST_PHASE]);
        state.started = atomicLoad(&st[c * ST_WORDS + ST_STARTED]);
        state.m = atomicLoad(&st[c * ST_WORDS + ST_M]);
        state.rounds = atomicLoad(&st[c * ST_WORDS + ST_ROUNDS]);
        state.total = atomicLoad(&st[c * ST_WORDS + ST_TOTAL]);
        state.parity = atomicLoad(&st[c * ST_WORDS + ST_PARITY]);
        state.left = atomicLoad(&st[c * ST_WORDS + ST_LEFT]);
        state.bidpos = atomicLoad(&st[c * ST_WORDS + ST_BIDPOS]);
    }
    var s = workgroupUniformLoad(&state);
    if s.phase >= p.phases {
        return; // done
    }
    var used = 0u;

    // First dispatch: coordinates and zero prices, clean round state.
    if s.phase == 0u && s.started == 0u {
        for (var j = lid; j < n; j += WG) {
            let k = (base + j) * 3u;
            bp[base + j] = vec4<f32>(xb[k], xb[k + 1u], xb[k + 2u], 0.0);
            atomicStore(&maxbid[base + j], 0u);
            atomicStore(&winner[base + j], NONE);
        }
        used += sweep_cost();
    }

    loop {
        if s.phase >= p.phases {
            break;
        }
        if s.started == 0u {
            // Phase start: everyone unassigned (prices kept), the list is 0..n.
            if used + sweep_cost() > p.budget {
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
            storageBarrier();
        }
        if s.m == 0u || s.rounds >= p.max_rounds {
            s.left = s.m;
            s.phase += 1u;
            s.started = 0u;
            used += 2u;
            continue;
        }
        let eps = eps_schedule[s.phase];
        let cur = base * 2u + s.parity * n;
        let nxt = base * 2u + (1u - s.parity) * n;
        let m = s.m;

        // (1) Bids, in batches: 4 list entries per lane while more than WG are left
        // (one load of b_j for four distances), then 1 per lane while more than WG / 2
        // are left, or else g = WG / 2^ceil(log2(left)) lanes per entry, each lane
        // scanning every g-th target, partial scans merged in workgroup memory.
        var stop = false;
        loop {
            if s.bidpos >= m {
                break;
            }
            let rem = m - s.bidpos;
            if rem > WG {
                if used + batch4_cost() > p.budget {
                    stop = true;
                    break;
                }
                used += batch4_cost();
                // Entries past the end (rem < 4 * WG) repeat the last one and bid nothing.
                let k = s.bidpos + lid;
                let last = m - 1u;
                let i0 = lists[cur + k];
                let i1 = lists[cur + min(k + WG, last)];
                let i2 = lists[cur + min(k + 2u * WG, last)];
                let i3 = lists[cur + min(k + 3u * WG, last)];
                let p0 = point_a(base, i0);
                let p1 = point_a(base, i1);
                let p2 = point_a(base, i2);
                let p3 = point_a(base, i3);
                var s0 = Scan(NEG_BIG, NEG_BIG, 0u);
                var s1 = s0;
                var s2 = s0;
                var s3 = s0;
                var j = 0u;
                if SHARE && SHARE_AVAILABLE {
                    // Lane l loads b_{j + l}; the broadcasts give every lane all 8.
                    for (; j + 8u <= n; j += 8u) {
                        let w = share8(bp[base + j + lid]);
                        var r = scan4q(Scan4(s0, s1, s2, s3), p0, p1, p2, p3, i0, i1, i2, i3, j, w[0]);
                        r = scan4q(r, p0, p1, p2, p3, i0, i1, i2, i3, j + 1u, w[1]);
                        r = scan4q(r, p0, p1, p2, p3, i0, i1, i2, i3, j + 2u, w[2]);
                        r = scan4q(r, p0, p1, p2, p3, i0, i1, i2, i3, j + 3u, w[3]);
                        r = scan4q(r, p0, p1, p2, p3, i0, i1, i2, i3, j + 4u, w[4]);
                        r = scan4q(r, p0, p1, p2, p3, i0, i1, i2, i3, j + 5u, w[5]);
                        r = scan4q(r, p0, p1, p2, p3, i0, i1, i2, i3, j + 6u, w[6]);
                        r = scan4q(r, p0, p1, p2, p3, i0, i1, i2, i3, j + 7u, w[7]);
                        s0 = r.s0;
                        s1 = r.s1;
                        s2 = r.s2;
                        s3 = r.s3;
                    }
                }
                // Manually unrolled (a loop would count against llvmpipe's limit).
                for (; j + 4u <= n; j += 4u) {
                    var r = scan4(Scan4(s0, s1, s2, s3), p0, p1, p2, p3, i0, i1, i2, i3, base, j);
                    r = scan4(r, p0, p1, p2, p3, i0, i1, i2, i3, base, j + 1u);
                    r = scan4(r, p0, p1, p2, p3, i0, i1, i2, i3, base, j + 2u);
                    r = scan4(r, p0, p1, p2, p3, i0, i1, i2, i3, base, j + 3u);
                    s0 = r.s0;
                    s1 = r.s1;
                    s2 = r.s2;
                    s3 = r.s3;
                }
                for (; j < n; j++) {
                    let r = scan4(Scan4(s0, s1, s2, s3), p0, p1, p2, p3, i0, i1, i2, i3, base, j);
                    s0 = r.s0;
                    s1 = r.s1;
                    s2 = r.s2;
                    s3 = r.s3;
                }
                place_bid(base, i0, s0, eps);
                if k + WG < m {
                    place_bid(base, i1, s1, eps);
                }
                if k + 2u * WG < m {
                    place_bid(base, i2, s2, eps);
                }
                if k + 3u * WG < m {
                    place_bid(base, i3, s3, eps);
                }
                s.bidpos = min(m, s.bidpos + 4u * WG);
            } else if 2u * rem > WG {
                if used + batch1_cost() > p.budget {
                    stop = true;
                    break;
                }
                used += batch1_cost();
                let k = s.bidpos + lid;
                let i = lists[cur + min(k, m - 1u)];
                var sc: Scan;
                if SHARE && SHARE_AVAILABLE {
                    sc = scan_shared(point_a(base, i), i, base, lid);
                } else {
                    sc = scan_strided(point_a(base, i), i, base, 0u, 1u);
                }
                if k < m {
                    place_bid(base, i, sc, eps);
                }
                s.bidpos += WG;
            } else {
                // rem <= WG / 2, so g >= 2.
                let g = WG >> (32u - countLeadingZeros(rem - 1u));
                if used + coop_cost(g) > p.budget {
                    stop = true;
                    break;
                }
                used += coop_cost(g);
                let slot = lid / g;
                let lane = lid % g;
                let i = lists[cur + s.bidpos + min(slot, rem - 1u)];
                let sc = scan_strided(point_a(base, i), i, base, lane, g);
                part_best[lid] = sc.best;
                part_second[lid] = sc.second;
                part_bj[lid] = sc.bj;
                workgroupBarrier();
                // Merge in two levels: groups of up to 8 lanes, then the group results.
                let leaf = min(g, 8u);
                if lane % leaf == 0u {
                    var acc = sc;
                    for (var q = 1u; q < leaf; q++) {
                        acc = merge(acc, Scan(part_best[lid + q], part_second[lid + q], part_bj[lid + q]), i);
                    }
                    if g > 8u {
                        part_best[lid] = acc.best; // only this lane reads its own slot
                        part_second[lid] = acc.second;
                        part_bj[lid] = acc.bj;
                    } else if slot < rem {
                        place_bid(base, i, acc, eps);
                    }
                }
                if g > 8u {
                    workgroupBarrier();
                    if slot < rem && lane == 0u {
                        var acc = Scan(part_best[lid], part_second[lid], part_bj[lid]);
                        for (var q = 8u; q < g; q += 8u) {
                            acc = merge(acc, Scan(part_best[lid + q], part_second[lid + q], part_bj[lid + q]), i);
                        }
                        place_bid(base, i, acc, eps);
                    }
                }
                workgroupBarrier();
                s.bidpos = m;
            }
        }
        if stop {
            break;
        }
        if used + settle_cost(m) > p.budget {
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
        for (var k = lid; k < m; k += WG) {
            let i = lists[cur + k];
            let bd = bid[base + i];
            let t = base + bd.x;
            if atomicLoad(&winner[t]) == i {
                let prev = b2a[t];
                if prev != NONE {
                    a2b[base + prev] = NONE;
                    lists[nxt + atomicAdd(&st[c * ST_WORDS + ST_NEXT], 1u)] = prev;
                }
                b2a[t] = i;
                a2b[base + i] = bd.x;
                bp[t].w = bitcast<f32>(bd.y);
                atomicStore(&winner[t], NONE);
                atomicStore(&maxbid[t], 0u);
            } else {
                lists[nxt + atomicAdd(&st[c * ST_WORDS + ST_NEXT], 1u)] = i;
            }
        }
        storageBarrier();
        if lid == 0u {
            state.m = atomicExchange(&st[c * ST_WORDS + ST_NEXT], 0u);
        }
        s.m = workgroupUniformLoad(&state.m);
        s.parity = 1u - s.parity;
        s.bidpos = 0u;
        s.rounds += 1u;
        s.total += 1u;
    }
    if lid == 0u {
        state = s;
        save(c);
    }
}
