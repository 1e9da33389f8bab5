//! Stage 1 driver: train the autoencoder (`train-ae`), and read its checkpoint back.

use crate::checkpoint::{Checkpoint, Kind};
use crate::config::{AeConfig, AeTrainConfig};
use crate::data::pairs::{data_hash, load_clouds, Domain, PairLayout, Split};
use crate::error::{Error, Result};
use crate::model::autoencoder::Autoencoder;
use crate::run::{self, JsonLog, RunLock, AE_CKPT};
use logan_engine::ops::emd::AuctionParams;
use logan_engine::optim::{Adam, AdamConfig};
use logan_engine::Tensor;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde_json::json;
use std::path::{Path, PathBuf};
use std::time::Instant;

pub struct AeOptions {
    pub data: PathBuf,
    pub out: PathBuf,
    pub model: AeConfig,
    pub train: AeTrainConfig,
    pub resume: bool,
    pub force: bool,
    pub skip_bad: bool,
    /// Use at most this many training shapes of each domain (the first, in name order).
    pub limit: Option<usize>,
}

impl AeOptions {
    /// A fresh run (no resume, no force) on every readable training shape.
    pub fn new(data: impl Into<PathBuf>, out: impl Into<PathBuf>, model: AeConfig, train: AeTrainConfig) -> AeOptions {
        AeOptions {
            data: data.into(),
            out: out.into(),
            model,
            train,
            resume: false,
            force: false,
            skip_bad: false,
            limit: None,
        }
    }
}

/// Both domains' training clouds, mixed, with the files they came from.
pub struct TrainSet {
    pub clouds: Vec<Vec<[f32; 3]>>,
    pub files: Vec<PathBuf>,
}

pub fn load_train_set(data: &Path, points: usize, skip_bad: bool, seed: u64, limit: Option<usize>) -> Result<TrainSet> {
    let layout = PairLayout::open(data)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed ^ 0x5eed);
    let mut clouds = Vec::new();
    let mut files = Vec::new();
    for d in [Domain::A, Domain::B] {
        let mut f = layout.files(d, Split::Train)?;
        f.truncate(limit.unwrap_or(usize::MAX));
        let (c, used, _) = load_clouds(&f, points, skip_bad, &mut rng)?;
        clouds.extend(c);
        files.extend(used);
    }
    Ok(TrainSet { clouds, files })
}

/// The auction settings of autoencoder training: eps relative to each pair's mean
/// nearest-neighbour distance (`AuctionParams::relative`, the default), ending at
/// `emd_eps`, at most `emd_rounds` rounds per phase (a capped last phase's leftovers are
/// completed on the host by shortest augmenting paths).
pub fn emd_params(train: &AeTrainConfig) -> AuctionParams {
    AuctionParams { eps_final: train.emd_eps, max_rounds: train.emd_rounds, ..AuctionParams::default() }
}

fn flatten(clouds: &[&Vec<[f32; 3]>]) -> Vec<f32> {
    clouds.iter().flat_map(|c| c.iter().flatten().copied()).collect()
}

/// The key prefix of the autoencoder's optimiser state in its checkpoint.
const ADAM: &str = "adam";

/// Saves the autoencoder (weights, batch-norm statistics, Adam state) at `epoch` done.
fn save(ae: &Autoencoder, adam: &Adam, opts: &AeOptions, epoch: usize, hash: u64) -> Result<()> {
    let mut ck = Checkpoint::of_kind(Kind::Autoencoder);
    ck.put_json("config", &ae.cfg)?;
    ck.put_json("train", &opts.train)?;
    ck.meta.insert("epoch".into(), epoch.to_string());
    ck.meta.insert("data_hash".into(), format!("{hash:016x}"));
    ck.add_params("", &ae.params())?;
    ck.add_params("", &ae.buffers())?;
    ck.save_adam(ADAM, adam)?;
    ck.save(&opts.out.join(AE_CKPT))
}

