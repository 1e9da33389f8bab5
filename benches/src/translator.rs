//! One latent-translator training iteration as `stage_gan::train_translator` runs it:
//! `critic_steps` (2) critic updates of both critics (WGAN loss with gradient penalty)
//! and one update of both translators (adversarial, feature-preservation and cycle
//! terms), at batch 128 and code width 256 (`TranslatorConfig::default()`), on random
//! codes. Wall time per iteration (synced at its end), dispatches per iteration, and the
//! projection of 600 epochs on 5,000 shapes a domain, for the fused path and the unfused
//! one (`set_fused(false)`) on twin models, iterations alternating in one process.

use crate::row::Row;
use logan_engine::optim::{Adam, AdamConfig};
use logan_engine::{gpu, Result};
use logan_gpu::config::TranslatorConfig;
use logan_gpu::model::translator::LatentGan;
use logan_gpu::stage_gan::{self, GanOptimisers};
use rand::{Rng, SeedableRng};
use std::time::Instant;

const PROJ_SHAPES: usize = 5_000;

struct Bench {
    cfg: TranslatorConfig,
    gan: LatentGan,
    opt: GanOptimisers,
    xa: Vec<f32>,
    xb: Vec<f32>,
    rng: rand::rngs::StdRng,
}

impl Bench {
    fn new(cfg: TranslatorConfig, codes: usize) -> Result<Bench> {
        let gan = LatentGan::new(&cfg)?;
        let adam = |p| Adam::new(p, AdamConfig { lr: cfg.lr, beta1: cfg.beta1, ..AdamConfig::default() });
        let opt = GanOptimisers {
            fa: adam(gan.f_a.params())?,
            fb: adam(gan.f_b.params())?,
            t: adam(gan.translator_params())?,
        };
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let d = cfg.code_dim;
        let xa = (0..codes * d).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let xb = (0..codes * d).map(|_| rng.random_range(-0.5f32..1.5)).collect();
        Ok(Bench { cfg, gan, opt, xa, xb, rng })
    }

    /// One iteration, exactly as `stage_gan::train_translator` runs it.
    fn iteration(&mut self, seed: u32) -> Result<()> {
        let (d, batch) = (self.cfg.code_dim, self.cfg.batch);
        stage_gan::iteration(&self.gan, &mut self.opt, &self.xa, &self.xb, d, batch, &mut self.rng, seed)
            .map_err(|e| logan_engine::EngineError::Device { op: "translator iteration".into(), msg: e.to_string() })?;
        Ok(())
    }
}

/// The kernels that recorded most dispatches between two snapshots, on stderr.
pub fn print_kernels(what: &str, before: &[(&'static str, u64)], after: &[(&'static str, u64)]) {
    let mut diff: Vec<(&str, u64)> = after
        .iter()
        .map(|(k, n)| (*k, n - before.iter().find(|(b, _)| b == k).map_or(0, |(_, m)| *m)))
        .filter(|(_, n)| *n > 0)
        .collect();
    diff.sort_by_key(|d| std::cmp::Reverse(d.1));
    let top: Vec<String> = diff.iter().take(12).map(|(k, n)| format!("{n} {k}")).collect();
    eprintln!("{what}: dispatches by kernel: {}", top.join(", "));
}

/// One path's measurements: dispatches and submits of one iteration, peak memory, times.
struct Measured {
    dispatches: u64,
    submits: u64,
    bind_groups: u64,
    peak: u64,
    times: Vec<f64>,
    /// Process CPU time per device thread (CPU adapters): the time with the machine to itself.
    device: Vec<f64>,
    /// CPU time of the thread that records the iteration (the tape, encoding, submits).
    host: Vec<f64>,
}

impl Measured {
    fn best(&self) -> f64 {
        self.times.iter().cloned().fold(f64::INFINITY, f64::min)
    }
    fn best_device(&self) -> Option<f64> {
        self.device.iter().cloned().reduce(f64::min)
    }
    fn best_host(&self) -> Option<f64> {
        self.host.iter().cloned().reduce(f64::min)
    }
    fn median(&self) -> f64 {
        let mut t = self.times.clone();
        t.sort_by(|a, b| a.partial_cmp(b).unwrap());
        t[t.len() / 2]
    }
}

/// Warms a path up and counts one iteration's dispatches.
fn count(b: &mut Bench, fused: bool, seed: u32) -> Result<Measured> {
    let g = gpu()?;
    logan_engine::set_fused(fused);
    b.iteration(seed)?;
    g.sync()?;
    g.reset_peak();
    let (s0, k0) = (g.stats(), g.dispatches_by_kernel());
    b.iteration(seed + 1)?;
    g.sync()?;
    let s1 = g.stats();
    print_kernels(if fused { "translator, fused" } else { "translator, unfused" }, &k0, &g.dispatches_by_kernel());
    Ok(Measured {
        dispatches: s1.dispatches - s0.dispatches,
        submits: s1.submits - s0.submits,
        bind_groups: s1.bind_groups - s0.bind_groups,
        peak: s1.bytes_peak,
        times: Vec::new(),
        device: Vec::new(),
        host: Vec::new(),
    })
}

