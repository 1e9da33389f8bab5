//! One result line of the bench table, shared by every bench module.

/// A measured case. `gpu_ms` is wall time per call on the engine's device (synced);
/// `cpu_ms` a CPU reference where one is timed; `gflops` where the flop count is known.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub name: String,
    pub gpu_ms: f64,
    pub cpu_ms: Option<f64>,
    pub gflops: Option<f64>,
    pub note: String,
    /// The module's headline number (one row a module), for `gpu-check.sh`'s summary.
    pub headline: bool,
}

impl Row {
    /// A row with just a name and times; add the rest with [`Row::gflops`] and [`Row::note`].
    pub fn new(name: impl Into<String>, gpu_ms: f64, cpu_ms: Option<f64>) -> Row {
        Row { name: name.into(), gpu_ms, cpu_ms, gflops: None, note: String::new(), headline: false }
    }

    pub fn headline(mut self) -> Row {
        self.headline = true;
        self
    }

    pub fn gflops(mut self, gflops: f64) -> Row {
        self.gflops = Some(gflops);
        self
    }

    pub fn note(mut self, note: impl Into<String>) -> Row {
        self.note = note.into();
        self
    }

    pub fn note_suffix(mut self, suffix: &str) -> Row {
        if !self.note.is_empty() {
            self.note.push_str("; ");
        }
        self.note.push_str(suffix);
        self
    }

    pub fn note_prefix(mut self, prefix: &str) -> Row {
        self.note.insert_str(0, prefix);
        self
    }

    /// The row as a JSON object under `module` (non-finite times become null).
    pub fn to_json(&self, module: &str) -> serde_json::Value {
        serde_json::json!({
            "module": module,
            "name": self.name,
            "gpu_ms": self.gpu_ms,
            "cpu_ms": self.cpu_ms,
            "gflops": self.gflops,
            "note": self.note,
            "headline": self.headline,
        })
    }
}

/// With `LOGAN_PROFILE=1`: `step` run once more with every dispatch waited for alone, and
/// a row per kernel (the 16 costliest; with `LOGAN_PROFILE=shapes` per kernel and shape,
/// the 48 costliest) of its device time, names prefixed by `prefix`. Empty without
/// profiling.
pub fn kernel_rows(prefix: &str, step: impl FnOnce() -> logan_engine::Result<()>) -> logan_engine::Result<Vec<Row>> {
    if !logan_engine::device::profiling() {
        return Ok(Vec::new());
    }
    let g = logan_engine::gpu()?;
    g.sync()?;
    g.reset_kernel_times();
    step()?;
    g.sync()?;
    let kernels = g.kernel_times();
    let total: f64 = kernels.iter().map(|k| k.1).sum();
    Ok(kernels
        .iter()
        .take(if logan_engine::device::profiling_shapes() { 48 } else { 16 })
        .map(|(name, secs, count)| {
            Row::new(format!("{prefix} kernel {name}"), secs * 1e3, None).note(format!(
                "{count} dispatches, {:.1}% of the profiled run's {:.1} ms (LOGAN_PROFILE: each dispatch waited for alone)",
                100.0 * secs / total,
                total * 1e3
            ))
        })
        .collect())
}
