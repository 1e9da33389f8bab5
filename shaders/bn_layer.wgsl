// The hidden layer of the translators, critics and branch heads, fused (ops:
// src/engine/src/ops/bn_layer.rs): y = dropout(relu(gamma * n + beta)), n = (z - mean)
// * inverseSqrt(var + eps), z = x W + b, with the batch's own statistics (BATCH) or
// stored ones, and its first and second backward.
//
// Parallel plan: an invocation owns TQ vec4 groups of output columns for every row, a
// workgroup WG of them side by side, so the statistics of its columns (sums over all
// rows) are its own: no atomics, no barriers, a fixed summation order. On llvmpipe WG is
// one 8-wide subgroup and the rows of x are shared as in matmul_sg.wgsl: each lane loads
// a different row, subgroup broadcasts hand every lane all eight (share8, from the part
// appended; SHARE), each broadcast feeds two column groups (TQ = 2), and W comes from a
// uniform copy (UBO; measured on llvmpipe at 128 x 256 -> 256: the whole forward 2.7 ms
// with TQ = 1 and W from storage, 1.4-1.6 ms with both; matmul_sg alone 2.5 -> 1.0 ms).
// Elsewhere every lane loads the rows itself (the same addresses across lanes: broadcast
// loads on GPUs).
//
// forward:   z = x W + b (8 RB rows at a time, 4 k a step), written to zout; the column
//            sums; then (BATCH) the variance about the mean in a second pass over z;
//            then y. With BATCH the statistics (mean, biased variance) are written to
//            stats; otherwise they are read from it.
// backward:  from dy: gh = dy * dropout mask * relu mask; the sums of gh and gh n;
//            dz = inv gamma (gh - mean(gh) - n mean(gh n)) (stored statistics: inv gamma
//            gh); and dgamma, dbeta, db = sum dz.
// backward2: the adjoint of backward's dz (gg) to dy, z and gamma (beta only moves the
//            relu mask: no gradient); see ops/bn_layer.rs for the algebra. BATCH only.
// running:   the running averages moved toward the batch statistics (one workgroup).

struct Params {
    rows: u32,
    k: u32,     // inputs (forward)
    n: u32,     // outputs
    p_drop: f32,
    eps: f32,
    cap: f32,      // running: 1 / momentum
    unbiased: f32, // running: rows / (rows - 1)
    // Last, past the words LOGAN_PROFILE=shapes keys on: it changes at every step.
    seed: u32, // dropout
}

@group(0) @binding(0) var<uniform> p: Params;
// A private copy of the parameters, made once per invocation (load_params, first in every
// entry point, as in emd_auction.wgsl): on llvmpipe `p` is a storage buffer, and every read
// of it is a load looped over the lanes (inside a loop: once per trip).
var<private> q: Params;

fn load_params() {
    q = p;
}

// forward
@group(0) @binding(1) var<storage, read> x4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> w4: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> bias4: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read_write> y4: array<vec4<f32>>;
@group(0) @binding(18) var<storage, read_write> zout4: array<vec4<f32>>;
// every pass
@group(0) @binding(4) var<storage, read> gamma4: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> beta4: array<vec4<f32>>;
// [mean | var], n values each.
@group(0) @binding(6) var<storage, read_write> stats4: array<vec4<f32>>;
// backward, backward2
@group(0) @binding(19) var<storage, read> dy4: array<vec4<f32>>;
@group(0) @binding(20) var<storage, read> z4: array<vec4<f32>>;
@group(0) @binding(21) var<storage, read_write> dz4: array<vec4<f32>>;
// [dgamma | dbeta | db]
@group(0) @binding(12) var<storage, read_write> dsum4: array<vec4<f32>>;
@group(0) @binding(13) var<storage, read> gg4: array<vec4<f32>>;
// [d dy (rows x n) | d z (rows x n) | d gamma (n)]
@group(0) @binding(14) var<storage, read_write> out2: array<vec4<f32>>;
// running
@group(0) @binding(15) var<storage, read_write> run_mean: array<f32>;
@group(0) @binding(16) var<storage, read_write> run_var: array<f32>;
@group(0) @binding(17) var<storage, read_write> seen: array<f32>;

