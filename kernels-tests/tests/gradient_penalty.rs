//! The WGAN-GP penalty's gradient: the key second-order path of the trainer.
//!
//! Critic F: FC(4 -> 5) -> batch norm (training mode, batch statistics) -> ReLU ->
//! FC(5 -> 1), on a batch of 6 random points xhat. The penalty is
//!
//!   P(W) = mean over samples s of (|| d sum(F(xhat)) / d xhat_s ||_2 - 1)^2,
//!
//! computed on the GPU with `grad(create_graph = true)`, `row_norm`, `affine`, `square`
//! and `mean_all`; then `grad(P, every weight incl. BN gamma / beta)`.
//!
//! The reference is f64 on the CPU: the critic forward and d sum(F) / d xhat by manual
//! backprop (FC2, ReLU mask, the batch-norm backward formula with batch coupling, FC1),
//! itself checked against central differences of the f64 forward; then dP/dW by central
//! differences (h = 1e-5) of the f64 penalty. Batch norm couples the samples, so the
//! gradient of sum(F) with respect to one row depends on every row.
//!
//! The ReLU inputs (batch-norm outputs) are asserted to be at least 0.1 from 0 at the
//! chosen seed (it is 0.15), so neither the FD steps nor f32 rounding cross the kink.

use kernels_tests::*;
use logan_engine::nn::BatchNorm;
use logan_engine::{grad, ops, Tensor};

const B: usize = 6; // batch
const I: usize = 4; // input features
const H: usize = 5; // hidden features
const EPS: f64 = 1e-5f32 as f64; // batch-norm eps: BatchNorm::new's f32 1e-5 (asserted below)
const SEED: u64 = 2038; // every ReLU input >= 0.15 from 0 (13 of 30 active)

/// Parameter order everywhere: w1 [I, H], b1 [H], gamma [H], beta [H], w2 [H, 1], b2 [1].
const NAMES: [&str; 6] = ["w1", "b1", "gamma", "beta", "w2", "b2"];

fn init() -> (Vec<f32>, Vec<Vec<f32>>) {
    let xhat = randn(B * I, SEED);
    let w1: Vec<f32> = randn(I * H, SEED + 1).iter().map(|v| 0.9 * v).collect();
    let b1: Vec<f32> = randn(H, SEED + 2).iter().map(|v| 0.2 * v).collect();
    let gamma: Vec<f32> = randn(H, SEED + 3).iter().map(|v| 1.0 + 0.4 * v).collect();
    let beta: Vec<f32> = randn(H, SEED + 4).iter().map(|v| 0.5 * v).collect();
    let w2 = randn(H, SEED + 5);
    let b2 = randn(1, SEED + 6);
    (xhat, vec![w1, b1, gamma, beta, w2, b2])
}

fn to64(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&e| e as f64).collect()
}

/// The critic in f64: returns (outputs [B], batch-norm outputs = ReLU inputs [B, H]).
fn critic64(p: &[Vec<f64>], x: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let (w1, b1, gamma, beta, w2, b2) = (&p[0], &p[1], &p[2], &p[3], &p[4], &p[5]);
    let mut z = vec![0.0; B * H];
    for s in 0..B {
        for j in 0..H {
            z[s * H + j] = b1[j] + (0..I).map(|k| x[s * I + k] * w1[k * H + j]).sum::<f64>();
        }
    }
    let mut y = vec![0.0; B * H];
    for j in 0..H {
        let mean = (0..B).map(|s| z[s * H + j]).sum::<f64>() / B as f64;
        let var = (0..B).map(|s| (z[s * H + j] - mean).powi(2)).sum::<f64>() / B as f64;
        let inv = 1.0 / (var + EPS).sqrt();
        for s in 0..B {
            y[s * H + j] = (z[s * H + j] - mean) * inv * gamma[j] + beta[j];
        }
    }
    let out = (0..B).map(|s| b2[0] + (0..H).map(|j| y[s * H + j].max(0.0) * w2[j]).sum::<f64>()).collect();
    (out, y)
}

