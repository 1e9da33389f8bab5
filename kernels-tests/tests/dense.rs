//! Every dense kernel against its CPU reference, on seeded random inputs at small and
//! awkward sizes (not multiples of the 256-wide or 32 x 32 workgroups, and empty axes).
//! Each test states its tolerance as |gpu - cpu| <= abs + rel * |cpu|.
//!
//! Tests share the one device and run in parallel threads; the buffer-pool test reads a
//! process-wide counter, so it takes `LOCK` exclusively and every other test shares it.

use kernels_tests::*;
use logan_engine::nn::{BatchNorm, Param};
use logan_engine::ops::elementwise::{binary_raw, dropout_keep_cpu, unary_raw, Bcast, Binary, Unary};
use logan_engine::ops::matmul::matmul_cpu;
use logan_engine::ops::reduce::{argmax_mid, gather_mid, max_mid_cpu, scatter_mid, sum_mid_cpu};
use logan_engine::optim::{adam_cpu, Adam, AdamConfig};
use logan_engine::{gpu, ops, DType, EngineError, Tensor};
use rand::Rng;
use std::sync::{RwLock, RwLockReadGuard, RwLockWriteGuard};

static LOCK: RwLock<()> = RwLock::new(());

fn shared() -> RwLockReadGuard<'static, ()> {
    device();
    LOCK.read().unwrap_or_else(|e| e.into_inner())
}

fn exclusive() -> RwLockWriteGuard<'static, ()> {
    device();
    LOCK.write().unwrap_or_else(|e| e.into_inner())
}

fn t(data: &[f32], shape: &[usize]) -> Tensor {
    Tensor::from_f32(data, shape).unwrap()
}

fn v(x: &Tensor) -> Vec<f32> {
    x.to_vec_f32().unwrap()
}

/// Awkward element counts: 0, 1, and sizes that are not multiples of 256; those with
/// n % 4 == 0 (4, 64, 300) take the vec4 path of the elementwise kernels.
const SIZES: &[usize] = &[0, 1, 3, 4, 7, 33, 64, 257, 300];

// ---------------------------------------------------------------------------------
// Unary maps

#[test]
fn unary_every_code_matches_cpu() {
    let _g = shared();
    let codes = [
        Unary::Relu,
        Unary::Sigmoid,
        Unary::Abs,
        Unary::Sqrt,
        Unary::Square,
        Unary::Step,
        Unary::Sign,
        Unary::Recip,
        Unary::SafeRecip,
        Unary::Rsqrt,
        Unary::Affine,
        Unary::Fill,
    ];
    for (si, &n) in SIZES.iter().enumerate() {
        let mut x: Vec<f32> = randn(n, 10 + si as u64).iter().map(|v| 3.0 * v).collect();
        // Exact zeros where they matter (relu/step/sign/abs/sqrt/safe recip at 0).
        for j in (0..n).step_by(5) {
            x[j] = 0.0;
        }
        let xt = t(&x, &[n]);
        for &op in &codes {
            let (a, b) = (1.5f32, -0.25f32);
            // Recip and rsqrt are only defined away from 0 (and rsqrt for x > 0): feed them
            // |x| + 0.1 (and sign-preserving for recip).
            let input: Vec<f32> = match op {
                Unary::Recip => x.iter().map(|&v| if v < 0.0 { v - 0.1 } else { v + 0.1 }).collect(),
                Unary::Rsqrt => x.iter().map(|&v| v.abs() + 0.1).collect(),
                _ => x.clone(),
            };
            let it = if input == x { xt.clone() } else { t(&input, &[n]) };
            let got = v(&unary_raw(&it, op, a, b).unwrap());
            let want: Vec<f32> = input.iter().map(|&e| op.cpu(e, a, b)).collect();
            // Tolerance: exact for relu/abs/square/step/sign/fill (IEEE-exact operations);
            // abs 1e-7 + rel 1e-6 for affine (the GPU may fuse a*v+b); abs 1e-6 + rel 1e-5
            // for sigmoid/sqrt/recip/safe recip/rsqrt (Vulkan allows a few ulp).
            let (abs, rel) = match op {
                Unary::Relu | Unary::Abs | Unary::Square | Unary::Step | Unary::Sign | Unary::Fill => (0.0, 0.0),
                Unary::Affine => (1e-7, 1e-6),
                _ => (1e-6, 1e-5),
            };
            assert_close(&format!("{op:?} n={n}"), &got, &want, abs, rel);
        }
    }
}

#[test]
fn safe_recip_is_zero_at_zero_and_sqrt_clamps() {
    let _g = shared();
    let x = t(&[0.0, -0.0, 2.0, -4.0], &[4]);
    // Tolerance: exact (0 at 0; 1/2 and -1/4 are exact in f32).
    assert_eq!(v(&unary_raw(&x, Unary::SafeRecip, 0.0, 0.0).unwrap()), vec![0.0, 0.0, 0.5, -0.25]);
    // sqrt of a negative is sqrt(max(x, 0)) = 0, not NaN.
    assert_eq!(v(&ops::sqrt(&x).unwrap()), vec![0.0, 0.0, 2f32.sqrt(), 0.0]);
}

