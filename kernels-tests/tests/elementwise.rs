//! Elementwise ops (`ops::elementwise`, shaders/elementwise.wgsl): unary maps, binary ops
//! with every broadcast, dropout. Values against the CPU references on seeded random
//! inputs at small and awkward sizes (not multiples of the 256-wide workgroups, and
//! empty axes), each test stating its tolerance as |gpu - cpu| <= abs + rel * |cpu|; then
//! finite-difference gradient checks (see `gradient tolerances` below).

use kernels_tests::*;
use logan_engine::ops::elementwise::{binary_cpu, binary_raw, dropout_keep_cpu, unary_raw, Bcast, Binary, Unary};
use logan_engine::{gpu, ops, Result, Tensor};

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
        let xt = tensor(&x, &[n]);
        for &op in &codes {
            let (a, b) = (1.5f32, -0.25f32);
            // Recip and rsqrt are only defined away from 0 (and rsqrt for x > 0): feed them
            // |x| + 0.1 (and sign-preserving for recip).
            let input: Vec<f32> = match op {
                Unary::Recip => x.iter().map(|&v| if v < 0.0 { v - 0.1 } else { v + 0.1 }).collect(),
                Unary::Rsqrt => x.iter().map(|&v| v.abs() + 0.1).collect(),
                _ => x.clone(),
            };
            let it = if input == x { xt.clone() } else { tensor(&input, &[n]) };
            let got = values(&unary_raw(&it, op, a, b).unwrap());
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
    let x = tensor(&[0.0, -0.0, 2.0, -4.0], &[4]);
    // Tolerance: exact (0 at 0; 1/2 and -1/4 are exact in f32).
    assert_eq!(values(&unary_raw(&x, Unary::SafeRecip, 0.0, 0.0).unwrap()), vec![0.0, 0.0, 0.5, -0.25]);
    // sqrt of a negative is sqrt(max(x, 0)) = 0, not NaN.
    assert_eq!(values(&ops::sqrt(&x).unwrap()), vec![0.0, 0.0, 2f32.sqrt(), 0.0]);
}

#[test]
fn public_unary_wrappers_match_cpu() {
    let _g = shared();
    let n = 257;
    let x = randn(n, 3);
    let pos: Vec<f32> = x.iter().map(|v| v.abs() + 0.05).collect();
    let (xt, pt) = (tensor(&x, &[n]), tensor(&pos, &[n]));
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
        assert_close(name, &values(&got), &want, abs, rel);
    }
    // full: exact, incl. an empty shape.
    assert_eq!(values(&ops::full(&[3, 7], 2.5).unwrap()), vec![2.5; 21]);
    assert!(values(&ops::full(&[0, 7], 2.5).unwrap()).is_empty());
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
    let y = values(&ops::affine(&tensor(&x, &[n]), 1.0, 1.0).unwrap());
    // Tolerance: exact (small integers).
    for (i, (&g, &xi)) in y.iter().zip(&x).enumerate() {
        assert_eq!(g, xi + 1.0, "element {i}");
    }
}

// ---------------------------------------------------------------------------------
// Binary ops and broadcasting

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
            let (xt, yt) = (tensor(&x, &[r, c]), tensor(&y, &yshape));
            for op in [Binary::Add, Binary::Sub, Binary::Mul, Binary::Div, Binary::Mask] {
                let got = values(&binary_raw(&xt, &yt, op, bc).unwrap());
                let want = binary_cpu(&x, &y, r, c, op, bc);
                // Tolerance: rel 1e-6 (add/sub/mul/mask are exact; division may be 2.5 ulp).
                assert_close(&format!("{op:?} {bc:?} [{r},{c}]"), &got, &want, 0.0, 1e-6);
            }
        }
    }
}

