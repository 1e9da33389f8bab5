//! The fused hidden layer (`ops::bn_layer`, shaders/bn_layer.wgsl) against its f64 CPU
//! reference (`CpuLayer`): the forward in every mode (batch statistics with and without
//! dropout, stored statistics), at awkward shapes (rows not a multiple of 16, column
//! groups not a multiple of the workgroup) and at the translators' width; the first
//! backward (dz, dW, dx, db, dgamma, dbeta); the CPU second-order rule against central
//! differences of the CPU backward; the whole taped chain (a gradient of a gradient, as
//! the gradient penalty takes it) against central differences of the f64 reference; the
//! running averages; and the fused path against the unfused one.
//!
//! Tolerances, unless stated: abs 1e-4 + rel 1e-4 for values and abs 2e-4 + rel 1e-3 for
//! gradients (f32 kernels, batch statistics over up to 128 rows, against f64).
//! Inputs are drawn so that every ReLU input is at least `MARGIN` from 0 (checked on
//! the reference), so neither rounding nor a finite-difference step crosses the kink.

use kernels_tests::*;
use logan_engine::autograd::grad_with_seed;
use logan_engine::nn::{self, BatchNorm, BnMode, Linear};
use logan_engine::ops::bn_layer::{self, BnLayerCfg, BnStats, CpuLayer};
use logan_engine::{grad, set_fused, Tensor};

const EPS: f64 = 1e-5f32 as f64;
const MARGIN: f64 = 0.02;

/// Layer inputs (x, W, b, gamma, beta) at a seed.
fn inputs(rows: usize, k: usize, n: usize, seed: u64) -> [Vec<f32>; 5] {
    let x = randn(rows * k, seed);
    let w: Vec<f32> = randn(k * n, seed + 1).iter().map(|e| e * (3.0 / k as f32).sqrt()).collect();
    let b = randn(n, seed + 2);
    let gamma: Vec<f32> = randn(n, seed + 3).iter().map(|e| 1.0 + 0.5 * e).collect();
    let beta: Vec<f32> = randn(n, seed + 4).iter().map(|e| 0.3 * e).collect();
    [x, w, b, gamma, beta]
}

/// The smallest |gamma n + beta| of the batch-statistics forward.
fn margin(l: &CpuLayer, d: &[Vec<f32>; 5], stored: Option<(&[f64], &[f64])>) -> f64 {
    let d64: Vec<Vec<f64>> = d.iter().map(|e| to64(e)).collect();
    let f = l.forward(&d64[0], &d64[1], &d64[2], &d64[3], &d64[4], stored);
    (0..l.rows * l.n)
        .map(|e| {
            let j = e % l.n;
            (d64[3][j] * (f.z[e] - f.mean[j]) / (f.var[j] + l.eps).sqrt() + d64[4][j]).abs()
        })
        .fold(f64::INFINITY, f64::min)
}

/// The first seed from `from` whose inputs keep every ReLU input `MARGIN` from 0.
fn kinkless_inputs(l: &CpuLayer, from: u64, stored: Option<(&[f64], &[f64])>) -> [Vec<f32>; 5] {
    for s in 0..200 {
        let d = inputs(l.rows, l.k, l.n, from + 10 * s);
        if margin(l, &d, stored) >= MARGIN {
            return d;
        }
    }
    panic!("no seed from {from} keeps the ReLU inputs {MARGIN} from 0 for {l:?}");
}

fn params(d: &[Vec<f32>; 5], l: &CpuLayer) -> Vec<Tensor> {
    let shapes = [vec![l.rows, l.k], vec![l.k, l.n], vec![l.n], vec![l.n], vec![l.n]];
    d.iter().zip(shapes).map(|(v, s)| Tensor::param(v, &s).unwrap()).collect()
}

