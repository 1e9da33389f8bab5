//! `bench --summary DIR`: the one table of `benches/gpu-check.sh`, from what it left in
//! DIR: `bench-<module>.json` (one `bench --json --only <module>` run each) and
//! `paper/` (a short `logan-gpu train-ae --preset paper` run: `ae_log.jsonl`,
//! `run.json`). Missing or partial files (a step that failed or ran out of time) show
//! as such instead of numbers. Needs no device.

use logan_gpu::config::{AeTrainConfig, TranslatorConfig};
use serde_json::Value;
use std::path::Path;

/// The paper's schedule for the projection: shapes (both domains) and epochs per stage.
const SHAPES: usize = 10_000;

fn read_json(path: &Path) -> Option<Value> {
    serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
}

fn hours(secs: f64) -> String {
    if secs >= 2.0 * 86_400.0 {
        format!("{:.1} days", secs / 86_400.0)
    } else {
        format!("{:.2} h", secs / 3600.0)
    }
}

/// A module's headline: "name: value" (GFLOP/s where known, else ms), with the row's ms.
fn headline(module: &str, bench: Option<&Value>) -> (String, Option<f64>) {
    let Some(rows) = bench.and_then(|b| b["rows"].as_array()) else {
        return ("no result (failed or out of time; see the log above)".into(), None);
    };
    let Some(row) = rows.iter().find(|r| r["headline"].as_bool() == Some(true)) else {
        return (format!("no headline row among {} rows", rows.len()), None);
    };
    let name = row["name"].as_str().unwrap_or("?");
    let ms = row["gpu_ms"].as_f64();
    let text = match (ms, row["gflops"].as_f64()) {
        (None, _) => format!("{name}: failed ({})", row["note"].as_str().unwrap_or("")),
        (Some(ms), Some(gf)) => format!("{name}: {gf:.1} GFLOP/s ({ms:.3} ms)"),
        (Some(ms), None) if module == "ae" => {
            let b = name.rsplit("B=").next().and_then(|v| v.parse::<f64>().ok());
            match b {
                Some(b) => format!("{name}: {ms:.1} ms ({:.1} shapes/s)", b / (ms / 1e3)),
                None => format!("{name}: {ms:.1} ms"),
            }
        }
        (Some(ms), None) => format!("{name}: {ms:.3} ms"),
    };
    (text, ms)
}

/// The summary table for the check's output folder `dir`.
pub fn summary(dir: &Path, modules: &[&str]) -> String {
    let benches: Vec<(&str, Option<Value>)> =
        modules.iter().map(|m| (*m, read_json(&dir.join(format!("bench-{m}.json"))))).collect();
    let adapter = benches.iter().find_map(|(_, b)| {
        let b = b.as_ref()?;
        Some(format!(
            "{} ({}, {}){}",
            b["adapter"].as_str()?,
            b["backend"].as_str().unwrap_or("?"),
            b["device_type"].as_str().unwrap_or("?"),
            if b["quick"].as_bool() == Some(true) { ", reduced sizes (--quick)" } else { "" }
        ))
    });
    let mut lines: Vec<(String, String)> = Vec::new();
    lines.push(("adapter".into(), adapter.unwrap_or_else(|| "unknown (no bench result)".into())));
    let mut translator_ms = None;
    let mut quick = false;
    for (m, b) in &benches {
        let (text, ms) = headline(m, b.as_ref());
        if *m == "translator" {
            translator_ms = ms;
        }
        quick |= b.as_ref().is_some_and(|b| b["quick"].as_bool() == Some(true));
        lines.push((format!("bench {m}"), text));
    }

    // The paper preset's training run: the last epoch logged (the first also compiles
    // the pipelines).
    let run = dir.join("paper");
    let log: Vec<Value> = std::fs::read_to_string(run.join("ae_log.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    let batch = read_json(&run.join("run.json"))
        .and_then(|r| r["ae_train"]["batch"].as_u64())
        .unwrap_or(AeTrainConfig::default().batch as u64);
    let mut shapes_s = None;
    match log.last() {
        None => {
            lines.push(("paper step (train-ae)".into(), "no epoch finished (failed or out of time)".into()));
        }
        Some(last) => {
            let secs = last["seconds"].as_f64().unwrap_or(f64::NAN);
            let shapes = last["shapes"].as_f64().unwrap_or(f64::NAN);
            let s = shapes / secs;
            shapes_s = s.is_finite().then_some(s);
            let epoch = log.len();
            lines.push((
                "paper step (train-ae)".into(),
                format!(
                    "{s:.2} shapes/s at batch {batch} ({:.2} s a step; epoch {epoch} of the run, {shapes} shapes{})",
                    secs * batch as f64 / shapes,
                    if epoch == 1 { ", including pipeline creation" } else { "" }
                ),
            ));
            lines.push((
                "device memory (train-ae)".into(),
                format!(
                    "peak {} MiB of live tensors, {} MiB held by the buffer pool",
                    last["peak_mib"].as_f64().map_or("?".into(), |v| format!("{v:.1}")),
                    last["held_mib"].as_f64().map_or("?".into(), |v| format!("{v:.1}")),
                ),
            ));
        }
    }

    // Projection of the paper's schedule: 400 autoencoder epochs and 600 translator
    // epochs on 10,000 shapes (5,000 a domain).
    let ae_epochs = AeTrainConfig::default().epochs;
    let tc = TranslatorConfig::default();
    let iters = tc.iterations_per_epoch(SHAPES / 2, SHAPES / 2);
    let ae_s = shapes_s.map(|s| (ae_epochs * SHAPES) as f64 / s);
    // The translator bench measures the paper's size unless --quick.
    let gan_s = translator_ms.filter(|_| !quick).map(|ms| ms / 1e3 * (iters * tc.epochs) as f64);
    let text = match (ae_s, gan_s) {
        (Some(a), Some(t)) => format!(
            "{} ({ae_epochs} autoencoder epochs at batch {batch}: {}; {} translator epochs of {iters} iterations: {})",
            hours(a + t),
            hours(a),
            tc.epochs,
            hours(t)
        ),
        (Some(a), None) => format!(
            "{ae_epochs} autoencoder epochs at batch {batch}: {}; translators: {}",
            hours(a),
            if quick { "not projected (--quick sizes)" } else { "no translator result" }
        ),
        _ => "no training result to project".into(),
    };
    lines.push((format!("projected paper schedule ({SHAPES} shapes)"), text));

    let w = lines.iter().map(|(k, _)| k.len()).max().unwrap_or(0);
    let mut out = String::from("GPU check summary\n");
    for (k, v) in lines {
        out += &format!("  {k:<w$}  {v}\n");
    }
    out
}
