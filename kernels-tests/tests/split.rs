//! Ops that split their work over dispatches (ops/split.rs, ops/matmul.rs `Split`):
//! with the split thresholds lowered ([`with_split_limits`]) so tiny tensors take the
//! splitting paths, every op gives what its one-dispatch path gives and what its CPU
//! reference gives.
//!
//! Tolerances: ops whose pieces are independent rows (elementwise, column copies,
//! gathers, the max-pool, row blocks of a matrix product) and the sums (which split at
//! the chunk boundaries the one-dispatch path uses) must equal the one-dispatch result
//! bit for bit. A product split over K adds its partial products in another order than
//! one loop over K, and row blocks of a product with A transposed are computed from
//! copies of A's columns with the kernel tiling the block picks (the last bit may
//! differ): both are compared with the f64 CPU reference at the matmul tolerance
//! (1e-5 (K + 1) absolute + 1e-4 relative), and split-K must be bitwise reproducible run
//! to run.
//!
//! Each test also checks that the split happened (more dispatches than one path), so the
//! tests run one at a time (the dispatch counter is the process's).

use kernels_tests::*;
use logan_engine::device::{with_split_limits, SplitLimits};
use logan_engine::nn::{self, BatchNorm, BnMode, Linear, Param};
use logan_engine::ops::bn_layer::CpuLayer;
use logan_engine::ops::elementwise::{binary_raw, unary_raw, Bcast, Binary, Unary};
use logan_engine::ops::group::{
    gather_points, gather_points_cpu, group, group_cpu, scatter_add, scatter_add_cpu, GatherIndex,
};
use logan_engine::ops::matmul::{linear, matmul_cpu, matmul_planned};
use logan_engine::ops::reduce::{argmax_mid, expand_mid, max_mid_cpu, sum_mid, sum_mid_cpu};
use logan_engine::ops::{self, chains};
use logan_engine::optim::{adam_cpu, Adam, AdamConfig};
use logan_engine::{gpu, grad, EngineError, Result, Tensor};
use rand::Rng;

/// A binding of 1 KiB (256 values) and 64 loop trips (a K range of 252).
const TINY: SplitLimits = SplitLimits { binding_bytes: 1024, loop_trips: 64 };

fn dispatches() -> u64 {
    gpu().unwrap().stats().dispatches
}

/// `f` run whole and split at `limits`: (whole, split) outputs, after checking that the
/// split run recorded more dispatches.
fn both(what: &str, limits: SplitLimits, f: &dyn Fn() -> Result<Vec<f32>>) -> (Vec<f32>, Vec<f32>) {
    let d0 = dispatches();
    let whole = f().unwrap();
    let d1 = dispatches();
    let split = with_split_limits(limits, f).unwrap();
    let d2 = dispatches();
    assert!(d2 - d1 > d1 - d0, "{what}: split run made {} dispatches, the whole one {}", d2 - d1, d1 - d0);
    (whole, split)
}

fn bitwise(what: &str, a: &[f32], b: &[f32]) {
    assert_eq!(a.len(), b.len(), "{what}: length");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert_eq!(x.to_bits(), y.to_bits(), "{what}: element {i}: {x} vs {y}");
    }
}

#[test]
fn elementwise_ops_split_bitwise() {
    let _s = exclusive();
    // 70 x 37: rows of 148 bytes, so pieces of rows start at offsets the binding
    // alignment does not allow (32 bytes on lavapipe: pieces of 6 rows go through
    // scratch copies); 2,590 values is not a multiple of 4.
    let (r, c) = (70, 37);
    let x = randn(r * c, 1);
    let y = randn(r * c, 2);
    let row = randn(c, 3);
    let col = randn(r, 4);
    let cases: Vec<(&str, Bcast, Vec<f32>, Vec<usize>)> = vec![
        ("same", Bcast::Same, y.clone(), vec![r, c]),
        ("row", Bcast::Row, row.clone(), vec![c]),
        ("col", Bcast::Col, col.clone(), vec![r]),
        ("scalar", Bcast::Scalar, vec![0.5], vec![1]),
    ];
    for (name, bc, yv, ys) in cases {
        for op in [Binary::Add, Binary::Sub, Binary::Mul, Binary::Div, Binary::Mask] {
            let f = || binary_raw(&tensor(&x, &[r, c]), &tensor(&yv, &ys), op, bc)?.to_vec_f32();
            let (whole, split) = both(&format!("binary {op:?} {name}"), TINY, &f);
            bitwise(&format!("binary {op:?} {name}"), &whole, &split);
        }
    }
    // Unary maps, with and without the vec4 path (2,590 vs 2,592 values).
    for n in [r * c, r * c + 2] {
        let xv = randn(n, 5);
        for op in [Unary::Relu, Unary::Sigmoid, Unary::Step, Unary::Affine] {
            let f = || unary_raw(&tensor(&xv, &[n]), op, 2.0, -1.0)?.to_vec_f32();
            let (whole, split) = both(&format!("unary {op:?} n={n}"), TINY, &f);
            bitwise(&format!("unary {op:?}"), &whole, &split);
            let want: Vec<f32> = xv.iter().map(|&v| op.cpu(v, 2.0, -1.0)).collect();
            // Tolerance: the shader's exp against Rust's (sigmoid), else exact.
            assert_close(&format!("unary {op:?} vs cpu"), &split, &want, 1e-6, 1e-6);
        }
        let f = || ops::full(&[n], 1.5)?.to_vec_f32();
        let (_, split) = both("full", TINY, &f);
        assert!(split.iter().all(|&v| v == 1.5));
    }
}

