//! Reductions over the middle axis and their companions (`ops::reduce`,
//! shaders/reduce.wgsl): sums and means, expand / repeat, argmax and max, gather and
//! scatter along the middle axis. Values against the CPU references at small and awkward
//! sizes, then finite-difference gradient checks.

use kernels_tests::*;
use logan_engine::ops::reduce::{
    argmax_mid, expand_mid_cpu, gather_mid, gather_mid_cpu, max_mid_cpu, scatter_mid, scatter_mid_cpu, sum_mid_cpu,
};
use logan_engine::{ops, EngineError, Tensor};
use rand::Rng;

/// Tolerance for a sum of k values in [-1, 1] accumulated in f32 against f64:
/// abs 1e-6 + 2e-7 * k, rel 1e-6.
fn sum_tol(k: usize) -> (f32, f32) {
    (1e-6 + 2e-7 * k as f32, 1e-6)
}

#[test]
fn sum_mid_matches_cpu_including_chunked_and_empty() {
    let _g = shared();
    // (a, k, i): single pass, the chunked two-pass path (a*i < 16384 and k > 64, incl.
    // [1, 5000, 3] which takes three passes), wide outputs (a*i >= 16384, one pass with
    // a long k), and K = 0 (zeros).
    let shapes = [
        (1, 1, 1),
        (3, 7, 5),
        (1, 64, 1),
        (1, 65, 1),
        (2, 257, 3),
        (1, 5000, 3),
        (7, 300, 1),
        (1, 33, 16384),
        (4, 0, 3),
        (0, 5, 3),
        (3, 5, 0),
    ];
    for (si, &(a, k, i)) in shapes.iter().enumerate() {
        let x = randn(a * k * i, 60 + si as u64);
        let xt = tensor(&x, &[a * k * i]);
        let got = ops::sum_mid(&xt, a, k, i).unwrap();
        assert_eq!(got.shape(), &[a, i], "sum_mid [{a},{k},{i}] shape");
        let got = values(&got);
        let (abs, rel) = sum_tol(k);
        assert_close(&format!("sum_mid [{a},{k},{i}]"), &got, &sum_mid_cpu(&x, a, k, i), abs, rel);
        // The summation order is fixed: a second run is bit-identical.
        assert_eq!(got, values(&ops::sum_mid(&xt, a, k, i).unwrap()), "sum_mid [{a},{k},{i}] deterministic");
        if k == 0 {
            assert!(got.iter().all(|&s| s == 0.0), "K = 0 sums to zeros");
        }
    }
}

#[test]
fn sum_rows_cols_all_and_means_match_cpu() {
    let _g = shared();
    for (si, &(r, c)) in [(1, 1), (3, 7), (257, 3), (5000, 1), (1, 5000), (33, 300), (0, 4), (4, 0)].iter().enumerate()
    {
        let x = randn(r * c, 80 + si as u64);
        let xt = tensor(&x, &[r, c]);
        let rows_want = sum_mid_cpu(&x, 1, r, c);
        let cols_want = sum_mid_cpu(&x, r, c, 1);
        let all_want: f64 = x.iter().map(|&e| e as f64).sum();
        let (ar, rr) = sum_tol(r);
        let (ac, rc) = sum_tol(c);
        let (aa, ra) = sum_tol(r * c);
        let sr = ops::sum_rows(&xt).unwrap();
        assert_eq!(sr.shape(), &[c]);
        assert_close(&format!("sum_rows [{r},{c}]"), &values(&sr), &rows_want, ar, rr);
        let sc = ops::sum_cols(&xt).unwrap();
        assert_eq!(sc.shape(), &[r]);
        assert_close(&format!("sum_cols [{r},{c}]"), &values(&sc), &cols_want, ac, rc);
        let sa = ops::sum_all(&xt).unwrap();
        assert_eq!(sa.shape(), &[1]);
        assert_close(&format!("sum_all [{r},{c}]"), &values(&sa), &[all_want as f32], aa, ra);
        if r > 0 && c > 0 {
            let mr: Vec<f32> = rows_want.iter().map(|s| s / r as f32).collect();
            assert_close(&format!("mean_rows [{r},{c}]"), &values(&ops::mean_rows(&xt).unwrap()), &mr, ar, rr);
            let ma = (all_want / (r * c) as f64) as f32;
            assert_close(&format!("mean_all [{r},{c}]"), &values(&ops::mean_all(&xt).unwrap()), &[ma], aa, ra);
        }
    }
}

