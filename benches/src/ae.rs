//! One autoencoder training step (the loss forward with the auction EMD, the backward,
//! Adam), as `stage_ae` runs it, at the paper's size (`AeConfig::default()`, B = 32,
//! 2,048 points; on lavapipe its ops split their work to fit the driver's limits) and at
//! reduced presets.
//!
//! Per case: the wall time of a whole step (recorded without syncs, synced at its end),
//! the dispatches it records, the device memory (the peak of live tensors, and all the
//! buffer pool holds), and the projected time of 400 epochs on 10,000 shapes. Then the
//! step broken into kernel families, the phases the model and Adam report
//! (`Autoencoder::loss_phased`, `Adam::minimise_phased`), each synced before the next
//! (`gpu().sync()`): sync-separated wall time, since the engine has no timestamp queries
//! wired; shares are of the sum of the phases. A step slower than [`SLOW_STEP_S`] is
//! timed once and not broken down (the paper's step on lavapipe takes minutes).
//!
//! Cases: the paper's network at B = 32 and 4, reduced ones, and the README main job's
//! step (`small preset B=16`: the small preset's network, batch and EMD settings, timed
//! against its former EMD cap). `LOGAN_AE_CASES=text` keeps the cases whose label
//! contains it; with `LOGAN_PROFILE=1` one more step runs with every dispatch waited for
//! alone, and its device time per kernel is listed (the 16 costliest).

use crate::pointcloud::sphere;
use crate::row::Row;
use logan_engine::ops::emd;
use logan_engine::optim::{Adam, AdamConfig};
use logan_engine::{gpu, Result, Tensor};
use logan_gpu::config::{AeConfig, AeTrainConfig, Preset};
use logan_gpu::model::autoencoder::Autoencoder;
use logan_gpu::stage_ae::emd_params;
use std::time::Instant;

/// Shapes and epochs of the projection (the paper's schedule).
const PROJ_SHAPES: usize = 10_000;
const PROJ_EPOCHS: usize = 400;
/// Seconds past which a step is timed once, without the phase breakdown.
const SLOW_STEP_S: f64 = 20.0;

struct Case {
    label: String,
    cfg: AeConfig,
    b: usize,
    train: AeTrainConfig,
    /// Other EMD settings timed against the case's own, alternating: (what they are, them).
    compare: Option<(&'static str, emd::AuctionParams)>,
}

fn cases(quick: bool) -> Vec<Case> {
    let c = |label: &str, cfg: AeConfig, b: usize| Case {
        label: label.into(),
        cfg,
        b,
        train: AeTrainConfig::default(),
        compare: None,
    };
    let all = if quick {
        vec![c("small(64,8) B=2", AeConfig::small(64, 8), 2)]
    } else {
        let small = Preset::Small.ae_training();
        vec![
            c("paper B=32", AeConfig::default(), 32),
            Case {
                compare: Some((
                    "absolute eps 0.1 -> 0.005, 2000 rounds per phase (the defaults before relative eps)",
                    emd::AuctionParams::absolute(0.1, 0.005, 0.25, 2000),
                )),
                ..c("small(256,4) B=32", AeConfig::small(256, 4), 32)
            },
            // The README main job's step: the small preset's network, batch and EMD settings.
            Case {
                train: small.clone(),
                // A lower round cap: faster here, not the default (README, the EMD
                // paragraph of the bench section).
                compare: Some((
                    "EMD capped at 20 rounds per phase instead of 100",
                    emd::AuctionParams { max_rounds: 20, ..emd_params(&small) },
                )),
                ..c("small preset B=16", Preset::Small.autoencoder(None), small.batch)
            },
            c("small(1024,2) B=8", AeConfig::small(1024, 2), 8),
            // Paper widths and points at a batch that lavapipe runs in seconds: the
            // phase breakdown of the paper's network there.
            c("paper B=4", AeConfig::default(), 4),
        ]
    };
    // LOGAN_AE_CASES=text keeps the cases whose label contains it (the paper's step takes
    // minutes on lavapipe).
    match std::env::var("LOGAN_AE_CASES") {
        Ok(f) => all.into_iter().filter(|c| c.label.contains(f.as_str())).collect(),
        Err(_) => all,
    }
}

struct Model {
    ae: Autoencoder,
    adam: Adam,
    train: AeTrainConfig,
    emd: emd::AuctionParams,
}

impl Model {
    fn new(cfg: &AeConfig, train: &AeTrainConfig) -> Result<Model> {
        let train = train.clone();
        let ae = Autoencoder::new(cfg, train.seed)?;
        let adam = Adam::new(ae.params(), AdamConfig { lr: train.lr, ..AdamConfig::default() })?;
        let emd = emd_params(&train);
        Ok(Model { ae, adam, train, emd })
    }

