//! A run directory: what each stage writes and reads, progress bars and logs.
//!
//! ```text
//! <run>/run.json            data path and configurations
//! <run>/ae.safetensors      autoencoder checkpoint        ae_log.jsonl, ae_loss.png
//! <run>/codes.safetensors   latent codes of every shape   recon_metrics.json
//! <run>/gan.safetensors     translator checkpoint         gan_log.jsonl, gan_loss.png
//! <run>/upsampler.safetensors  upsampling layer           upsampler_log.jsonl, upsampler_loss.png
//! <run>/eval.json, eval.md  metrics against ground truth  translations/ (translate --test-set)
//! ```

use crate::error::{Context, Error, Result};
use std::io::Write;
use std::path::{Path, PathBuf};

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

/// Makes a run directory. An existing one holding `marker` is refused unless `resume`
/// (keep it) or `force` (start over).
pub fn prepare_dir(dir: &Path, marker: &str, resume: bool, force: bool) -> Result<()> {
    if dir.is_file() {
        return Err(Error::new(format!("{}: is a file, not a run directory", dir.display())));
    }
    if dir.join(marker).exists() && !resume && !force {
        return Err(Error::new(format!(
            "{}: already holds a run ({marker}); use --resume to continue it or --force to overwrite",
            dir.display()
        )));
    }
    std::fs::create_dir_all(dir).ctx(dir.display())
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
