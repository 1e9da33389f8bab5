//! One latent-translator training iteration as `stage_gan::train_translator` runs it:
//! `critic_steps` (2) critic updates of both critics (WGAN loss with gradient penalty)
//! and one update of both translators (adversarial, feature-preservation and cycle
//! terms), at batch 128 and code width 256 (`TranslatorConfig::default()`), on random
//! codes. Wall time per iteration (synced at its end), dispatches per iteration, and the
//! projection of 600 epochs on 5,000 shapes a domain.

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

fn run_inner(quick: bool) -> Result<Row> {
    let g = gpu()?;
    let mut cfg = TranslatorConfig::default();
    if quick {
        cfg.batch = 16;
        cfg.code_dim = 64;
        cfg.translator_hidden = vec![64; 4];
        cfg.critic_hidden = vec![64; 3];
    }
    let mut b = Bench::new(cfg.clone(), if quick { 256 } else { PROJ_SHAPES })?;
    b.iteration(1)?;
    g.sync()?;
    g.reset_peak();
    let s0 = g.stats();
    let k0 = g.dispatches_by_kernel();
    b.iteration(2)?;
    g.sync()?;
    let s1 = g.stats();
    print_kernels("translator iteration", &k0, &g.dispatches_by_kernel());
    let reps = if quick { 2 } else { 5 };
    let mut times = Vec::new();
    for r in 0..reps {
        let t = Instant::now();
        b.iteration(3 + r as u32)?;
        g.sync()?;
        times.push(t.elapsed().as_secs_f64());
    }
    times.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let (best, median) = (times[0], times[times.len() / 2]);
    let iters = cfg.iterations_per_epoch(PROJ_SHAPES, PROJ_SHAPES);
    let proj = best * (iters * cfg.epochs) as f64;
    eprintln!(
        "translator: {:.1} ms/iteration; {} epochs x {iters} iterations on {PROJ_SHAPES} shapes -> {:.2} h",
        best * 1e3,
        cfg.epochs,
        proj / 3600.0
    );
    Ok(Row::new(
        format!("iteration B={} d={} ({} critic steps + 1 translator step)", cfg.batch, cfg.code_dim, cfg.critic_steps),
        best * 1e3,
        None,
    )
    .note(format!(
        "best of {reps} (median {:.1} ms); {} dispatches/iter ({} submits), peak {:.1} MiB; {} ep x {iters} iter \
         (floor(floor({PROJ_SHAPES}/{})/2)) -> {:.2} h",
        median * 1e3,
        s1.dispatches - s0.dispatches,
        s1.submits - s0.submits,
        s1.bytes_peak as f64 / (1024.0 * 1024.0),
        cfg.epochs,
        cfg.batch,
        proj / 3600.0
    )))
}

pub fn run(quick: bool) -> Vec<Row> {
    match run_inner(quick) {
        Ok(r) => vec![r],
        Err(e) => {
            let _ = gpu().map(|g| g.sync());
            vec![Row::new("iteration", f64::NAN, None).note(format!("failed: {e}"))]
        }
    }
}
