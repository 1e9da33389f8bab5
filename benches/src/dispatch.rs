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
//!
//! On llvmpipe, the same cases once more in a child process with `LP_NUM_THREADS=0`,
//! where llvmpipe runs the workgroups on its queue thread: the difference is what the
//! hand-off to its worker threads and back costs a dispatch (on a 2-core machine most of
//! a small dispatch's device time).
//!
//! Then what a lane's load of a vec4 costs from each kind of binding (storage buffer,
//! uniform array, sampled texture), lane-varying addresses, in a loop of 2,048 loads a
//! lane over 512 workgroups of 8: the kernel's time per lane-load, best of five, beside
//! the same loop with no load. On llvmpipe a storage load is a loop over the lanes.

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
        Row::new(cached_name(label), (h + d) * 1e3, None).note(format!(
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
    if std::env::var_os(CHILD).is_some() {
        // The hand-off child: its parent reads only the rows above.
        return Ok(rows);
    }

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
    rows.extend(load_rows(g, reps)?);
    rows.extend(handoff_rows(g, &rows, quick));
    Ok(rows)
}

/// Set in the child that [`handoff_rows`] starts, so that it starts none itself and
/// measures only the dispatch cases.
const CHILD: &str = "LOGAN_BENCH_DISPATCH_CHILD";

/// The name of a case's fused-path row (what [`handoff_rows`] matches on).
fn cached_name(label: &str) -> String {
    format!("{label}: engine dispatch, cached")
}

/// On llvmpipe (with its thread pool): this module's engine rows again from a child
/// process with `LP_NUM_THREADS=0` (the same sizes), beside this process's. Empty elsewhere.
fn handoff_rows(g: &Gpu, here: &[Row], quick: bool) -> Vec<Row> {
    let pool = std::env::var("LP_NUM_THREADS").map_or(true, |v| v.trim() != "0");
    if !g.info.name.contains("llvmpipe") || !pool {
        return Vec::new();
    }
    let mut args = vec!["--only", "dispatch", "--json"];
    if quick {
        args.push("--quick");
    }
    let child = std::env::current_exe().and_then(|exe| {
        std::process::Command::new(exe)
            .args(&args)
            .env("LP_NUM_THREADS", "0")
            .env(CHILD, "1")
            .stderr(std::process::Stdio::null())
            .output()
    });
    let rows = match child {
        Ok(out) if out.status.success() => serde_json::from_slice::<serde_json::Value>(&out.stdout).ok(),
        _ => None,
    };
    let Some(rows) = rows.as_ref().and_then(|d| d["rows"].as_array()) else {
        return vec![Row::new("hand-off (LP_NUM_THREADS=0 child)", f64::NAN, None)
            .note("failed: the child process gave no rows")];
    };
    let mut out = Vec::new();
    for case in ["noop", "add 1024"] {
        let name = cached_name(case);
        let there = rows.iter().find(|r| r["name"] == name.as_str()).and_then(|r| r["gpu_ms"].as_f64());
        let mine = here.iter().find(|r| r.name == name).map(|r| r.gpu_ms);
        if let (Some(there), Some(mine)) = (there, mine) {
            out.push(Row::new(format!("{case}: without the thread hand-off"), there, None).note(format!(
                "LP_NUM_THREADS=0 (a child process): {} a dispatch against {} here, so the \
                 hand-off to llvmpipe's worker threads and back is about {}",
                us(there / 1e3),
                us(mine / 1e3),
                us((mine - there) / 1e3)
            )));
        }
    }
    out
}

/// The load probe's loop; `LOAD` is the expression of one vec4 at `idx`.
const LOAD_BODY: &str = r#"
@group(0) @binding(1) var<storage, read_write> out: array<f32>;
@compute @workgroup_size(8)
fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(local_invocation_index) l: u32) {
    var acc = vec4<f32>(0.0);
    for (var j = 0u; j < 2048u; j += 1u) {
        let idx = (j * 8u + l * 5u + g.x) & 4095u;
        acc += LOAD;
    }
    out[g.x] = acc.x + acc.y + acc.z + acc.w;
}
"#;

