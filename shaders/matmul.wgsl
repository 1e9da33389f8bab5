// C[M, N] = op(A) op(B) (+ bias[N]) (then ReLU), row-major f32.
// op(A) is A [M, K] or, with TA, A^T for A stored [K, M]; likewise B [K, N] or [N, K].
//
// Each invocation owns a TM x (4 TQ) block of C in registers (TM = 4, 8, 12 or 16 rows,
// TQ = 1 or 2 vec4 column groups): per step of 4 k it loads TM vec4 of A and 4 TQ vec4 of
// B and does 16 TM TQ FMAs. WG invocations of a workgroup sit side by side along the
// columns (or, with LANES_ON_ROWS, along the rows, for narrow outputs).
//
// Why this shape (llvmpipe, where it was tuned): every storage-buffer load is emulated lane
// by lane, so a loaded element costs about as much as 8 to 10 vector FMAs; big register
// blocks and vec4 loads are all that pays, shared memory and barriers do not. The host
// picks smaller blocks and wider workgroups for real GPUs (ops/matmul.rs).
//
// The hot loop has no branches: row and column indices are clamped into the matrices
// (rows or columns past the edge compute garbage that is never stored), and the k tail
// (K % 4 != 0) runs the same step once more with clamped k and the missing k zeroed.
//
// A, B and C are bound twice, as f32 and as vec4<f32> (a4, b4, c4); the vec4 view is
// used where the 4 consecutive values it reads are aligned: VA (A along k for !TA,
// K % 4 == 0; A along rows for TA, M % 4 == 0), VB (B along columns for !TB, N % 4 == 0;
// along k for TB, K % 4 == 0) and VC (C rows, N % 4 == 0). A vec4 load or store costs
// about as much as a scalar one on llvmpipe.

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

@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;
@group(0) @binding(5) var<storage, read> a4: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read> b4: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read_write> c4: array<vec4<f32>>;

override TA: bool = false;
override TB: bool = false;
override VA: bool = false;
override VB: bool = false;
override BIAS: bool = false;
override RELU: bool = false;
// C is also bound as vec4 (c4) and N % 4 == 0: whole vec4 stores.
override VC: bool = false;
// Rows per invocation: 4, 8, 12 or 16.
override TM: u32 = 16u;
// vec4 column groups per invocation: 1 or 2.
override TQ: u32 = 2u;
// Invocations per workgroup.
override WG: u32 = 8u;
// Invocations of a workgroup split the rows instead of the columns.
override LANES_ON_ROWS: bool = false;

