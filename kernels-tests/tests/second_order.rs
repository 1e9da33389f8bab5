//! Second order: gradients of gradients (`create_graph = true`) through composites of
//! the dense ops, against central differences of f64 CPU gradients (written by hand, or
//! themselves central differences of the f64 forward).

use kernels_tests::*;
use logan_engine::nn::{batch_norm_cpu, BatchNorm};
use logan_engine::ops::elementwise::dropout_keep_cpu;
use logan_engine::ops::loss::row_norm_cpu;
use logan_engine::ops::matmul::matmul_cpu;
use logan_engine::{grad, ops, Result, Tensor};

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
            let z = matmul_cpu(&p[0], &p[1], None, b, o, i, false, false, false);
            let dz: Vec<f64> = z.iter().map(|&v| 2.0 * sigmoid64(v) * sigmoid64(v) * (1.0 - sigmoid64(v))).collect();
            matmul_cpu(&dz, &p[1], None, b, i, o, false, true, false)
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
            let z = matmul_cpu(&p[0], &p[1], None, b, o, i, false, false, false);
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
            let z = matmul_cpu(&p[0], &p[1], None, b, o, i, false, false, false);
            (0..b * o)
                .map(|e| {
                    let (r, c) = (p[2][e % o], p[3][e / o]);
                    sigmoid64(z[e]) / (z[e] * z[e] + 1.0) + (z[e] * r * c).powi(2) + (z[e] - r).powi(2) * (z[e] - c)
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
        let z = matmul_cpu(&p[0], &p[1], Some(&p[2]), b, o, i, false, false, relu_first);
        batch_norm_cpu(&z, b, o, &p[3], &p[4], 1e-5).0
    };
    // The ReLU's inputs away from 0 at this seed (checked).
    let p64: Vec<Vec<f64>> =
        [&x, &w, &bias, &gamma, &beta].iter().map(|d| d.iter().map(|&v| v as f64).collect()).collect();
    let z = matmul_cpu(&p64[0], &p64[1], None, b, o, i, false, false, false);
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
        &|p| forward64(p, true).iter().map(|&v| sigmoid64(v).powi(2)).sum(),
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
        let z = matmul_cpu(&p[0], &p[1], None, b, o, i, false, false, false);
        let a = 0.5 * z.iter().map(|v| v * v).sum::<f64>();
        let c: f64 = z.iter().map(|&v| (2.0 * sigmoid64(v)).powi(2)).sum();
        let d: f64 =
            (0..b).map(|r| z[r * o..(r + 1) * o].iter().cloned().fold(f64::NEG_INFINITY, f64::max).powi(2)).sum();
        let q: f64 = z.iter().map(|&v| v * v * sigmoid64(v)).sum();
        a + c + d + q
    };
    // Row maxima must be unique by a margin.
    let z = matmul_cpu(&to64(&x), &to64(&w), None, b, o, i, false, false, false);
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
    let z = matmul_cpu(&to64(&x), &to64(&w), None, b, o, i, false, false, false);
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
            let z = matmul_cpu(&p[0], &p[1], None, b, o, i, false, false, false);
            let a: f64 = row_norm_cpu(&z, b, o).iter().sum();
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
