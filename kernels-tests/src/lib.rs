//! Shared helpers for the kernel tests: seeded data, tolerance checks, finite differences.
//!
//! Tolerances are stated where used; the default for f32 kernels is
//! |gpu - cpu| <= 1e-5 + 5e-4 * |cpu| (0.05% relative).

use logan_engine::Tensor;
use rand::{Rng, SeedableRng};
use std::sync::{RwLock, RwLockReadGuard, RwLockWriteGuard};

pub fn rng(seed: u64) -> rand::rngs::StdRng {
    rand::rngs::StdRng::seed_from_u64(seed)
}

pub fn randn(n: usize, seed: u64) -> Vec<f32> {
    let mut r = rng(seed);
    (0..n).map(|_| r.random_range(-1.0f32..1.0)).collect()
}

/// Opens the device once per test process (lavapipe leaks when devices are recreated).
pub fn device() {
    logan_engine::gpu().expect("a GPU adapter (on CI: lavapipe)");
}

/// Tests of one process that read process-wide counters (dispatches, buffers created) or
/// switch the fused path off take [`exclusive`]; the others of that process [`shared`].
static TURNS: RwLock<()> = RwLock::new(());

/// The device, shared with the other tests that take [`shared`].
pub fn shared() -> RwLockReadGuard<'static, ()> {
    device();
    TURNS.read().unwrap_or_else(|e| e.into_inner())
}

/// The device to this test alone among those that take [`shared`] or [`exclusive`].
pub fn exclusive() -> RwLockWriteGuard<'static, ()> {
    device();
    TURNS.write().unwrap_or_else(|e| e.into_inner())
}

/// An f32 tensor of `data` (the shape must fit).
pub fn tensor(data: &[f32], shape: &[usize]) -> Tensor {
    Tensor::from_f32(data, shape).unwrap()
}

/// An f32 tensor's values.
pub fn values(x: &Tensor) -> Vec<f32> {
    x.to_vec_f32().unwrap()
}

pub fn to64(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&e| e as f64).collect()
}

/// `f` of every value.
pub fn map64(x: &[f64], f: impl Fn(f64) -> f64) -> Vec<f64> {
    x.iter().map(|&v| f(v)).collect()
}

pub fn sigmoid64(v: f64) -> f64 {
    1.0 / (1.0 + (-v).exp())
}

/// Values in [0.2, 1.2): for ops defined (or smooth) only for positive inputs.
pub fn positive(n: usize, seed: u64) -> Vec<f32> {
    randn(n, seed).iter().map(|v| v.abs() + 0.2).collect()
}

/// Values at least 0.05 from 0: no central difference straddles a kink there.
pub fn kinkless(n: usize, seed: u64) -> Vec<f32> {
    away_from_zero(&randn(n, seed), 0.05)
}

/// Asserts |a - b| <= abs + rel * |b| elementwise, naming the first failure.
pub fn assert_close(what: &str, got: &[f32], want: &[f32], abs: f32, rel: f32) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let tol = abs + rel * w.abs();
        assert!(
            (g - w).abs() <= tol && g.is_finite() == w.is_finite(),
            "{what}: element {i}: got {g}, want {w} (tolerance {tol})"
        );
    }
}

pub fn assert_close_f64(what: &str, got: &[f32], want: &[f64], abs: f64, rel: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let tol = abs + rel * w.abs();
        assert!(((*g as f64) - w).abs() <= tol, "{what}: element {i}: got {g}, want {w} (tolerance {tol})");
    }
}

/// Central finite differences in f64 of `f` (inputs -> outputs) contracted with `w`:
/// returns d(sum_j w_j f_j)/d input_i for every input value.
pub fn fd_grad(f: &dyn Fn(&[Vec<f64>]) -> Vec<f64>, inputs: &[Vec<f64>], w: &[f64], h: f64) -> Vec<Vec<f64>> {
    let mut out = Vec::new();
    for a in 0..inputs.len() {
        let mut g = vec![0.0; inputs[a].len()];
        for i in 0..inputs[a].len() {
            let mut xp = inputs.to_vec();
            xp[a][i] += h;
            let mut xm = inputs.to_vec();
            xm[a][i] -= h;
            let fp: f64 = f(&xp).iter().zip(w).map(|(v, w)| v * w).sum();
            let fm: f64 = f(&xm).iter().zip(w).map(|(v, w)| v * w).sum();
            g[i] = (fp - fm) / (2.0 * h);
        }
        out.push(g);
    }
    out
}

