// C[M, N] = op(A) op(B) (+ bias[N]) (then ReLU), row-major f32, for CPU adapters with
// 8-wide subgroups (llvmpipe). The general kernel is matmul.wgsl; this one needs
// K % 4 == 0, N % 4 == 0 and, with TA, M % 4 == 0 (ops/matmul.rs checks).
//
// A workgroup is one subgroup of 8 invocations and owns an (8 RB) x (32 TQ) block of C:
// every invocation holds all 8 RB rows of its own 4 TQ columns. Why this shape: on llvmpipe every
// storage-buffer load is a loop over the 8 lanes, so a value all lanes need costs as
// much as 8 different ones. Here each lane loads a different eighth of the block's A
// (2 vec4 per 4 k) and subgroupBroadcast hands every row to all lanes from registers,
// which costs one vector shuffle. B, which differs per lane, comes from the storage
// buffer or, with UBO, from a uniform copy (bu0 .. bu3): uniform loads are plain
// gathers, without the per-lane loop. ops/matmul.rs copies B there when it fits in
// 256 KiB, as UB chunks of 4096 vec4, and the loop over K runs once per chunk, with that
// chunk's binding fixed (kloop; see part_uniform_chunks.wgsl for why). [K, N]: a chunk is 4096 / (N / 4) whole rows of B, a range of K; TB
// ([N, K]): a chunk is a range of columns, and a workgroup's columns lie in one
// (ops/matmul.rs checks).
//
// Rows and columns past the edge are clamped on load and skipped on store.

