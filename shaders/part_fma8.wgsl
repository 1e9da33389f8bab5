
// Appended to matmul_sg.wgsl and bn_layer.wgsl: the FMAs of an 8-row block, for TQ (1 or
// 2, an override of the shader) vec4 column groups per invocation.

// acc (4 columns of one row) += x (4 k) * b (4 k x 4 columns).
fn fma_row(acc: vec4<f32>, x: vec4<f32>, b: array<vec4<f32>, 4>) -> vec4<f32> {
    var s = fma(vec4<f32>(x.x), b[0], acc);
    s = fma(vec4<f32>(x.y), b[1], s);
    s = fma(vec4<f32>(x.z), b[2], s);
    return fma(vec4<f32>(x.w), b[3], s);
}

// 8 rows x (4 TQ) columns: acc[2 r + t] += x[r] * (column group t of b). Written out so
// that acc is only indexed by constants (llvmpipe keeps it out of memory where it can).
fn fma8(acc: array<vec4<f32>, 16>, x: array<vec4<f32>, 8>, b0: array<vec4<f32>, 4>, b1: array<vec4<f32>, 4>) -> array<vec4<f32>, 16> {
    var s = acc;
    s[0] = fma_row(s[0], x[0], b0);
    s[2] = fma_row(s[2], x[1], b0);
    s[4] = fma_row(s[4], x[2], b0);
    s[6] = fma_row(s[6], x[3], b0);
    s[8] = fma_row(s[8], x[4], b0);
    s[10] = fma_row(s[10], x[5], b0);
    s[12] = fma_row(s[12], x[6], b0);
    s[14] = fma_row(s[14], x[7], b0);
    if TQ > 1u {
        s[1] = fma_row(s[1], x[0], b1);
        s[3] = fma_row(s[3], x[1], b1);
        s[5] = fma_row(s[5], x[2], b1);
        s[7] = fma_row(s[7], x[3], b1);
        s[9] = fma_row(s[9], x[4], b1);
        s[11] = fma_row(s[11], x[5], b1);
        s[13] = fma_row(s[13], x[6], b1);
        s[15] = fma_row(s[15], x[7], b1);
    }
    return s;
}
