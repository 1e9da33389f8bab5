//! The GPU EMD (`ops::emd::emd`): bijection, gap to the exact optimum, agreement with the
//! CPU reference auction, determinism, the host completion when rounds run out, the
//! gradient through the fixed assignment, and edge cases (n = 0, mismatched shapes, bad
//! parameters). Small clouds only (lavapipe): the whole file runs in well under a minute
//! in release.
//!
//! `cargo test --release -p kernels-tests --test emd -- --nocapture` prints the measured
//! gaps and round counts.

use kernels_tests::*;
use logan_engine::ops::emd::cpu::{auction_cost, auction_cpu, auction_cpu_with_stats, is_bijection};
use logan_engine::ops::emd::exact::exact_assignment;
use logan_engine::ops::emd::gpu::{auction_gpu, auction_gpu_from, auction_gpu_with, largest_step, Launch};
use logan_engine::ops::emd::{emd, emd_cpu, emd_cpu_from, emd_warm, emd_with_stats, AuctionParams};
use logan_engine::{gpu, EngineError, Tensor};
use rand::rngs::StdRng;
use rand::Rng;

type Cloud = Vec<[f32; 3]>;

fn uniform(n: usize, r: &mut StdRng) -> Cloud {
    (0..n).map(|_| [r.random::<f32>() - 0.5, r.random::<f32>() - 0.5, r.random::<f32>() - 0.5]).collect()
}

/// Gaussian-ish blobs around a few random centres (cluster sizes differ between clouds).
fn clustered(n: usize, r: &mut StdRng) -> Cloud {
    let centres = uniform(4, r);
    (0..n)
        .map(|_| {
            let mut p = centres[r.random_range(0..centres.len())];
            for x in p.iter_mut() {
                *x += 0.05 * (0..4).map(|_| r.random::<f32>() - 0.5).sum::<f32>();
            }
            p
        })
        .collect()
}

/// Points drawn with replacement from a small pool: many exact duplicates in both clouds.
fn duplicated(n: usize, r: &mut StdRng) -> Cloud {
    let pool = uniform(n.div_ceil(8).max(1), r);
    (0..n).map(|_| pool[r.random_range(0..pool.len())]).collect()
}

type Gen = fn(usize, &mut StdRng) -> Cloud;

const KINDS: &[(&str, Gen)] = &[("uniform", uniform), ("clustered", clustered), ("duplicated", duplicated)];

fn tensor(clouds: &[Cloud]) -> Tensor {
    let n = clouds.first().map_or(0, |c| c.len());
    let flat: Vec<f32> = clouds.iter().flatten().flatten().copied().collect();
    Tensor::from_f32(&flat, &[clouds.len(), n, 3]).unwrap()
}

/// Runs the GPU EMD on `B` cloud pairs and checks, per cloud: bijection, GPU cost equal
/// to the CPU cost of the GPU assignment, gap to the exact optimum below `max_gap`.
/// Returns the largest relative gap.
fn check_pairs(what: &str, a: &[Cloud], b: &[Cloud], params: &AuctionParams, max_gap: f64) -> f64 {
    let n = a[0].len();
    let (out, stats) = emd_with_stats(&tensor(a), &tensor(b), params).unwrap();
    assert_eq!(out.assign.shape(), &[a.len(), n], "{what}: assign shape");
    assert_eq!(out.cost.shape(), &[a.len()], "{what}: cost shape");
    let assign = out.assign.to_vec_u32().unwrap();
    let cost = out.cost.to_vec_f32().unwrap();
    let mut worst: f64 = 0.0;
    for c in 0..a.len() {
        let asg = &assign[c * n..(c + 1) * n];
        assert!(is_bijection(asg, n), "{what}: cloud {c}: not a bijection: {asg:?}");
        let host = auction_cost(&a[c], &b[c], asg);
        assert!(
            (cost[c] as f64 - host).abs() <= 1e-5 + 1e-5 * host,
            "{what}: cloud {c}: GPU cost {} vs CPU cost of the GPU assignment {host}",
            cost[c]
        );
        let (_, opt) = exact_assignment(&a[c], &b[c]);
        let gap = if opt > 0.0 { (host - opt) / opt } else { host };
        assert!(
            gap <= max_gap && host >= opt - 1e-6 * opt.max(1.0),
            "{what}: cloud {c}: cost {host}, optimum {opt}, gap {gap}"
        );
        worst = worst.max(gap);
    }
    println!(
        "{what}: worst gap {:.2e}, rounds {:?}, repaired {:?}, dispatches {}",
        worst, stats.rounds, stats.repaired, stats.dispatches
    );
    worst
}

