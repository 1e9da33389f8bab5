//! Matrix products (`ops::matmul`, shaders/matmul.wgsl): every transpose and `linear`
//! (bias, ReLU) against the CPU reference at small and awkward sizes, then
//! finite-difference gradient checks. The tuned tiles and plans: `matmul_tuned.rs`.

use kernels_tests::*;
use logan_engine::ops;
use logan_engine::ops::matmul::matmul_cpu;

/// Tolerance for a length-k dot product of values in [-1, 1] in f32 against f64:
/// abs 1e-6 + 1e-7 * k, rel 1e-6.
fn dot_tol(k: usize) -> (f32, f32) {
    (1e-6 + 1e-7 * k as f32, 1e-6)
}

#[test]
fn matmul_all_transposes_match_cpu() {
    let _g = shared();
    let shapes =
        [(1, 1, 1), (3, 7, 5), (33, 3, 257), (1, 300, 7), (37, 33, 3), (65, 2, 31), (5, 4, 0), (0, 4, 3), (4, 0, 3)];
    for (si, &(m, n, k)) in shapes.iter().enumerate() {
        let a = randn(m * k, 300 + si as u64);
        let b = randn(k * n, 400 + si as u64);
        for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
            let ashape = if ta { [k, m] } else { [m, k] };
            let bshape = if tb { [n, k] } else { [k, n] };
            let c = ops::matmul(&tensor(&a, &ashape), &tensor(&b, &bshape), ta, tb).unwrap();
            assert_eq!(c.shape(), &[m, n]);
            let want = matmul_cpu(&a, &b, None, m, n, k, ta, tb, false);
            let (abs, rel) = dot_tol(k);
            let got = values(&c);
            assert_close(&format!("matmul m={m} n={n} k={k} ta={ta} tb={tb}"), &got, &want, abs, rel);
            if k == 0 {
                assert!(got.iter().all(|&e| e == 0.0), "K = 0 gives zeros");
            }
        }
    }
}

#[test]
fn linear_with_bias_and_relu_matches_cpu() {
    let _g = shared();
    for (si, &(m, n, k)) in [(1, 1, 1), (3, 7, 5), (33, 3, 257), (6, 300, 4), (7, 5, 0)].iter().enumerate() {
        let x = randn(m * k, 500 + si as u64);
        let w = randn(k * n, 600 + si as u64);
        let b = randn(n, 700 + si as u64);
        for relu in [false, true] {
            let y = ops::linear(&tensor(&x, &[m, k]), &tensor(&w, &[k, n]), &tensor(&b, &[n]), relu).unwrap();
            let want = matmul_cpu(&x, &w, Some(&b), m, n, k, false, false, relu);
            let (abs, rel) = dot_tol(k);
            let got = values(&y);
            assert_close(&format!("linear m={m} n={n} k={k} relu={relu}"), &got, &want, abs, rel);
            if k == 0 {
                // K = 0: the bias alone (through the ReLU when asked).
                let bias: Vec<f32> = (0..m * n).map(|e| if relu { b[e % n].max(0.0) } else { b[e % n] }).collect();
                assert_eq!(got, bias, "linear K = 0 is the bias");
            }
        }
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
fn grad_matmul_all_transposes() {
    let (m, n, k) = (3, 4, 5);
    for (c, (ta, tb)) in [(false, false), (true, false), (false, true), (true, true)].into_iter().enumerate() {
        let sa = if ta { vec![k, m] } else { vec![m, k] };
        let sb = if tb { vec![n, k] } else { vec![k, n] };
        check_gradient(
            &format!("matmul ta={ta} tb={tb}"),
            &[sa, sb],
            100 + 2 * c as u64,
            &|p| ops::matmul(&p[0], &p[1], ta, tb),
            &|x| matmul_cpu(&x[0], &x[1], None, m, n, k, ta, tb, false),
            ABS,
            REL,
        );
    }
}

#[test]
fn grad_linear_with_and_without_relu() {
    let (m, n, k) = (4, 3, 5);
    let x = randn(m * k, 110);
    let w = randn(k * n, 111);
    let b = randn(n, 112);
    // The ReLU's inputs (x w + b) must be away from 0 for FD: checked here.
    let z = matmul_cpu(&to64(&x), &to64(&w), None, m, n, k, false, false, false);
    let margin = z.iter().enumerate().map(|(e, v)| (v + b[e % n] as f64).abs()).fold(f64::INFINITY, f64::min);
    assert!(margin > 1e-2, "pre-activation within {margin} of 0: pick another seed");
    for relu in [false, true] {
        check_gradient_data(
            &format!("linear relu={relu}"),
            &[vec![m, k], vec![k, n], vec![n]],
            &[x.clone(), w.clone(), b.clone()],
            113,
            &|p| ops::linear(&p[0], &p[1], &p[2], relu),
            &|p| matmul_cpu(&p[0], &p[1], Some(&p[2]), m, n, k, false, false, relu),
            1e-4,
            ABS,
            REL,
        );
    }
}
