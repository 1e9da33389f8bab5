//! EMD (`ops::emd`, the GPU auction): wall time per call and gap to the exact optimum,
//! at n = 1024, 2048, 4096 (B = 1) and B = 32 at n = 2048, for the default (relative
//! eps), the fast and the former absolute settings; the split layout; a warm start;
//! peak device memory at B = 32, n = 2048.
//!
//! `gpu ms`: one `emd` call including the status reads and any host completion of
//! leftovers, synced (median of the timed calls; the kernel is compiled by a warm-up call
//! first). `cpu ms`: the exact solver (`exact::exact_assignment`, Jonker-Volgenant, one
//! thread) on the same clouds, timed in the same run. Notes: gap = (auction cost -
//! optimum) / optimum, the bound `n * eps_final` relative to the optimum, rounds, points
//! completed on the host, dispatches, per phase `eps: rounds/bids` (bids in units of n,
//! each bid one scan of all n targets), and the CPU auction reference's time on the same
//! cloud (`cpu::auction_cpu`, one thread). Clouds: uniform in [-0.5, 0.5]^3, seeded.

use crate::row::Row;
use logan_engine::ops::emd::cpu::{auction_cost, auction_cpu};
use logan_engine::ops::emd::exact::exact_assignment;
use logan_engine::ops::emd::gpu::{auction_gpu_from, GpuAuction, Launch};
use logan_engine::ops::emd::{matching_cost, AuctionParams};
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

