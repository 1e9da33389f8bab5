
// Appended to emd_auction.wgsl on devices without subgroups (see SHARE there), and to
// bn_layer.wgsl off llvmpipe and for its backward passes: sharing is off whatever the
// host asks, so share8 is never called.
const SHARE_AVAILABLE: bool = false;

fn share8(v: vec4<f32>) -> array<vec4<f32>, 8> {
    return array<vec4<f32>, 8>(v, v, v, v, v, v, v, v);
}

fn share_any(x: bool) -> bool {
    return x;
}

fn share_xor_f32(v: f32, mask: u32) -> f32 {
    return v;
}

fn share_xor_u32(v: u32, mask: u32) -> u32 {
    return v;
}

fn share_first_u32(v: u32) -> u32 {
    return v;
}

fn share8_u32(v: vec4<u32>) -> array<vec4<u32>, 8> {
    return array<vec4<u32>, 8>(v, v, v, v, v, v, v, v);
}

fn share_sum_u32(v: u32) -> u32 {
    return v;
}

fn share_prefix_u32(v: u32) -> u32 {
    return 0u;
}