#[test]
fn forward_matches_cpu_in_every_mode() {
    let _s = exclusive();
    // Also the translators' widths (128, 256) with rows that fill no whole row block
    // (40: 32-row blocks, 24: 16-row blocks). On llvmpipe, where an invocation takes two
    // column groups from n = 64 and reads W from uniform chunks where they split into
    // whole rows: 17 and 18 column groups (a second group past the edge; a whole one
    // past it), W in 2, 3 and 4 chunks (192 x 128, 160 x 256, 256 x 256), and W left in
    // storage (256 x 96: chunks of 170.7 rows; 320 x 256: past the 4 chunks).
    for &(rows, k, n) in &[
        (8, 4, 4),
        (33, 12, 20),
        (20, 16, 68),
        (17, 8, 72),
        (40, 192, 128),
        (24, 160, 256),
        (128, 256, 256),
        (16, 256, 96),
        (12, 320, 256),
    ] {
        for dropout in [None, Some((0.1f32, 77u32))] {
            let l = CpuLayer { rows, k, n, eps: EPS, dropout };
            let d = inputs(rows, k, n, 40 + rows as u64);
            let p = params(&d, &l);
            let cfg = BnLayerCfg { eps: EPS as f32, dropout };
            let out = bn_layer::fc_bn_relu(&p[0], &p[1], &p[2], &p[3], &p[4], BnStats::Batch, cfg).unwrap();
            let d64: Vec<Vec<f64>> = d.iter().map(|e| to64(e)).collect();
            let want = l.forward(&d64[0], &d64[1], &d64[2], &d64[3], &d64[4], None);
            let what = format!("[{rows}x{k}] -> {n}, dropout {dropout:?}");
            assert_close_f64(&format!("{what}: y"), &values(&out.y), &want.y, 1e-4, 1e-4);
            let stats = values(&out.stats);
            assert_close_f64(&format!("{what}: mean"), &stats[..n], &want.mean, 1e-5, 1e-4);
            assert_close_f64(&format!("{what}: variance"), &stats[n..], &want.var, 1e-5, 1e-4);
            if dropout.is_some() {
                let zeros = want.y.iter().filter(|&&e| e == 0.0).count();
                assert!(zeros > 0 && zeros < want.y.len(), "{what}: dropout and relu should zero some");
            }
        }
        // Stored statistics: no batch coupling, no dropout even when asked.
        let l = CpuLayer { rows, k, n, eps: EPS, dropout: None };
        let d = inputs(rows, k, n, 90 + rows as u64);
        let p = params(&d, &l);
        let mean = randn(n, 5);
        let var: Vec<f32> = randn(n, 6).iter().map(|e| 0.5 + e.abs()).collect();
        let (mt, vt) = (Tensor::from_f32(&mean, &[n]).unwrap(), Tensor::from_f32(&var, &[n]).unwrap());
        let cfg = BnLayerCfg { eps: EPS as f32, dropout: Some((0.5, 3)) };
        let from = BnStats::Stored { mean: &mt, var: &vt };
        let out = bn_layer::fc_bn_relu(&p[0], &p[1], &p[2], &p[3], &p[4], from, cfg).unwrap();
        let d64: Vec<Vec<f64>> = d.iter().map(|e| to64(e)).collect();
        let (m64, v64) = (to64(&mean), to64(&var));
        let want = l.forward(&d64[0], &d64[1], &d64[2], &d64[3], &d64[4], Some((&m64, &v64)));
        assert_close_f64(&format!("[{rows}x{k}] -> {n} stored: y"), &values(&out.y), &want.y, 1e-4, 1e-4);
    }
    // Shapes the fused kernels do not take are refused (the model falls back).
    let p = params(&inputs(4, 3, 4, 1), &CpuLayer { rows: 4, k: 3, n: 4, eps: EPS, dropout: None });
    assert!(!bn_layer::fits(&p[0], &p[1]).unwrap(), "k = 3 is not a multiple of 4");
}

#[test]
fn backward_matches_cpu() {
    let _s = exclusive();
    for &(rows, k, n, dropout, stored) in &[
        (16, 8, 8, None, false),
        (33, 12, 20, Some((0.2f32, 5u32)), false),
        (128, 256, 256, Some((0.1, 9)), false),
        (33, 12, 20, None, true),
    ] {
        let l = CpuLayer { rows, k, n, eps: EPS, dropout };
        let (mean, var) = (randn(n, 7), randn(n, 8).iter().map(|e| 0.5 + e.abs()).collect::<Vec<f32>>());
        let (m64, v64) = (to64(&mean), to64(&var));
        let st = stored.then_some((m64.as_slice(), v64.as_slice()));
        let d = inputs(rows, k, n, 300 + rows as u64);
        let p = params(&d, &l);
        let (mt, vt) = (Tensor::from_f32(&mean, &[n]).unwrap(), Tensor::from_f32(&var, &[n]).unwrap());
        let from = if stored { BnStats::Stored { mean: &mt, var: &vt } } else { BnStats::Batch };
        let cfg = BnLayerCfg { eps: EPS as f32, dropout };
        let y = bn_layer::fc_bn_relu(&p[0], &p[1], &p[2], &p[3], &p[4], from, cfg).unwrap().y;
        let dy = randn(rows * n, 17);
        let dyt = Tensor::from_f32(&dy, &[rows, n]).unwrap();
        let refs: Vec<&Tensor> = p.iter().collect();
        let g = grad_with_seed(&y, &dyt, &refs, false).unwrap();
        let d64: Vec<Vec<f64>> = d.iter().map(|e| to64(e)).collect();
        let f = l.forward(&d64[0], &d64[1], &d64[2], &d64[3], &d64[4], st);
        let (dz, dgamma, dbeta, db) = l.backward(&to64(&dy), &f.z, &d64[3], &d64[4], st);
        let dx: Vec<f64> =
            (0..rows * k).map(|e| (0..n).map(|j| dz[(e / k) * n + j] * d64[1][(e % k) * n + j]).sum()).collect();
        let dw: Vec<f64> =
            (0..k * n).map(|e| (0..rows).map(|r| d64[0][r * k + e / n] * dz[r * n + e % n]).sum()).collect();
        let what = format!("[{rows}x{k}] -> {n}, dropout {dropout:?}, stored {stored}");
        for (name, got, want) in [
            ("dx", &g[0], &dx),
            ("dW", &g[1], &dw),
            ("db", &g[2], &db),
            ("dgamma", &g[3], &dgamma),
            ("dbeta", &g[4], &dbeta),
        ] {
            // db is a sum of values that cancel (batch norm centres z): absolute only.
            let rel = if name == "db" { 0.0 } else { 1e-3 };
            assert_close_f64(&format!("{what}: {name}"), &values(got), want, 2e-4, rel);
        }
    }
}