#[test]
fn column_copies_split_bitwise() {
    let _s = exclusive();
    let (r, a, b) = (90, 5, 11);
    let xa = randn(r * a, 10);
    let xb = randn(r * b, 11);
    let f = || {
        let cat = ops::concat_cols(&[&tensor(&xa, &[r, a]), &tensor(&xb, &[r, b])])?;
        let mut v = cat.to_vec_f32()?;
        v.extend(ops::slice_cols(&cat, 3, 9)?.to_vec_f32()?);
        v.extend(ops::pad_cols(&tensor(&xa, &[r, a]), 4, 13)?.to_vec_f32()?);
        Ok(v)
    };
    let (whole, split) = both("concat/slice/pad", TINY, &f);
    bitwise("concat/slice/pad", &whole, &split);
    // Against a CPU concat: exact copies.
    let cat: Vec<f32> =
        (0..r).flat_map(|i| xa[i * a..(i + 1) * a].iter().chain(&xb[i * b..(i + 1) * b]).copied()).collect();
    bitwise("concat vs cpu", &split[..r * (a + b)], &cat);
}

#[test]
fn reductions_split_bitwise() {
    let _s = exclusive();
    // [a, k, i] with a > 1 (pieces of slabs), a = 1 (pieces of the long axis's chunks of
    // 64) and slabs larger than a binding (each in chunks): bitwise the one-dispatch sums.
    for &(a, k, i) in &[(12, 30, 7), (1, 3000, 3), (1, 1500, 4), (3, 1500, 1)] {
        let x = randn(a * k * i, 20 + k as u64);
        let f = || sum_mid(&tensor(&x, &[a * k * i]), a, k, i)?.to_vec_f32();
        let (whole, split) = both(&format!("sum [{a},{k},{i}]"), TINY, &f);
        bitwise(&format!("sum [{a},{k},{i}]"), &whole, &split);
        // Tolerance: f32 sums against f64, 1e-6 per added value.
        assert_close("sum vs cpu", &split, &sum_mid_cpu(&x, a, k, i), 1e-6 * k as f32, 1e-5);
    }
    // Axes of up to 1,024 that the fused path sums in one pass per output: split, a slab
    // that passes the binding is summed in chunks, another order; against the CPU only.
    for &(a, k, i) in &[(1, 700, 4), (3, 500, 1)] {
        let x = randn(a * k * i, 20 + k as u64);
        let f = || sum_mid(&tensor(&x, &[a * k * i]), a, k, i)?.to_vec_f32();
        let (_, split) = both(&format!("sum [{a},{k},{i}]"), TINY, &f);
        assert_close("sum vs cpu", &split, &sum_mid_cpu(&x, a, k, i), 1e-6 * k as f32, 1e-5);
    }
    // Rows so wide that a chunk of 64 passes the binding: smaller chunks, so another
    // summation order than one dispatch's; against the CPU only.
    let (a, k, i) = (1, 700, 40);
    let x = randn(a * k * i, 25);
    let got = with_split_limits(TINY, || sum_mid(&tensor(&x, &[a * k * i]), a, k, i)?.to_vec_f32()).unwrap();
    assert_close("wide sum vs cpu", &got, &sum_mid_cpu(&x, a, k, i), 1e-6 * k as f32, 1e-5);
    for &(a, k, i) in &[(9, 40, 6), (1, 500, 3)] {
        let x = randn(a * i, 30);
        let f = || expand_mid(&tensor(&x, &[a, i]), a, k, i)?.to_vec_f32();
        let (whole, split) = both(&format!("expand [{a},{k},{i}]"), TINY, &f);
        bitwise("expand", &whole, &split);
        let want: Vec<f32> = (0..a)
            .flat_map(|aa| (0..k).flat_map(move |_| (0..i).map(move |ii| (aa, ii))))
            .map(|(aa, ii)| x[aa * i + ii])
            .collect();
        bitwise("expand vs cpu", &split, &want);
    }
    // Max over each ball, forward (argmax, gather) and backward (scatter into the ball).
    let (a, k, i) = (40, 16, 9);
    let x = randn(a * k * i, 40);
    let gw = randn(a * i, 41);
    let f = || {
        let xt = Tensor::param(&x, &[a * k, i])?;
        let (m, _) = ops::max_mid(&xt, a, k, i)?;
        let loss = ops::sum_all(&ops::mul(&m, &tensor(&gw, &[a, i]))?)?;
        let mut v = m.to_vec_f32()?;
        v.extend(grad(&loss, &[&xt], false)?[0].to_vec_f32()?);
        v.extend(argmax_mid(&tensor(&x, &[a * k * i]), a, k, i)?.to_vec_u32()?.iter().map(|&u| u as f32));
        Ok(v)
    };
    let (whole, split) = both("max_mid fwd+bwd", TINY, &f);
    bitwise("max_mid fwd+bwd", &whole, &split);
    let (vals, args) = max_mid_cpu(&x, a, k, i);
    bitwise("max vs cpu", &split[..a * i], &vals);
    let args_f: Vec<f32> = args.iter().map(|&u| u as f32).collect();
    bitwise("argmax vs cpu", &split[a * i + a * k * i..], &args_f);
}

