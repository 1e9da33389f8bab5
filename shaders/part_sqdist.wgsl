
// Appended to the point-cloud shaders (fps, ball_query, chamfer, emd_auction), which
// declare `p` with a u32 field `zero` that the host sets to 0, and call sqdist_init()
// first in every entry point.
//
// Squared distance dx*dx + dy*dy + dz*dz with every product rounded on its own: each
// product passes through an integer OR with a zero only known at run time (p.zero), so
// no driver can contract it into an fma (Vulkan allows contracting a * b + c, and GPU
// compilers do; lavapipe was measured to evaluate even WGSL fma() unfused, so an
// explicit fma is no portable answer). The CPU reference computes the same unfused
// expression, so both agree bit for bit.
//
// The zero is read from `p` once per invocation (sqdist_init) into a private copy: where
// `p` is a storage buffer (llvmpipe), a read of p.zero inside a scan loop is a storage
// load per distance, a loop over the 8 lanes (measured: about 8% of the EMD bid scan).
//
// Where the device is known to round every product on its own anyway (llvmpipe: its
// JIT code has no fused multiply-add at all, not even for WGSL fma()), the host rewrites
// SQDIST_GUARD to false (device.rs: unguarded_sqdist), which drops the three ORs per
// distance (about a tenth of the EMD bid scan's instructions there); same bits.
const SQDIST_GUARD: bool = true;
var<private> sq_zero: u32;

fn sqdist_init() {
    sq_zero = p.zero;
}

fn sqdist(ax: f32, ay: f32, az: f32, bx: f32, by: f32, bz: f32) -> f32 {
    let dx = ax - bx;
    let dy = ay - by;
    let dz = az - bz;
    if !SQDIST_GUARD {
        return dx * dx + dy * dy + dz * dz;
    }
    let xx = bitcast<f32>(bitcast<u32>(dx * dx) | sq_zero);
    let yy = bitcast<f32>(bitcast<u32>(dy * dy) | sq_zero);
    let zz = bitcast<f32>(bitcast<u32>(dz * dz) | sq_zero);
    return xx + yy + zz;
}