#[test]
fn public_unary_wrappers_match_cpu() {
    let _g = shared();
    let n = 257;
    let x = randn(n, 3);
    let pos: Vec<f32> = x.iter().map(|v| v.abs() + 0.05).collect();
    let (xt, pt) = (t(&x, &[n]), t(&pos, &[n]));
    // Tolerance: exact for relu/abs/square, abs 1e-6 + rel 1e-5 for the others.
    let cases: Vec<(&str, Tensor, Vec<f32>, f32, f32)> = vec![
        ("relu", ops::relu(&xt).unwrap(), x.iter().map(|v| v.max(0.0)).collect(), 0.0, 0.0),
        ("abs", ops::abs(&xt).unwrap(), x.iter().map(|v| v.abs()).collect(), 0.0, 0.0),
        ("square", ops::square(&xt).unwrap(), x.iter().map(|v| v * v).collect(), 0.0, 0.0),
        ("sigmoid", ops::sigmoid(&xt).unwrap(), x.iter().map(|v| 1.0 / (1.0 + (-v).exp())).collect(), 1e-6, 1e-5),
        ("sqrt", ops::sqrt(&pt).unwrap(), pos.iter().map(|v| v.sqrt()).collect(), 1e-6, 1e-5),
        ("rsqrt", ops::rsqrt(&pt).unwrap(), pos.iter().map(|v| 1.0 / v.sqrt()).collect(), 1e-6, 1e-5),
        ("affine", ops::affine(&xt, -2.5, 0.75).unwrap(), x.iter().map(|v| -2.5 * v + 0.75).collect(), 1e-7, 1e-6),
        ("scale", ops::scale(&xt, 3.0).unwrap(), x.iter().map(|v| 3.0 * v).collect(), 1e-7, 1e-6),
    ];
    for (name, got, want, abs, rel) in cases {
        assert_close(name, &v(&got), &want, abs, rel);
    }
    // full: exact, incl. an empty shape.
    assert_eq!(v(&ops::full(&[3, 7], 2.5).unwrap()), vec![2.5; 21]);
    assert!(v(&ops::full(&[0, 7], 2.5).unwrap()).is_empty());
}

/// The grid splits over y past 65,535 workgroups (i = gid.x + gid.y * nwg.x * 256):
/// every element is still written once, at its own index.
#[test]
fn elementwise_two_dimensional_grid_covers_every_index() {
    let _g = shared();
    let n = 65535 * 256 + 1000;
    if (n as u64) * 4 > gpu().unwrap().max_binding() {
        return;
    }
    let x: Vec<f32> = (0..n).map(|i| (i % 4099) as f32).collect();
    let y = v(&ops::affine(&t(&x, &[n]), 1.0, 1.0).unwrap());
    // Tolerance: exact (small integers).
    for (i, (&g, &xi)) in y.iter().zip(&x).enumerate() {
        assert_eq!(g, xi + 1.0, "element {i}");
    }
}

// ---------------------------------------------------------------------------------
// Binary ops and broadcasting

fn binary_cpu(op: Binary, a: f32, b: f32) -> f32 {
    match op {
        Binary::Add => a + b,
        Binary::Sub => a - b,
        Binary::Mul => a * b,
        Binary::Div => a / b,
    }
}

#[test]
fn binary_every_op_and_broadcast_matches_cpu() {
    let _g = shared();
    // With cols % 4 == 0 (and n % 4 == 0) the kernel takes its vec4 path: (5, 8), (16, 4), (2, 300).
    let shapes = [(1, 1), (1, 7), (3, 1), (3, 7), (33, 3), (257, 2), (2, 300), (5, 8), (16, 4), (3, 4), (0, 5), (4, 0)];
    for (si, &(r, c)) in shapes.iter().enumerate() {
        let x = randn(r * c, 20 + si as u64);
        for bc in [Bcast::Same, Bcast::Row, Bcast::Col, Bcast::Scalar] {
            let ylen = match bc {
                Bcast::Same => r * c,
                Bcast::Row => c,
                Bcast::Col => r,
                Bcast::Scalar => 1,
            };
            // y away from 0 so division is well conditioned.
            let y = away_from_zero(&randn(ylen, 40 + si as u64), 0.25);
            let yshape: Vec<usize> = if bc == Bcast::Same { vec![r, c] } else { vec![ylen] };
            let (xt, yt) = (t(&x, &[r, c]), t(&y, &yshape));
            for op in [Binary::Add, Binary::Sub, Binary::Mul, Binary::Div] {
                let got = v(&binary_raw(&xt, &yt, op, bc).unwrap());
                let want: Vec<f32> = (0..r * c)
                    .map(|i| {
                        let j = match bc {
                            Bcast::Same => i,
                            Bcast::Row => i % c,
                            Bcast::Col => i / c,
                            Bcast::Scalar => 0,
                        };
                        binary_cpu(op, x[i], y[j])
                    })
                    .collect();
                // Tolerance: rel 1e-6 (add/sub/mul are exact; division may be 2.5 ulp).
                assert_close(&format!("{op:?} {bc:?} [{r},{c}]"), &got, &want, 0.0, 1e-6);
            }
        }
    }
}

