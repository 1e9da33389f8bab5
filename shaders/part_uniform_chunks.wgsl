
// Appended to matmul_sg.wgsl and, on llvmpipe, to bn_layer.wgsl: the uniform staging
// buffer's four 64 KiB chunks (bindings 8 .. 11, Gpu::uniform_chunk_bindings), where the
// host copies an operand (a weight) before the dispatch. On llvmpipe a uniform load is a
// plain gather; a storage load is a loop over the 8 lanes.
const UNIFORM_AVAILABLE: bool = true;

@group(0) @binding(8) var<uniform> bu0: array<vec4<f32>, 4096>;
@group(0) @binding(9) var<uniform> bu1: array<vec4<f32>, 4096>;
@group(0) @binding(10) var<uniform> bu2: array<vec4<f32>, 4096>;
@group(0) @binding(11) var<uniform> bu3: array<vec4<f32>, 4096>;

// vec4 i of the copy, which is in chunk c: a constant at every call (the callers loop
// once per chunk), so the switch folds away. llvmpipe runs both sides of a branch under
// masks, so choosing the chunk per load would pay for every chunk's load (measured: 2x
// slower with 4 chunks).
// The kq range (4 k a step) of chunk c where B ([K, N], n4 vec4 a row) fills more than
// one chunk: 4096 / n4 whole rows each, a multiple of 4 (ops/matmul.rs: uniform_chunks).
fn uniform_rows(c: u32, k4: u32, n4: u32) -> vec2<u32> {
    let per = 4096u / n4 / 4u;
    return vec2<u32>(min(c * per, k4), min((c + 1u) * per, k4));
}

fn uniform_b4(c: u32, i: u32) -> vec4<f32> {
    let j = i - c * 4096u;
    switch c {
        case 0u: {
            return bu0[j];
        }
        case 1u: {
            return bu1[j];
        }
        case 2u: {
            return bu2[j];
        }
        default: {
            return bu3[j];
        }
    }
}
