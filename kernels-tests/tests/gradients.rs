//! Finite-difference gradient checks: GPU autodiff against central differences of an f64
//! CPU reference, for every differentiable op, then second order (gradients of
//! gradients, `create_graph = true`) through composites.
//!
//! First order: `check_gradient[_data]` contracts the op's output with random weights
//! and differences the f64 reference with h = 1e-4. Unless stated otherwise the
//! tolerance is abs 1e-4 + rel 1e-3 (f32 GPU arithmetic against an f64 reference whose
//! truncation error is O(h^2) ~ 1e-8).
//!
//! Ops with kinks (relu, abs, max) get inputs at least 0.05 away from them, so no
//! difference straddles one.

use kernels_tests::*;
use logan_engine::nn::BatchNorm;
use logan_engine::ops::reduce::{gather_mid, scatter_mid};
use logan_engine::ops::{self, elementwise::dropout_keep_cpu};
use logan_engine::{grad, Result, Tensor};
use rand::Rng;

const ABS: f64 = 1e-4;
const REL: f64 = 1e-3;

// ---------------------------------------------------------------------------------
// f64 CPU references

/// op(a) op(b) in f64; a is [m, k] (or [k, m] with ta), b is [k, n] (or [n, k] with tb).
#[allow(clippy::too_many_arguments)]
fn mm(a: &[f64], b: &[f64], m: usize, n: usize, k: usize, ta: bool, tb: bool) -> Vec<f64> {
    let mut c = vec![0.0; m * n];
    for i in 0..m {
        for j in 0..n {
            c[i * n + j] = (0..k)
                .map(|kk| {
                    let av = if ta { a[kk * m + i] } else { a[i * k + kk] };
                    let bv = if tb { b[j * k + kk] } else { b[kk * n + j] };
                    av * bv
                })
                .sum();
        }
    }
    c
}

fn sig(v: f64) -> f64 {
    1.0 / (1.0 + (-v).exp())
}

/// Training-mode batch norm in f64 (batch mean, biased variance).
fn bn64(x: &[f64], r: usize, c: usize, gamma: &[f64], beta: &[f64], eps: f64) -> Vec<f64> {
    let mut y = vec![0.0; r * c];
    for j in 0..c {
        let mean = (0..r).map(|i| x[i * c + j]).sum::<f64>() / r as f64;
        let var = (0..r).map(|i| (x[i * c + j] - mean).powi(2)).sum::<f64>() / r as f64;
        let inv = 1.0 / (var + eps).sqrt();
        for i in 0..r {
            y[i * c + j] = (x[i * c + j] - mean) * inv * gamma[j] + beta[j];
        }
    }
    y
}

fn row_norms(x: &[f64], r: usize, c: usize) -> Vec<f64> {
    (0..r).map(|i| x[i * c..(i + 1) * c].iter().map(|e| e * e).sum::<f64>().sqrt()).collect()
}

fn map(x: &[f64], f: impl Fn(f64) -> f64) -> Vec<f64> {
    x.iter().map(|&v| f(v)).collect()
}

fn positive(n: usize, seed: u64) -> Vec<f32> {
    randn(n, seed).iter().map(|v| v.abs() + 0.2).collect()
}

fn kinkless(n: usize, seed: u64) -> Vec<f32> {
    away_from_zero(&randn(n, seed), 0.05)
}

// ---------------------------------------------------------------------------------
// Unary ops

#[test]
fn grad_relu() {
    let s = vec![vec![3, 7]];
    let d = vec![kinkless(21, 1)];
    check_gradient_data("relu", &s, &d, 1, &|p| ops::relu(&p[0]), &|x| map(&x[0], |v| v.max(0.0)), 1e-4, ABS, REL);
}

#[test]
fn grad_sigmoid() {
    check_gradient("sigmoid", &[vec![3, 7]], 2, &|p| ops::sigmoid(&p[0]), &|x| map(&x[0], sig), ABS, REL);
}