fn timed(b: &mut Bench, m: &mut Measured, fused: bool, seed: u32) -> Result<()> {
    let g = gpu()?;
    logan_engine::set_fused(fused);
    g.sync()?;
    let c0 = crate::dense::process_cpu_ns();
    let h0 = crate::dense::thread_cpu_ns();
    let t = Instant::now();
    b.iteration(seed)?;
    g.sync()?;
    m.times.push(t.elapsed().as_secs_f64());
    if let (Some(h0), Some(h1)) = (h0, crate::dense::thread_cpu_ns()) {
        m.host.push((h1 - h0) as f64 * 1e-9);
    }
    if let (Some(c0), Some(c1), true) =
        (c0, crate::dense::process_cpu_ns(), g.info.device_type == wgpu::DeviceType::Cpu)
    {
        m.device.push((c1 - c0) as f64 * 1e-9 / crate::dense::device_threads());
    }
    Ok(())
}

fn run_inner(quick: bool) -> Result<Vec<Row>> {
    let mut cfg = TranslatorConfig::default();
    if quick {
        cfg.batch = 16;
        cfg.code_dim = 64;
        cfg.translator_hidden = vec![64; 4];
        cfg.critic_hidden = vec![64; 3];
    }
    let codes = if quick { 256 } else { PROJ_SHAPES };
    // The two paths train twin models from the same seed, iterations alternating, so
    // that both see the same machine load.
    let mut fused_b = Bench::new(cfg.clone(), codes)?;
    let mut unfused_b = Bench::new(cfg.clone(), codes)?;
    let mut fused = count(&mut fused_b, true, 1)?;
    let mut unfused = count(&mut unfused_b, false, 1)?;
    let reps = if quick { 2 } else { 5 };
    for r in 0..reps {
        let seed = 3 + r as u32;
        timed(&mut unfused_b, &mut unfused, false, seed)?;
        timed(&mut fused_b, &mut fused, true, seed)?;
    }
    logan_engine::set_fused(true);
    let iters = cfg.iterations_per_epoch(PROJ_SHAPES, PROJ_SHAPES);
    let name =
        format!("iteration B={} d={} ({} critic steps + 1 translator step)", cfg.batch, cfg.code_dim, cfg.critic_steps);
    let row = |label: &str, m: &Measured, extra: String| {
        let proj = m.best() * (iters * cfg.epochs) as f64;
        Row::new(format!("{name}, {label}"), m.best() * 1e3, None).note(format!(
            "best of {reps} (median {:.1} ms{}{}); {} dispatches/iter ({} submits, {} bind groups made), peak {:.1} MiB; \
             {} ep x {iters} iter (floor(floor({PROJ_SHAPES}/{})/2)) -> {:.2} h{extra}",
            m.median() * 1e3,
            m.best_device().map_or(String::new(), |d| format!(", device time {:.1} ms", d * 1e3)),
            m.best_host().map_or(String::new(), |h| format!(", host thread {:.1} ms CPU", h * 1e3)),
            m.dispatches,
            m.submits,
            m.bind_groups,
            m.peak as f64 / (1024.0 * 1024.0),
            cfg.epochs,
            cfg.batch,
            proj / 3600.0
        ))
    };
    let speedup = unfused.best() / fused.best();
    let device_speedup = match (unfused.best_device(), fused.best_device()) {
        (Some(u), Some(f)) => format!(", {:.2}x in device time", u / f),
        _ => String::new(),
    };
    eprintln!(
        "translator: fused {:.1} ms/iteration, unfused {:.1} ms ({speedup:.2}x), dispatches {} vs {}",
        fused.best() * 1e3,
        unfused.best() * 1e3,
        fused.dispatches,
        unfused.dispatches
    );
    let mut rows = vec![
        row("fused", &fused, format!("; {speedup:.2}x the unfused path in the same run{device_speedup}")).headline(),
        row("unfused", &unfused, String::new()),
    ];
    // LOGAN_PROFILE=1: one more fused iteration, device time per kernel.
    rows.extend(crate::row::kernel_rows("  iteration", || fused_b.iteration(99))?);
    Ok(rows)
}

pub fn run(quick: bool) -> Vec<Row> {
    match run_inner(quick) {
        Ok(r) => r,
        Err(e) => {
            let _ = gpu().map(|g| g.sync());
            vec![Row::new("iteration", f64::NAN, None).note(format!("failed: {e}"))]
        }
    }
}
