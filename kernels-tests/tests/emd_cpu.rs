//! CPU EMD references: exact assignment (JV) against brute force, and the CPU auction
//! (the GPU kernels' reference) against the exact optimum.
//!
//! `cargo test --release -p kernels-tests --test emd_cpu` runs the checks (~seconds);
//! `... -- --ignored --nocapture` runs the timing/gap measurements at n = 1024..4096.

use logan_engine::ops::emd::cpu::{
    auction_cost, auction_cpu, auction_cpu_with_stats, eps_schedule, greedy_fill, is_bijection, round, start_phase,
    AuctionParams, AuctionState, NONE,
};
use logan_engine::ops::emd::exact::exact_assignment;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::time::Instant;

type Cloud = Vec<[f32; 3]>;

fn uniform(n: usize, rng: &mut StdRng) -> Cloud {
    (0..n).map(|_| [rng.random::<f32>() - 0.5, rng.random::<f32>() - 0.5, rng.random::<f32>() - 0.5]).collect()
}

/// Points around `centers`, Gaussian-ish (sum of uniforms) with spread `sigma`; each
/// point picks a center at random (so cluster sizes differ between clouds).
fn clustered(n: usize, centers: &[[f32; 3]], sigma: f32, rng: &mut StdRng) -> Cloud {
    (0..n)
        .map(|_| {
            let c = centers[rng.random_range(0..centers.len())];
            let mut p = c;
            for x in p.iter_mut() {
                let g: f32 = (0..4).map(|_| rng.random::<f32>() - 0.5).sum();
                *x += sigma * g;
            }
            p
        })
        .collect()
}

/// n points drawn with replacement from `pool` (many exact duplicates).
fn duplicated(n: usize, pool: &[[f32; 3]], rng: &mut StdRng) -> Cloud {
    (0..n).map(|_| pool[rng.random_range(0..pool.len())]).collect()
}

fn dist(p: &[f32; 3], q: &[f32; 3]) -> f64 {
    let d: f64 = (0..3).map(|k| (p[k] as f64 - q[k] as f64).powi(2)).sum();
    d.sqrt()
}

fn brute_force(a: &[[f32; 3]], b: &[[f32; 3]]) -> f64 {
    fn rec(a: &[[f32; 3]], b: &[[f32; 3]], i: usize, used: &mut [bool], acc: f64) -> f64 {
        if i == a.len() {
            return acc;
        }
        let mut best = f64::INFINITY;
        for j in 0..b.len() {
            if !used[j] {
                used[j] = true;
                best = best.min(rec(a, b, i + 1, used, acc + dist(&a[i], &b[j])));
                used[j] = false;
            }
        }
        best
    }
    rec(a, b, 0, &mut vec![false; b.len()], 0.0)
}

fn exact_is_bijection(assign: &[usize], n: usize) -> bool {
    let v: Vec<u32> = assign.iter().map(|&j| j as u32).collect();
    is_bijection(&v, n)
}

/// Runs the auction, checks bijection, cost, the n * eps_final bound, the 1% gap.
fn check_auction(name: &str, a: &[[f32; 3]], b: &[[f32; 3]], params: AuctionParams) {
    let n = a.len();
    let (assign, opt) = exact_assignment(a, b);
    assert!(exact_is_bijection(&assign, n), "{name}: exact not a bijection");
    let (r, st) = auction_cpu_with_stats(a, b, params);
    assert!(is_bijection(&r.assign, n), "{name}: auction not a bijection");
    assert!((r.cost - auction_cost(a, b, &r.assign)).abs() < 1e-9);
    assert!(r.cost >= opt - 1e-6 * (1.0 + opt), "{name}: auction {} below exact optimum {opt}", r.cost);
    assert_eq!(r.converged, st.fallback_assigned == 0);
    if params == AuctionParams::exhaustive() {
        assert!(r.converged, "{name}: exhaustive run did not converge");
    }
    assert_eq!(r.rounds, st.phase_rounds.iter().sum::<u32>());
    assert!(st.phase_rounds.iter().all(|&k| k <= params.max_rounds));
    if r.converged {
        let bound = n as f64 * params.eps_final as f64;
        assert!(r.cost - opt <= bound + 1e-5 * opt, "{name}: gap {} above n*eps_final {bound}", r.cost - opt);
    }
    let rel = (r.cost - opt) / opt.max(1e-12);
    println!(
        "{name}: n={n} opt={opt:.5} auction={:.5} gap={:.4}% rounds={} per-phase={:?} \
         repaired={}",
        r.cost,
        100.0 * rel,
        r.rounds,
        st.phase_rounds,
        st.fallback_assigned
    );
    assert!(rel <= 0.01, "{name}: gap {:.4}% > 1%", 100.0 * rel);
}

