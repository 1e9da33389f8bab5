//! One autoencoder training step (the loss forward with the auction EMD, the backward,
//! Adam), as `stage_ae` runs it, at the paper's size (`AeConfig::default()`, B = 32,
//! 2,048 points) where the adapter allows it, and at reduced presets that run here.
//!
//! Per case: the wall time of a whole step (recorded without syncs, synced at its end),
//! the dispatches it records, the device-memory peak, and the projected time of 400
//! epochs on 10,000 shapes. Then the step broken into kernel families, each phase
//! synced before the next (`gpu().sync()`): sync-separated wall time, since the engine
//! has no timestamp queries wired; shares are of the sum of the phases.

use crate::pointcloud::sphere;
use crate::row::Row;
use logan_engine::ops::{self, ball_query, emd, fps, group};
use logan_engine::optim::{Adam, AdamConfig};
use logan_engine::{gpu, grad, Result, Tensor};
use logan_gpu::config::{AeConfig, AeTrainConfig};
use logan_gpu::model::autoencoder::{Autoencoder, Codes};
use logan_gpu::stage_ae::emd_params;
use std::time::Instant;

/// The phases of the broken-down step, in order.
const PHASES: &[&str] = &[
    "enc fps+gather",
    "enc ball query",
    "enc group",
    "enc shared MLP",
    "enc max-pool",
    "enc heads+concat",
    "decoder",
    "EMD+loss",
    "backward",
    "Adam",
];

/// Shapes and epochs of the projection (the paper's schedule).
const PROJ_SHAPES: usize = 10_000;
const PROJ_EPOCHS: usize = 400;

struct Case {
    label: String,
    cfg: AeConfig,
    b: usize,
}

fn cases(quick: bool) -> Vec<Case> {
    let c = |label: &str, cfg: AeConfig, b: usize| Case { label: label.into(), cfg, b };
    if quick {
        vec![c("small(64,8) B=2", AeConfig::small(64, 8), 2)]
    } else {
        vec![
            c("paper B=32", AeConfig::default(), 32),
            c("small(256,4) B=32", AeConfig::small(256, 4), 32),
            c("small(1024,2) B=8", AeConfig::small(1024, 2), 8),
            // Paper widths and points at the largest batch whose SA1 weight-gradient
            // product stays under llvmpipe's loop-trip limit (B*512*64/4 trips).
            c("paper B=4", AeConfig::default(), 4),
        ]
    }
}

struct Model {
    ae: Autoencoder,
    adam: Adam,
    params: Vec<Tensor>,
    emd: emd::AuctionParams,
}

impl Model {
    fn new(cfg: &AeConfig) -> Result<Model> {
        let train = AeTrainConfig::default();
        let ae = Autoencoder::new(cfg, train.seed)?;
        let adam = Adam::new(ae.params(), AdamConfig { lr: train.lr, ..AdamConfig::default() })?;
        let params = ae.params().into_iter().map(|p| p.tensor).collect();
        Ok(Model { ae, adam, params, emd: emd_params(&train) })
    }

    /// One step exactly as `stage_ae::train_autoencoder` records it.
    fn step(&mut self, x: &Tensor) -> Result<()> {
        let out = self.ae.loss(x, &self.emd)?;
        let refs: Vec<&Tensor> = self.params.iter().collect();
        let grads = grad(&out.loss, &refs, false)?;
        self.adam.step(&grads)
    }