#[test]
fn bijection_and_gap_on_random_clustered_and_duplicated_clouds() {
    device();
    let params = AuctionParams::default();
    for (k, (kind, gen)) in KINDS.iter().enumerate() {
        for (s, &n) in [1usize, 2, 7, 100, 300, 512].iter().enumerate() {
            let batch = 2 + (s + k) % 2;
            let mut r = rng(1000 + 10 * k as u64 + s as u64);
            let a: Vec<Cloud> = (0..batch).map(|_| gen(n, &mut r)).collect();
            let b: Vec<Cloud> = (0..batch).map(|_| gen(n, &mut r)).collect();
            check_pairs(&format!("{kind} n={n} B={batch}"), &a, &b, &params, 0.01);
        }
    }
}

#[test]
fn fast_params_and_training_params_stay_within_one_percent() {
    device();
    // The autoencoder's training settings (AeTrainConfig: emd_eps, emd_rounds).
    let training = AuctionParams { eps_final: 0.1, max_rounds: 100, ..AuctionParams::default() };
    for (name, params) in [("fast", AuctionParams::fast()), ("training", training)] {
        let mut r = rng(77);
        let a: Vec<Cloud> = (0..2).map(|_| clustered(300, &mut r)).collect();
        let b: Vec<Cloud> = (0..2).map(|_| uniform(300, &mut r)).collect();
        check_pairs(&format!("{name} n=300"), &a, &b, &params, 0.01);
    }
}

/// Identical clouds, and b a permutation of a: cost 0 (the optimum), still a bijection.
#[test]
fn identical_and_permuted_clouds_cost_zero() {
    device();
    let mut r = rng(5);
    let a = uniform(257, &mut r);
    let mut b = a.clone();
    for i in (1..b.len()).rev() {
        let j = r.random_range(0..=i);
        b.swap(i, j);
    }
    let out =
        emd(&tensor(&[a.clone(), a.clone()]), &tensor(&[a.clone(), b.clone()]), &AuctionParams::default()).unwrap();
    let cost = out.cost.to_vec_f32().unwrap();
    let assign = out.assign.to_vec_u32().unwrap();
    for c in 0..2 {
        assert!(is_bijection(&assign[c * 257..(c + 1) * 257], 257));
        assert!(cost[c].abs() < 1e-6, "cloud {c}: cost {}", cost[c]);
    }
    for i in 0..257 {
        assert_eq!(b[assign[257 + i] as usize], a[i]);
    }
}

/// On a CPU adapter (lavapipe: correctly rounded sqrt, products kept unfused) the GPU
/// reproduces the CPU reference auction bit for bit, repairs included. On other devices
/// sqrt may differ in the last bit; there only the cost is compared.
#[test]
fn matches_the_cpu_reference_auction() {
    device();
    let exact_device = format!("{:?}", gpu().unwrap().info.device_type) == "Cpu";
    let cases = [
        ("default", AuctionParams::default()),
        ("fast", AuctionParams::fast()),
        ("capped", AuctionParams { max_rounds: 20, ..AuctionParams::default() }),
        ("absolute", AuctionParams::absolute(0.1, 1e-4, 0.25, 1000)),
    ];
    for (name, params) in cases {
        let mut r = rng(31);
        let a: Vec<Cloud> = vec![clustered(200, &mut r), duplicated(200, &mut r), uniform(200, &mut r)];
        let b: Vec<Cloud> = vec![uniform(200, &mut r), duplicated(200, &mut r), clustered(200, &mut r)];
        let (ta, tb) = (tensor(&a), tensor(&b));
        let (out, stats) = emd_with_stats(&ta, &tb, &params).unwrap();
        let assign = out.assign.to_vec_u32().unwrap();
        let refs = emd_cpu(&ta, &tb, &params).unwrap();
        for c in 0..3 {
            let got = &assign[c * 200..(c + 1) * 200];
            let want = &refs[c];
            let gpu_cost = auction_cost(&a[c], &b[c], got);
            println!(
                "{name} cloud {c}: gpu rounds {} cost {gpu_cost:.6} | cpu rounds {} cost {:.6}, same assignment {}",
                stats.rounds[c],
                want.rounds,
                want.cost,
                got == want.assign.as_slice()
            );
            assert!((gpu_cost - want.cost).abs() <= 1e-3 * want.cost, "{name} cloud {c}");
            if exact_device {
                assert_eq!(got, want.assign.as_slice(), "{name} cloud {c}: assignment differs from the CPU reference");
                assert_eq!(stats.rounds[c], want.rounds, "{name} cloud {c}: rounds");
                assert_eq!(stats.repaired[c] == 0, want.converged, "{name} cloud {c}: converged");
            }
        }
    }
}