#[test]
fn public_binary_wrappers_match_cpu() {
    let _g = shared();
    let (r, c) = (7, 33);
    let x = randn(r * c, 1);
    let y = away_from_zero(&randn(r * c, 2), 0.25);
    let row = away_from_zero(&randn(c, 3), 0.25);
    let col = away_from_zero(&randn(r, 4), 0.25);
    let (xt, yt, rt, ct, st) = (t(&x, &[r, c]), t(&y, &[r, c]), t(&row, &[c]), t(&col, &[r]), t(&[1.5], &[1]));
    let same = |f: fn(f32, f32) -> f32| -> Vec<f32> { x.iter().zip(&y).map(|(&a, &b)| f(a, b)).collect() };
    let rowf = |f: fn(f32, f32) -> f32| -> Vec<f32> { (0..r * c).map(|i| f(x[i], row[i % c])).collect() };
    let colf = |f: fn(f32, f32) -> f32| -> Vec<f32> { (0..r * c).map(|i| f(x[i], col[i / c])).collect() };
    let cases: Vec<(&str, Tensor, Vec<f32>)> = vec![
        ("add", ops::add(&xt, &yt).unwrap(), same(|a, b| a + b)),
        ("sub", ops::sub(&xt, &yt).unwrap(), same(|a, b| a - b)),
        ("mul", ops::mul(&xt, &yt).unwrap(), same(|a, b| a * b)),
        ("div", ops::div(&xt, &yt).unwrap(), same(|a, b| a / b)),
        ("add scalar", ops::add(&xt, &st).unwrap(), x.iter().map(|a| a + 1.5).collect()),
        ("div scalar", ops::div(&xt, &st).unwrap(), x.iter().map(|a| a / 1.5).collect()),
        ("add_row", ops::add_row(&xt, &rt).unwrap(), rowf(|a, b| a + b)),
        ("sub_row", ops::sub_row(&xt, &rt).unwrap(), rowf(|a, b| a - b)),
        ("mul_row", ops::mul_row(&xt, &rt).unwrap(), rowf(|a, b| a * b)),
        ("mul_col", ops::mul_col(&xt, &ct).unwrap(), colf(|a, b| a * b)),
        ("sub_col", ops::sub_col(&xt, &ct).unwrap(), colf(|a, b| a - b)),
    ];
    for (name, got, want) in cases {
        // Tolerance: rel 1e-6 (exact but for division).
        assert_close(name, &v(&got), &want, 0.0, 1e-6);
    }
}

// ---------------------------------------------------------------------------------
// Reductions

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
        let xt = t(&x, &[a * k * i]);
        let got = ops::sum_mid(&xt, a, k, i).unwrap();
        assert_eq!(got.shape(), &[a, i], "sum_mid [{a},{k},{i}] shape");
        let got = v(&got);
        let (abs, rel) = sum_tol(k);
        assert_close(&format!("sum_mid [{a},{k},{i}]"), &got, &sum_mid_cpu(&x, a, k, i), abs, rel);
        // The summation order is fixed: a second run is bit-identical.
        assert_eq!(got, v(&ops::sum_mid(&xt, a, k, i).unwrap()), "sum_mid [{a},{k},{i}] deterministic");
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
        let xt = t(&x, &[r, c]);
        let rows_want = sum_mid_cpu(&x, 1, r, c);
        let cols_want = sum_mid_cpu(&x, r, c, 1);
        let all_want: f64 = x.iter().map(|&e| e as f64).sum();
        let (ar, rr) = sum_tol(r);
        let (ac, rc) = sum_tol(c);
        let (aa, ra) = sum_tol(r * c);
        let sr = ops::sum_rows(&xt).unwrap();
        assert_eq!(sr.shape(), &[c]);
        assert_close(&format!("sum_rows [{r},{c}]"), &v(&sr), &rows_want, ar, rr);
        let sc = ops::sum_cols(&xt).unwrap();
        assert_eq!(sc.shape(), &[r]);
        assert_close(&format!("sum_cols [{r},{c}]"), &v(&sc), &cols_want, ac, rc);
        let sa = ops::sum_all(&xt).unwrap();
        assert_eq!(sa.shape(), &[1]);
        assert_close(&format!("sum_all [{r},{c}]"), &v(&sa), &[all_want as f32], aa, ra);
        if r > 0 && c > 0 {
            let mr: Vec<f32> = rows_want.iter().map(|s| s / r as f32).collect();
            assert_close(&format!("mean_rows [{r},{c}]"), &v(&ops::mean_rows(&xt).unwrap()), &mr, ar, rr);
            let ma = (all_want / (r * c) as f64) as f32;
            assert_close(&format!("mean_all [{r},{c}]"), &v(&ops::mean_all(&xt).unwrap()), &[ma], aa, ra);
        }
    }
}

#[test]
fn expand_mid_and_repeat_rows_match_cpu() {
    let _g = shared();
    for (si, &(a, k, i)) in [(1, 1, 1), (3, 7, 5), (2, 257, 3), (1, 300, 1), (33, 3, 1), (2, 0, 3)].iter().enumerate() {
        let x = randn(a * i, 90 + si as u64);
        let got = ops::expand_mid(&t(&x, &[a, i]), a, k, i).unwrap();
        assert_eq!(got.shape(), &[a, k, i]);
        let want: Vec<f32> = (0..a * k * i).map(|tt| x[(tt / (k * i)) * i + tt % i]).collect();
        // Tolerance: exact (a copy).
        assert_eq!(v(&got), want, "expand_mid [{a},{k},{i}]");
    }
    let row = randn(7, 5);
    let got = ops::repeat_rows(&t(&row, &[7]), 33).unwrap();
    assert_eq!(got.shape(), &[33, 7]);
    assert_eq!(v(&got), row.repeat(33), "repeat_rows");
}

