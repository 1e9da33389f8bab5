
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
