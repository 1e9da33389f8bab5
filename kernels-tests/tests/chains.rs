//! The fused elementwise chains (`ops::chains`, shaders/chains.wgsl): each against its
//! f64 CPU reference on seeded data, its gradient against central differences of that
//! reference, and its taped (second-order) gradient against the unfused composition's.
//!
//! Tolerances: values abs 1e-5 + rel 1e-4 (f32 sums of up to 32,768 terms against f64);
//! gradients abs 1e-4 + rel 1e-3 (h = 1e-4 on the f64 reference); fused against composed
//! second-order gradients abs 1e-5 + rel 1e-4 (the same f32 arithmetic in another order).

use kernels_tests::*;
use logan_engine::ops::chains::{
    l1_loss, l1_loss_composed, l1_loss_cpu, lerp_rows, lerp_rows_composed, lerp_rows_cpu, norm_penalty,
    norm_penalty_composed, norm_penalty_cpu,
};
use logan_engine::{grad, ops, Result, Tensor};

/// b = a + an offset at least 0.05 from 0 (the L1 loss's kink is at a = b).
fn apart(a: &[f32], seed: u64) -> Vec<f32> {
    a.iter().zip(away_from_zero(&randn(a.len(), seed), 0.05)).map(|(x, d)| x + d).collect()
}

#[test]
fn l1_loss_matches_cpu_and_finite_differences() {
    device();
    for n in [1usize, 7, 64, 65, 128 * 256] {
        let a = randn(n, 10 + n as u64);
        let b = apart(&a, 20 + n as u64);
        let got = l1_loss(&Tensor::from_f32(&a, &[n]).unwrap(), &Tensor::from_f32(&b, &[n]).unwrap()).unwrap();
        assert_close_f64(
            &format!("l1 n={n}"),
            &[got.item().unwrap()],
            &[l1_loss_cpu(&to64(&a), &to64(&b))],
            1e-5,
            1e-4,
        );
    }
    let a = randn(24, 3);
    let b = apart(&a, 4);
    check_gradient_data(
        "l1_loss",
        &[vec![4, 6], vec![4, 6]],
        &[a, b],
        5,
        &|t| l1_loss(&t[0], &t[1]),
        &|x| vec![l1_loss_cpu(&x[0], &x[1])],
        1e-4,
        1e-4,
        1e-3,
    );
}

#[test]
fn norm_penalty_matches_cpu_and_finite_differences() {
    device();
    for (rows, cols) in [(1usize, 1usize), (3, 5), (128, 256)] {
        let x = randn(rows * cols, 30 + rows as u64);
        let got = norm_penalty(&Tensor::from_f32(&x, &[rows, cols]).unwrap()).unwrap();
        let want = norm_penalty_cpu(&to64(&x), cols);
        assert_close_f64(&format!("penalty [{rows}, {cols}]"), &[got.item().unwrap()], &[want], 1e-5, 1e-4);
    }
    check_gradient(
        "norm_penalty",
        &[vec![5, 3]],
        40,
        &|t| norm_penalty(&t[0]),
        &|x| vec![norm_penalty_cpu(&x[0], 3)],
        1e-4,
        1e-3,
    );
    // A zero row: its norm has no derivative, taken as 0 (as row_norm's is).
    let x = Tensor::param(&[0.0, 0.0, 3.0, 4.0], &[2, 2]).unwrap();
    let g = grad(&norm_penalty(&x).unwrap(), &[&x], false).unwrap().remove(0).to_vec_f32().unwrap();
    // d/dx of (|x| - 1)^2 / 2 for the row (3, 4): (|x| - 1) / |x| x = 0.8 (3, 4).
    assert_close("penalty gradient with a zero row", &g, &[0.0, 0.0, 2.4, 3.2], 1e-6, 1e-5);
}

