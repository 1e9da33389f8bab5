// Fused elementwise chains (ops: src/engine/src/ops/chains.rs): what the training tape
// showed as runs of small ops over the same values, each now one pass. Flat f32 arrays;
// i = gid.x + gid.y * nwg.x * 256 for large ones.
//
// absdiff_sum:      out[t] = sum |a - b| over elements t chunk .. (t + 1) chunk (the L1
//                   loss's partial sums; a second pass adds them).
// absdiff_grad:     out = sign(a - b) (g[0] scale), out2 = -out (WITH_B): its backward.
// row_penalty:      per row r of [rows, cols]: out2[r] = ||a_r||, out[r] = (||a_r|| - 1)^2
//                   (the WGAN-GP penalty before its mean).
// row_penalty_grad: out = a (((g[0] scale) (||a_r|| - 1)) 2 / ||a_r||), 0 for a zero row.
// lerp_rows:        out = a + (b - a) aux[r]: a row r's point between a and b.

struct Params {
    n: u32,      // elements (rows for row_penalty)
    cols: u32,   // row length
    chunk: u32,  // absdiff_sum
    scale: f32,  // the factor on the upstream gradient (1 / count for a mean)
}

@group(0) @binding(0) var<uniform> p: Params;
// A private copy of the parameters, made once per invocation (load_params, first in every
// entry point, as in emd_auction.wgsl): on llvmpipe `p` is a storage buffer, and every read
// of it is a load looped over the lanes (inside a loop: once per trip).
var<private> q: Params;

fn load_params() {
    q = p;
}

@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;
@group(0) @binding(4) var<storage, read_write> out2: array<f32>;
@group(0) @binding(5) var<storage, read> g: array<f32>;
@group(0) @binding(6) var<storage, read> aux: array<f32>;

// absdiff_grad: also write the gradient with respect to b.
override WITH_B: bool = false;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * 256u;
}

@compute @workgroup_size(256)
fn absdiff_sum(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    load_params();
    let t = index(gid, nwg);
    let e0 = t * q.chunk;
    if e0 >= q.n { return; }
    let e1 = min(q.n, e0 + q.chunk);
    var s = 0.0;
    for (var e = e0; e < e1; e++) {
        s += abs(a[e] - b[e]);
    }
    out[t] = s;
}

@compute @workgroup_size(256)
fn absdiff_grad(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    load_params();
    let e = index(gid, nwg);
    if e >= q.n { return; }
    let d = (g[0] * q.scale) * sign(a[e] - b[e]);
    out[e] = d;
    if WITH_B {
        out2[e] = -d;
    }
}

@compute @workgroup_size(256)
fn row_penalty(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    load_params();
    let r = index(gid, nwg);
    if r >= q.n { return; }
    var s = 0.0;
    for (var c = 0u; c < q.cols; c++) {
        let v = a[r * q.cols + c];
        s += v * v;
    }
    let nrm = sqrt(max(s, 0.0));
    let d = nrm - 1.0;
    out[r] = d * d;
    out2[r] = nrm;
}

@compute @workgroup_size(256)
fn row_penalty_grad(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    load_params();
    let e = index(gid, nwg);
    if e >= q.n { return; }
    let nrm = aux[e / q.cols];
    let t = ((g[0] * q.scale) * (nrm - 1.0)) * 2.0;
    let w = select(0.0, t * (1.0 / nrm), nrm != 0.0);
    out[e] = a[e] * w;
}

@compute @workgroup_size(256)
fn lerp_rows(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    load_params();
    let e = index(gid, nwg);
    if e >= q.n { return; }
    out[e] = a[e] + (b[e] - a[e]) * aux[e / q.cols];
}
