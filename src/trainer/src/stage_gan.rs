//! Stage 2 driver: train the latent translators on the codes, and translate shapes.

use crate::checkpoint::{Checkpoint, Kind};
use crate::config::TranslatorConfig;
use crate::data::pairs::{Domain, Split};
use crate::error::{Error, Result};
use crate::model::translator::{critic_loss, cycle, feature_preservation, LatentGan, Mlp};
use crate::run::{self, JsonLog, GAN_CKPT};
use crate::stage_encode::load_codes;
use logan_engine::nn::Param;
use logan_engine::optim::{Adam, AdamConfig};
use logan_engine::{ops, Tensor};
use rand::{Rng, SeedableRng};
use serde_json::json;
use std::path::Path;
use std::time::Instant;

pub struct GanOptions {
    pub cfg: TranslatorConfig,
    pub resume: bool,
    pub force: bool,
}

fn all_nets(g: &LatentGan) -> [&Mlp; 4] {
    [&g.t_ab, &g.t_ba, &g.f_a, &g.f_b]
}

fn net_state(g: &LatentGan) -> Vec<Param> {
    all_nets(g).iter().flat_map(|n| n.params().into_iter().chain(n.buffers())).collect()
}

/// The optimisers' key prefixes in a translator checkpoint: critic F_A, critic F_B, translators.
const ADAM_FA: &str = "adam_fa";
const ADAM_FB: &str = "adam_fb";
const ADAM_T: &str = "adam_t";

/// Reads the run's translator checkpoint and its config, refusing one of another kind or
/// (if `expect` is given) of other settings; extending a run (more epochs, another
/// checkpoint rate) is allowed.
fn gan_checkpoint(run_dir: &Path, expect: Option<&TranslatorConfig>) -> Result<(Checkpoint, TranslatorConfig)> {
    let ck = Checkpoint::load_kind(&run_dir.join(GAN_CKPT), Kind::Translator)?;
    let cfg: TranslatorConfig = ck.json("config")?;
    if let Some(want) = expect {
        let want = TranslatorConfig { epochs: cfg.epochs, checkpoint_every: cfg.checkpoint_every, ..want.clone() };
        ck.same_config("checkpoint was made with other settings", &want, &cfg)?;
    }
    Ok((ck, cfg))
}

/// Loads the translators, refusing a checkpoint of another kind (or config, if given).
pub fn load_gan(run_dir: &Path, expect: Option<&TranslatorConfig>) -> Result<(LatentGan, Checkpoint)> {
    let (ck, cfg) = gan_checkpoint(run_dir, expect)?;
    let gan = LatentGan::new(&cfg)?;
    ck.restore_params("", &net_state(&gan))?;
    Ok((gan, ck))
}

/// Random rows of a code set, as a `[batch, dim]` tensor.
pub fn sample(codes: &[f32], dim: usize, batch: usize, rng: &mut impl Rng) -> Result<Tensor> {
    let n = codes.len() / dim;
    let mut data = Vec::with_capacity(batch * dim);
    for i in rand::seq::index::sample(rng, n, batch.min(n))
        .into_iter()
        .chain(std::iter::repeat_with(|| 0).take(batch.saturating_sub(n)))
    {
        data.extend_from_slice(&codes[i * dim..(i + 1) * dim]);
    }
    Ok(Tensor::from_f32(&data, &[batch, dim])?)
}

fn accumulate(acc: &mut Option<Tensor>, v: &Tensor) -> Result<()> {
    let v = v.detach();
    *acc = Some(match acc.take() {
        Some(a) => ops::add(&a, &v)?,
        None => v,
    });
    Ok(())
}

/// The three optimisers of stage 2: one per critic, one for both translators.
pub struct GanOptimisers {
    pub fa: Adam,
    pub fb: Adam,
    pub t: Adam,
}

/// Device-side losses of one iteration: the last critic step's (both critics summed) and
/// the translator step's.
pub struct IterationLosses {
    pub critic: Tensor,
    pub wasserstein: Tensor,
    pub translator: Tensor,
}

