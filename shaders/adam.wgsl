// Adam over arenas (ops: src/engine/src/optim.rs): parameters, first and second moments
// in one buffer each, and `slots` gradient contributions per value, slot s of value e at
// s * total + e. One invocation per vec4 of the range start .. start + n (vec4 units):
// the contributions summed in slot order, then the moments, bias correction and update.
// The fused path runs one dispatch over every parameter; the unfused one, one per
// parameter's range with one slot.

struct Params {
    start: u32, // first vec4 of the range
    n: u32,     // vec4s in the range
    total: u32, // vec4s in each arena (and in each gradient slot)
    slots: u32,
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    bc1: f32, // 1 - beta1^t
    bc2: f32, // 1 - beta2^t
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> grad: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> param: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> m: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> v: array<vec4<f32>>;

@compute @workgroup_size(256)
fn adam(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 256u;
    if i >= p.n { return; }
    let e = p.start + i;
    var g = vec4<f32>(0.0);
    for (var s = 0u; s < p.slots; s++) {
        g += grad[s * p.total + e];
    }
    let mi = p.beta1 * m[e] + (1.0 - p.beta1) * g;
    let vi = p.beta2 * v[e] + (1.0 - p.beta2) * g * g;
    m[e] = mi;
    v[e] = vi;
    param[e] -= p.lr * (mi / p.bc1) / (sqrt(vi / p.bc2) + p.eps);
}