#[test]
fn grad_abs() {
    let d = vec![kinkless(33, 3)];
    check_gradient_data("abs", &[vec![33]], &d, 3, &|p| ops::abs(&p[0]), &|x| map(&x[0], f64::abs), 1e-4, ABS, REL);
}

#[test]
fn grad_square() {
    check_gradient("square", &[vec![4, 5]], 4, &|p| ops::square(&p[0]), &|x| map(&x[0], |v| v * v), ABS, REL);
}

#[test]
fn grad_sqrt() {
    let d = vec![positive(20, 5)];
    check_gradient_data("sqrt", &[vec![20]], &d, 5, &|p| ops::sqrt(&p[0]), &|x| map(&x[0], f64::sqrt), 1e-4, ABS, REL);
}

#[test]
fn grad_rsqrt() {
    let d = vec![positive(20, 6)];
    check_gradient_data(
        "rsqrt",
        &[vec![20]],
        &d,
        6,
        &|p| ops::rsqrt(&p[0]),
        &|x| map(&x[0], |v| 1.0 / v.sqrt()),
        1e-4,
        ABS,
        REL,
    );
}

#[test]
fn grad_affine_and_scale() {
    check_gradient(
        "affine",
        &[vec![3, 4]],
        7,
        &|p| ops::affine(&p[0], -1.7, 0.3),
        &|x| map(&x[0], |v| -1.7 * v + 0.3),
        ABS,
        REL,
    );
    check_gradient("scale", &[vec![7]], 8, &|p| ops::scale(&p[0], 2.5), &|x| map(&x[0], |v| 2.5 * v), ABS, REL);
}

#[test]
fn grad_reshape() {
    check_gradient(
        "reshape",
        &[vec![2, 6]],
        9,
        &|p| ops::square(&p[0].reshape(&[3, 4])?),
        &|x| map(&x[0], |v| v * v),
        ABS,
        REL,
    );
}

// ---------------------------------------------------------------------------------
// Binary ops, every broadcast

fn bin64(x: &[f64], y: &[f64], r: usize, c: usize, bc: &str, f: fn(f64, f64) -> f64) -> Vec<f64> {
    (0..r * c)
        .map(|i| {
            let j = match bc {
                "same" => i,
                "row" => i % c,
                "col" => i / c,
                _ => 0,
            };
            f(x[i], y[j])
        })
        .collect()
}

type GpuBin = fn(&Tensor, &Tensor) -> Result<Tensor>;
type CpuBin = fn(f64, f64) -> f64;

#[test]
fn grad_binary_every_broadcast() {
    let (r, c) = (3, 4);
    let cases: Vec<(&str, GpuBin, &str, CpuBin)> = vec![
        ("add", ops::add, "same", |a, b| a + b),
        ("sub", ops::sub, "same", |a, b| a - b),
        ("mul", ops::mul, "same", |a, b| a * b),
        ("div", ops::div, "same", |a, b| a / b),
        ("add scalar", ops::add, "scalar", |a, b| a + b),
        ("sub scalar", ops::sub, "scalar", |a, b| a - b),
        ("mul scalar", ops::mul, "scalar", |a, b| a * b),
        ("div scalar", ops::div, "scalar", |a, b| a / b),
        ("add_row", ops::add_row, "row", |a, b| a + b),
        ("sub_row", ops::sub_row, "row", |a, b| a - b),
        ("mul_row", ops::mul_row, "row", |a, b| a * b),
        ("mul_col", ops::mul_col, "col", |a, b| a * b),
        ("sub_col", ops::sub_col, "col", |a, b| a - b),
    ];
    for (i, (name, gf, bc, cf)) in cases.into_iter().enumerate() {
        // The broadcast operand in each layout it may have: [cols] or [1, cols] for a
        // row, [rows] or [rows, 1] for a column.
        let yshapes: Vec<Vec<usize>> = match bc {
            "same" => vec![vec![r, c]],
            "row" => vec![vec![c], vec![1, c]],
            "col" => vec![vec![r], vec![r, 1]],
            _ => vec![vec![1]],
        };
        for ys in yshapes {
            let yn: usize = ys.iter().product();
            let d = vec![randn(r * c, 20 + i as u64), away_from_zero(&randn(yn, 40 + i as u64), 0.5)];
            check_gradient_data(
                &format!("{name} y{ys:?}"),
                &[vec![r, c], ys],
                &d,
                60 + i as u64,
                &|p| gf(&p[0], &p[1]),
                &|x| bin64(&x[0], &x[1], r, c, bc, cf),
                1e-4,
                ABS,
                REL,
            );
        }
    }
}