#[test]
fn exact_matches_brute_force_small() {
    let mut rng = StdRng::seed_from_u64(1);
    for n in 0..=7usize {
        for t in 0..6 {
            let (a, b) = if t % 3 == 2 {
                // duplicates
                let pool = uniform(2, &mut rng);
                (duplicated(n, &pool, &mut rng), duplicated(n, &pool, &mut rng))
            } else {
                (uniform(n, &mut rng), uniform(n, &mut rng))
            };
            let (assign, cost) = exact_assignment(&a, &b);
            assert!(exact_is_bijection(&assign, n));
            let direct: f64 = (0..n).map(|i| dist(&a[i], &b[assign[i]])).sum();
            assert!((direct - cost).abs() < 1e-12);
            let bf = brute_force(&a, &b);
            assert!((cost - bf).abs() <= 1e-9 * (1.0 + bf), "n={n}: exact {cost} vs brute force {bf}");
        }
    }
}

#[test]
fn exact_identical_clouds_zero() {
    let mut rng = StdRng::seed_from_u64(2);
    let a = uniform(500, &mut rng);
    let (assign, cost) = exact_assignment(&a, &a);
    assert_eq!(cost, 0.0);
    assert!(assign.iter().enumerate().all(|(i, &j)| i == j));
    // identical up to permutation, with duplicates
    let pool = uniform(20, &mut rng);
    let a = duplicated(300, &pool, &mut rng);
    let mut b = a.clone();
    b.reverse();
    let (assign, cost) = exact_assignment(&a, &b);
    assert!(exact_is_bijection(&assign, 300));
    assert_eq!(cost, 0.0);
}

#[test]
fn exact_edge_sizes() {
    let (assign, cost) = exact_assignment(&[], &[]);
    assert!(assign.is_empty() && cost == 0.0);
    let (assign, cost) = exact_assignment(&[[0.0, 0.0, 0.0]], &[[3.0, 4.0, 0.0]]);
    assert_eq!(assign, vec![0]);
    assert!((cost - 5.0).abs() < 1e-12);
    // all points identical
    let a = vec![[0.1f32, 0.2, 0.3]; 50];
    let b = vec![[0.1f32, 0.2, 1.3]; 50];
    let (assign, cost) = exact_assignment(&a, &b);
    assert!(exact_is_bijection(&assign, 50));
    assert!((cost - 50.0).abs() < 1e-4);
}

#[test]
fn auction_edge_sizes() {
    let p = AuctionParams::default();
    let r = auction_cpu(&[], &[], p);
    assert!(r.assign.is_empty() && r.cost == 0.0 && r.converged);
    let r = auction_cpu(&[[0.0, 0.0, 0.0]], &[[3.0, 4.0, 0.0]], p);
    assert_eq!(r.assign, vec![0]);
    assert!(r.converged && (r.cost - 5.0).abs() < 1e-12);
    // all identical
    let a = vec![[0.1f32, 0.2, 0.3]; 64];
    let r = auction_cpu(&a, &a, p);
    assert!(is_bijection(&r.assign, 64) && r.converged && r.cost == 0.0);
    // schedule ends exactly at eps_final
    let s = eps_schedule(&p);
    assert_eq!(*s.last().unwrap(), p.eps_final);
    assert!(s.windows(2).all(|w| w[0] > w[1]));
}

#[test]
fn auction_uniform() {
    let mut rng = StdRng::seed_from_u64(3);
    for &n in &[2usize, 3, 64, 256, 300, 512] {
        let a = uniform(n, &mut rng);
        let b = uniform(n, &mut rng);
        check_auction("uniform", &a, &b, AuctionParams::default());
        check_auction("uniform/fast", &a, &b, AuctionParams::fast());
        check_auction("uniform/exhaustive", &a, &b, AuctionParams::exhaustive());
    }
}

#[test]
fn auction_clustered() {
    let mut rng = StdRng::seed_from_u64(4);
    for &n in &[64usize, 300, 512] {
        // same few tight clusters for both clouds (sizes differ at random)
        let centers = uniform(4, &mut rng);
        let a = clustered(n, &centers, 0.01, &mut rng);
        let b = clustered(n, &centers, 0.01, &mut rng);
        check_auction("clustered/shared", &a, &b, AuctionParams::default());
        check_auction("clustered/shared/fast", &a, &b, AuctionParams::fast());
        check_auction("clustered/shared/exh", &a, &b, AuctionParams::exhaustive());
        // different cluster centers
        let cb = uniform(3, &mut rng);
        let b = clustered(n, &cb, 0.02, &mut rng);
        check_auction("clustered/apart", &a, &b, AuctionParams::default());
        check_auction("clustered/apart/fast", &a, &b, AuctionParams::fast());
    }
}