#[test]
fn argmax_and_max_mid_pick_the_first_maximum() {
    let _g = shared();
    let mut r = rng(7);
    for &(a, k, i) in &[(1, 1, 1), (3, 7, 5), (2, 257, 3), (1, 300, 1), (5, 33, 7)] {
        // Values from {0, 1, 2, 3}: ties for the maximum are everywhere.
        let x: Vec<f32> = (0..a * k * i).map(|_| r.random_range(0..4) as f32).collect();
        let xt = t(&x, &[a * k * i]);
        let (want_v, want_i) = max_mid_cpu(&x, a, k, i);
        // Tolerance: exact.
        assert_eq!(argmax_mid(&xt, a, k, i).unwrap().to_vec_u32().unwrap(), want_i, "argmax [{a},{k},{i}]");
        let (vals, idx) = ops::max_mid(&xt, a, k, i).unwrap();
        assert_eq!(v(&vals), want_v, "max_mid values [{a},{k},{i}]");
        assert_eq!(idx.to_vec_u32().unwrap(), want_i, "max_mid idx [{a},{k},{i}]");
    }
    // All equal: index 0 everywhere; negative values.
    let x = vec![-2.0f32; 3 * 9 * 2];
    assert_eq!(argmax_mid(&t(&x, &[54]), 3, 9, 2).unwrap().to_vec_u32().unwrap(), vec![0; 6]);
    // An empty axis has no maximum: an error, not a panic.
    assert!(matches!(argmax_mid(&t(&[], &[0]), 2, 0, 3), Err(EngineError::Shape { .. })));
}

#[test]
fn gather_and_scatter_mid_match_cpu() {
    let _g = shared();
    let mut r = rng(8);
    for (si, &(a, k, i)) in [(1, 1, 1), (3, 7, 5), (2, 257, 3), (1, 300, 1), (33, 2, 9)].iter().enumerate() {
        let x = randn(a * k * i, 100 + si as u64);
        let idx: Vec<u32> = (0..a * i).map(|_| r.random_range(0..k as u32)).collect();
        let it = Tensor::from_u32(&idx, &[a, i]).unwrap();
        let g = gather_mid(&t(&x, &[a, k, i]), &it, a, k, i).unwrap();
        assert_eq!(g.shape(), &[a, i]);
        let want: Vec<f32> = (0..a * i).map(|s| x[((s / i) * k + idx[s] as usize) * i + s % i]).collect();
        // Tolerance: exact (copies).
        assert_eq!(v(&g), want, "gather_mid [{a},{k},{i}]");
        let y = randn(a * i, 200 + si as u64);
        let s = scatter_mid(&t(&y, &[a, i]), &it, a, k, i).unwrap();
        assert_eq!(s.shape(), &[a, k, i]);
        let want: Vec<f32> = (0..a * k * i)
            .map(|tt| {
                let (aa, kk, ii) = (tt / (k * i), (tt / i) % k, tt % i);
                if idx[aa * i + ii] as usize == kk {
                    y[aa * i + ii]
                } else {
                    0.0
                }
            })
            .collect();
        assert_eq!(v(&s), want, "scatter_mid [{a},{k},{i}]");
    }
}

// ---------------------------------------------------------------------------------
// Matrix products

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
            let c = ops::matmul(&t(&a, &ashape), &t(&b, &bshape), ta, tb).unwrap();
            assert_eq!(c.shape(), &[m, n]);
            let want = matmul_cpu(&a, &b, None, m, n, k, ta, tb, false);
            let (abs, rel) = dot_tol(k);
            let got = v(&c);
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
            let y = ops::linear(&t(&x, &[m, k]), &t(&w, &[k, n]), &t(&b, &[n]), relu).unwrap();
            let want = matmul_cpu(&x, &w, Some(&b), m, n, k, false, false, relu);
            let (abs, rel) = dot_tol(k);
            let got = v(&y);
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
// Columns

#[test]
fn slice_pad_concat_cols_match_cpu() {
    let _g = shared();
    for (si, &(r, c)) in [(1, 1), (3, 7), (257, 3), (2, 300), (0, 4)].iter().enumerate() {
        let x = randn(r * c, 800 + si as u64);
        let xt = t(&x, &[r, c]);
        // Tolerance: exact (copies).
        for (start, len) in [(0, c), (0, c / 2), (c / 3, c - c / 3), (c, 0)] {
            let s = ops::slice_cols(&xt, start, len).unwrap();
            assert_eq!(s.shape(), &[r, len]);
            let want: Vec<f32> = (0..r).flat_map(|i| x[i * c + start..i * c + start + len].to_vec()).collect();
            assert_eq!(v(&s), want, "slice_cols [{r},{c}] {start}+{len}");
        }
        for (start, total) in [(0, c), (2, c + 5), (1, c + 1)] {
            let p = ops::pad_cols(&xt, start, total).unwrap();
            assert_eq!(p.shape(), &[r, total]);
            let mut want = vec![0f32; r * total];
            for i in 0..r {
                want[i * total + start..i * total + start + c].copy_from_slice(&x[i * c..(i + 1) * c]);
            }
            assert_eq!(v(&p), want, "pad_cols [{r},{c}] at {start} of {total}");
        }
        let y = randn(r * 2, 900 + si as u64);
        let z = randn(r * 5, 950 + si as u64);
        let e: Vec<f32> = Vec::new();
        let cat = ops::concat_cols(&[&xt, &t(&y, &[r, 2]), &t(&e, &[r, 0]), &t(&z, &[r, 5])]).unwrap();
        assert_eq!(cat.shape(), &[r, c + 7]);
        let want: Vec<f32> = (0..r)
            .flat_map(|i| {
                let mut row = x[i * c..(i + 1) * c].to_vec();
                row.extend_from_slice(&y[i * 2..(i + 1) * 2]);
                row.extend_from_slice(&z[i * 5..(i + 1) * 5]);
                row
            })
            .collect();
        assert_eq!(v(&cat), want, "concat_cols [{r},{c}]");
    }
}