/// On llvmpipe the scans read a private copy of the targets up to 2,048 points (`PRIV`)
/// and the storage buffer above: clouds just either side of that size (with targets past
/// the last whole group of 8), capped so that the call stays short, give the CPU
/// reference's rounds, bids, assignment and prices bit for bit on a CPU adapter.
#[test]
fn private_copy_and_storage_scans_match_the_reference() {
    device();
    let exact_device = format!("{:?}", gpu().unwrap().info.device_type) == "Cpu";
    let params = AuctionParams { max_rounds: 12, ..AuctionParams::default() };
    for n in [2045usize, 2053] {
        let mut r = rng(53 + n as u64);
        let a: Vec<Cloud> = vec![uniform(n, &mut r)];
        let b: Vec<Cloud> = vec![clustered(n, &mut r)];
        let (ta, tb) = (tensor(&a), tensor(&b));
        let run = auction_gpu(&ta, &tb, &params).unwrap();
        let got = run.assign.to_vec_u32().unwrap();
        assert!(is_bijection(&got, n), "n {n}: not a bijection");
        let (want, stats) = auction_cpu_with_stats(&a[0], &b[0], params);
        if exact_device {
            let bids: Vec<u64> = run.stats.phase_bids[0].iter().map(|&x| x as u64).collect();
            assert_eq!(run.stats.phase_rounds[0], stats.phase_rounds, "n {n}: rounds per phase");
            assert_eq!(bids, stats.phase_bids, "n {n}: bids per phase");
            assert_eq!(got, want.assign, "n {n}: assignment vs CPU");
            assert_eq!(run.prices.to_vec_f32().unwrap(), want.prices, "n {n}: prices vs CPU");
        } else {
            let cost = auction_cost(&a[0], &b[0], &got);
            assert!((cost - want.cost).abs() <= 1e-3 * want.cost, "n {n}: cost {cost} vs {}", want.cost);
        }
    }
}

/// The rounds of at most 8 bidders (on llvmpipe `auction_tail`, bidders held in registers;
/// elsewhere the general rounds): clouds of 1 to 64 points, whose phases are mostly or
/// wholly such rounds, with and without a cap, and with budgets that stop dispatches in
/// the middle of them, against the CPU reference (rounds and bids per phase, assignment
/// and prices bit for bit on a CPU adapter) and against a launch of 64 lanes, which has
/// no such rounds (the same rounds, bids, assignment and prices on any device).
#[test]
fn rounds_of_few_bidders_match_the_reference() {
    device();
    let exact_device = format!("{:?}", gpu().unwrap().info.device_type) == "Cpu";
    let mut r = rng(41);
    for n in [1usize, 2, 5, 8, 9, 13, 64] {
        let a: Vec<Cloud> = vec![uniform(n, &mut r), duplicated(n, &mut r), clustered(n, &mut r)];
        let b: Vec<Cloud> = vec![clustered(n, &mut r), duplicated(n, &mut r), uniform(n, &mut r)];
        let (ta, tb) = (tensor(&a), tensor(&b));
        for params in [AuctionParams::default(), AuctionParams { max_rounds: 7, ..AuctionParams::default() }] {
            let base = auction_gpu(&ta, &tb, &params).unwrap();
            let want = base.assign.to_vec_u32().unwrap();
            let prices = base.prices.to_vec_f32().unwrap();
            for c in 0..3 {
                let (refr, refs) = auction_cpu_with_stats(&a[c], &b[c], params);
                let got = &want[c * n..(c + 1) * n];
                assert!(is_bijection(got, n), "n {n} cloud {c}: not a bijection");
                let bids: Vec<u64> = base.stats.phase_bids[c].iter().map(|&x| x as u64).collect();
                assert_eq!(base.stats.phase_rounds[c], refs.phase_rounds, "n {n} cloud {c}: rounds per phase");
                assert_eq!(bids, refs.phase_bids, "n {n} cloud {c}: bids per phase");
                if exact_device {
                    assert_eq!(got, refr.assign.as_slice(), "n {n} cloud {c}: assignment vs CPU");
                    assert_eq!(prices[c * n..(c + 1) * n], refr.prices[..], "n {n} cloud {c}: prices vs CPU");
                }
            }
            let tiny = largest_step(n as u32, 8) as u32 + 20;
            for launch in [
                Launch { workgroup: Some(64), ..Launch::default() },
                Launch { workgroup: Some(8), budget: Some(tiny), ..Launch::default() },
            ] {
                let got = auction_gpu_with(&ta, &tb, &params, &launch).unwrap();
                assert_eq!(got.stats.phase_rounds, base.stats.phase_rounds, "n {n} {launch:?}: rounds");
                assert_eq!(got.stats.phase_bids, base.stats.phase_bids, "n {n} {launch:?}: bids");
                assert_eq!(got.assign.to_vec_u32().unwrap(), want, "n {n} {launch:?}: assignment");
                assert_eq!(got.prices.to_vec_f32().unwrap(), prices, "n {n} {launch:?}: prices");
            }
        }
    }
}