override WG: u32 = 8u;
// Share loads of x through subgroup broadcasts (needs WG = 8 = the subgroup size).
override SHARE: bool = false;
// Normalise by the batch's statistics (else by those in stats).
override BATCH: bool = true;
// Blocks of 8 rows the forward's product holds at once: 2 or 4 (fewer loads of W).
override RB: u32 = 2u;
// vec4 column groups per invocation in the forward: 1 or 2 (one broadcast of x feeds
// twice the FMAs).
override TQ: u32 = 1u;
// The forward reads W from the uniform copy (part_uniform_chunks.wgsl, bindings 8 ..
// 11), in UB chunks (1 to 4) of whole rows, instead of from w4.
override UBO: bool = false;
override UB: u32 = 1u;
override DROPOUT: bool = false;

// share8 (every lane's value, from registers) and SHARE_AVAILABLE: from the part
// appended by the host.

// Stateless hash (PCG-style), the same as elementwise.wgsl's dropout: a mask is a pure
// function of (seed, element index).
fn hash(v: u32) -> u32 {
    var s = v * 747796405u + 2891336453u;
    let w = ((s >> ((s >> 28u) + 4u)) ^ s) * 277803737u;
    return (w >> 22u) ^ w;
}

// Dropout's factor for the 4 elements from flat index i: 1 / (1 - p) kept, 0 dropped.
fn keep4(i: u32, hs: u32) -> vec4<f32> {
    if !DROPOUT {
        return vec4<f32>(1.0);
    }
    var k: vec4<f32>;
    let s = 1.0 / (1.0 - q.p_drop);
    k.x = select(0.0, 1.0, f32(hash(i ^ hs) >> 8u) / 16777216.0 >= q.p_drop);
    k.y = select(0.0, 1.0, f32(hash((i + 1u) ^ hs) >> 8u) / 16777216.0 >= q.p_drop);
    k.z = select(0.0, 1.0, f32(hash((i + 2u) ^ hs) >> 8u) / 16777216.0 >= q.p_drop);
    k.w = select(0.0, 1.0, f32(hash((i + 3u) ^ hs) >> 8u) / 16777216.0 >= q.p_drop);
    return k * s;
}

// The dropout of relu(a): y = relu(a) / (1 - p) where kept (elementwise.wgsl divides).
fn dropped(h: vec4<f32>, keep: vec4<f32>) -> vec4<f32> {
    if !DROPOUT {
        return h;
    }
    return select(vec4<f32>(0.0), h / (1.0 - q.p_drop), keep > vec4<f32>(0.0));
}

// ---------------------------------------------------------------------------------
// forward

// Rows r0 .. r0 + 8 of x at k = 4 kq .. 4 kq + 4 (rows past the end repeat the last).
fn load_rows(kq: u32, r0: u32, lane: u32) -> array<vec4<f32>, 8> {
    let k4 = q.k / 4u;
    let last = q.rows - 1u;
    if SHARE_AVAILABLE && SHARE {
        return share8(x4[min(r0 + lane, last) * k4 + kq]);
    }
    var w: array<vec4<f32>, 8>;
    w[0] = x4[min(r0, last) * k4 + kq];
    w[1] = x4[min(r0 + 1u, last) * k4 + kq];
    w[2] = x4[min(r0 + 2u, last) * k4 + kq];
    w[3] = x4[min(r0 + 3u, last) * k4 + kq];
    w[4] = x4[min(r0 + 4u, last) * k4 + kq];
    w[5] = x4[min(r0 + 5u, last) * k4 + kq];
    w[6] = x4[min(r0 + 6u, last) * k4 + kq];
    w[7] = x4[min(r0 + 7u, last) * k4 + kq];
    return w;
}

// W's vec4 i: from chunk c of the uniform copy (UBO) or from storage.
fn load_w4(c: u32, i: u32) -> vec4<f32> {
    if UNIFORM_AVAILABLE && UBO {
        return uniform_b4(c, i);
    }
    return w4[i];
}

// W at k = 4 kq .. 4 kq + 4 for column group cq: [j] = row 4 kq + j.
fn load_w(c: u32, kq: u32, cq: u32) -> array<vec4<f32>, 4> {
    let n4 = q.n / 4u;
    let o = 4u * kq * n4 + cq;
    return array<vec4<f32>, 4>(load_w4(c, o), load_w4(c, o + n4), load_w4(c, o + 2u * n4), load_w4(c, o + 3u * n4));
}

