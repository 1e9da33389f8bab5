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
// A private copy of the parameters, made once per invocation (load_params, first in every
// entry point, as in emd_auction.wgsl): on llvmpipe `p` is a storage buffer, and every read
// of it is a load looped over the lanes (inside a loop: once per trip).
var<private> q: Params;

fn load_params() {
    q = p;
}

@group(0) @binding(1) var<storage, read> grad: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> param: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> m: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> v: array<vec4<f32>>;

@compute @workgroup_size(256)
fn adam(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    load_params();
    let i = gid.x + gid.y * nwg.x * 256u;
    if i >= q.n { return; }
    let e = q.start + i;
    var g = vec4<f32>(0.0);
    for (var s = 0u; s < q.slots; s++) {
        g += grad[s * q.total + e];
    }
    let mi = q.beta1 * m[e] + (1.0 - q.beta1) * g;
    let vi = q.beta2 * v[e] + (1.0 - q.beta2) * g * g;
    m[e] = mi;
    v[e] = vi;
    param[e] -= q.lr * (mi / q.bc1) / (sqrt(vi / q.bc2) + q.eps);
}
