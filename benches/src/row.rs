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
