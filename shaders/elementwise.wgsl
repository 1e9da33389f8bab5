// Elementwise ops over flat f32 arrays. One invocation per element (per vec4 with V4);
// the grid may be two-dimensional for large arrays: i = gid.x + gid.y * nwg.x * 256.

struct Params {
    n: u32,      // elements of the output
    cols: u32,   // row length for row/column broadcasting
    a: f32,      // scale (affine, fill value)
    b: f32,      // shift (affine)
    seed: u32,   // dropout
    p_drop: f32, // dropout probability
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
@group(0) @binding(2) var<storage, read> y: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;
// The same buffers as vec4 (V4).
@group(0) @binding(4) var<storage, read> x4: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> y4: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read_write> out4: array<vec4<f32>>;

// Unary op code (see ops/elementwise.rs `Unary`).
override UNARY: u32 = 0u;
// Binary op code: 0 add, 1 sub, 2 mul, 3 div, 4 mask (x where y > 0, else 0: the ReLU
// backward's dy * step(y) in one pass, the same arithmetic).
override BINARY: u32 = 0u;
// How y broadcasts over x: 0 same shape, 1 y is one row [cols], 2 y is one column [rows], 3 y is a scalar.
override BROADCAST: u32 = 0u;
// Four elements an invocation through the vec4 views (the host sets it where n % 4 == 0
// and, for row and column broadcasting, cols % 4 == 0): on llvmpipe a vec4 load or store
// costs about what a scalar one does. The same maps either way, component by component.
override V4: bool = false;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * 256u;
}

fn unary_map(v: vec4<f32>) -> vec4<f32> {
    let z = vec4<f32>(0.0);
    switch UNARY {
        case 0u: { return max(v, z); }                           // relu
        case 1u: { return 1.0 / (1.0 + exp(-v)); }               // sigmoid
        case 2u: { return abs(v); }                              // abs
        case 3u: { return sqrt(max(v, z)); }                     // sqrt
        case 4u: { return v * v; }                               // square
        case 5u: { return select(z, vec4<f32>(1.0), v > z); }    // step (relu mask)
        case 6u: { return sign(v); }                             // sign
        case 7u: { return 1.0 / v; }                             // recip
        case 8u: { return select(z, 1.0 / v, v != z); }          // recip, 0 at 0
        case 9u: { return inverseSqrt(v); }                      // rsqrt
        case 10u: { return q.a * v + q.b; }                      // affine
        default: { return vec4<f32>(q.a); }                      // fill
    }
}

fn binary_map(a: vec4<f32>, b: vec4<f32>) -> vec4<f32> {
    switch BINARY {
        case 0u: { return a + b; }
        case 1u: { return a - b; }
        case 2u: { return a * b; }
        case 3u: { return a / b; }
        default: { return a * select(vec4<f32>(0.0), vec4<f32>(1.0), b > vec4<f32>(0.0)); }
    }
}

@compute @workgroup_size(256)
fn unary(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    load_params();
    let i = index(gid, nwg);
    if V4 {
        if i < q.n / 4u {
            out4[i] = unary_map(x4[i]);
        }
        return;
    }
    if i >= q.n { return; }
    out[i] = unary_map(vec4<f32>(x[i])).x;
}

@compute @workgroup_size(256)
fn binary(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    load_params();
    let i = index(gid, nwg);
    if V4 {
        if i >= q.n / 4u { return; }
        var b: vec4<f32>;
        switch BROADCAST {
            case 0u: { b = y4[i]; }
            case 1u: { b = y4[i % (q.cols / 4u)]; }
            case 2u: { b = vec4<f32>(y[i * 4u / q.cols]); }
            default: { b = vec4<f32>(y[0]); }
        }
        out4[i] = binary_map(x4[i], b);
        return;
    }
    if i >= q.n { return; }
    var j: u32;
    switch BROADCAST {
        case 0u: { j = i; }
        case 1u: { j = i % q.cols; }
        case 2u: { j = i / q.cols; }
        default: { j = 0u; }
    }
    out[i] = binary_map(vec4<f32>(x[i]), vec4<f32>(y[j])).x;
}

// Stateless hash (PCG-style) so a dropout mask is a pure function of (seed, index).
fn hash(v: u32) -> u32 {
    var s = v * 747796405u + 2891336453u;
    let w = ((s >> ((s >> 28u) + 4u)) ^ s) * 277803737u;
    return (w >> 22u) ^ w;
}

@compute @workgroup_size(256)
fn dropout(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    load_params();
    let i = index(gid, nwg);
    if i >= q.n { return; }
    let u = f32(hash(i ^ hash(q.seed)) >> 8u) / 16777216.0;
    out[i] = select(0.0, x[i] / (1.0 - q.p_drop), u >= q.p_drop);
}

@compute @workgroup_size(256)
fn fill(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    load_params();
    let i = index(gid, nwg);
    if i >= q.n { return; }
    out[i] = q.a;
}