/// One training iteration: `critic_steps` updates of both critics on fresh batches, then
/// one update of both translators (adversarial + feature preservation + cycle).
#[allow(clippy::too_many_arguments)]
pub fn iteration(
    gan: &LatentGan,
    opt: &mut GanOptimisers,
    xa: &[f32],
    xb: &[f32],
    d: usize,
    batch: usize,
    rng: &mut impl Rng,
    seed: u32,
) -> Result<IterationLosses> {
    let cfg = &gan.cfg;
    let mut last = None;
    for c in 0..cfg.critic_steps {
        let s = seed.wrapping_add(c as u32 * 101);
        let (ra, rb) = (sample(xa, d, batch, rng)?, sample(xb, d, batch, rng)?);
        let fake_b = logan_engine::no_grad(|| gan.t_ab.forward(&ra, true, s))?;
        let fake_a = logan_engine::no_grad(|| gan.t_ba.forward(&rb, true, s + 1))?;
        let alpha_b: Vec<f32> = (0..batch).map(|_| rng.random::<f32>()).collect();
        let alpha_a: Vec<f32> = (0..batch).map(|_| rng.random::<f32>()).collect();
        let (lb, wb) = critic_loss(&gan.f_b, &rb, &fake_b, &alpha_b, cfg.lambda2, s + 2)?;
        let (la, wa) = critic_loss(&gan.f_a, &ra, &fake_a, &alpha_a, cfg.lambda2, s + 5)?;
        opt.fb.minimise(&lb)?;
        opt.fa.minimise(&la)?;
        last = Some((la, lb, wa, wb));
    }
    let (ra, rb) = (sample(xa, d, batch, rng)?, sample(xb, d, batch, rng)?);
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
    opt.t.minimise(&total)?;
    let (critic, wasserstein) = match last {
        Some((la, lb, wa, wb)) => (ops::add(&la, &lb)?, ops::add(&wa, &wb)?),
        None => (Tensor::zeros(&[1])?, Tensor::zeros(&[1])?),
    };
    Ok(IterationLosses { critic, wasserstein, translator: total })
}