#[test]
fn expand_mid_and_repeat_rows_match_cpu() {
    let _g = shared();
    for (si, &(a, k, i)) in [(1, 1, 1), (3, 7, 5), (2, 257, 3), (1, 300, 1), (33, 3, 1), (2, 0, 3)].iter().enumerate() {
        let x = randn(a * i, 90 + si as u64);
        let got = ops::expand_mid(&tensor(&x, &[a, i]), a, k, i).unwrap();
        assert_eq!(got.shape(), &[a, k, i]);
        let want = expand_mid_cpu(&x, a, k, i);
        // Tolerance: exact (a copy).
        assert_eq!(values(&got), want, "expand_mid [{a},{k},{i}]");
    }
    let row = randn(7, 5);
    let got = ops::repeat_rows(&tensor(&row, &[7]), 33).unwrap();
    assert_eq!(got.shape(), &[33, 7]);
    assert_eq!(values(&got), row.repeat(33), "repeat_rows");
}

#[test]
fn argmax_and_max_mid_pick_the_first_maximum() {
    let _g = shared();
    let mut r = rng(7);
    for &(a, k, i) in &[(1, 1, 1), (3, 7, 5), (2, 257, 3), (1, 300, 1), (5, 33, 7)] {
        // Values from {0, 1, 2, 3}: ties for the maximum are everywhere.
        let x: Vec<f32> = (0..a * k * i).map(|_| r.random_range(0..4) as f32).collect();
        let xt = tensor(&x, &[a * k * i]);
        let (want_v, want_i) = max_mid_cpu(&x, a, k, i);
        // Tolerance: exact.
        assert_eq!(argmax_mid(&xt, a, k, i).unwrap().to_vec_u32().unwrap(), want_i, "argmax [{a},{k},{i}]");
        let (vals, idx) = ops::max_mid(&xt, a, k, i).unwrap();
        assert_eq!(values(&vals), want_v, "max_mid values [{a},{k},{i}]");
        assert_eq!(idx.to_vec_u32().unwrap(), want_i, "max_mid idx [{a},{k},{i}]");
    }
    // All equal: index 0 everywhere; negative values.
    let x = vec![-2.0f32; 3 * 9 * 2];
    assert_eq!(argmax_mid(&tensor(&x, &[54]), 3, 9, 2).unwrap().to_vec_u32().unwrap(), vec![0; 6]);
    // An empty axis has no maximum: an error, not a panic.
    assert!(matches!(argmax_mid(&tensor(&[], &[0]), 2, 0, 3), Err(EngineError::Shape { .. })));
}

#[test]
fn gather_and_scatter_mid_match_cpu() {
    let _g = shared();
    let mut r = rng(8);
    for (si, &(a, k, i)) in [(1, 1, 1), (3, 7, 5), (2, 257, 3), (1, 300, 1), (33, 2, 9)].iter().enumerate() {
        let x = randn(a * k * i, 100 + si as u64);
        let idx: Vec<u32> = (0..a * i).map(|_| r.random_range(0..k as u32)).collect();
        let it = Tensor::from_u32(&idx, &[a, i]).unwrap();
        let g = gather_mid(&tensor(&x, &[a, k, i]), &it, a, k, i).unwrap();
        assert_eq!(g.shape(), &[a, i]);
        let want = gather_mid_cpu(&x, &idx, a, k, i);
        // Tolerance: exact (copies).
        assert_eq!(values(&g), want, "gather_mid [{a},{k},{i}]");
        let y = randn(a * i, 200 + si as u64);
        let s = scatter_mid(&tensor(&y, &[a, i]), &it, a, k, i).unwrap();
        assert_eq!(s.shape(), &[a, k, i]);
        let want = scatter_mid_cpu(&y, &idx, a, k, i);
        assert_eq!(values(&s), want, "scatter_mid [{a},{k},{i}]");
    }
}

