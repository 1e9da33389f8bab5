
// Appended to emd_auction.wgsl on devices with subgroups (see SHARE there) and to
// matmul_sg.wgsl and (llvmpipe) bn_layer.wgsl.
const SHARE_AVAILABLE: bool = true;

// Every lane's v, from registers (the workgroup is one subgroup of 8): one vector
// shuffle each on llvmpipe.
fn share8(v: vec4<f32>) -> array<vec4<f32>, 8> {
    var w: array<vec4<f32>, 8>;
    w[0] = subgroupBroadcast(v, 0u);
    w[1] = subgroupBroadcast(v, 1u);
    w[2] = subgroupBroadcast(v, 2u);
    w[3] = subgroupBroadcast(v, 3u);
    w[4] = subgroupBroadcast(v, 4u);
    w[5] = subgroupBroadcast(v, 5u);
    w[6] = subgroupBroadcast(v, 6u);
    w[7] = subgroupBroadcast(v, 7u);
    return w;
}

// The auction's other subgroup helpers (workgroup = one subgroup of 8).
fn share_any(x: bool) -> bool {
    return subgroupAny(x);
}

fn share_xor_f32(v: f32, mask: u32) -> f32 {
    return subgroupShuffleXor(v, mask);
}

fn share_xor_u32(v: u32, mask: u32) -> u32 {
    return subgroupShuffleXor(v, mask);
}

fn share_first_u32(v: u32) -> u32 {
    return subgroupBroadcast(v, 0u);
}

// share8 of u32 words: broadcasts move bits unchanged, so any pattern passes.
fn share8_u32(v: vec4<u32>) -> array<vec4<u32>, 8> {
    let w = share8(bitcast<vec4<f32>>(v));
    return array<vec4<u32>, 8>(
        bitcast<vec4<u32>>(w[0]),
        bitcast<vec4<u32>>(w[1]),
        bitcast<vec4<u32>>(w[2]),
        bitcast<vec4<u32>>(w[3]),
        bitcast<vec4<u32>>(w[4]),
        bitcast<vec4<u32>>(w[5]),
        bitcast<vec4<u32>>(w[6]),
        bitcast<vec4<u32>>(w[7]),
    );
}

fn share_sum_u32(v: u32) -> u32 {
    return subgroupAdd(v);
}

fn share_prefix_u32(v: u32) -> u32 {
    return subgroupExclusiveAdd(v);
}
