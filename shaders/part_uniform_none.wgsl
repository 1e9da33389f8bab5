
// Appended to bn_layer.wgsl where the operand stays in storage (GPUs: no uniform copy),
// so that its forward binds no uniform chunks; uniform_b4 is never called.
const UNIFORM_AVAILABLE: bool = false;

fn uniform_b4(c: u32, i: u32) -> vec4<f32> {
    return vec4<f32>(0.0);
}