// B for 4 consecutive k at k0 (kq = k0 / 4) and the invocation's columns: [kk * 2 + q].
fn load_b(k0: u32, kq: u32, col0: u32, tail: bool) -> array<vec4<f32>, 8> {
    let n = q.n;
    let kmax = q.k - 1u;
    var bt: array<vec4<f32>, 8>;
    if VB && !TB {
        let c0 = min(col0, n - 4u) / 4u;
        let c1 = min(col0 + 4u, n - 4u) / 4u;
        let r0 = select(k0, min(k0, kmax), tail) * (n / 4u);
        let r1 = select(k0 + 1u, min(k0 + 1u, kmax), tail) * (n / 4u);
        let r2 = select(k0 + 2u, min(k0 + 2u, kmax), tail) * (n / 4u);
        let r3 = select(k0 + 3u, min(k0 + 3u, kmax), tail) * (n / 4u);
        bt[0] = b4[r0 + c0];
        bt[2] = b4[r1 + c0];
        bt[4] = b4[r2 + c0];
        bt[6] = b4[r3 + c0];
        if TQ > 1u {
            bt[1] = b4[r0 + c1];
            bt[3] = b4[r1 + c1];
            bt[5] = b4[r2 + c1];
            bt[7] = b4[r3 + c1];
        }
    } else if VB && TB {
        // Columns are rows of the stored B^T: one vec4 covers the 4 k of one column.
        let kq4 = q.k / 4u;
        var u: array<vec4<f32>, 8>;
        u[0] = b4[min(col0, n - 1u) * kq4 + kq];
        u[1] = b4[min(col0 + 1u, n - 1u) * kq4 + kq];
        u[2] = b4[min(col0 + 2u, n - 1u) * kq4 + kq];
        u[3] = b4[min(col0 + 3u, n - 1u) * kq4 + kq];
        bt[0] = vec4<f32>(u[0].x, u[1].x, u[2].x, u[3].x);
        bt[2] = vec4<f32>(u[0].y, u[1].y, u[2].y, u[3].y);
        bt[4] = vec4<f32>(u[0].z, u[1].z, u[2].z, u[3].z);
        bt[6] = vec4<f32>(u[0].w, u[1].w, u[2].w, u[3].w);
        if TQ > 1u {
            u[4] = b4[min(col0 + 4u, n - 1u) * kq4 + kq];
            u[5] = b4[min(col0 + 5u, n - 1u) * kq4 + kq];
            u[6] = b4[min(col0 + 6u, n - 1u) * kq4 + kq];
            u[7] = b4[min(col0 + 7u, n - 1u) * kq4 + kq];
            bt[1] = vec4<f32>(u[4].x, u[5].x, u[6].x, u[7].x);
            bt[3] = vec4<f32>(u[4].y, u[5].y, u[6].y, u[7].y);
            bt[5] = vec4<f32>(u[4].z, u[5].z, u[6].z, u[7].z);
            bt[7] = vec4<f32>(u[4].w, u[5].w, u[6].w, u[7].w);
        }
    } else {
        bt[0] = load_b_scalar(k0, col0, tail);
        bt[2] = load_b_scalar(k0 + 1u, col0, tail);
        bt[4] = load_b_scalar(k0 + 2u, col0, tail);
        bt[6] = load_b_scalar(k0 + 3u, col0, tail);
        if TQ > 1u {
            bt[1] = load_b_scalar(k0, col0 + 4u, tail);
            bt[3] = load_b_scalar(k0 + 1u, col0 + 4u, tail);
            bt[5] = load_b_scalar(k0 + 2u, col0 + 4u, tail);
            bt[7] = load_b_scalar(k0 + 3u, col0 + 4u, tail);
        }
    }
    if tail {
        // Rows of B past K are zero too, so 0 * inf cannot make a NaN.
        let z = vec4<f32>(0.0);
        let live = vec4<u32>(k0, k0 + 1u, k0 + 2u, k0 + 3u) < vec4<u32>(q.k);
        bt[0] = select(z, bt[0], live.x);
        bt[1] = select(z, bt[1], live.x);
        bt[2] = select(z, bt[2], live.y);
        bt[3] = select(z, bt[3], live.y);
        bt[4] = select(z, bt[4], live.z);
        bt[5] = select(z, bt[5], live.z);
        bt[6] = select(z, bt[6], live.w);
        bt[7] = select(z, bt[7], live.w);
    }
    return bt;
}

// B[k, c0 .. c0 + 4] one value at a time (unaligned shapes), indices clamped.
fn load_b_scalar(k_: u32, c0: u32, tail: bool) -> vec4<f32> {
    let n = q.n;
    let k = select(k_, min(k_, q.k - 1u), tail);
    let j0 = min(c0, n - 1u);
    let j1 = min(c0 + 1u, n - 1u);
    let j2 = min(c0 + 2u, n - 1u);
    let j3 = min(c0 + 3u, n - 1u);
    if TB {
        return vec4<f32>(b[j0 * q.k + k], b[j1 * q.k + k], b[j2 * q.k + k], b[j3 * q.k + k]);
    }
    return vec4<f32>(b[k * n + j0], b[k * n + j1], b[k * n + j2], b[k * n + j3]);
}