#[test]
fn relu_mask_is_the_product_with_the_step_bit_for_bit() {
    let _g = shared();
    // What it replaces in the ReLU backward: g * step(y), two kernels. Zeros, negative
    // zeros and signs of g and y in every combination (g * 0 keeps g's sign: -0), on the
    // vec4 path (64 values) and the scalar one (33).
    for n in [64usize, 33] {
        let mut g = randn(n, 90);
        let mut y = randn(n, 91);
        for (i, (gv, yv)) in g.iter_mut().zip(y.iter_mut()).enumerate() {
            match i % 6 {
                0 => *yv = 0.0,
                1 => *yv = -0.0,
                2 => *gv = -0.0,
                _ => {}
            }
        }
        let (gt, yt) = (tensor(&g, &[n]), tensor(&y, &[n]));
        let got = values(&ops::relu_mask(&gt, &yt).unwrap());
        let want = values(&ops::mul(&gt, &unary_raw(&yt, Unary::Step, 0.0, 0.0).unwrap()).unwrap());
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&got), bits(&want), "relu_mask against g * step(y), n = {n}");
        assert!(got.iter().zip(&y).all(|(&o, &m)| (m > 0.0) || o == 0.0), "zero where y <= 0");
    }
    let bad = ops::relu_mask(&tensor(&[1.0; 4], &[4]), &tensor(&[1.0; 3], &[3]));
    assert!(bad.is_err(), "shapes must match");
}

#[test]
fn public_binary_wrappers_match_cpu() {
    let _g = shared();
    let (r, c) = (7, 33);
    let x = randn(r * c, 1);
    let y = away_from_zero(&randn(r * c, 2), 0.25);
    let row = away_from_zero(&randn(c, 3), 0.25);
    let col = away_from_zero(&randn(r, 4), 0.25);
    let (xt, yt, rt, ct, st) =
        (tensor(&x, &[r, c]), tensor(&y, &[r, c]), tensor(&row, &[c]), tensor(&col, &[r]), tensor(&[1.5], &[1]));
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
        assert_close(name, &values(&got), &want, 0.0, 1e-6);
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
            let got = values(&ops::dropout(&tensor(&x, &[n]), p, seed).unwrap());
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
    let ones = tensor(&vec![1.0; n], &[n]);
    for (p, seed) in [(0.1f32, 3u32), (0.5, 4), (0.8, 5)] {
        let got = values(&ops::dropout(&ones, p, seed).unwrap());
        let kept = got.iter().filter(|&&g| g != 0.0).count() as f64 / n as f64;
        // Tolerance: 5 standard deviations of a binomial proportion.
        let sd = ((p * (1.0 - p)) as f64 / n as f64).sqrt();
        assert!((kept - (1.0 - p as f64)).abs() < 5.0 * sd, "p={p}: kept {kept}, want {} +- {}", 1.0 - p, 5.0 * sd);
        // The mask depends on the seed.
        let other = values(&ops::dropout(&ones, p, seed + 1).unwrap());
        assert_ne!(got, other, "p={p}: seeds {seed} and {} give the same mask", seed + 1);
    }
    assert!(ops::dropout(&ones, 1.0, 0).is_err(), "p = 1 is rejected");
    assert!(ops::dropout(&ones, -0.1, 0).is_err(), "p < 0 is rejected");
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
fn grad_relu() {
    let s = vec![vec![3, 7]];
    let d = vec![kinkless(21, 1)];
    check_gradient_data("relu", &s, &d, 1, &|p| ops::relu(&p[0]), &|x| map64(&x[0], |v| v.max(0.0)), 1e-4, ABS, REL);
}

#[test]
fn grad_sigmoid() {
    check_gradient("sigmoid", &[vec![3, 7]], 2, &|p| ops::sigmoid(&p[0]), &|x| map64(&x[0], sigmoid64), ABS, REL);
}

#[test]
fn grad_abs() {
    let d = vec![kinkless(33, 3)];
    check_gradient_data("abs", &[vec![33]], &d, 3, &|p| ops::abs(&p[0]), &|x| map64(&x[0], f64::abs), 1e-4, ABS, REL);
}

#[test]
fn grad_square() {
    check_gradient("square", &[vec![4, 5]], 4, &|p| ops::square(&p[0]), &|x| map64(&x[0], |v| v * v), ABS, REL);
}

#[test]
fn grad_sqrt() {
    let d = vec![positive(20, 5)];
    check_gradient_data(
        "sqrt",
        &[vec![20]],
        &d,
        5,
        &|p| ops::sqrt(&p[0]),
        &|x| map64(&x[0], f64::sqrt),
        1e-4,
        ABS,
        REL,
    );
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
        &|x| map64(&x[0], |v| 1.0 / v.sqrt()),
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
        &|x| map64(&x[0], |v| -1.7 * v + 0.3),
        ABS,
        REL,
    );
    check_gradient("scale", &[vec![7]], 8, &|p| ops::scale(&p[0], 2.5), &|x| map64(&x[0], |v| 2.5 * v), ABS, REL);
}

