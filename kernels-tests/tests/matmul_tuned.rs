//! The register-blocked matmul kernel at awkward sizes: every transpose combination, with
//! and without bias and ReLU, partial tiles on every edge, K = 0, K % 4 != 0 (the k tail),
//! unaligned rows and columns (scalar loads), narrow outputs (lanes on rows) and more row
//! blocks than one grid dimension holds.

use kernels_tests::*;
use logan_engine::ops::matmul::matmul_cpu;
use logan_engine::ops::{linear, matmul};
use logan_engine::{no_grad, Tensor};

/// f32 accumulation against the f64 reference: values in [-1, 1], so |C| <~ sqrt(k).
fn tol(k: usize) -> (f32, f32) {
    (1e-5 * (k as f32 + 1.0), 1e-4)
}

#[allow(clippy::too_many_arguments)]
fn check(m: usize, k: usize, n: usize, ta: bool, tb: bool, bias: bool, relu: bool, seed: u64) {
    let a = randn(m * k, seed);
    let b = randn(k * n, seed + 1);
    let bv = randn(n, seed + 2);
    let ashape = if ta { [k, m] } else { [m, k] };
    let bshape = if tb { [n, k] } else { [k, n] };
    let at = Tensor::from_f32(&a, &ashape).unwrap();
    let bt = Tensor::from_f32(&b, &bshape).unwrap();
    let got = no_grad(|| {
        if bias || relu {
            assert!(!ta && !tb, "linear takes x [m, k] and w [k, n]");
            let bias_t = if bias { Tensor::from_f32(&bv, &[n]).unwrap() } else { Tensor::zeros(&[n]).unwrap() };
            linear(&at, &bt, &bias_t, relu).unwrap()
        } else {
            matmul(&at, &bt, ta, tb).unwrap()
        }
    });
    assert_eq!(got.shape(), &[m, n]);
    let got = got.to_vec_f32().unwrap();
    let want = matmul_cpu(&a, &b, if bias { Some(&bv) } else { None }, m, n, k, ta, tb, relu);
    let (abs, rel) = tol(k);
    assert_close(&format!("m={m} k={k} n={n} ta={ta} tb={tb} bias={bias} relu={relu}"), &got, &want, abs, rel);
}

const SIZES: &[(usize, usize, usize)] = &[
    (1, 1, 1),
    (1, 7, 1),
    (1, 8, 33),
    (2, 3, 1),
    (3, 5, 7),
    (4, 4, 4),
    (5, 257, 129),
    (8, 12, 40),
    (13, 0, 6),
    (16, 16, 17),
    (17, 33, 9),
    (31, 6, 65),
    (33, 131, 70),
    (37, 64, 4),
    (64, 64, 64),
    (100, 4, 3),
    (129, 3, 2),
    (200, 9, 16),
    (260, 10, 5),
];

#[test]
fn all_transposes_at_awkward_sizes() {
    device();
    for (i, &(m, k, n)) in SIZES.iter().enumerate() {
        for ta in [false, true] {
            for tb in [false, true] {
                check(m, k, n, ta, tb, false, false, 10 * i as u64);
            }
        }
    }
}

#[test]
fn linear_bias_and_relu_at_awkward_sizes() {
    device();
    for (i, &(m, k, n)) in SIZES.iter().enumerate() {
        check(m, k, n, false, false, true, false, 1000 + 10 * i as u64);
        check(m, k, n, false, false, true, true, 2000 + 10 * i as u64);
        check(m, k, n, false, false, false, true, 3000 + 10 * i as u64);
    }
}

#[test]
fn k_zero_gives_bias_or_zero() {
    device();
    for &(m, n) in &[(1, 1), (5, 9), (40, 3)] {
        let x = Tensor::from_f32(&[], &[m, 0]).unwrap();
        let w = Tensor::from_f32(&[], &[0, n]).unwrap();
        let bv = randn(n, 7);
        let b = Tensor::from_f32(&bv, &[n]).unwrap();
        let y = no_grad(|| linear(&x, &w, &b, false).unwrap()).to_vec_f32().unwrap();
        let want: Vec<f32> = (0..m * n).map(|i| bv[i % n]).collect();
        assert_eq!(y, want, "k = 0 with bias, {m}x{n}");
        let z = no_grad(|| matmul(&x, &w, false, false).unwrap()).to_vec_f32().unwrap();
        assert!(z.iter().all(|&v| v == 0.0), "k = 0 without bias, {m}x{n}");
    }
}