// A for rows r0 .. r0 + 4 at 4 consecutive k from k0: [row] = vec4 over k.
fn load_a(k0: u32, kq: u32, r0: u32, tail: bool) -> array<vec4<f32>, 4> {
    let m = q.m;
    let kk = q.k;
    var at: array<vec4<f32>, 4>;
    if VA && !TA {
        let kq4 = kk / 4u;
        at[0] = a4[min(r0, m - 1u) * kq4 + kq];
        at[1] = a4[min(r0 + 1u, m - 1u) * kq4 + kq];
        at[2] = a4[min(r0 + 2u, m - 1u) * kq4 + kq];
        at[3] = a4[min(r0 + 3u, m - 1u) * kq4 + kq];
    } else if VA && TA {
        // Stored A^T [K, M]: one vec4 covers 4 rows at one k.
        let rg = min(r0, m - 4u) / 4u;
        let m4 = m / 4u;
        let u0 = a4[select(k0, min(k0, kk - 1u), tail) * m4 + rg];
        let u1 = a4[select(k0 + 1u, min(k0 + 1u, kk - 1u), tail) * m4 + rg];
        let u2 = a4[select(k0 + 2u, min(k0 + 2u, kk - 1u), tail) * m4 + rg];
        let u3 = a4[select(k0 + 3u, min(k0 + 3u, kk - 1u), tail) * m4 + rg];
        at[0] = vec4<f32>(u0.x, u1.x, u2.x, u3.x);
        at[1] = vec4<f32>(u0.y, u1.y, u2.y, u3.y);
        at[2] = vec4<f32>(u0.z, u1.z, u2.z, u3.z);
        at[3] = vec4<f32>(u0.w, u1.w, u2.w, u3.w);
    } else {
        at[0] = load_a_scalar(k0, r0, tail);
        at[1] = load_a_scalar(k0, r0 + 1u, tail);
        at[2] = load_a_scalar(k0, r0 + 2u, tail);
        at[3] = load_a_scalar(k0, r0 + 3u, tail);
    }
    if tail {
        // k past the end contributes nothing (select, not multiply: the clamped
        // duplicates may be inf).
        let live = vec4<u32>(k0, k0 + 1u, k0 + 2u, k0 + 3u) < vec4<u32>(kk);
        at[0] = select(vec4<f32>(0.0), at[0], live);
        at[1] = select(vec4<f32>(0.0), at[1], live);
        at[2] = select(vec4<f32>(0.0), at[2], live);
        at[3] = select(vec4<f32>(0.0), at[3], live);
    }
    return at;
}

// A[row, k0 .. k0 + 4] one value at a time, indices clamped.
fn load_a_scalar(k0: u32, row: u32, tail: bool) -> vec4<f32> {
    let m = q.m;
    let kk = q.k;
    let r = min(row, m - 1u);
    let k1 = select(k0 + 1u, min(k0 + 1u, kk - 1u), tail);
    let k2 = select(k0 + 2u, min(k0 + 2u, kk - 1u), tail);
    let k3 = select(k0 + 3u, min(k0 + 3u, kk - 1u), tail);
    if TA {
        return vec4<f32>(a[k0 * m + r], a[k1 * m + r], a[k2 * m + r], a[k3 * m + r]);
    }
    return vec4<f32>(a[r * kk + k0], a[r * kk + k1], a[r * kk + k2], a[r * kk + k3]);
}

// Four rows of the block (acc[2 i + q]: row i, column group q) += at (4 rows x 4 k) * bt
// (4 k x 8 columns).
fn fma_group(acc: array<vec4<f32>, 8>, at: array<vec4<f32>, 4>, bt: array<vec4<f32>, 8>) -> array<vec4<f32>, 8> {
    var s = acc;
    s[0] = fma_row(s[0], at[0], bt[0], bt[2], bt[4], bt[6]);
    s[2] = fma_row(s[2], at[1], bt[0], bt[2], bt[4], bt[6]);
    s[4] = fma_row(s[4], at[2], bt[0], bt[2], bt[4], bt[6]);
    s[6] = fma_row(s[6], at[3], bt[0], bt[2], bt[4], bt[6]);
    if TQ > 1u {
        s[1] = fma_row(s[1], at[0], bt[1], bt[3], bt[5], bt[7]);
        s[3] = fma_row(s[3], at[1], bt[1], bt[3], bt[5], bt[7]);
        s[5] = fma_row(s[5], at[2], bt[1], bt[3], bt[5], bt[7]);
        s[7] = fma_row(s[7], at[3], bt[1], bt[3], bt[5], bt[7]);
    }
    return s;
}

// acc (4 columns of one row) += x (4 k) * rows b0..b3 of B (4 columns each).
fn fma_row(acc: vec4<f32>, x: vec4<f32>, b0: vec4<f32>, b1: vec4<f32>, b2: vec4<f32>, b3: vec4<f32>) -> vec4<f32> {
    var s = fma(vec4<f32>(x.x), b0, acc);
    s = fma(vec4<f32>(x.y), b1, s);
    s = fma(vec4<f32>(x.z), b2, s);
    return fma(vec4<f32>(x.w), b3, s);
}

