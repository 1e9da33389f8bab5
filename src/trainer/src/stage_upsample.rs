//! `logan-gpu train-upsampler`: the upsampling layer, trained alone after translation
//! with the autoencoder frozen (see [`crate::model::upsampler`]).
//!
//! Ground truth: with `dense_data`, a pair folder of dense PLYs holding the same file
//! names as the run's training data (e.g. the furniture builder's `<pair>-dense`);
//! without it, the run's own training clouds resampled to `n * m` points. That default
//! only repeats the sparse points, so the layer learns little more than to spread each
//! decoded point around itself; use real dense clouds for the paper's benefit.
//!
//! Loss: per shape, EMD between `sample_points` (4,096) random points of the dense
//! prediction and as many random points of its ground truth (all points when a cloud has
//! fewer), divided by that count, averaged over the batch. Writes
//! `<run>/upsampler.safetensors`, `upsampler_log.jsonl` and `upsampler_loss.png`.

use crate::checkpoint::{Checkpoint, Kind};
use crate::config::UpsamplerConfig;
use crate::data::pairs::{data_hash, load_clouds, Domain, PairLayout, Split};
use crate::error::{Error, Result};
use crate::model::autoencoder::Autoencoder;
use crate::model::upsampler::Upsampler;
use crate::run::{self, JsonLog, UPSAMPLER_CKPT};
use crate::stage_ae::load_ae;
use crate::stage_encode::encode_clouds;
use logan_engine::ops::emd::{self, AuctionParams};
use logan_engine::ops::{self, group};
use logan_engine::optim::{Adam, AdamConfig};
use logan_engine::Tensor;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde_json::json;
use std::path::{Path, PathBuf};
use std::time::Instant;

pub struct UpsampleOptions {
    pub cfg: UpsamplerConfig,
    /// Dense ground truth: a pair folder with the run's training file names. None: the
    /// run's training data resampled (less benefit).
    pub dense_data: Option<PathBuf>,
    /// Domains to train on (one may be left out, e.g. meso-skeletons).
    pub domains: Vec<Domain>,
    /// At most this many training shapes per domain (the first, in name order).
    pub limit: Option<usize>,
    /// Continue from the run's upsampler checkpoint (same settings and data; more epochs allowed).
    pub resume: bool,
    pub force: bool,
}

/// `A`, `B`, `both`, or a domain name of the run's pair.
pub fn parse_domains(run_dir: &Path, s: &str) -> Result<Vec<Domain>> {
    if s.eq_ignore_ascii_case("both") {
        return Ok(vec![Domain::A, Domain::B]);
    }
    let to_b = crate::stage_translate::direction(run_dir, s)
        .map_err(|_| Error::new(format!("--domain {s}: expected A, B, both or one of the run's domain names")))?;
    Ok(vec![if to_b { Domain::B } else { Domain::A }])
}

fn run_data(run_dir: &Path) -> Result<PathBuf> {
    let run = run::read_json(&run_dir.join("run.json"))?;
    Ok(PathBuf::from(run.get("data").and_then(|d| d.as_str()).unwrap_or_default()))
}

fn emd_params(cfg: &UpsamplerConfig) -> AuctionParams {
    // Eps in cloud units, as the upsampler was tuned with.
    AuctionParams::absolute(0.1, cfg.emd_eps, 0.25, cfg.emd_rounds)
}

/// The key prefix of the upsampler's optimiser state in its checkpoint.
const ADAM: &str = "adam";

#[allow(clippy::too_many_arguments)]
fn save(
    up: &Upsampler,
    adam: &Adam,
    ae: &Autoencoder,
    opts: &UpsampleOptions,
    run_dir: &Path,
    epoch: usize,
    hash: u64,
) -> Result<()> {
    let mut ck = Checkpoint::of_kind(Kind::Upsampler);
    ck.put_json("config", &up.cfg)?;
    ck.put_json("ae_config", &ae.cfg)?;
    ck.meta.insert("epoch".into(), epoch.to_string());
    ck.meta.insert("features".into(), up.features.to_string());
    let names: Vec<String> = opts.domains.iter().map(|d| format!("{d:?}")).collect();
    ck.meta.insert("domains".into(), names.join(","));
    ck.meta.insert(
        "dense_data".into(),
        opts.dense_data.as_ref().map(|p| p.display().to_string()).unwrap_or_else(|| "(training data resampled)".into()),
    );
    ck.meta.insert("data_hash".into(), format!("{hash:016x}"));
    ck.add_params("", &up.params())?;
    ck.save_adam(ADAM, adam)?;
    ck.save(&run_dir.join(UPSAMPLER_CKPT))
}

