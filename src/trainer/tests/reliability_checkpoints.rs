//! Issue #8, parts 2-5: checkpoints survive SIGKILL mid-write, corrupt or foreign
//! checkpoints are refused, a killed and resumed run ends bitwise identical to an
//! uninterrupted one (autoencoder, translators, upsampler), the same seed gives the same
//! losses and the same checkpoint file, and a run directory is not overwritten without
//! --force.
//!
//! Killed runs are child processes: this test binary started again with
//! `LOGAN_REL_CHILD=<data>|<out>` set, which runs `child_trains_when_asked` only.

mod common;
use common::make_ring_bar_pair;
use logan_gpu::checkpoint::Checkpoint;
use logan_gpu::config::{AeConfig, AeTrainConfig, TranslatorConfig, UpsamplerConfig};
use logan_gpu::data::pairs::Domain;
use logan_gpu::run::{AE_CKPT, CODES, GAN_CKPT, UPSAMPLER_CKPT};
use logan_gpu::{stage_ae, stage_encode, stage_gan, stage_upsample};
use rand::{Rng, SeedableRng};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_logan-gpu");
const POINTS: usize = 64;
const EPOCHS: usize = 5;
const CHILD_ENV: &str = "LOGAN_REL_CHILD";

fn tiny_model() -> AeConfig {
    common::reliability_model(POINTS)
}

fn opts(data: &Path, out: &Path, epochs: usize, resume: bool) -> stage_ae::AeOptions {
    stage_ae::AeOptions {
        resume,
        ..stage_ae::AeOptions::new(
            data.to_path_buf(),
            out.to_path_buf(),
            tiny_model(),
            AeTrainConfig { epochs, batch: 8, lr: 2e-3, seed: 5, checkpoint_every: 1, ..AeTrainConfig::default() },
        )
    }
}

fn tmp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("logan-rel-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn losses(run: &Path) -> Vec<u32> {
    std::fs::read_to_string(run.join("ae_log.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (v["loss"].as_f64().unwrap() as f32).to_bits()
        })
        .collect()
}

/// Asserts two checkpoints hold the same tensors, bit for bit, and the same epoch and
/// optimiser steps.
fn assert_same_tensors(a: &Path, b: &Path) {
    let (ca, cb) = (Checkpoint::load(a).unwrap(), Checkpoint::load(b).unwrap());
    assert_eq!(ca.meta.get("epoch"), cb.meta.get("epoch"));
    fn steps(c: &Checkpoint) -> Vec<(&String, &String)> {
        c.meta.iter().filter(|(k, _)| k.ends_with("step")).collect()
    }
    assert!(!steps(&ca).is_empty(), "{}: no optimiser step count", a.display());
    assert_eq!(steps(&ca), steps(&cb), "optimiser steps differ");
    let names = |c: &Checkpoint| c.tensors.keys().cloned().collect::<Vec<_>>();
    assert_eq!(names(&ca), names(&cb), "tensor names differ");
    for (k, (sa, da)) in &ca.tensors {
        let (sb, db) = &cb.tensors[k];
        assert_eq!(sa, sb, "tensor {k}: shapes differ");
        let diff = da.iter().zip(db).filter(|(x, y)| x.to_bits() != y.to_bits()).count();
        assert_eq!(diff, 0, "tensor {k}: {diff} of {} values differ", da.len());
    }
}

/// Asserts two files are the same, byte for byte (same inputs and seed: the same checkpoint).
fn assert_same_file(a: &Path, b: &Path) {
    let (x, y) = (std::fs::read(a).unwrap(), std::fs::read(b).unwrap());
    let first = x.iter().zip(&y).position(|(p, q)| p != q);
    assert!(
        x == y,
        "{} and {} differ ({} vs {} bytes, first at {first:?})",
        a.display(),
        b.display(),
        x.len(),
        y.len()
    );
}

/// The child side: trains (resuming when a checkpoint is there) and exits. Does nothing
/// in a normal test run.
#[test]
fn child_trains_when_asked() {
    let Ok(spec) = std::env::var(CHILD_ENV) else { return };
    let (data, out) = spec.split_once('|').unwrap();
    stage_ae::train_ae(&opts(Path::new(data), Path::new(out), EPOCHS, true)).unwrap();
}