fn store4(row: u32, col: u32, v_: vec4<f32>, bq: vec4<f32>) {
    let m = q.m;
    let n = q.n;
    if row >= m { return; }
    var v = v_ + bq;
    if RELU { v = max(v, vec4<f32>(0.0)); }
    let o = row * n + col;
    if VC && col + 3u < n {
        c4[o / 4u] = v;
    } else if col + 3u < n {
        c[o] = v.x;
        c[o + 1u] = v.y;
        c[o + 2u] = v.z;
        c[o + 3u] = v.w;
    } else {
        if col < n { c[o] = v.x; }
        if col + 1u < n { c[o + 1u] = v.y; }
        if col + 2u < n { c[o + 2u] = v.z; }
    }
}

fn store_group(acc: array<vec4<f32>, 8>, r: u32, col0: u32, b0: vec4<f32>, b1: vec4<f32>) {
    store4(r, col0, acc[0], b0);
    store4(r + 1u, col0, acc[2], b0);
    store4(r + 2u, col0, acc[4], b0);
    store4(r + 3u, col0, acc[6], b0);
    if TQ > 1u {
        store4(r, col0 + 4u, acc[1], b1);
        store4(r + 1u, col0 + 4u, acc[3], b1);
        store4(r + 2u, col0 + 4u, acc[5], b1);
        store4(r + 3u, col0 + 4u, acc[7], b1);
    }
}

fn bias4(col: u32) -> vec4<f32> {
    if !BIAS { return vec4<f32>(0.0); }
    let n1 = q.n - 1u;
    return vec4<f32>(bias[min(col, n1)], bias[min(col + 1u, n1)], bias[min(col + 2u, n1)], bias[min(col + 3u, n1)]);
}

@compute @workgroup_size(WG)
fn matmul(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    load_params();
    // Workgroups: x over column blocks, y (and z past 65,535) over row blocks.
    let wy = wid.y + wid.z * nwg.y;
    var row0: u32;
    var col0: u32;
    if LANES_ON_ROWS {
        row0 = (wy * WG + lid.x) * TM;
        col0 = wid.x * 4u * TQ;
    } else {
        row0 = wy * TM;
        col0 = (wid.x * WG + lid.x) * 4u * TQ;
    }
    // accg[2 i + q]: row 4 g + i of the block, column group q.
    var acc0: array<vec4<f32>, 8>;
    var acc1: array<vec4<f32>, 8>;
    var acc2: array<vec4<f32>, 8>;
    var acc3: array<vec4<f32>, 8>;
    let k4 = q.k / 4u;
    for (var kq = 0u; kq < k4; kq++) {
        let k0 = kq * 4u;
        let bt = load_b(k0, kq, col0, false);
        acc0 = fma_group(acc0, load_a(k0, kq, row0, false), bt);
        if TM > 4u { acc1 = fma_group(acc1, load_a(k0, kq, row0 + 4u, false), bt); }
        if TM > 8u { acc2 = fma_group(acc2, load_a(k0, kq, row0 + 8u, false), bt); }
        if TM > 12u { acc3 = fma_group(acc3, load_a(k0, kq, row0 + 12u, false), bt); }
    }
    if q.k % 4u != 0u {
        // The k tail: the same step with k clamped and the missing k zeroed.
        let k0 = k4 * 4u;
        let bt = load_b(k0, k4, col0, true);
        acc0 = fma_group(acc0, load_a(k0, k4, row0, true), bt);
        if TM > 4u { acc1 = fma_group(acc1, load_a(k0, k4, row0 + 4u, true), bt); }
        if TM > 8u { acc2 = fma_group(acc2, load_a(k0, k4, row0 + 8u, true), bt); }
        if TM > 12u { acc3 = fma_group(acc3, load_a(k0, k4, row0 + 12u, true), bt); }
    }
    let b0 = bias4(col0);
    let b1 = bias4(col0 + 4u);
    store_group(acc0, row0, col0, b0, b1);
    if TM > 4u { store_group(acc1, row0 + 4u, col0, b0, b1); }
    if TM > 8u { store_group(acc2, row0 + 8u, col0, b0, b1); }
    if TM > 12u { store_group(acc3, row0 + 12u, col0, b0, b1); }
}
