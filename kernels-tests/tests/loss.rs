//! Losses and norms (`ops::loss`): L1, MSE and row norms against f64 CPU values, the row
//! norm's gradient at a zero row, then finite-difference gradient checks.

use kernels_tests::*;
use logan_engine::ops::loss::row_norm_cpu;
use logan_engine::{ops, Tensor};

#[test]
fn l1_mse_and_row_norm_match_cpu() {
    let _g = shared();
    for (si, &(r, c)) in [(1, 1), (3, 7), (257, 3), (2, 300)].iter().enumerate() {
        let a = randn(r * c, 1700 + si as u64);
        let b = randn(r * c, 1800 + si as u64);
        let (at, bt) = (tensor(&a, &[r, c]), tensor(&b, &[r, c]));
        let n = (r * c) as f64;
        let l1: f64 = a.iter().zip(&b).map(|(&x, &y)| (x as f64 - y as f64).abs()).sum::<f64>() / n;
        let mse: f64 = a.iter().zip(&b).map(|(&x, &y)| (x as f64 - y as f64).powi(2)).sum::<f64>() / n;
        // Tolerance: abs 1e-6 + rel 1e-5.
        assert_close_f64(&format!("l1_loss [{r},{c}]"), &values(&ops::l1_loss(&at, &bt).unwrap()), &[l1], 1e-6, 1e-5);
        assert_close_f64(
            &format!("mse_loss [{r},{c}]"),
            &values(&ops::mse_loss(&at, &bt).unwrap()),
            &[mse],
            1e-6,
            1e-5,
        );
        // row_norm with the first row zeroed.
        let mut x = a.clone();
        x[..c].fill(0.0);
        let norms = row_norm_cpu(&to64(&x), r, c);
        let xp = Tensor::param(&x, &[r, c]).unwrap();
        let nt = ops::row_norm(&xp).unwrap();
        assert_eq!(nt.shape(), &[r]);
        // Tolerance: abs 1e-6 + rel 1e-5.
        assert_close_f64(&format!("row_norm [{r},{c}]"), &values(&nt), &norms, 1e-6, 1e-5);
        // Its gradient x / ||x|| is 0 (not NaN) on the zero row.
        let g = values(&logan_engine::grad(&ops::sum_all(&nt).unwrap(), &[&xp], false).unwrap()[0]);
        let want: Vec<f64> =
            (0..r * c).map(|e| if norms[e / c] == 0.0 { 0.0 } else { x[e] as f64 / norms[e / c] }).collect();
        assert_close_f64(&format!("row_norm grad [{r},{c}]"), &g, &want, 1e-6, 1e-5);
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
fn grad_l1_and_mse_loss() {
    let n = 12;
    let a = randn(n, 150);
    // b = a + noise at least 0.05 from 0: |a - b| has no kink within the FD step.
    let b: Vec<f32> = a.iter().zip(kinkless(n, 151)).map(|(x, d)| x + d).collect();
    check_gradient_data(
        "l1_loss",
        &[vec![3, 4], vec![3, 4]],
        &[a.clone(), b.clone()],
        152,
        &|p| ops::l1_loss(&p[0], &p[1]),
        &|p| vec![p[0].iter().zip(&p[1]).map(|(x, y)| (x - y).abs()).sum::<f64>() / n as f64],
        1e-4,
        ABS,
        REL,
    );
    check_gradient_data(
        "mse_loss",
        &[vec![3, 4], vec![3, 4]],
        &[a, b],
        153,
        &|p| ops::mse_loss(&p[0], &p[1]),
        &|p| vec![p[0].iter().zip(&p[1]).map(|(x, y)| (x - y).powi(2)).sum::<f64>() / n as f64],
        1e-4,
        ABS,
        REL,
    );
}

#[test]
fn grad_row_norm() {
    let (r, c) = (4, 3);
    check_gradient("row_norm", &[vec![r, c]], 160, &|p| ops::row_norm(&p[0]), &|x| row_norm_cpu(&x[0], r, c), ABS, REL);
}