// ---------------------------------------------------------------------------------
// Dropout

#[test]
fn dropout_matches_the_cpu_mask() {
    let _g = shared();
    for (si, &n) in SIZES.iter().enumerate() {
        let x = away_from_zero(&randn(n, 1000 + si as u64), 0.01);
        for (p, seed) in [(0.0f32, 1u32), (0.3, 7), (0.5, 12345), (0.9, 0xdead_beef)] {
            let got = v(&ops::dropout(&t(&x, &[n]), p, seed).unwrap());
            for (i, (&g, &xi)) in got.iter().zip(&x).enumerate() {
                if dropout_keep_cpu(seed, i as u32, p) {
                    // Tolerance: rel 1e-6 (one division, up to 2.5 ulp).
                    let want = xi / (1.0 - p);
                    assert!(
                        (g - want).abs() <= 1e-6 * want.abs(),
                        "dropout p={p} seed={seed} n={n} [{i}]: got {g}, want {want}"
                    );
                } else {
                    assert_eq!(g, 0.0, "dropout p={p} seed={seed} n={n} [{i}] dropped");
                }
            }
        }
    }
}

#[test]
fn dropout_keeps_about_one_minus_p() {
    let _g = shared();
    let n = 100_000;
    let ones = t(&vec![1.0; n], &[n]);
    for (p, seed) in [(0.1f32, 3u32), (0.5, 4), (0.8, 5)] {
        let got = v(&ops::dropout(&ones, p, seed).unwrap());
        let kept = got.iter().filter(|&&g| g != 0.0).count() as f64 / n as f64;
        // Tolerance: 5 standard deviations of a binomial proportion.
        let sd = ((p * (1.0 - p)) as f64 / n as f64).sqrt();
        assert!((kept - (1.0 - p as f64)).abs() < 5.0 * sd, "p={p}: kept {kept}, want {} +- {}", 1.0 - p, 5.0 * sd);
        // The mask depends on the seed.
        let other = v(&ops::dropout(&ones, p, seed + 1).unwrap());
        assert_ne!(got, other, "p={p}: seeds {seed} and {} give the same mask", seed + 1);
    }
    assert!(ops::dropout(&ones, 1.0, 0).is_err(), "p = 1 is rejected");
    assert!(ops::dropout(&ones, -0.1, 0).is_err(), "p < 0 is rejected");
}

// ---------------------------------------------------------------------------------
// Batch norm

/// Training-mode batch norm in f64: (y, batch mean, biased batch variance).
fn bn_train_cpu(
    x: &[f32],
    r: usize,
    c: usize,
    gamma: &[f32],
    beta: &[f32],
    eps: f64,
) -> (Vec<f32>, Vec<f64>, Vec<f64>) {
    let mut mean = vec![0f64; c];
    let mut var = vec![0f64; c];
    for j in 0..c {
        mean[j] = (0..r).map(|i| x[i * c + j] as f64).sum::<f64>() / r as f64;
        var[j] = (0..r).map(|i| (x[i * c + j] as f64 - mean[j]).powi(2)).sum::<f64>() / r as f64;
    }
    let y = (0..r * c)
        .map(|e| {
            let j = e % c;
            ((x[e] as f64 - mean[j]) / (var[j] + eps).sqrt() * gamma[j] as f64 + beta[j] as f64) as f32
        })
        .collect();
    (y, mean, var)
}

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
            let y = bn.forward(&t(&x, &[r, c]), true).unwrap();
            let (want, mean, var) = bn_train_cpu(&x, r, c, &gamma, &beta, eps);
            // Tolerance: abs 1e-4 + rel 1e-4 (f32 statistics; with r = 1 the variance is 0
            // and 1/sqrt(eps) amplifies rounding of x - mean, which is exactly 0 here).
            assert_close(&format!("batch norm train [{r},{c}] step {step}"), &v(&y), &want, 1e-4, 1e-4);
            // Running stats: (1 - m) * old + m * batch, the variance unbiased (r / (r - 1)),
            // with m = 1 / min(batches seen, 1 / momentum): plain means over the first batches.
            let m = 1.0 / ((step + 1) as f64).min(1.0 / m0);
            let unbiased = r as f64 / (r.max(2) - 1) as f64;
            for j in 0..c {
                rm[j] = (1.0 - m) * rm[j] + m * mean[j];
                rv[j] = (1.0 - m) * rv[j] + m * var[j] * unbiased;
            }
            // Tolerance: abs 1e-6 + rel 1e-5.
            assert_close_f64(&format!("running mean [{r},{c}] step {step}"), &v(&bn.running_mean), &rm, 1e-6, 1e-5);
            assert_close_f64(&format!("running var [{r},{c}] step {step}"), &v(&bn.running_var), &rv, 1e-6, 1e-5);
        }
        // forward_train without update leaves the running stats alone.
        let before = (v(&bn.running_mean), v(&bn.running_var));
        bn.forward_train(&t(&randn(r * c, 1300), &[r, c]), false).unwrap();
        assert_eq!((v(&bn.running_mean), v(&bn.running_var)), before, "no update");
        // Inference mode: the running statistics.
        let x = randn(r * c, 1400 + si as u64);
        let y = v(&bn.forward(&t(&x, &[r, c]), false).unwrap());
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
// Adam

