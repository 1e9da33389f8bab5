//! The `emd` command: what it says about the bound. A run whose last phase hit the round
//! cap names the leftovers the host completed and says the bound is then not guaranteed;
//! a run that converged says neither. Both stay within 1% of the exact optimum here
//! (and above -0.01%: the command sums its cost in f32, the exact solver in f64).

use rand::{Rng, SeedableRng};
use std::path::Path;
use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_logan-gpu");

fn cloud(path: &Path, n: usize, seed: u64) {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let pts: Vec<[f32; 3]> = (0..n).map(|_| [rng.random(), rng.random(), rng.random()]).collect();
    logan_gpu::io::ply::write_ply(path, &pts).unwrap();
}

/// (stdout of `emd a b --exact` plus `extra`, its gap in percent).
fn emd(a: &Path, b: &Path, extra: &[&str]) -> (String, f64) {
    let out = Command::new(BIN).arg("emd").arg(a).arg(b).arg("--exact").args(extra).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    let gap = text
        .split("gap ")
        .nth(1)
        .and_then(|s| s.trim().trim_end_matches('%').parse::<f64>().ok())
        .unwrap_or_else(|| panic!("no gap in {text}"));
    (text, gap)
}

#[test]
fn emd_command_says_when_the_bound_holds() {
    let dir = std::env::temp_dir().join(format!("logan-distances-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (a, b) = (dir.join("a.ply"), dir.join("b.ply"));
    cloud(&a, 128, 1);
    cloud(&b, 128, 2);

    let (capped, gap) = emd(&a, &b, &["--max-rounds", "2"]);
    assert!(capped.contains("not converged") && capped.contains("leftovers completed on the host"), "{capped}");
    assert!(capped.contains("not guaranteed"), "{capped}");
    assert!((-0.01..1.0).contains(&gap), "capped run: gap {gap}% in {capped}");

    let (full, gap) = emd(&a, &b, &["--max-rounds", "100000"]);
    assert!(!full.contains("not converged") && full.contains("when converged"), "{full}");
    assert!((-0.01..1.0).contains(&gap), "converged run: gap {gap}% in {full}");
    let _ = std::fs::remove_dir_all(&dir);
}
