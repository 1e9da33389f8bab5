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
//!
//! The same check through the critic as the trainer builds it (`nn::fc_bn_relu`: the
//! fused layer, whose taped backward has a fused second-order rule, with dropout), at
//! small widths elementwise and at the paper's widths (batch 128, 256 -> 256 -> 1) along
//! random directions and at single weights.

use kernels_tests::*;
use logan_engine::nn::{batch_stats_cpu, fc_bn_relu, BatchNorm, BnMode, Linear};
use logan_engine::ops::elementwise::dropout_keep_cpu;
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

/// A critic's shape for the f64 reference: batch, input and hidden width, dropout
/// (probability, seed) after the ReLU.
#[derive(Clone, Copy)]
struct Net {
    b: usize,
    i: usize,
    h: usize,
    dropout: Option<(f32, u32)>,
}

/// The small critic of the first test.
const SMALL: Net = Net { b: B, i: I, h: H, dropout: None };

impl Net {
    /// Dropout's factor for hidden element e (1 / (1 - p) kept, 0 dropped).
    fn keep(&self, e: usize) -> f64 {
        match self.dropout {
            Some((p, seed)) if dropout_keep_cpu(seed, e as u32, p) => 1.0 / (1.0 - p as f64),
            Some(_) => 0.0,
            None => 1.0,
        }
    }

    /// z = x W1 + b1 [B, H].
    fn z(&self, p: &[Vec<f64>], x: &[f64]) -> Vec<f64> {
        let (b, i, h) = (self.b, self.i, self.h);
        let mut z = vec![0.0; b * h];
        for s in 0..b {
            for j in 0..h {
                z[s * h + j] = p[1][j] + (0..i).map(|k| x[s * i + k] * p[0][k * h + j]).sum::<f64>();
            }
        }
        z
    }

    /// Per hidden column: (mean, 1 / sqrt(var + eps)) of z.
    fn stats(&self, z: &[f64]) -> Vec<(f64, f64)> {
        let (mean, var) = batch_stats_cpu(z, self.b, self.h);
        mean.into_iter().zip(var).map(|(m, v)| (m, 1.0 / (v + EPS).sqrt())).collect()
    }
}

/// The critic in f64: returns (outputs [B], batch-norm outputs = ReLU inputs [B, H]).
fn critic64(net: &Net, p: &[Vec<f64>], x: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let (b, h) = (net.b, net.h);
    let (gamma, beta, w2, b2) = (&p[2], &p[3], &p[4], &p[5]);
    let z = net.z(p, x);
    let st = net.stats(&z);
    let y: Vec<f64> = (0..b * h).map(|e| (z[e] - st[e % h].0) * st[e % h].1 * gamma[e % h] + beta[e % h]).collect();
    let out = (0..b)
        .map(|s| b2[0] + (0..h).map(|j| y[s * h + j].max(0.0) * net.keep(s * h + j) * w2[j]).sum::<f64>())
        .collect();
    (out, y)
}

/// d sum(F(x)) / d x [B, I] in f64 by manual backprop through the critic.
fn grad_x64(net: &Net, p: &[Vec<f64>], x: &[f64]) -> Vec<f64> {
    let (b, i, h) = (net.b, net.i, net.h);
    let (w1, gamma, w2) = (&p[0], &p[2], &p[4]);
    let z = net.z(p, x);
    let st = net.stats(&z);
    let (_, y) = critic64(net, p, x);
    let mut dz = vec![0.0; b * h];
    for j in 0..h {
        let (mean, inv) = st[j];
        let xn: Vec<f64> = (0..b).map(|s| (z[s * h + j] - mean) * inv).collect();
        // d sum(F) / d out_s = 1; through FC2, dropout and the ReLU, then gamma.
        let dxn: Vec<f64> =
            (0..b).map(|s| if y[s * h + j] > 0.0 { w2[j] * net.keep(s * h + j) * gamma[j] } else { 0.0 }).collect();
        let sum_d: f64 = dxn.iter().sum();
        let sum_dx: f64 = dxn.iter().zip(&xn).map(|(d, v)| d * v).sum();
        for s in 0..b {
            // The batch-norm backward (batch statistics): inv / N (N d - sum d - xn sum(d xn)).
            dz[s * h + j] = inv / b as f64 * (b as f64 * dxn[s] - sum_d - xn[s] * sum_dx);
        }
    }
    let mut dx = vec![0.0; b * i];
    for s in 0..b {
        for k in 0..i {
            dx[s * i + k] = (0..h).map(|j| dz[s * h + j] * w1[k * h + j]).sum();
        }
    }
    dx
}

