//! The `info` command: the build, the adapter and the devices wgpu sees.

use crate::error::Result;

pub fn print_info() -> Result<()> {
    use std::io::Write;
    let g = logan_engine::gpu()?;
    let mut out = String::new();
    let i = &g.info;
    out.push_str(&format!("adapter:  {}", i.name));
    out.push('\n');
    out.push_str(&format!("backend:  {:?}", i.backend));
    out.push('\n');
    out.push_str(&format!("type:     {:?}", i.device_type));
    out.push('\n');
    out.push_str(&format!("driver:   {} {}", i.driver, i.driver_info));
    out.push('\n');
    let l = &g.limits;
    out.push_str(&format!(
        "limits:   max storage binding {} bytes, max buffer {} bytes, {} storage buffers per stage,",
        l.max_storage_buffer_binding_size, l.max_buffer_size, l.max_storage_buffers_per_shader_stage
    ));
    out.push('\n');
    out.push_str(&format!(
        "          {} invocations per workgroup, {} bytes workgroup memory, {} workgroups per dimension",
        l.max_compute_invocations_per_workgroup,
        l.max_compute_workgroup_storage_size,
        l.max_compute_workgroups_per_dimension
    ));
    out.push('\n');
    out.push_str(&format!(
        "          {} bytes per uniform binding, subgroups of {} to {} invocations",
        l.max_uniform_buffer_binding_size, i.subgroup_min_size, i.subgroup_max_size
    ));
    out.push('\n');
    out.push_str(&format!("features: {:?}", g.features));
    out.push('\n');
    // Which matmul kernel the grouped-MLP layer (65536x128 @ 128x128) gets here.
    out.push_str(&format!(
        "matmul:   {:?} for 65536x128 @ 128x128",
        logan_engine::ops::matmul::plan_for(g, 65536, 128, 128, false, false)
    ));
    out.push('\n');
    let others: Vec<String> =
        logan_engine::device::list_adapters().into_iter().map(|a| format!("{} ({:?})", a.name, a.backend)).collect();
    out.push_str(&format!("all adapters: {}", others.join(", ")));
    out.push('\n');
    // A closed pipe (`| head`) is not an error worth a panic.
    let _ = std::io::stdout().write_all(out.as_bytes());
    Ok(())
}