#[test]
fn gradients_match_finite_differences() {
    let _s = exclusive();
    for (dropout, stored) in [(None, false), (Some((0.25f32, 11u32)), false), (None, true)] {
        let l = CpuLayer { rows: 6, k: 4, n: 8, eps: EPS, dropout };
        let (mean, var) = (randn(8, 21), randn(8, 22).iter().map(|e| 0.5 + e.abs()).collect::<Vec<f32>>());
        let (m64, v64) = (to64(&mean), to64(&var));
        let st = stored.then_some((m64.as_slice(), v64.as_slice()));
        let d = kinkless_inputs(&l, 500, st);
        let shapes = vec![vec![6, 4], vec![4, 8], vec![8], vec![8], vec![8]];
        let (mt, vt) = (Tensor::from_f32(&mean, &[8]).unwrap(), Tensor::from_f32(&var, &[8]).unwrap());
        check_gradient_data(
            &format!("fc_bn_relu dropout {dropout:?} stored {stored}"),
            &shapes,
            &d,
            31,
            &|t| {
                let from = if stored { BnStats::Stored { mean: &mt, var: &vt } } else { BnStats::Batch };
                let cfg = BnLayerCfg { eps: EPS as f32, dropout };
                Ok(bn_layer::fc_bn_relu(&t[0], &t[1], &t[2], &t[3], &t[4], from, cfg)?.y)
            },
            &|x| l.forward(&x[0], &x[1], &x[2], &x[3], &x[4], st).y,
            1e-4,
            // Tolerance: abs 2e-4 + rel 1e-3 (h = 1e-4 on an f64 reference).
            2e-4,
            1e-3,
        );
    }
}

#[test]
fn cpu_second_order_rule_matches_finite_differences() {
    // The algebra of backward2, in f64 alone: d <gg, dz(dy, z, gamma)> by central
    // differences against the closed form.
    let _s = exclusive();
    let l = CpuLayer { rows: 7, k: 4, n: 4, eps: EPS, dropout: Some((0.2, 4)) };
    let d = kinkless_inputs(&l, 900, None);
    let d64: Vec<Vec<f64>> = d.iter().map(|e| to64(e)).collect();
    let z = l.forward(&d64[0], &d64[1], &d64[2], &d64[3], &d64[4], None).z;
    let dy = to64(&randn(28, 41));
    let gg = to64(&randn(28, 42));
    let (d_dy, d_z, d_gamma) = l.backward2(&gg, &dy, &z, &d64[3], &d64[4]);
    let f = |x: &[Vec<f64>]| -> Vec<f64> { l.backward(&x[0], &x[1], &x[2], &d64[4], None).0 };
    let num = fd_grad(&f, &[dy.clone(), z.clone(), d64[3].clone()], &gg, 1e-6);
    for (name, got, want) in [("d dy", &d_dy, &num[0]), ("d z", &d_z, &num[1]), ("d gamma", &d_gamma, &num[2])] {
        for (i, (a, b)) in got.iter().zip(want.iter()).enumerate() {
            // Tolerance: 1e-6 (f64 central differences with h = 1e-6).
            assert!((a - b).abs() < 1e-6 * (1.0 + b.abs()), "{name}[{i}]: closed form {a}, FD {b}");
        }
    }
    assert!(num[1].iter().any(|e| e.abs() > 1e-3), "d z should not vanish");
}

/// <G, d <1, y> / d x>: the input gradient's contraction, as the gradient penalty uses it,
/// in f64 from the CPU reference.
fn input_grad_contraction(l: &CpuLayer, p: &[Vec<f64>], dy: &[f64], gx: &[f64]) -> f64 {
    let f = l.forward(&p[0], &p[1], &p[2], &p[3], &p[4], None);
    let dz = l.backward(dy, &f.z, &p[3], &p[4], None).0;
    let (k, n) = (l.k, l.n);
    (0..l.rows * k).map(|e| gx[e] * (0..n).map(|j| dz[(e / k) * n + j] * p[1][(e % k) * n + j]).sum::<f64>()).sum()
}