#[test]
fn gathers_and_their_adjoint_split_bitwise() {
    let _s = exclusive();
    let (b, n, c, m, k) = (6, 50, 7, 12, 8);
    let mut r = rng(50);
    let xyz: Vec<f32> = (0..b * n * 3).map(|_| r.random_range(-0.5..0.5)).collect();
    let feats = randn(b * n * c, 51);
    let cen_idx: Vec<u32> = (0..b * m).map(|_| r.random_range(0..n as u32)).collect();
    let ball: Vec<u32> = (0..b * m * k).map(|_| r.random_range(0..n as u32)).collect();
    let g_out = randn(b * m * k * (3 + c), 52);
    // Gathers split between whole clouds: 4 KiB holds one cloud's grouped rows (3.8 KiB).
    let limits = SplitLimits { binding_bytes: 4096, ..TINY };
    let f = || {
        let xt = Tensor::param(&xyz, &[b, n, 3])?;
        let ft = Tensor::param(&feats, &[b, n, c])?;
        let cen = gather_points(&xt, &Tensor::from_u32(&cen_idx, &[b, m])?)?;
        let rows = group(&xt, Some(&ft), &cen, &Tensor::from_u32(&ball, &[b, m, k])?)?;
        let loss = ops::sum_all(&ops::mul(&rows, &tensor(&g_out, &[b * m * k, 3 + c]))?)?;
        let gs = grad(&loss, &[&xt, &ft], false)?;
        let mut v = rows.to_vec_f32()?;
        v.extend(gs[0].to_vec_f32()?);
        v.extend(gs[1].to_vec_f32()?);
        Ok(v)
    };
    let (whole, split) = both("group fwd+bwd", limits, &f);
    bitwise("group fwd+bwd", &whole, &split);
    let cen = gather_points_cpu(&xyz, &cen_idx, b, n, 3, m);
    let want = group_cpu(&xyz, Some(&feats), &cen, &ball, b, n, m, k, c);
    bitwise("group vs cpu", &split[..want.len()], &want);
    // The features' gradient is one scatter-add of the gradient's feature columns: the
    // CPU reference sums in the same order, so bit for bit.
    let gf: Vec<f32> = (0..b * m * k).flat_map(|row| g_out[row * (3 + c) + 3..(row + 1) * (3 + c)].to_vec()).collect();
    let want_gf = scatter_add_cpu(&gf, &ball, b, n, c, m * k);
    bitwise("feature gradient vs cpu", &split[split.len() - want_gf.len()..], &want_gf);
    // scatter_add on its own (its index inverted in each run, split or not).
    let g2 = randn(b * m * k * 4, 53);
    let f = || {
        let index = GatherIndex::new(&Tensor::from_u32(&ball, &[b, m * k])?, n)?;
        scatter_add(&tensor(&g2, &[b, m * k, 4]), &index)?.to_vec_f32()
    };
    let (whole, split) = both("scatter_add", limits, &f);
    bitwise("scatter_add", &whole, &split);
    bitwise("scatter_add vs cpu", &split, &scatter_add_cpu(&g2, &ball, b, n, 4, m * k));
}

