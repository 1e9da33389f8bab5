//! `logan-gpu`: train LOGAN and translate shapes with it. Every failure prints one line
//! naming the file or cause and exits non-zero.

use clap::{Args, Parser, Subcommand};
use logan_gpu::config::{AeConfig, AeTrainConfig, Preset, TranslatorConfig};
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
    TrainAe(AeArgs),
    /// Write the latent codes of every shape and the test reconstruction error.
    Encode {
        /// Run directory (with the autoencoder, `logan-gpu train-ae`).
        #[arg(long, alias = "checkpoint")]
        run: PathBuf,
        /// The domain pair (default: the one the run was trained on).
        #[arg(long)]
        data: Option<PathBuf>,
        /// Skip unreadable shapes with a warning instead of stopping.
        #[arg(long)]
        skip_bad: bool,
    },
    /// Decode shapes from z and from each z_k alone, with a picture grid.
    Reconstruct {
        /// Run directory (with the autoencoder).
        #[arg(long)]
        run: PathBuf,
        /// PLY files or folders of them.
        inputs: Vec<PathBuf>,
        /// Folder for the decoded PLYs and reconstruction.png.
        #[arg(long)]
        out: PathBuf,
    },
    /// Stage 2: train the latent translators on the run's codes.
    TrainTranslator(GanArgs),
    /// Translate shapes: one file, a folder, or the whole test set.
    Translate {
        /// Run directory (with the autoencoder and the translators).
        #[arg(long)]
        run: PathBuf,
        /// Target domain (its name, or A / B).
        #[arg(long)]
        to: Option<String>,
        /// A PLY file or a folder of them.
        input: Option<PathBuf>,
        /// Output folder (with --test-set: default `<run>/translations`).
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
        /// Run directory (with the autoencoder).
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
        /// Continue from the run's upsampler checkpoint (same settings; more --epochs allowed).
        #[arg(long)]
        resume: bool,
        /// Replace the run's upsampler.
        #[arg(long)]
        force: bool,
    },
    /// Earth Mover's Distance between two clouds of the same size.
    Emd {
        /// A PLY cloud.
        a: PathBuf,
        /// Another PLY cloud of as many points.
        b: PathBuf,
        /// Also solve the exact assignment on the CPU and print the gap.
        #[arg(long)]
        exact: bool,
        /// The auction's final epsilon (1e-4): the cost is within n * eps of the optimum.
        #[arg(long)]
        eps: Option<f32>,
        /// At most this many auction rounds per epsilon phase (100; a capped last phase is completed on the host by shortest augmenting paths).
        #[arg(long)]
        max_rounds: Option<u32>,
    },
    /// Chamfer distance between two clouds.
    Chamfer {
        /// A PLY cloud.
        a: PathBuf,
        /// Another PLY cloud.
        b: PathBuf,
    },
    /// Translate the test set and compare with the ground truth (gt_<B>_test, gt_<A>_test):
    /// Chamfer, EMD/n and, for 2D clouds, the paper's image MSE / IOU against the glyph
    /// images; writes eval.json, eval.md.
    Eval {
        /// Run directory (with the autoencoder and the translators).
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
        /// The mesh file.
        mesh: PathBuf,
        /// Points to sample.
        #[arg(long, default_value_t = 2048)]
        points: usize,
        /// The PLY file to write.
        #[arg(long)]
        out: PathBuf,
        /// Seed of the sampling: the same seed gives the same points.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
}