#[test]
fn grad_binary_same_tensor_twice() {
    // x * x and x + x: both inputs are one tensor, so their gradients add.
    check_gradient("x * x", &[vec![5]], 70, &|p| ops::mul(&p[0], &p[0]), &|x| map(&x[0], |v| v * v), ABS, REL);
    check_gradient("x + x", &[vec![5]], 71, &|p| ops::add(&p[0], &p[0]), &|x| map(&x[0], |v| 2.0 * v), ABS, REL);
}

// ---------------------------------------------------------------------------------
// Reductions

fn sum_mid64(x: &[f64], a: usize, k: usize, i: usize) -> Vec<f64> {
    (0..a * i).map(|s| (0..k).map(|kk| x[((s / i) * k + kk) * i + s % i]).sum()).collect()
}

#[test]
fn grad_sum_mid_rows_cols_all_means() {
    for (n, &(a, k, i)) in [(2, 3, 4), (1, 130, 2), (3, 1, 2)].iter().enumerate() {
        check_gradient(
            &format!("sum_mid [{a},{k},{i}]"),
            &[vec![a * k * i]],
            80 + n as u64,
            &|p| ops::sum_mid(&p[0], a, k, i),
            &|x| sum_mid64(&x[0], a, k, i),
            ABS,
            REL,
        );
    }
    let (r, c) = (3, 5);
    check_gradient("sum_rows", &[vec![r, c]], 84, &|p| ops::sum_rows(&p[0]), &|x| sum_mid64(&x[0], 1, r, c), ABS, REL);
    check_gradient("sum_cols", &[vec![r, c]], 85, &|p| ops::sum_cols(&p[0]), &|x| sum_mid64(&x[0], r, c, 1), ABS, REL);
    check_gradient("sum_all", &[vec![r, c]], 86, &|p| ops::sum_all(&p[0]), &|x| vec![x[0].iter().sum()], ABS, REL);
    check_gradient(
        "mean_rows",
        &[vec![r, c]],
        87,
        &|p| ops::mean_rows(&p[0]),
        &|x| map(&sum_mid64(&x[0], 1, r, c), |s| s / r as f64),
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
        &|x| (0..a * k * i).map(|t| x[0][(t / (k * i)) * i + t % i]).collect(),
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
        &|x| {
            (0..a * i)
                .map(|s| (0..k).map(|kk| x[0][((s / i) * k + kk) * i + s % i]).fold(f64::NEG_INFINITY, f64::max))
                .collect()
        },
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
    let idx2 = idx.clone();
    check_gradient(
        "gather_mid",
        &[vec![a, k, i]],
        94,
        &|p| gather_mid(&p[0], &it, a, k, i),
        &|x| (0..a * i).map(|s| x[0][((s / i) * k + idx2[s] as usize) * i + s % i]).collect(),
        ABS,
        REL,
    );
    check_gradient(
        "scatter_mid",
        &[vec![a, i]],
        95,
        &|p| scatter_mid(&p[0], &it, a, k, i),
        &|x| {
            (0..a * k * i)
                .map(|t| {
                    let (aa, kk, ii) = (t / (k * i), (t / i) % k, t % i);
                    if idx[aa * i + ii] as usize == kk {
                        x[0][aa * i + ii]
                    } else {
                        0.0
                    }
                })
                .collect()
        },
        ABS,
        REL,
    );
}

// ---------------------------------------------------------------------------------
// Matrix products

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
            &|x| mm(&x[0], &x[1], m, n, k, ta, tb),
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
    let z = mm(
        &x.iter().map(|&v| v as f64).collect::<Vec<_>>(),
        &w.iter().map(|&v| v as f64).collect::<Vec<_>>(),
        m,
        n,
        k,
        false,
        false,
    );
    let margin = z.iter().enumerate().map(|(e, v)| (v + b[e % n] as f64).abs()).fold(f64::INFINITY, f64::min);
    assert!(margin > 1e-2, "pre-activation within {margin} of 0: pick another seed");
    for relu in [false, true] {
        check_gradient_data(
            &format!("linear relu={relu}"),
            &[vec![m, k], vec![k, n], vec![n]],
            &[x.clone(), w.clone(), b.clone()],
            113,
            &|p| ops::linear(&p[0], &p[1], &p[2], relu),
            &|p| {
                let z = mm(&p[0], &p[1], m, n, k, false, false);
                (0..m * n).map(|e| z[e] + p[2][e % n]).map(|v| if relu { v.max(0.0) } else { v }).collect()
            },
            1e-4,
            ABS,
            REL,
        );
    }
}

