// FMA-bound kernel: the device's practical f32 peak. Each invocation keeps 8 independent
// vec4 accumulators and runs p.iters trips of ROUNDS x 8 vec4 FMAs (64 ROUNDS flops a
// trip; 1 to 4 rounds: llvmpipe spends a good part of a 1-round trip on the loop itself).
// Multiplier and addend come from the uniform buffer and the starting values from the
// invocation id, so nothing folds; the sum is written out so nothing is dead.

struct Params {
    iters: u32,
    mul_bits: u32,
    add_bits: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> out: array<f32>;

override WG: u32 = 64u;
override ROUNDS: u32 = 4u;

fn index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

// An invocation's first accumulator: from its index, so nothing folds.
fn first(i: u32) -> vec4<f32> {
    let x = f32(i & 1023u) * 1e-6;
    return vec4<f32>(x, x + 1.0, x + 2.0, x + 3.0);
}

@compute @workgroup_size(WG)
fn fma_peak(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = index(gid, nwg);
    let m = vec4<f32>(bitcast<f32>(p.mul_bits));
    let d = vec4<f32>(bitcast<f32>(p.add_bits));
    var a0 = first(i);
    var a1 = a0 + 4.0;
    var a2 = a0 + 8.0;
    var a3 = a0 + 12.0;
    var a4 = a0 + 16.0;
    var a5 = a0 + 20.0;
    var a6 = a0 + 24.0;
    var a7 = a0 + 28.0;
    let iters = p.iters; // read once (on llvmpipe a storage load per lane)
    for (var it = 0u; it < iters; it++) {
        // ROUNDS rounds of 8 vec4 FMAs (64 flops each) a trip.
        a0 = fma(a0, m, d); a1 = fma(a1, m, d); a2 = fma(a2, m, d); a3 = fma(a3, m, d);
        a4 = fma(a4, m, d); a5 = fma(a5, m, d); a6 = fma(a6, m, d); a7 = fma(a7, m, d);
        if ROUNDS > 1u {
            a0 = fma(a0, m, d); a1 = fma(a1, m, d); a2 = fma(a2, m, d); a3 = fma(a3, m, d);
            a4 = fma(a4, m, d); a5 = fma(a5, m, d); a6 = fma(a6, m, d); a7 = fma(a7, m, d);
        }
        if ROUNDS > 2u {
            a0 = fma(a0, m, d); a1 = fma(a1, m, d); a2 = fma(a2, m, d); a3 = fma(a3, m, d);
            a4 = fma(a4, m, d); a5 = fma(a5, m, d); a6 = fma(a6, m, d); a7 = fma(a7, m, d);
        }
        if ROUNDS > 3u {
            a0 = fma(a0, m, d); a1 = fma(a1, m, d); a2 = fma(a2, m, d); a3 = fma(a3, m, d);
            a4 = fma(a4, m, d); a5 = fma(a5, m, d); a6 = fma(a6, m, d); a7 = fma(a7, m, d);
        }
    }
    let s = (a0 + a1) + (a2 + a3) + (a4 + a5) + (a6 + a7);
    out[i] = s.x + s.y + s.z + s.w;
}

// The same with 3 vec4 accumulators and 12 rounds a trip (36 vec4 FMAs): on llvmpipe
// (8 lanes in 256-bit registers, a vec4 is 4 of them) 8 accumulators need 32 registers
// and spill, and 3 do not: in one run 35 GFLOP/s against the 8-accumulator kernel's 23
// (2 accumulators 34, 4 accumulators 21). The bench takes the faster of the two as the peak.
@compute @workgroup_size(WG)
fn fma_peak3(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    var a0 = first(index(gid, nwg));
    var a1 = a0 + 4.0;
    var a2 = a0 + 8.0;
    let m = vec4<f32>(bitcast<f32>(p.mul_bits));
    let d = vec4<f32>(bitcast<f32>(p.add_bits));
    let trips = p.iters;
    for (var it = 0u; it < trips; it++) {
        a0 = fma(a0, m, d); a1 = fma(a1, m, d); a2 = fma(a2, m, d);
        a0 = fma(a0, m, d); a1 = fma(a1, m, d); a2 = fma(a2, m, d);
        a0 = fma(a0, m, d); a1 = fma(a1, m, d); a2 = fma(a2, m, d);
        a0 = fma(a0, m, d); a1 = fma(a1, m, d); a2 = fma(a2, m, d);
        a0 = fma(a0, m, d); a1 = fma(a1, m, d); a2 = fma(a2, m, d);
        a0 = fma(a0, m, d); a1 = fma(a1, m, d); a2 = fma(a2, m, d);
        a0 = fma(a0, m, d); a1 = fma(a1, m, d); a2 = fma(a2, m, d);
        a0 = fma(a0, m, d); a1 = fma(a1, m, d); a2 = fma(a2, m, d);
        a0 = fma(a0, m, d); a1 = fma(a1, m, d); a2 = fma(a2, m, d);
        a0 = fma(a0, m, d); a1 = fma(a1, m, d); a2 = fma(a2, m, d);
        a0 = fma(a0, m, d); a1 = fma(a1, m, d); a2 = fma(a2, m, d);
        a0 = fma(a0, m, d); a1 = fma(a1, m, d); a2 = fma(a2, m, d);
    }
    let s = a0 + a1 + a2;
    out[index(gid, nwg)] = s.x + s.y + s.z + s.w;
}
