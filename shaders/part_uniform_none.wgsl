
// Appended to bn_layer.wgsl where the operand stays in storage (GPUs: no uniform copy),
// so that its forward binds no uniform chunks; uniform_b4 and uniform_rows are never
// called.
const UNIFORM_AVAILABLE: bool = false;

fn uniform_b4(c: u32, i: u32) -> vec4<f32> {
    return vec4<f32>(0.0);
}

fn uniform_rows(c: u32, k4: u32, n4: u32) -> vec2<u32> {
    return vec2<u32>(0u, k4);
}
