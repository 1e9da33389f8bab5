//! A run directory: what each stage writes and reads, progress bars and logs.
//!
//! ```text
//! <run>/run.json            data path and configurations
//! <run>/ae.safetensors      autoencoder checkpoint        ae_log.jsonl, ae_loss.png
//! <run>/codes.safetensors   latent codes of every shape   recon_metrics.json
//! <run>/gan.safetensors     translator checkpoint         gan_log.jsonl, gan_loss.png
//! <run>/upsampler.safetensors  upsampling layer           upsampler_log.jsonl, upsampler_loss.png
//! <run>/eval.json, eval.md  metrics against ground truth  translations/ (translate --test-set)
//! <run>/.lock               held by the one process writing the run (pid, command line)
//! ```

use crate::error::{Context, Error, Result};
use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, Weak};

pub const AE_CKPT: &str = "ae.safetensors";
pub const CODES: &str = "codes.safetensors";
pub const GAN_CKPT: &str = "gan.safetensors";
pub const UPSAMPLER_CKPT: &str = "upsampler.safetensors";

/// A progress bar on stderr (hidden when stderr is not a terminal, then one line per epoch).
pub fn progress(len: u64, prefix: String) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {msg} ({per_sec}, eta {eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_prefix(prefix);
    bar
}

/// Makes a run directory and holds it ([`lock`]). An existing one holding `marker` is
/// refused unless `resume` (keep it) or `force` (start over).
pub fn prepare_dir(dir: &Path, marker: &str, resume: bool, force: bool) -> Result<RunLock> {
    if dir.is_file() {
        return Err(Error::new(format!("{}: is a file, not a run directory", dir.display())));
    }
    std::fs::create_dir_all(dir).ctx(dir.display())?;
    let held = lock(dir)?;
    if dir.join(marker).exists() && !resume && !force {
        return Err(Error::new(format!(
            "{}: already holds a run ({marker}); use --resume to continue it or --force to overwrite",
            dir.display()
        )));
    }
    Ok(held)
}

/// The lock file of a run directory ([`lock`]).
pub const LOCK: &str = ".lock";

/// A run directory held for writing by this process; dropping the last hold releases it.
#[must_use = "the run is held only while the lock lives"]
pub struct RunLock {
    _file: Arc<File>,
}

/// The run directories this process holds, so that nested holds (`train` runs every
/// stage while it holds the run) share one lock.
static HELD: Mutex<Vec<(PathBuf, Weak<File>)>> = Mutex::new(Vec::new());

/// Holds the run directory `dir` (which must exist) for writing: an advisory lock
/// (`flock`) on `<dir>/.lock`, into which the holder writes its process id and command
/// line. Another process asking for it gets an error naming the holder; the system drops
/// the lock when the holder ends, however it ends, so a killed run never leaves it stuck.
/// Readers (`translate`, `eval`, `reconstruct`) do not ask for it.
pub fn lock(dir: &Path) -> Result<RunLock> {
    let key = dir.canonicalize().ctx(dir.display())?;
    let mut held = HELD.lock().unwrap_or_else(|e| e.into_inner());
    held.retain(|(_, f)| f.strong_count() > 0);
    if let Some(file) = held.iter().find(|(p, _)| *p == key).and_then(|(_, f)| f.upgrade()) {
        return Ok(RunLock { _file: file });
    }
    let path = key.join(LOCK);
    let err = |e: std::io::Error| Error::new(format!("{}: cannot lock the run: {e}", path.display()));
    // Opened without truncating: the holder's id stays readable until a new holder has the lock.
    let mut file = OpenOptions::new().read(true).write(true).create(true).truncate(false).open(&path).map_err(err)?;
    match file.try_lock() {
        Ok(()) => {
            let args: Vec<String> = std::env::args_os().map(|a| a.to_string_lossy().into_owned()).collect();
            file.set_len(0).map_err(err)?;
            writeln!(file, "{} {}", std::process::id(), args.join(" ").replace(['\n', '\r'], " ")).map_err(err)?;
        }
        Err(TryLockError::WouldBlock) => {
            let mut holder = String::new();
            let _ = file.read_to_string(&mut holder);
            let holder = holder.trim();
            let holder: String = if holder.is_empty() {
                "another process".into()
            } else {
                let (pid, cmd) = holder.split_once(' ').unwrap_or((holder, ""));
                let cmd: String = cmd.chars().take(160).collect();
                format!("process {pid} ({cmd})")
            };
            return Err(Error::new(format!(
                "{}: {holder} is writing this run; wait for it to end or use another run directory",
                dir.display()
            )));
        }
        Err(TryLockError::Error(e)) if e.kind() == std::io::ErrorKind::Unsupported => {
            eprintln!("warning: {}: this file system cannot lock files; nothing stops a second writer", path.display());
        }
        Err(TryLockError::Error(e)) => return Err(err(e)),
    }
    let file = Arc::new(file);
    held.push((key, Arc::downgrade(&file)));
    Ok(RunLock { _file: file })
}

/// A JSON-lines log that can be cut back to the epochs a resumed run keeps.
pub struct JsonLog {
    path: PathBuf,
}

impl JsonLog {
    /// Opens the log; with `keep_below = Some(e)` lines of epochs >= e are dropped
    /// (they are recomputed after a resume), with `None` the log starts empty.
    pub fn open(path: PathBuf, keep_below: Option<usize>) -> Result<JsonLog> {
        let kept: Vec<String> = match keep_below {
            Some(e) if path.exists() => std::fs::read_to_string(&path)
                .ctx(path.display())?
                .lines()
                .filter(|l| {
                    serde_json::from_str::<serde_json::Value>(l)
                        .ok()
                        .and_then(|v| v.get("epoch").and_then(|x| x.as_u64()))
                        .is_some_and(|ep| (ep as usize) < e)
                })
                .map(|l| format!("{l}\n"))
                .collect(),
            _ => Vec::new(),
        };
        crate::io::write_atomic(&path, kept.concat().as_bytes())?;
        Ok(JsonLog { path })
    }

    pub fn append(&self, value: &serde_json::Value) -> Result<()> {
        let mut f = std::fs::OpenOptions::new().append(true).create(true).open(&self.path).ctx(self.path.display())?;
        writeln!(f, "{value}").ctx(self.path.display())
    }

    /// One numeric field of every line, in order.
    pub fn column(&self, key: &str) -> Vec<f32> {
        std::fs::read_to_string(&self.path)
            .unwrap_or_default()
            .lines()
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .filter_map(|v| v.get(key).and_then(|x| x.as_f64()).map(|x| x as f32))
            .collect()
    }
}

/// Writes a JSON value atomically.
pub fn write_json(path: &Path, value: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| Error::new(e.to_string()))?;
    crate::io::write_atomic(path, text.as_bytes())
}

pub fn read_json(path: &Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).ctx(path.display())?;
    serde_json::from_str(&text).map_err(|e| Error::new(format!("{}: {e}", path.display())))
}
