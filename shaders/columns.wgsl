// Copies a block of columns between row-major matrices with the same number of rows:
// dst[r, dst_off + c] = src[r, src_off + c] for c < len. Slice, zero-pad and concat
// along the feature axis are all made of this.

struct Params {
    rows: u32,
    src_cols: u32,
    dst_cols: u32,
    src_off: u32,
    dst_off: u32,
    len: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
// A private copy of the parameters, made once per invocation (load_params, first in every
// entry point, as in emd_auction.wgsl): on llvmpipe `p` is a storage buffer, and every read
// of it is a load looped over the lanes (inside a loop: once per trip).
var<private> q: Params;

fn load_params() {
    q = p;
}

@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;

// The same buffers as vectors. With V4 (the host sets it when both widths, both offsets
// and len are multiples of 4) an invocation copies 4 columns with one vec4 load and store
// (on llvmpipe every storage load is a loop over the lanes, whatever its width).
override V4: bool = false;
@group(0) @binding(3) var<storage, read> src4: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> dst4: array<vec4<f32>>;

@compute @workgroup_size(256)
fn copy_cols(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    load_params();
    let t = gid.x + gid.y * nwg.x * 256u;
    if V4 {
        let lq = q.len / 4u;
        if t >= q.rows * lq { return; }
        let r4 = t / lq;
        let c4 = t % lq;
        dst4[(r4 * q.dst_cols + q.dst_off) / 4u + c4] = src4[(r4 * q.src_cols + q.src_off) / 4u + c4];
        return;
    }
    if t >= q.rows * q.len { return; }
    let r = t / q.len;
    let c = t % q.len;
    dst[r * q.dst_cols + q.dst_off + c] = src[r * q.src_cols + q.src_off + c];
}
