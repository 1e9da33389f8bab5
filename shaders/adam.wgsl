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
// Private copies of p's fields, set once per invocation (read_params, first in every
// entry point): on llvmpipe `p` is a storage buffer, and every read of it is a load
// per lane (inside a loop: per lane and trip).
var<private> p_start: u32;
var<private> p_n: u32;
var<private> p_total: u32;
var<private> p_slots: u32;
var<private> p_lr: f32;
var<private> p_beta1: f32;
var<private> p_beta2: f32;
var<private> p_eps: f32;
var<private> p_bc1: f32;
var<private> p_bc2: f32;

fn read_params() {
    p_start = p.start;
    p_n = p.n;
    p_total = p.total;
    p_slots = p.slots;
    p_lr = p.lr;
    p_beta1 = p.beta1;
    p_beta2 = p.beta2;
    p_eps = p.eps;
    p_bc1 = p.bc1;
    p_bc2 = p.bc2;
}

@group(0) @binding(1) var<storage, read> grad: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> param: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> m: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> v: array<vec4<f32>>;

@compute @workgroup_size(256)
fn adam(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    read_params();
    let i = gid.x + gid.y * nwg.x * 256u;
    if i >= p_n { return; }
    let e = p_start + i;
    var g = vec4<f32>(0.0);
    for (var s = 0u; s < p_slots; s++) {
        g += grad[s * p_total + e];
    }
    let mi = p_beta1 * m[e] + (1.0 - p_beta1) * g;
    let vi = p_beta2 * v[e] + (1.0 - p_beta2) * g * g;
    m[e] = mi;
    v[e] = vi;
    param[e] -= p_lr * (mi / p_bc1) / (sqrt(vi / p_bc2) + p_eps);
}