/// Reads the run's upsampler checkpoint and its config, refusing one of another kind or
/// made for another autoencoder than `ae`.
fn upsampler_checkpoint(run_dir: &Path, ae: &Autoencoder) -> Result<(Checkpoint, UpsamplerConfig)> {
    let ck = Checkpoint::load_kind(&run_dir.join(UPSAMPLER_CKPT), Kind::Upsampler)?;
    let cfg: UpsamplerConfig = ck.json("config")?;
    let ae_cfg: crate::config::AeConfig = ck.json("ae_config")?;
    ck.same_config("upsampler was trained for another autoencoder", &ae.cfg, &ae_cfg)?;
    Ok((ck, cfg))
}

/// Loads the run's upsampler, refusing one of another kind or made for another autoencoder.
pub fn load_upsampler(run_dir: &Path, ae: &Autoencoder) -> Result<(Upsampler, Checkpoint)> {
    let (ck, cfg) = upsampler_checkpoint(run_dir, ae)?;
    let up = Upsampler::for_decoder(&cfg, &ae.decoder, 0)?;
    ck.restore_params("", &up.params())?;
    Ok((up, ck))
}

/// Decodes codes `[k, dim]` to (sparse, dense) clouds.
#[allow(clippy::type_complexity)]
pub fn upsample_codes(
    ae: &Autoencoder,
    up: &Upsampler,
    codes: &[f32],
    batch: usize,
) -> Result<(Vec<Vec<[f32; 3]>>, Vec<Vec<[f32; 3]>>)> {
    let dim = ae.cfg.code_dim();
    let (mut sparse, mut dense) = (Vec::new(), Vec::new());
    let to_clouds = |v: Vec<f32>, n: usize| -> Vec<Vec<[f32; 3]>> {
        v.chunks(n * 3).map(|c| c.chunks(3).map(|p| [p[0], p[1], p[2]]).collect()).collect()
    };
    for chunk in codes.chunks(batch.max(1) * dim) {
        let z = Tensor::from_f32(chunk, &[chunk.len() / dim, dim])?;
        let (d, s) = logan_engine::no_grad(|| up.forward(&ae.decoder, &z))?;
        sparse.extend(to_clouds(s.to_vec_f32()?, up.points));
        dense.extend(to_clouds(d.to_vec_f32()?, up.dense_points()));
    }
    Ok((sparse, dense))
}

/// The training shapes of `domains` and their dense ground truth (`n * m` points each).
struct TrainPairs {
    sparse: Vec<Vec<[f32; 3]>>,
    dense: Vec<Vec<[f32; 3]>>,
    /// The files read: the sparse ones, then the dense ones, for the data hash.
    files: Vec<PathBuf>,
}

fn load_pairs(data: &Path, opts: &UpsampleOptions, points: usize, dense_points: usize) -> Result<TrainPairs> {
    let layout = PairLayout::open(data)?;
    let dense_layout = opts.dense_data.as_ref().map(|d| PairLayout::open(d)).transpose()?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(opts.cfg.seed ^ 0x5eed);
    let (mut sparse, mut dense) = (Vec::new(), Vec::new());
    let (mut sparse_files, mut dense_files_all) = (Vec::new(), Vec::new());
    for &d in &opts.domains {
        let mut files = layout.files(d, Split::Train)?;
        files.truncate(opts.limit.unwrap_or(usize::MAX));
        let dense_files: Vec<PathBuf> = match &dense_layout {
            Some(dl) => {
                let dir = dl.dir(d, Split::Train);
                files
                    .iter()
                    .map(|f| {
                        let p = dir.join(f.file_name().unwrap_or_default());
                        if p.is_file() {
                            Ok(p)
                        } else {
                            Err(Error::new(format!(
                                "{}: no dense counterpart of {} (--dense-data must hold the training file names)",
                                p.display(),
                                f.display()
                            )))
                        }
                    })
                    .collect::<Result<_>>()?
            }
            None => files.clone(),
        };
        sparse.extend(load_clouds(&files, points, false, &mut rng)?.0);
        dense.extend(load_clouds(&dense_files, dense_points, false, &mut rng)?.0);
        sparse_files.extend(files);
        dense_files_all.extend(dense_files);
    }
    sparse_files.extend(dense_files_all);
    Ok(TrainPairs { sparse, dense, files: sparse_files })
}

