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
@group(0) @binding(4) var<storage, read_write> out_idx: array<u32>;
// The same buffers as vectors. With V4 (the host sets it when I % 4 == 0) an invocation
// makes 4 consecutive i with one vec4 load where the scalar form makes four: on llvmpipe
// every storage load is a loop over the lanes whatever its width. Each element's
// arithmetic and order are those of the scalar form, so the results are the same.
override V4: bool = false;
@group(0) @binding(5) var<storage, read> x4: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read_write> out4: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read> idx4: array<vec4<u32>>;
@group(0) @binding(8) var<storage, read_write> out_idx4: array<vec4<u32>>;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * 256u;
}

// out[a, c, i] = sum over k in chunk c of x[a, k, i]; with chunk = K this is the full sum.
@compute @workgroup_size(256)
fn sum_mid(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    load_params();
    let t = index(gid, nwg);
    let chunks = (q.k + q.chunk - 1u) / q.chunk;
    if V4 {
        let iq = q.i / 4u;
        if t >= q.a * chunks * iq { return; }
        let i4 = t % iq;
        let c4 = (t / iq) % chunks;
        let a4 = t / (iq * chunks);
        let k0 = c4 * q.chunk;
        let k1 = min(q.k, k0 + q.chunk);
        var s4 = vec4<f32>(0.0);
        for (var k = k0; k < k1; k++) {
            s4 += x4[(a4 * q.k + k) * iq + i4];
        }
        out4[t] = s4 * q.scale;
        return;
    }
    if t >= q.a * chunks * q.i { return; }
    let i = t % q.i;
    let c = (t / q.i) % chunks;
    let a = t / (q.i * chunks);
    let k0 = c * q.chunk;
    let k1 = min(q.k, k0 + q.chunk);
    var s = 0.0;
    for (var k = k0; k < k1; k++) {
        s += x[(a * q.k + k) * q.i + i];
    }
    out[t] = s * q.scale;
}

// out[a, k, i] = x[a, i] * scale
@compute @workgroup_size(256)
fn expand_mid(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    load_params();
    let t = index(gid, nwg);
    if V4 {
        let iq = q.i / 4u;
        if t >= q.a * q.k * iq { return; }
        out4[t] = x4[(t / (iq * q.k)) * iq + t % iq] * q.scale;
        return;
    }
    if t >= q.a * q.k * q.i { return; }
    let i = t % q.i;
    let a = t / (q.i * q.k);
    out[t] = x[a * q.i + i] * q.scale;
}

// out_idx[a, i] = the first k with the largest x[a, k, i].
@compute @workgroup_size(256)
fn argmax_mid(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    load_params();
    let t = index(gid, nwg);
    if V4 {
        let iq = q.i / 4u;
        if t >= q.a * iq { return; }
        let i4 = t % iq;
        let a4 = t / iq;
        var best4 = x4[a4 * q.k * iq + i4];
        var arg4 = vec4<u32>(0u);
        for (var k = 1u; k < q.k; k++) {
            let v = x4[(a4 * q.k + k) * iq + i4];
            let gt = v > best4;
            best4 = select(best4, v, gt);
            arg4 = select(arg4, vec4<u32>(k), gt);
        }
        out_idx4[t] = arg4;
        return;
    }
    if t >= q.a * q.i { return; }
    let i = t % q.i;
    let a = t / q.i;
    var best = x[a * q.k * q.i + i];
    var arg = 0u;
    for (var k = 1u; k < q.k; k++) {
        let v = x[(a * q.k + k) * q.i + i];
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
    load_params();
    let t = index(gid, nwg);
    if V4 {
        let iq = q.i / 4u;
        if t >= q.a * iq { return; }
        let id = idx4[t];
        let o = (t / iq) * q.k * q.i + (t % iq) * 4u;
        out4[t] = vec4<f32>(x[o + id.x * q.i], x[o + id.y * q.i + 1u], x[o + id.z * q.i + 2u], x[o + id.w * q.i + 3u]);
        return;
    }
    if t >= q.a * q.i { return; }
    let i = t % q.i;
    let a = t / q.i;
    out[t] = x[(a * q.k + idx[t]) * q.i + i];
}

// out[a, k, i] = x[a, i] where idx[a, i] == k, else 0 (the adjoint of gather_mid; no atomics).
@compute @workgroup_size(256)
fn scatter_mid(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    load_params();
    let t = index(gid, nwg);
    if V4 {
        let iq = q.i / 4u;
        if t >= q.a * q.k * iq { return; }
        let s4 = (t / (iq * q.k)) * iq + t % iq;
        out4[t] = select(vec4<f32>(0.0), x4[s4], idx4[s4] == vec4<u32>((t / iq) % q.k));
        return;
    }
    if t >= q.a * q.k * q.i { return; }
    let i = t % q.i;
    let k = (t / q.i) % q.k;
    let a = t / (q.i * q.k);
    let s = a * q.i + i;
    out[t] = select(0.0, x[s], idx[s] == k);
}