#[test]
fn products_split_by_rows_bitwise() {
    let _s = exclusive();
    // Aligned shapes (matmul_sg.wgsl on llvmpipe) and odd ones (matmul.wgsl), with and
    // without bias and ReLU; A not transposed, so C splits into row blocks.
    // (B, bound whole in every piece, within the lowered binding: larger ones split over K.)
    for &(m, k, n, tb) in &[(200, 8, 32, false), (130, 4, 64, true), (75, 9, 13, false), (64, 7, 5, true)] {
        let a = randn(m * k, m as u64);
        let b = randn(k * n, m as u64 + 1);
        let bias = randn(n, m as u64 + 2);
        for (use_bias, relu) in [(false, false), (true, true)] {
            let f = || {
                let bt = tensor(&b, &if tb { [n, k] } else { [k, n] });
                let biast = tensor(&bias, &[n]);
                matmul_planned(&tensor(&a, &[m, k]), &bt, use_bias.then_some(&biast), false, tb, relu, None)?
                    .to_vec_f32()
            };
            let what = format!("{m}x{k}x{n} tb={tb} bias={use_bias} relu={relu}");
            let (whole, split) = both(&what, TINY, &f);
            bitwise(&what, &whole, &split);
            let want = matmul_cpu(&a, &b, use_bias.then_some(&bias[..]), m, n, k, false, tb, relu);
            assert_close(&what, &split, &want, 1e-5 * (k as f32 + 1.0), 1e-4);
        }
    }
}

#[test]
fn weight_gradients_split_over_k() {
    let _s = exclusive();
    // x^T g with K past the lowered loop limit (64 trips: ranges of 252) and past the
    // lowered binding: aligned (matmul_sg.wgsl) and odd (matmul.wgsl) shapes.
    for &(k, m, n) in &[(1000, 8, 32), (777, 3, 5), (2048, 16, 64)] {
        let x = randn(k * m, k as u64);
        let g = randn(k * n, k as u64 + 1);
        let f =
            || matmul_planned(&tensor(&x, &[k, m]), &tensor(&g, &[k, n]), None, true, false, false, None)?.to_vec_f32();
        let what = format!("({k}x{m})^T {k}x{n}");
        let (whole, split) = both(&what, TINY, &f);
        let want = matmul_cpu(&x, &g, None, m, n, k, true, false, false);
        let (abs, rel) = (1e-5 * (k as f32 + 1.0), 1e-4);
        assert_close(&format!("{what} split vs cpu"), &split, &want, abs, rel);
        assert_close(&format!("{what} whole vs cpu"), &whole, &want, abs, rel);
        let again = with_split_limits(TINY, f).unwrap();
        bitwise(&format!("{what} split, run twice"), &split, &again);
    }
    // With a bias and ReLU, added after the partial products are summed.
    let (k, m, n) = (600, 4, 8);
    let (x, g, bias) = (randn(k * m, 60), randn(k * n, 61), randn(n, 62));
    let got = with_split_limits(TINY, || {
        matmul_planned(&tensor(&x, &[k, m]), &tensor(&g, &[k, n]), Some(&tensor(&bias, &[n])), true, false, true, None)?
            .to_vec_f32()
    })
    .unwrap();
    let want = matmul_cpu(&x, &g, Some(&bias), m, n, k, true, false, true);
    assert_close("split-K with bias and relu", &got, &want, 1e-5 * (k as f32 + 1.0), 1e-4);
}

#[test]
fn weight_gradient_past_the_real_loop_limit() {
    let _s = exclusive();
    // K = 300,000 rows: 75,000 loop trips in one dispatch, past llvmpipe's 65,535; the
    // product splits over K on its own (on adapters without the limit it is one dispatch).
    let (k, m, n) = (300_000, 4, 4);
    let x = randn(k * m, 70);
    let g = randn(k * n, 71);
    let got = ops::matmul(&tensor(&x, &[k, m]), &tensor(&g, &[k, n]), true, false).unwrap().to_vec_f32().unwrap();
    let want = matmul_cpu(&x, &g, None, m, n, k, true, false, false);
    // Tolerance: 1e-5 per 1,000 added products (the sums are ~sqrt(K) ~ 550).
    assert_close("x^T g, K = 300,000", &got, &want, 1e-5 * (k as f32 / 1000.0 + 1.0), 1e-4);
}

