// Gathering points' rows by index, and its deterministic adjoint.
//
// gather:      out[b, l, c] = x[b, idx[b, l], c] (0 where idx >= N).
// The adjoint sums, for each source point, the gradient rows of the entries that took
// it. To make that sum's order fixed (no float atomics) the index is inverted first:
//   inv_count   counts[b, s]  = #{l : idx[b, l] == s}          (integer atomics)
//   inv_scan    offsets[b, s] = exclusive prefix of counts, offsets[b, N] = total;
//               resets counts to 0 for use as fill cursors
//   inv_fill    unsorted[b, offsets[b, s] + cursor] = l       (any order)
//   inv_rank    sorted[b, offsets[b, s] + rank] = l, rank = #{entries of s below l}:
//               each source's entry list ascending, whatever order inv_fill left
// scatter_add: out[b, s, c] = sum over its entries, ascending, of g[b, l, c].

struct Params {
    b: u32, // clouds
    n: u32, // source points per cloud
    c: u32, // columns
    l: u32, // index entries per cloud
}

@group(0) @binding(0) var<uniform> p: Params;
// Private copies of p's fields, set once per invocation (read_params, first in every
// entry point): on llvmpipe `p` is a storage buffer, and every read of it is a load
// per lane (inside a loop: per lane and trip).
var<private> p_b: u32;
var<private> p_n: u32;
var<private> p_c: u32;
var<private> p_l: u32;

fn read_params() {
    p_b = p.b;
    p_n = p.n;
    p_c = p.c;
    p_l = p.l;
}

@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> idx: array<u32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;
@group(0) @binding(4) var<storage, read_write> counts: array<atomic<u32>>; // [B, N]
@group(0) @binding(5) var<storage, read_write> offsets: array<u32>;        // [B, N + 1]
@group(0) @binding(6) var<storage, read_write> unsorted: array<u32>;       // [B, L]
@group(0) @binding(7) var<storage, read_write> sorted: array<u32>;         // [B, L]

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * 256u;
}

@compute @workgroup_size(256)
fn gather(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    read_params();
    let t = index(gid, nwg);
    if t >= p_b * p_l * p_c { return; }
    let ch = t % p_c;
    let e = t / p_c; // b * L + l
    let b = e / p_l;
    let s = idx[e];
    var v = 0.0;
    if s < p_n {
        v = x[(b * p_n + s) * p_c + ch];
    }
    out[t] = v;
}

@compute @workgroup_size(256)
fn inv_count(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    read_params();
    let e = index(gid, nwg);
    if e >= p_b * p_l { return; }
    let s = idx[e];
    if s < p_n {
        atomicAdd(&counts[(e / p_l) * p_n + s], 1u);
    }
}

var<workgroup> partial: array<u32, 256>;

// One workgroup per cloud; invocation t owns a contiguous chunk of sources.
@compute @workgroup_size(256)
fn inv_scan(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    read_params();
    let t = lid.x;
    let b = wid.x;
    let chunk = (p_n + 255u) / 256u;
    let s0 = min(p_n, t * chunk);
    let s1 = min(p_n, s0 + chunk);
    var sum = 0u;
    for (var s = s0; s < s1; s++) {
        sum += atomicLoad(&counts[b * p_n + s]);
    }
    partial[t] = sum;
    workgroupBarrier();
    var run = 0u;
    for (var i = 0u; i < t; i++) {
        run += partial[i];
    }
    let ob = b * (p_n + 1u);
    for (var s = s0; s < s1; s++) {
        let c = atomicLoad(&counts[b * p_n + s]);
        offsets[ob + s] = run;
        run += c;
        atomicStore(&counts[b * p_n + s], 0u);
    }
    if t == 255u {
        offsets[ob + p_n] = run;
    }
}

@compute @workgroup_size(256)
fn inv_fill(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    read_params();
    let e = index(gid, nwg);
    if e >= p_b * p_l { return; }
    let s = idx[e];
    if s >= p_n { return; }
    let b = e / p_l;
    let pos = atomicAdd(&counts[b * p_n + s], 1u);
    unsorted[b * p_l + offsets[b * (p_n + 1u) + s] + pos] = e - b * p_l;
}

@compute @workgroup_size(256)
fn inv_rank(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    read_params();
    let e = index(gid, nwg);
    if e >= p_b * p_l { return; }
    let b = e / p_l;
    let q = e - b * p_l;
    let ob = b * (p_n + 1u);
    if q >= offsets[ob + p_n] { return; } // entries whose index was out of range
    let l = unsorted[e];
    let s = idx[b * p_l + l];
    let s0 = offsets[ob + s];
    let s1 = offsets[ob + s + 1u];
    var rank = 0u;
    for (var i = s0; i < s1; i++) {
        rank += select(0u, 1u, unsorted[b * p_l + i] < l);
    }
    sorted[b * p_l + s0 + rank] = l;
}

// x is the gradient g [B, L, C] here; out is [B, N, C].
@compute @workgroup_size(256)
fn scatter_add(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    read_params();
    let t = index(gid, nwg);
    if t >= p_b * p_n * p_c { return; }
    let ch = t % p_c;
    let e = t / p_c; // b * N + s
    let b = e / p_n;
    let s = e - b * p_n;
    let ob = b * (p_n + 1u);
    let s0 = offsets[ob + s];
    let s1 = offsets[ob + s + 1u];
    var sum = 0.0;
    for (var i = s0; i < s1; i++) {
        sum += x[(b * p_l + sorted[b * p_l + i]) * p_c + ch];
    }
    out[t] = sum;
}
