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
    let t = index(gid, nwg);
    let chunks = (p.k + p.chunk - 1u) / p.chunk;
    if t >= p.a * chunks * p.i { return; }
    let i = t % p.i;
    let c = (t / p.i) % chunks;
    let a = t / (p.i * chunks);
    let k0 = c * p.chunk;
    let k1 = min(p.k, k0 + p.chunk);
    var s = 0.0;
    for (var k = k0; k < k1; k++) {
        s += x[(a * p.k + k) * p.i + i];
    }
    out[t] = s * p.scale;
}

// out[a, k, i] = x[a, i] * scale
@compute @workgroup_size(256)
fn expand_mid(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = index(gid, nwg);
    if t >= p.a * p.k * p.i { return; }
    let i = t % p.i;
    let a = t / (p.i * p.k);
    out[t] = x[a * p.i + i] * p.scale;
}

// out_idx[a, i] = the first k with the largest x[a, k, i].
@compute @workgroup_size(256)
fn argmax_mid(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = index(gid, nwg);
    if t >= p.a * p.i { return; }
    let i = t % p.i;
    let a = t / p.i;
    var best = x[a * p.k * p.i + i];
    var arg = 0u;
    for (var k = 1u; k < p.k; k++) {
        let v = x[(a * p.k + k) * p.i + i];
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
    let t = index(gid, nwg);
    if t >= p.a * p.i { return; }
    let i = t % p.i;
    let a = t / p.i;
    out[t] = x[(a * p.k + idx[t]) * p.i + i];
}

// out[a, k, i] = x[a, i] where idx[a, i] == k, else 0 (the adjoint of gather_mid; no atomics).
@compute @workgroup_size(256)
fn scatter_mid(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = index(gid, nwg);
    if t >= p.a * p.k * p.i { return; }
    let i = t % p.i;
    let k = (t / p.i) % p.k;
    let a = t / (p.i * p.k);
    let s = a * p.i + i;
    out[t] = select(0.0, x[s], idx[s] == k);
}