struct Params {
    m: u32,
    n: u32,
    k: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
// A private copy of the parameters, made once per invocation (load_params, first in every
// entry point, as in emd_auction.wgsl): on llvmpipe `p` is a storage buffer, and every read
// of it is a load looped over the lanes (inside a loop: once per trip).
var<private> q: Params;

fn load_params() {
    q = p;
}

@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(5) var<storage, read> a4: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read> b4: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read_write> c4: array<vec4<f32>>;

override TA: bool = false;
override TB: bool = false;
override BIAS: bool = false;
override RELU: bool = false;
// vec4 column groups per invocation: 1 or 2.
override TQ: u32 = 2u;
// Blocks of 8 rows per workgroup: 2 or 4.
override RB: u32 = 2u;
// Read B from the uniform copy instead of `b4`, in UB chunks (1 to 4).
override UBO: bool = false;
override UB: u32 = 1u;

// The uniform copy of B (bu0 .. bu3, uniform_b4): from part_uniform_chunks.wgsl, which
// the host appends, as it does part_fma8.wgsl (fma_row, fma8).

// B's vec4 i (in chunk c of the uniform copy with UBO).
fn load_b4(c: u32, i: u32) -> vec4<f32> {
    if UBO {
        return uniform_b4(c, i);
    }
    return b4[i];
}

// B at 4 consecutive k from 4 kq for one vec4 column group, whose offset at kq = 0 is
// `base` ([K, N]: the group's index; TB, [N, K]: its first column's row index).
// [j] = row 4 kq + j. (Bases are computed once, before the loop.)
fn load_b(c: u32, kq: u32, base: u32) -> array<vec4<f32>, 4> {
    var bt: array<vec4<f32>, 4>;
    if TB {
        // One vec4 holds 4 k of one column; transpose 4 columns.
        let kq4 = q.k / 4u;
        let u0 = load_b4(c, base + kq);
        let u1 = load_b4(c, base + kq4 + kq);
        let u2 = load_b4(c, base + 2u * kq4 + kq);
        let u3 = load_b4(c, base + 3u * kq4 + kq);
        bt[0] = vec4<f32>(u0.x, u1.x, u2.x, u3.x);
        bt[1] = vec4<f32>(u0.y, u1.y, u2.y, u3.y);
        bt[2] = vec4<f32>(u0.z, u1.z, u2.z, u3.z);
        bt[3] = vec4<f32>(u0.w, u1.w, u2.w, u3.w);
    } else {
        let n4 = q.n / 4u;
        let o = base + kq * 4u * n4;
        bt[0] = load_b4(c, o);
        bt[1] = load_b4(c, o + n4);
        bt[2] = load_b4(c, o + 2u * n4);
        bt[3] = load_b4(c, o + 3u * n4);
    }
    return bt;
}

fn b_base(cq: u32) -> u32 {
    if TB {
        return cq * 4u * (q.k / 4u);
    }
    return cq;
}

// share8 (every lane's value of v, from registers): from part_share8_subgroup.wgsl,
// which the host appends.

// The vec4 of A this lane loads for rows 8 h .. 8 h + 8 of the block, at kq = 0.
fn a_base(h: u32, row0: u32, lane: u32) -> u32 {
    if TA {
        // Stored [K, M]: lane 4 j + i loads rows 8 h + 4 j .. + 4 at k = 4 kq + i.
        let m4 = q.m / 4u;
        return (lane % 4u) * m4 + min(row0 / 4u + 2u * h + lane / 4u, m4 - 1u);
    }
    // Stored [M, K]: lane l loads 4 k of row 8 h + l.
    return min(row0 + 8u * h + lane, q.m - 1u) * (q.k / 4u);
}

// Rows 8 h .. 8 h + 8 of the block at 4 k from 4 kq: [r] = vec4 over k.
fn load_rows(kq: u32, base: u32) -> array<vec4<f32>, 8> {
    if TA {
        // Row 4 j + c gathers component c from lanes 4 j .. 4 j + 4.
        let w = share8(a4[base + kq * q.m]);
        var x: array<vec4<f32>, 8>;
        x[0] = vec4<f32>(w[0].x, w[1].x, w[2].x, w[3].x);
        x[1] = vec4<f32>(w[0].y, w[1].y, w[2].y, w[3].y);
        x[2] = vec4<f32>(w[0].z, w[1].z, w[2].z, w[3].z);
        x[3] = vec4<f32>(w[0].w, w[1].w, w[2].w, w[3].w);
        x[4] = vec4<f32>(w[4].x, w[5].x, w[6].x, w[7].x);
        x[5] = vec4<f32>(w[4].y, w[5].y, w[6].y, w[7].y);
        x[6] = vec4<f32>(w[4].z, w[5].z, w[6].z, w[7].z);
        x[7] = vec4<f32>(w[4].w, w[5].w, w[6].w, w[7].w);
        return x;
    }
    return share8(a4[base + kq]);
}

fn bias4(cq: u32) -> vec4<f32> {
    if !BIAS {
        return vec4<f32>(0.0);
    }
    let c = cq * 4u;
    return vec4<f32>(bias[c], bias[c + 1u], bias[c + 2u], bias[c + 3u]);
}

fn store_row(row: u32, cq: u32, v0_: vec4<f32>, v1_: vec4<f32>, live0: bool, live1: bool) {
    if row >= q.m {
        return;
    }
    var v0 = v0_;
    var v1 = v1_;
    if RELU {
        v0 = max(v0, vec4<f32>(0.0));
        v1 = max(v1, vec4<f32>(0.0));
    }
    let o = row * (q.n / 4u) + cq;
    if live0 {
        c4[o] = v0;
    }
    if TQ > 1u && live1 {
        c4[o + 1u] = v1;
    }
}

// Written out rather than looped so that acc is only ever indexed by constants.
fn store8(acc: array<vec4<f32>, 16>, row: u32, cq: u32, live0: bool, live1: bool, b0: vec4<f32>, b1: vec4<f32>) {
    store_row(row, cq, acc[0] + b0, acc[1] + b1, live0, live1);
    store_row(row + 1u, cq, acc[2] + b0, acc[3] + b1, live0, live1);
    store_row(row + 2u, cq, acc[4] + b0, acc[5] + b1, live0, live1);
    store_row(row + 3u, cq, acc[6] + b0, acc[7] + b1, live0, live1);
    store_row(row + 4u, cq, acc[8] + b0, acc[9] + b1, live0, live1);
    store_row(row + 5u, cq, acc[10] + b0, acc[11] + b1, live0, live1);
    store_row(row + 6u, cq, acc[12] + b0, acc[13] + b1, live0, live1);
    store_row(row + 7u, cq, acc[14] + b0, acc[15] + b1, live0, live1);
}

// The block's accumulators (8 rows each) and what the K loops read; set by matmul_sg.
var<private> acc0: array<vec4<f32>, 16>;
var<private> acc1: array<vec4<f32>, 16>;
var<private> acc2: array<vec4<f32>, 16>;
var<private> acc3: array<vec4<f32>, 16>;
var<private> ab: array<u32, 4>;
var<private> bb0: u32;
var<private> bb1: u32;

// The product over kq in [lo, hi), reading B from chunk c (a constant).
fn kloop(c: u32, lo: u32, hi: u32) {
    // Uniform trip count: subgroupBroadcast needs all 8 lanes.
    for (var kq = lo; kq < hi; kq++) {
        let b0 = load_b(c, kq, bb0);
        var b1 = b0;
        if TQ > 1u {
            b1 = load_b(c, kq, bb1);
        }
        acc0 = fma8(acc0, load_rows(kq, ab[0]), b0, b1);
        acc1 = fma8(acc1, load_rows(kq, ab[1]), b0, b1);
        if RB > 2u {
            acc2 = fma8(acc2, load_rows(kq, ab[2]), b0, b1);
            acc3 = fma8(acc3, load_rows(kq, ab[3]), b0, b1);
        }
    }
}

// kq range of chunk c: [K, N], the rows of B it holds; TB, all of K if this
// workgroup's columns (from column group cq0) are in it, else none.
fn chunk_range(c: u32, cq0: u32) -> vec2<u32> {
    let k4 = q.k / 4u;
    if !UBO || UB == 1u {
        return vec2<u32>(0u, k4);
    }
    if TB {
        return select(vec2<u32>(0u), vec2<u32>(0u, k4), b_base(cq0) / 4096u == c);
    }
    return uniform_rows(c, k4, q.n / 4u);
}

@compute @workgroup_size(8)
fn matmul_sg(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    load_params();
    // Workgroups: x over column blocks, y (and z past 65,535) over row blocks.
    let lane = lid.x;
    let row0 = (wid.y + wid.z * nwg.y) * 8u * RB;
    let n4 = q.n / 4u;
    let cq = (wid.x * 8u + lane) * TQ;
    // Columns past the edge load the last column group (and are not stored).
    let cq0 = min(cq, n4 - 1u);
    let cq1 = min(cq + 1u, n4 - 1u);
    ab = array<u32, 4>(a_base(0u, row0, lane), a_base(1u, row0, lane), a_base(2u, row0, lane), a_base(3u, row0, lane));
    bb0 = b_base(cq0);
    bb1 = b_base(cq1);
    // One loop per chunk of B (see the top); with one chunk (or B in storage), one loop.
    let first = wid.x * 8u * TQ;
    let r0 = chunk_range(0u, first);
    kloop(0u, r0.x, r0.y);
    if UBO && UB > 1u {
        let r1 = chunk_range(1u, first);
        kloop(1u, r1.x, r1.y);
    }
    if UBO && UB > 2u {
        let r2 = chunk_range(2u, first);
        kloop(2u, r2.x, r2.y);
    }
    if UBO && UB > 3u {
        let r3 = chunk_range(3u, first);
        kloop(3u, r3.x, r3.y);
    }
    let live0 = cq < n4;
    let live1 = cq + 1u < n4;
    let bias0 = bias4(cq0);
    let bias1 = bias4(cq1);
    store8(acc0, row0, cq, live0, live1, bias0, bias1);
    store8(acc1, row0 + 8u, cq, live0, live1, bias0, bias1);
    if RB > 2u {
        store8(acc2, row0 + 16u, cq, live0, live1, bias0, bias1);
        store8(acc3, row0 + 24u, cq, live0, live1, bias0, bias1);
    }
}
