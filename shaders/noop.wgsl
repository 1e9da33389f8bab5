// An empty kernel: what one dispatch costs when it does no work (benches/, `--only
// dispatch`). It writes only when n is 0xffffffff, which the bench never passes, so that
// its binding stays in the pipeline's layout.

struct Params {
    n: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> out: array<u32>;

@compute @workgroup_size(64)
fn noop(@builtin(global_invocation_id) gid: vec3<u32>) {
    if p.n == 0xffffffffu {
        out[gid.x] = 1u;
    }
}