#[test]
fn adam_matches_cpu_over_three_steps() {
    let _g = shared();
    let cfg = AdamConfig { lr: 1e-2, ..AdamConfig::default() };
    let sizes = [1usize, 7, 300];
    let init: Vec<Vec<f32>> = sizes.iter().enumerate().map(|(i, &n)| randn(n, 1500 + i as u64)).collect();
    let params: Vec<Param> = init
        .iter()
        .enumerate()
        .map(|(i, d)| Param { name: format!("p{i}"), tensor: Tensor::param(d, &[d.len()]).unwrap() })
        .collect();
    let mut adam = Adam::new(params.clone(), cfg).unwrap();
    let mut cpu_p = init.clone();
    let mut cpu_m: Vec<Vec<f32>> = sizes.iter().map(|&n| vec![0.0; n]).collect();
    let mut cpu_v = cpu_m.clone();
    for step in 1..=3u64 {
        let grads: Vec<Vec<f32>> =
            sizes.iter().enumerate().map(|(i, &n)| randn(n, 1600 + 10 * step + i as u64)).collect();
        let gt: Vec<Tensor> = grads.iter().map(|g| t(g, &[g.len()])).collect();
        adam.step(&gt).unwrap();
        for i in 0..sizes.len() {
            adam_cpu(&mut cpu_p[i], &grads[i], &mut cpu_m[i], &mut cpu_v[i], cfg, step);
        }
        for i in 0..sizes.len() {
            // Tolerance: abs 1e-6 + rel 1e-5 (f32 kernel vs the f64 reference; each step
            // moves a parameter by about lr = 1e-2).
            assert_close(&format!("adam p{i} step {step}"), &v(&params[i].tensor), &cpu_p[i], 1e-6, 1e-5);
            assert_close(&format!("adam m{i} step {step}"), &v(&adam.m[i]), &cpu_m[i], 1e-7, 1e-5);
            assert_close(&format!("adam v{i} step {step}"), &v(&adam.v[i]), &cpu_v[i], 1e-9, 1e-5);
        }
    }
    assert_eq!(adam.step, 3);
    // Wrong gradient count or shape: an error.
    assert!(adam.step(&[t(&[0.0], &[1])]).is_err());
    let wrong: Vec<Tensor> = sizes.iter().map(|&n| t(&vec![0.0; n + 1], &[n + 1])).collect();
    assert!(adam.step(&wrong).is_err());
}

/// Adam with several gradient contributions per parameter (one per use, as
/// `grad_parts` returns them) and none for one: the update of the summed gradient, in one
/// dispatch, bitwise the same as the unfused path (sums first, one dispatch per
/// parameter), and both against the CPU reference.
#[test]
fn adam_sums_gradient_parts_in_one_dispatch() {
    let _g = exclusive();
    let cfg = AdamConfig { lr: 1e-2, ..AdamConfig::default() };
    let sizes = [1usize, 7, 300, 64];
    let counts = [3usize, 1, 2, 0];
    let init: Vec<Vec<f32>> = sizes.iter().enumerate().map(|(i, &n)| randn(n, 1700 + i as u64)).collect();
    let make = || -> (Vec<Param>, Adam) {
        let params: Vec<Param> = init
            .iter()
            .enumerate()
            .map(|(i, d)| Param { name: format!("p{i}"), tensor: Tensor::param(d, &[d.len()]).unwrap() })
            .collect();
        let adam = Adam::new(params.clone(), cfg).unwrap();
        (params, adam)
    };
    let (fused_p, mut fused) = make();
    let (unfused_p, mut unfused) = make();
    let mut cpu_p = init.clone();
    let mut cpu_m: Vec<Vec<f32>> = sizes.iter().map(|&n| vec![0.0; n]).collect();
    let mut cpu_v = cpu_m.clone();
    for step in 1..=3u64 {
        let parts: Vec<Vec<Vec<f32>>> = sizes
            .iter()
            .zip(counts)
            .enumerate()
            .map(|(i, (&n, c))| (0..c).map(|k| randn(n, 1800 + 100 * step + 10 * i as u64 + k as u64)).collect())
            .collect();
        let tensors: Vec<Vec<Tensor>> = parts.iter().map(|ps| ps.iter().map(|g| t(g, &[g.len()])).collect()).collect();
        let before = gpu().unwrap().stats().dispatches;
        fused.step_parts(&tensors).unwrap();
        assert_eq!(gpu().unwrap().stats().dispatches - before, 1, "one Adam dispatch for every parameter");
        logan_engine::set_fused(false);
        let r = unfused.step_parts(&tensors);
        logan_engine::set_fused(true);
        r.unwrap();
        for i in 0..sizes.len() {
            // The f32 sum in order, as the kernel and `grad` make it.
            let mut g = vec![0f32; sizes[i]];
            for p in &parts[i] {
                g.iter_mut().zip(p).for_each(|(a, b)| *a += b);
            }
            adam_cpu(&mut cpu_p[i], &g, &mut cpu_m[i], &mut cpu_v[i], cfg, step);
        }
        for i in 0..sizes.len() {
            let got = v(&fused_p[i].tensor);
            assert_eq!(got, v(&unfused_p[i].tensor), "p{i} step {step}: fused and unfused");
            assert_eq!(v(&fused.m[i]), v(&unfused.m[i]), "m{i} step {step}: fused and unfused");
            assert_eq!(v(&fused.v[i]), v(&unfused.v[i]), "v{i} step {step}: fused and unfused");
            // Tolerance as above.
            assert_close(&format!("adam parts p{i} step {step}"), &got, &cpu_p[i], 1e-6, 1e-5);
            assert_close(&format!("adam parts m{i} step {step}"), &v(&fused.m[i]), &cpu_m[i], 1e-7, 1e-5);
        }
    }
    // The moments are views of one arena: writing one (a checkpoint restore) leaves the
    // others alone and is what the next step reads.
    let others: Vec<Vec<f32>> = fused.m.iter().map(v).collect();
    fused.m[2].write_f32(&vec![0.5; 300]).unwrap();
    assert_eq!(v(&fused.m[2]), vec![0.5; 300]);
    for i in [0, 1, 3] {
        assert_eq!(v(&fused.m[i]), others[i], "m{i} after writing m2");
    }
}

