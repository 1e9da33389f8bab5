//! What one dispatch costs, split into host recording and device execution, for an
//! empty kernel (`shaders/noop.wgsl`) and a small elementwise one (an add of 1,024
//! values: one workgroup), with a small buffer copy beside them.
//!
//! - engine: `Gpu::dispatch` N times in a row, timed on the host (parameter upload,
//!   bind group, validation and encoding), then the submit and the wait (device
//!   execution); per dispatch. Fused path: the parameter slot and the bind group are
//!   found in the engine's caches (a training step repeats its dispatches); unfused
//!   path: both made for every dispatch.
//! - raw wgpu, each stage timed alone over N dispatches: bind-group creation; encoding
//!   (set_pipeline, set_bind_group, dispatch_workgroups in one pass); ending the pass and
//!   finishing the encoder (where wgpu validates the pass and records its commands);
//!   submit + wait.
//!
//! Each figure is the median of five runs of N dispatches.

use crate::row::Row;
use logan_engine::device::{Gpu, Kernel, NOOP};
use logan_engine::ops::elementwise::BINARY;
use logan_engine::{gpu, DType, Result, Tensor};
use std::time::Instant;

const PARAM_SLOT: u64 = 256;

/// Seconds per dispatch of each stage.
#[derive(Default, Clone, Copy)]
struct Split {
    bind: f64,
    encode: f64,
    finish: f64,
    device: f64,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn us(s: f64) -> String {
    format!("{:.1} us", s * 1e6)
}

/// One dispatch as the engine records it.
struct Case<'a> {
    kernel: &'a Kernel,
    constants: &'a [(&'a str, f64)],
    params: &'a [u32],
    buffers: &'a [(u32, &'a wgpu::Buffer)],
    groups: [u32; 3],
}

/// The engine's path: (host, device) seconds per dispatch.
fn engine(g: &Gpu, c: &Case, n: usize) -> Result<(f64, f64)> {
    g.sync()?;
    let t = Instant::now();
    for _ in 0..n {
        g.dispatch(c.kernel, c.constants, c.params, c.buffers, c.groups)?;
    }
    let host = t.elapsed().as_secs_f64();
    let t = Instant::now();
    g.sync()?;
    Ok((host / n as f64, t.elapsed().as_secs_f64() / n as f64))
}

/// The same dispatches through wgpu directly, each stage timed alone.
fn raw(g: &Gpu, c: &Case, n: usize) -> Result<Split> {
    g.sync()?;
    let module = g.device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some(c.kernel.name),
        source: wgpu::ShaderSource::Wgsl(c.kernel.source.into()),
    });
    let pipeline = g.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(c.kernel.name),
        layout: None,
        module: &module,
        entry_point: Some(c.kernel.entry),
        compilation_options: wgpu::PipelineCompilationOptions {
            constants: c.constants,
            zero_initialize_workgroup_memory: false,
        },
        cache: None,
    });
    let params = g.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("bench-params"),
        size: PARAM_SLOT * n as u64,
        usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let mut slot = [0u32; (PARAM_SLOT / 4) as usize];
    slot[..c.params.len()].copy_from_slice(c.params);
    for i in 0..n as u64 {
        g.queue.write_buffer(&params, i * PARAM_SLOT, bytemuck::cast_slice(&slot));
    }
    let layout = pipeline.get_bind_group_layout(0);
    let t = Instant::now();
    let binds: Vec<wgpu::BindGroup> = (0..n as u64)
        .map(|i| {
            let mut entries = vec![wgpu::BindGroupEntry {
                binding: 0,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: &params,
                    offset: i * PARAM_SLOT,
                    size: wgpu::BufferSize::new(PARAM_SLOT),
                }),
            }];
            for (b, buf) in c.buffers {
                entries.push(wgpu::BindGroupEntry { binding: *b, resource: buf.as_entire_binding() });
            }
            g.device.create_bind_group(&wgpu::BindGroupDescriptor { label: None, layout: &layout, entries: &entries })
        })
        .collect();
    let bind = t.elapsed().as_secs_f64();
    let mut enc = g.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("bench") });
    let t = Instant::now();
    let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: None, timestamp_writes: None });
    for b in &binds {
        pass.set_pipeline(&pipeline);
        pass.set_bind_group(0, b, &[]);
        pass.dispatch_workgroups(c.groups[0], c.groups[1], c.groups[2]);
    }
    let encode = t.elapsed().as_secs_f64();
    let t = Instant::now();
    drop(pass);
    let cmd = enc.finish();
    let finish = t.elapsed().as_secs_f64();
    let t = Instant::now();
    g.queue.submit([cmd]);
    g.device
        .poll(wgpu::PollType::wait_indefinitely())
        .map_err(|e| logan_engine::EngineError::DeviceLost(e.to_string()))?;
    let device = t.elapsed().as_secs_f64();
    g.check()?;
    let k = n as f64;
    Ok(Split { bind: bind / k, encode: encode / k, finish: finish / k, device: device / k })
}

