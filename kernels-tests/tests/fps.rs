//! Farthest-point sampling: exact agreement with the CPU reference (ties included).

use kernels_tests::*;
use logan_engine::ops::fps::{farthest_point_sample, farthest_point_sample_with, fps_cpu};
use logan_engine::Tensor;
use rand::Rng;

/// Uniform points in [-1, 1]^3 with `dups` of them copied from earlier points.
fn cloud(b: usize, n: usize, dups: usize, seed: u64) -> Vec<f32> {
    let mut x = randn(b * n * 3, seed);
    let mut r = rng(seed + 7);
    for bb in 0..b {
        for _ in 0..dups {
            let (src, dst) = (r.random_range(0..n), r.random_range(0..n));
            for d in 0..3 {
                x[(bb * n + dst) * 3 + d] = x[(bb * n + src) * 3 + d];
            }
        }
    }
    x
}

fn check(x: &[f32], b: usize, n: usize, m: usize, what: &str) {
    let t = Tensor::from_f32(x, &[b, n, 3]).unwrap();
    let want = fps_cpu(x, b, n, m);
    let got = farthest_point_sample(&t, m).unwrap();
    assert_eq!(got.shape(), &[b, m]);
    assert_eq!(got.to_vec_u32().unwrap(), want, "{what}: B {b} N {n} m {m}");
    if n <= 1000 {
        // Both kernels, in one dispatch and split into dispatches of 7 steps.
        for global in [false, true] {
            for steps in [None, Some(7)] {
                let g = farthest_point_sample_with(&t, m, global, steps).unwrap();
                assert_eq!(
                    g.to_vec_u32().unwrap(),
                    want,
                    "{what} (global {global}, steps {steps:?}): B {b} N {n} m {m}"
                );
            }
        }
    }
}

#[test]
fn matches_cpu_on_random_clouds() {
    device();
    for &(n, m) in &[(300, 1), (300, 64), (300, 300), (1000, 1), (1000, 128), (256, 256), (5, 5)] {
        check(&cloud(3, n, 0, n as u64 + m as u64), 3, n, m, "random");
    }
}

#[test]
fn matches_cpu_with_duplicates_and_ties() {
    device();
    // Many exact copies: once every distinct position is taken the rest are ties at 0.
    check(&cloud(3, 300, 250, 11), 3, 300, 300, "duplicates");
    check(&cloud(3, 1000, 600, 12), 3, 1000, 200, "duplicates");
    // Integer lattice: many equal distances at every step.
    let mut r = rng(5);
    let lattice: Vec<f32> = (0..3 * 300 * 3).map(|_| r.random_range(-2i32..=2) as f32 * 0.25).collect();
    check(&lattice, 3, 300, 150, "lattice");
    // All points identical: 0, then 0 again (lowest index among all-zero distances).
    let same = vec![0.5f32; 2 * 300 * 3];
    check(&same, 2, 300, 20, "identical points");
    let t = Tensor::from_f32(&same, &[2, 300, 3]).unwrap();
    assert!(farthest_point_sample(&t, 3).unwrap().to_vec_u32().unwrap().iter().all(|&i| i == 0));
}

#[test]
fn large_clouds_and_long_loops() {
    device();
    // N > 4,096 points per cloud takes the scratch-buffer kernel everywhere.
    check(&cloud(1, 5000, 100, 21), 1, 5000, 40, "large");
    // 2,048 samples of 2,048 points: ~80,000 loop trips per invocation, past llvmpipe's
    // 65,535, so on lavapipe the loop is split over dispatches (in one dispatch every
    // sample after the limit came out wrong).
    check(&cloud(1, 2048, 0, 22), 1, 2048, 2048, "long loop");
}

#[test]
fn starts_at_zero_and_picks_the_farthest() {
    device();
    let x = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 5.0, 0.0, 0.0, 2.0, 0.0, 0.0f32];
    let t = Tensor::from_f32(&x, &[1, 4, 3]).unwrap();
    // 0; then 2 (squared distance 25); then 3 (min over {0, 2}: 4) over 1 (min 1).
    assert_eq!(farthest_point_sample(&t, 3).unwrap().to_vec_u32().unwrap(), vec![0, 2, 3]);
}

#[test]
fn rejects_bad_sizes() {
    device();
    let t = Tensor::from_f32(&randn(2 * 10 * 3, 1), &[2, 10, 3]).unwrap();
    assert!(farthest_point_sample(&t, 11).is_err());
    assert_eq!(farthest_point_sample(&t, 0).unwrap().shape(), &[2, 0]);
    let empty = Tensor::from_f32(&[], &[2, 0, 3]).unwrap();
    assert!(farthest_point_sample(&empty, 1).is_err());
    let bad = Tensor::from_f32(&randn(20, 1), &[2, 10]).unwrap();
    assert!(farthest_point_sample(&bad, 1).is_err());
}