#[test]
fn gradient_of_the_input_gradient_matches_finite_differences() {
    // dx = d <dy, y> / d x with create_graph (the taped backward: z a taped linear, dz the
    // fused bn_relu_backward), then d <G, dx> / d (x, W, b, gamma, beta, dy) through
    // backward2, against central differences of the f64 reference.
    let _s = exclusive();
    for dropout in [None, Some((0.2f32, 8u32))] {
        let l = CpuLayer { rows: 6, k: 4, n: 8, eps: EPS, dropout };
        let d = kinkless_inputs(&l, 1300, None);
        let p = params(&d, &l);
        let dy = randn(48, 51);
        let dyt = Tensor::param(&dy, &[6, 8]).unwrap();
        let gx_w = randn(24, 52);
        let cfg = BnLayerCfg { eps: EPS as f32, dropout };
        let y = bn_layer::fc_bn_relu(&p[0], &p[1], &p[2], &p[3], &p[4], BnStats::Batch, cfg).unwrap().y;
        let gx = grad_with_seed(&y, &dyt, &[&p[0]], true).unwrap().remove(0);
        let contraction = logan_engine::ops::sum_all(
            &logan_engine::ops::mul(&gx, &Tensor::from_f32(&gx_w, &[6, 4]).unwrap()).unwrap(),
        )
        .unwrap();
        let mut wrt: Vec<&Tensor> = p.iter().collect();
        wrt.push(&dyt);
        let got = grad(&contraction, &wrt, false).unwrap();
        let mut all: Vec<Vec<f64>> = d.iter().map(|e| to64(e)).collect();
        all.push(to64(&dy));
        let gx64 = to64(&gx_w);
        let num = fd_grad(&|x| vec![input_grad_contraction(&l, &x[..5], &x[5], &gx64)], &all, &[1.0], 1e-5);
        for (i, name) in ["x", "W", "b", "gamma", "beta", "dy"].iter().enumerate() {
            // Tolerance: abs 2e-4 + rel 2e-3 (two f32 backward passes through batch norm).
            assert_close_f64(&format!("dropout {dropout:?}: d<G, dx>/d {name}"), &values(&got[i]), &num[i], 2e-4, 2e-3);
        }
        assert!(num[1].iter().any(|e| e.abs() > 1e-3), "the gradient with respect to W should not vanish");
    }
}

#[test]
fn fused_layer_equals_the_unfused_path_and_moves_running_averages() {
    let _s = exclusive();
    let (rows, k, n) = (20, 8, 12);
    let mut rng = rng(3);
    let fc = Linear::new("fc", k, n, &mut rng).unwrap();
    let bn_f = BatchNorm::new("bn", n).unwrap();
    let bn_u = BatchNorm::new("bn", n).unwrap();
    for step in 0..3u64 {
        let x = Tensor::from_f32(&randn(rows * k, 60 + step), &[rows, k]).unwrap();
        for (mode, drop) in [(BnMode::Batch { update: true }, Some((0.1, 7))), (BnMode::Batch { update: false }, None)]
        {
            let fused = nn::fc_bn_relu(&fc, &bn_f, &x, mode, drop).unwrap();
            set_fused(false);
            let unfused = nn::fc_bn_relu(&fc, &bn_u, &x, mode, drop);
            set_fused(true);
            let unfused = unfused.unwrap();
            assert_close(&format!("step {step} {mode:?}: y"), &values(&fused), &values(&unfused), 1e-5, 1e-4);
        }
        for (a, b, what) in [
            (&bn_f.running_mean, &bn_u.running_mean, "running mean"),
            (&bn_f.running_var, &bn_u.running_var, "running variance"),
            (&bn_f.batches_seen, &bn_u.batches_seen, "batches seen"),
        ] {
            // Tolerance: abs 1e-6 + rel 1e-5.
            assert_close(&format!("step {step}: {what}"), &values(a), &values(b), 1e-6, 1e-5);
        }
    }
    assert_eq!(values(&bn_f.batches_seen), vec![3.0]);
    // Inference mode: the stored statistics.
    let x = Tensor::from_f32(&randn(rows * k, 70), &[rows, k]).unwrap();
    let fused = nn::fc_bn_relu(&fc, &bn_f, &x, BnMode::Running, Some((0.5, 1))).unwrap();
    set_fused(false);
    let unfused = nn::fc_bn_relu(&fc, &bn_u, &x, BnMode::Running, Some((0.5, 1)));
    set_fused(true);
    assert_close("running mode: y", &values(&fused), &values(&unfused.unwrap()), 1e-5, 1e-4);
}
