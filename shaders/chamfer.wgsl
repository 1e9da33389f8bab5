// Nearest neighbour for Chamfer distance: one invocation per query point of `a` scans
// all points of the same cloud of `b` and keeps the lowest index among the nearest
// (strict <). Distances: sqdist (part_sqdist.wgsl, unfused).

struct Params {
    b: u32, // clouds
    n: u32, // query points per cloud (a)
    m: u32, // target points per cloud (b)
    zero: u32, // always 0 (see sqdist)
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;  // [B, N, 3]
@group(0) @binding(2) var<storage, read> bs: array<f32>; // [B, M, 3]
@group(0) @binding(3) var<storage, read_write> out_idx: array<u32>; // [B, N]

// sqdist: from part_sqdist.wgsl, which the host appends.

@compute @workgroup_size(64)
fn nn_index(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    sqdist_init();
    let t = gid.x + gid.y * nwg.x * 64u;
    if t >= p.b * p.n { return; }
    let b = t / p.n;
    // Read once: on llvmpipe `p` is a storage buffer, and a read in the loop is a load
    // per lane and iteration.
    let m = p.m;
    let qx = a[t * 3u];
    let qy = a[t * 3u + 1u];
    let qz = a[t * 3u + 2u];
    let base = b * m;
    var best = bitcast<f32>(0x7f800000u); // +inf
    var arg = 0u;
    for (var j = 0u; j < m; j++) {
        let r = (base + j) * 3u;
        let d = sqdist(qx, qy, qz, bs[r], bs[r + 1u], bs[r + 2u]);
        if d < best {
            best = d;
            arg = j;
        }
    }
    out_idx[t] = arg;
}
