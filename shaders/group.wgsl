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
    k: u32, // group_rows: entries per centroid
}

@group(0) @binding(0) var<uniform> p: Params;
// A private copy of the parameters, made once per invocation (load_params, first in every
// entry point, as in emd_auction.wgsl): on llvmpipe `p` is a storage buffer, and every read
// of it is a load looped over the lanes (inside a loop: once per trip).
var<private> q: Params;

fn load_params() {
    q = p;
}

@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> idx: array<u32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;
@group(0) @binding(4) var<storage, read_write> counts: array<atomic<u32>>; // [B, N]
@group(0) @binding(5) var<storage, read_write> offsets: array<u32>;        // [B, N + 1]
@group(0) @binding(6) var<storage, read_write> unsorted: array<u32>;       // [B, L]
@group(0) @binding(7) var<storage, read_write> sorted: array<u32>;         // [B, L]

// x and out as vectors. With V4 (the host sets it when C % 4 == 0) gather and scatter_add
// make 4 consecutive columns an invocation: one load of the index and one vec4 load
// where the scalar form makes four of each (on llvmpipe every storage load is a loop
// over the lanes, whatever its width). Same values, same order: the same results.
override V4: bool = false;
@group(0) @binding(8) var<storage, read> x4: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read_write> out4: array<vec4<f32>>;
// group_rows: the points' and the centroids' coordinates, [B, N, 3] and [B, M, 3].
@group(0) @binding(10) var<storage, read> xyz: array<f32>;
@group(0) @binding(11) var<storage, read> cen: array<f32>;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * 256u;
}

@compute @workgroup_size(256)
fn gather(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    load_params();
    let t = index(gid, nwg);
    if V4 {
        let cq = q.c / 4u;
        if t >= q.b * q.l * cq { return; }
        let e4 = t / cq;
        let s4 = idx[e4];
        var v4 = vec4<f32>(0.0);
        if s4 < q.n {
            v4 = x4[((e4 / q.l) * q.n + s4) * cq + t % cq];
        }
        out4[t] = v4;
        return;
    }
    if t >= q.b * q.l * q.c { return; }
    let ch = t % q.c;
    let e = t / q.c; // b * L + l
    let b = e / q.l;
    let s = idx[e];
    var v = 0.0;
    if s < q.n {
        v = x[(b * q.n + s) * q.c + ch];
    }
    out[t] = v;
}

@compute @workgroup_size(256)
fn inv_count(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    load_params();
    let e = index(gid, nwg);
    if e >= q.b * q.l { return; }
    let s = idx[e];
    if s < q.n {
        atomicAdd(&counts[(e / q.l) * q.n + s], 1u);
    }
}

var<workgroup> partial: array<u32, 256>;

// One workgroup per cloud; invocation t owns a contiguous chunk of sources.
@compute @workgroup_size(256)
fn inv_scan(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    load_params();
    let t = lid.x;
    let b = wid.x;
    let chunk = (q.n + 255u) / 256u;
    let s0 = min(q.n, t * chunk);
    let s1 = min(q.n, s0 + chunk);
    var sum = 0u;
    for (var s = s0; s < s1; s++) {
        sum += atomicLoad(&counts[b * q.n + s]);
    }
    partial[t] = sum;
    workgroupBarrier();
    var run = 0u;
    for (var i = 0u; i < t; i++) {
        run += partial[i];
    }
    let ob = b * (q.n + 1u);
    for (var s = s0; s < s1; s++) {
        let c = atomicLoad(&counts[b * q.n + s]);
        offsets[ob + s] = run;
        run += c;
        atomicStore(&counts[b * q.n + s], 0u);
    }
    if t == 255u {
        offsets[ob + q.n] = run;
    }
}

@compute @workgroup_size(256)
fn inv_fill(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    load_params();
    let e = index(gid, nwg);
    if e >= q.b * q.l { return; }
    let s = idx[e];
    if s >= q.n { return; }
    let b = e / q.l;
    let pos = atomicAdd(&counts[b * q.n + s], 1u);
    unsorted[b * q.l + offsets[b * (q.n + 1u) + s] + pos] = e - b * q.l;
}

@compute @workgroup_size(256)
fn inv_rank(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    load_params();
    let e = index(gid, nwg);
    if e >= q.b * q.l { return; }
    let b = e / q.l;
    let pos = e - b * q.l;
    let ob = b * (q.n + 1u);
    if pos >= offsets[ob + q.n] { return; } // entries whose index was out of range
    let l = unsorted[e];
    let s = idx[b * q.l + l];
    let s0 = offsets[ob + s];
    let s1 = offsets[ob + s + 1u];
    var rank = 0u;
    for (var i = s0; i < s1; i++) {
        rank += select(0u, 1u, unsorted[b * q.l + i] < l);
    }
    sorted[b * q.l + s0 + rank] = l;
}

// x is the gradient g [B, L, C] here; out is [B, N, C].
@compute @workgroup_size(256)
fn scatter_add(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    load_params();
    let t = index(gid, nwg);
    if V4 {
        let cq = q.c / 4u;
        if t >= q.b * q.n * cq { return; }
        let e4 = t / cq;
        let b4 = e4 / q.n;
        let o4 = b4 * (q.n + 1u) + e4 - b4 * q.n;
        var sum4 = vec4<f32>(0.0);
        for (var i = offsets[o4]; i < offsets[o4 + 1u]; i++) {
            sum4 += x4[(b4 * q.l + sorted[b4 * q.l + i]) * cq + t % cq];
        }
        out4[t] = sum4;
        return;
    }
    if t >= q.b * q.n * q.c { return; }
    let ch = t % q.c;
    let e = t / q.c; // b * N + s
    let b = e / q.n;
    let s = e - b * q.n;
    let ob = b * (q.n + 1u);
    let s0 = offsets[ob + s];
    let s1 = offsets[ob + s + 1u];
    var sum = 0.0;
    for (var i = s0; i < s1; i++) {
        sum += x[(b * q.l + sorted[b * q.l + i]) * q.c + ch];
    }
    out[t] = sum;
}

// The grouped rows of a set-abstraction level in the aligned order (ops/group.rs,
// group_aligned): row e = b * L + l, source s = idx[e], centroid m = l / k:
// [x[b, s] (C values, C % 4 == 0) | xyz[b, s] - cen[b, m] | 0], C + 4 wide, one vec4
// an invocation. An index past N reads zeros (as gather), so its xyz part is -cen.
@compute @workgroup_size(256)
fn group_rows(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    load_params();
    let t = index(gid, nwg);
    let cq = q.c / 4u;
    let wq = cq + 1u;
    if t >= q.b * q.l * wq { return; }
    let e = t / wq;
    let part = t - e * wq;
    let b = e / q.l;
    let s = idx[e];
    var v = vec4<f32>(0.0);
    if part < cq {
        if s < q.n {
            v = x4[(b * q.n + s) * cq + part];
        }
    } else {
        let m = (b * (q.l / q.k) + (e - b * q.l) / q.k) * 3u;
        var p = vec3<f32>(0.0);
        if s < q.n {
            let o = (b * q.n + s) * 3u;
            p = vec3<f32>(xyz[o], xyz[o + 1u], xyz[o + 2u]);
        }
        v = vec4<f32>(p - vec3<f32>(cen[m], cen[m + 1u], cen[m + 2u]), 0.0);
    }
    out4[t] = v;
}