/// Trains the upsampler of `run_dir`; returns the per-epoch losses (mean EMD per sampled point).
pub fn train_upsampler(run_dir: &Path, opts: &UpsampleOptions) -> Result<Vec<f32>> {
    let cfg = &opts.cfg;
    if cfg.batch == 0 || cfg.epochs == 0 || cfg.m == 0 || cfg.sample_points == 0 {
        return Err(Error::new("upsampler: batch, epochs, m and sample points must be positive"));
    }
    if cfg.bound.is_nan() || cfg.bound <= 0.0 {
        return Err(Error::new("upsampler: the displacement bound must be positive"));
    }
    if opts.domains.is_empty() {
        return Err(Error::new("upsampler: no domain to train on"));
    }
    let (ae, _) = load_ae(run_dir, None)?;
    let data = run_data(run_dir)?;
    let up = Upsampler::for_decoder(cfg, &ae.decoder, cfg.seed)?;
    let (n, nd) = (up.points, up.dense_points());
    let TrainPairs { sparse, dense, files } = load_pairs(&data, opts, n, nd)?;
    let hash = data_hash(&files)?;
    let _held = run::prepare_dir(run_dir, UPSAMPLER_CKPT, opts.resume, opts.force)?;
    let mut adam = Adam::new(up.params(), AdamConfig { lr: cfg.lr, ..AdamConfig::default() })?;
    let mut start = 0;
    let ck_path = run_dir.join(UPSAMPLER_CKPT);
    if opts.resume && ck_path.exists() {
        let (ck, found) = upsampler_checkpoint(run_dir, &ae)?;
        // More epochs or another checkpoint rate are allowed; every other setting must match.
        let comparable = UpsamplerConfig { epochs: cfg.epochs, checkpoint_every: cfg.checkpoint_every, ..found };
        ck.same_config("checkpoint was trained with other settings", cfg, &comparable)?;
        if ck.get("data_hash")? != format!("{hash:016x}") {
            return Err(Error::new(format!(
                "{}: checkpoint was trained on other shapes (data, --dense-data, --domain or --limit)",
                ck_path.display()
            )));
        }
        ck.restore_params("", &up.params())?;
        ck.restore_adam(ADAM, &mut adam)?;
        start = ck.number("epoch")?;
        eprintln!("resuming upsampler training at epoch {start}");
    }
    let codes = encode_clouds(&ae, &sparse, 32)?;
    let dim = ae.cfg.code_dim();
    let shapes = sparse.len();
    let k = cfg.sample_points.min(nd);
    let batch = cfg.batch.min(shapes);
    let steps = shapes / batch;
    let emd = emd_params(cfg);
    let log = JsonLog::open(run_dir.join("upsampler_log.jsonl"), Some(start))?;
    eprintln!(
        "training upsampler on {shapes} shapes ({n} -> {nd} points, m = {}, EMD on {k} points), batch {batch}, {steps} steps/epoch, epochs {start}..{} on {}{}",
        cfg.m,
        cfg.epochs,
        logan_engine::gpu()?.info.name,
        if opts.dense_data.is_none() { " (ground truth: the sparse training data resampled)" } else { "" }
    );
    let mut losses = Vec::new();
    for epoch in start..cfg.epochs {
        let t0 = Instant::now();
        // The draws depend only on (seed, epoch), so a resumed run sees the same batches.
        let mut rng = rand::rngs::StdRng::seed_from_u64(cfg.seed.wrapping_mul(7919).wrapping_add(epoch as u64));
        let mut order: Vec<usize> = (0..shapes).collect();
        order.shuffle(&mut rng);
        let bar = run::progress(steps as u64, format!("upsampler epoch {}/{}", epoch + 1, cfg.epochs));
        let mut total: Option<Tensor> = None;
        for step in 0..steps {
            let ids = &order[step * batch..(step + 1) * batch];
            let z: Vec<f32> = ids.iter().flat_map(|&i| codes[i * dim..(i + 1) * dim].iter().copied()).collect();
            let z = Tensor::from_f32(&z, &[batch, dim])?;
            let mut pick = Vec::with_capacity(batch * k);
            let mut gt = Vec::with_capacity(batch * k * 3);
            for &i in ids {
                pick.extend(rand::seq::index::sample(&mut rng, nd, k).into_iter().map(|j| j as u32));
                let g = &dense[i];
                gt.extend(rand::seq::index::sample(&mut rng, g.len(), k).into_iter().flat_map(|j| g[j]));
            }
            let (pred, _) = up.forward(&ae.decoder, &z)?;
            let pred = group::gather_points(&pred, &Tensor::from_u32(&pick, &[batch, k])?)?;
            let gt = Tensor::from_f32(&gt, &[batch, k, 3])?;
            let cost = emd::emd(&pred, &gt, &emd)?.cost;
            let loss = ops::scale(&ops::sum_all(&cost)?, 1.0 / (batch * k) as f32)?;
            adam.minimise(&loss)?;
            let l = loss.detach();
            total = Some(match total.take() {
                Some(t) => ops::add(&t, &l)?,
                None => l,
            });
            bar.inc(1);
        }
        bar.finish_and_clear();
        let loss = match &total {
            Some(t) => t.item()? / steps as f32,
            None => f32::NAN,
        };
        if !loss.is_finite() {
            return Err(Error::new(format!("upsampler loss became {loss} at epoch {} (try a lower --lr)", epoch + 1)));
        }
        let secs = t0.elapsed().as_secs_f64();
        eprintln!("upsampler epoch {}/{}: loss (EMD/point) {loss:.5}, {secs:.1} s", epoch + 1, cfg.epochs);
        log.append(&json!({"epoch": epoch, "loss": loss, "seconds": secs}))?;
        losses.push(loss);
        let done = epoch + 1;
        if done % cfg.checkpoint_every.max(1) == 0 || done == cfg.epochs {
            save(&up, &adam, &ae, opts, run_dir, done, hash)?;
        }
    }
    let curve = log.column("loss");
    crate::render::plot_epoch_loss("upsampler", "EMD per point", &curve, &run_dir.join("upsampler_loss.png"))?;
    Ok(losses)
}