#[test]
fn products_split_over_k_by_copies_and_transposed_rows() {
    let _s = exclusive();
    // K past the lowered loop limit where A's or B's K ranges are not contiguous (copied
    // out per range), and A transposed with C past the lowered binding (row blocks of C
    // from copies of A's columns). 4 KiB bindings: a row of A or B (up to 900 values)
    // must fit one, as copies are made of whole rows.
    let limits = SplitLimits { binding_bytes: 4096, ..TINY };
    for &(m, k, n, ta, tb) in &[
        (3, 700, 5, false, false),
        (6, 650, 4, false, true),
        (4, 900, 6, true, true),
        (300, 10, 40, true, false),
        (200, 12, 9, true, true),
    ] {
        let a = randn(m * k, 110 + m as u64);
        let b = randn(k * n, 111 + m as u64);
        let bias = randn(n, 112);
        let f = || {
            let at = tensor(&a, &if ta { [k, m] } else { [m, k] });
            let bt = tensor(&b, &if tb { [n, k] } else { [k, n] });
            matmul_planned(&at, &bt, Some(&tensor(&bias, &[n])), ta, tb, true, None)?.to_vec_f32()
        };
        let what = format!("{m}x{k}x{n} ta={ta} tb={tb}");
        let (whole, split) = both(&what, limits, &f);
        let want = matmul_cpu(&a, &b, Some(&bias), m, n, k, ta, tb, true);
        assert_close(&format!("{what} split vs cpu"), &split, &want, 1e-5 * (k as f32 + 1.0), 1e-4);
        assert_close(&format!("{what} whole vs cpu"), &whole, &want, 1e-5 * (k as f32 + 1.0), 1e-4);
    }
}

#[test]
fn work_that_cannot_be_cut_small_enough_is_an_error() {
    let _s = exclusive();
    // Gathers split between clouds: one cloud of 300 points (3.6 KiB) passes a 1 KiB binding.
    let x = tensor(&randn(2 * 300 * 3, 120), &[2, 300, 3]);
    let idx = Tensor::from_u32(&vec![0u32; 2 * 300], &[2, 300]).unwrap();
    match with_split_limits(TINY, || gather_points(&x, &idx)) {
        Err(EngineError::Shape { op, msg }) => {
            assert!(op == "gather_points" && msg.contains("cannot split"), "{op}: {msg}")
        }
        other => panic!("expected a shape error, got {other:?}"),
    }
    gpu().unwrap().sync().unwrap();
}

#[test]
fn layer_gradients_split_match_finite_differences() {
    let _s = exclusive();
    // Two fully connected layers, split everywhere: row blocks forward and for dx,
    // split-K for dW, chunked sums for db. (No ReLU: central differences would straddle
    // its kink somewhere among 2,400 pre-activations; its mask is checked bitwise above.)
    let (r, i, h, o) = (300, 6, 8, 5);
    let shapes = vec![vec![r, i], vec![i, h], vec![h], vec![h, o], vec![o]];
    let inputs: Vec<Vec<f32>> =
        shapes.iter().enumerate().map(|(j, s)| randn(s.iter().product(), 90 + j as u64)).collect();
    let gpu_f = |p: &[Tensor]| -> Result<Tensor> {
        let hid = linear(&p[0], &p[1], &p[2], false)?;
        linear(&hid, &p[3], &p[4], false)
    };
    let cpu_f = |p: &[Vec<f64>]| -> Vec<f64> {
        let mut hid = vec![0.0; r * h];
        for row in 0..r {
            for j in 0..h {
                let s: f64 = (0..i).map(|q| p[0][row * i + q] * p[1][q * h + j]).sum::<f64>() + p[2][j];
                hid[row * h + j] = s;
            }
        }
        let mut out = vec![0.0; r * o];
        for row in 0..r {
            for j in 0..o {
                out[row * o + j] = (0..h).map(|q| hid[row * h + q] * p[3][q * o + j]).sum::<f64>() + p[4][j];
            }
        }
        out
    };
    // Tolerance: abs 2e-4 + rel 1e-3 (f32 sums of 300 rows against f64 differences).
    let d0 = dispatches();
    with_split_limits(TINY, || {
        check_gradient_data("split layers", &shapes, &inputs, 95, &gpu_f, &cpu_f, 1e-4, 2e-4, 1e-3)
    });
    assert!(dispatches() > d0);
}