// ---------------------------------------------------------------------------------
// Gradients: GPU autodiff against central differences (h = 1e-4) of the f64 CPU
// reference, the output contracted with random weights. Unless stated otherwise the
// tolerance is abs 1e-4 + rel 1e-3 (f32 GPU arithmetic against an f64 reference whose
// truncation error is O(h^2) ~ 1e-8). Ops with kinks (relu, abs, max) get inputs at
// least 0.05 away from them, so no difference straddles one.

const ABS: f64 = 1e-4;
const REL: f64 = 1e-3;

#[test]
fn grad_sum_mid_rows_cols_all_means() {
    for (n, &(a, k, i)) in [(2, 3, 4), (1, 130, 2), (3, 1, 2)].iter().enumerate() {
        check_gradient(
            &format!("sum_mid [{a},{k},{i}]"),
            &[vec![a * k * i]],
            80 + n as u64,
            &|p| ops::sum_mid(&p[0], a, k, i),
            &|x| sum_mid_cpu(&x[0], a, k, i),
            ABS,
            REL,
        );
    }
    let (r, c) = (3, 5);
    check_gradient(
        "sum_rows",
        &[vec![r, c]],
        84,
        &|p| ops::sum_rows(&p[0]),
        &|x| sum_mid_cpu(&x[0], 1, r, c),
        ABS,
        REL,
    );
    check_gradient(
        "sum_cols",
        &[vec![r, c]],
        85,
        &|p| ops::sum_cols(&p[0]),
        &|x| sum_mid_cpu(&x[0], r, c, 1),
        ABS,
        REL,
    );
    check_gradient("sum_all", &[vec![r, c]], 86, &|p| ops::sum_all(&p[0]), &|x| vec![x[0].iter().sum()], ABS, REL);
    check_gradient(
        "mean_rows",
        &[vec![r, c]],
        87,
        &|p| ops::mean_rows(&p[0]),
        &|x| map64(&sum_mid_cpu(&x[0], 1, r, c), |s| s / r as f64),
        ABS,
        REL,
    );
    check_gradient(
        "mean_all",
        &[vec![r, c]],
        88,
        &|p| ops::mean_all(&p[0]),
        &|x| vec![x[0].iter().sum::<f64>() / (r * c) as f64],
        ABS,
        REL,
    );
}

#[test]
fn grad_expand_mid_and_repeat_rows() {
    let (a, k, i) = (2, 3, 4);
    check_gradient(
        "expand_mid",
        &[vec![a, i]],
        90,
        &|p| ops::expand_mid(&p[0], a, k, i),
        &|x| expand_mid_cpu(&x[0], a, k, i),
        ABS,
        REL,
    );
    check_gradient("repeat_rows", &[vec![5]], 91, &|p| ops::repeat_rows(&p[0], 3), &|x| x[0].repeat(3), ABS, REL);
}

#[test]
fn grad_max_mid_values() {
    let (a, k, i) = (2, 5, 3);
    // Distinct values at least 0.01 apart, shuffled: no tie within the FD step.
    let mut r = rng(92);
    let mut vals: Vec<f32> = (0..a * k * i).map(|e| e as f32 * 0.01 - 0.15).collect();
    for e in (1..vals.len()).rev() {
        vals.swap(e, r.random_range(0..=e));
    }
    check_gradient_data(
        "max_mid",
        &[vec![a, k, i]],
        &[vals],
        92,
        &|p| Ok(ops::max_mid(&p[0], a, k, i)?.0),
        &|x| max_mid_cpu(&x[0], a, k, i).0,
        1e-4,
        ABS,
        REL,
    );
}

#[test]
fn grad_gather_and_scatter_mid() {
    let (a, k, i) = (2, 4, 3);
    let mut r = rng(93);
    let idx: Vec<u32> = (0..a * i).map(|_| r.random_range(0..k as u32)).collect();
    let it = Tensor::from_u32(&idx, &[a, i]).unwrap();
    check_gradient(
        "gather_mid",
        &[vec![a, k, i]],
        94,
        &|p| gather_mid(&p[0], &it, a, k, i),
        &|x| gather_mid_cpu(&x[0], &idx, a, k, i),
        ABS,
        REL,
    );
    check_gradient(
        "scatter_mid",
        &[vec![a, i]],
        95,
        &|p| scatter_mid(&p[0], &it, a, k, i),
        &|x| scatter_mid_cpu(&x[0], &idx, a, k, i),
        ABS,
        REL,
    );
}