/// Loads the run's upsampler for `translate --upsample`, warning when it was not trained
/// on the target domain.
pub fn load_for_translate(run_dir: &Path, ae: &Autoencoder, to: Domain) -> Result<Upsampler> {
    let (up, ck) = load_upsampler(run_dir, ae)?;
    let domains = ck.meta.get("domains").cloned().unwrap_or_default();
    if !domains.split(',').any(|d| d == format!("{to:?}")) {
        eprintln!("warning: the upsampler was trained on domain(s) {domains} only, not on {to:?}");
    }
    Ok(up)
}

/// Writes the dense clouds of translated `codes` as `<stem>_dense.ply` with a picture
/// `<stem>_dense.png` (input beside the dense output) into `dir`. Flat (2D) inputs keep
/// their flat axis.
pub fn write_dense(
    ae: &Autoencoder,
    up: &Upsampler,
    codes: &[f32],
    inputs: &[Vec<[f32; 3]>],
    stems: &[String],
    dir: &Path,
) -> Result<()> {
    let (_, mut dense) = upsample_codes(ae, up, codes, 32)?;
    for ((x, y), stem) in inputs.iter().zip(dense.iter_mut()).zip(stems) {
        crate::stage_encode::keep_flat(x, y);
        crate::io::ply::write_ply(&dir.join(format!("{stem}_dense.ply")), y)?;
        crate::render::side_by_side(
            &[crate::render::render_cloud(x, 256), crate::render::render_cloud(y, 256)],
            &["input", "dense output"],
        )
        .save_png(&dir.join(format!("{stem}_dense.png")))?;
    }
    Ok(())
}