#[test]
fn paper_width_layer_gradients_match_cpu() {
    let _s = exclusive();
    // The first shared-MLP layer of SA2 at the paper's widths: 131 (xyz + SA1's 128
    // features) -> 128 with bias and ReLU, on 4,096 grouped rows (64 balls of 64), whole
    // and split (row blocks forward and for dx, dW over K ranges, db in chunks).
    let (r, i, o) = (4096, 131, 128);
    let x = randn(r * i, 100);
    let w: Vec<f32> = randn(i * o, 101).iter().map(|v| v * (6.0 / (i + o) as f32).sqrt()).collect();
    let bias: Vec<f32> = randn(o, 102).iter().map(|v| 0.1 * v).collect();
    let gy = randn(r * o, 103);
    // f64 reference: y = relu(x w + b); with m = (y > 0), dx = (g m) w^T, dW = x^T (g m),
    // db = column sums of (g m).
    let mut pre = vec![0f64; r * o];
    for row in 0..r {
        for j in 0..o {
            pre[row * o + j] =
                (0..i).map(|q| x[row * i + q] as f64 * w[q * o + j] as f64).sum::<f64>() + bias[j] as f64;
        }
    }
    let gm: Vec<f64> = pre.iter().zip(&gy).map(|(&p, &g)| if p > 0.0 { g as f64 } else { 0.0 }).collect();
    let mut dx = vec![0f64; r * i];
    let mut dw = vec![0f64; i * o];
    let mut db = vec![0f64; o];
    for row in 0..r {
        for j in 0..o {
            let gv = gm[row * o + j];
            if gv == 0.0 {
                continue;
            }
            db[j] += gv;
            for q in 0..i {
                dx[row * i + q] += gv * w[q * o + j] as f64;
                dw[q * o + j] += gv * x[row * i + q] as f64;
            }
        }
    }
    let run = || -> Result<Vec<Vec<f32>>> {
        let xt = Tensor::param(&x, &[r, i])?;
        let wt = Tensor::param(&w, &[i, o])?;
        let bt = Tensor::param(&bias, &[o])?;
        let y = linear(&xt, &wt, &bt, true)?;
        let loss = ops::sum_all(&ops::mul(&y, &tensor(&gy, &[r, o]))?)?;
        let gs = grad(&loss, &[&xt, &wt, &bt], false)?;
        let mut out = vec![y.to_vec_f32()?];
        for g in gs {
            out.push(g.to_vec_f32()?);
        }
        Ok(out)
    };
    // 256 KiB bindings (x is 2.1 MiB) and 256 loop trips (K ranges of 1,020).
    let limits = SplitLimits { binding_bytes: 256 << 10, loop_trips: 256 };
    let whole = run().unwrap();
    let split = with_split_limits(limits, run).unwrap();
    let y_cpu: Vec<f64> = pre.iter().map(|p| p.max(0.0)).collect();
    for (label, got) in [("whole", &whole), ("split", &split)] {
        // Tolerance: sums of 131 (y, dx: 128) or 4,096 (dW, db) f32 products against f64.
        assert_close_f64(&format!("{label} y"), &got[0], &y_cpu, 1e-4, 1e-4);
        assert_close_f64(&format!("{label} dx"), &got[1], &dx, 1e-4, 1e-4);
        assert_close_f64(&format!("{label} dW"), &got[2], &dw, 2e-3, 1e-4);
        assert_close_f64(&format!("{label} db"), &got[3], &db, 2e-3, 1e-4);
    }
    // Row blocks and chunked sums split at the one-dispatch boundaries: bitwise.
    bitwise("y whole vs split", &whole[0], &split[0]);
    bitwise("dx whole vs split", &whole[1], &split[1]);
    bitwise("db whole vs split", &whole[3], &split[3]);
    // The f64 reference against central differences of the loss, on weights whose
    // perturbation moves no pre-activation across the ReLU's kink. (Column j of the loss
    // is all that W[q, j] changes.)
    let h = 1e-3f64;
    let column_loss = |q: usize, j: usize, dwq: f64| -> f64 {
        (0..r)
            .map(|row| {
                let p = pre[row * o + j] + x[row * i + q] as f64 * dwq;
                p.max(0.0) * gy[row * o + j] as f64
            })
            .sum()
    };
    let mut checked = 0;
    let mut pick = rng(104);
    while checked < 12 {
        let (q, j) = (pick.random_range(0..i), pick.random_range(0..o));
        if !(0..r).all(|row| pre[row * o + j].abs() > 2.0 * h * (x[row * i + q] as f64).abs()) {
            continue;
        }
        let fd = (column_loss(q, j, h) - column_loss(q, j, -h)) / (2.0 * h);
        let want = dw[q * o + j];
        assert!((fd - want).abs() <= 1e-6 * (1.0 + fd.abs()), "dW[{q},{j}]: reference {want} vs differences {fd}");
        checked += 1;
    }
}

