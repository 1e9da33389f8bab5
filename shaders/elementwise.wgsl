// Elementwise ops over flat f32 arrays. One invocation per element; the grid may be
// two-dimensional for large arrays: i = gid.x + gid.y * nwg.x * 256.

struct Params {
    n: u32,      // elements of the output
    cols: u32,   // row length for row/column broadcasting
    a: f32,      // scale (affine, fill value)
    b: f32,      // shift (affine)
    seed: u32,   // dropout
    p_drop: f32, // dropout probability
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> y: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

// Unary op code (see ops/elementwise.rs `Unary`).
override UNARY: u32 = 0u;
// Binary op code: 0 add, 1 sub, 2 mul, 3 div.
override BINARY: u32 = 0u;
// How y broadcasts over x: 0 same shape, 1 y is one row [cols], 2 y is one column [rows], 3 y is a scalar.
override BROADCAST: u32 = 0u;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * 256u;
}

@compute @workgroup_size(256)
fn unary(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if i >= p.n { return; }
    let v = x[i];
    var r: f32;
    switch UNARY {
        case 0u: { r = max(v, 0.0); }                          // relu
        case 1u: { r = 1.0 / (1.0 + exp(-v)); }                // sigmoid
        case 2u: { r = abs(v); }                               // abs
        case 3u: { r = sqrt(max(v, 0.0)); }                    // sqrt
        case 4u: { r = v * v; }                                // square
        case 5u: { r = select(0.0, 1.0, v > 0.0); }            // step (relu mask)
        case 6u: { r = sign(v); }                              // sign
        case 7u: { r = 1.0 / v; }                              // recip
        case 8u: { r = select(0.0, 1.0 / v, v != 0.0); }       // recip, 0 at 0
        case 9u: { r = inverseSqrt(v); }                       // rsqrt
        case 10u: { r = p.a * v + p.b; }                       // affine
        default: { r = p.a; }                                  // fill
    }
    out[i] = r;
}

@compute @workgroup_size(256)
fn binary(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if i >= p.n { return; }
    var j: u32;
    switch BROADCAST {
        case 0u: { j = i; }
        case 1u: { j = i % p.cols; }
        case 2u: { j = i / p.cols; }
        default: { j = 0u; }
    }
    let a = x[i];
    let b = y[j];
    var r: f32;
    switch BINARY {
        case 0u: { r = a + b; }
        case 1u: { r = a - b; }
        case 2u: { r = a * b; }
        default: { r = a / b; }
    }
    out[i] = r;
}

// Stateless hash (PCG-style) so a dropout mask is a pure function of (seed, index).
fn hash(v: u32) -> u32 {
    var s = v * 747796405u + 2891336453u;
    let w = ((s >> ((s >> 28u) + 4u)) ^ s) * 277803737u;
    return (w >> 22u) ^ w;
}

@compute @workgroup_size(256)
fn dropout(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if i >= p.n { return; }
    let u = f32(hash(i ^ hash(p.seed)) >> 8u) / 16777216.0;
    out[i] = select(0.0, x[i] / (1.0 - p.p_drop), u >= p.p_drop);
}

@compute @workgroup_size(256)
fn fill(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    if i >= p.n { return; }
    out[i] = p.a;
}
