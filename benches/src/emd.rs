//! EMD (`ops::emd::emd`, the GPU auction): wall time per call and gap to the exact
//! optimum, at n = 1024, 2048, 4096 (B = 1) and B = 32 at n = 2048, for the default and
//! the fast auction settings; peak device memory at B = 32, n = 2048.
//!
//! `gpu ms`: one `emd` call including the status reads and any host completion of
//! leftovers, synced (median of the timed calls; the kernel is compiled by a warm-up call
//! first). `cpu ms`: the exact solver (`exact::exact_assignment`, Jonker-Volgenant, one
//! thread) on the same clouds. Notes: gap = (auction cost - optimum) / optimum, rounds,
//! points completed on the host, dispatches, and the CPU auction reference's time on the
//! same cloud (`cpu::auction_cpu`, one thread). Clouds: uniform in [-0.5, 0.5]^3, seeded.

use crate::row::Row;
use logan_engine::ops::emd::cpu::{auction_cost, auction_cpu};
use logan_engine::ops::emd::exact::exact_assignment;
use logan_engine::ops::emd::{emd_with_stats, AuctionParams, EmdStats};
use logan_engine::{gpu, no_grad, Tensor};
use rand::{Rng, SeedableRng};
use std::time::Instant;

type Cloud = Vec<[f32; 3]>;

fn uniform(n: usize, r: &mut rand::rngs::StdRng) -> Cloud {
    (0..n).map(|_| [r.random::<f32>() - 0.5, r.random::<f32>() - 0.5, r.random::<f32>() - 0.5]).collect()
}

fn tensor(clouds: &[Cloud]) -> Tensor {
    let n = clouds[0].len();
    let flat: Vec<f32> = clouds.iter().flatten().flatten().copied().collect();
    Tensor::from_f32(&flat, &[clouds.len(), n, 3]).expect("upload")
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// One synced EMD call: (ms, assignment, stats).
fn run_once(ta: &Tensor, tb: &Tensor, params: &AuctionParams) -> (f64, Vec<u32>, EmdStats) {
    let g = gpu().expect("device");
    g.sync().expect("sync");
    let t = Instant::now();
    let (out, stats) = no_grad(|| emd_with_stats(ta, tb, params)).expect("emd");
    let assign = out.assign.to_vec_u32().expect("read");
    let _ = out.cost.to_vec_f32().expect("read");
    (ms_since(t), assign, stats)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn settings() -> [(&'static str, AuctionParams); 2] {
    [("default", AuctionParams::default()), ("fast", AuctionParams::fast())]
}

fn sum_u32(v: &[u32]) -> u64 {
    v.iter().map(|&x| x as u64).sum()
}

pub fn run(quick: bool) -> Vec<Row> {
    let mut rows = Vec::new();
    let mut rng = rand::rngs::StdRng::seed_from_u64(2024);
    let reps = if quick { 1 } else { 3 };

    // Warm-up: compiles the kernels (on lavapipe the auction shader takes ~1 s).
    {
        let a = vec![uniform(64, &mut rng)];
        let b = vec![uniform(64, &mut rng)];
        run_once(&tensor(&a), &tensor(&b), &AuctionParams::default());
    }

    let sizes: &[usize] = if quick { &[1024, 2048] } else { &[1024, 2048, 4096] };
    for &n in sizes {
        let a = uniform(n, &mut rng);
        let b = uniform(n, &mut rng);
        let (ta, tb) = (tensor(std::slice::from_ref(&a)), tensor(std::slice::from_ref(&b)));
        let t = Instant::now();
        let (_, opt) = exact_assignment(&a, &b);
        let exact_ms = ms_since(t);
        for (name, params) in settings() {
            let mut times = Vec::new();
            let mut last = None;
            for _ in 0..reps {
                let (ms, assign, stats) = run_once(&ta, &tb, &params);
                times.push(ms);
                last = Some((assign, stats));
            }
            let (assign, stats) = last.expect("one run");
            let gap = (auction_cost(&a, &b, &assign) - opt) / opt;
            let t = Instant::now();
            let cpu_auction = auction_cpu(&a, &b, params);
            let cpu_auction_ms = ms_since(t);
            rows.push(
                Row::new(format!("emd {name} B=1 n={n}"), median(times), Some(exact_ms)).note(format!(
                    "gap {:.2e} (n*eps_final bound {:.1e}); {} rounds, {} completed on host, {} dispatches; cpu auction ref {:.0} ms (gap {:.2e})",
                    gap,
                    n as f64 * params.eps_final as f64 / opt,
                    stats.rounds[0],
                    stats.repaired[0],
                    stats.dispatches,
                    cpu_auction_ms,
                    (cpu_auction.cost - opt) / opt
                )),
            );
        }
    }

    // B = 32, n = 2048: time, gap on the first clouds, peak device memory.
    let (batch, n) = (32usize, 2048usize);
    let checked = if quick { 2 } else { 8 };
    let a: Vec<Cloud> = (0..batch).map(|_| uniform(n, &mut rng)).collect();
    let b: Vec<Cloud> = (0..batch).map(|_| uniform(n, &mut rng)).collect();
    let (ta, tb) = (tensor(&a), tensor(&b));
    let t = Instant::now();
    let opts: Vec<f64> = (0..checked).map(|c| exact_assignment(&a[c], &b[c]).1).collect();
    let exact_ms_per_cloud = ms_since(t) / checked as f64;
    for (name, params) in settings() {
        let g = gpu().expect("device");
        g.sync().expect("sync");
        let live_before = g.stats().bytes_live;
        g.reset_peak();
        let (ms, assign, stats) = run_once(&ta, &tb, &params);
        let peak = g.stats().bytes_peak;
        let gaps: Vec<f64> = (0..checked)
            .map(|c| (auction_cost(&a[c], &b[c], &assign[c * n..(c + 1) * n]) - opts[c]) / opts[c])
            .collect();
        let worst = gaps.iter().cloned().fold(0.0, f64::max);
        let mean = gaps.iter().sum::<f64>() / gaps.len() as f64;
        rows.push(Row::new(format!("emd {name} B=32 n=2048"), ms, None).note(format!(
            "gap on {checked} clouds: mean {:.2e}, worst {:.2e}; rounds {}..{}, {} completed on host in all, {} dispatches; peak device memory {:.2} MiB ({:.2} MiB above the {:.2} MiB live before); exact {:.0} ms per cloud (x32 = {:.0} ms)",
            mean,
            worst,
            stats.rounds.iter().min().unwrap(),
            stats.rounds.iter().max().unwrap(),
            sum_u32(&stats.repaired),
            stats.dispatches,
            peak as f64 / (1 << 20) as f64,
            (peak - live_before.min(peak)) as f64 / (1 << 20) as f64,
            live_before as f64 / (1 << 20) as f64,
            exact_ms_per_cloud,
            exact_ms_per_cloud * batch as f64
        )));
    }
    // The autoencoder's batch at the paper's size, default settings: the headline.
    if let Some(r) = rows.iter_mut().find(|r| r.name == "emd default B=32 n=2048") {
        r.headline = true;
    }
    rows
}