// The product's accumulators for the 8 RB rows in hand (8 each; [2 r + t]: row r, the
// invocation's column group t), set by forward and kloop.
var<private> acc0: array<vec4<f32>, 16>;
var<private> acc1: array<vec4<f32>, 16>;
var<private> acc2: array<vec4<f32>, 16>;
var<private> acc3: array<vec4<f32>, 16>;

// The product for rows r0 .. r0 + 8 RB over kq in [lo, hi), W from chunk c (a constant
// at every call; see part_uniform_chunks.wgsl). The trip count is the same in every lane
// (subgroup broadcasts need all 8).
fn kloop(c: u32, lo: u32, hi: u32, r0: u32, lane: u32, cq0: u32, cq1: u32) {
    for (var kq = lo; kq < hi; kq++) {
        let b0 = load_w(c, kq, cq0);
        var b1 = b0;
        if TQ > 1u {
            b1 = load_w(c, kq, cq1);
        }
        acc0 = fma8(acc0, load_rows(kq, r0, lane), b0, b1);
        acc1 = fma8(acc1, load_rows(kq, r0 + 8u, lane), b0, b1);
        if RB > 2u {
            acc2 = fma8(acc2, load_rows(kq, r0 + 16u, lane), b0, b1);
            acc3 = fma8(acc3, load_rows(kq, r0 + 24u, lane), b0, b1);
        }
    }
}

// The kq range of W's rows in chunk c (uniform_rows; all of K in one chunk).
fn chunk_range(c: u32) -> vec2<u32> {
    let k4 = q.k / 4u;
    if !UBO || UB == 1u {
        return vec2<u32>(0u, k4);
    }
    return uniform_rows(c, k4, q.n / 4u);
}

// Stores z for rows r0 .. r0 + 8 (those that exist) of column group t (cq) and returns
// their sum.
fn store8(acc: array<vec4<f32>, 16>, t: u32, r0: u32, cq: u32, live: bool, b: vec4<f32>) -> vec4<f32> {
    let n4 = q.n / 4u;
    var sum = vec4<f32>(0.0);
    for (var j = 0u; j < 8u; j++) {
        let r = r0 + j;
        var v: vec4<f32>;
        // acc[2 j + t], indexed by constants only.
        switch 2u * j + t {
            case 0u: { v = acc[0]; }
            case 1u: { v = acc[1]; }
            case 2u: { v = acc[2]; }
            case 3u: { v = acc[3]; }
            case 4u: { v = acc[4]; }
            case 5u: { v = acc[5]; }
            case 6u: { v = acc[6]; }
            case 7u: { v = acc[7]; }
            case 8u: { v = acc[8]; }
            case 9u: { v = acc[9]; }
            case 10u: { v = acc[10]; }
            case 11u: { v = acc[11]; }
            case 12u: { v = acc[12]; }
            case 13u: { v = acc[13]; }
            case 14u: { v = acc[14]; }
            default: { v = acc[15]; }
        }
        v += b;
        if r < q.rows {
            if live {
                zout4[r * n4 + cq] = v;
            }
            sum += v;
        }
    }
    return sum;
}

// Column group t's z of the 8 RB rows in hand, stored; returns sum plus their sums, each
// 8-row block's added in turn (the order the statistics have always had: the same bits).
fn store_block(sum_in: vec4<f32>, t: u32, r0: u32, cq: u32, live: bool, b: vec4<f32>) -> vec4<f32> {
    var sum = sum_in + store8(acc0, t, r0, cq, live, b);
    sum += store8(acc1, t, r0 + 8u, cq, live, b);
    if RB > 2u {
        sum += store8(acc2, t, r0 + 16u, cq, live, b);
        sum += store8(acc3, t, r0 + 24u, cq, live, b);
    }
    return sum;
}

// Column group cq once its z is stored (sum: the sum of its z): the statistics, then y.
fn normalise(cq: u32, sum: vec4<f32>) {
    let n4 = q.n / 4u;
    var mean: vec4<f32>;
    var variance: vec4<f32>;
    let inv_rows = 1.0 / f32(q.rows);
    if BATCH {
        mean = sum * inv_rows;
        var sq = vec4<f32>(0.0);
        for (var r = 0u; r < q.rows; r++) {
            let d = zout4[r * n4 + cq] - mean;
            sq += d * d;
        }
        variance = sq * inv_rows;
        stats4[cq] = mean;
        stats4[n4 + cq] = variance;
    } else {
        mean = stats4[cq];
        variance = stats4[n4 + cq];
    }
    let inv = inverseSqrt(variance + q.eps);
    let g = gamma4[cq];
    let be = beta4[cq];
    let hs = hash(q.seed);
    for (var r = 0u; r < q.rows; r++) {
        let o = r * n4 + cq;
        let n = (zout4[o] - mean) * inv;
        let h = max(n * g + be, vec4<f32>(0.0));
        y4[o] = dropped(h, keep4(o * 4u, hs));
    }
}