/// This test binary again, running only the child test `test`, with `env` set to `value`.
fn spawn_test(test: &str, env: &str, value: impl AsRef<std::ffi::OsStr>) -> std::process::Child {
    Command::new(std::env::current_exe().unwrap())
        .args(["--exact", test, "--test-threads=1", "--nocapture"])
        .env(env, value)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap()
}

fn spawn_child(data: &Path, out: &Path) -> std::process::Child {
    spawn_test("child_trains_when_asked", CHILD_ENV, format!("{}|{}", data.display(), out.display()))
}

#[test]
fn sigkill_keeps_checkpoint_and_resume_is_bitwise_identical() {
    let tmp = tmp_dir("kill");
    let data = make_ring_bar_pair(&tmp, 16, POINTS);

    // Uninterrupted reference, twice: the same seed gives the same losses (and weights).
    let t0 = Instant::now();
    let reference = tmp.join("reference");
    stage_ae::train_ae(&opts(&data, &reference, EPOCHS, false)).unwrap();
    let t_ref = t0.elapsed();
    let again = tmp.join("again");
    stage_ae::train_ae(&opts(&data, &again, EPOCHS, false)).unwrap();
    let (l1, l2) = (losses(&reference), losses(&again));
    assert_eq!(l1.len(), EPOCHS);
    assert_eq!(l1, l2, "two runs with the same seed logged different losses");
    assert_same_tensors(&reference.join(AE_CKPT), &again.join(AE_CKPT));
    assert_same_file(&reference.join(AE_CKPT), &again.join(AE_CKPT));

    // The same run in a child killed with SIGKILL at random times (checkpoints every
    // epoch, so some kills land in or near a write), resumed each time.
    let killed = tmp.join("killed");
    let ck = killed.join(AE_CKPT);
    let mut rng = rand::rngs::StdRng::seed_from_u64(17);
    // A child also pays for device start-up and shader compilation.
    let mut span = t_ref.as_secs_f64() + 2.0;
    let mut kills = Vec::new();
    let mut finished = false;
    for attempt in 0..20 {
        // Only a child that starts from nothing tells how long a whole run takes: a resumed
        // one (say after a kill that landed past the last checkpoint) may end at once.
        let fresh = !ck.exists();
        let started = Instant::now();
        let mut child = spawn_child(&data, &killed);
        if kills.len() >= 5 {
            // Enough kills: let it finish.
            let st = child.wait().unwrap();
            assert!(st.success(), "resumed child failed: {st}");
            finished = true;
            break;
        }
        let delay = Duration::from_secs_f64(rng.random_range(0.05..span));
        let mut exited = None;
        while started.elapsed() < delay {
            if let Some(st) = child.try_wait().unwrap() {
                exited = Some(st);
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        if let Some(st) = exited {
            assert!(st.success(), "child {attempt} failed: {st}");
            if kills.len() >= 3 {
                finished = true;
                break;
            }
            // It finished before enough kills: start over, killing sooner (the floor keeps
            // the range non-empty however fast the machine).
            if fresh {
                span = span.min(started.elapsed().as_secs_f64() * 0.9).max(0.1);
            }
            println!(
                "child {attempt} finished in {:?} before enough kills; again with kills within {span:.1} s",
                started.elapsed()
            );
            std::fs::remove_dir_all(&killed).unwrap();
            kills.clear();
            continue;
        }
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        // Whatever the moment, the checkpoint on disk is a whole one.
        let epoch = if ck.exists() {
            let c = Checkpoint::load(&ck).unwrap_or_else(|e| panic!("checkpoint after kill {attempt}: {e}"));
            c.meta["epoch"].parse::<usize>().unwrap()
        } else {
            0
        };
        kills.push((delay.as_millis(), epoch));
    }
    assert!(finished);
    println!("SIGKILLs (after ms, checkpoint epoch then): {kills:?}");
    assert!(!kills.is_empty(), "no kill landed before the run ended");
    assert_same_tensors(&reference.join(AE_CKPT), &ck);
    assert_same_file(&reference.join(AE_CKPT), &ck);
    assert_eq!(losses(&killed), l1, "the resumed run's log differs from the uninterrupted one");

    // Kills at chosen points too: after epoch 1 and after epoch 3 are checkpointed.
    let staged = tmp.join("staged");
    let sck = staged.join(AE_CKPT);
    for stop_at in [1usize, 3] {
        let mut child = spawn_child(&data, &staged);
        let deadline = Instant::now() + Duration::from_secs(120);
        loop {
            let ep =
                Checkpoint::load(&sck).ok().and_then(|c| c.meta.get("epoch").and_then(|e| e.parse::<usize>().ok()));
            if ep.is_some_and(|e| e >= stop_at) || Instant::now() > deadline {
                break;
            }
            assert!(child.try_wait().unwrap().is_none(), "child ended before epoch {stop_at}");
            std::thread::sleep(Duration::from_millis(2));
        }
        child.kill().unwrap();
        child.wait().unwrap();
        Checkpoint::load(&sck).unwrap();
    }
    // What a kill in the middle of a write leaves: a partial temp file beside the whole
    // checkpoint. The checkpoint still loads and the resume ignores the leftover.
    let whole = std::fs::read(&sck).unwrap();
    std::fs::write(staged.join(format!(".{AE_CKPT}.tmp-999999")), &whole[..whole.len() / 3]).unwrap();
    Checkpoint::load(&sck).unwrap();
    // A checkpoint as earlier versions wrote it (the optimiser's step count as `adam_step`,
    // written by the safetensors crate's own writer) still resumes.
    let mut legacy = Checkpoint::load(&sck).unwrap();
    let step = legacy.meta.remove("adam.step").expect("an adam.step entry");
    legacy.meta.insert("adam_step".into(), step);
    let scratch = tmp.join("legacy.safetensors");
    legacy.save(&scratch).unwrap(); // (fills in the checksum)
    let raw: Vec<(&String, &Vec<usize>, Vec<u8>)> = legacy
        .tensors
        .iter()
        .map(|(k, (shape, d))| (k, shape, d.iter().flat_map(|f| f.to_le_bytes()).collect()))
        .collect();
    let views: Vec<_> = raw
        .iter()
        .map(|(k, shape, bytes)| {
            let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.to_vec(), bytes).unwrap();
            (k.to_string(), view)
        })
        .collect();
    let meta: std::collections::HashMap<String, String> = legacy.meta.clone().into_iter().collect();
    std::fs::write(&sck, safetensors::serialize(views, Some(meta)).unwrap()).unwrap();
    assert_eq!(Checkpoint::load(&sck).unwrap().meta.get("adam_step"), legacy.meta.get("adam_step"));
    // Resumed in this process to the end.
    stage_ae::train_ae(&opts(&data, &staged, EPOCHS, true)).unwrap();
    assert_same_tensors(&reference.join(AE_CKPT), &sck);
    assert_same_file(&reference.join(AE_CKPT), &sck);
    assert_eq!(losses(&staged), l1);
    let _ = std::fs::remove_dir_all(&tmp);
}

fn refused(path: &Path) -> String {
    match Checkpoint::load(path) {
        Ok(_) => panic!("{}: a damaged checkpoint was accepted", path.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn damaged_or_foreign_checkpoints_are_refused_and_runs_not_overwritten() {
    let tmp = tmp_dir("ckpt");
    let data = make_ring_bar_pair(&tmp, 8, POINTS);
    let run = tmp.join("run");
    stage_ae::train_ae(&opts(&data, &run, 1, false)).unwrap();
    let good = std::fs::read(run.join(AE_CKPT)).unwrap();

    // Truncated: every length tried is refused as truncated/corrupt.
    let bad = tmp.join("bad").join(AE_CKPT);
    std::fs::create_dir_all(bad.parent().unwrap()).unwrap();
    for len in [0, 4, 8, 100, good.len() / 2, good.len() - 4, good.len() - 1] {
        std::fs::write(&bad, &good[..len]).unwrap();
        let e = refused(&bad);
        assert!(e.contains("corrupt") || e.contains("truncated"), "truncated to {len}: {e}");
    }
    // Bit flips anywhere (size prefix, JSON header, metadata, tensor data).
    let mut rng = rand::rngs::StdRng::seed_from_u64(23);
    let header_len = u64::from_le_bytes(good[..8].try_into().unwrap()) as usize + 8;
    let mut positions: Vec<usize> = vec![0, 3, 8, 9, header_len - 2, header_len, good.len() - 1];
    positions.extend((0..40).map(|_| rng.random_range(0..header_len)));
    positions.extend((0..40).map(|_| rng.random_range(header_len..good.len())));
    for pos in positions {
        let mut b = good.clone();
        b[pos] ^= 1 << rng.random_range(0..8);
        std::fs::write(&bad, &b).unwrap();
        let e = refused(&bad);
        assert!(e.contains("corrupt") || e.contains("checksum"), "bit flip at {pos}: {e}");
    }
    // Through the binary: one line, no panic, naming the file.
    let mut b = good.clone();
    let last = b.len() - 1;
    b[last] ^= 0x10;
    std::fs::write(&bad, &b).unwrap();
    let out = Command::new(BIN)
        .args(["encode", "--run"])
        .arg(bad.parent().unwrap())
        .arg("--data")
        .arg(&data)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(!err.contains("panicked") && err.contains(AE_CKPT) && err.contains("checksum"), "{err}");

    // A checkpoint of another kind, or none: typed errors, one line naming the file.
    use logan_gpu::checkpoint::{Kind, LoadError};
    match Checkpoint::load_kind(&run.join(AE_CKPT), Kind::Translator) {
        Err(e @ LoadError::WrongKind { .. }) => {
            let m = e.to_string();
            assert!(m.contains(AE_CKPT) && m.contains("not a translator checkpoint"), "{m}");
        }
        other => panic!("an autoencoder checkpoint read as a translator's: {:?}", other.err()),
    }
    match Checkpoint::load_kind(&run.join(GAN_CKPT), Kind::Translator) {
        Err(e @ LoadError::Missing { .. }) => assert!(e.to_string().contains("train-translator"), "{e}"),
        other => panic!("a missing checkpoint: {:?}", other.err()),
    }
    assert!(Checkpoint::load_kind(&run.join(AE_CKPT), Kind::Autoencoder).is_ok());

    // Another configuration: refused, naming what differs.
    let mut o = opts(&data, &run, 1, true);
    o.model.decoder = vec![32, 32, 32];
    let e = stage_ae::train_ae(&o).unwrap_err().to_string();
    assert!(e.contains("another model config") && e.contains("decoder"), "{e}");
    let mut o = opts(&data, &run, 1, true);
    o.train.lr = 1e-3;
    let e = stage_ae::train_ae(&o).unwrap_err().to_string();
    assert!(e.contains("other settings") && e.contains("lr"), "{e}");
    let e = stage_ae::load_ae(&run, Some(&AeConfig::small(POINTS, 8))).err().unwrap().to_string();
    assert!(e.contains("another model config") && e.contains("sa"), "{e}");
    let other = make_ring_bar_pair(&tmp.join("other"), 9, POINTS);
    let e = stage_ae::train_ae(&opts(&other, &run, 1, true)).unwrap_err().to_string();
    assert!(e.contains("other data"), "{e}");
    assert_eq!(std::fs::read(run.join(AE_CKPT)).unwrap(), good, "a refused resume changed the checkpoint");

    // An existing run is not overwritten without --force (library and binary).
    let log = std::fs::read(run.join("ae_log.jsonl")).unwrap();
    let e = stage_ae::train_ae(&opts(&data, &run, 1, false)).unwrap_err().to_string();
    assert!(e.contains("--force") && e.contains("already holds a run"), "{e}");
    let out = Command::new(BIN)
        .args(["train-ae", "--data"])
        .arg(&data)
        .arg("--out")
        .arg(&run)
        .args(["--preset", "small", "--points", "64", "--epochs", "1"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(err.contains("--force") && !err.contains("panicked"), "{err}");
    assert_eq!(std::fs::read(run.join(AE_CKPT)).unwrap(), good, "checkpoint overwritten without --force");
    assert_eq!(std::fs::read(run.join("ae_log.jsonl")).unwrap(), log, "log overwritten without --force");
    // With --force it starts over.
    let mut o = opts(&data, &run, 1, false);
    o.force = true;
    o.train.seed = 6;
    stage_ae::train_ae(&o).unwrap();
    assert_ne!(std::fs::read(run.join(AE_CKPT)).unwrap(), good);
    let _ = std::fs::remove_dir_all(&tmp);
}

const GAN_CHILD_ENV: &str = "LOGAN_REL_GAN_CHILD";
const GAN_EPOCHS: usize = 6;

fn gan_opts(epochs: usize, resume: bool) -> stage_gan::GanOptions {
    let cfg = TranslatorConfig {
        translator_hidden: vec![16; 2],
        critic_hidden: vec![16; 2],
        epochs,
        batch: 8,
        seed: 3,
        checkpoint_every: 1,
        iterations_per_epoch: Some(2),
        ..TranslatorConfig::default()
    };
    stage_gan::GanOptions { cfg, resume, force: false }
}

/// The translator's child side (see `child_trains_when_asked`).
#[test]
fn child_trains_translator_when_asked() {
    let Ok(run) = std::env::var(GAN_CHILD_ENV) else { return };
    stage_gan::train_translator(Path::new(&run), &gan_opts(GAN_EPOCHS, true)).unwrap();
}

fn up_opts(epochs: usize, resume: bool) -> stage_upsample::UpsampleOptions {
    let cfg = UpsamplerConfig {
        m: 2,
        epochs,
        batch: 8,
        sample_points: 64,
        seed: 4,
        checkpoint_every: 1,
        ..UpsamplerConfig::default()
    };
    stage_upsample::UpsampleOptions {
        cfg,
        dense_data: None,
        domains: vec![Domain::A, Domain::B],
        limit: None,
        resume,
        force: false,
    }
}

/// One tiny trained and encoded run, copied to each of `names` under `tmp`.
fn encoded_runs(tmp: &Path, data: &Path, names: &[&str]) -> Vec<PathBuf> {
    let base = tmp.join("encoded");
    let o = opts(data, &base, 2, false);
    stage_ae::train_ae(&o).unwrap();
    stage_encode::encode(&base, data, false, &stage_ae::emd_params(&o.train)).unwrap();
    names
        .iter()
        .map(|n| {
            let dir = tmp.join(n);
            std::fs::create_dir_all(&dir).unwrap();
            for f in [AE_CKPT, CODES, "run.json"] {
                std::fs::copy(base.join(f), dir.join(f)).unwrap();
            }
            dir
        })
        .collect()
}

/// The bits of each number of each line of a log (every key but `seconds`).
fn log_bits(path: &Path) -> Vec<Vec<(String, u64)>> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            v.as_object()
                .unwrap()
                .iter()
                .filter(|(k, _)| *k != "seconds")
                .map(|(k, x)| (k.clone(), x.as_f64().unwrap().to_bits()))
                .collect()
        })
        .collect()
}

#[test]
fn translator_and_upsampler_resume_bitwise_identical() {
    let tmp = tmp_dir("resume");
    let data = make_ring_bar_pair(&tmp, 16, POINTS);
    let runs = encoded_runs(&tmp, &data, &["reference", "again", "killed"]);
    let (reference, again, killed) = (&runs[0], &runs[1], &runs[2]);

    // Translators: the same seed gives the same checkpoint file, byte for byte.
    stage_gan::train_translator(reference, &gan_opts(GAN_EPOCHS, false)).unwrap();
    stage_gan::train_translator(again, &gan_opts(GAN_EPOCHS, false)).unwrap();
    let ref_log = log_bits(&reference.join("gan_log.jsonl"));
    assert_eq!(ref_log.len(), GAN_EPOCHS);
    assert_eq!(log_bits(&again.join("gan_log.jsonl")), ref_log);
    assert_same_tensors(&reference.join(GAN_CKPT), &again.join(GAN_CKPT));
    assert_same_file(&reference.join(GAN_CKPT), &again.join(GAN_CKPT));

    // Killed (SIGKILL) in a child once its checkpoint holds epoch 2, resumed here.
    let ck = killed.join(GAN_CKPT);
    let mut child = spawn_test("child_trains_translator_when_asked", GAN_CHILD_ENV, killed);
    let epoch_of = |p: &Path| Checkpoint::load(p).ok().and_then(|c| c.meta.get("epoch")?.parse::<usize>().ok());
    let deadline = Instant::now() + Duration::from_secs(300);
    while epoch_of(&ck).is_none_or(|e| e < 2) && Instant::now() < deadline {
        assert!(child.try_wait().unwrap().is_none(), "the translator child ended before epoch 2");
        std::thread::sleep(Duration::from_millis(2));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let at = epoch_of(&ck).expect("a whole checkpoint after the kill");
    println!("translator child killed with its checkpoint at epoch {at}");
    assert!((2..GAN_EPOCHS).contains(&at), "killed at epoch {at}: not in the middle of the run");
    stage_gan::train_translator(killed, &gan_opts(GAN_EPOCHS, true)).unwrap();
    assert_same_tensors(&reference.join(GAN_CKPT), &ck);
    assert_same_file(&reference.join(GAN_CKPT), &ck);
    assert_eq!(log_bits(&killed.join("gan_log.jsonl")), ref_log, "the resumed translator log differs");

    // Upsampler: four epochs straight, or two and then resumed to four.
    stage_upsample::train_upsampler(reference, &up_opts(4, false)).unwrap();
    assert_eq!(stage_upsample::train_upsampler(killed, &up_opts(2, false)).unwrap().len(), 2);
    let uck = killed.join(UPSAMPLER_CKPT);
    let before = std::fs::read(&uck).unwrap();
    // Other settings or other shapes are refused, and leave the checkpoint as it was.
    let mut o = up_opts(4, true);
    o.cfg.lr = 1e-3;
    let e = stage_upsample::train_upsampler(killed, &o).unwrap_err().to_string();
    assert!(e.contains("other settings") && e.contains("lr"), "{e}");
    let mut o = up_opts(4, true);
    o.limit = Some(4);
    let e = stage_upsample::train_upsampler(killed, &o).unwrap_err().to_string();
    assert!(e.contains("other shapes"), "{e}");
    assert_eq!(std::fs::read(&uck).unwrap(), before, "a refused resume changed the checkpoint");
    assert_eq!(stage_upsample::train_upsampler(killed, &up_opts(4, true)).unwrap().len(), 2);
    assert_same_tensors(&reference.join(UPSAMPLER_CKPT), &uck);
    assert_same_file(&reference.join(UPSAMPLER_CKPT), &uck);
    assert_eq!(log_bits(&killed.join("upsampler_log.jsonl")), log_bits(&reference.join("upsampler_log.jsonl")));
    let _ = std::fs::remove_dir_all(&tmp);
}

const LOCK_CHILD_ENV: &str = "LOGAN_REL_LOCK_CHILD";

/// The lock's child side: holds the run named in the environment until it is killed.
#[test]
fn child_holds_run_when_asked() {
    let Ok(run) = std::env::var(LOCK_CHILD_ENV) else { return };
    let _held = logan_gpu::run::lock(Path::new(&run)).unwrap();
    std::thread::sleep(Duration::from_secs(600));
}

/// Runs the binary; returns its exit code and its stderr lines but `train`'s stage headers.
fn run_bin(args: &[&std::ffi::OsStr]) -> (Option<i32>, Vec<String>) {
    let out = Command::new(BIN).args(args).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    (out.status.code(), err.lines().filter(|l| !l.starts_with("stage ")).map(String::from).collect())
}

/// Every file of a run directory with its bytes.
fn files_of(dir: &Path) -> std::collections::BTreeMap<PathBuf, Vec<u8>> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .map(|p| (p.clone(), std::fs::read(&p).unwrap()))
        .collect()
}

#[test]
fn one_writer_per_run_and_readers_keep_working() {
    let tmp = tmp_dir("lock");
    let data = make_ring_bar_pair(&tmp, 8, POINTS);
    let run = tmp.join("run");
    let o = opts(&data, &run, 1, false);
    stage_ae::train_ae(&o).unwrap();
    stage_encode::encode(&run, &data, false, &stage_ae::emd_params(&o.train)).unwrap();
    stage_gan::train_translator(&run, &gan_opts(1, false)).unwrap();

    // Another process holds the run (a child of this test, until it is killed).
    let mut child = spawn_test("child_holds_run_when_asked", LOCK_CHILD_ENV, &run);
    let pid = child.id().to_string();
    let lock_file = run.join(logan_gpu::run::LOCK);
    let deadline = Instant::now() + Duration::from_secs(120);
    while !std::fs::read_to_string(&lock_file).unwrap_or_default().starts_with(&format!("{pid} ")) {
        assert!(Instant::now() < deadline && child.try_wait().unwrap().is_none(), "the child never held the run");
        std::thread::sleep(Duration::from_millis(5));
    }
    let before = files_of(&run);

    // Every writer is refused in one line naming the holder, and changes nothing.
    let (d, r, sample) = (data.as_os_str(), run.as_os_str(), data.join("ring_test").join("s000.ply"));
    let small: [&std::ffi::OsStr; 6] =
        ["--preset".as_ref(), "small".as_ref(), "--points".as_ref(), "64".as_ref(), "--epochs".as_ref(), "1".as_ref()];
    let writers: Vec<Vec<&std::ffi::OsStr>> = vec![
        [&["train-ae".as_ref(), "--data".as_ref(), d, "--out".as_ref(), r, "--resume".as_ref()][..], &small].concat(),
        [&["train".as_ref(), "--data".as_ref(), d, "--out".as_ref(), r, "--force".as_ref()][..], &small].concat(),
        vec!["encode".as_ref(), "--run".as_ref(), r],
        vec!["train-translator".as_ref(), "--run".as_ref(), r, "--force".as_ref()],
        vec!["train-upsampler".as_ref(), "--run".as_ref(), r, "--m".as_ref(), "1".as_ref()],
    ];
    for args in &writers {
        let (rc, lines) = run_bin(args);
        let what = format!("`{}`: {lines:?}", args[0].to_string_lossy());
        assert_eq!(rc, Some(1), "{what}");
        assert_eq!(lines.len(), 1, "{what}: want one line");
        assert!(lines[0].starts_with("error: ") && !lines[0].contains("panicked"), "{what}");
        assert!(lines[0].contains(&format!("process {pid} ")) && lines[0].contains("writing this run"), "{what}");
    }
    let e = stage_ae::train_ae(&opts(&data, &run, 2, true)).unwrap_err().to_string();
    assert!(e.contains(&format!("process {pid} ")), "{e}");
    assert!(files_of(&run) == before, "a refused writer changed the run directory");

    // Readers keep working meanwhile.
    let translated = tmp.join("translated");
    let (rc, lines) = run_bin(&[
        "translate".as_ref(),
        "--run".as_ref(),
        r,
        "--to".as_ref(),
        "bar".as_ref(),
        sample.as_os_str(),
        "--out".as_ref(),
        translated.as_os_str(),
    ]);
    assert_eq!(rc, Some(0), "translate while the run is held: {lines:?}");
    assert!(translated.join("s000.ply").exists());
    let rec = tmp.join("reconstructed");
    let (rc, lines) =
        run_bin(&["reconstruct".as_ref(), "--run".as_ref(), r, sample.as_os_str(), "--out".as_ref(), rec.as_os_str()]);
    assert_eq!(rc, Some(0), "reconstruct while the run is held: {lines:?}");

    // A killed holder leaves nothing stuck: the run is free again.
    child.kill().unwrap();
    child.wait().unwrap();
    let held = logan_gpu::run::lock(&run).unwrap();
    // Holds within one process nest (`train` holds the run through every stage).
    drop(logan_gpu::run::lock(&run).unwrap());
    assert!(std::fs::read_to_string(&lock_file).unwrap().starts_with(&format!("{} ", std::process::id())));
    let (rc, lines) = run_bin(&["encode".as_ref(), "--run".as_ref(), r]);
    assert_eq!(rc, Some(1));
    assert!(lines[0].contains(&format!("process {} ", std::process::id())), "{lines:?}");
    drop(held);
    let (rc, lines) = run_bin(&["encode".as_ref(), "--run".as_ref(), r]);
    assert_eq!(rc, Some(0), "encode once the run is free: {lines:?}");
    let _ = std::fs::remove_dir_all(&tmp);
}