/// The penalty in f64.
fn penalty64(net: &Net, p: &[Vec<f64>], x: &[f64]) -> f64 {
    let (b, i) = (net.b, net.i);
    let g = grad_x64(net, p, x);
    (0..b).map(|s| ((0..i).map(|k| g[s * i + k].powi(2)).sum::<f64>().sqrt() - 1.0).powi(2)).sum::<f64>() / b as f64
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
    let manual = grad_x64(&SMALL, &p, &x);
    let (_, numeric) = fd(&|p, x| critic64(&SMALL, p, x).0.iter().sum(), &p, &x, 1e-6);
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
    let (_, y) = critic64(&SMALL, &p64, &x64);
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
    let (out64, _) = critic64(&SMALL, &p64, &x64);
    assert_close_f64("critic outputs", &out.to_vec_f32().unwrap(), &out64, 1e-5, 1e-4);
    let g64 = grad_x64(&SMALL, &p64, &x64);
    assert_close_f64("d sum(F) / d xhat", &g.to_vec_f32().unwrap(), &g64, 1e-5, 1e-4);
    let pen64 = penalty64(&SMALL, &p64, &x64);
    assert_close_f64("penalty", &[p.item().unwrap()], &[pen64], 1e-5, 1e-4);
    assert!(pen64 > 1e-2, "a penalty this small ({pen64}) would make the check weak");

    // dP / d every weight (and d xhat) against central differences of the f64 penalty.
    // Tolerance: abs 5e-6 + rel 5e-4 (two f32 backward passes through batch norm; FD
    // truncation with h = 1e-5 is ~1e-10). Measured on lavapipe: max abs error 5e-7,
    // so about 10x headroom.
    let (num_p, num_x) = fd(&|p, x| penalty64(&SMALL, p, x), &p64, &x64, 1e-5);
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

/// The penalty on the GPU through the critic the trainer builds: `nn::fc_bn_relu` (the
/// fused layer, batch statistics, dropout) and a linear output. Returns the penalty and
/// its gradients with respect to (w1, b1, gamma, beta, w2, b2).
fn penalty_fused(net: &Net, pd: &[Vec<f32>], xd: &[f32]) -> (f32, Vec<Vec<f32>>) {
    let (i, h) = (net.i, net.h);
    let shapes: [Vec<usize>; 6] = [vec![i, h], vec![h], vec![h], vec![h], vec![h, 1], vec![1]];
    let params: Vec<Tensor> = pd.iter().zip(&shapes).map(|(d, s)| Tensor::param(d, s).unwrap()).collect();
    let fc = Linear { w: params[0].clone(), b: params[1].clone(), name: "critic.fc".into() };
    let mut bn = BatchNorm::new("critic.bn", h).unwrap();
    bn.gamma = params[2].clone();
    bn.beta = params[3].clone();
    let x = Tensor::from_f32(xd, &[net.b, i]).unwrap().leaf();
    assert!(logan_engine::ops::bn_layer::fits(&x, &fc.w).unwrap(), "the fused layer should take this critic");
    let a1 = fc_bn_relu(&fc, &bn, &x, BnMode::Batch { update: false }, net.dropout).unwrap();
    let f = ops::sum_all(&ops::linear(&a1, &params[4], &params[5], false).unwrap()).unwrap();
    let g = grad(&f, &[&x], true).unwrap().remove(0);
    let p =
        ops::mean_all(&ops::square(&ops::affine(&ops::row_norm(&g).unwrap(), 1.0, -1.0).unwrap()).unwrap()).unwrap();
    let wrt: Vec<&Tensor> = params.iter().collect();
    let grads = grad(&p, &wrt, false).unwrap();
    (p.item().unwrap(), grads.iter().map(|t| t.to_vec_f32().unwrap()).collect())
}

/// Parameters and inputs at `seed` whose ReLU inputs are all at least `margin` from 0.
fn kinkless(net: &Net, seed: u64, margin: f64) -> (Vec<f32>, Vec<Vec<f32>>) {
    let (b, i, h) = (net.b, net.i, net.h);
    for s in 0..100 {
        let sd = seed + 10 * s;
        let xhat = randn(b * i, sd);
        let scale = (3.0 / i as f32).sqrt();
        let w1: Vec<f32> = randn(i * h, sd + 1).iter().map(|v| scale * v).collect();
        let b1: Vec<f32> = randn(h, sd + 2).iter().map(|v| 0.2 * v).collect();
        let gamma: Vec<f32> = randn(h, sd + 3).iter().map(|v| 1.0 + 0.4 * v).collect();
        let beta: Vec<f32> = randn(h, sd + 4).iter().map(|v| 0.5 * v).collect();
        let w2: Vec<f32> = randn(h, sd + 5).iter().map(|v| 2.0 * v / (h as f32).sqrt()).collect();
        let b2 = randn(1, sd + 6);
        let p = vec![w1, b1, gamma, beta, w2, b2];
        let p64: Vec<Vec<f64>> = p.iter().map(|v| to64(v)).collect();
        let (_, y) = critic64(net, &p64, &to64(&xhat));
        if y.iter().all(|v| v.abs() >= margin) {
            return (xhat, p);
        }
    }
    panic!("no seed from {seed} keeps every ReLU input {margin} from 0");
}

#[test]
fn penalty_through_the_fused_layer_matches_finite_differences() {
    device();
    // Widths the fused kernels take (multiples of 4), with dropout as in training.
    let net = Net { b: 6, i: 4, h: 8, dropout: Some((0.25, 9)) };
    let (xd, pd) = kinkless(&net, 4100, 0.05);
    let (x64, p64): (Vec<f64>, Vec<Vec<f64>>) = (to64(&xd), pd.iter().map(|v| to64(v)).collect());
    let (pen, grads) = penalty_fused(&net, &pd, &xd);
    let pen64 = penalty64(&net, &p64, &x64);
    // Tolerance: abs 1e-5 + rel 1e-4, as for the unfused critic above.
    assert_close_f64("penalty (fused layer)", &[pen], &[pen64], 1e-5, 1e-4);
    assert!(pen64 > 1e-2, "a penalty this small ({pen64}) would make the check weak");
    let (num_p, _) = fd(&move |p, x| penalty64(&net, p, x), &p64, &x64, 1e-5);
    for (k, name) in NAMES.iter().enumerate() {
        // Tolerance: abs 5e-6 + rel 5e-4, as above.
        assert_close_f64(&format!("fused: dP/d {name}"), &grads[k], &num_p[k], 5e-6, 5e-4);
    }
    for k in [0, 2, 4] {
        assert!(num_p[k].iter().any(|v| v.abs() > 1e-3), "{}: FD gradient is all ~0", NAMES[k]);
    }
}

#[test]
fn penalty_at_paper_widths_matches_finite_differences() {
    // One hidden layer of the paper's critic: batch 128, 256 -> 256 -> 1, dropout 0.1,
    // through the fused layer. Checked along a random direction per parameter tensor
    // (d/dh P(theta + h v) against the gradient's contraction with v) and at a few
    // single weights, by central differences of the f64 penalty (h = 1e-7: every ReLU
    // input moves by well under the margin asserted).
    device();
    let net = Net { b: 128, i: 256, h: 256, dropout: Some((0.1, 21)) };
    let (xd, pd) = kinkless(&net, 5200, 1e-4);
    let (x64, p64): (Vec<f64>, Vec<Vec<f64>>) = (to64(&xd), pd.iter().map(|v| to64(v)).collect());
    let (pen, grads) = penalty_fused(&net, &pd, &xd);
    let pen64 = penalty64(&net, &p64, &x64);
    assert_close_f64("penalty (paper widths)", &[pen], &[pen64], 1e-5, 1e-3);
    assert!(pen64 > 1e-3, "a penalty this small ({pen64}) would make the check weak");
    let h = 1e-7;
    let at = |k: usize, dir: &[f64], sign: f64| -> f64 {
        let mut p = p64.clone();
        p[k].iter_mut().zip(dir).for_each(|(v, d)| *v += sign * h * d);
        penalty64(&net, &p, &x64)
    };
    let mut report = Vec::new();
    for (k, name) in NAMES.iter().enumerate() {
        let dir: Vec<f64> = randn(p64[k].len(), 6000 + k as u64).iter().map(|&v| v.signum() as f64).collect();
        let num = (at(k, &dir, 1.0) - at(k, &dir, -1.0)) / (2.0 * h);
        let got: f64 = grads[k].iter().zip(&dir).map(|(g, d)| *g as f64 * d).sum();
        let scale: f64 = grads[k].iter().map(|g| (*g as f64).abs()).sum();
        // Tolerance: 2e-3 of the sum of |gradient| (f32 sums over 128 rows and 256
        // features, twice through batch norm) + 1e-6.
        let tol = 2e-3 * scale + 1e-6;
        report.push(format!("{name}: FD {num:.6e}, GPU {got:.6e}"));
        assert!(
            (got - num).abs() <= tol,
            "dP/d {name} along a random direction: GPU {got}, FD {num} (tolerance {tol})"
        );
    }
    // Single weights of w1, gamma and w2.
    for (k, idx) in [(0, 3usize), (0, 40_000), (2, 7), (2, 200), (4, 11)] {
        let mut dir = vec![0.0; p64[k].len()];
        dir[idx] = 1.0;
        let num = (at(k, &dir, 1.0) - at(k, &dir, -1.0)) / (2.0 * h);
        let got = grads[k][idx] as f64;
        // Tolerance: abs 1e-6 + rel 2e-3.
        assert!((got - num).abs() <= 1e-6 + 2e-3 * num.abs(), "dP/d {}[{idx}]: GPU {got}, FD {num}", NAMES[k]);
        report.push(format!("{}[{idx}]: FD {num:.6e}, GPU {got:.6e}", NAMES[k]));
    }
    eprintln!("paper-width penalty P = {pen64:.6}:\n  {}", report.join("\n  "));
}