// ---------------------------------------------------------------------------------
// Columns, dropout, batch norm, losses

#[test]
fn grad_slice_pad_concat_cols() {
    let (r, c) = (3, 5);
    check_gradient(
        "slice_cols",
        &[vec![r, c]],
        120,
        &|p| ops::slice_cols(&p[0], 1, 3),
        &|x| (0..r).flat_map(|i| x[0][i * c + 1..i * c + 4].to_vec()).collect(),
        ABS,
        REL,
    );
    check_gradient(
        "pad_cols",
        &[vec![r, c]],
        121,
        &|p| ops::pad_cols(&p[0], 2, c + 4),
        &|x| {
            (0..r)
                .flat_map(|i| {
                    let mut row = vec![0.0; c + 4];
                    row[2..2 + c].copy_from_slice(&x[0][i * c..(i + 1) * c]);
                    row
                })
                .collect()
        },
        ABS,
        REL,
    );
    check_gradient(
        "concat_cols",
        &[vec![r, 2], vec![r, 1], vec![r, 3]],
        122,
        &|p| ops::concat_cols(&[&p[0], &p[1], &p[2]]),
        &|x| {
            (0..r)
                .flat_map(|i| {
                    let mut row = x[0][i * 2..i * 2 + 2].to_vec();
                    row.push(x[1][i]);
                    row.extend_from_slice(&x[2][i * 3..i * 3 + 3]);
                    row
                })
                .collect()
        },
        ABS,
        REL,
    );
    // One input used twice in a concat: the gradients add.
    check_gradient(
        "concat_cols [x | x]",
        &[vec![r, 2]],
        123,
        &|p| ops::concat_cols(&[&p[0], &p[0]]),
        &|x| (0..r).flat_map(|i| [&x[0][i * 2..i * 2 + 2], &x[0][i * 2..i * 2 + 2]].concat()).collect(),
        ABS,
        REL,
    );
}

#[test]
fn grad_dropout() {
    let (p, seed) = (0.4f32, 77u32);
    check_gradient(
        "dropout",
        &[vec![5, 7]],
        130,
        &|t| ops::dropout(&t[0], p, seed),
        &|x| {
            x[0].iter()
                .enumerate()
                .map(|(i, &v)| if dropout_keep_cpu(seed, i as u32, p) { v / (1.0 - p as f64) } else { 0.0 })
                .collect()
        },
        ABS,
        REL,
    );
}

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
        &|p| bn64(&p[0], r, c, &p[1], &p[2], 1e-5),
        1e-4,
        ABS,
        REL,
    );
}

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
    check_gradient("row_norm", &[vec![r, c]], 160, &|p| ops::row_norm(&p[0]), &|x| row_norms(&x[0], r, c), ABS, REL);
}

// ---------------------------------------------------------------------------------
// Second order: gradients of gradients (create_graph = true)