/// N copies of `bytes` between two buffers: (record, device) seconds per copy.
fn copies(g: &Gpu, src: &wgpu::Buffer, dst: &wgpu::Buffer, bytes: u64, n: usize) -> Result<(f64, f64)> {
    g.sync()?;
    let t = Instant::now();
    let mut enc = g.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("bench") });
    for _ in 0..n {
        enc.copy_buffer_to_buffer(src, 0, dst, 0, bytes);
    }
    let cmd = enc.finish();
    let host = t.elapsed().as_secs_f64();
    let t = Instant::now();
    g.queue.submit([cmd]);
    g.device
        .poll(wgpu::PollType::wait_indefinitely())
        .map_err(|e| logan_engine::EngineError::DeviceLost(e.to_string()))?;
    g.check()?;
    Ok((host / n as f64, t.elapsed().as_secs_f64() / n as f64))
}

fn case_rows(g: &Gpu, label: &str, c: &Case, n: usize, reps: usize) -> Result<Vec<Row>> {
    // Warm-up: pipelines, pool, first binds.
    engine(g, c, 16)?;
    raw(g, c, 16)?;
    let (mut eh, mut ed, mut uh, mut ud) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut splits = Vec::new();
    for _ in 0..reps {
        let (h, d) = engine(g, c, n)?;
        eh.push(h);
        ed.push(d);
        logan_engine::set_fused(false);
        let r = engine(g, c, n);
        logan_engine::set_fused(true);
        let (h, d) = r?;
        uh.push(h);
        ud.push(d);
        splits.push(raw(g, c, n)?);
    }
    let (h, d) = (median(eh), median(ed));
    let (hu, du) = (median(uh), median(ud));
    let s = Split {
        bind: median(splits.iter().map(|s| s.bind).collect()),
        encode: median(splits.iter().map(|s| s.encode).collect()),
        finish: median(splits.iter().map(|s| s.finish).collect()),
        device: median(splits.iter().map(|s| s.device).collect()),
    };
    let raw_total = s.bind + s.encode + s.finish + s.device;
    Ok(vec![
        Row::new(format!("{label}: engine dispatch, cached"), (h + d) * 1e3, None).note(format!(
            "per dispatch of {n} in one pass: host {} (cached params and bind group, encoding), device {} \
             (submit + run)",
            us(h),
            us(d)
        )),
        Row::new(format!("{label}: engine dispatch, unfused"), (hu + du) * 1e3, None).note(format!(
            "per dispatch: host {} (params written, bind group made, encoding), device {}",
            us(hu),
            us(du)
        )),
        Row::new(format!("{label}: raw wgpu, split"), raw_total * 1e3, None).note(format!(
            "bind group {}, encode {}, end pass + finish {}, submit + run {}",
            us(s.bind),
            us(s.encode),
            us(s.finish),
            us(s.device)
        )),
    ])
}

fn run_inner(quick: bool) -> Result<Vec<Row>> {
    let g = gpu()?;
    let (n, reps) = if quick { (200, 3) } else { (2000, 5) };
    let mut rows = Vec::new();

    let sink = Tensor::empty(&[64], DType::U32, "bench")?;
    let noop = Case { kernel: &NOOP, constants: &[], params: &[0], buffers: &[(1, sink.buffer())], groups: [1, 1, 1] };
    rows.extend(case_rows(g, "noop", &noop, n, reps)?);
    // The headline (`gpu-check.sh`'s summary): an empty kernel through the engine.
    rows[0].headline = true;

    let x = Tensor::from_f32(&vec![1.0; 1024], &[1024])?;
    let y = Tensor::from_f32(&vec![2.0; 1024], &[1024])?;
    let out = Tensor::empty(&[1024], DType::F32, "bench")?;
    let add = Case {
        kernel: &BINARY,
        constants: &[("BINARY", 0.0), ("BROADCAST", 0.0), ("V4", 1.0)],
        params: &[1024, 1, 0, 0, 0, 0],
        buffers: &[
            (1, x.buffer()),
            (2, y.buffer()),
            (3, out.buffer()),
            (4, x.buffer()),
            (5, y.buffer()),
            (6, out.buffer()),
        ],
        groups: [1, 1, 1],
    };
    rows.extend(case_rows(g, "add 1024", &add, n, reps)?);

    copies(g, x.buffer(), out.buffer(), 4096, 16)?;
    let (mut ch, mut cd) = (Vec::new(), Vec::new());
    for _ in 0..reps {
        let (h, d) = copies(g, x.buffer(), out.buffer(), 4096, n)?;
        ch.push(h);
        cd.push(d);
    }
    let (h, d) = (median(ch), median(cd));
    rows.push(Row::new("copy 4 KiB", (h + d) * 1e3, None).note(format!(
        "per copy of {n} in one encoder: host {} (record + finish), device {}",
        us(h),
        us(d)
    )));
    Ok(rows)
}

pub fn run(quick: bool) -> Vec<Row> {
    match run_inner(quick) {
        Ok(r) => r,
        Err(e) => {
            let _ = gpu().map(|g| g.sync());
            vec![Row::new("dispatch", f64::NAN, None).note(format!("failed: {e}"))]
        }
    }
}