@compute @workgroup_size(WG)
fn forward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    load_params();
    let lane = lid.x;
    let n4 = q.n / 4u;
    let cq = (wid.x * WG + lane) * TQ;
    // Lanes past the last column group compute a copy of it (subgroup broadcasts need
    // every lane in the same loops) and store nothing.
    let live0 = cq < n4;
    let live1 = TQ > 1u && cq + 1u < n4;
    let cq0 = min(cq, n4 - 1u);
    let cq1 = min(cq + 1u, n4 - 1u);
    let bias0 = bias4[cq0];
    let bias1 = bias4[cq1];
    var sum0 = vec4<f32>(0.0);
    var sum1 = vec4<f32>(0.0);
    for (var r0 = 0u; r0 < q.rows; r0 += 8u * RB) {
        acc0 = array<vec4<f32>, 16>();
        acc1 = array<vec4<f32>, 16>();
        acc2 = array<vec4<f32>, 16>();
        acc3 = array<vec4<f32>, 16>();
        // One loop per chunk of W (with one chunk, or W in storage, one loop); the
        // conditions are overrides, so no branch is left.
        let k0 = chunk_range(0u);
        kloop(0u, k0.x, k0.y, r0, lane, cq0, cq1);
        if UBO && UB > 1u {
            let k1 = chunk_range(1u);
            kloop(1u, k1.x, k1.y, r0, lane, cq0, cq1);
        }
        if UBO && UB > 2u {
            let k2 = chunk_range(2u);
            kloop(2u, k2.x, k2.y, r0, lane, cq0, cq1);
        }
        if UBO && UB > 3u {
            let k3 = chunk_range(3u);
            kloop(3u, k3.x, k3.y, r0, lane, cq0, cq1);
        }
        sum0 = store_block(sum0, 0u, r0, cq0, live0, bias0);
        if TQ > 1u {
            sum1 = store_block(sum1, 1u, r0, cq1, live1, bias1);
        }
    }
    if live0 {
        normalise(cq0, sum0);
    }
    if live1 {
        normalise(cq1, sum1);
    }
}

// ---------------------------------------------------------------------------------
// backward

struct Column {
    mean: vec4<f32>,
    inv: vec4<f32>,
    gamma: vec4<f32>,
    beta: vec4<f32>,
}

fn column(cq: u32) -> Column {
    let n4 = q.n / 4u;
    var c: Column;
    c.mean = stats4[cq];
    c.inv = inverseSqrt(stats4[n4 + cq] + q.eps);
    c.gamma = gamma4[cq];
    c.beta = beta4[cq];
    return c;
}

// dy * dropout factor * relu mask at flat vec4 index o, with n there.
fn grad_h(o: u32, n: vec4<f32>, c: Column, hs: u32) -> vec4<f32> {
    let a = n * c.gamma + c.beta;
    let mask = select(vec4<f32>(0.0), vec4<f32>(1.0), a > vec4<f32>(0.0));
    return dy4[o] * keep4(o * 4u, hs) * mask;
}

@compute @workgroup_size(WG)
fn backward(@builtin(global_invocation_id) gid: vec3<u32>) {
    load_params();
    let n4 = q.n / 4u;
    let cq = gid.x;
    if cq >= n4 {
        return;
    }
    let c = column(cq);
    let hs = hash(q.seed);
    let inv_rows = 1.0 / f32(q.rows);
    var s_gh = vec4<f32>(0.0);
    var s_ghn = vec4<f32>(0.0);
    for (var r = 0u; r < q.rows; r++) {
        let o = r * n4 + cq;
        let n = (z4[o] - c.mean) * c.inv;
        let gh = grad_h(o, n, c, hs);
        s_gh += gh;
        s_ghn += gh * n;
    }
    let m_gh = s_gh * inv_rows;
    let m_ghn = s_ghn * inv_rows;
    var s_dz = vec4<f32>(0.0);
    for (var r = 0u; r < q.rows; r++) {
        let o = r * n4 + cq;
        let n = (z4[o] - c.mean) * c.inv;
        let gh = grad_h(o, n, c, hs);
        var dz: vec4<f32>;
        if BATCH {
            dz = c.inv * c.gamma * (gh - m_gh - n * m_ghn);
        } else {
            dz = c.inv * c.gamma * gh;
        }
        dz4[o] = dz;
        s_dz += dz;
    }
    dsum4[cq] = s_ghn;
    dsum4[n4 + cq] = s_gh;
    dsum4[2u * n4 + cq] = s_dz;
}