    /// The same step with a sync after each phase; seconds per phase (see [`PHASES`]).
    fn phased_step(&mut self, x: &Tensor) -> Result<Vec<f64>> {
        let g = gpu()?;
        g.sync()?;
        let mut t = vec![0.0f64; PHASES.len()];
        let mut clock = Instant::now();
        let mut lap = |t: &mut Vec<f64>, i: usize| -> Result<()> {
            g.sync()?;
            t[i] += clock.elapsed().as_secs_f64();
            clock = Instant::now();
            Ok(())
        };
        // Encoder, as `Encoder::forward(x, training = true)`.
        let enc = &self.ae.encoder;
        let b = x.dim(0);
        let mut xyz = x.clone();
        let mut feats: Option<Tensor> = None;
        let mut parts = Vec::new();
        for (sa, head) in enc.sa.iter().zip(&enc.heads) {
            let c = &sa.cfg;
            let centre_idx = fps::farthest_point_sample(&xyz, c.npoint)?;
            let centres = group::gather_points(&xyz, &centre_idx)?;
            lap(&mut t, 0)?;
            let ball = ball_query::ball_query(&xyz, &centres, c.radius, c.nsample)?;
            lap(&mut t, 1)?;
            let mut h = group::group(&xyz, feats.as_ref(), &centres, &ball)?;
            lap(&mut t, 2)?;
            for fc in &sa.mlp {
                h = fc.forward(&h, true)?;
            }
            lap(&mut t, 3)?;
            let width = h.dim(1);
            let (pooled, _) = ops::max_mid(&h, b * c.npoint, c.nsample, width)?;
            lap(&mut t, 4)?;
            let mut hg = pooled.clone();
            for layer in &head.layers {
                hg = layer.forward(&hg, true, None)?;
            }
            let gw = hg.dim(1);
            let (z_k, _) = ops::max_mid(&hg, b, c.npoint, gw)?;
            parts.push(z_k);
            feats = Some(pooled.reshape(&[b, c.npoint, width])?);
            xyz = centres;
            lap(&mut t, 5)?;
        }
        let refs: Vec<&Tensor> = parts.iter().collect();
        let codes = Codes { z: ops::concat_cols(&refs)?, parts };
        lap(&mut t, 5)?;
        // Decoder on the five inputs of each shape.
        let k = 1 + codes.parts.len();
        let n = self.ae.cfg.points;
        let recon = self.ae.decoder.forward(&self.ae.decoder_inputs(&codes)?)?;
        lap(&mut t, 6)?;
        // EMD against the expanded targets and the weighted loss, as `Autoencoder::loss`.
        let target = ops::expand_mid(&x.reshape(&[b, 1, n * 3])?, b, k, n * 3)?.reshape(&[b * k, n, 3])?;
        let cost = emd::emd(&recon, &target, &self.emd)?.cost;
        let mut w = vec![self.ae.cfg.lambda1; b * k];
        for i in 0..b {
            w[i * k] = 1.0;
        }
        let weights = Tensor::from_f32(&w, &[b * k])?;
        let loss = ops::scale(&ops::sum_all(&ops::mul(&cost, &weights)?)?, 1.0 / b as f32)?;
        lap(&mut t, 7)?;
        let prefs: Vec<&Tensor> = self.params.iter().collect();
        let grads = grad(&loss, &prefs, false)?;
        lap(&mut t, 8)?;
        self.adam.step(&grads)?;
        lap(&mut t, 9)?;
        Ok(t)
    }
}

fn mib(bytes: u64) -> f64 {
    bytes as f64 / (1024.0 * 1024.0)
}

fn fmt_dur(secs: f64) -> String {
    if secs >= 2.0 * 86_400.0 {
        format!("{:.1} days", secs / 86_400.0)
    } else {
        format!("{:.1} h", secs / 3600.0)
    }
}

