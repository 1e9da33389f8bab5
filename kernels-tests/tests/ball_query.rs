//! Ball query: exact agreement with the CPU reference, padding rules, and a boundary
//! test that would catch a driver computing the squared distance with other roundings.

use kernels_tests::*;
use logan_engine::device::loop_trip_limit;
use logan_engine::ops::ball_query::{ball_query, ball_query_cpu};
use logan_engine::ops::cloud::sq_dist;
use logan_engine::ops::fps::fps_cpu;
use logan_engine::{EngineError, Tensor};
use rand::Rng;

fn run(xyz: &[f32], cen: &[f32], b: usize, n: usize, m: usize, r: f32, k: usize) -> Vec<u32> {
    let x = Tensor::from_f32(xyz, &[b, n, 3]).unwrap();
    let c = Tensor::from_f32(cen, &[b, m, 3]).unwrap();
    let out = ball_query(&x, &c, r, k).unwrap();
    assert_eq!(out.shape(), &[b, m, k]);
    out.to_vec_u32().unwrap()
}

#[test]
fn matches_cpu_with_fps_centroids() {
    device();
    let (b, n, m) = (3, 300, 40);
    let xyz: Vec<f32> = randn(b * n * 3, 3).iter().map(|v| v * 0.5).collect();
    let fi = fps_cpu(&xyz, b, n, m);
    let mut cen = Vec::new();
    for bb in 0..b {
        for &i in &fi[bb * m..(bb + 1) * m] {
            cen.extend_from_slice(&xyz[(bb * n + i as usize) * 3..(bb * n + i as usize) * 3 + 3]);
        }
    }
    for &(r, k) in &[(0.1f32, 8), (0.2, 16), (0.3, 64), (0.5, 1), (2.0, 32)] {
        let want = ball_query_cpu(&xyz, &cen, b, n, m, r, k);
        assert_eq!(run(&xyz, &cen, b, n, m, r, k), want, "r {r} k {k}");
        // Every ball contains its centroid (a cloud point), so slot 0 is a real hit.
        for c in 0..b * m {
            let row = &want[c * k..(c + 1) * k];
            assert!(row.windows(2).all(|w| w[0] < w[1] || w[1] == row[0]), "index order / padding: {row:?}");
        }
    }
}

#[test]
fn pads_short_and_empty_balls() {
    device();
    // Points 0..3 on a line at x = 0, 1, 2, 3. Centroid 0 at x = 1.2, r = 1: hits 1 and 2,
    // padded with 1. Centroid 1 far away: no hit, padded with 0.
    let xyz = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 2.0, 0.0, 0.0, 3.0, 0.0, 0.0f32];
    let cen = [1.2, 0.0, 0.0, 10.0, 0.0, 0.0, 1.0, 0.0, 0.0f32];
    let got = run(&xyz, &cen, 1, 4, 3, 1.0, 4);
    // Centroid 2 at x = 1: points 0 and 2 are at squared distance exactly 1 = r^2: excluded.
    assert_eq!(got, vec![1, 2, 1, 1, 0, 0, 0, 0, 1, 1, 1, 1]);
    assert_eq!(got, ball_query_cpu(&xyz, &cen, 1, 4, 3, 1.0, 4));
}

/// Points on a sphere of radius s around the centroid: their squared distances all sit
/// within a few ulps of r^2 = s * s, so inclusion depends on the last rounding.
#[test]
fn boundary_roundings_agree() {
    device();
    let mut r = rng(9);
    let (n, s) = (1024, 0.3f32);
    let c = [0.1f32, -0.2, 0.05];
    let mut xyz = Vec::new();
    for _ in 0..n {
        let (u, v, w) = (r.random_range(-1.0f32..1.0), r.random_range(-1.0f32..1.0), r.random_range(-1.0f32..1.0));
        let len = (u * u + v * v + w * w).sqrt().max(1e-3);
        xyz.extend_from_slice(&[c[0] + s * u / len, c[1] + s * v / len, c[2] + s * w / len]);
    }
    let want = ball_query_cpu(&xyz, &c, 1, n, 1, s, n);
    let got = run(&xyz, &c, 1, n, 1, s, n);
    assert_eq!(got, want);
    // The test means something: a driver contracting the products into fmas would put
    // some of these points on the other side of the boundary.
    let r2 = s * s;
    let differ = (0..n)
        .filter(|&j| {
            let p = &xyz[j * 3..j * 3 + 3];
            let (dx, dy, dz) = (p[0] - c[0], p[1] - c[1], p[2] - c[2]);
            (dz.mul_add(dz, dy.mul_add(dy, dx * dx)) < r2) != (sq_dist(p, &c) < r2)
        })
        .count();
    assert!(differ > 0, "no point separates the fused from the unfused formula");
    eprintln!("boundary: {differ} of {n} points would flip under fma contraction");
}

#[test]
fn zero_k_and_shape_errors() {
    device();
    let xyz = randn(2 * 10 * 3, 1);
    let cen = randn(2 * 4 * 3, 2);
    assert!(run(&xyz, &cen, 2, 10, 4, 0.5, 0).is_empty());
    let x = Tensor::from_f32(&xyz, &[2, 10, 3]).unwrap();
    let c1 = Tensor::from_f32(&cen[..12], &[1, 4, 3]).unwrap();
    assert!(ball_query(&x, &c1, 0.5, 4).is_err());
    // Past the adapter's loop limit: an error naming the trips, not a silently short scan.
    if let Some(limit) = loop_trip_limit().unwrap() {
        let n = limit as usize;
        let big = Tensor::from_f32(&vec![0.0; n * 3], &[1, n, 3]).unwrap();
        let c = Tensor::from_f32(&[0.0; 3], &[1, 1, 3]).unwrap();
        match ball_query(&big, &c, 0.5, 4) {
            Err(EngineError::LoopLimit { op, trips, limit: l }) => {
                assert_eq!((op.as_str(), trips, l), ("ball_query", n as u64 + 4, limit))
            }
            other => panic!("expected a loop-limit error, got {other:?}"),
        }
    }
}