/// Reads the run's autoencoder checkpoint and its model config, refusing one of another
/// kind or (if `expect` is given) of another config.
fn ae_checkpoint(run_dir: &Path, expect: Option<&AeConfig>) -> Result<(Checkpoint, AeConfig)> {
    let ck = Checkpoint::load_kind(&run_dir.join(AE_CKPT), Kind::Autoencoder)?;
    let cfg: AeConfig = ck.json("config")?;
    if let Some(want) = expect {
        ck.same_config("checkpoint was made with another model config", want, &cfg)?;
    }
    Ok((ck, cfg))
}

/// Loads an autoencoder checkpoint, refusing one of another kind or configuration.
pub fn load_ae(run_dir: &Path, expect: Option<&AeConfig>) -> Result<(Autoencoder, Checkpoint)> {
    let (ck, cfg) = ae_checkpoint(run_dir, expect)?;
    let ae = Autoencoder::new(&cfg, 0)?;
    ck.restore_params("", &ae.params())?;
    ck.restore_params("", &ae.buffers())?;
    Ok((ae, ck))
}

/// Trains the autoencoder; returns the per-epoch losses of this call.
pub fn train_ae(opts: &AeOptions) -> Result<Vec<f32>> {
    Ok(train_ae_held(opts)?.0)
}

