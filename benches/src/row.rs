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

    /// The row as one JSON object (no serde in this crate).
    pub fn to_json(&self) -> String {
        format!(
            "{{\"name\":{},\"gpu_ms\":{},\"cpu_ms\":{},\"gflops\":{},\"note\":{},\"headline\":{}}}",
            json_str(&self.name),
            json_num(Some(self.gpu_ms)),
            json_num(self.cpu_ms),
            json_num(self.gflops),
            json_str(&self.note),
            self.headline
        )
    }
}

pub fn json_num(v: Option<f64>) -> String {
    match v {
        Some(x) if x.is_finite() => format!("{x}"),
        _ => "null".into(),
    }
}

pub fn json_str(s: &str) -> String {
    let mut o = String::with_capacity(s.len() + 2);
    o.push('"');
    for c in s.chars() {
        match c {
            '"' => o.push_str("\\\""),
            '\\' => o.push_str("\\\\"),
            '\n' => o.push_str("\\n"),
            '\r' => o.push_str("\\r"),
            '\t' => o.push_str("\\t"),
            c if (c as u32) < 0x20 => o.push_str(&format!("\\u{:04x}", c as u32)),
            c => o.push(c),
        }
    }
    o.push('"');
    o
}