/// Trains both translators and critics on `<run>/codes.safetensors`.
pub fn train_translator(run_dir: &Path, opts: &GanOptions) -> Result<()> {
    let codes = load_codes(run_dir)?;
    let mut cfg = opts.cfg.clone();
    cfg.code_dim = codes.dim;
    if cfg.batch == 0 || cfg.epochs == 0 {
        return Err(Error::new("batch and epochs must be positive"));
    }
    let _held = run::lock(run_dir)?;
    let ckpt = run_dir.join(GAN_CKPT);
    if ckpt.exists() && !opts.resume && !opts.force {
        return Err(Error::new(format!("{}: translators already trained; use --resume or --force", ckpt.display())));
    }
    let (xa, _) = codes.get(Domain::A, Split::Train)?;
    let (xb, _) = codes.get(Domain::B, Split::Train)?;
    let d = codes.dim;
    let (na, nb) = (xa.len() / d, xb.len() / d);
    // Batch norm needs at least two rows; a tiny set trains with the whole set per batch.
    let batch = cfg.batch.min(na).min(nb).max(2);
    let iters = cfg.iterations_per_epoch(na, nb).max(1);
    let gan = LatentGan::new(&cfg)?;
    let adam = |p: Vec<Param>| Adam::new(p, AdamConfig { lr: cfg.lr, beta1: cfg.beta1, ..AdamConfig::default() });
    let mut opt =
        GanOptimisers { fa: adam(gan.f_a.params())?, fb: adam(gan.f_b.params())?, t: adam(gan.translator_params())? };
    let mut start = 0;
    if opts.resume && ckpt.exists() {
        let (ck, _) = gan_checkpoint(run_dir, Some(&cfg))?;
        ck.restore_params("", &net_state(&gan))?;
        ck.restore_adam(ADAM_FA, &mut opt.fa)?;
        ck.restore_adam(ADAM_FB, &mut opt.fb)?;
        ck.restore_adam(ADAM_T, &mut opt.t)?;
        start = ck.number("epoch")?;
        eprintln!("resuming translator training at epoch {start}");
    }
    let log = JsonLog::open(run_dir.join("gan_log.jsonl"), Some(start))?;
    eprintln!(
        "training translators {}<->{} on {na} + {nb} codes, batch {batch}, {iters} iterations/epoch, epochs {start}..{}",
        codes.a, codes.b, cfg.epochs
    );
    for epoch in start..cfg.epochs {
        let t0 = Instant::now();
        let lr = cfg.lr_at(epoch);
        for o in [&mut opt.fa, &mut opt.fb, &mut opt.t] {
            o.cfg.lr = lr;
        }
        let mut rng = rand::rngs::StdRng::seed_from_u64(cfg.seed.wrapping_mul(7_919).wrapping_add(epoch as u64));
        let (mut c_sum, mut t_sum, mut w_sum) = (None, None, None);
        let bar = run::progress(iters as u64, format!("translator epoch {}/{}", epoch + 1, cfg.epochs));
        for it in 0..iters {
            let seed = ((epoch * iters + it) as u32).wrapping_mul(977);
            let l = iteration(&gan, &mut opt, xa, xb, d, batch, &mut rng, seed)?;
            accumulate(&mut c_sum, &l.critic)?;
            accumulate(&mut w_sum, &l.wasserstein)?;
            accumulate(&mut t_sum, &l.translator)?;
            bar.inc(1);
        }
        bar.finish_and_clear();
        let mean = |t: &Option<Tensor>| -> Result<f32> {
            Ok(t.as_ref().map(|t| t.item()).transpose()?.unwrap_or(f32::NAN) / iters as f32)
        };
        let (cl, tl, wd) = (mean(&c_sum)?, mean(&t_sum)?, mean(&w_sum)?);
        if !cl.is_finite() || !tl.is_finite() {
            return Err(Error::new(format!(
                "translator losses became non-finite at epoch {} (try a lower --lr)",
                epoch + 1
            )));
        }
        let secs = t0.elapsed().as_secs_f64();
        if (epoch + 1) % 10 == 0 || epoch == start || epoch + 1 == cfg.epochs {
            eprintln!(
                "translator epoch {}/{}: critic {cl:.4}, translator {tl:.4}, Wasserstein {wd:.4}, lr {lr}, {secs:.2}s",
                epoch + 1,
                cfg.epochs
            );
        }
        log.append(&json!({"epoch": epoch, "critic_loss": cl, "translator_loss": tl, "wasserstein": wd, "lr": lr, "seconds": secs}))?;
        let done = epoch + 1;
        if done % cfg.checkpoint_every.max(1) == 0 || done == cfg.epochs {
            // Inference statistics of each translator from its whole source domain.
            gan.t_ab.calibrate(&Tensor::from_f32(xa, &[na, d])?)?;
            gan.t_ba.calibrate(&Tensor::from_f32(xb, &[nb, d])?)?;
            let mut ck = Checkpoint::of_kind(Kind::Translator);
            ck.put_json("config", &cfg)?;
            ck.meta.insert("epoch".into(), done.to_string());
            ck.add_params("", &net_state(&gan))?;
            ck.save_adam(ADAM_FA, &opt.fa)?;
            ck.save_adam(ADAM_FB, &opt.fb)?;
            ck.save_adam(ADAM_T, &opt.t)?;
            ck.save(&ckpt)?;
        }
    }
    let (c, t, w) = (log.column("critic_loss"), log.column("translator_loss"), log.column("wasserstein"));
    crate::render::plot_gan_losses(&c, &t, &w, "epoch", &run_dir.join("gan_loss.png"))?;
    Ok(())
}

/// Translates codes `[n, dim]` with T_AB (`to_b`) or T_BA in inference mode: each code is
/// normalised by the source domain's statistics ([`Mlp::calibrate`]), so the result does
/// not depend on which other codes share its batch.
pub fn translate_codes(gan: &LatentGan, codes: &[f32], dim: usize, to_b: bool) -> Result<Vec<f32>> {
    let t = if to_b { &gan.t_ab } else { &gan.t_ba };
    let mut out = Vec::with_capacity(codes.len());
    for chunk in codes.chunks(128 * dim) {
        let z = Tensor::from_f32(chunk, &[chunk.len() / dim, dim])?;
        out.extend(logan_engine::no_grad(|| t.forward(&z, false, 0))?.to_vec_f32()?);
    }
    Ok(out)
}