#[test]
fn lerp_rows_matches_cpu_and_finite_differences() {
    device();
    let (rows, cols) = (4, 6);
    let (a, b, al) = (randn(rows * cols, 50), randn(rows * cols, 51), randn(rows, 52));
    let t = |v: &[f32], s: &[usize]| Tensor::from_f32(v, s).unwrap();
    let got = lerp_rows(&t(&a, &[rows, cols]), &t(&b, &[rows, cols]), &t(&al, &[rows])).unwrap();
    let want = lerp_rows_cpu(&to64(&a), &to64(&b), &to64(&al), cols);
    assert_close_f64("lerp_rows", &got.to_vec_f32().unwrap(), &want, 1e-6, 1e-5);
    check_gradient(
        "lerp_rows",
        &[vec![rows, cols], vec![rows, cols], vec![rows]],
        53,
        &|t| lerp_rows(&t[0], &t[1], &t[2]),
        &|x| lerp_rows_cpu(&x[0], &x[1], &x[2], cols),
        1e-4,
        1e-3,
    );
}

/// d/dx <w, d f(x) / dx> for a chain and for its composition.
fn second_order(f: &dyn Fn(&Tensor) -> Result<Tensor>, x: &[f32], shape: &[usize], w: &[f32]) -> Vec<f32> {
    let xt = Tensor::param(x, shape).unwrap();
    let g = grad(&f(&xt).unwrap(), &[&xt], true).unwrap().remove(0);
    let c = ops::sum_all(&ops::mul(&g, &Tensor::from_f32(w, shape).unwrap()).unwrap()).unwrap();
    grad(&c, &[&xt], false).unwrap().remove(0).to_vec_f32().unwrap()
}

#[test]
fn taped_gradients_equal_the_compositions() {
    device();
    let x = randn(15, 60);
    let w = randn(15, 61);
    let fused = second_order(&|t| norm_penalty(t), &x, &[5, 3], &w);
    let composed = second_order(&|t| norm_penalty_composed(t), &x, &[5, 3], &w);
    assert_close("norm_penalty, second order", &fused, &composed, 1e-5, 1e-4);
    assert!(fused.iter().any(|v| v.abs() > 1e-3), "the second-order gradient should not vanish");
    // The L1 loss is piecewise linear: its second derivative is 0 almost everywhere, but
    // the taped gradient must still be a function of the inputs that the tape can
    // differentiate (here with respect to b, through a product with b).
    let a = randn(12, 62);
    let b = apart(&a, 63);
    let bt = Tensor::param(&b, &[12]).unwrap();
    let at = Tensor::from_f32(&a, &[12]).unwrap();
    for (name, f) in [("fused", l1_loss as fn(&Tensor, &Tensor) -> Result<Tensor>), ("composed", l1_loss_composed)] {
        let g = grad(&f(&at, &bt).unwrap(), &[&bt], true).unwrap().remove(0);
        let c = ops::sum_all(&ops::mul(&g, &bt).unwrap()).unwrap();
        let d = grad(&c, &[&bt], false).unwrap().remove(0).to_vec_f32().unwrap();
        // d/db sum(b sign(b - a) / n) = sign(b - a) / n.
        let want: Vec<f32> = a.iter().zip(&b).map(|(x, y)| (y - x).signum() / 12.0).collect();
        assert_close(&format!("l1, second order ({name})"), &d, &want, 1e-6, 1e-5);
    }
    let (p, q, al) = (randn(12, 64), randn(12, 65), randn(4, 66));
    let alt = Tensor::from_f32(&al, &[4]).unwrap();
    let qt = Tensor::from_f32(&q, &[4, 3]).unwrap();
    let fused = second_order(&|t| ops::sum_all(&ops::square(&lerp_rows(t, &qt, &alt)?)?), &p, &[4, 3], &w[..12]);
    let composed =
        second_order(&|t| ops::sum_all(&ops::square(&lerp_rows_composed(t, &qt, &alt)?)?), &p, &[4, 3], &w[..12]);
    assert_close("lerp_rows, second order", &fused, &composed, 1e-5, 1e-4);
}
