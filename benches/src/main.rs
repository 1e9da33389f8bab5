//! `bench`: timings of the engine's kernels on the process's device.
//!
//! cargo run --release -p logan-benches -- [--json] [--quick] [--only dispatch|dense|pointcloud|emd|layer|ae|translator]
//!
//! Each module exposes `pub fn run(quick: bool) -> Vec<Row>` ([`row::Row`]), one of
//! its rows marked as the headline; register it in [`MODULES`]. `--only` takes one name
//! or a comma-separated list. `--list` prints the module names, `--summary DIR` the
//! table of `benches/gpu-check.sh` from what it wrote in DIR ([`summary`]).

mod ae;
mod dense;
mod dispatch;
mod emd;
mod layer;
mod pointcloud;
mod row;
mod summary;
mod translator;

use row::Row;

type RunFn = fn(bool) -> Vec<Row>;

/// Bench modules in the order they run. Add `mod x;` above and `("x", x::run)` here.
const MODULES: &[(&str, RunFn)] = &[
    ("dispatch", dispatch::run),
    ("dense", dense::run),
    ("pointcloud", pointcloud::run),
    ("emd", emd::run),
    ("layer", layer::run),
    ("ae", ae::run),
    ("translator", translator::run),
];

struct Args {
    json: bool,
    quick: bool,
    only: Option<Vec<String>>,
    list: bool,
    summary: Option<std::path::PathBuf>,
}

const USAGE: &str = "usage: bench [--json] [--quick] [--only dispatch|dense|pointcloud|emd|layer|ae|translator] \
                     | bench --list | bench --summary DIR";

fn parse_args() -> Result<Args, String> {
    let mut args = Args { json: false, quick: false, only: None, list: false, summary: None };
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        match a.as_str() {
            "--json" => args.json = true,
            "--quick" => args.quick = true,
            "--list" => args.list = true,
            "--summary" => {
                args.summary = Some(it.next().ok_or_else(|| format!("--summary needs a folder\n{USAGE}"))?.into());
            }
            "--only" => {
                let v = it.next().ok_or_else(|| format!("--only needs a value\n{USAGE}"))?;
                args.only = Some(v.split(',').map(|s| s.trim().to_string()).collect());
            }
            "-h" | "--help" => return Err(USAGE.into()),
            s if s.starts_with("--only=") => {
                args.only = Some(s["--only=".len()..].split(',').map(|s| s.trim().to_string()).collect());
            }
            s => return Err(format!("unknown argument '{s}'\n{USAGE}")),
        }
    }
    if let Some(only) = &args.only {
        for o in only {
            if !MODULES.iter().any(|(n, _)| n == o) {
                let names: Vec<&str> = MODULES.iter().map(|(n, _)| *n).collect();
                return Err(format!("no bench module '{o}' (have: {})", names.join(", ")));
            }
        }
    }
    Ok(args)
}

fn fmt_opt(v: Option<f64>, prec: usize) -> String {
    v.filter(|x| x.is_finite()).map_or("-".into(), |x| format!("{x:.prec$}"))
}

fn main() {
    let args = match parse_args() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("{e}");
            std::process::exit(2);
        }
    };
    let names: Vec<&str> = MODULES.iter().map(|(n, _)| *n).collect();
    if args.list {
        println!("{}", names.join("\n"));
        return;
    }
    if let Some(dir) = &args.summary {
        print!("{}", summary::summary(dir, &names));
        return;
    }
    let g = match logan_engine::gpu() {
        Ok(g) => g,
        Err(e) => {
            eprintln!("bench: {e}");
            std::process::exit(1);
        }
    };
    let adapter = format!("{} ({:?}, {:?})", g.info.name, g.info.backend, g.info.device_type);
    eprintln!("adapter: {adapter}{}", if args.quick { "  [quick]" } else { "" });

    let mut all: Vec<(&str, Row)> = Vec::new();
    for (name, run) in MODULES {
        if args.only.as_ref().is_some_and(|o| !o.iter().any(|x| x == name)) {
            continue;
        }
        eprintln!("running {name} ...");
        for r in run(args.quick) {
            all.push((name, r));
        }
    }

    // The table goes to stdout, or to stderr when stdout carries the JSON.
    let mut table = String::new();
    let w = all.iter().map(|(_, r)| r.name.len()).max().unwrap_or(4).max(4);
    table += &format!("adapter: {adapter}\n");
    table += &format!("{:<10} {:<w$} {:>10} {:>10} {:>9}  note\n", "module", "case", "gpu ms", "cpu ms", "GFLOP/s");
    for (m, r) in &all {
        table += &format!(
            "{:<10} {:<w$} {:>10} {:>10} {:>9}  {}\n",
            m,
            r.name,
            fmt_opt(Some(r.gpu_ms), 3),
            fmt_opt(r.cpu_ms, 3),
            fmt_opt(r.gflops, 2),
            r.note
        );
    }
    if args.json {
        eprint!("{table}");
    } else {
        print!("{table}");
    }
    if args.json {
        let rows: Vec<serde_json::Value> = all.iter().map(|(m, r)| r.to_json(m)).collect();
        let doc = serde_json::json!({
            "adapter": g.info.name,
            "backend": format!("{:?}", g.info.backend),
            "device_type": format!("{:?}", g.info.device_type),
            "quick": args.quick,
            "rows": rows,
        });
        println!("{doc}");
    }
}