@compute @workgroup_size(WG)
fn backward2(@builtin(global_invocation_id) gid: vec3<u32>) {
    load_params();
    let n4 = q.n / 4u;
    let cq = gid.x;
    if cq >= n4 {
        return;
    }
    let c = column(cq);
    let hs = hash(q.seed);
    let rows = f32(q.rows);
    // Pass 1: S1 = sum gh, S2 = sum gh n, T = sum gg n, SG = sum gg, Q = sum gg gh.
    var s1 = vec4<f32>(0.0);
    var s2 = vec4<f32>(0.0);
    var t = vec4<f32>(0.0);
    var sg = vec4<f32>(0.0);
    var qgh = vec4<f32>(0.0);
    for (var r = 0u; r < q.rows; r++) {
        let o = r * n4 + cq;
        let n = (z4[o] - c.mean) * c.inv;
        let gh = grad_h(o, n, c, hs);
        let gg = gg4[o];
        s1 += gh;
        s2 += gh * n;
        t += gg * n;
        sg += gg;
        qgh += gg * gh;
    }
    // sum gg u, u = gh - S1 / R - n S2 / R (dz = inv gamma u).
    let sgu = qgh - s1 * sg / rows - s2 * t / rows;
    let dgamma = c.inv * sgu;
    let dinv = c.gamma * sgu;
    // n-hat = -gamma inv (gh T + S2 gg) / R; its sum and its sum against n, in closed form.
    let gi = c.gamma * c.inv;
    let s_nhat = -gi * (t * s1 + s2 * sg) / rows;
    let s_nhat_n = -2.0 * gi * s2 * t / rows;
    let rn4 = q.rows * n4;
    for (var r = 0u; r < q.rows; r++) {
        let o = r * n4 + cq;
        let n = (z4[o] - c.mean) * c.inv;
        let a = n * c.gamma + c.beta;
        let mask = select(vec4<f32>(0.0), vec4<f32>(1.0), a > vec4<f32>(0.0));
        let keep = keep4(o * 4u, hs);
        let gh = dy4[o] * keep * mask;
        let gg = gg4[o];
        // d dy = D M inv gamma P(gg), P(v) = v - mean(v) - n mean(v n).
        out2[o] = keep * mask * gi * (gg - sg / rows - n * t / rows);
        let nhat = -gi * (gh * t + s2 * gg) / rows;
        // d z: the batch-norm backward of n-hat, plus inv's own use (d inv / d z = -inv^2 n / R).
        out2[rn4 + o] = c.inv * (nhat - s_nhat / rows - n * s_nhat_n / rows) - dinv * c.inv * c.inv * n / rows;
    }
    out2[2u * rn4 + cq] = dgamma;
}

// ---------------------------------------------------------------------------------
// running averages: m = 1 / min(seen + 1, 1 / momentum); running += (batch - running) m,
// the variance unbiased. One workgroup, so that `seen` moves once, after every column
// has read it.

@compute @workgroup_size(64)
fn running(@builtin(local_invocation_id) lid: vec3<u32>) {
    load_params();
    let s1 = seen[0] + 1.0;
    let capped = q.cap - max(q.cap - s1, 0.0);
    let m = 1.0 / capped;
    let n4 = q.n / 4u;
    // A uniform trip count, so the barrier below is in uniform control flow.
    for (var i = 0u; i < (q.n + 63u) / 64u; i++) {
        let c = i * 64u + lid.x;
        if c < q.n {
            let cq = c / 4u;
            let mean = stats4[cq][c % 4u];
            let variance = stats4[n4 + cq][c % 4u];
            run_mean[c] = run_mean[c] + (mean - run_mean[c]) * m;
            run_var[c] = run_var[c] + (q.unbiased * variance - run_var[c]) * m;
        }
    }
    storageBarrier();
    if lid.x == 0u {
        seen[0] = s1;
    }
}