#[test]
fn auction_duplicated() {
    let mut rng = StdRng::seed_from_u64(5);
    for &n in &[64usize, 300, 512] {
        // every point has ~8 exact copies; the clouds have separate pools
        let pa = uniform(n / 8, &mut rng);
        let pb = uniform(n / 8, &mut rng);
        let a = duplicated(n, &pa, &mut rng);
        let b = duplicated(n, &pb, &mut rng);
        check_auction("duplicated", &a, &b, AuctionParams::default());
        check_auction("duplicated/fast", &a, &b, AuctionParams::fast());
        check_auction("duplicated/exhaustive", &a, &b, AuctionParams::exhaustive());
        // a quarter of each cloud on one single point, the rest uniform
        let mut a = uniform(n, &mut rng);
        let mut b = uniform(n, &mut rng);
        for k in 0..n / 4 {
            a[k] = [0.1, 0.1, 0.1];
            b[n - 1 - k] = [-0.1, 0.2, 0.0];
        }
        check_auction("heavy-duplicate", &a, &b, AuctionParams::default());
        check_auction("heavy-duplicate/exh", &a, &b, AuctionParams::exhaustive());
    }
}

#[test]
fn auction_round_limit_repairs() {
    let mut rng = StdRng::seed_from_u64(6);
    let a = uniform(256, &mut rng);
    let b = uniform(256, &mut rng);
    let (_, opt) = exact_assignment(&a, &b);
    for cap in [0u32, 1, 3, 20] {
        let p = AuctionParams { max_rounds: cap, ..AuctionParams::default() };
        let (r, st) = auction_cpu_with_stats(&a, &b, p);
        assert!(!r.converged && st.fallback_assigned > 0, "cap {cap}");
        assert!(is_bijection(&r.assign, 256));
        assert!(st.phase_rounds.iter().all(|&k| k <= cap));
        assert_eq!(r.rounds, st.phase_rounds.iter().sum::<u32>());
        let rel = (r.cost - opt) / opt;
        assert!((-1e-9..=0.01).contains(&rel), "cap {cap}: gap {rel}");
    }
}

#[test]
fn greedy_fill_is_bijection() {
    let mut rng = StdRng::seed_from_u64(8);
    let a = uniform(300, &mut rng);
    let b = uniform(300, &mut rng);
    let mut s = AuctionState::new(300);
    start_phase(&mut s);
    for _ in 0..5 {
        round(&a, &b, &mut s, 0.01);
    }
    let left = s.a2b.iter().filter(|&&x| x == NONE).count() as u32;
    assert!(left > 0);
    assert_eq!(greedy_fill(&a, &b, &mut s), left);
    assert!(is_bijection(&s.a2b, 300));
    assert!((0..300).all(|i| s.b2a[s.a2b[i] as usize] == i as u32));
}

#[test]
fn auction_deterministic() {
    let mut rng = StdRng::seed_from_u64(7);
    let pool = uniform(16, &mut rng);
    let a = duplicated(200, &pool, &mut rng);
    let b = uniform(200, &mut rng);
    let r1 = auction_cpu(&a, &b, AuctionParams::default());
    let r2 = auction_cpu(&a, &b, AuctionParams::default());
    assert_eq!(r1, r2);
}

/// Timings and gaps at n = 1024, 2048, 4096 (release; `--ignored --nocapture`).
#[test]
#[ignore]
fn measure() {
    let mut rng = StdRng::seed_from_u64(42);
    let settings = [
        ("default", AuctionParams::default()),
        ("fast", AuctionParams::fast()),
        ("exhaustive", AuctionParams::exhaustive()),
    ];
    for &n in &[1024usize, 2048, 4096] {
        let centers = uniform(4, &mut rng);
        let pa = uniform(n / 8, &mut rng);
        let pb = uniform(n / 8, &mut rng);
        let cases: Vec<(&str, Cloud, Cloud)> = vec![
            ("uniform", uniform(n, &mut rng), uniform(n, &mut rng)),
            ("clustered", clustered(n, &centers, 0.01, &mut rng), clustered(n, &centers, 0.01, &mut rng)),
            ("duplicated", duplicated(n, &pa, &mut rng), duplicated(n, &pb, &mut rng)),
        ];
        for (name, a, b) in &cases {
            let t = Instant::now();
            let (_, opt) = exact_assignment(a, b);
            let te = t.elapsed().as_secs_f64();
            println!("n={n} {name}: exact {te:.2} s, opt {opt:.4}");
            for (pname, p) in &settings {
                let t = Instant::now();
                let (r, st) = auction_cpu_with_stats(a, b, *p);
                let ta = t.elapsed().as_secs_f64();
                let full_scans: f64 = st.phase_bids.iter().sum::<u64>() as f64 / n as f64;
                println!(
                    "  auction {pname}: {ta:.3} s, gap {:.4}% (bound {:.2}%), rounds {} \
                     per-phase {:?}, bids/n {:.1}, converged {}, repaired {}",
                    100.0 * (r.cost - opt) / opt,
                    100.0 * n as f64 * p.eps_final as f64 / opt,
                    r.rounds,
                    st.phase_rounds,
                    full_scans,
                    r.converged,
                    st.fallback_assigned
                );
            }
        }
    }
}

