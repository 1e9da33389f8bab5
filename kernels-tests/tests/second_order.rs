//! Second order: gradients of gradients (`create_graph = true`) through composites of
//! the dense ops, against central differences of f64 CPU gradients (written by hand, or
//! themselves central differences of the f64 forward).

use kernels_tests::*;
use logan_engine::nn::{batch_norm_cpu, BatchNorm};
use logan_engine::ops::elementwise::dropout_keep_cpu;
use logan_engine::ops::loss::row_norm_cpu;
use logan_engine::ops::matmul::matmul_cpu;
use logan_engine::{grad, ops, Result, Tensor};

/// The f64 CPU side of a check: dF/d inputs[x_index] written by hand, or only F (its
/// gradient then by central differences, [`fd_scalar_grad`]).
enum Cpu<'a> {
    Grad(&'a dyn Fn(&[Vec<f64>]) -> Vec<f64>),
    Forward(&'a dyn Fn(&[Vec<f64>]) -> f64),
}

/// For a scalar F(inputs): g = dF/d inputs[x_index] on the GPU with `create_graph`,
/// then L = sum(g * v) for a random v and h = dL/d every input, checked against
/// central differences of the f64 CPU gradient (dF/d inputs[x_index], from `cpu`).
/// Also checks g itself against the CPU gradient. Tolerance: abs [`ABS2`] + rel [`REL2`].
fn check_second_order(
    what: &str,
    shapes: &[Vec<usize>],
    inputs: &[Vec<f32>],
    x_index: usize,
    seed: u64,
    gpu_f: &dyn Fn(&[Tensor]) -> Result<Tensor>,
    cpu: Cpu,
) {
    let cpu_grad = |x: &[Vec<f64>]| -> Vec<f64> {
        match cpu {
            Cpu::Grad(g) => g(x),
            Cpu::Forward(f) => fd_scalar_grad(f, x, x_index),
        }
    };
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
    assert_close_f64(&format!("{what}: first-order gradient"), &g.to_vec_f32().unwrap(), &g64, ABS2, REL2);
    let v64: Vec<f64> = v.iter().map(|&e| e as f64).collect();
    let num = fd_grad(&|x| cpu_grad(x), &in64, &v64, 1e-4);
    for (i, (hi, ni)) in h.iter().zip(&num).enumerate() {
        assert_close_f64(&format!("{what}: d/d input {i} of sum(grad * v)"), &hi.to_vec_f32().unwrap(), ni, ABS2, REL2);
    }
}

/// dF/d inputs[x_index] of a scalar f64 function by central differences (h = 1e-4;
/// truncation ~1e-8, round-off ~1e-12), for composites whose gradient we do not write
/// by hand. Nested inside `fd_grad` (h = 1e-4) the total error stays below ~1e-6.
fn fd_scalar_grad(f: &dyn Fn(&[Vec<f64>]) -> f64, x: &[Vec<f64>], x_index: usize) -> Vec<f64> {
    fd_grad(&|p| vec![f(p)], x, &[1.0], 1e-4).swap_remove(x_index)
}

/// z = x W with x [b, i] and W [i, o], the product most composites below start from
/// (inputs 0 and 1).
#[derive(Clone, Copy)]
struct Xw {
    b: usize,
    i: usize,
    o: usize,
}

impl Xw {
    fn shapes(&self) -> Vec<Vec<usize>> {
        vec![vec![self.b, self.i], vec![self.i, self.o]]
    }

    /// x from `seed`, W from `seed + 1`.
    fn data(&self, seed: u64) -> Vec<Vec<f32>> {
        vec![randn(self.b * self.i, seed), randn(self.i * self.o, seed + 1)]
    }

    fn gpu(p: &[Tensor]) -> Result<Tensor> {
        ops::matmul(&p[0], &p[1], false, false)
    }

    fn cpu(&self, x: &[f64], w: &[f64]) -> Vec<f64> {
        matmul_cpu(x, w, None, self.b, self.o, self.i, false, false, false)
    }
}

// Second-order tolerance: abs 1e-4 + rel 1e-3 (two f32 backward passes).
const ABS2: f64 = 1e-4;
const REL2: f64 = 1e-3;

#[test]
fn second_order_sigmoid_square_matmul() {
    // F(x, W) = sum(sigmoid(x W)^2); dF/dx = (2 s^2 (1 - s)) W^T with s = sigmoid(x W),
    // written by hand in f64.
    let (b, i, o) = (3, 4, 2);
    let xw = Xw { b, i, o };
    check_second_order(
        "sum(sigmoid(x W)^2)",
        &xw.shapes(),
        &xw.data(200),
        0,
        202,
        &|p| ops::sum_all(&ops::square(&ops::sigmoid(&Xw::gpu(p)?)?)?),
        Cpu::Grad(&|p| {
            let z = xw.cpu(&p[0], &p[1]);
            let dz: Vec<f64> = z.iter().map(|&v| 2.0 * sigmoid64(v) * sigmoid64(v) * (1.0 - sigmoid64(v))).collect();
            matmul_cpu(&dz, &p[1], None, b, i, o, false, true, false)
        }),
    );
}

#[test]
fn second_order_sqrt_and_rsqrt() {
    let xw = Xw { b: 3, i: 4, o: 2 };
    // F = sum(sqrt((x W)^2 + 1)) + sum(rsqrt((x W)^2 + 0.5) * (x W)).
    check_second_order(
        "sqrt / rsqrt",
        &xw.shapes(),
        &xw.data(210),
        0,
        212,
        &|p| {
            let z = Xw::gpu(p)?;
            let z2 = ops::square(&z)?;
            let a = ops::sum_all(&ops::sqrt(&ops::affine(&z2, 1.0, 1.0)?)?)?;
            let c = ops::sum_all(&ops::mul(&ops::rsqrt(&ops::affine(&z2, 1.0, 0.5)?)?, &z)?)?;
            ops::add(&a, &c)
        },
        Cpu::Forward(&|p| {
            let z = xw.cpu(&p[0], &p[1]);
            z.iter().map(|v| (v * v + 1.0).sqrt() + v / (v * v + 0.5).sqrt()).sum()
        }),
    );
}

#[test]
fn second_order_div_and_broadcasts() {
    let (b, i, o) = (3, 4, 2);
    let xw = Xw { b, i, o };
    let row = away_from_zero(&randn(o, 222), 0.3);
    let col = away_from_zero(&randn(b, 223), 0.3);
    // F = sum(div(sigmoid(z), z^2 + 1)) + sum(mul_col(mul_row(z, row), col)^2)
    //     + sum(sub_row(z, row)^2 * sub_col(z, col)) with z = x W, row and col trained too.
    check_second_order(
        "div / row / col broadcasts",
        &[xw.shapes(), vec![vec![o], vec![b]]].concat(),
        &[xw.data(220), vec![row, col]].concat(),
        0,
        224,
        &|p| {
            let z = Xw::gpu(p)?;
            let a = ops::sum_all(&ops::div(&ops::sigmoid(&z)?, &ops::affine(&ops::square(&z)?, 1.0, 1.0)?)?)?;
            let c = ops::sum_all(&ops::square(&ops::mul_col(&ops::mul_row(&z, &p[2])?, &p[3])?)?)?;
            let d = ops::sum_all(&ops::mul(&ops::square(&ops::sub_row(&z, &p[2])?)?, &ops::sub_col(&z, &p[3])?)?)?;
            ops::add(&ops::add(&a, &c)?, &d)
        },
        Cpu::Forward(&|p| {
            let z = xw.cpu(&p[0], &p[1]);
            (0..b * o)
                .map(|e| {
                    let (r, c) = (p[2][e % o], p[3][e / o]);
                    sigmoid64(z[e]) / (z[e] * z[e] + 1.0) + (z[e] * r * c).powi(2) + (z[e] - r).powi(2) * (z[e] - c)
                })
                .sum()
        }),
    );
    // Second order in the broadcast operand itself: g = dF/d row.
    check_second_order(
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
        Cpu::Forward(&|p| {
            let s: f64 = p[1].iter().sum();
            (0..b * o).map(|e| (p[0][e] * p[1][e % o]).powi(2) + p[0][e] / (s * s + 1.0)).sum()
        }),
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
    let z = Xw { b, i, o }.cpu(&p64[0], &p64[1]);
    let margin = (0..b * o).map(|e| (z[e] + p64[2][e % o]).abs()).fold(f64::INFINITY, f64::min);
    assert!(margin > 1e-2, "pre-activation within {margin} of 0: pick another seed");
    let bn_gpu = |p: &[Tensor], z: &Tensor| -> Result<Tensor> {
        let mut bn = BatchNorm::new("bn", o)?;
        bn.gamma = p[3].clone();
        bn.beta = p[4].clone();
        bn.forward(z, true)
    };
    // F = sum(sigmoid(BN(relu(x W + b)))^2).
    check_second_order(
        "BN(linear relu)",
        &[vec![b, i], vec![i, o], vec![o], vec![o], vec![o]],
        &[x, w, bias, gamma, beta],
        0,
        235,
        &|p| ops::sum_all(&ops::square(&ops::sigmoid(&bn_gpu(p, &ops::linear(&p[0], &p[1], &p[2], true)?)?)?)?),
        Cpu::Forward(&|p| forward64(p, true).iter().map(|&v| sigmoid64(v).powi(2)).sum()),
    );
}

#[test]
fn second_order_linear_ops_and_reductions() {
    let (b, i, o) = (3, 4, 3);
    let xw = Xw { b, i, o };
    // Distinct values for the max (the argmax must not change within the FD steps).
    let xw_data = xw.data(240);
    // F = sum(concat(slice(z,0,1), pad(slice(z,1,2),1,4))^2 * 0.5)
    //   + sum(sum_mid(expand_mid(sigmoid(z)))^2) + sum(max_mid(z)^2) + sum(reshape(z)^3-ish)
    let f_gpu = |p: &[Tensor]| -> Result<Tensor> {
        let z = Xw::gpu(p)?;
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
        let z = xw.cpu(&p[0], &p[1]);
        let a = 0.5 * z.iter().map(|v| v * v).sum::<f64>();
        let c: f64 = z.iter().map(|&v| (2.0 * sigmoid64(v)).powi(2)).sum();
        let d: f64 =
            (0..b).map(|r| z[r * o..(r + 1) * o].iter().cloned().fold(f64::NEG_INFINITY, f64::max).powi(2)).sum();
        let q: f64 = z.iter().map(|&v| v * v * sigmoid64(v)).sum();
        a + c + d + q
    };
    // Row maxima must be unique by a margin.
    let z = xw.cpu(&to64(&xw_data[0]), &to64(&xw_data[1]));
    for r in 0..b {
        let mut row = z[r * o..(r + 1) * o].to_vec();
        row.sort_by(|a, b| b.partial_cmp(a).unwrap());
        assert!(row[0] - row[1] > 1e-2, "row {r}: maxima too close: {row:?}");
    }
    check_second_order(
        "slice/pad/concat/expand/sum/max/reshape",
        &xw.shapes(),
        &xw_data,
        0,
        242,
        &f_gpu,
        Cpu::Forward(&f_cpu),
    );
    check_second_order("... d/dW", &xw.shapes(), &xw_data, 1, 243, &f_gpu, Cpu::Forward(&f_cpu));
}

#[test]
fn second_order_row_norm_l1_dropout() {
    let (b, i, o) = (3, 4, 3);
    let xw = Xw { b, i, o };
    let xw_data = xw.data(250);
    let target = randn(b * o, 252);
    let tt = Tensor::from_f32(&target, &[b, o]).unwrap();
    let (p_drop, seed) = (0.3f32, 9u32);
    // |x W - target| away from 0 (checked).
    let z = xw.cpu(&to64(&xw_data[0]), &to64(&xw_data[1]));
    let margin = z.iter().zip(&target).map(|(a, t)| (a - *t as f64).abs()).fold(f64::INFINITY, f64::min);
    assert!(margin > 1e-2, "l1 residual within {margin} of 0");
    // F = sum(row_norm(z)) + l1(z, t) * sum(W^2) + sum(dropout(z)^2)
    check_second_order(
        "row_norm / l1 / dropout",
        &xw.shapes(),
        &xw_data,
        0,
        253,
        &|p| {
            let z = Xw::gpu(p)?;
            let a = ops::sum_all(&ops::row_norm(&z)?)?;
            let c = ops::mul(&ops::l1_loss(&z, &tt)?, &ops::sum_all(&ops::square(&p[1])?)?)?;
            let d = ops::sum_all(&ops::square(&ops::dropout(&z, p_drop, seed)?)?)?;
            ops::add(&ops::add(&a, &c)?, &d)
        },
        Cpu::Forward(&|p| {
            let z = xw.cpu(&p[0], &p[1]);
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
        }),
    );
}