/// For a scalar F(inputs): g = dF/d inputs[x_index] on the GPU with `create_graph`,
/// then L = sum(g * v) for a random v and h = dL/d every input, checked against
/// central differences of the f64 CPU gradient `cpu_grad` (dF/d inputs[x_index]).
/// Also checks g itself against `cpu_grad`. Tolerance: abs `tol_abs` + rel `tol_rel`.
#[allow(clippy::too_many_arguments)]
fn check_second_order(
    what: &str,
    shapes: &[Vec<usize>],
    inputs: &[Vec<f32>],
    x_index: usize,
    seed: u64,
    gpu_f: &dyn Fn(&[Tensor]) -> Result<Tensor>,
    cpu_grad: &dyn Fn(&[Vec<f64>]) -> Vec<f64>,
    tol_abs: f64,
    tol_rel: f64,
) {
    device();
    let params: Vec<Tensor> = inputs.iter().zip(shapes).map(|(d, s)| Tensor::param(d, s).unwrap()).collect();
    let f = gpu_f(&params).unwrap();
    assert_eq!(f.numel(), 1, "{what}: F must be a scalar");
    let g = grad(&f, &[&params[x_index]], true).unwrap().remove(0);
    let v = randn(g.numel(), seed);
    let vt = Tensor::from_f32(&v, g.shape()).unwrap();
    let l = ops::sum_all(&ops::mul(&g, &vt).unwrap()).unwrap();
    let refs: Vec<&Tensor> = params.iter().collect();
    let h = grad(&l, &refs, false).unwrap();

    let in64: Vec<Vec<f64>> = inputs.iter().map(|d| d.iter().map(|&e| e as f64).collect()).collect();
    let g64 = cpu_grad(&in64);
    assert_close_f64(&format!("{what}: first-order gradient"), &g.to_vec_f32().unwrap(), &g64, tol_abs, tol_rel);
    let v64: Vec<f64> = v.iter().map(|&e| e as f64).collect();
    let num = fd_grad(&|x| cpu_grad(x), &in64, &v64, 1e-4);
    for (i, (hi, ni)) in h.iter().zip(&num).enumerate() {
        assert_close_f64(
            &format!("{what}: d/d input {i} of sum(grad * v)"),
            &hi.to_vec_f32().unwrap(),
            ni,
            tol_abs,
            tol_rel,
        );
    }
}

/// dF/d inputs[x_index] of a scalar f64 function by central differences (h = 1e-4;
/// truncation ~1e-8, round-off ~1e-12), for composites whose gradient we do not write
/// by hand. Nested inside `fd_grad` (h = 1e-4) the total error stays below ~1e-6.
fn fd_scalar_grad(f: &dyn Fn(&[Vec<f64>]) -> f64, x: &[Vec<f64>], x_index: usize) -> Vec<f64> {
    fd_grad(&|p| vec![f(p)], x, &[1.0], 1e-4).swap_remove(x_index)
}

// Second-order tolerance: abs 1e-4 + rel 1e-3 (two f32 backward passes).
const ABS2: f64 = 1e-4;
const REL2: f64 = 1e-3;

#[test]
fn second_order_sigmoid_square_matmul() {
    // F(x, W) = sum(sigmoid(x W)^2); dF/dx = (2 s^2 (1 - s)) W^T with s = sigmoid(x W),
    // written by hand in f64.
    let (b, i, o) = (3, 4, 2);
    check_second_order(
        "sum(sigmoid(x W)^2)",
        &[vec![b, i], vec![i, o]],
        &[randn(b * i, 200), randn(i * o, 201)],
        0,
        202,
        &|p| ops::sum_all(&ops::square(&ops::sigmoid(&ops::matmul(&p[0], &p[1], false, false)?)?)?),
        &|p| {
            let z = mm(&p[0], &p[1], b, o, i, false, false);
            let dz: Vec<f64> = z.iter().map(|&v| 2.0 * sig(v) * sig(v) * (1.0 - sig(v))).collect();
            mm(&dz, &p[1], b, i, o, false, true)
        },
        ABS2,
        REL2,
    );
}