/// Other workgroup sizes (several 8-lane chunks per workgroup, as on GPUs, so barriers
/// and the cooperative scan with up to 256 lanes per bidder are exercised) and tiny loop
/// budgets (dispatches that stop between bid batches and before the resolve pass,
/// hundreds of dispatches per call) give the same result as the default launch.
#[test]
fn launch_shapes_and_budgets_give_the_same_result() {
    device();
    let exact_device = format!("{:?}", gpu().unwrap().info.device_type) == "Cpu";
    let n = 300;
    let mut r = rng(17);
    let a: Vec<Cloud> = vec![clustered(n, &mut r), duplicated(n, &mut r)];
    let b: Vec<Cloud> = vec![duplicated(n, &mut r), clustered(n, &mut r)];
    let (ta, tb) = (tensor(&a), tensor(&b));
    let small = largest_step(n as u32, 8) as u32 + 50;
    let small64 = largest_step(n as u32, 64) as u32 + 50;
    for params in [AuctionParams::default(), AuctionParams { max_rounds: 40, ..AuctionParams::default() }] {
        let base = auction_gpu(&ta, &tb, &params).unwrap();
        let want = base.assign.to_vec_u32().unwrap();
        let refs = emd_cpu(&ta, &tb, &params).unwrap();
        if exact_device {
            for c in 0..2 {
                assert_eq!(
                    &want[c * n..(c + 1) * n],
                    refs[c].assign.as_slice(),
                    "default launch vs CPU reference, cloud {c}"
                );
            }
        }
        for launch in [
            Launch { workgroup: Some(64), budget: None, ..Launch::default() },
            Launch { workgroup: Some(256), budget: None, ..Launch::default() },
            Launch { workgroup: Some(8), budget: Some(small), ..Launch::default() },
            Launch { workgroup: Some(64), budget: Some(small64), ..Launch::default() },
        ] {
            let got = auction_gpu_with(&ta, &tb, &params, &launch).unwrap();
            println!(
                "{launch:?} max_rounds {}: {} dispatches (default launch {})",
                params.max_rounds, got.stats.dispatches, base.stats.dispatches
            );
            assert_eq!(got.stats.rounds, base.stats.rounds, "{launch:?}: rounds");
            assert_eq!(got.stats.repaired, base.stats.repaired, "{launch:?}: leftovers");
            assert_eq!(got.assign.to_vec_u32().unwrap(), want, "{launch:?}: assignment");
        }
    }
    let too_small = Launch { workgroup: Some(8), budget: Some(small - 100), ..Launch::default() };
    assert!(matches!(
        auction_gpu_with(&ta, &tb, &AuctionParams::default(), &too_small),
        Err(EngineError::Argument { .. })
    ));
}

