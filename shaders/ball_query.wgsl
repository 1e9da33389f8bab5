// Ball query: one invocation per centroid scans its cloud's points in index order and
// keeps the first K with squared distance < r2 (strict); a short ball is padded with
// its first hit, an empty one with 0. Distances: sqdist (part_sqdist.wgsl, unfused).

struct Params {
    b: u32,  // clouds
    n: u32,  // points per cloud
    m: u32,  // centroids per cloud
    k: u32,  // neighbours per centroid
    r2: f32, // radius * radius (rounded to f32 on the host)
    zero: u32, // always 0 (see sqdist)
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> xyz: array<f32>;       // [B, N, 3]
@group(0) @binding(2) var<storage, read> centroids: array<f32>; // [B, M, 3]
@group(0) @binding(3) var<storage, read_write> out_idx: array<u32>; // [B, M, K]

// sqdist: from part_sqdist.wgsl, which the host appends.

@compute @workgroup_size(64)
fn ball_query(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    sqdist_init();
    let t = gid.x + gid.y * nwg.x * 64u;
    if t >= p.b * p.m { return; }
    // Read once: on llvmpipe `p` is a storage buffer, and a read in the loop is a load
    // per lane and iteration.
    let n = p.n;
    let k = p.k;
    let r2 = p.r2;
    let b = t / p.m;
    let cx = centroids[t * 3u];
    let cy = centroids[t * 3u + 1u];
    let cz = centroids[t * 3u + 2u];
    let o = t * k;
    let base = b * n;
    var cnt = 0u;
    var first = 0u;
    for (var j = 0u; j < n; j++) {
        let q = (base + j) * 3u;
        let d = sqdist(xyz[q], xyz[q + 1u], xyz[q + 2u], cx, cy, cz);
        if d < r2 {
            if cnt == 0u { first = j; }
            out_idx[o + cnt] = j;
            cnt++;
            if cnt == k { break; }
        }
    }
    for (var i = cnt; i < k; i++) {
        out_idx[o + i] = first;
    }
}
