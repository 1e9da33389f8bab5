//! The `emd` and `chamfer` commands: the distance between two PLY clouds.

use crate::error::{Error, Result};
use crate::io::ply::read_ply;
use logan_engine::ops::emd::{self, AuctionParams};
use logan_engine::Tensor;
use std::path::Path;

type Cloud = Vec<[f32; 3]>;

fn pair(a: &Path, b: &Path) -> Result<(Cloud, Cloud)> {
    let (pa, pb) = (read_ply(a)?, read_ply(b)?);
    Ok((pa, pb))
}

fn tensor(p: &[[f32; 3]]) -> Result<Tensor> {
    let flat: Vec<f32> = p.iter().flatten().copied().collect();
    Ok(Tensor::from_f32(&flat, &[1, p.len(), 3])?)
}

pub fn emd_command(a: &Path, b: &Path, exact: bool, eps: Option<f32>, max_rounds: Option<u32>) -> Result<()> {
    let (pa, pb) = pair(a, b)?;
    if pa.len() != pb.len() {
        return Err(Error::new(format!(
            "{} has {} points but {} has {}: EMD needs clouds of the same size",
            a.display(),
            pa.len(),
            b.display(),
            pb.len()
        )));
    }
    let mut params = AuctionParams::default();
    if let Some(e) = eps {
        params.eps_final = e;
    }
    if let Some(r) = max_rounds {
        params.max_rounds = r;
    }
    let t0 = std::time::Instant::now();
    let (ta, tb) = (tensor(&pa)?, tensor(&pb)?);
    let (out, stats) = logan_engine::no_grad(|| emd::emd_with_stats(&ta, &tb, &params))?;
    let cost = out.cost.item()? as f64;
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    let n = pa.len();
    // The final eps in cloud units (relative mode: times the pair's mean nearest distance).
    let eps_abs = stats.phase_eps.first().and_then(|e| e.last()).copied().unwrap_or(0.0);
    println!("EMD {cost:.6} (per point {:.6}) for {n} points in {ms:.1} ms", cost / n.max(1) as f64);
    println!(
        "settings: eps_final {}{} eps_start {} eps_factor {} max_rounds {}; bound: within n*eps = {:.6} of the optimum when converged{}",
        params.eps_final,
        if params.relative { format!(" x mean nearest distance = {eps_abs:.3e}") } else { String::new() },
        params.eps_start,
        params.eps_factor,
        params.max_rounds,
        n as f64 * eps_abs as f64,
        match stats.repaired.iter().sum::<u32>() {
            0 => String::new(),
            k => format!(
                " (not converged: the last phase's {k} leftovers completed on the host by shortest augmenting paths; the bound is then not guaranteed)"
            ),
        }
    );
    if exact {
        let t1 = std::time::Instant::now();
        let (_, opt) = emd::exact::exact_assignment(&pa, &pb);
        println!(
            "exact optimum {opt:.6} (per point {:.6}) in {:.1} ms on the CPU; gap {:.4}%",
            opt / n.max(1) as f64,
            t1.elapsed().as_secs_f64() * 1e3,
            if opt > 0.0 { (cost - opt) / opt * 100.0 } else { 0.0 }
        );
    }
    Ok(())
}

pub fn chamfer_command(a: &Path, b: &Path) -> Result<()> {
    let (pa, pb) = pair(a, b)?;
    if pa.is_empty() || pb.is_empty() {
        return Err(Error::new("chamfer: empty cloud"));
    }
    let (ta, tb) = (tensor(&pa)?, tensor(&pb)?);
    let c = logan_engine::no_grad(|| logan_engine::ops::chamfer::chamfer(&ta, &tb))?.item()?;
    println!(
        "Chamfer {c:.6} (mean squared nearest-neighbour distance, both directions summed) for {} vs {} points",
        pa.len(),
        pb.len()
    );
    Ok(())
}