/// [`train_ae`], returning also its hold on the run directory, for a caller that goes on
/// writing the run (`train`).
pub fn train_ae_held(opts: &AeOptions) -> Result<(Vec<f32>, RunLock)> {
    opts.model.validate().map_err(|e| Error::new(format!("model config: {e}")))?;
    if opts.train.batch == 0 || opts.train.epochs == 0 {
        return Err(Error::new("batch and epochs must be positive"));
    }
    // The data is read and checked before the run directory is made: a bad input leaves nothing.
    let set = load_train_set(&opts.data, opts.model.points, opts.skip_bad, opts.train.seed, opts.limit)?;
    let hash = data_hash(&set.files)?;
    let held = run::prepare_dir(&opts.out, AE_CKPT, opts.resume, opts.force)?;
    let ae = Autoencoder::new(&opts.model, opts.train.seed)?;
    let mut adam = Adam::new(ae.params(), AdamConfig { lr: opts.train.lr, ..AdamConfig::default() })?;
    let mut start = 0;
    let ck_path = opts.out.join(AE_CKPT);
    if opts.resume && ck_path.exists() {
        let (ck, _) = ae_checkpoint(&opts.out, Some(&opts.model))?;
        let train: AeTrainConfig = ck.json("train")?;
        // A resumed run may be extended (more epochs) or checkpoint at another rate; every
        // setting that changes the result of an epoch must match.
        let comparable =
            AeTrainConfig { epochs: opts.train.epochs, checkpoint_every: opts.train.checkpoint_every, ..train };
        ck.same_config("checkpoint was trained with other settings", &opts.train, &comparable)?;
        if ck.get("data_hash")? != format!("{hash:016x}") {
            return Err(Error::new(format!(
                "{}: checkpoint was trained on other data than {}",
                ck_path.display(),
                opts.data.display()
            )));
        }
        ck.restore_params("", &ae.params())?;
        ck.restore_params("", &ae.buffers())?;
        ck.restore_adam(ADAM, &mut adam)?;
        start = ck.number("epoch")?;
        eprintln!("resuming autoencoder training at epoch {start}");
    }
    run::write_json(&opts.out.join("run.json"), &json!({"data": opts.data, "ae": opts.model, "ae_train": opts.train}))?;
    let log = JsonLog::open(opts.out.join("ae_log.jsonl"), Some(start))?;
    let batch = opts.train.batch.min(set.clouds.len());
    let steps = set.clouds.len() / batch;
    let emd = emd_params(&opts.train);
    let n = opts.model.points;
    eprintln!(
        "training autoencoder on {} shapes ({} points), batch {batch}, {steps} steps/epoch, epochs {start}..{} on {}",
        set.clouds.len(),
        n,
        opts.train.epochs,
        logan_engine::gpu()?.info.name
    );
    let mut losses = Vec::new();
    let device = logan_engine::gpu()?;
    for epoch in start..opts.train.epochs {
        let t0 = Instant::now();
        device.reset_peak();
        // The shuffle depends only on (seed, epoch), so a resumed run sees the same batches.
        let mut order: Vec<usize> = (0..set.clouds.len()).collect();
        order.shuffle(&mut rand::rngs::StdRng::seed_from_u64(
            opts.train.seed.wrapping_mul(1_000_003).wrapping_add(epoch as u64),
        ));
        // Counted in shapes, so the rate reads as shapes per second.
        let bar = run::progress((steps * batch) as u64, format!("ae epoch {}/{}", epoch + 1, opts.train.epochs));
        // Batches are assembled on another thread while the device runs the previous step.
        let (tx, rx) = std::sync::mpsc::sync_channel::<Vec<f32>>(2);
        let clouds = &set.clouds;
        let order = &order;
        let mut total: Option<Tensor> = None;
        std::thread::scope(|s| -> Result<()> {
            s.spawn(move || {
                for step in 0..steps {
                    let refs: Vec<&Vec<[f32; 3]>> =
                        order[step * batch..(step + 1) * batch].iter().map(|&i| &clouds[i]).collect();
                    if tx.send(flatten(&refs)).is_err() {
                        break;
                    }
                }
            });
            for step in 0..steps {
                adam.cfg.lr = opts.train.lr_at(epoch * steps + step, opts.train.epochs * steps);
                let data = rx.recv().map_err(|_| Error::new("data loader stopped"))?;
                let x = Tensor::from_f32(&data, &[batch, n, 3])?;
                let out = ae.loss_with(&x, &emd, opts.train.chamfer_weight)?;
                adam.minimise(&out.loss)?;
                let l = out.loss.detach();
                total = Some(match total.take() {
                    Some(t) => logan_engine::ops::add(&t, &l)?,
                    None => l,
                });
                bar.inc(batch as u64);
            }
            Ok(())
        })?;
        bar.finish_and_clear();
        let loss = match &total {
            Some(t) => t.item()? / steps as f32,
            None => f32::NAN,
        };
        if !loss.is_finite() {
            return Err(Error::new(format!(
                "autoencoder loss became {loss} at epoch {} (try a lower --lr)",
                epoch + 1
            )));
        }
        let secs = t0.elapsed().as_secs_f64();
        // Device memory: the epoch's peak of live tensors, and all buffers the pool holds.
        let stats = device.stats();
        let mib = |b: u64| (b as f64 / (1024.0 * 1024.0) * 10.0).round() / 10.0;
        eprintln!(
            "ae epoch {}/{}: loss {loss:.4} (EMD/n of D(z) ~ {:.4}), {:.1} shapes/s, device memory peak {} MiB",
            epoch + 1,
            opts.train.epochs,
            loss / (1.0 + 4.0 * opts.model.lambda1) / n as f32,
            (steps * batch) as f64 / secs,
            mib(stats.bytes_peak)
        );
        log.append(&json!({
            "epoch": epoch,
            "loss": loss,
            "seconds": secs,
            "shapes": steps * batch,
            "peak_mib": mib(stats.bytes_peak),
            "held_mib": mib(stats.bytes_held),
        }))?;
        losses.push(loss);
        let done = epoch + 1;
        if done % opts.train.checkpoint_every.max(1) == 0 || done == opts.train.epochs {
            save(&ae, &adam, opts, done, hash)?;
        }
    }
    let curve = log.column("loss");
    crate::render::plot_epoch_loss(
        "autoencoder",
        "EMD(D(z)) + λ1·Σ EMD(D(z_k)) per shape",
        &curve,
        &opts.out.join("ae_loss.png"),
    )?;
    Ok((losses, held))
}