#[test]
fn fused_layer_past_a_binding_runs_the_split_unfused_ops() {
    let _s = exclusive();
    // 64 x 16 -> 16: x is 4 KiB, past TINY's 1 KiB binding, so the fused layer (one
    // dispatch whole) leaves the work to the unfused ops, which split. The split result
    // is bitwise that composition, and both paths match the f64 reference.
    let (r, k, n) = (64, 16, 16);
    let mut init = rng(200);
    let fc = Linear::new("fc", k, n, &mut init).unwrap();
    let bn = BatchNorm::new("bn", n).unwrap();
    bn.beta.write_f32(&randn(n, 201).iter().map(|v| 0.3 * v).collect::<Vec<_>>()).unwrap();
    let x = randn(r * k, 202);
    let gy = randn(r * n, 203);
    let drop = Some((0.2, 9));
    // (y, and the gradients of sum(y * gy) for x, W, b, gamma, beta.)
    let run = |layer: &dyn Fn(&Tensor) -> Result<Tensor>| -> Result<Vec<f32>> {
        let xt = Tensor::param(&x, &[r, k])?;
        let y = layer(&xt)?;
        let loss = ops::sum_all(&ops::mul(&y, &tensor(&gy, &[r, n]))?)?;
        let mut v = y.to_vec_f32()?;
        for g in grad(&loss, &[&xt, &fc.w, &fc.b, &bn.gamma, &bn.beta], false)? {
            v.extend(g.to_vec_f32()?);
        }
        Ok(v)
    };
    let fused = |xt: &Tensor| nn::fc_bn_relu(&fc, &bn, xt, BnMode::Batch { update: false }, drop);
    let composed = |xt: &Tensor| -> Result<Tensor> {
        let h = ops::relu(&bn.forward_train(&fc.forward(xt, false)?, false)?)?;
        ops::dropout(&h, 0.2, 9)
    };
    let (whole, split) = both("fc_bn_relu", TINY, &|| run(&fused));
    let unfused = with_split_limits(TINY, || run(&composed)).unwrap();
    bitwise("fc_bn_relu split vs the unfused ops", &split, &unfused);
    // The reference's forward (batch statistics, the same dropout mask).
    let to64 = |v: Vec<f32>| -> Vec<f64> { v.iter().map(|&e| e as f64).collect() };
    let cpu = CpuLayer { rows: r, k, n, eps: 1e-5f32 as f64, dropout: drop };
    let (w, b, gamma, beta) = (fc.w.to_vec_f32(), fc.b.to_vec_f32(), bn.gamma.to_vec_f32(), bn.beta.to_vec_f32());
    let want = cpu.forward(
        &to64(x.clone()),
        &to64(w.unwrap()),
        &to64(b.unwrap()),
        &to64(gamma.unwrap()),
        &to64(beta.unwrap()),
        None,
    );
    // Tolerance: abs 1e-4 + rel 1e-4 (batch statistics of 64 rows in f32 against f64);
    // gradients, fused against split unfused: abs 2e-4 + rel 1e-3.
    assert_close_f64("fc_bn_relu whole vs cpu", &whole[..r * n], &want.y, 1e-4, 1e-4);
    assert_close_f64("fc_bn_relu split vs cpu", &split[..r * n], &want.y, 1e-4, 1e-4);
    assert_close("fc_bn_relu gradients, whole vs split", &split[r * n..], &whole[r * n..], 2e-4, 1e-3);
}

#[test]
fn fused_chains_past_a_binding_run_their_split_compositions() {
    let _s = exclusive();
    // [64, 8] operands (2 KiB, past TINY's binding): the L1 loss, the norm penalty and
    // the row interpolation run their compositions, split; bitwise those, and the f64
    // references.
    let (r, c) = (64, 8);
    let a = randn(r * c, 210);
    let b = randn(r * c, 211);
    let alpha: Vec<f32> = randn(r, 212).iter().map(|v| v.abs().min(1.0)).collect();
    let fused = || -> Result<Vec<f32>> {
        let (at, bt) = (tensor(&a, &[r, c]), tensor(&b, &[r, c]));
        let mut v = ops::l1_loss(&at, &bt)?.to_vec_f32()?;
        v.extend(ops::norm_penalty(&at)?.to_vec_f32()?);
        v.extend(ops::lerp_rows(&at, &bt, &tensor(&alpha, &[r]))?.to_vec_f32()?);
        Ok(v)
    };
    let composed = || -> Result<Vec<f32>> {
        let (at, bt) = (tensor(&a, &[r, c]), tensor(&b, &[r, c]));
        let mut v = chains::l1_loss_composed(&at, &bt)?.to_vec_f32()?;
        v.extend(chains::norm_penalty_composed(&at)?.to_vec_f32()?);
        v.extend(chains::lerp_rows_composed(&at, &bt, &tensor(&alpha, &[r]))?.to_vec_f32()?);
        Ok(v)
    };
    let (whole, split) = both("chains", TINY, &fused);
    bitwise("chains split vs their compositions", &split, &with_split_limits(TINY, composed).unwrap());
    let (a64, b64): (Vec<f64>, Vec<f64>) =
        (a.iter().map(|&v| v as f64).collect(), b.iter().map(|&v| v as f64).collect());
    let al64: Vec<f64> = alpha.iter().map(|&v| v as f64).collect();
    let mut want = vec![chains::l1_loss_cpu(&a64, &b64), chains::norm_penalty_cpu(&a64, c)];
    want.extend(chains::lerp_rows_cpu(&a64, &b64, &al64, c));
    // Tolerance: means of 512 or 64 f32 terms against f64: abs 1e-5 + rel 1e-5.
    assert_close_f64("chains whole vs cpu", &whole, &want, 1e-5, 1e-5);
    assert_close_f64("chains split vs cpu", &split, &want, 1e-5, 1e-5);
}