#[test]
fn grad_reshape() {
    check_gradient(
        "reshape",
        &[vec![2, 6]],
        9,
        &|p| ops::square(&p[0].reshape(&[3, 4])?),
        &|x| map64(&x[0], |v| v * v),
        ABS,
        REL,
    );
}

#[test]
fn grad_relu_mask() {
    // In g: g itself where y > 0 (y away from the kink, so no difference crosses it);
    // y only masks and gets no gradient.
    let (r, c) = (3, 7);
    let d = vec![randn(r * c, 80), kinkless(r * c, 81)];
    check_gradient_data(
        "relu_mask",
        &[vec![r, c], vec![r, c]],
        &d,
        82,
        &|p| ops::relu_mask(&p[0], &p[1]),
        &|x| binary_cpu(&x[0], &x[1], r, c, Binary::Mask, Bcast::Same),
        1e-4,
        ABS,
        REL,
    );
}

type GpuBin = fn(&Tensor, &Tensor) -> Result<Tensor>;

#[test]
fn grad_binary_every_broadcast() {
    let (r, c) = (3, 4);
    use Bcast::{Col, Row, Same, Scalar};
    use Binary::{Add, Div, Mul, Sub};
    let cases: Vec<(&str, GpuBin, Bcast, Binary)> = vec![
        ("add", ops::add, Same, Add),
        ("sub", ops::sub, Same, Sub),
        ("mul", ops::mul, Same, Mul),
        ("div", ops::div, Same, Div),
        ("add scalar", ops::add, Scalar, Add),
        ("sub scalar", ops::sub, Scalar, Sub),
        ("mul scalar", ops::mul, Scalar, Mul),
        ("div scalar", ops::div, Scalar, Div),
        ("add_row", ops::add_row, Row, Add),
        ("sub_row", ops::sub_row, Row, Sub),
        ("mul_row", ops::mul_row, Row, Mul),
        ("mul_col", ops::mul_col, Col, Mul),
        ("sub_col", ops::sub_col, Col, Sub),
    ];
    for (i, (name, gf, bc, op)) in cases.into_iter().enumerate() {
        // The broadcast operand in each layout it may have: [cols] or [1, cols] for a
        // row, [rows] or [rows, 1] for a column.
        let yshapes: Vec<Vec<usize>> = match bc {
            Same => vec![vec![r, c]],
            Row => vec![vec![c], vec![1, c]],
            Col => vec![vec![r], vec![r, 1]],
            Scalar => vec![vec![1]],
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
                &|x| binary_cpu(&x[0], &x[1], r, c, op, bc),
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
    check_gradient("x * x", &[vec![5]], 70, &|p| ops::mul(&p[0], &p[0]), &|x| map64(&x[0], |v| v * v), ABS, REL);
    check_gradient("x + x", &[vec![5]], 71, &|p| ops::add(&p[0], &p[0]), &|x| map64(&x[0], |v| 2.0 * v), ABS, REL);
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
