// Farthest-point sampling. One workgroup of WG invocations per cloud runs the
// sequential loop over the samples; invocation t owns points t, t + WG, t + 2 WG, ...
// and keeps their distance to the chosen set (and, in `fps`, their coordinates) in
// registers. Each step: update the owned distances against the last chosen point, take
// the owned argmax, then a workgroup argmax in two levels (WG -> WG / 16 -> 1, two
// barriers). Keys are (distance bits, !index): non-negative f32 bit patterns order like
// u32, and the inverted index makes the lowest index win ties.
//
// One dispatch normally runs every step. It may instead run the steps s0 .. s1 only,
// carrying the distances in `scratch` and the last sample in `out_idx` to the next
// dispatch: llvmpipe (lavapipe) ends every loop of an invocation once all its loops
// together have made 65,535 trips (gallivm's LP_MAX_TGSI_LOOP_ITERATIONS), silently,
// so the host splits the loop there.
//
// Distances: see sqdist (unfused, so the CPU reference agrees bit for bit).

struct Params {
    b: u32,    // clouds
    n: u32,    // points per cloud
    m: u32,    // samples per cloud (>= 1)
    zero: u32, // always 0 (see sqdist)
    s0: u32,   // first step of this dispatch (0: start from scratch)
    s1: u32,   // one past its last step (<= m)
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> xyz: array<f32>;          // [B, N, 3]
@group(0) @binding(2) var<storage, read_write> out_idx: array<u32>; // [B, M]
// [B, N] distances to the chosen set: fps_global's working copy; fps's hand-over
// between dispatches.
@group(0) @binding(3) var<storage, read_write> scratch: array<f32>;

// Invocations per workgroup (16..=256, a multiple of 16).
override WG: u32 = 256u;
// Points per invocation held in registers by `fps`: N <= WG * PT.
const PT: u32 = 16u;
const FAR: u32 = 0x7f7fffffu; // f32::MAX, the starting distance

var<workgroup> red_a: array<vec2<u32>, 256>;
var<workgroup> red_b: array<vec2<u32>, 16>;

// sqdist: from part_sqdist.wgsl, which the host appends.

fn better(a: vec2<u32>, b: vec2<u32>) -> bool {
    return a.x > b.x || (a.x == b.x && a.y > b.y);
}

// The workgroup's best key, as a point index: WG / 16 invocations reduce 16 keys each,
// then every invocation reduces their WG / 16 results. Reuse of red_a / red_b by the
// next step is safe without a third barrier: every invocation passes this step's second
// barrier before anyone rewrites red_a, and the next step's first barrier before anyone
// rewrites red_b.
fn workgroup_argmax(tid: u32, key: vec2<u32>) -> u32 {
    red_a[tid] = key;
    workgroupBarrier();
    if tid < WG / 16u {
        var best = red_a[tid * 16u];
        for (var i = 1u; i < 16u; i++) {
            let k = red_a[tid * 16u + i];
            if better(k, best) { best = k; }
        }
        red_b[tid] = best;
    }
    workgroupBarrier();
    var best = red_b[0];
    for (var i = 1u; i < WG / 16u; i++) {
        let k = red_b[i];
        if better(k, best) { best = k; }
    }
    return ~best.y;
}

// Point i of `xyz` (the cloud's base included).
fn point(i: u32) -> vec3<f32> {
    let q = i * 3u;
    return vec3<f32>(xyz[q], xyz[q + 1u], xyz[q + 2u]);
}

// The sample before step s0 (0 when starting).
fn last_sample(b: u32) -> u32 {
    if p.s0 == 0u { return 0u; }
    return out_idx[b * p.m + p.s0 - 1u];
}

// N <= WG * PT: coordinates and distances in registers.
@compute @workgroup_size(WG)
fn fps(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    sqdist_init();
    let tid = lid.x;
    let b = wid.x;
    let base = b * p.n;
    var px: array<f32, PT>;
    var py: array<f32, PT>;
    var pz: array<f32, PT>;
    var pd: array<f32, PT>;
    for (var t = 0u; t < PT; t++) {
        let j = tid + t * WG;
        // Points past N keep distance 0 and (with !j below every real point's) never win.
        pd[t] = 0.0;
        if j < p.n {
            let v = point(base + j);
            px[t] = v.x;
            py[t] = v.y;
            pz[t] = v.z;
            pd[t] = select(scratch[base + j], bitcast<f32>(FAR), p.s0 == 0u);
        }
    }
    if p.s0 == 0u && tid == 0u { out_idx[b * p.m] = 0u; }
    var last = last_sample(b);
    for (var s = max(p.s0, 1u); s < p.s1; s++) {
        let c = point(base + last);
        var key = vec2<u32>(0u, 0u);
        for (var t = 0u; t < PT; t++) {
            let d = sqdist(px[t], py[t], pz[t], c.x, c.y, c.z);
            if d < pd[t] { pd[t] = d; }
            let k = vec2<u32>(bitcast<u32>(pd[t]), ~(tid + t * WG));
            if better(k, key) { key = k; }
        }
        last = workgroup_argmax(tid, key);
        if tid == 0u { out_idx[b * p.m + s] = last; }
    }
    if p.s1 < p.m {
        for (var t = 0u; t < PT; t++) {
            let j = tid + t * WG;
            if j < p.n { scratch[base + j] = pd[t]; }
        }
    }
}

// Any N: distances in `scratch`, coordinates read from memory every step.
@compute @workgroup_size(WG)
fn fps_global(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    sqdist_init();
    let tid = lid.x;
    let b = wid.x;
    let n = p.n; // read once (a storage load per lane on llvmpipe)
    let base = b * n;
    if p.s0 == 0u {
        for (var j = tid; j < p.n; j += WG) {
            scratch[base + j] = bitcast<f32>(FAR);
        }
        if tid == 0u { out_idx[b * p.m] = 0u; }
    }
    var last = last_sample(b);
    for (var s = max(p.s0, 1u); s < p.s1; s++) {
        let c = point(base + last);
        var key = vec2<u32>(0u, 0u);
        for (var j = tid; j < n; j += WG) {
            let r = point(base + j);
            let d = sqdist(r.x, r.y, r.z, c.x, c.y, c.z);
            var md = scratch[base + j];
            if d < md {
                md = d;
                scratch[base + j] = d;
            }
            let k = vec2<u32>(bitcast<u32>(md), ~j);
            if better(k, key) { key = k; }
        }
        last = workgroup_argmax(tid, key);
        if tid == 0u { out_idx[b * p.m + s] = last; }
    }
}
