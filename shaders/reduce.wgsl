// Reductions and their adjoints over the middle axis of a [A, K, I] view:
// element (a, k, i) lives at (a * K + k) * I + i.

struct Params {
    a: u32,
    k: u32,
    i: u32,
    chunk: u32, // sum_mid: how many k each invocation adds (partial sums over chunks)
    scale: f32, // sum_mid, expand_mid: a factor on every result (1 for plain sums; 1 / K for means)
}

@group(0) @binding(0) var<uniform> p: Params;
// Private copies of p's fields, set once per invocation (read_params, first in every
// entry point): on llvmpipe `p` is a storage buffer, and every read of it is a load
// per lane (inside a loop: per lane and trip).
var<private> p_a: u32;
var<private> p_k: u32;
var<private> p_i: u32;
var<private> p_chunk: u32;
var<private> p_scale: f32;

fn read_params() {
    p_a = p.a;
    p_k = p.k;
    p_i = p.i;
    p_chunk = p.chunk;
    p_scale = p.scale;
}

@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> idx: array<u32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;
@group(0) @binding(4) var<storage, read_write> out_idx: array<u32>;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * 256u;
}

// out[a, c, i] = sum over k in chunk c of x[a, k, i]; with chunk = K this is the full sum.
@compute @workgroup_size(256)
fn sum_mid(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    read_params();
    let t = index(gid, nwg);
    let chunks = (p_k + p_chunk - 1u) / p_chunk;
    if t >= p_a * chunks * p_i { return; }
    let i = t % p_i;
    let c = (t / p_i) % chunks;
    let a = t / (p_i * chunks);
    let k0 = c * p_chunk;
    let k1 = min(p_k, k0 + p_chunk);
    var s = 0.0;
    for (var k = k0; k < k1; k++) {
        s += x[(a * p_k + k) * p_i + i];
    }
    out[t] = s * p_scale;
}

// out[a, k, i] = x[a, i] * scale
@compute @workgroup_size(256)
fn expand_mid(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    read_params();
    let t = index(gid, nwg);
    if t >= p_a * p_k * p_i { return; }
    let i = t % p_i;
    let a = t / (p_i * p_k);
    out[t] = x[a * p_i + i] * p_scale;
}

// out_idx[a, i] = the first k with the largest x[a, k, i].
@compute @workgroup_size(256)
fn argmax_mid(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    read_params();
    let t = index(gid, nwg);
    if t >= p_a * p_i { return; }
    let i = t % p_i;
    let a = t / p_i;
    var best = x[a * p_k * p_i + i];
    var arg = 0u;
    for (var k = 1u; k < p_k; k++) {
        let v = x[(a * p_k + k) * p_i + i];
        if v > best {
            best = v;
            arg = k;
        }
    }
    out_idx[t] = arg;
}

// out[a, i] = x[a, idx[a, i], i]
@compute @workgroup_size(256)
fn gather_mid(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    read_params();
    let t = index(gid, nwg);
    if t >= p_a * p_i { return; }
    let i = t % p_i;
    let a = t / p_i;
    out[t] = x[(a * p_k + idx[t]) * p_i + i];
}

// out[a, k, i] = x[a, i] where idx[a, i] == k, else 0 (the adjoint of gather_mid; no atomics).
@compute @workgroup_size(256)
fn scatter_mid(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    read_params();
    let t = index(gid, nwg);
    if t >= p_a * p_k * p_i { return; }
    let i = t % p_i;
    let k = (t / p_i) % p_k;
    let a = t / (p_i * p_k);
    let s = a * p_i + i;
    out[t] = select(0.0, x[s], idx[s] == k);
}
