//! Batch norm (`nn::BatchNorm`): the training forward and the running statistics
//! against the CPU reference (`nn::batch_norm_cpu`), inference from the running
//! statistics, and the finite-difference gradient check of the training forward. The
//! fused FC + BN + ReLU layer: `bn_layer.rs`.

use kernels_tests::*;
use logan_engine::nn::{batch_norm_cpu, BatchNorm};
use logan_engine::Tensor;

fn batch_norm(c: usize, seed: u64) -> (BatchNorm, Vec<f32>, Vec<f32>) {
    let gamma: Vec<f32> = randn(c, seed).iter().map(|g| 1.0 + 0.5 * g).collect();
    let beta = randn(c, seed + 1);
    let mut bn = BatchNorm::new("bn", c).unwrap();
    bn.gamma = Tensor::param(&gamma, &[c]).unwrap();
    bn.beta = Tensor::param(&beta, &[c]).unwrap();
    (bn, gamma, beta)
}

#[test]
fn batch_norm_train_and_running_stats_match_cpu() {
    let _g = shared();
    for (si, &(r, c)) in [(7, 3), (33, 5), (1, 4), (2, 1), (257, 2)].iter().enumerate() {
        let (bn, gamma, beta) = batch_norm(c, 1100 + si as u64);
        let (eps, m0) = (bn.eps as f64, bn.momentum as f64);
        assert_eq!(bn.eps, 1e-5);
        let mut rm = vec![0f64; c];
        let mut rv = vec![1f64; c];
        for step in 0..2 {
            // Shifted and scaled inputs so the statistics are not trivially 0 / 1.
            let x: Vec<f32> = randn(r * c, 1200 + 10 * si as u64 + step)
                .iter()
                .enumerate()
                .map(|(e, v)| 2.0 * v + (e % c) as f32)
                .collect();
            let y = bn.forward(&tensor(&x, &[r, c]), true).unwrap();
            let (want, mean, var) = batch_norm_cpu(&to64(&x), r, c, &to64(&gamma), &to64(&beta), eps);
            // Tolerance: abs 1e-4 + rel 1e-4 (f32 statistics; with r = 1 the variance is 0
            // and 1/sqrt(eps) amplifies rounding of x - mean, which is exactly 0 here).
            assert_close_f64(&format!("batch norm train [{r},{c}] step {step}"), &values(&y), &want, 1e-4, 1e-4);
            // Running stats: (1 - m) * old + m * batch, the variance unbiased (r / (r - 1)),
            // with m = 1 / min(batches seen, 1 / momentum): plain means over the first batches.
            let m = 1.0 / ((step + 1) as f64).min(1.0 / m0);
            let unbiased = r as f64 / (r.max(2) - 1) as f64;
            for j in 0..c {
                rm[j] = (1.0 - m) * rm[j] + m * mean[j];
                rv[j] = (1.0 - m) * rv[j] + m * var[j] * unbiased;
            }
            // Tolerance: abs 1e-6 + rel 1e-5.
            assert_close_f64(
                &format!("running mean [{r},{c}] step {step}"),
                &values(&bn.running_mean),
                &rm,
                1e-6,
                1e-5,
            );
            assert_close_f64(&format!("running var [{r},{c}] step {step}"), &values(&bn.running_var), &rv, 1e-6, 1e-5);
        }
        // forward_train without update leaves the running stats alone.
        let before = (values(&bn.running_mean), values(&bn.running_var));
        bn.forward_train(&tensor(&randn(r * c, 1300), &[r, c]), false).unwrap();
        assert_eq!((values(&bn.running_mean), values(&bn.running_var)), before, "no update");
        // Inference mode: the running statistics.
        let x = randn(r * c, 1400 + si as u64);
        let y = values(&bn.forward(&tensor(&x, &[r, c]), false).unwrap());
        let want: Vec<f64> = (0..r * c)
            .map(|e| {
                let j = e % c;
                (x[e] as f64 - rm[j]) / (rv[j] + eps).sqrt() * gamma[j] as f64 + beta[j] as f64
            })
            .collect();
        // Tolerance: abs 1e-5 + rel 1e-5.
        assert_close_f64(&format!("batch norm eval [{r},{c}]"), &y, &want, 1e-5, 1e-5);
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
fn grad_batch_norm_train() {
    let (r, c) = (6, 3);
    let x: Vec<f32> = randn(r * c, 140).iter().enumerate().map(|(e, v)| 2.0 * v + (e % c) as f32).collect();
    let gamma: Vec<f32> = randn(c, 141).iter().map(|g| 1.0 + 0.5 * g).collect();
    let beta = randn(c, 142);
    check_gradient_data(
        "batch norm (train)",
        &[vec![r, c], vec![c], vec![c]],
        &[x, gamma, beta],
        143,
        &|p| {
            let mut bn = BatchNorm::new("bn", c)?;
            bn.gamma = p[1].clone();
            bn.beta = p[2].clone();
            bn.forward(&p[0], true)
        },
        &|p| batch_norm_cpu(&p[0], r, c, &p[1], &p[2], 1e-5).0,
        1e-4,
        ABS,
        REL,
    );
}