/// Seconds per lane-load of a vec4 from each binding kind (see the module doc).
fn load_rows(g: &Gpu, reps: usize) -> Result<Vec<Row>> {
    use wgpu::util::DeviceExt;
    let dev = &g.device;
    let data: Vec<f32> = (0..4096 * 4).map(|i| (i % 97) as f32 * 0.01).collect();
    let bytes: &[u8] = bytemuck::cast_slice(&data);
    let init =
        |usage| dev.create_buffer_init(&wgpu::util::BufferInitDescriptor { label: None, contents: bytes, usage });
    let (sbuf, ubuf) = (init(wgpu::BufferUsages::STORAGE), init(wgpu::BufferUsages::UNIFORM));
    let out = Tensor::empty(&[8 * 512], DType::F32, "bench")?;
    let tex = dev.create_texture_with_data(
        &g.queue,
        &wgpu::TextureDescriptor {
            label: None,
            size: wgpu::Extent3d { width: 64, height: 64, depth_or_array_layers: 1 },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: wgpu::TextureFormat::Rgba32Float,
            usage: wgpu::TextureUsages::TEXTURE_BINDING,
            view_formats: &[],
        },
        wgpu::util::TextureDataOrder::LayerMajor,
        bytes,
    );
    let view = tex.create_view(&Default::default());
    let storage = wgpu::BindingType::Buffer {
        ty: wgpu::BufferBindingType::Storage { read_only: true },
        has_dynamic_offset: false,
        min_binding_size: None,
    };
    let cases: [(&str, &str, &str, wgpu::BindingType, wgpu::BindingResource); 5] = [
        ("none (the loop alone)", "", "vec4<f32>(f32(idx))", storage, sbuf.as_entire_binding()),
        (
            "storage buffer",
            "@group(0) @binding(0) var<storage, read> src: array<vec4<f32>>;",
            "src[idx]",
            storage,
            sbuf.as_entire_binding(),
        ),
        (
            "storage buffer, same address in all lanes",
            "@group(0) @binding(0) var<storage, read> src: array<vec4<f32>>;",
            "src[(j * 8u) & 4095u]",
            storage,
            sbuf.as_entire_binding(),
        ),
        (
            "uniform array (64 KiB)",
            "@group(0) @binding(0) var<uniform> src: array<vec4<f32>, 4096>;",
            "src[idx]",
            wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            ubuf.as_entire_binding(),
        ),
        (
            "sampled texture (textureLoad)",
            "@group(0) @binding(0) var src: texture_2d<f32>;",
            "textureLoad(src, vec2<i32>(i32(idx & 63u), i32(idx >> 6u)), 0)",
            wgpu::BindingType::Texture {
                sample_type: wgpu::TextureSampleType::Float { filterable: false },
                view_dimension: wgpu::TextureViewDimension::D2,
                multisampled: false,
            },
            wgpu::BindingResource::TextureView(&view),
        ),
    ];
    let loads = 512.0 * 8.0 * 2048.0;
    let mut rows = Vec::new();
    for (name, decl, load, ty, res) in cases {
        let src = format!("{decl}\n{}", LOAD_BODY.replace("LOAD", load));
        let module = dev.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("bench load"),
            source: wgpu::ShaderSource::Wgsl(src.into()),
        });
        let entry = |binding, ty| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty,
            count: None,
        };
        let out_ty = wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Storage { read_only: false },
            has_dynamic_offset: false,
            min_binding_size: None,
        };
        let bgl = dev.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: None,
            entries: &[entry(0, ty), entry(1, out_ty)],
        });
        let layout = dev.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: None,
            bind_group_layouts: &[Some(&bgl)],
            immediate_size: 0,
        });
        let pipe = dev.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some("bench load"),
            layout: Some(&layout),
            module: &module,
            entry_point: Some("main"),
            compilation_options: Default::default(),
            cache: None,
        });
        let bg = dev.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout: &bgl,
            entries: &[
                wgpu::BindGroupEntry { binding: 0, resource: res },
                wgpu::BindGroupEntry { binding: 1, resource: out.buffer().as_entire_binding() },
            ],
        });
        let mut best = f64::INFINITY;
        // The first run compiles the pipeline.
        for rep in 0..=reps {
            let mut enc = dev.create_command_encoder(&Default::default());
            {
                let mut pass = enc.begin_compute_pass(&Default::default());
                pass.set_pipeline(&pipe);
                pass.set_bind_group(0, &bg, &[]);
                pass.dispatch_workgroups(512, 1, 1);
            }
            let t = Instant::now();
            g.queue.submit([enc.finish()]);
            g.sync()?;
            if rep > 0 {
                best = best.min(t.elapsed().as_secs_f64());
            }
        }
        rows.push(Row::new(format!("load vec4: {name}"), best * 1e3, None).note(format!(
            "{:.2} ns per lane-load (lane-varying address unless said), 512 workgroups of 8, 2,048 loads a lane; one dispatch",
            best * 1e9 / loads
        )));
    }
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