#[test]
fn empty_outputs_are_fine() {
    device();
    let a = Tensor::from_f32(&[], &[0, 3]).unwrap();
    let b = Tensor::from_f32(&randn(6, 1), &[3, 2]).unwrap();
    let c = matmul(&a, &b, false, false).unwrap();
    assert_eq!(c.shape(), &[0, 2]);
    assert!(c.to_vec_f32().unwrap().is_empty());
}

#[test]
fn model_shapes_forward_and_backward() {
    device();
    // The grouped point MLP's layer (fewer rows than the bench) and the decoder's last.
    for &(m, k, n) in &[(4096, 128, 128), (32, 1024, 384)] {
        check(m, k, n, false, false, true, true, 5);
        check(m, n, k, false, true, false, false, 6); // dx = g W^T
        check(k, m, n, true, false, false, false, 7); // dW = x^T g
    }
}

#[test]
fn odd_widths_run_padded_on_the_subgroup_kernel() {
    device();
    let g = logan_engine::gpu().unwrap();
    // The first layers of the encoder's levels: 3 + C inputs (3, 67, 131), forward, dx, dW.
    for (i, &(m, k, n)) in [(96, 3, 32), (64, 67, 64), (48, 131, 128)].iter().enumerate() {
        let products = [(m, k, n, false, false), (m, n, k, false, true), (k, m, n, true, false)];
        for (j, &(pm, pk, pn, ta, tb)) in products.iter().enumerate() {
            // On llvmpipe (the subgroup kernel takes the aligned sizes) these are padded,
            // but for outputs under 32 wide (dx of the first level).
            if logan_engine::ops::matmul::subgroup_kernel_fits(g, 64, 64, 64, false) && pn > 4 {
                assert!(
                    logan_engine::ops::matmul::pads_to_subgroup(g, pm, pn, pk, ta),
                    "{pm}x{pn}x{pk} ta={ta} is padded"
                );
            }
            check(pm, pk, pn, ta, tb, false, false, 9000 + 10 * (3 * i + j) as u64);
        }
        check(m, k, n, false, false, true, true, 9500 + i as u64);
    }
}

#[test]
fn outer_products_are_not_padded() {
    device();
    let g = logan_engine::gpu().unwrap();
    // dx of a layer with one output (the critics' last): [128, 1] x [256, 1]^T, and the
    // same with B stored [1, 256]. One tiled dispatch, not two padded copies and a third.
    assert!(!logan_engine::ops::matmul::pads_to_subgroup(g, 128, 256, 1, false), "k = 1 is not padded");
    for (tb, seed) in [(true, 9700), (false, 9710)] {
        check(128, 1, 256, false, tb, false, false, seed);
    }
    // k = 2 still is where the kernel takes the padded sizes.
    if logan_engine::ops::matmul::subgroup_kernel_fits(g, 64, 64, 64, false) {
        assert!(logan_engine::ops::matmul::pads_to_subgroup(g, 128, 256, 2, false), "k = 2 is padded");
    }
}

#[test]
fn more_row_blocks_than_one_grid_dimension() {
    device();
    // 16 rows a workgroup: 1,048,577 rows need 65,537 row blocks, so the grid spills into z.
    let (m, k, n) = (1_048_577, 2, 20);
    check(m, k, n, false, false, true, false, 9);
}

#[test]
fn long_k_up_to_the_llvmpipe_loop_limit() {
    device();
    // 4 k a loop trip: K = 262,136 is 65,534 trips, just under llvmpipe's 65,535 (where
    // the driver would silently end the loop); K = 65,539 also runs the k tail.
    for &(m, k, n, ta) in &[(8, 65_539, 8, true), (4, 262_136, 4, false)] {
        check(m, k, n, ta, false, false, false, 11);
    }
    // Past the limit the product splits over K (tests/split.rs covers the splits).
    check(1, 262_140, 1, false, false, false, false, 12);
}