    /// One step exactly as `stage_ae::train_autoencoder` records it.
    fn step(&mut self, x: &Tensor) -> Result<()> {
        let out = self.ae.loss_with(x, &self.emd, self.train.chamfer_weight)?;
        self.adam.minimise(&out.loss)
    }

    /// The same step, the model and Adam syncing where each phase ends: seconds per
    /// phase, in the order the phases first end.
    fn phased_step(&mut self, x: &Tensor) -> Result<Vec<(&'static str, f64)>> {
        let g = gpu()?;
        g.sync()?;
        let mut t: Vec<(&'static str, f64)> = Vec::new();
        let mut clock = Instant::now();
        let mut end = |name: &'static str| -> Result<()> {
            g.sync()?;
            let dt = clock.elapsed().as_secs_f64();
            match t.iter_mut().find(|(n, _)| *n == name) {
                Some((_, s)) => *s += dt,
                None => t.push((name, dt)),
            }
            clock = Instant::now();
            Ok(())
        };
        let out = self.ae.loss_phased(x, &self.emd, self.train.chamfer_weight, &mut end)?;
        self.adam.minimise_phased(&out.loss, &mut end)?;
        Ok(t)
    }
}

/// The best time of each phase over several phased steps (names in first-run order).
fn best_phases(runs: &[Vec<(&'static str, f64)>]) -> Vec<(&'static str, f64)> {
    let mut best: Vec<(&'static str, f64)> = Vec::new();
    for run in runs {
        for &(name, v) in run {
            match best.iter_mut().find(|(n, _)| *n == name) {
                Some((_, b)) => *b = b.min(v),
                None => best.push((name, v)),
            }
        }
    }
    best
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
    let held0 = g.stats().bytes_held;
    let n = case.cfg.points;
    let mut m = Model::new(&case.cfg, &case.train)?;
    let batches: Vec<Tensor> =
        (0..2).map(|s| Tensor::from_f32(&sphere(case.b, n, 100 + s), &[case.b, n, 3])).collect::<Result<_>>()?;
    // Warm-up (pipeline creation, pool fill).
    m.step(&batches[0])?;
    g.sync()?;

    // Dispatches and memory of one step (timed too: the only timing of a slow case).
    g.reset_peak();
    let s0 = g.stats();
    let t = Instant::now();
    m.step(&batches[1])?;
    g.sync()?;
    let mut best = t.elapsed().as_secs_f64();
    let s1 = g.stats();
    let dispatches = s1.dispatches - s0.dispatches;
    let submits = s1.submits - s0.submits;
    let slow = best > SLOW_STEP_S;

    // The unfused path (`set_fused(false)`) on a twin model: its dispatches, and steps
    // alternating with the fused ones so both see the same machine load. A slow case
    // (the paper's step on lavapipe) keeps its one fused timing and has no twin.
    let mut twin = if slow { None } else { Some(Model::new(&case.cfg, &case.train)?) };
    let mut unfused_dispatches = 0;
    if let Some(twin) = twin.as_mut() {
        logan_engine::set_fused(false);
        let unfused = (|| -> Result<u64> {
            twin.step(&batches[0])?;
            g.sync()?;
            let u0 = g.stats().dispatches;
            twin.step(&batches[1])?;
            g.sync()?;
            Ok(g.stats().dispatches - u0)
        })();
        logan_engine::set_fused(true);
        unfused_dispatches = unfused?;
    }

    // Whole steps, recorded back to back and synced at the end of each; the best.
    let reps = if slow {
        0
    } else if quick {
        2
    } else {
        3
    };
    let mut best_unfused = f64::INFINITY;
    if let Some(twin) = twin.as_mut() {
        best = f64::INFINITY;
        for r in 0..reps {
            logan_engine::set_fused(false);
            let t = Instant::now();
            let u = twin.step(&batches[r % 2]).and_then(|_| g.sync());
            best_unfused = best_unfused.min(t.elapsed().as_secs_f64());
            logan_engine::set_fused(true);
            u?;
            let t = Instant::now();
            m.step(&batches[r % 2])?;
            g.sync()?;
            best = best.min(t.elapsed().as_secs_f64());
        }
    }

    // The step with the case's other EMD settings, alternated with its own.
    let mut former = None;
    if let Some((_, old)) = case.compare {
        let current = m.emd;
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
    let runs = (0..reps.min(2)).map(|r| m.phased_step(&batches[r % 2])).collect::<Result<Vec<_>>>()?;
    let phases = best_phases(&runs);
    let phase_sum: f64 = phases.iter().map(|(_, v)| v).sum();
    // The same for the unfused twin: the step's time outside the EMD (which both paths
    // run alike) is what the fused layers and Adam change.
    let mut phases_unfused = Vec::new();
    if let Some(twin) = twin.as_mut() {
        logan_engine::set_fused(false);
        let r = (0..reps.min(2)).map(|r| twin.phased_step(&batches[r % 2])).collect::<Result<Vec<_>>>();
        logan_engine::set_fused(true);
        phases_unfused = best_phases(&r?);
    }
    drop(twin);
    // LOGAN_PROFILE=1: one more step, device time per kernel.
    let kernels = crate::row::kernel_rows(&format!("  {}", case.label), || m.step(&batches[0]))?;
    let outside_emd = |p: &[(&str, f64)]| -> f64 { p.iter().filter(|(n, _)| *n != "EMD+loss").map(|(_, v)| v).sum() };
    let (rest, rest_unfused) = (outside_emd(&phases), outside_emd(&phases_unfused));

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
    let versus = if slow {
        String::new()
    } else {
        format!(
            "{:.2}x the unfused path in the same run ({:.1} ms, {unfused_dispatches} dispatches); ",
            best_unfused / best,
            best_unfused * 1e3
        )
    };
    let step = Row::new(format!("step {}", case.label), best * 1e3, None).note(versus + &format!(
        "n={n}, SA npoint/k {}, mlp1 {:?}, dec {:?}; {dispatches} dispatches/step ({submits} submits), peak {:.1} MiB \
         live (after reset_peak, live {:.1} MiB before), {:.1} MiB held by the buffer pool ({:.1} MiB of it new in this \
         case); {shapes_s:.2} shapes/s; \
         {PROJ_EPOCHS} ep x {PROJ_SHAPES} shapes ({} steps of B={}) -> {}{}",
        sa.join(","),
        c.sa[0].mlp,
        c.decoder,
        mib(s1.bytes_peak),
        mib(s0.bytes_live),
        mib(s1.bytes_held),
        mib(s1.bytes_held - held0),
        steps_per_epoch * PROJ_EPOCHS,
        case.b,
        fmt_dur(proj),
        if slow { format!("; one timed step (over {SLOW_STEP_S} s), no phase breakdown") } else { String::new() }
    ));
    let headline = case.cfg == AeConfig::default() && case.b == AeTrainConfig::default().batch;
    let mut rows = vec![if headline { step.headline() } else { step }];
    if slow {
        return Ok(rows);
    }
    if let (Some((new, old)), Some((what, _))) = (former, case.compare) {
        rows.push(Row::new(format!("step {} other EMD settings", case.label), old * 1e3, None).note(format!(
            "{what}, alternated in this process with the current settings ({:.1} ms): {:.2}x",
            new * 1e3,
            old / new
        )));
    }
    rows.push(Row::new(format!("  {} outside the EMD", case.label), rest * 1e3, None).note(format!(
        "the phases but EMD+loss: {:.2}x the unfused path ({:.1} ms) in the same run",
        rest_unfused / rest,
        rest_unfused * 1e3
    )));
    for (name, v) in &phases {
        rows.push(Row::new(format!("  {} {name}", case.label), v * 1e3, None).note(format!(
            "{:.1}% of the phased step ({:.1} ms; sync-separated wall time, no timestamp queries)",
            100.0 * v / phase_sum,
            phase_sum * 1e3
        )));
    }
    rows.extend(kernels);
    Ok(rows)
}

pub fn run(quick: bool) -> Vec<Row> {
    let mut rows = Vec::new();
    for case in cases(quick) {
        eprintln!("ae: {} ...", case.label);
        match run_case(&case, quick) {
            Ok(r) => rows.extend(r),
            Err(e) => {
                // Clear what the failed step left recorded or captured.
                let _ = gpu().map(|g| g.sync());
                let note = format!("failed on this adapter (B={}, n={}): {e}", case.b, case.cfg.points);
                rows.push(Row::new(format!("step {}", case.label), f64::NAN, None).note(note));
            }
        }
    }
    // The paper's step is the headline; with --quick, the first case's.
    if !rows.iter().any(|r| r.headline) {
        if let Some(r) = rows.iter_mut().find(|r| r.name.starts_with("step ")) {
            r.headline = true;
        }
    }
    rows
}