/// One synced EMD call as `ops::emd::emd_warm` makes it (auction, then the cost), with an
/// explicit launch: (ms, assignment, the auction's record).
fn run_once(
    ta: &Tensor,
    tb: &Tensor,
    params: &AuctionParams,
    warm: Option<&Tensor>,
    launch: &Launch,
) -> (f64, Vec<u32>, GpuAuction) {
    let g = gpu().expect("device");
    g.sync().expect("sync");
    let t = Instant::now();
    let (batch, n) = (ta.dim(0), ta.dim(1));
    let run = no_grad(|| auction_gpu_from(ta, tb, params, warm, launch)).expect("emd");
    let cost = no_grad(|| matching_cost(ta, tb, &run.assign, batch, n)).expect("cost");
    let assign = run.assign.to_vec_u32().expect("read");
    let _ = cost.to_vec_f32().expect("read");
    (ms_since(t), assign, run)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn settings() -> [(&'static str, AuctionParams); 6] {
    [
        ("default", AuctionParams::default()),
        // The round cap per phase either side of the default's 100: the former default's
        // 1000 runs more of each phase's tail on the device, 30 leaves more of it to the
        // host completion.
        ("1000 rounds/phase", AuctionParams { max_rounds: 1000, ..AuctionParams::default() }),
        ("30 rounds/phase", AuctionParams { max_rounds: 30, ..AuctionParams::default() }),
        ("fast", AuctionParams::fast()),
        // Two phases (0.3 and 0.01 of the mean nearest distance) instead of five: fewer
        // rounds and bids, the same bound; more leftovers for the host.
        ("2 phases", AuctionParams { eps_start: 0.3, eps_factor: 0.03, ..AuctionParams::default() }),
        // The defaults before eps became relative: 6 absolute phases 0.1 .. 1e-4.
        ("absolute", AuctionParams::absolute(0.1, 1e-4, 0.25, 1000)),
    ]
}

fn sum_u32(v: &[u32]) -> u64 {
    v.iter().map(|&x| x as u64).sum()
}

/// `eps: rounds r / bids n` per phase of cloud `c`.
fn phases(run: &GpuAuction, c: usize, n: usize) -> String {
    let parts: Vec<String> = (0..run.stats.phase_eps[c].len())
        .map(|k| {
            format!(
                "{:.2e}: {}r/{:.1}n",
                run.stats.phase_eps[c][k],
                run.stats.phase_rounds[c][k],
                run.stats.phase_bids[c][k] as f64 / n as f64
            )
        })
        .collect();
    parts.join(", ")
}

pub fn run(quick: bool) -> Vec<Row> {
    let mut rows = Vec::new();
    let mut rng = rand::rngs::StdRng::seed_from_u64(2024);
    let reps = if quick { 1 } else { 3 };
    let cold = Launch::default();

    // Warm-up: compiles the kernels (on lavapipe the auction shader takes ~1 s), with and
    // without their private copy of the targets (up to 2,048 points, PRIV) on llvmpipe.
    // The first size draws from the bench's generator, as it always did, so the timed
    // clouds stay the same.
    for n in [64, 2100] {
        let mut other = rand::rngs::StdRng::seed_from_u64(1);
        let r = if n == 64 { &mut rng } else { &mut other };
        let a = vec![uniform(n, r)];
        let b = vec![uniform(n, r)];
        run_once(&tensor(&a), &tensor(&b), &AuctionParams::default(), None, &cold);
    }

    let sizes: &[usize] = if quick { &[1024, 2048] } else { &[1024, 2048, 4096] };
    for &n in sizes {
        let a = uniform(n, &mut rng);
        let b = uniform(n, &mut rng);
        let (ta, tb) = (tensor(std::slice::from_ref(&a)), tensor(std::slice::from_ref(&b)));
        let t = Instant::now();
        let (_, opt) = exact_assignment(&a, &b);
        let exact_ms = ms_since(t);
        let mut variants: Vec<(String, AuctionParams, Launch)> =
            settings().iter().map(|(name, p)| (name.to_string(), *p, cold)).collect();
        if n == 2048 {
            // Two workgroups share the bids of the big rounds (both lavapipe cores at B = 1).
            variants.push(("default split=2".into(), AuctionParams::default(), Launch { split: Some(2), ..cold }));
        }
        for (name, params, launch) in variants {
            let mut times = Vec::new();
            let mut last = None;
            for _ in 0..reps {
                let (ms, assign, run) = run_once(&ta, &tb, &params, None, &launch);
                times.push(ms);
                last = Some((assign, run));
            }
            let (assign, run) = last.expect("one run");
            let gap = (auction_cost(&a, &b, &assign) - opt) / opt;
            let t = Instant::now();
            let cpu_auction = auction_cpu(&a, &b, params);
            let cpu_auction_ms = ms_since(t);
            let ms = median(times);
            rows.push(Row::new(format!("emd {name} B=1 n={n}"), ms, Some(exact_ms)).note(format!(
                "{:.1}x faster than exact; gap {:.2e} (n*eps_final bound {:.1e}); {} rounds, {} completed on host, {} dispatches; phases {}; cpu auction ref {:.0} ms (gap {:.2e})",
                exact_ms / ms,
                gap,
                n as f64 * *run.stats.phase_eps[0].last().unwrap_or(&0.0) as f64 / opt,
                run.stats.rounds[0],
                run.stats.repaired[0],
                run.stats.dispatches,
                phases(&run, 0, n),
                cpu_auction_ms,
                (cpu_auction.cost - opt) / opt
            )));
        }
        if n == 2048 {
            // Warm start: the prices of (a, b) for a jittered a (each coordinate moved by up
            // to a tenth of the mean nearest distance), against a cold start on the same pair.
            let params = AuctionParams::default();
            let (_, _, first) = run_once(&ta, &tb, &params, None, &cold);
            let jit = 0.1 * 0.05;
            let mut jr = rand::rngs::StdRng::seed_from_u64(7); // leaves the clouds below as before
            let a2: Cloud = a.iter().map(|p| p.map(|x| x + jit * (jr.random::<f32>() - 0.5))).collect();
            let ta2 = tensor(std::slice::from_ref(&a2));
            let (_, opt2) = exact_assignment(&a2, &b);
            for (name, warm) in [("cold", None), ("warm", Some(&first.prices))] {
                let (ms, assign, run) = run_once(&ta2, &tb, &params, warm, &cold);
                let gap = (auction_cost(&a2, &b, &assign) - opt2) / opt2;
                rows.push(Row::new(format!("emd jittered a, {name} B=1 n={n}"), ms, None).note(format!(
                    "gap {gap:.2e}; {} rounds, {} completed on host; phases {}",
                    run.stats.rounds[0],
                    run.stats.repaired[0],
                    phases(&run, 0, n)
                )));
            }
        }
    }

    rows.push(completion_row(&mut rng));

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
        let (ms, assign, run) = run_once(&ta, &tb, &params, None, &cold);
        let peak = g.stats().bytes_peak;
        let gaps: Vec<f64> = (0..checked)
            .map(|c| (auction_cost(&a[c], &b[c], &assign[c * n..(c + 1) * n]) - opts[c]) / opts[c])
            .collect();
        let worst = gaps.iter().cloned().fold(0.0, f64::max);
        let mean = gaps.iter().sum::<f64>() / gaps.len() as f64;
        rows.push(Row::new(format!("emd {name} B=32 n=2048"), ms, None).note(format!(
            "gap on {checked} clouds: mean {:.2e}, worst {:.2e}; rounds {}..{}, {} completed on host in all, {} dispatches; cloud 0 phases {}; peak device memory {:.2} MiB ({:.2} MiB above the {:.2} MiB live before); exact {:.0} ms per cloud (x32 = {:.0} ms)",
            mean,
            worst,
            run.stats.rounds.iter().min().unwrap(),
            run.stats.rounds.iter().max().unwrap(),
            sum_u32(&run.stats.repaired),
            run.stats.dispatches,
            phases(&run, 0, n),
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

/// The host completion of a capped auction (`exact::complete_assignment_f32`, vectorized)
/// against the f64 search it replaced, on the same leftovers: the default auction's state
/// at n = 2048 when its final phase runs out of rounds (CPU reference, three clouds).
fn completion_row(rng: &mut rand::rngs::StdRng) -> Row {
    use logan_engine::ops::emd::cpu::{run_phases, NONE};
    use logan_engine::ops::emd::exact::{complete_assignment_f32, complete_assignment_f64};
    let n = 2048;
    let (mut new_ms, mut old_ms, mut left, mut worst) = (0.0, 0.0, 0usize, 0.0f64);
    for _ in 0..3 {
        let (a, b) = (uniform(n, rng), uniform(n, rng));
        let (s, _) = run_phases(&a, &b, AuctionParams::default(), None);
        left += s.a2b.iter().filter(|&&j| j == NONE).count();
        let (mut x, mut y) = (s.a2b.clone(), s.a2b.clone());
        let t = Instant::now();
        complete_assignment_f32(&a, &b, &mut x, &s.price);
        new_ms += ms_since(t);
        let t = Instant::now();
        complete_assignment_f64(&a, &b, &mut y, &s.price);
        old_ms += ms_since(t);
        let (cx, cy) = (auction_cost(&a, &b, &x), auction_cost(&a, &b, &y));
        worst = worst.max((cx - cy).abs() / cy);
    }
    Row::new("emd host completion n=2048", new_ms / 3.0, Some(old_ms / 3.0)).note(format!(
        "f32 vectorized search {:.1}x faster than the f64 one (cpu ms) on the same states; {:.1} leftovers a cloud, {:.2} ms each; costs differ by at most {:.1e} (relative)",
        old_ms / new_ms,
        left as f64 / 3.0,
        new_ms / left.max(1) as f64,
        worst
    ))
}