#[test]
fn every_tiling_matches_cpu() {
    use logan_engine::ops::matmul::{matmul_planned, Plan, Tile};
    device();
    // The GPU tiling (4 x 4, 64 invocations) and the other CPU ones, whatever adapter runs.
    let tiles = [
        Tile { tm: 4, tq: 1, wg: 64, lanes_on_rows: false },
        Tile { tm: 4, tq: 1, wg: 64, lanes_on_rows: true },
        Tile { tm: 8, tq: 2, wg: 8, lanes_on_rows: false },
        Tile { tm: 12, tq: 1, wg: 16, lanes_on_rows: true },
        Tile { tm: 16, tq: 2, wg: 8, lanes_on_rows: true },
    ];
    for (ti, &tile) in tiles.iter().enumerate() {
        for (i, &(m, k, n)) in [(1, 3, 1), (7, 9, 33), (33, 16, 12), (70, 5, 3), (24, 128, 64)].iter().enumerate() {
            for (ta, tb) in [(false, false), (false, true), (true, false), (true, true)] {
                let seed = 100 * ti as u64 + 10 * i as u64;
                let (a, b, bv) = (randn(m * k, seed), randn(k * n, seed + 1), randn(n, seed + 2));
                let at = Tensor::from_f32(&a, &if ta { [k, m] } else { [m, k] }).unwrap();
                let bt = Tensor::from_f32(&b, &if tb { [n, k] } else { [k, n] }).unwrap();
                let bias = Tensor::from_f32(&bv, &[n]).unwrap();
                let relu = ta == tb;
                let got = matmul_planned(&at, &bt, Some(&bias), ta, tb, relu, Some(Plan::Tiled(tile)))
                    .unwrap()
                    .to_vec_f32()
                    .unwrap();
                let want = matmul_cpu(&a, &b, Some(&bv), m, n, k, ta, tb, relu);
                let (abs, rel) = tol(k);
                assert_close(&format!("{tile:?} m={m} k={k} n={n} ta={ta} tb={tb}"), &got, &want, abs, rel);
            }
        }
    }
}

/// Whether this device runs `matmul_sg.wgsl` (8-wide subgroups); says so when not.
fn subgroup_kernel_here() -> bool {
    device();
    let g = logan_engine::gpu().unwrap();
    let here = logan_engine::ops::matmul::subgroup_kernel_fits(g, 16, 32, 4, false);
    if !here {
        eprintln!("skipped: matmul_sg.wgsl needs 8-wide subgroups ({})", g.info.name);
    }
    here
}

#[test]
fn subgroup_kernel_matches_cpu() {
    use logan_engine::ops::matmul::{matmul_planned, uniform_chunks, Plan};
    if !subgroup_kernel_here() {
        return;
    }
    // Partial row blocks (M % 16, M % 32), partial column blocks (N % 64, N % 32), one k
    // step, B in 2 to 4 uniform chunks (64 x 512, 192 x 128, 256 x 256), larger than the
    // uniform buffer (288 x 256), every transpose, bias and ReLU.
    let sizes = [
        (1, 4, 32),
        (15, 8, 36),
        (16, 4, 64),
        (17, 12, 100),
        (36, 64, 128),
        (40, 132, 68),
        (70, 16, 64),
        (24, 64, 512),
        (44, 192, 128),
        (20, 256, 256),
        (12, 288, 256),
    ];
    for (i, &(m, k, n)) in sizes.iter().enumerate() {
        for (ta, tb) in [(false, false), (false, true), (true, false), (true, true)] {
            if ta && m % 4 != 0 {
                continue;
            }
            for (rows, tq, uniform_b) in
                [(16, 1, false), (16, 2, false), (16, 1, true), (16, 2, true), (32, 2, false), (32, 1, true)]
            {
                if uniform_b && uniform_chunks(n, k, tb, tq).is_none() {
                    continue;
                }
                let seed = 1000 * i as u64 + 100 * rows as u64 + 10 * tq as u64 + uniform_b as u64;
                let (a, b, bv) = (randn(m * k, seed), randn(k * n, seed + 1), randn(n, seed + 2));
                let at = Tensor::from_f32(&a, &if ta { [k, m] } else { [m, k] }).unwrap();
                let bt = Tensor::from_f32(&b, &if tb { [n, k] } else { [k, n] }).unwrap();
                let bias = Tensor::from_f32(&bv, &[n]).unwrap();
                let (use_bias, relu) = (!seed.is_multiple_of(3), ta == tb);
                let plan = Plan::Subgroup { rows, tq, uniform_b };
                let got = matmul_planned(&at, &bt, use_bias.then_some(&bias), ta, tb, relu, Some(plan))
                    .unwrap()
                    .to_vec_f32()
                    .unwrap();
                let want = matmul_cpu(&a, &b, use_bias.then_some(&bv[..]), m, n, k, ta, tb, relu);
                let (abs, rel) = tol(k);
                assert_close(&format!("{plan:?} m={m} k={k} n={n} ta={ta} tb={tb}"), &got, &want, abs, rel);
            }
        }
    }
    // Shapes it cannot run are refused, not computed wrongly.
    let a = Tensor::from_f32(&randn(6 * 5, 1), &[6, 5]).unwrap();
    let b = Tensor::from_f32(&randn(5 * 32, 2), &[5, 32]).unwrap();
    let plan = Plan::Subgroup { rows: 16, tq: 2, uniform_b: false };
    assert!(matmul_planned(&a, &b, None, false, false, false, Some(plan)).is_err(), "K % 4 != 0 must be refused");
}