/// Second order through a composite given only its f64 forward (gradient by FD).
#[allow(clippy::too_many_arguments)]
fn second_order_fd(
    what: &str,
    shapes: &[Vec<usize>],
    inputs: &[Vec<f32>],
    x_index: usize,
    seed: u64,
    gpu_f: &dyn Fn(&[Tensor]) -> Result<Tensor>,
    cpu_f: &dyn Fn(&[Vec<f64>]) -> f64,
) {
    check_second_order(what, shapes, inputs, x_index, seed, gpu_f, &|p| fd_scalar_grad(cpu_f, p, x_index), ABS2, REL2);
}

#[test]
fn second_order_sqrt_and_rsqrt() {
    let (b, i, o) = (3, 4, 2);
    // F = sum(sqrt((x W)^2 + 1)) + sum(rsqrt((x W)^2 + 0.5) * (x W)).
    second_order_fd(
        "sqrt / rsqrt",
        &[vec![b, i], vec![i, o]],
        &[randn(b * i, 210), randn(i * o, 211)],
        0,
        212,
        &|p| {
            let z = ops::matmul(&p[0], &p[1], false, false)?;
            let z2 = ops::square(&z)?;
            let a = ops::sum_all(&ops::sqrt(&ops::affine(&z2, 1.0, 1.0)?)?)?;
            let c = ops::sum_all(&ops::mul(&ops::rsqrt(&ops::affine(&z2, 1.0, 0.5)?)?, &z)?)?;
            ops::add(&a, &c)
        },
        &|p| {
            let z = mm(&p[0], &p[1], b, o, i, false, false);
            z.iter().map(|v| (v * v + 1.0).sqrt() + v / (v * v + 0.5).sqrt()).sum()
        },
    );
}

#[test]
fn second_order_div_and_broadcasts() {
    let (b, i, o) = (3, 4, 2);
    let row = away_from_zero(&randn(o, 222), 0.3);
    let col = away_from_zero(&randn(b, 223), 0.3);
    // F = sum(div(sigmoid(z), z^2 + 1)) + sum(mul_col(mul_row(z, row), col)^2)
    //     + sum(sub_row(z, row)^2 * sub_col(z, col)) with z = x W, row and col trained too.
    second_order_fd(
        "div / row / col broadcasts",
        &[vec![b, i], vec![i, o], vec![o], vec![b]],
        &[randn(b * i, 220), randn(i * o, 221), row, col],
        0,
        224,
        &|p| {
            let z = ops::matmul(&p[0], &p[1], false, false)?;
            let a = ops::sum_all(&ops::div(&ops::sigmoid(&z)?, &ops::affine(&ops::square(&z)?, 1.0, 1.0)?)?)?;
            let c = ops::sum_all(&ops::square(&ops::mul_col(&ops::mul_row(&z, &p[2])?, &p[3])?)?)?;
            let d = ops::sum_all(&ops::mul(&ops::square(&ops::sub_row(&z, &p[2])?)?, &ops::sub_col(&z, &p[3])?)?)?;
            ops::add(&ops::add(&a, &c)?, &d)
        },
        &|p| {
            let z = mm(&p[0], &p[1], b, o, i, false, false);
            (0..b * o)
                .map(|e| {
                    let (r, c) = (p[2][e % o], p[3][e / o]);
                    sig(z[e]) / (z[e] * z[e] + 1.0) + (z[e] * r * c).powi(2) + (z[e] - r).powi(2) * (z[e] - c)
                })
                .sum()
        },
    );
    // Second order in the broadcast operand itself: g = dF/d row.
    second_order_fd(
        "d/d row of div / broadcasts",
        &[vec![b, o], vec![o]],
        &[randn(b * o, 225), away_from_zero(&randn(o, 226), 0.3)],
        1,
        227,
        &|p| {
            let a = ops::sum_all(&ops::square(&ops::mul_row(&p[0], &p[1])?)?)?;
            let s = ops::sum_all(&p[1])?;
            let c = ops::sum_all(&ops::div(&p[0], &ops::affine(&ops::square(&s)?, 1.0, 1.0)?)?)?;
            ops::add(&a, &c)
        },
        &|p| {
            let s: f64 = p[1].iter().sum();
            (0..b * o).map(|e| (p[0][e] * p[1][e % o]).powi(2) + p[0][e] / (s * s + 1.0)).sum()
        },
    );
}