#[test]
fn adam_arenas_past_a_binding_update_in_pieces() {
    let _s = exclusive();
    // Parameters of 300 and 200 values: arenas of 576 (2.3 KiB, past TINY's binding). The
    // first has two gradient contributions (two slots whole; summed first when split).
    // Two steps: split is bitwise the one-dispatch update (elementwise, and the slots sum
    // in the order of the add), and both match the f64 reference.
    let (n1, n2) = (300, 200);
    let (p1, p2) = (randn(n1, 220), randn(n2, 221));
    let (c1, c2, c3) = (randn(n1, 222), randn(n1, 223), randn(n2, 224));
    let cfg = AdamConfig { lr: 1e-2, ..AdamConfig::default() };
    let run = || -> Result<Vec<f32>> {
        let (t1, t2) = (Tensor::param(&p1, &[n1])?, Tensor::param(&p2, &[n2])?);
        let params =
            vec![Param { name: "a".into(), tensor: t1.clone() }, Param { name: "b".into(), tensor: t2.clone() }];
        let mut adam = Adam::new(params, cfg)?;
        for _ in 0..2 {
            let dot = |x: &Tensor, c: &[f32]| ops::sum_all(&ops::mul(x, &tensor(c, &[c.len()]))?);
            let loss = ops::add(&ops::add(&dot(&t1, &c1)?, &dot(&t1, &c2)?)?, &dot(&t2, &c3)?)?;
            adam.minimise(&loss)?;
        }
        let mut v = t1.to_vec_f32()?;
        v.extend(t2.to_vec_f32()?);
        for (m, w) in adam.m.iter().zip(&adam.v) {
            v.extend(m.to_vec_f32()?);
            v.extend(w.to_vec_f32()?);
        }
        Ok(v)
    };
    let adam_dispatches =
        || gpu().unwrap().dispatches_by_kernel().iter().find(|(k, _)| *k == "adam.wgsl::adam").map_or(0, |(_, n)| *n);
    let a0 = adam_dispatches();
    let (whole, split) = both("adam", TINY, &run);
    // One update a step whole; split, pieces of at most 256 values (3 of the 576). (The
    // unfused path, `LOGAN_UNFUSED=1`, updates a parameter a dispatch.)
    if logan_engine::fused() {
        assert_eq!(adam_dispatches() - a0, 2 + 2 * 3, "Adam's dispatches, whole then split");
    }
    bitwise("adam whole vs split", &whole, &split);
    // The reference: gradients c1 + c2 and c3, two steps.
    let g1: Vec<f32> = c1.iter().zip(&c2).map(|(a, b)| a + b).collect();
    let (mut q1, mut q2) = (p1.clone(), p2.clone());
    let (mut m1, mut v1, mut m2, mut v2) = (vec![0.0; n1], vec![0.0; n1], vec![0.0; n2], vec![0.0; n2]);
    for step in 1..=2 {
        adam_cpu(&mut q1, &g1, &mut m1, &mut v1, cfg, step);
        adam_cpu(&mut q2, &c3, &mut m2, &mut v2, cfg, step);
    }
    let want: Vec<f32> = [q1, q2, m1, v1, m2, v2].concat();
    // Tolerance: abs 1e-6 + rel 1e-5 (f32 moments and square roots against f64).
    assert_close("adam split vs cpu", &split, &want, 1e-6, 1e-5);
}

#[test]
fn split_pieces_find_their_cached_bind_groups() {
    let _s = exclusive();
    // The fused path caches bind groups by (pipeline, parameters, buffer ranges): a
    // repeated split op (8 pieces of one buffer) finds all of them, and pieces of one
    // buffer at different offsets are different groups (the results say so).
    let n = 2000;
    let x = randn(n, 230);
    let made = || gpu().unwrap().stats().bind_groups;
    let f = || unary_raw(&tensor(&x, &[n]), Unary::Affine, 2.0, -1.0)?.to_vec_f32();
    // (first result, bind groups it made; repeated result, bind groups it made)
    let ((first, made_first), (again, made_again)) = with_split_limits(TINY, || -> Result<_> {
        let b0 = made();
        let first = f()?;
        let b1 = made();
        let again = f()?;
        Ok(((first, b1 - b0), (again, made() - b1)))
    })
    .unwrap();
    let want: Vec<f32> = x.iter().map(|&v| Unary::Affine.cpu(v, 2.0, -1.0)).collect();
    bitwise("split affine vs cpu", &first, &want);
    bitwise("split affine, repeated", &again, &want);
    if logan_engine::fused() {
        assert!(made_first >= 8, "{made_first} bind groups for 8 pieces");
        assert_eq!(made_again, 0, "bind groups made by the repeated op");
    }
}
