//! One latent-translator training iteration as `stage_gan::train_translator` runs it:
//! `critic_steps` (2) critic updates of both critics (WGAN loss with gradient penalty)
//! and one update of both translators (adversarial, feature-preservation and cycle
//! terms), at batch 128 and code width 256 (`TranslatorConfig::default()`), on random
//! codes. Wall time per iteration (synced at its end), dispatches per iteration, and the
//! projection of 600 epochs on 5,000 shapes a domain.

use crate::row::Row;
use logan_engine::optim::{Adam, AdamConfig};
use logan_engine::{gpu, grad, no_grad, ops, Result, Tensor};
use logan_gpu::config::TranslatorConfig;
use logan_gpu::model::translator::{critic_loss, cycle, feature_preservation, LatentGan};
use rand::{Rng, SeedableRng};
use std::time::Instant;

const PROJ_SHAPES: usize = 5_000;

struct Bench {
    cfg: TranslatorConfig,
    gan: LatentGan,
    opt_fa: Adam,
    opt_fb: Adam,
    opt_t: Adam,
    fa: Vec<Tensor>,
    fb: Vec<Tensor>,
    tp: Vec<Tensor>,
    xa: Vec<f32>,
    xb: Vec<f32>,
    rng: rand::rngs::StdRng,
}

impl Bench {
    fn new(cfg: TranslatorConfig, codes: usize) -> Result<Bench> {
        let gan = LatentGan::new(&cfg)?;
        let adam = |p| Adam::new(p, AdamConfig { lr: cfg.lr, beta1: cfg.beta1, ..AdamConfig::default() });
        let (opt_fa, opt_fb, opt_t) =
            (adam(gan.f_a.params())?, adam(gan.f_b.params())?, adam(gan.translator_params())?);
        let fa = gan.f_a.params().into_iter().map(|p| p.tensor).collect();
        let fb = gan.f_b.params().into_iter().map(|p| p.tensor).collect();
        let tp = gan.translator_params().into_iter().map(|p| p.tensor).collect();
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let d = cfg.code_dim;
        let xa = (0..codes * d).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let xb = (0..codes * d).map(|_| rng.random_range(-0.5f32..1.5)).collect();
        Ok(Bench { cfg, gan, opt_fa, opt_fb, opt_t, fa, fb, tp, xa, xb, rng })
    }

    /// Random rows of a code set (as `stage_gan::sample`).
    fn sample(codes: &[f32], dim: usize, batch: usize, rng: &mut impl Rng) -> Result<Tensor> {
        let n = codes.len() / dim;
        let mut data = Vec::with_capacity(batch * dim);
        for i in rand::seq::index::sample(rng, n, batch.min(n)) {
            data.extend_from_slice(&codes[i * dim..(i + 1) * dim]);
        }
        Tensor::from_f32(&data, &[batch.min(n), dim])
    }

    /// One iteration, the body of `stage_gan`'s inner loop (without its loss accumulators).
    fn iteration(&mut self, seed: u32) -> Result<()> {
        let (cfg, gan, d, batch) = (&self.cfg, &self.gan, self.cfg.code_dim, self.cfg.batch);
        let fa: Vec<&Tensor> = self.fa.iter().collect();
        let fb: Vec<&Tensor> = self.fb.iter().collect();
        let tp: Vec<&Tensor> = self.tp.iter().collect();
        for c in 0..cfg.critic_steps {
            let s = seed.wrapping_add(c as u32 * 101);
            let ra = Self::sample(&self.xa, d, batch, &mut self.rng)?;
            let rb = Self::sample(&self.xb, d, batch, &mut self.rng)?;
            let fake_b = no_grad(|| gan.t_ab.forward(&ra, true, s))?;
            let fake_a = no_grad(|| gan.t_ba.forward(&rb, true, s + 1))?;
            let alpha_b: Vec<f32> = (0..batch).map(|_| self.rng.random::<f32>()).collect();
            let alpha_a: Vec<f32> = (0..batch).map(|_| self.rng.random::<f32>()).collect();
            let (lb, _) = critic_loss(&gan.f_b, &rb, &fake_b, &alpha_b, cfg.lambda2, s + 2)?;
            let (la, _) = critic_loss(&gan.f_a, &ra, &fake_a, &alpha_a, cfg.lambda2, s + 5)?;
            self.opt_fb.step(&grad(&lb, &fb, false)?)?;
            self.opt_fa.step(&grad(&la, &fa, false)?)?;
        }
        let ra = Self::sample(&self.xa, d, batch, &mut self.rng)?;
        let rb = Self::sample(&self.xb, d, batch, &mut self.rng)?;
        let s = seed.wrapping_add(50_000);
        let fake_b = gan.t_ab.forward(&ra, true, s)?;
        let fake_a = gan.t_ba.forward(&rb, true, s + 1)?;
        let adv = ops::scale(
            &ops::add(
                &ops::mean_all(&gan.f_b.forward(&fake_b, true, s + 2)?)?,
                &ops::mean_all(&gan.f_a.forward(&fake_a, true, s + 3)?)?,
            )?,
            -1.0,
        )?;
        let mut total = adv;
        if cfg.feature_loss {
            let fp =
                ops::add(&feature_preservation(&gan.t_ab, &rb, s + 4)?, &feature_preservation(&gan.t_ba, &ra, s + 5)?)?;
            total = ops::add(&total, &ops::scale(&fp, cfg.alpha)?)?;
        }
        if cfg.cycle_loss {
            let cy = ops::add(&cycle(&gan.t_ab, &gan.t_ba, &ra, s + 6)?, &cycle(&gan.t_ba, &gan.t_ab, &rb, s + 8)?)?;
            total = ops::add(&total, &ops::scale(&cy, cfg.beta)?)?;
        }
        self.opt_t.step(&grad(&total, &tp, false)?)?;
        Ok(())
    }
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
    b.iteration(2)?;
    g.sync()?;
    let s1 = g.stats();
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
