//! `logan-gpu`: train LOGAN and translate shapes with it. Every failure prints one line
//! naming the file or cause and exits non-zero.

use clap::{Args, Parser, Subcommand};
use logan_gpu::config::{AeConfig, AeTrainConfig, TranslatorConfig};
use logan_gpu::error::{Error, Result};
use logan_gpu::{stage_ae, stage_encode, stage_gan, stage_translate};
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "logan-gpu", version, about = "LOGAN unpaired shape transform on any GPU wgpu reaches")]
struct Cli {
    /// Choose the adapter whose name contains this (also: LOGAN_ADAPTER).
    #[arg(long, global = true)]
    adapter: Option<String>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Print the adapter, backend, driver, limits and features in use.
    Info,
    /// Run every stage in order: autoencoder, encoding, translators (resumable).
    Train(TrainArgs),
    /// Stage 1: train the autoencoder.
    TrainAe(TrainArgs),
    /// Write the latent codes of every shape and the test reconstruction error.
    Encode {
        #[arg(long, alias = "checkpoint")]
        run: PathBuf,
        /// The domain pair (default: the one the run was trained on).
        #[arg(long)]
        data: Option<PathBuf>,
        #[arg(long)]
        skip_bad: bool,
    },
    /// Decode shapes from z and from each z_k alone, with a picture grid.
    Reconstruct {
        #[arg(long)]
        run: PathBuf,
        /// PLY files or a folder of them.
        inputs: Vec<PathBuf>,
        #[arg(long)]
        out: PathBuf,
    },
    /// Stage 2: train the latent translators on the run's codes.
    TrainTranslator(GanArgs),
    /// Translate shapes: one file, a folder, or the whole test set.
    Translate {
        #[arg(long)]
        run: PathBuf,
        /// Target domain (its name, or A / B).
        #[arg(long)]
        to: Option<String>,
        /// A PLY file or a folder of them.
        input: Option<PathBuf>,
        #[arg(long)]
        out: Option<PathBuf>,
        /// Translate the test split of both directions with contact sheets, retrieval check and latent analysis.
        #[arg(long)]
        test_set: bool,
        /// Skip the nearest-training-shape check (it runs one EMD per training shape).
        #[arg(long)]
        no_retrieval: bool,
        /// Also write the dense clouds of the run's upsampler (`<name>_dense.ply` and `.png`).
        #[arg(long)]
        upsample: bool,
    },
    /// Train the upsampling layer (after translation; the autoencoder stays frozen).
    TrainUpsampler {
        #[arg(long)]
        run: PathBuf,
        /// Dense ground truth: a pair folder with the run's training file names (e.g. the
        /// furniture builder's `<pair>-dense`). Default: the run's own training data
        /// resampled to n * m points, which helps much less.
        #[arg(long)]
        dense_data: Option<PathBuf>,
        /// Train on domain A, B (or its name), or both.
        #[arg(long, default_value = "both")]
        domain: String,
        /// Displacements per point (8: 2,048 -> 16,384 points).
        #[arg(long)]
        m: Option<usize>,
        #[command(flatten)]
        sched: Schedule,
        /// Points per cloud in the EMD loss (4,096).
        #[arg(long)]
        sample_points: Option<usize>,
        /// Train on at most this many shapes per domain.
        #[arg(long)]
        limit: Option<usize>,
        #[arg(long)]
        force: bool,
    },
    /// Earth Mover's Distance between two clouds of the same size.
    Emd {
        a: PathBuf,
        b: PathBuf,
        /// Also solve the exact assignment on the CPU and print the gap.
        #[arg(long)]
        exact: bool,
        #[arg(long)]
        eps: Option<f32>,
        #[arg(long)]
        max_rounds: Option<u32>,
    },
    /// Chamfer distance between two clouds.
    Chamfer { a: PathBuf, b: PathBuf },
    /// Translate the test set and compare with the ground truth (gt_<B>_test, gt_<A>_test):
    /// Chamfer, EMD/n and, for 2D clouds, the paper's image MSE / IOU against the glyph
    /// images; writes eval.json, eval.md.
    Eval {
        #[arg(long)]
        run: PathBuf,
        /// Score another pair folder of the same two domains (default: the run's own data).
        #[arg(long)]
        data: Option<PathBuf>,
        /// Which shapes: `test` (the test split), or `all` (both splits: for a folder the run
        /// was not trained on; train shapes take the same-name shape of the other domain as
        /// ground truth).
        #[arg(long, default_value = "test", value_parser = ["test", "all"])]
        split: String,
        /// Where eval.json and eval.md go (default: the run directory).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Hull radius in pixels for the image metrics (default: 10 * sqrt(2048 / points)).
        #[arg(long)]
        radius: Option<f32>,
        /// Instead: evaluate the upsampler on the test split against this dense pair folder
        /// (EMD/n of 4,096 random points, upsampled vs the sparse output repeated m times).
        #[arg(long)]
        dense_data: Option<PathBuf>,
    },
    /// Build data sets from Debian packages (fonts, furniture).
    #[command(subcommand)]
    Data(DataCmd),
    /// Sample a mesh (OBJ, PLY, STL) uniformly by area into a point cloud, normalised to a
    /// unit bounding-box diagonal.
    Sample {
        mesh: PathBuf,
        #[arg(long, default_value_t = 2048)]
        points: usize,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
}

#[derive(Subcommand)]
enum DataCmd {
    /// Letter pairs from real fonts: content (G-R, A-H, M-N, any two letters) or style
    /// (Thin-Thick, Regular-Italic, Wide-Narrow).
    Fonts {
        /// Debian font package list to download (e.g. shared/data/debian-latin-font-packages.txt).
        #[arg(long)]
        list: Option<PathBuf>,
        /// Font folders or files to scan as well (or instead).
        #[arg(long = "fonts")]
        font_dirs: Vec<PathBuf>,
        #[arg(long, default_value = "G-R")]
        pair: String,
        /// Letters for style pairs (default A-Z).
        #[arg(long, default_value = "")]
        letters: String,
        #[arg(long, default_value_t = 2048)]
        points: usize,
        #[arg(long)]
        max_fonts: Option<usize>,
        #[arg(long, default_value = "data")]
        out: PathBuf,
        /// Where downloads and extracted fonts are kept.
        #[arg(long)]
        work_dir: Option<PathBuf>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Chair-table and sofa-bed pairs from Debian's Sweet Home 3D furniture.
    Furniture {
        #[arg(long, default_value = "data/furniture")]
        out: PathBuf,
        #[arg(long)]
        work_dir: Option<PathBuf>,
        #[arg(long, default_value_t = 2048)]
        points: usize,
        /// Also write 16,384-point (or this many) dense sets for the upsampler.
        #[arg(long)]
        dense_points: Option<usize>,
        #[arg(long, default_value_t = 0.2)]
        test_fraction: f32,
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
}

#[derive(Args, Clone)]
struct TrainArgs {
    /// Domain pair folder `<root>/<A>-<B>` with A_train, A_test, B_train, B_test.
    #[arg(long, default_value = "data/G-R")]
    data: PathBuf,
    /// Run directory.
    #[arg(long)]
    out: PathBuf,
    /// `paper` (2,048 points, the paper's widths) or `small` (256 points, narrower layers,
    /// 8 + 100 epochs: the README's main job, about five minutes on a CPU driver).
    #[arg(long, default_value = "paper")]
    preset: String,
    #[arg(long)]
    points: Option<usize>,
    /// The autoencoder's schedule (the translators take only --seed; see --gan-epochs).
    #[command(flatten)]
    sched: Schedule,
    #[arg(long)]
    checkpoint_every: Option<usize>,
    /// Translator epochs (`train` only).
    #[arg(long)]
    gan_epochs: Option<usize>,
    #[arg(long)]
    resume: bool,
    #[arg(long)]
    force: bool,
    /// Skip unreadable shapes with a warning instead of stopping.
    #[arg(long)]
    skip_bad: bool,
    /// Train on at most this many shapes of each domain.
    #[arg(long)]
    limit: Option<usize>,
    #[arg(long)]
    no_feature_loss: bool,
    #[arg(long)]
    no_cycle_loss: bool,
}

/// Overrides of a stage's schedule; each stage's config has its own defaults.
#[derive(Args, Clone, Default)]
struct Schedule {
    #[arg(long)]
    epochs: Option<usize>,
    #[arg(long)]
    batch: Option<usize>,
    #[arg(long)]
    lr: Option<f32>,
    #[arg(long)]
    seed: Option<u64>,
}

impl Schedule {
    fn apply(&self, epochs: &mut usize, batch: &mut usize, lr: &mut f32, seed: &mut u64) {
        *epochs = self.epochs.unwrap_or(*epochs);
        *batch = self.batch.unwrap_or(*batch);
        *lr = self.lr.unwrap_or(*lr);
        *seed = self.seed.unwrap_or(*seed);
    }
}

#[derive(Args, Clone)]
struct GanArgs {
    #[arg(long)]
    run: PathBuf,
    #[command(flatten)]
    sched: Schedule,
    #[arg(long)]
    lambda2: Option<f32>,
    #[arg(long)]
    no_feature_loss: bool,
    #[arg(long)]
    no_cycle_loss: bool,
    #[arg(long)]
    resume: bool,
    #[arg(long)]
    force: bool,
}

fn ae_configs(a: &TrainArgs) -> Result<(AeConfig, AeTrainConfig)> {
    let mut model = match a.preset.as_str() {
        "paper" => AeConfig::default(),
        "small" => AeConfig::small(a.points.unwrap_or(256), 4),
        p => return Err(Error::new(format!("--preset {p}: expected paper or small"))),
    };
    if let Some(p) = a.points {
        if a.preset == "paper" {
            model = AeConfig { points: p, ..model };
        }
    }
    let mut train = AeTrainConfig::default();
    if a.preset == "small" {
        train.epochs = 8;
        train.lr = 1e-3;
        train.checkpoint_every = 2;
    }
    a.sched.apply(&mut train.epochs, &mut train.batch, &mut train.lr, &mut train.seed);
    train.checkpoint_every = a.checkpoint_every.unwrap_or(train.checkpoint_every);
    Ok((model, train))
}

fn ae_options(a: &TrainArgs) -> Result<stage_ae::AeOptions> {
    let (model, train) = ae_configs(a)?;
    Ok(stage_ae::AeOptions {
        data: a.data.clone(),
        out: a.out.clone(),
        model,
        train,
        resume: a.resume,
        force: a.force,
        skip_bad: a.skip_bad,
        limit: a.limit,
    })
}

fn gan_config(sched: &Schedule, no_fp: bool, no_cy: bool) -> TranslatorConfig {
    let mut c = TranslatorConfig::default();
    sched.apply(&mut c.epochs, &mut c.batch, &mut c.lr, &mut c.seed);
    c.feature_loss = !no_fp;
    c.cycle_loss = !no_cy;
    c
}

fn run(cli: Cli) -> Result<()> {
    if !matches!(cli.cmd, Cmd::Data(_) | Cmd::Sample { .. }) {
        logan_engine::init(&logan_engine::DeviceOptions { adapter: cli.adapter.clone() })?;
    }
    match cli.cmd {
        Cmd::Data(DataCmd::Fonts { list, font_dirs, pair, letters, points, max_fonts, out, work_dir, seed }) => {
            let mut args = logan_gpu::data::fonts::FontsArgs {
                list,
                font_dirs,
                pair,
                letters,
                points,
                max_fonts,
                out,
                seed,
                ..Default::default()
            };
            if let Some(w) = work_dir {
                args.work_dir = w;
            }
            logan_gpu::data::fonts::run_fonts_command(&args).map(|_| ())
        }
        Cmd::Data(DataCmd::Furniture { out, work_dir, points, dense_points, test_fraction, seed }) => {
            let work = work_dir.unwrap_or_else(|| std::env::temp_dir().join("logan-furniture"));
            let report =
                logan_gpu::data::furniture::build_furniture(&out, &work, points, dense_points, test_fraction, seed)?;
            eprintln!("{report}");
            Ok(())
        }
        Cmd::Sample { mesh, points, out, seed } => {
            use rand::SeedableRng;
            let m = logan_gpu::io::mesh::read_mesh(&mesh)?;
            let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
            let mut pts =
                logan_gpu::io::mesh::sample_surface(&m, points, &mut rng).map_err(|e| e.context(mesh.display()))?;
            logan_gpu::io::mesh::normalize_unit_diagonal(&mut pts);
            logan_gpu::io::ply::write_ply(&out, &pts)?;
            eprintln!("wrote {points} points sampled from {} to {}", mesh.display(), out.display());
            Ok(())
        }
        Cmd::Info => logan_gpu::info::print_info(),
        Cmd::TrainAe(a) => stage_ae::train_ae(&ae_options(&a)?).map(|_| ()),
        Cmd::Train(a) => {
            let opts = ae_options(&a)?;
            let train = opts.train.clone();
            let ae_done = a.out.join(logan_gpu::run::AE_CKPT).exists() && a.resume;
            if ae_done {
                eprintln!("stage 1/3: autoencoder (resuming if unfinished)");
            } else {
                eprintln!("stage 1/3: autoencoder");
            }
            stage_ae::train_ae(&opts)?;
            eprintln!("stage 2/3: encoding every shape");
            stage_encode::encode(&a.out, &a.data, a.skip_bad, &stage_ae::emd_params(&train))?;
            eprintln!("stage 3/3: latent translators");
            let sched = Schedule { epochs: a.gan_epochs, seed: a.sched.seed, ..Default::default() };
            let mut cfg = gan_config(&sched, a.no_feature_loss, a.no_cycle_loss);
            if a.preset == "small" && a.gan_epochs.is_none() {
                cfg.epochs = 100;
                cfg.lr_halve_every = 50;
            }
            stage_gan::train_translator(
                &a.out,
                &stage_gan::GanOptions { cfg, resume: a.resume, force: a.force || !a.resume },
            )?;
            eprintln!("done: run `logan-gpu translate --run {} --test-set`", a.out.display());
            Ok(())
        }
        Cmd::Encode { run, data, skip_bad } => {
            let data = match data {
                Some(d) => d,
                None => PathBuf::from(
                    logan_gpu::run::read_json(&run.join("run.json"))?
                        .get("data")
                        .and_then(|d| d.as_str())
                        .unwrap_or_default(),
                ),
            };
            let (_, ck) = stage_ae::load_ae(&run, None)?;
            let train: AeTrainConfig =
                serde_json::from_str(ck.get("train", &run.join(logan_gpu::run::AE_CKPT))?).unwrap_or_default();
            stage_encode::encode(&run, &data, skip_bad, &stage_ae::emd_params(&train)).map(|_| ())
        }
        Cmd::Reconstruct { run, inputs, out } => {
            let mut files = Vec::new();
            for i in inputs {
                if i.is_dir() {
                    let mut v: Vec<PathBuf> = std::fs::read_dir(&i)
                        .map_err(|e| Error::new(format!("{}: {e}", i.display())))?
                        .filter_map(|e| e.ok().map(|e| e.path()))
                        .filter(|p| p.extension().is_some_and(|x| x == "ply"))
                        .collect();
                    v.sort();
                    files.extend(v);
                } else {
                    files.push(i);
                }
            }
            if files.is_empty() {
                return Err(Error::new("reconstruct: no input shapes given"));
            }
            stage_encode::reconstruct(&run, &files, &out)
        }
        Cmd::TrainTranslator(g) => {
            let mut cfg = gan_config(&g.sched, g.no_feature_loss, g.no_cycle_loss);
            if let Some(l) = g.lambda2 {
                cfg.lambda2 = l;
            }
            stage_gan::train_translator(&g.run, &stage_gan::GanOptions { cfg, resume: g.resume, force: g.force })
        }
        Cmd::TrainUpsampler { run, dense_data, domain, m, sched, sample_points, limit, force } => {
            let mut cfg = logan_gpu::config::UpsamplerConfig::default();
            cfg.m = m.unwrap_or(cfg.m);
            sched.apply(&mut cfg.epochs, &mut cfg.batch, &mut cfg.lr, &mut cfg.seed);
            cfg.sample_points = sample_points.unwrap_or(cfg.sample_points);
            let domains = logan_gpu::stage_upsample::parse_domains(&run, &domain)?;
            let opts = logan_gpu::stage_upsample::UpsampleOptions { cfg, dense_data, domains, limit, force };
            logan_gpu::stage_upsample::train_upsampler(&run, &opts).map(|_| ())
        }
        Cmd::Translate { run, to, input, out, test_set, no_retrieval, upsample } => {
            if test_set {
                let out = out.unwrap_or_else(|| run.join("translations"));
                stage_translate::translate_test_set(
                    &run,
                    &out,
                    !no_retrieval,
                    &logan_engine::ops::emd::AuctionParams::default(),
                    upsample,
                )
                .map(|_| ())
            } else {
                let (Some(to), Some(input), Some(out)) = (to, input, out) else {
                    return Err(Error::new("translate: give --to DOMAIN INPUT --out DIR, or --test-set"));
                };
                let to_b = stage_translate::direction(&run, &to)?;
                stage_translate::translate_files(&run, to_b, &input, &out, upsample).map(|_| ())
            }
        }
        Cmd::Emd { a, b, exact, eps, max_rounds } => logan_gpu::info::emd_command(&a, &b, exact, eps, max_rounds),
        Cmd::Chamfer { a, b } => logan_gpu::info::chamfer_command(&a, &b),
        Cmd::Eval { run, out, dense_data: Some(dense), .. } => {
            let out = out.unwrap_or_else(|| run.clone());
            logan_gpu::stage_upsample::evaluate_dense(&run, &dense, &out).map(|_| ())
        }
        Cmd::Eval { run, out, radius, data, split, dense_data: None } => {
            let split = if split == "all" {
                logan_gpu::stage_eval::EvalSplit::All
            } else {
                logan_gpu::stage_eval::EvalSplit::Test
            };
            logan_gpu::stage_eval::evaluate(
                &run,
                &logan_gpu::stage_eval::EvalOptions { out, radius, data, split, ..Default::default() },
            )
            .map(|_| ())
        }
    }
}

fn main() {
    let cli = Cli::parse();
    if let Err(e) = run(cli) {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