/// EMD/n between random `k` points of two clouds (all points when fewer).
fn emd_sampled(
    x: &[[f32; 3]],
    y: &[[f32; 3]],
    k: usize,
    rng: &mut impl rand::Rng,
    params: &AuctionParams,
) -> Result<f32> {
    let k = k.min(x.len()).min(y.len());
    let pick = |c: &[[f32; 3]], rng: &mut dyn rand::RngCore| -> Vec<f32> {
        rand::seq::index::sample(rng, c.len(), k).into_iter().flat_map(|i| c[i]).collect()
    };
    let (a, b) = (pick(x, rng), pick(y, rng));
    let ta = Tensor::from_f32(&a, &[1, k, 3])?;
    let tb = Tensor::from_f32(&b, &[1, k, 3])?;
    Ok(logan_engine::no_grad(|| emd::emd(&ta, &tb, params))?.cost.item()? / k.max(1) as f32)
}

/// `logan-gpu eval --dense-data`: on the test split, the upsampled reconstruction
/// D_up(E(x)) against the dense ground truth, beside the sparse D(E(x)) repeated m times,
/// both by EMD/n between random `sample_points` of each cloud. Writes `eval_dense.json`.
pub fn evaluate_dense(run_dir: &Path, dense_data: &Path, out: &Path) -> Result<serde_json::Value> {
    let (ae, _) = load_ae(run_dir, None)?;
    let (up, _) = load_upsampler(run_dir, &ae)?;
    let runj = run::read_json(&run_dir.join("run.json"))?;
    let data = PathBuf::from(runj.get("data").and_then(|d| d.as_str()).unwrap_or_default());
    let layout = PairLayout::open(&data)?;
    let dense_layout = PairLayout::open(dense_data)?;
    let params = AuctionParams::default();
    let mut rng = rand::rngs::StdRng::seed_from_u64(17);
    let k = 4096;
    let mut report = serde_json::Map::new();
    for d in [Domain::A, Domain::B] {
        let files = layout.files(d, Split::Test)?;
        let dense_dir = dense_layout.dir(d, Split::Test);
        let dense_files: Vec<PathBuf> =
            files.iter().map(|f| dense_dir.join(f.file_name().unwrap_or_default())).collect();
        if let Some(missing) = dense_files.iter().find(|p| !p.is_file()) {
            return Err(Error::new(format!("{}: no dense ground truth for this test shape", missing.display())));
        }
        let (clouds, _, _) = load_clouds(&files, ae.cfg.points, false, &mut rng)?;
        let (gt, _, _) = load_clouds(&dense_files, up.dense_points(), false, &mut rng)?;
        let codes = encode_clouds(&ae, &clouds, 16)?;
        let (sparse, dense) = upsample_codes(&ae, &up, &codes, 16)?;
        let (mut e_dense, mut e_rep) = (Vec::new(), Vec::new());
        for ((s, dn), g) in sparse.iter().zip(&dense).zip(&gt) {
            let repeated: Vec<[f32; 3]> = s.iter().flat_map(|p| std::iter::repeat_n(*p, up.cfg.m)).collect();
            e_dense.push(emd_sampled(dn, g, k, &mut rng, &params)?);
            e_rep.push(emd_sampled(&repeated, g, k, &mut rng, &params)?);
        }
        let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len().max(1) as f32;
        eprintln!(
            "{} test ({} shapes): EMD/n to dense ground truth: upsampled {:.5}, sparse repeated x{} {:.5}",
            layout.name(d),
            e_dense.len(),
            mean(&e_dense),
            up.cfg.m,
            mean(&e_rep)
        );
        report.insert(
            layout.name(d).to_string(),
            json!({"shapes": e_dense.len(), "upsampled_emd_per_point": mean(&e_dense),
                "sparse_repeated_emd_per_point": mean(&e_rep), "sample_points": k, "m": up.cfg.m}),
        );
    }
    let v = serde_json::Value::Object(report);
    std::fs::create_dir_all(out).map_err(|e| Error::new(format!("{}: {e}", out.display())))?;
    run::write_json(&out.join("eval_dense.json"), &v)?;
    Ok(v)
}