/// Measures one case: the whole step, its dispatches and peak, then the phases.
fn run_case(case: &Case, quick: bool) -> Result<Vec<Row>> {
    let g = gpu()?;
    let n = case.cfg.points;
    let mut m = Model::new(&case.cfg)?;
    let batches: Vec<Tensor> =
        (0..2).map(|s| Tensor::from_f32(&sphere(case.b, n, 100 + s), &[case.b, n, 3])).collect::<Result<_>>()?;
    // Warm-up (pipeline creation, pool fill).
    m.step(&batches[0])?;
    g.sync()?;

    // Dispatches and peak memory of one step.
    g.reset_peak();
    let s0 = g.stats();
    m.step(&batches[1])?;
    g.sync()?;
    let s1 = g.stats();
    let dispatches = s1.dispatches - s0.dispatches;
    let submits = s1.submits - s0.submits;

    // Whole steps, recorded back to back and synced at the end of each; the best.
    let reps = if quick { 2 } else { 3 };
    let mut best = f64::INFINITY;
    for r in 0..reps {
        let t = Instant::now();
        m.step(&batches[r % 2])?;
        g.sync()?;
        best = best.min(t.elapsed().as_secs_f64());
    }

    // The small preset's step with the EMD settings before eps became relative (absolute
    // 0.1 .. 0.005, 2000 rounds per phase), alternated with the current ones.
    let mut former = None;
    if case.label.starts_with("small(256,4)") {
        let current = m.emd;
        let old = emd::AuctionParams::absolute(0.1, 0.005, 0.25, 2000);
        let (mut best_new, mut best_old) = (f64::INFINITY, f64::INFINITY);
        for r in 0..reps {
            for (params, best) in [(current, &mut best_new), (old, &mut best_old)] {
                m.emd = params;
                let t = Instant::now();
                m.step(&batches[r % 2])?;
                g.sync()?;
                *best = best.min(t.elapsed().as_secs_f64());
            }
        }
        m.emd = current;
        former = Some((best_new, best_old));
    }

    // Phases, sync-separated; the best of `reps` per phase.
    let mut phases = vec![f64::INFINITY; PHASES.len()];
    for r in 0..reps.min(2) {
        let t = m.phased_step(&batches[r % 2])?;
        phases.iter_mut().zip(&t).for_each(|(p, v)| *p = p.min(*v));
    }
    let phase_sum: f64 = phases.iter().sum();

    let steps_per_epoch = PROJ_SHAPES / case.b;
    let proj = best * (steps_per_epoch * PROJ_EPOCHS) as f64;
    let shapes_s = case.b as f64 / best;
    eprintln!(
        "ae {}: {:.1} ms/step ({shapes_s:.1} shapes/s); {PROJ_EPOCHS} epochs x {PROJ_SHAPES} shapes = {} steps -> {}",
        case.label,
        best * 1e3,
        steps_per_epoch * PROJ_EPOCHS,
        fmt_dur(proj)
    );
    let c = &case.cfg;
    let sa: Vec<String> = c.sa.iter().map(|s| format!("{}/{}", s.npoint, s.nsample)).collect();
    let mut rows = vec![Row::new(format!("step {}", case.label), best * 1e3, None).note(format!(
        "n={n}, SA npoint/k {}, mlp1 {:?}, dec {:?}; {dispatches} dispatches/step ({submits} submits), peak {:.1} MiB \
         (after reset_peak, live {:.1} MiB before); {shapes_s:.1} shapes/s; {PROJ_EPOCHS} ep x {PROJ_SHAPES} shapes \
         ({} steps of B={}) -> {}",
        sa.join(","),
        c.sa[0].mlp,
        c.decoder,
        mib(s1.bytes_peak),
        mib(s0.bytes_live),
        steps_per_epoch * PROJ_EPOCHS,
        case.b,
        fmt_dur(proj)
    ))];
    if let Some((new, old)) = former {
        rows.push(Row::new(format!("step {} former EMD settings", case.label), old * 1e3, None).note(format!(
            "absolute eps 0.1 -> 0.005, 2000 rounds per phase (the defaults before relative eps), alternated in this \
             process with the current settings ({:.1} ms): {:.2}x",
            new * 1e3,
            old / new
        )));
    }
    for (name, v) in PHASES.iter().zip(&phases) {
        rows.push(Row::new(format!("  {} {name}", case.label), v * 1e3, None).note(format!(
            "{:.1}% of the phased step ({:.1} ms; sync-separated wall time, no timestamp queries)",
            100.0 * v / phase_sum,
            phase_sum * 1e3
        )));
    }
    Ok(rows)
}

pub fn run(quick: bool) -> Vec<Row> {
    let mut rows = Vec::new();
    for case in cases(quick) {
        eprintln!("ae: {} ...", case.label);
        match run_case(&case, quick) {
            Ok(r) => rows.extend(r),
            Err(e) => {
                // Clear what the refused step left recorded or captured.
                let _ = gpu().map(|g| g.sync());
                let b = case.b;
                let mut note = format!("refused on this adapter (B={b}, n={}): {e}", case.cfg.points);
                // The next limit in line: SA1's weight gradient x^T g reduces over all
                // B * npoint * nsample grouped rows, k/4 loop trips per invocation.
                let sa1 = &case.cfg.sa[0];
                let rows_sa1 = b * sa1.npoint * sa1.nsample;
                if let Err(e2) = fps::check_loop_trips("matmul", (rows_sa1 / 4) as u64) {
                    note += &format!("; and SA1 dW ({rows_sa1} rows): {e2}");
                }
                rows.push(Row::new(format!("step {}", case.label), f64::NAN, None).note(note));
            }
        }
    }
    rows
}