#[test]
fn uniform_chunks_give_the_storage_result_bitwise() {
    use logan_engine::ops::matmul::{matmul_planned, uniform_chunks, Plan};
    if !subgroup_kernel_here() {
        return;
    }
    // Reading B from uniform chunks keeps every sum's order (and so do 32-row blocks):
    // the same bits as from storage.
    for (i, &(m, k, n, ta, tb, chunks)) in [
        (40, 256, 256, false, false, 4),
        (32, 256, 256, false, true, 4),
        (64, 128, 256, true, false, 2),
        (24, 160, 256, false, false, 3),
    ]
    .iter()
    .enumerate()
    {
        assert_eq!(uniform_chunks(n, k, tb, 2), Some(chunks), "{m}x{n}x{k} tb={tb}");
        let (a, b) = (randn(m * k, 40 + i as u64), randn(k * n, 50 + i as u64));
        let at = Tensor::from_f32(&a, &if ta { [k, m] } else { [m, k] }).unwrap();
        let bt = Tensor::from_f32(&b, &if tb { [n, k] } else { [k, n] }).unwrap();
        let run = |rows: u32, uniform_b: bool| {
            let plan = Plan::Subgroup { rows, tq: 2, uniform_b };
            matmul_planned(&at, &bt, None, ta, tb, false, Some(plan)).unwrap().to_vec_f32().unwrap()
        };
        let from_storage = run(16, false);
        for rows in [16, 32] {
            let from_uniform = run(rows, true);
            let same = from_uniform.iter().zip(&from_storage).all(|(u, s)| u.to_bits() == s.to_bits());
            assert!(same, "{m}x{n}x{k} ta={ta} tb={tb} rows={rows}: uniform chunks and storage differ");
        }
    }
}

#[test]
fn consecutive_products_each_see_their_own_uniform_copy() {
    device();
    // The uniform buffer is shared: products recorded back to back, each copying its own
    // B there, must not see each other's (commands run in recorded order).
    let (m, k, n) = (48, 16, 64);
    let a = randn(m * k, 70);
    let at = Tensor::from_f32(&a, &[m, k]).unwrap();
    let bs: Vec<Vec<f32>> = (0..4).map(|i| randn(k * n, 71 + i)).collect();
    let outs: Vec<Tensor> = no_grad(|| {
        bs.iter().map(|b| matmul(&at, &Tensor::from_f32(b, &[k, n]).unwrap(), false, false).unwrap()).collect()
    });
    for (i, (o, b)) in outs.iter().zip(&bs).enumerate() {
        let want = matmul_cpu(&a, b, None, m, n, k, false, false, false);
        let (abs, rel) = tol(k);
        assert_close(&format!("product {i}"), &o.to_vec_f32().unwrap(), &want, abs, rel);
    }
}

#[test]
fn products_from_several_threads_do_not_mix() {
    device();
    // Threads share the device and its one uniform buffer; each product's copy there and
    // its dispatch are recorded together, so no other thread's copy lands in between.
    let handles: Vec<_> = (0..4u64)
        .map(|t| {
            std::thread::spawn(move || {
                let (m, k, n) = (24, 8, 40);
                for i in 0..12u64 {
                    let seed = 500 + 100 * t + 2 * i;
                    let (a, b) = (randn(m * k, seed), randn(k * n, seed + 1));
                    let c = no_grad(|| {
                        matmul(
                            &Tensor::from_f32(&a, &[m, k]).unwrap(),
                            &Tensor::from_f32(&b, &[k, n]).unwrap(),
                            false,
                            false,
                        )
                        .unwrap()
                    });
                    let want = matmul_cpu(&a, &b, None, m, n, k, false, false, false);
                    let (abs, rel) = tol(k);
                    assert_close(&format!("thread {t} product {i}"), &c.to_vec_f32().unwrap(), &want, abs, rel);
                }
            })
        })
        .collect();
    for h in handles {
        h.join().expect("a thread's products were wrong");
    }
}