#[test]
fn deterministic() {
    device();
    let mut r = rng(9);
    let a: Vec<Cloud> = vec![duplicated(300, &mut r), clustered(300, &mut r), uniform(300, &mut r)];
    let b: Vec<Cloud> = vec![duplicated(300, &mut r), uniform(300, &mut r), clustered(300, &mut r)];
    let (ta, tb) = (tensor(&a), tensor(&b));
    for params in [AuctionParams::default(), AuctionParams { max_rounds: 15, ..AuctionParams::default() }] {
        let first = emd(&ta, &tb, &params).unwrap();
        let second = emd(&ta, &tb, &params).unwrap();
        assert_eq!(first.assign.to_vec_u32().unwrap(), second.assign.to_vec_u32().unwrap());
        let (c1, c2) = (first.cost.to_vec_f32().unwrap(), second.cost.to_vec_f32().unwrap());
        assert_eq!(
            c1.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            c2.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
    }
}

/// A round cap that no final phase can meet (and 0 rounds: nothing but the host
/// completion) still gives a bijection close to the optimum.
#[test]
fn round_cap_is_completed_on_the_host() {
    device();
    let mut r = rng(12);
    let a: Vec<Cloud> = (0..2).map(|_| clustered(300, &mut r)).collect();
    let b: Vec<Cloud> = (0..2).map(|_| clustered(300, &mut r)).collect();
    for rounds in [0u32, 3, 30] {
        let params = AuctionParams { max_rounds: rounds, ..AuctionParams::default() };
        let (out, stats) = emd_with_stats(&tensor(&a), &tensor(&b), &params).unwrap();
        assert!(
            stats.repaired.iter().all(|&k| k > 0),
            "max_rounds {rounds}: expected leftovers, got {:?}",
            stats.repaired
        );
        if rounds == 0 {
            assert_eq!(stats.repaired, vec![300, 300]);
        }
        let assign = out.assign.to_vec_u32().unwrap();
        for c in 0..2 {
            let asg = &assign[c * 300..(c + 1) * 300];
            assert!(is_bijection(asg, 300), "max_rounds {rounds}: cloud {c}");
            let (_, opt) = exact_assignment(&a[c], &b[c]);
            let host = auction_cost(&a[c], &b[c], asg);
            assert!((host - opt) / opt <= 0.01, "max_rounds {rounds}: cloud {c}: cost {host} optimum {opt}");
        }
        check_pairs(&format!("capped at {rounds}"), &a, &b, &params, 0.01);
    }
}

/// Gradient of sum_c w_c cost_c with respect to both clouds, the assignment held fixed:
/// autodiff on the device vs the analytic (x - y) / ||x - y|| in f64 vs central finite
/// differences of the f64 cost. Points well separated so the assignment is stable and no
/// distance is near 0.
#[test]
fn gradient_through_the_fixed_assignment() {
    device();
    let (batch, n) = (2usize, 6usize);
    let mut r = rng(21);
    let grid_pts = |r: &mut StdRng| -> Cloud {
        let mut pts: Cloud = Vec::new();
        while pts.len() < n {
            let p = [r.random::<f32>() - 0.5, r.random::<f32>() - 0.5, r.random::<f32>() - 0.5];
            let far = pts.iter().all(|q| (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f32>() > 0.1);
            if far {
                pts.push(p);
            }
        }
        pts
    };
    let a: Vec<Cloud> = (0..batch).map(|_| grid_pts(&mut r)).collect();
    let b: Vec<Cloud> = (0..batch).map(|_| grid_pts(&mut r)).collect();
    let flat = |c: &[Cloud]| -> Vec<f32> { c.iter().flatten().flatten().copied().collect() };
    let pa = Tensor::param(&flat(&a), &[batch, n, 3]).unwrap();
    let pb = Tensor::param(&flat(&b), &[batch, n, 3]).unwrap();
    let out = emd(&pa, &pb, &AuctionParams::default()).unwrap();
    let assign = out.assign.to_vec_u32().unwrap();
    let w = [0.7f32, -1.3];
    let wt = Tensor::from_f32(&w, &[batch]).unwrap();
    let loss = logan_engine::ops::sum_all(&logan_engine::ops::mul(&out.cost, &wt).unwrap()).unwrap();
    let g = logan_engine::grad(&loss, &[&pa, &pb], false).unwrap();
    let (ga, gb) = (g[0].to_vec_f32().unwrap(), g[1].to_vec_f32().unwrap());

    // Analytic, f64.
    let (mut wa, mut wb) = (vec![0f64; batch * n * 3], vec![0f64; batch * n * 3]);
    for c in 0..batch {
        for i in 0..n {
            let j = assign[c * n + i] as usize;
            let d: Vec<f64> = (0..3).map(|k| a[c][i][k] as f64 - b[c][j][k] as f64).collect();
            let len = d.iter().map(|x| x * x).sum::<f64>().sqrt();
            for k in 0..3 {
                wa[(c * n + i) * 3 + k] += w[c] as f64 * d[k] / len;
                wb[(c * n + j) * 3 + k] -= w[c] as f64 * d[k] / len;
            }
        }
    }
    assert_close_f64("d/da vs analytic", &ga, &wa, 1e-5, 1e-4);
    assert_close_f64("d/db vs analytic", &gb, &wb, 1e-5, 1e-4);

    // Finite differences of the f64 cost with the assignment fixed.
    let asg = assign.clone();
    let cost64 = move |x: &[Vec<f64>]| -> Vec<f64> {
        (0..batch)
            .map(|c| {
                (0..n)
                    .map(|i| {
                        let j = asg[c * n + i] as usize;
                        (0..3)
                            .map(|k| (x[0][(c * n + i) * 3 + k] - x[1][(c * n + j) * 3 + k]).powi(2))
                            .sum::<f64>()
                            .sqrt()
                    })
                    .sum()
            })
            .collect()
    };
    let inputs = vec![flat(&a).iter().map(|&v| v as f64).collect(), flat(&b).iter().map(|&v| v as f64).collect()];
    let num = fd_grad(&cost64, &inputs, &[w[0] as f64, w[1] as f64], 1e-5);
    assert_close_f64("d/da vs finite differences", &ga, &num[0], 1e-4, 1e-3);
    assert_close_f64("d/db vs finite differences", &gb, &num[1], 1e-4, 1e-3);
}

/// Where matched points coincide the gradient is 0, not NaN.
#[test]
fn gradient_is_zero_where_points_coincide() {
    device();
    let mut r = rng(3);
    let a = uniform(10, &mut r);
    let flat: Vec<f32> = a.iter().flatten().copied().collect();
    let pa = Tensor::param(&flat, &[1, 10, 3]).unwrap();
    let pb = Tensor::param(&flat, &[1, 10, 3]).unwrap();
    let out = emd(&pa, &pb, &AuctionParams::default()).unwrap();
    let loss = logan_engine::ops::sum_all(&out.cost).unwrap();
    let g = logan_engine::grad(&loss, &[&pa, &pb], false).unwrap();
    for t in &g {
        assert!(t.to_vec_f32().unwrap().iter().all(|&v| v == 0.0));
    }
}

/// n = 0 gives cost 0 per cloud and an empty [B, 0] assignment; B = 0 an empty cost.
#[test]
fn empty_clouds() {
    device();
    let z = Tensor::from_f32(&[], &[3, 0, 3]).unwrap();
    let out = emd(&z, &z, &AuctionParams::default()).unwrap();
    assert_eq!(out.cost.shape(), &[3]);
    assert_eq!(out.cost.to_vec_f32().unwrap(), vec![0.0; 3]);
    assert_eq!(out.assign.shape(), &[3, 0]);
    let e = Tensor::from_f32(&[], &[0, 5, 3]).unwrap();
    let out = emd(&e, &e, &AuctionParams::default()).unwrap();
    assert_eq!(out.cost.shape(), &[0]);
    assert_eq!(out.assign.shape(), &[0, 5]);
}

#[test]
fn mismatched_shapes_and_bad_params_are_errors() {
    device();
    let a = Tensor::from_f32(&[0.0; 30], &[2, 5, 3]).unwrap();
    let b = Tensor::from_f32(&[0.0; 36], &[2, 6, 3]).unwrap();
    let c = Tensor::from_f32(&[0.0; 30], &[2, 15]).unwrap();
    for (x, y) in [(&a, &b), (&b, &a), (&a, &c)] {
        match emd(x, y, &AuctionParams::default()) {
            Err(EngineError::Shape { op, msg }) => {
                assert_eq!(op, "emd");
                let (sx, sy) = (format!("{:?}", x.shape()), format!("{:?}", y.shape()));
                assert!(msg.contains(&sx) && msg.contains(&sy), "message names both shapes: {msg}");
            }
            Err(e) => panic!("wrong error: {e}"),
            Ok(_) => panic!("mismatched shapes {:?} {:?} accepted", x.shape(), y.shape()),
        }
    }
    for bad in [
        AuctionParams { eps_final: 0.0, ..AuctionParams::default() },
        AuctionParams { eps_factor: 1.0, ..AuctionParams::default() },
        AuctionParams { eps_start: f32::NAN, ..AuctionParams::default() },
    ] {
        assert!(matches!(emd(&a, &a, &bad), Err(EngineError::Argument { .. })), "{bad:?} accepted");
    }
}

/// The CPU reference agrees with itself through the convenience wrapper (sanity of the
/// test helpers: same cost as auction_cpu on the host data).
#[test]
fn emd_cpu_wrapper_matches_auction_cpu() {
    device();
    let mut r = rng(44);
    let a = vec![uniform(50, &mut r)];
    let b = vec![uniform(50, &mut r)];
    let got = emd_cpu(&tensor(&a), &tensor(&b), &AuctionParams::default()).unwrap();
    let want = auction_cpu(&a[0], &b[0], AuctionParams::default());
    assert_eq!(got[0], want);
}

/// The split layout (several workgroups place the bids of the big rounds; the GPU
/// default from n = 1024 on) gives the same result as one workgroup per cloud, and on a CPU
/// adapter the CPU reference's, bit for bit: slices of 1 to 4 workgroups, lists from 1
/// bidder on, with tiny loop budgets too.
#[test]
fn split_layout_gives_the_same_result() {
    device();
    let exact_device = format!("{:?}", gpu().unwrap().info.device_type) == "Cpu";
    let n = 160;
    let mut r = rng(23);
    let a: Vec<Cloud> = vec![duplicated(n, &mut r), uniform(n, &mut r), clustered(n, &mut r)];
    let b: Vec<Cloud> = vec![clustered(n, &mut r), duplicated(n, &mut r), uniform(n, &mut r)];
    let (ta, tb) = (tensor(&a), tensor(&b));
    let small = largest_step(n as u32, 8) as u32 + 50;
    for params in [AuctionParams::default(), AuctionParams { max_rounds: 30, ..AuctionParams::default() }] {
        let base = auction_gpu(&ta, &tb, &params).unwrap();
        let want = base.assign.to_vec_u32().unwrap();
        let prices = base.prices.to_vec_f32().unwrap();
        if exact_device {
            let refs = emd_cpu(&ta, &tb, &params).unwrap();
            for c in 0..3 {
                assert_eq!(&want[c * n..(c + 1) * n], refs[c].assign.as_slice(), "default launch vs CPU, cloud {c}");
                assert_eq!(prices[c * n..(c + 1) * n], refs[c].prices[..], "prices vs CPU, cloud {c}");
            }
        }
        for launch in [
            Launch { split: Some(3), split_min: Some(5), ..Launch::default() },
            Launch { split: Some(4), split_min: Some(40), workgroup: Some(64), ..Launch::default() },
            Launch { split: Some(2), split_min: Some(1), budget: Some(small), ..Launch::default() },
        ] {
            let got = auction_gpu_with(&ta, &tb, &params, &launch).unwrap();
            println!(
                "{launch:?}: {} dispatches (one workgroup per cloud: {})",
                got.stats.dispatches, base.stats.dispatches
            );
            assert_eq!(got.stats.rounds, base.stats.rounds, "{launch:?}: rounds");
            assert_eq!(got.stats.phase_bids, base.stats.phase_bids, "{launch:?}: bids");
            assert_eq!(got.assign.to_vec_u32().unwrap(), want, "{launch:?}: assignment");
            assert_eq!(got.prices.to_vec_f32().unwrap(), prices, "{launch:?}: prices");
        }
    }
}

/// Relative eps: each pair's phases are multiples of its mean nearest-neighbour distance
/// (the CPU reference's, bit for bit on a CPU adapter), so scaling both clouds scales the
/// eps; a converged run is within n * eps_final of the optimum, at most eps_final
/// (relative) of it since n * mnn is a lower bound of the optimum.
#[test]
fn relative_eps_follow_the_clouds_scale_and_keep_the_bound() {
    device();
    let exact_device = format!("{:?}", gpu().unwrap().info.device_type) == "Cpu";
    let n = 256;
    let mut r = rng(61);
    let a0 = clustered(n, &mut r);
    let b0 = uniform(n, &mut r);
    let scaled = |c: &Cloud, s: f32| -> Cloud { c.iter().map(|p| p.map(|x| x * s)).collect() };
    let params = AuctionParams { eps_final: 0.05, ..AuctionParams::exhaustive() };
    let mut finals = Vec::new();
    for s in [1.0f32, 8.0, 0.125] {
        let (a, b) = (vec![scaled(&a0, s)], vec![scaled(&b0, s)]);
        let (out, stats) = emd_with_stats(&tensor(&a), &tensor(&b), &params).unwrap();
        let assign = out.assign.to_vec_u32().unwrap();
        assert!(is_bijection(&assign, n));
        assert_eq!(stats.repaired, vec![0], "scale {s}: converged");
        let eps_final = *stats.phase_eps[0].last().unwrap() as f64;
        let (_, opt) = exact_assignment(&a[0], &b[0]);
        let cost = auction_cost(&a[0], &b[0], &assign);
        let nn: f64 = a[0].iter().map(|p| b[0].iter().map(|q| cpu_dist(p, q)).fold(f64::MAX, f64::min)).sum::<f64>();
        println!(
            "scale {s}: eps {:?}, gap {:.2e}, bound {:.2e}",
            stats.phase_eps[0],
            (cost - opt) / opt,
            n as f64 * eps_final / opt
        );
        assert!(
            (eps_final - 0.05 * nn / n as f64).abs() <= 1e-4 * eps_final,
            "scale {s}: eps_final {eps_final} vs 0.05 mnn"
        );
        assert!(cost - opt <= n as f64 * eps_final + 1e-5 * opt, "scale {s}: gap above the bound");
        assert!((cost - opt) / opt <= 0.05 + 1e-6, "scale {s}: gap above eps_final relative");
        finals.push(eps_final / s as f64);
        if exact_device {
            let want = &emd_cpu(&tensor(&a), &tensor(&b), &params).unwrap()[0];
            assert_eq!(assign, want.assign, "scale {s}: vs CPU reference");
            assert_eq!(*stats.phase_eps[0].last().unwrap(), want.eps_final);
        }
    }
    assert!(finals.iter().all(|&e| (e - finals[0]).abs() <= 1e-4 * finals[0]), "eps scale with the clouds: {finals:?}");
}

fn cpu_dist(p: &[f32; 3], q: &[f32; 3]) -> f64 {
    (0..3).map(|k| (p[k] as f64 - q[k] as f64).powi(2)).sum::<f64>().sqrt()
}

/// Warm starts: from the prices of an earlier auction (here on a jittered cloud, and
/// from arbitrary prices, negative ones included), the result is still a bijection, the
/// converged bound holds, and the GPU equals the CPU reference on a CPU adapter. The
/// prices out are those of the CPU reference too.
#[test]
fn warm_starts_keep_the_bijection_and_the_bound() {
    device();
    let exact_device = format!("{:?}", gpu().unwrap().info.device_type) == "Cpu";
    let n = 200;
    let mut r = rng(71);
    let a: Vec<Cloud> = vec![uniform(n, &mut r), clustered(n, &mut r)];
    let b: Vec<Cloud> = vec![clustered(n, &mut r), duplicated(n, &mut r)];
    let jittered: Vec<Cloud> =
        a.iter().map(|c| c.iter().map(|p| p.map(|x| x + 0.01 * (r.random::<f32>() - 0.5))).collect()).collect();
    let params = AuctionParams::exhaustive();
    let first = emd(&tensor(&a), &tensor(&b), &params).unwrap();
    let arbitrary: Vec<f32> = (0..2 * n).map(|_| r.random::<f32>() * 2.0 - 1.0).collect();
    let arbitrary = Tensor::from_f32(&arbitrary, &[2, n]).unwrap();
    for (what, warm) in [("earlier prices", &first.prices), ("arbitrary prices", &arbitrary)] {
        let (ta, tb) = (tensor(&jittered), tensor(&b));
        let (out, stats) = emd_warm(&ta, &tb, &params, Some(warm)).unwrap();
        let assign = out.assign.to_vec_u32().unwrap();
        let refs = emd_cpu_from(&ta, &tb, &params, Some(warm)).unwrap();
        for c in 0..2 {
            let asg = &assign[c * n..(c + 1) * n];
            assert!(is_bijection(asg, n), "{what}: cloud {c}");
            let (_, opt) = exact_assignment(&jittered[c], &b[c]);
            let cost = auction_cost(&jittered[c], &b[c], asg);
            let eps_final = *stats.phase_eps[c].last().unwrap() as f64;
            println!(
                "{what}, cloud {c}: phases {:?} rounds {:?} bids {:?}, gap {:.2e}",
                stats.phase_eps[c],
                stats.phase_rounds[c],
                stats.phase_bids[c],
                (cost - opt) / opt
            );
            assert_eq!(stats.repaired[c], 0, "{what}: cloud {c} converged");
            assert!(cost - opt <= n as f64 * eps_final + 1e-5 * opt, "{what}: cloud {c}: gap above the bound");
            if exact_device {
                assert_eq!(asg, refs[c].assign.as_slice(), "{what}: cloud {c} vs CPU reference");
                let prices = out.prices.to_vec_f32().unwrap();
                assert_eq!(prices[c * n..(c + 1) * n], refs[c].prices[..], "{what}: cloud {c} prices");
            }
        }
    }
    let bad = Tensor::from_f32(&[0.0; 10], &[2, 5]).unwrap();
    assert!(matches!(
        auction_gpu_from(&tensor(&a), &tensor(&b), &params, Some(&bad), &Launch::default()),
        Err(EngineError::Shape { .. })
    ));
}