#[test]
fn second_order_linear_relu_batch_norm() {
    let (b, i, o) = (5, 3, 4);
    let x = randn(b * i, 230);
    let w = randn(i * o, 231);
    let bias = randn(o, 232);
    let gamma: Vec<f32> = randn(o, 233).iter().map(|g| 1.0 + 0.5 * g).collect();
    let beta = randn(o, 234);
    let forward64 = move |p: &[Vec<f64>], relu_first: bool| -> Vec<f64> {
        let z = mm(&p[0], &p[1], b, o, i, false, false);
        let z: Vec<f64> = (0..b * o).map(|e| z[e] + p[2][e % o]).collect();
        let z = if relu_first { map(&z, |v| v.max(0.0)) } else { z };
        bn64(&z, b, o, &p[3], &p[4], 1e-5)
    };
    // The ReLU's inputs away from 0 at this seed (checked).
    let p64: Vec<Vec<f64>> =
        [&x, &w, &bias, &gamma, &beta].iter().map(|d| d.iter().map(|&v| v as f64).collect()).collect();
    let z = mm(&p64[0], &p64[1], b, o, i, false, false);
    let margin = (0..b * o).map(|e| (z[e] + p64[2][e % o]).abs()).fold(f64::INFINITY, f64::min);
    assert!(margin > 1e-2, "pre-activation within {margin} of 0: pick another seed");
    let bn_gpu = |p: &[Tensor], z: &Tensor| -> Result<Tensor> {
        let mut bn = BatchNorm::new("bn", o)?;
        bn.gamma = p[3].clone();
        bn.beta = p[4].clone();
        bn.forward(z, true)
    };
    // F = sum(sigmoid(BN(relu(x W + b)))^2).
    second_order_fd(
        "BN(linear relu)",
        &[vec![b, i], vec![i, o], vec![o], vec![o], vec![o]],
        &[x, w, bias, gamma, beta],
        0,
        235,
        &|p| ops::sum_all(&ops::square(&ops::sigmoid(&bn_gpu(p, &ops::linear(&p[0], &p[1], &p[2], true)?)?)?)?),
        &|p| forward64(p, true).iter().map(|&v| sig(v).powi(2)).sum(),
    );
}