/// d sum(F(x)) / d x [B, I] in f64 by manual backprop through the critic.
fn grad_x64(p: &[Vec<f64>], x: &[f64]) -> Vec<f64> {
    let (w1, b1, gamma, w2) = (&p[0], &p[1], &p[2], &p[4]);
    // Forward again, keeping the normalised values and 1/sqrt(var + eps).
    let mut z = vec![0.0; B * H];
    for s in 0..B {
        for j in 0..H {
            z[s * H + j] = b1[j] + (0..I).map(|k| x[s * I + k] * w1[k * H + j]).sum::<f64>();
        }
    }
    let (_, y) = critic64(p, x);
    let mut dz = vec![0.0; B * H];
    for j in 0..H {
        let mean = (0..B).map(|s| z[s * H + j]).sum::<f64>() / B as f64;
        let var = (0..B).map(|s| (z[s * H + j] - mean).powi(2)).sum::<f64>() / B as f64;
        let inv = 1.0 / (var + EPS).sqrt();
        let xn: Vec<f64> = (0..B).map(|s| (z[s * H + j] - mean) * inv).collect();
        // d sum(F) / d out_s = 1; through FC2 and the ReLU, then gamma.
        let dxn: Vec<f64> = (0..B).map(|s| if y[s * H + j] > 0.0 { w2[j] * gamma[j] } else { 0.0 }).collect();
        let sum_d: f64 = dxn.iter().sum();
        let sum_dx: f64 = dxn.iter().zip(&xn).map(|(d, v)| d * v).sum();
        for s in 0..B {
            // The batch-norm backward (batch statistics): inv / N (N d - sum d - xn sum(d xn)).
            dz[s * H + j] = inv / B as f64 * (B as f64 * dxn[s] - sum_d - xn[s] * sum_dx);
        }
    }
    let mut dx = vec![0.0; B * I];
    for s in 0..B {
        for k in 0..I {
            dx[s * I + k] = (0..H).map(|j| dz[s * H + j] * w1[k * H + j]).sum();
        }
    }
    dx
}

/// The penalty in f64.
fn penalty64(p: &[Vec<f64>], x: &[f64]) -> f64 {
    let g = grad_x64(p, x);
    (0..B).map(|s| ((0..I).map(|k| g[s * I + k].powi(2)).sum::<f64>().sqrt() - 1.0).powi(2)).sum::<f64>() / B as f64
}

/// Gradients with respect to (every parameter, x).
type Grads = (Vec<Vec<f64>>, Vec<f64>);
/// A scalar f64 function of (params, x).
type Scalar = dyn Fn(&[Vec<f64>], &[f64]) -> f64;

/// Central differences of a scalar function of (params, x) in f64.
fn fd(f: &Scalar, p: &[Vec<f64>], x: &[f64], h: f64) -> Grads {
    let mut gp = Vec::new();
    for a in 0..p.len() {
        let mut g = vec![0.0; p[a].len()];
        for i in 0..p[a].len() {
            let (mut pp, mut pm) = (p.to_vec(), p.to_vec());
            pp[a][i] += h;
            pm[a][i] -= h;
            g[i] = (f(&pp, x) - f(&pm, x)) / (2.0 * h);
        }
        gp.push(g);
    }
    let mut gx = vec![0.0; x.len()];
    for i in 0..x.len() {
        let (mut xp, mut xm) = (x.to_vec(), x.to_vec());
        xp[i] += h;
        xm[i] -= h;
        gx[i] = (f(p, &xp) - f(p, &xm)) / (2.0 * h);
    }
    (gp, gx)
}

#[test]
fn cpu_reference_backprop_matches_finite_differences() {
    let (x, p) = init();
    let (x, p): (Vec<f64>, Vec<Vec<f64>>) = (to64(&x), p.iter().map(|v| to64(v)).collect());
    let manual = grad_x64(&p, &x);
    let (_, numeric) = fd(&|p, x| critic64(p, x).0.iter().sum(), &p, &x, 1e-6);
    for (i, (m, n)) in manual.iter().zip(&numeric).enumerate() {
        // Tolerance: 1e-7 absolute (f64 central differences with h = 1e-6).
        assert!((m - n).abs() < 1e-7, "d sum(F) / d x[{i}]: manual {m}, FD {n}");
    }
}