// ---------------------------------------------------------------------------------
// Losses and norms

#[test]
fn l1_mse_and_row_norm_match_cpu() {
    let _g = shared();
    for (si, &(r, c)) in [(1, 1), (3, 7), (257, 3), (2, 300)].iter().enumerate() {
        let a = randn(r * c, 1700 + si as u64);
        let b = randn(r * c, 1800 + si as u64);
        let (at, bt) = (t(&a, &[r, c]), t(&b, &[r, c]));
        let n = (r * c) as f64;
        let l1: f64 = a.iter().zip(&b).map(|(&x, &y)| (x as f64 - y as f64).abs()).sum::<f64>() / n;
        let mse: f64 = a.iter().zip(&b).map(|(&x, &y)| (x as f64 - y as f64).powi(2)).sum::<f64>() / n;
        // Tolerance: abs 1e-6 + rel 1e-5.
        assert_close_f64(&format!("l1_loss [{r},{c}]"), &v(&ops::l1_loss(&at, &bt).unwrap()), &[l1], 1e-6, 1e-5);
        assert_close_f64(&format!("mse_loss [{r},{c}]"), &v(&ops::mse_loss(&at, &bt).unwrap()), &[mse], 1e-6, 1e-5);
        // row_norm with the first row zeroed.
        let mut x = a.clone();
        x[..c].fill(0.0);
        let norms: Vec<f64> =
            (0..r).map(|i| x[i * c..(i + 1) * c].iter().map(|&e| (e as f64).powi(2)).sum::<f64>().sqrt()).collect();
        let xp = Tensor::param(&x, &[r, c]).unwrap();
        let nt = ops::row_norm(&xp).unwrap();
        assert_eq!(nt.shape(), &[r]);
        // Tolerance: abs 1e-6 + rel 1e-5.
        assert_close_f64(&format!("row_norm [{r},{c}]"), &v(&nt), &norms, 1e-6, 1e-5);
        // Its gradient x / ||x|| is 0 (not NaN) on the zero row.
        let g = v(&logan_engine::grad(&ops::sum_all(&nt).unwrap(), &[&xp], false).unwrap()[0]);
        let want: Vec<f64> =
            (0..r * c).map(|e| if norms[e / c] == 0.0 { 0.0 } else { x[e] as f64 / norms[e / c] }).collect();
        assert_close_f64(&format!("row_norm grad [{r},{c}]"), &g, &want, 1e-6, 1e-5);
    }
}

// ---------------------------------------------------------------------------------
// Buffer pool, limits and errors

fn training_step(w1: &Tensor, b1: &Tensor, w2: &Tensor, b2: &Tensor, adam: &mut Adam, x: &Tensor, y: &Tensor) -> f32 {
    let h = ops::linear(x, w1, b1, true).unwrap();
    let out = ops::linear(&h, w2, b2, false).unwrap();
    let loss = ops::l1_loss(&out, y).unwrap();
    let grads = logan_engine::grad(&loss, &[w1, b1, w2, b2], false).unwrap();
    adam.step(&grads).unwrap();
    loss.item().unwrap()
}

