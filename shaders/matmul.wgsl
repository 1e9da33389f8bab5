// C[M, N] = op(A) op(B) (+ bias[N]) (then ReLU), row-major f32.
// op(A) is A [M, K] or, with TA, A^T for A stored [K, M]; likewise B [K, N] or [N, K].
// Each invocation owns a 4 x 4 block of C kept in registers (llvmpipe rewards register
// blocking over shared-memory tiles); a workgroup of 8 x 8 covers 32 x 32.

struct Params {
    m: u32,
    n: u32,
    k: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;

override TA: bool = false;
override TB: bool = false;
override BIAS: bool = false;
override RELU: bool = false;

fn load_a(row: u32, kk: u32) -> f32 {
    if row >= p.m { return 0.0; }
    if TA { return a[kk * p.m + row]; }
    return a[row * p.k + kk];
}

fn load_b(kk: u32, col: u32) -> f32 {
    if col >= p.n { return 0.0; }
    if TB { return b[col * p.k + kk]; }
    return b[kk * p.n + col];
}

@compute @workgroup_size(8, 8)
fn matmul(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row0 = gid.y * 4u;
    let col0 = gid.x * 4u;
    if row0 >= p.m || col0 >= p.n { return; }
    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var acc2 = vec4<f32>(0.0);
    var acc3 = vec4<f32>(0.0);
    for (var kk = 0u; kk < p.k; kk++) {
        let bv = vec4<f32>(load_b(kk, col0), load_b(kk, col0 + 1u), load_b(kk, col0 + 2u), load_b(kk, col0 + 3u));
        acc0 += load_a(row0, kk) * bv;
        acc1 += load_a(row0 + 1u, kk) * bv;
        acc2 += load_a(row0 + 2u, kk) * bv;
        acc3 += load_a(row0 + 3u, kk) * bv;
    }
    var accs = array<vec4<f32>, 4>(acc0, acc1, acc2, acc3);
    for (var r = 0u; r < 4u; r++) {
        let row = row0 + r;
        if row >= p.m { break; }
        for (var j = 0u; j < 4u; j++) {
            let col = col0 + j;
            if col >= p.n { break; }
            var v = accs[r][j];
            if BIAS { v += bias[col]; }
            if RELU { v = max(v, 0.0); }
            c[row * p.n + col] = v;
        }
    }
}