#[test]
fn second_order_linear_ops_and_reductions() {
    let (b, i, o) = (3, 4, 3);
    // Distinct values for the max (the argmax must not change within the FD steps).
    let x = randn(b * i, 240);
    let w = randn(i * o, 241);
    // F = sum(concat(slice(z,0,1), pad(slice(z,1,2),1,4))^2 * 0.5)
    //   + sum(sum_mid(expand_mid(sigmoid(z)))^2) + sum(max_mid(z)^2) + sum(reshape(z)^3-ish)
    let f_gpu = |p: &[Tensor]| -> Result<Tensor> {
        let z = ops::matmul(&p[0], &p[1], false, false)?;
        let cat = ops::concat_cols(&[&ops::slice_cols(&z, 0, 1)?, &ops::pad_cols(&ops::slice_cols(&z, 1, 2)?, 1, 4)?])?;
        let a = ops::scale(&ops::sum_all(&ops::square(&cat)?)?, 0.5)?;
        let e = ops::sum_mid(&ops::expand_mid(&ops::sigmoid(&z)?, b, 2, o)?, b, 2, o)?;
        let c = ops::sum_all(&ops::square(&e)?)?;
        let (mx, _) = ops::max_mid(&z, b, o, 1)?;
        let d = ops::sum_all(&ops::square(&mx)?)?;
        let r = z.reshape(&[b * o])?;
        let q = ops::sum_all(&ops::mul(&ops::square(&r)?, &ops::sigmoid(&r)?)?)?;
        ops::add(&ops::add(&a, &c)?, &ops::add(&d, &q)?)
    };
    let f_cpu = move |p: &[Vec<f64>]| -> f64 {
        let z = mm(&p[0], &p[1], b, o, i, false, false);
        let a = 0.5 * z.iter().map(|v| v * v).sum::<f64>();
        let c: f64 = z.iter().map(|&v| (2.0 * sig(v)).powi(2)).sum();
        let d: f64 =
            (0..b).map(|r| z[r * o..(r + 1) * o].iter().cloned().fold(f64::NEG_INFINITY, f64::max).powi(2)).sum();
        let q: f64 = z.iter().map(|&v| v * v * sig(v)).sum();
        a + c + d + q
    };
    // Row maxima must be unique by a margin.
    let z = mm(
        &x.iter().map(|&v| v as f64).collect::<Vec<_>>(),
        &w.iter().map(|&v| v as f64).collect::<Vec<_>>(),
        b,
        o,
        i,
        false,
        false,
    );
    for r in 0..b {
        let mut row = z[r * o..(r + 1) * o].to_vec();
        row.sort_by(|a, b| b.partial_cmp(a).unwrap());
        assert!(row[0] - row[1] > 1e-2, "row {r}: maxima too close: {row:?}");
    }
    second_order_fd(
        "slice/pad/concat/expand/sum/max/reshape",
        &[vec![b, i], vec![i, o]],
        &[x.clone(), w.clone()],
        0,
        242,
        &f_gpu,
        &f_cpu,
    );
    second_order_fd("... d/dW", &[vec![b, i], vec![i, o]], &[x, w], 1, 243, &f_gpu, &f_cpu);
}

#[test]
fn second_order_row_norm_l1_dropout() {
    let (b, i, o) = (3, 4, 3);
    let x = randn(b * i, 250);
    let w = randn(i * o, 251);
    let target = randn(b * o, 252);
    let tt = Tensor::from_f32(&target, &[b, o]).unwrap();
    let (p_drop, seed) = (0.3f32, 9u32);
    // |x W - target| away from 0 (checked).
    let z = mm(
        &x.iter().map(|&v| v as f64).collect::<Vec<_>>(),
        &w.iter().map(|&v| v as f64).collect::<Vec<_>>(),
        b,
        o,
        i,
        false,
        false,
    );
    let margin = z.iter().zip(&target).map(|(a, t)| (a - *t as f64).abs()).fold(f64::INFINITY, f64::min);
    assert!(margin > 1e-2, "l1 residual within {margin} of 0");
    // F = sum(row_norm(z)) + l1(z, t) * sum(W^2) + sum(dropout(z)^2)
    second_order_fd(
        "row_norm / l1 / dropout",
        &[vec![b, i], vec![i, o]],
        &[x, w],
        0,
        253,
        &|p| {
            let z = ops::matmul(&p[0], &p[1], false, false)?;
            let a = ops::sum_all(&ops::row_norm(&z)?)?;
            let c = ops::mul(&ops::l1_loss(&z, &tt)?, &ops::sum_all(&ops::square(&p[1])?)?)?;
            let d = ops::sum_all(&ops::square(&ops::dropout(&z, p_drop, seed)?)?)?;
            ops::add(&ops::add(&a, &c)?, &d)
        },
        &|p| {
            let z = mm(&p[0], &p[1], b, o, i, false, false);
            let a: f64 = row_norms(&z, b, o).iter().sum();
            let l1 = z.iter().zip(&target).map(|(a, t)| (a - *t as f64).abs()).sum::<f64>() / (b * o) as f64;
            let w2: f64 = p[1].iter().map(|v| v * v).sum();
            let d: f64 =
                z.iter()
                    .enumerate()
                    .map(|(e, v)| {
                        if dropout_keep_cpu(seed, e as u32, p_drop) {
                            (v / (1.0 - p_drop as f64)).powi(2)
                        } else {
                            0.0
                        }
                    })
                    .sum();
            a + l1 * w2 + d
        },
    );
}