/// Checks the autodiff gradient of a GPU op against finite differences of its f64 CPU
/// reference: loss = sum(out * w) for a random w.
/// `gpu_f` builds the op from parameter tensors; `cpu_f` is the same function in f64.
pub fn check_gradient(
    what: &str,
    shapes: &[Vec<usize>],
    seed: u64,
    gpu_f: &dyn Fn(&[Tensor]) -> logan_engine::Result<Tensor>,
    cpu_f: &dyn Fn(&[Vec<f64>]) -> Vec<f64>,
    tol_abs: f64,
    tol_rel: f64,
) {
    let data: Vec<Vec<f32>> =
        shapes.iter().enumerate().map(|(i, s)| randn(s.iter().product(), seed + i as u64)).collect();
    check_gradient_data(what, shapes, &data, seed, gpu_f, cpu_f, 1e-4, tol_abs, tol_rel);
}

/// Moves every value at least `margin` away from 0 (keeping its sign): for ops with a
/// kink at 0 (relu, abs), so central differences never straddle it.
pub fn away_from_zero(v: &[f32], margin: f32) -> Vec<f32> {
    v.iter().map(|&x| if x < 0.0 { x - margin } else { x + margin }).collect()
}

/// The largest |got - want| and the largest |got - want| / max(|want|, 1e-30), for
/// reporting how much room a tolerance leaves.
pub fn max_errors_f64(got: &[f32], want: &[f64]) -> (f64, f64) {
    let mut ea: f64 = 0.0;
    let mut er: f64 = 0.0;
    for (g, w) in got.iter().zip(want) {
        let d = (*g as f64 - w).abs();
        ea = ea.max(d);
        er = er.max(d / w.abs().max(1e-30));
    }
    (ea, er)
}

/// Like [`check_gradient`], with the input values given (`inputs[i]` has shape
/// `shapes[i]`) instead of drawn from `randn`: for ops that need inputs away from a kink,
/// positive, distinct, etc. The contraction weights are `randn(out.numel(), seed + 100)`
/// and the finite-difference step is `h`.
#[allow(clippy::too_many_arguments)]
pub fn check_gradient_data(
    what: &str,
    shapes: &[Vec<usize>],
    inputs: &[Vec<f32>],
    seed: u64,
    gpu_f: &dyn Fn(&[Tensor]) -> logan_engine::Result<Tensor>,
    cpu_f: &dyn Fn(&[Vec<f64>]) -> Vec<f64>,
    h: f64,
    tol_abs: f64,
    tol_rel: f64,
) {
    device();
    assert_eq!(shapes.len(), inputs.len(), "{what}: one shape per input");
    let params: Vec<Tensor> = inputs.iter().zip(shapes).map(|(d, s)| Tensor::param(d, s).unwrap()).collect();
    let out = gpu_f(&params).unwrap();
    let w = randn(out.numel(), seed + 100);
    let wt = Tensor::from_f32(&w, out.shape()).unwrap();
    let loss = logan_engine::ops::sum_all(&logan_engine::ops::mul(&out, &wt).unwrap()).unwrap();
    let refs: Vec<&Tensor> = params.iter().collect();
    let grads = logan_engine::grad(&loss, &refs, false).unwrap();
    let inputs64: Vec<Vec<f64>> = inputs.iter().map(|d| d.iter().map(|&v| v as f64).collect()).collect();
    let out64 = cpu_f(&inputs64);
    assert_eq!(out64.len(), out.numel(), "{what}: CPU reference output length");
    let w64: Vec<f64> = w.iter().map(|&v| v as f64).collect();
    let num = fd_grad(cpu_f, &inputs64, &w64, h);
    for (i, (g, n)) in grads.iter().zip(&num).enumerate() {
        assert_close_f64(&format!("{what}: d/d input {i}"), &g.to_vec_f32().unwrap(), n, tol_abs, tol_rel);
    }
}