#[test]
fn gradient_penalty_weight_gradients_match_finite_differences() {
    device();
    let (xd, pd) = init();
    let (x64, p64): (Vec<f64>, Vec<Vec<f64>>) = (to64(&xd), pd.iter().map(|v| to64(v)).collect());

    // FD needs the ReLU inputs away from its kink at this seed.
    let (_, y) = critic64(&p64, &x64);
    let margin = y.iter().fold(f64::INFINITY, |m, v| m.min(v.abs()));
    assert!(margin > 1e-1, "a ReLU input is {margin} from 0 at seed {SEED}: pick another seed");
    let active = y.iter().filter(|&&v| v > 0.0).count();
    assert!(active > 0 && active < y.len(), "the ReLU should be partly active ({active} of {})", y.len());

    // GPU: the critic on tracked parameters, xhat a tracked leaf.
    let shapes: [Vec<usize>; 6] = [vec![I, H], vec![H], vec![H], vec![H], vec![H, 1], vec![1]];
    let params: Vec<Tensor> = pd.iter().zip(&shapes).map(|(d, s)| Tensor::param(d, s).unwrap()).collect();
    let xhat = Tensor::param(&xd, &[B, I]).unwrap();
    let mut bn = BatchNorm::new("critic.bn", H).unwrap();
    assert_eq!(bn.eps as f64, EPS);
    bn.gamma = params[2].clone();
    bn.beta = params[3].clone();
    let h1 = ops::linear(&xhat, &params[0], &params[1], false).unwrap();
    let a1 = ops::relu(&bn.forward(&h1, true).unwrap()).unwrap();
    let out = ops::linear(&a1, &params[4], &params[5], false).unwrap();
    let f = ops::sum_all(&out).unwrap();
    let g = grad(&f, &[&xhat], true).unwrap().remove(0);
    assert_eq!(g.shape(), &[B, I]);
    let norms = ops::row_norm(&g).unwrap();
    let p = ops::mean_all(&ops::square(&ops::affine(&norms, 1.0, -1.0).unwrap()).unwrap()).unwrap();
    let mut wrt: Vec<&Tensor> = params.iter().collect();
    wrt.push(&xhat);
    let grads = grad(&p, &wrt, false).unwrap();

    // The forward pieces first: outputs, d sum(F) / d xhat, the penalty.
    // Tolerance: abs 1e-5 + rel 1e-4.
    let (out64, _) = critic64(&p64, &x64);
    assert_close_f64("critic outputs", &out.to_vec_f32().unwrap(), &out64, 1e-5, 1e-4);
    let g64 = grad_x64(&p64, &x64);
    assert_close_f64("d sum(F) / d xhat", &g.to_vec_f32().unwrap(), &g64, 1e-5, 1e-4);
    let pen64 = penalty64(&p64, &x64);
    assert_close_f64("penalty", &[p.item().unwrap()], &[pen64], 1e-5, 1e-4);
    assert!(pen64 > 1e-2, "a penalty this small ({pen64}) would make the check weak");

    // dP / d every weight (and d xhat) against central differences of the f64 penalty.
    // Tolerance: abs 5e-6 + rel 5e-4 (two f32 backward passes through batch norm; FD
    // truncation with h = 1e-5 is ~1e-10). Measured on lavapipe: max abs error 5e-7,
    // so about 10x headroom.
    let (num_p, num_x) = fd(&penalty64, &p64, &x64, 1e-5);
    let mut report = Vec::new();
    for (k, name) in NAMES.iter().enumerate() {
        let got = grads[k].to_vec_f32().unwrap();
        let (ea, er) = max_errors_f64(&got, &num_p[k]);
        report.push(format!("{name}: max abs err {ea:.2e}, max rel err {er:.2e}"));
        assert_close_f64(&format!("dP/d {name}"), &got, &num_p[k], 5e-6, 5e-4);
    }
    let got = grads[6].to_vec_f32().unwrap();
    let (ea, er) = max_errors_f64(&got, &num_x);
    report.push(format!("xhat: max abs err {ea:.2e}, max rel err {er:.2e}"));
    assert_close_f64("dP/d xhat", &got, &num_x, 5e-6, 5e-4);
    eprintln!("gradient penalty: P = {pen64:.6}, margin {margin:.3}\n  {}", report.join("\n  "));

    // The gradient must carry signal: the weights that shape d F / d xhat (w1, gamma, w2)
    // get nonzero gradients. b1 (removed by batch norm's centring), beta (it only moves
    // the ReLU inputs, and the ReLU mask is locally constant) and b2 (a constant shift
    // of F) get exactly none, and the GPU must agree (checked above with abs 5e-6).
    for k in [0, 2, 4] {
        assert!(num_p[k].iter().any(|v| v.abs() > 1e-3), "{}: FD gradient is all ~0", NAMES[k]);
    }
    for k in [1, 3, 5] {
        assert!(num_p[k].iter().all(|v| v.abs() < 1e-6), "{}: FD gradient should vanish", NAMES[k]);
    }
}