#[derive(Subcommand)]
enum DataCmd {
    /// Letter pairs from real fonts: content (G-R, A-H, M-N, any two letters) or style
    /// (Thin-Thick, Regular-Italic, Wide-Narrow).
    Fonts {
        /// Debian font package list to download (e.g. data/font-packages.txt).
        #[arg(long)]
        list: Option<PathBuf>,
        /// Font folders or files to scan as well (or instead).
        #[arg(long = "fonts")]
        font_dirs: Vec<PathBuf>,
        /// Two letters (`G-R`) or a style pair (`Thin-Thick`, `Regular-Italic`, `Wide-Narrow`).
        #[arg(long, default_value = "G-R")]
        pair: String,
        /// Letters for style pairs (default A-Z).
        #[arg(long, default_value = "")]
        letters: String,
        /// Points per shape.
        #[arg(long, default_value_t = 2048)]
        points: usize,
        /// At most this many faces, spread over the split groups (style pairs: a side).
        #[arg(long)]
        max_fonts: Option<usize>,
        /// Output root: the pair goes to `<out>/<A>-<B>`.
        #[arg(long, default_value = "data")]
        out: PathBuf,
        /// Where downloads and extracted fonts are kept (default: a folder in the temp dir).
        #[arg(long)]
        work_dir: Option<PathBuf>,
        /// Seed of the face choice, the split and the sampling.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Chair-table and sofa-bed pairs from Debian's Sweet Home 3D furniture.
    Furniture {
        /// Output root: the pairs go to `<out>/chair-table`, `<out>/sofa-bed`.
        #[arg(long, default_value = "data/furniture")]
        out: PathBuf,
        /// Where downloads and extracted packages are kept (default: a folder in the temp dir).
        #[arg(long)]
        work_dir: Option<PathBuf>,
        /// Points per shape.
        #[arg(long, default_value_t = 2048)]
        points: usize,
        /// Also write 16,384-point (or this many) dense sets for the upsampler.
        #[arg(long)]
        dense_points: Option<usize>,
        /// Share of each class that goes to the test split (by a hash of the model id).
        #[arg(long, default_value_t = 0.2)]
        test_fraction: f32,
        /// Seed of the sampling.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
}

/// `train-ae`'s flags, also `train`'s: the data, the run and the autoencoder.
#[derive(Args, Clone)]
struct AeArgs {
    /// Domain pair folder `<root>/<A>-<B>` with A_train, A_test, B_train, B_test.
    #[arg(long, default_value = "data/G-R")]
    data: PathBuf,
    /// Run directory.
    #[arg(long)]
    out: PathBuf,
    /// `paper`: the paper's network and schedule (2,048 points, 400 + 600 epochs; a GPU's
    /// job). `small`: the README's main job, about ten minutes on lavapipe on 2 cores.
    /// `long`: the same network as `small` trained about an hour on lavapipe.
    #[arg(long, value_enum, default_value = "paper")]
    preset: Preset,
    /// Points per shape (the preset's by default; shapes are resampled to it).
    #[arg(long)]
    points: Option<usize>,
    /// Divide the encoder's layer widths by this (1 = the paper's; the preset's by default).
    #[arg(long)]
    width_div: Option<usize>,
    /// Divide the decoder's hidden widths by this (1 = the paper's; the preset's by default).
    #[arg(long)]
    decoder_div: Option<usize>,
    /// The autoencoder's schedule (the translators take only --seed; see --gan-epochs).
    #[command(flatten)]
    sched: Schedule,
    /// Decay the autoencoder's learning rate to this (cosine over the run; default: the
    /// preset's; `--lr-final 0` is not constant, it decays to zero).
    #[arg(long)]
    lr_final: Option<f32>,
    /// Add this weight of Chamfer to the autoencoder's EMD loss (see
    /// `AeTrainConfig::chamfer_weight`; default: the preset's, 0 for the paper).
    #[arg(long)]
    chamfer_weight: Option<f32>,
    /// Save a checkpoint every this many epochs.
    #[arg(long)]
    checkpoint_every: Option<usize>,
    /// Continue the run from its checkpoints (an unfinished or extended stage).
    #[arg(long)]
    resume: bool,
    /// Replace an existing run directory's checkpoints.
    #[arg(long)]
    force: bool,
    /// Skip unreadable shapes with a warning instead of stopping.
    #[arg(long)]
    skip_bad: bool,
    /// Train on at most this many shapes of each domain.
    #[arg(long)]
    limit: Option<usize>,
}

/// `train`'s flags: the autoencoder's, and those of the translators it trains next.
#[derive(Args, Clone)]
struct TrainArgs {
    #[command(flatten)]
    ae: AeArgs,
    /// Translator epochs (default: the preset's).
    #[arg(long)]
    gan_epochs: Option<usize>,
    /// Translator iterations per epoch (default: the preset's, else the paper's count
    /// from the data size).
    #[arg(long)]
    gan_iters_per_epoch: Option<usize>,
    /// Train the translators without the feature-preservation loss (an ablation).
    #[arg(long)]
    no_feature_loss: bool,
    /// Train the translators without the cycle loss (an ablation).
    #[arg(long)]
    no_cycle_loss: bool,
}

/// Overrides of a stage's schedule; each stage's config has its own defaults.
#[derive(Args, Clone, Default)]
struct Schedule {
    /// Training epochs (the stage's or preset's default otherwise).
    #[arg(long)]
    epochs: Option<usize>,
    /// Shapes (or codes) per batch.
    #[arg(long)]
    batch: Option<usize>,
    /// Adam's learning rate (the translators': its value before the halvings).
    #[arg(long)]
    lr: Option<f32>,
    /// Seed of initialisation, shuffles and sampling: the same seed gives the same run.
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
    /// Run directory (with the autoencoder's codes, `logan-gpu encode`).
    #[arg(long)]
    run: PathBuf,
    /// Start from this preset's translator settings (default: the preset the run was
    /// trained with, else `paper`).
    #[arg(long, value_enum)]
    preset: Option<Preset>,
    #[command(flatten)]
    sched: Schedule,
    /// Iterations per epoch (default: the preset's, else the paper's count from the data size).
    #[arg(long)]
    iters_per_epoch: Option<usize>,
    /// Gradient-penalty weight lambda_2 (10; the paper used 40 for its smallest sets).
    #[arg(long)]
    lambda2: Option<f32>,
    /// Train without the feature-preservation loss (an ablation).
    #[arg(long)]
    no_feature_loss: bool,
    /// Train without the cycle loss (an ablation).
    #[arg(long)]
    no_cycle_loss: bool,
    /// Continue from the run's translator checkpoint.
    #[arg(long)]
    resume: bool,
    /// Replace the run's translators.
    #[arg(long)]
    force: bool,
}

/// The preset a run was trained with, as `train`/`train-ae` recorded it in `run.json`.
fn run_preset(run: &std::path::Path) -> Option<Preset> {
    let j = logan_gpu::run::read_json(&run.join("run.json")).ok()?;
    <Preset as clap::ValueEnum>::from_str(j.get("preset")?.as_str()?, true).ok()
}

/// Records the preset in `run.json`, for later stages' defaults.
fn record_preset(run: &std::path::Path, preset: Preset) -> Result<()> {
    let path = run.join("run.json");
    let mut j = logan_gpu::run::read_json(&path)?;
    let name = clap::ValueEnum::to_possible_value(&preset).map(|v| v.get_name().to_string()).unwrap_or_default();
    j["preset"] = serde_json::Value::String(name);
    logan_gpu::run::write_json(&path, &j)
}

fn ae_configs(a: &AeArgs) -> Result<(AeConfig, AeTrainConfig)> {
    let mut model = a.preset.autoencoder(a.points);
    if let Some(div) = a.width_div {
        let decoder = model.decoder.clone();
        model = AeConfig { decoder, ..AeConfig::small(model.points, div.max(1)) };
        if a.preset == Preset::Paper {
            // The paper's centroids and neighbours, narrower layers only.
            let paper = AeConfig::default();
            for (s, p) in model.sa.iter_mut().zip(&paper.sa) {
                s.nsample = p.nsample;
            }
        }
    }
    if let Some(div) = a.decoder_div {
        model = model.with_decoder_div(div);
    }
    let mut train = a.preset.ae_training();
    a.sched.apply(&mut train.epochs, &mut train.batch, &mut train.lr, &mut train.seed);
    train.checkpoint_every = a.checkpoint_every.unwrap_or(train.checkpoint_every);
    train.lr_final = a.lr_final.or(train.lr_final);
    train.chamfer_weight = a.chamfer_weight.unwrap_or(train.chamfer_weight);
    Ok((model, train))
}

fn ae_options(a: &AeArgs) -> Result<stage_ae::AeOptions> {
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

fn gan_config(preset: Preset, sched: &Schedule, no_fp: bool, no_cy: bool) -> TranslatorConfig {
    let mut c = preset.translator();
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
        Cmd::TrainAe(a) => {
            let (_, _held) = stage_ae::train_ae_held(&ae_options(&a)?)?;
            record_preset(&a.out, a.preset)
        }
        Cmd::Train(TrainArgs { ae: a, gan_epochs, gan_iters_per_epoch, no_feature_loss, no_cycle_loss }) => {
            let opts = ae_options(&a)?;
            let train = opts.train.clone();
            let ae_done = a.out.join(logan_gpu::run::AE_CKPT).exists() && a.resume;
            if ae_done {
                eprintln!("stage 1/3: autoencoder (resuming if unfinished)");
            } else {
                eprintln!("stage 1/3: autoencoder");
            }
            // The run stays held from the autoencoder to the translators.
            let (_, _held) = stage_ae::train_ae_held(&opts)?;
            record_preset(&a.out, a.preset)?;
            eprintln!("stage 2/3: encoding every shape");
            stage_encode::encode(&a.out, &a.data, a.skip_bad, &stage_ae::emd_params(&train))?;
            eprintln!("stage 3/3: latent translators");
            let sched = Schedule { epochs: gan_epochs, seed: a.sched.seed, ..Default::default() };
            let mut cfg = gan_config(a.preset, &sched, no_feature_loss, no_cycle_loss);
            cfg.iterations_per_epoch = gan_iters_per_epoch.or(cfg.iterations_per_epoch);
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
            let train: AeTrainConfig = serde_json::from_str(ck.get("train")?).unwrap_or_default();
            stage_encode::encode(&run, &data, skip_bad, &stage_ae::emd_params(&train)).map(|_| ())
        }
        Cmd::Reconstruct { run, inputs, out } => {
            let files = logan_gpu::io::ply_inputs(&inputs)?;
            if files.is_empty() {
                return Err(Error::new("reconstruct: no input shapes given"));
            }
            stage_encode::reconstruct(&run, &files, &out)
        }
        Cmd::TrainTranslator(g) => {
            let preset = g.preset.or_else(|| run_preset(&g.run)).unwrap_or(Preset::Paper);
            let mut cfg = gan_config(preset, &g.sched, g.no_feature_loss, g.no_cycle_loss);
            cfg.iterations_per_epoch = g.iters_per_epoch.or(cfg.iterations_per_epoch);
            if let Some(l) = g.lambda2 {
                cfg.lambda2 = l;
            }
            stage_gan::train_translator(&g.run, &stage_gan::GanOptions { cfg, resume: g.resume, force: g.force })
        }
        Cmd::TrainUpsampler { run, dense_data, domain, m, sched, sample_points, limit, resume, force } => {
            let mut cfg = logan_gpu::config::UpsamplerConfig::default();
            cfg.m = m.unwrap_or(cfg.m);
            sched.apply(&mut cfg.epochs, &mut cfg.batch, &mut cfg.lr, &mut cfg.seed);
            cfg.sample_points = sample_points.unwrap_or(cfg.sample_points);
            let domains = logan_gpu::stage_upsample::parse_domains(&run, &domain)?;
            let opts = logan_gpu::stage_upsample::UpsampleOptions { cfg, dense_data, domains, limit, resume, force };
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
        Cmd::Emd { a, b, exact, eps, max_rounds } => logan_gpu::distances::emd_command(&a, &b, exact, eps, max_rounds),
        Cmd::Chamfer { a, b } => logan_gpu::distances::chamfer_command(&a, &b),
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

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    fn walk(cmd: &clap::Command, path: &str, missing: &mut Vec<String>) {
        for a in cmd.get_arguments() {
            if a.get_help().is_none() && a.get_long_help().is_none() {
                missing.push(format!("{path}: {}", a.get_id()));
            }
        }
        for sub in cmd.get_subcommands() {
            walk(sub, &format!("{path} {}", sub.get_name()), missing);
        }
    }

    /// Every flag and argument of every command has a help line.
    #[test]
    fn every_flag_says_what_it_is() {
        let mut cli = Cli::command();
        cli.build();
        let mut missing = Vec::new();
        walk(&cli, "logan-gpu", &mut missing);
        assert!(missing.is_empty(), "without a help line: {missing:?}");
    }

    /// Each command shows only the flags it uses: the translators' are `train`'s alone.
    #[test]
    fn train_ae_shows_no_translator_flags() {
        let cli = Cli::command();
        let ids = |name: &str| -> Vec<String> {
            let cmd = cli.find_subcommand(name).unwrap();
            cmd.get_arguments().map(|a| a.get_id().to_string()).collect()
        };
        let (train, train_ae) = (ids("train"), ids("train-ae"));
        for f in ["gan_epochs", "gan_iters_per_epoch", "no_feature_loss", "no_cycle_loss"] {
            assert!(train.iter().any(|a| a == f), "train lacks --{f}");
            assert!(!train_ae.iter().any(|a| a == f), "train-ae shows --{f}");
        }
        // Everything train-ae takes, train takes too.
        assert!(train_ae.iter().all(|a| train.contains(a)), "{train_ae:?} vs {train:?}");
    }
}