#[test]
fn buffer_pool_reuses_buffers_across_steps() {
    let _g = exclusive();
    let (w1, b1) = (Tensor::param(&randn(12, 1), &[3, 4]).unwrap(), Tensor::param(&randn(4, 2), &[4]).unwrap());
    let (w2, b2) = (Tensor::param(&randn(8, 3), &[4, 2]).unwrap(), Tensor::param(&randn(2, 4), &[2]).unwrap());
    let params = [&w1, &b1, &w2, &b2]
        .iter()
        .enumerate()
        .map(|(i, p)| Param { name: format!("p{i}"), tensor: (*p).clone() })
        .collect();
    let mut adam = Adam::new(params, AdamConfig::default()).unwrap();
    let x = t(&randn(15, 5), &[5, 3]);
    let y = t(&randn(10, 6), &[5, 2]);
    let mut created = Vec::new();
    let mut losses = Vec::new();
    for _ in 0..3 {
        losses.push(training_step(&w1, &b1, &w2, &b2, &mut adam, &x, &y));
        gpu().unwrap().sync().unwrap();
        created.push(gpu().unwrap().stats().buffers_created);
    }
    assert!(losses.iter().all(|l| l.is_finite()));
    assert_eq!(created[1], created[0], "buffers created in step 2: {created:?}");
    assert_eq!(created[2], created[0], "buffers created in step 3: {created:?}");
}

#[test]
fn too_large_tensors_are_an_error_naming_the_tensor() {
    let _g = shared();
    // Past one storage binding ops split their work; past one buffer a tensor is refused.
    let limit = gpu().unwrap().max_buffer();
    let n = (limit / 4) as usize + 1;
    match Tensor::empty(&[n], DType::F32, "huge_activation") {
        Err(EngineError::TooLarge { tensor, bytes, limit: l }) => {
            assert_eq!(tensor, "huge_activation");
            assert_eq!(bytes, n as u64 * 4);
            assert_eq!(l, limit);
        }
        other => panic!("expected TooLarge, got {other:?}"),
    }
    let msg = Tensor::empty(&[n], DType::F32, "huge_activation").unwrap_err().to_string();
    assert!(msg.contains("huge_activation"), "{msg}");
    // An op whose output is too large fails the same way, naming its output.
    let x = t(&[1.0, 2.0], &[1, 2]);
    match ops::expand_mid(&x, 1, n, 2) {
        Err(EngineError::TooLarge { tensor, .. }) => assert_eq!(tensor, "expand"),
        other => panic!("expected TooLarge, got {other:?}"),
    }
}

#[test]
fn shape_mismatches_are_errors_not_panics() {
    let _g = shared();
    let a = t(&randn(6, 1), &[2, 3]);
    let b = t(&randn(6, 2), &[3, 2]);
    let r4 = t(&randn(4, 3), &[4]);
    let is_shape = |r: logan_engine::Result<Tensor>, what: &str| match r {
        Err(EngineError::Shape { .. }) => {}
        other => panic!("{what}: expected a shape error, got {other:?}"),
    };
    is_shape(ops::add(&a, &b), "add [2,3] + [3,2]");
    is_shape(ops::mul(&a, &r4), "mul [2,3] * [4]");
    is_shape(ops::add_row(&a, &r4), "add_row with 4 values for 3 columns");
    is_shape(ops::mul_col(&a, &r4), "mul_col with 4 values for 2 rows");
    is_shape(ops::add_row(&r4, &r4), "add_row on a vector");
    is_shape(ops::matmul(&a, &a, false, false), "matmul [2,3] x [2,3]");
    is_shape(ops::matmul(&a, &r4, false, false), "matmul with a vector");
    is_shape(ops::linear(&a, &t(&randn(12, 4), &[3, 4]), &t(&[0.0; 3], &[3]), false), "linear bias 3 for 4 outputs");
    is_shape(ops::sum_mid(&a, 2, 2, 2), "sum_mid of 6 values as [2,2,2]");
    is_shape(ops::expand_mid(&a, 2, 3, 2), "expand_mid of 6 values as [2,1,2]");
    is_shape(ops::sum_rows(&r4), "sum_rows of a vector");
    is_shape(ops::slice_cols(&a, 2, 2), "slice_cols past the end");
    is_shape(ops::pad_cols(&a, 1, 3), "pad_cols past the end");
    is_shape(ops::concat_cols(&[&a, &b]), "concat_cols with 2 and 3 rows");
    is_shape(ops::concat_cols(&[]), "concat_cols of nothing");
    is_shape(a.reshape(&[4, 2]), "reshape 6 values as [4,2]");
    is_shape(Tensor::from_f32(&[1.0, 2.0], &[3]), "from_f32 with 2 values for [3]");
    is_shape(ops::relu(&Tensor::from_u32(&[1, 2], &[2]).unwrap()), "relu of a u32 tensor");
    assert!(matches!(a.item(), Err(EngineError::Shape { .. })), "item of [2,3]");
    assert!(matches!(a.write_f32(&[0.0; 5]), Err(EngineError::Shape { .. })), "write_f32 with 5 values for 6");
    let p = Tensor::param(&randn(6, 5), &[2, 3]).unwrap();
    let y = ops::square(&p).unwrap();
    assert!(matches!(logan_engine::grad(&y, &[&p], false), Err(EngineError::Shape { .. })), "grad of a non-scalar");
    assert!(matches!(ops::max_mid(&a, 1, 4, 1), Err(EngineError::Shape { .. })), "max_mid of 6 values as [1,4,1]");
    // Nothing above left a device error behind.
    gpu().unwrap().sync().unwrap();
}
