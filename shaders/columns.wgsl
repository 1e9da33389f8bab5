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
// Private copies of p's fields, set once per invocation (read_params, first in every
// entry point): on llvmpipe `p` is a storage buffer, and every read of it is a load
// per lane (inside a loop: per lane and trip).
var<private> p_rows: u32;
var<private> p_src_cols: u32;
var<private> p_dst_cols: u32;
var<private> p_src_off: u32;
var<private> p_dst_off: u32;
var<private> p_len: u32;

fn read_params() {
    p_rows = p.rows;
    p_src_cols = p.src_cols;
    p_dst_cols = p.dst_cols;
    p_src_off = p.src_off;
    p_dst_off = p.dst_off;
    p_len = p.len;
}

@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;

@compute @workgroup_size(256)
fn copy_cols(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    read_params();
    let t = gid.x + gid.y * nwg.x * 256u;
    if t >= p_rows * p_len { return; }
    let r = t / p_len;
    let c = t % p_len;
    dst[r * p_dst_cols + p_dst_off + c] = src[r * p_src_cols + p_src_off + c];
}