/// The host completion (f32 search) from nothing assigned and zero prices is the plain
/// shortest-augmenting-path solver, so it must reach the optimum (up to f32 rounding of
/// the path costs); and from a capped auction's state it must give a bijection as good as
/// the f64 search it replaced. Tolerances: 1e-5 relative to the optimum from scratch,
/// 1e-4 between the two completions.
#[test]
fn host_completion_f32_is_exact_from_scratch_and_matches_f64() {
    use logan_engine::ops::emd::exact::{complete_assignment_f32, complete_assignment_f64};
    let mut rng = StdRng::seed_from_u64(31);
    for &n in &[1usize, 2, 7, 64, 200] {
        let a = uniform(n, &mut rng);
        let b = uniform(n, &mut rng);
        let (_, opt) = exact_assignment(&a, &b);
        let mut asg = vec![u32::MAX; n];
        assert_eq!(complete_assignment_f32(&a, &b, &mut asg, &vec![0.0; n]), n);
        assert!(is_bijection(&asg, n), "n {n}: not a bijection");
        let cost = auction_cost(&a, &b, &asg);
        assert!((cost - opt).abs() <= 1e-5 * opt.max(1e-9), "n {n}: {cost} against optimum {opt}");
    }
    for cap in [0u32, 2, 10] {
        let a = uniform(300, &mut rng);
        let b = clustered(300, &[[0.2, 0.0, 0.0], [-0.2, 0.1, 0.0]], 0.05, &mut rng);
        let p = AuctionParams { max_rounds: cap, ..AuctionParams::default() };
        // The capped state: the reference's phases without its completion.
        let (s, _) = logan_engine::ops::emd::cpu::run_phases(&a, &b, p, None);
        let (mut x, mut y) = (s.a2b.clone(), s.a2b.clone());
        let free = complete_assignment_f32(&a, &b, &mut x, &s.price);
        assert!(free > 0, "cap {cap}: expected leftovers");
        assert_eq!(complete_assignment_f64(&a, &b, &mut y, &s.price), free);
        assert!(is_bijection(&x, 300) && is_bijection(&y, 300), "cap {cap}");
        let (cx, cy) = (auction_cost(&a, &b, &x), auction_cost(&a, &b, &y));
        assert!((cx - cy).abs() <= 1e-4 * cy, "cap {cap}: f32 {cx} against f64 {cy}");
    }
}

/// The f32 completion gives the same assignment whichever build of it the CPU runs (16
/// lanes with AVX-512F, 8 with AVX2, 4 without; each that this CPU has is compared with
/// the baseline), on clouds with many exactly tied path costs (every point has copies)
/// and on uniform ones, from scratch and from a capped auction.
#[test]
fn host_completion_f32_is_the_same_on_every_cpu() {
    use logan_engine::ops::emd::exact::{
        complete_assignment_f32, complete_assignment_f32_avx2, complete_assignment_f32_baseline,
    };
    let mut rng = StdRng::seed_from_u64(37);
    for &n in &[13usize, 96, 203] {
        let pool = uniform(n.div_ceil(6), &mut rng);
        let dup: Vec<[f32; 3]> = (0..n).map(|i| pool[(i * 7) % pool.len()]).collect();
        let b = uniform(n, &mut rng);
        for (a, b) in [(&dup, &b), (&b, &dup), (&dup, &dup)] {
            for cap in [0u32, 3] {
                let p = AuctionParams { max_rounds: cap, ..AuctionParams::default() };
                let (s, _) = logan_engine::ops::emd::cpu::run_phases(a, b, p, None);
                let (mut x, mut y, mut z) = (s.a2b.clone(), s.a2b.clone(), s.a2b.clone());
                let free = complete_assignment_f32(a, b, &mut x, &s.price);
                assert_eq!(complete_assignment_f32_baseline(a, b, &mut y, &s.price), free);
                assert_eq!(complete_assignment_f32_avx2(a, b, &mut z, &s.price), free);
                assert!(is_bijection(&x, n), "n {n} cap {cap}: not a bijection");
                assert_eq!(x, y, "n {n} cap {cap}: the widest build differs from the baseline");
                assert_eq!(z, y, "n {n} cap {cap}: the AVX2 build differs from the baseline");
            }
        }
    }
}
