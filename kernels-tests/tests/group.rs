//! Gather / scatter-add / group: values against the CPU references, bitwise determinism
//! of the scatter, and finite-difference gradient checks (first and second order), up to
//! the grouped shared MLP with max-pooling over each ball.

use kernels_tests::*;
use logan_engine::ops::group::{
    aligned_weight, aligned_width, gather_points, gather_points_cpu, group, group_aligned, group_aligned_cpu,
    group_cpu, scatter_add, scatter_add_cpu, GatherIndex,
};
use logan_engine::ops::matmul::{linear, matmul_cpu};
use logan_engine::ops::reduce::{max_mid, max_mid_cpu};
use logan_engine::{ops, Tensor};
use rand::Rng;

fn rand_idx(len: usize, n: usize, seed: u64) -> Vec<u32> {
    let mut r = rng(seed);
    (0..len).map(|_| r.random_range(0..n as u32)).collect()
}

#[test]
fn gather_matches_cpu() {
    device();
    // 5 columns: one a lane; 8: four a lane (the V4 form).
    for c in [5, 8] {
        gather_case(c);
    }
}

fn gather_case(c: usize) {
    let (b, n, l) = (2, 7, 13);
    let x = randn(b * n * c, 1);
    let mut idx = rand_idx(b * l, n, 2);
    idx[3] = n as u32 + 3; // out of range: a zero row
    let xt = Tensor::from_f32(&x, &[b, n, c]).unwrap();
    let it = Tensor::from_u32(&idx, &[b, l]).unwrap();
    let got = gather_points(&xt, &it).unwrap();
    assert_eq!(got.shape(), &[b, l, c]);
    let want = gather_points_cpu(&x, &idx, b, n, c, l);
    assert_eq!(got.to_vec_f32().unwrap(), want);
    assert!(want[3 * c..4 * c].iter().all(|&v| v == 0.0));
    // A [B, M, k] index works too (flattened after B).
    let idx3: Vec<u32> = idx.iter().map(|&i| i.min(n as u32 - 1)).take(b * 12).collect();
    let it3 = Tensor::from_u32(&idx3, &[b, 3, 4]).unwrap();
    let got3 = gather_points(&xt, &it3).unwrap();
    assert_eq!(got3.shape(), &[b, 12, c]);
    assert_eq!(got3.to_vec_f32().unwrap(), gather_points_cpu(&x, &idx3, b, n, c, 12));
}

#[test]
fn inverse_index_and_scatter_match_cpu_bitwise() {
    device();
    let (b, n, c, l) = (3, 9, 4, 200);
    let mut idx = rand_idx(b * l, n, 5);
    // Skew: most entries of cloud 1 hit source 2; a few are out of range (ignored).
    for e in 0..l {
        if e % 5 != 0 {
            idx[l + e] = 2;
        }
    }
    idx[7] = 1000;
    idx[2 * l + 9] = n as u32;
    let g = randn(b * l * c, 6);
    let it = Tensor::from_u32(&idx, &[b, l]).unwrap();
    let gi = GatherIndex::new(&it, n).unwrap();
    let inv = gi.inverse().unwrap();
    let offsets = inv.offsets.to_vec_u32().unwrap();
    let entries = inv.entries.to_vec_u32().unwrap();
    for bb in 0..b {
        let mut start = 0;
        for s in 0..n {
            let want: Vec<u32> = (0..l as u32).filter(|&e| idx[bb * l + e as usize] == s as u32).collect();
            assert_eq!(offsets[bb * (n + 1) + s], start, "offset of cloud {bb} source {s}");
            let end = start as usize + want.len();
            assert_eq!(&entries[bb * l + start as usize..bb * l + end], &want[..], "entries of cloud {bb} source {s}");
            start = end as u32;
        }
        assert_eq!(offsets[bb * (n + 1) + n], start);
    }
    let gt = Tensor::from_f32(&g, &[b, l, c]).unwrap();
    let want = scatter_add_cpu(&g, &idx, b, n, c, l);
    let got = scatter_add(&gt, &gi).unwrap();
    assert_eq!(got.shape(), &[b, n, c]);
    assert_eq!(got.to_vec_f32().unwrap(), want, "ascending-order f32 sums agree bitwise");
}

#[test]
fn scatter_add_is_deterministic() {
    device();
    // Thousands of entries on a handful of sources: float-atomic scatters differ run to run.
    let (b, n, c, l) = (2, 4, 3, 4096);
    let idx: Vec<u32> = rand_idx(b * l, n, 8).iter().map(|&i| i.min(1)).collect();
    let g: Vec<f32> = randn(b * l * c, 9).iter().map(|v| v * 1000.0).collect();
    let gt = Tensor::from_f32(&g, &[b, l, c]).unwrap();
    let runs: Vec<Vec<u32>> = (0..3)
        .map(|_| {
            // A fresh index each time: the inverse (with its atomics) is rebuilt.
            let gi = GatherIndex::new(&Tensor::from_u32(&idx, &[b, l]).unwrap(), n).unwrap();
            scatter_add(&gt, &gi).unwrap().to_vec_f32().unwrap().iter().map(|v| v.to_bits()).collect()
        })
        .collect();
    assert_eq!(runs[0], runs[1]);
    assert_eq!(runs[0], runs[2]);
    let want: Vec<u32> = scatter_add_cpu(&g, &idx, b, n, c, l).iter().map(|v| v.to_bits()).collect();
    assert_eq!(runs[0], want);
}

#[test]
fn gather_and_scatter_gradients() {
    let (b, n, c, l) = (2, 5, 3, 11);
    let idx = rand_idx(b * l, n, 12);
    let i2 = idx.clone();
    check_gradient(
        "gather_points",
        &[vec![b, n, c]],
        20,
        &|p| gather_points(&p[0], &Tensor::from_u32(&i2, &[b, l])?),
        &|x| gather_points_cpu(&x[0], &idx, b, n, c, l),
        1e-4,
        1e-3,
    );
    let i3 = idx.clone();
    check_gradient(
        "scatter_add",
        &[vec![b, l, c]],
        21,
        &|p| scatter_add(&p[0], &GatherIndex::new(&Tensor::from_u32(&i3, &[b, l])?, n)?),
        &|g| scatter_add_cpu(&g[0], &idx, b, n, c, l),
        1e-4,
        1e-3,
    );
}

/// Second order: d/dx of <v, d/dx sum(w * gather(x)^2)>; the inner gradient is a
/// scatter of 2 w gather(x), whose backward is a gather again.
#[test]
fn second_order_through_gather() {
    let (b, n, c, l) = (2, 4, 3, 9);
    let idx = rand_idx(b * l, n, 30);
    let w = randn(b * l * c, 31);
    let (i2, w2) = (idx.clone(), w.clone());
    check_gradient(
        "gather second order",
        &[vec![b, n, c]],
        32,
        &|p| {
            let gi = GatherIndex::new(&Tensor::from_u32(&i2, &[b, l])?, n)?;
            let g = logan_engine::ops::group::gather_points_with(&p[0], &gi)?;
            let wt = Tensor::from_f32(&w2, &[b, l, c])?;
            let inner = ops::sum_all(&ops::mul(&ops::square(&g)?, &wt)?)?;
            Ok(logan_engine::grad(&inner, &[&p[0]], true)?.remove(0))
        },
        &|x| {
            let g = gather_points_cpu(&x[0], &idx, b, n, c, l);
            let t: Vec<f64> = g.iter().zip(&w).map(|(g, w)| 2.0 * g * *w as f64).collect();
            scatter_add_cpu(&t, &idx, b, n, c, l)
        },
        1e-4,
        1e-3,
    );
}

#[test]
fn group_matches_cpu() {
    device();
    let (b, n, m, k, c) = (2, 10, 3, 4, 5);
    let xyz = randn(b * n * 3, 40);
    let feats = randn(b * n * c, 41);
    let cen = randn(b * m * 3, 42);
    let idx = rand_idx(b * m * k, n, 43);
    let xt = Tensor::from_f32(&xyz, &[b, n, 3]).unwrap();
    let ft = Tensor::from_f32(&feats, &[b, n, c]).unwrap();
    let ct = Tensor::from_f32(&cen, &[b, m, 3]).unwrap();
    let it = Tensor::from_u32(&idx, &[b, m, k]).unwrap();
    let with = group(&xt, Some(&ft), &ct, &it).unwrap();
    assert_eq!(with.shape(), &[b * m * k, 3 + c]);
    assert_eq!(with.to_vec_f32().unwrap(), group_cpu(&xyz, Some(&feats), &cen, &idx, b, n, m, k, c));
    let without = group(&xt, None, &ct, &it).unwrap();
    assert_eq!(without.shape(), &[b * m * k, 3]);
    assert_eq!(without.to_vec_f32().unwrap(), group_cpu(&xyz, None, &cen, &idx, b, n, m, k, 0));
}

#[test]
fn group_aligned_matches_cpu_bitwise() {
    device();
    let (b, n, m, k) = (2, 10, 3, 4);
    // 0, 4 and 8 feature columns: the kernel (group_rows); 5: assembled from group's parts.
    for c in [0, 4, 8, 5] {
        let xyz = randn(b * n * 3, 70 + c as u64);
        let feats = randn(b * n * c, 71 + c as u64);
        let cen = randn(b * m * 3, 72 + c as u64);
        let mut idx = rand_idx(b * m * k, n, 73 + c as u64);
        idx[5] = n as u32 + 2; // out of range: zeros, so its xyz part is -centroid
        let xt = Tensor::from_f32(&xyz, &[b, n, 3]).unwrap();
        let ft = Tensor::from_f32(&feats, &[b, n, c]).unwrap();
        let ct = Tensor::from_f32(&cen, &[b, m, 3]).unwrap();
        let it = Tensor::from_u32(&idx, &[b, m, k]).unwrap();
        let f = (c > 0).then_some(&ft);
        let got = group_aligned(&xt, f, &ct, &it).unwrap();
        assert_eq!(got.shape(), &[b * m * k, aligned_width(c)]);
        let want = group_aligned_cpu(&xyz, (c > 0).then_some(&feats[..]), &cen, &idx, b, n, m, k, c);
        assert_eq!(got.to_vec_f32().unwrap(), want, "c = {c}");
        assert!(want.chunks_exact(aligned_width(c)).all(|r| r[c + 3..].iter().all(|&v| v == 0.0)), "zero padding");
    }
}

#[test]
fn group_aligned_gradient() {
    // 4 feature columns (the kernel) and 2 (the assembled rows).
    for c in [4, 2] {
        let (b, n, m, k) = (2, 6, 3, 4);
        let idx = rand_idx(b * m * k, n, 80 + c as u64);
        let i2 = idx.clone();
        check_gradient(
            &format!("group_aligned c={c}"),
            &[vec![b, n, 3], vec![b, n, c], vec![b, m, 3]],
            81,
            &|p| group_aligned(&p[0], Some(&p[1]), &p[2], &Tensor::from_u32(&i2, &[b, m, k])?),
            &|x| group_aligned_cpu(&x[0], Some(&x[1]), &x[2], &idx, b, n, m, k, c),
            1e-4,
            1e-3,
        );
    }
}

/// The encoder's first layer both ways: `group` with the weight as stored, and
/// `group_aligned` with `aligned_weight`: the same layer (float rounding aside), and the
/// weight's gradient reaches its rows in the stored order.
#[test]
fn aligned_weight_gives_the_same_layer() {
    device();
    let (b, n, m, k, h) = (2, 9, 3, 4, 6);
    for c in [0, 8, 5] {
        let xyz = Tensor::from_f32(&randn(b * n * 3, 90), &[b, n, 3]).unwrap();
        let ft = Tensor::from_f32(&randn(b * n * c, 91), &[b, n, c]).unwrap();
        let cen = Tensor::from_f32(&randn(b * m * 3, 92), &[b, m, 3]).unwrap();
        let it = Tensor::from_u32(&rand_idx(b * m * k, n, 93), &[b, m, k]).unwrap();
        let w = Tensor::from_f32(&randn((3 + c) * h, 94), &[3 + c, h]).unwrap();
        let bias = Tensor::from_f32(&randn(h, 95), &[h]).unwrap();
        let f = (c > 0).then_some(&ft);
        let plain = linear(&group(&xyz, f, &cen, &it).unwrap(), &w, &bias, false).unwrap();
        let aligned =
            linear(&group_aligned(&xyz, f, &cen, &it).unwrap(), &aligned_weight(&w).unwrap(), &bias, false).unwrap();
        let want = plain.to_vec_f32().unwrap();
        assert_close(&format!("layer c={c}"), &aligned.to_vec_f32().unwrap(), &want, 1e-5, 1e-4);
    }
    let c = 5;
    check_gradient(
        "aligned_weight",
        &[vec![3 + c, 4]],
        96,
        &|p| aligned_weight(&p[0]),
        &|x| {
            let mut out = vec![0.0; aligned_width(c) * 4];
            for r in 0..3 + c {
                let to = if r < 3 { c + r } else { r - 3 };
                out[to * 4..to * 4 + 4].copy_from_slice(&x[0][r * 4..r * 4 + 4]);
            }
            out
        },
        1e-4,
        1e-3,
    );
}

#[test]
fn group_gradient() {
    let (b, n, m, k, c) = (2, 6, 3, 4, 2);
    let idx = rand_idx(b * m * k, n, 50);
    let i2 = idx.clone();
    check_gradient(
        "group",
        &[vec![b, n, 3], vec![b, n, c], vec![b, m, 3]],
        51,
        &|p| group(&p[0], Some(&p[1]), &p[2], &Tensor::from_u32(&i2, &[b, m, k])?),
        &|x| group_cpu(&x[0], Some(&x[1]), &x[2], &idx, b, n, m, k, c),
        1e-4,
        1e-3,
    );
}

/// One set-abstraction layer: centroids = gather(xyz, cidx), group, shared linear + ReLU,
/// max over each ball. Values against the CPU references, then a gradient check.
#[test]
fn group_linear_max_chain() {
    device();
    let (b, n, m, k, c, h) = (2, 8, 3, 4, 2, 5);
    let cidx = rand_idx(b * m, n, 60);
    let idx = rand_idx(b * m * k, n, 61);
    let sa = |xyz: &Tensor, f: &Tensor, w: &Tensor, bias: &Tensor| -> logan_engine::Result<Tensor> {
        let cen = gather_points(xyz, &Tensor::from_u32(&cidx, &[b, m])?)?;
        let rows = group(xyz, Some(f), &cen, &Tensor::from_u32(&idx, &[b, m, k])?)?;
        let hdn = linear(&rows, w, bias, true)?;
        Ok(max_mid(&hdn, b * m, k, h)?.0)
    };
    // Values.
    let xyz = randn(b * n * 3, 62);
    let f = randn(b * n * c, 63);
    let w = randn((3 + c) * h, 64);
    let bias = randn(h, 65);
    let got = sa(
        &Tensor::from_f32(&xyz, &[b, n, 3]).unwrap(),
        &Tensor::from_f32(&f, &[b, n, c]).unwrap(),
        &Tensor::from_f32(&w, &[3 + c, h]).unwrap(),
        &Tensor::from_f32(&bias, &[h]).unwrap(),
    )
    .unwrap();
    let cen = gather_points_cpu(&xyz, &cidx, b, n, 3, m);
    let rows = group_cpu(&xyz, Some(&f), &cen, &idx, b, n, m, k, c);
    let hdn = matmul_cpu(&rows, &w, Some(&bias), b * m * k, h, 3 + c, false, false, true);
    let (want, _) = max_mid_cpu(&hdn, b * m, k, h);
    assert_close("sa layer", &got.to_vec_f32().unwrap(), &want, 1e-5, 5e-4);
    // Gradients with respect to coordinates, features, weights and bias.
    let (cidx2, idx2) = (cidx.clone(), idx.clone());
    check_gradient(
        "group -> linear(relu) -> max over k",
        &[vec![b, n, 3], vec![b, n, c], vec![3 + c, h], vec![h]],
        66,
        &|p| sa(&p[0], &p[1], &p[2], &p[3]),
        &|x| {
            let cen = gather_points_cpu(&x[0], &cidx2, b, n, 3, m);
            let rows = group_cpu(&x[0], Some(&x[1]), &cen, &idx2, b, n, m, k, c);
            let mut out = vec![f64::NEG_INFINITY; b * m * h];
            for r in 0..b * m * k {
                for o in 0..h {
                    let mut s = x[3][o];
                    for i in 0..3 + c {
                        s += rows[r * (3 + c) + i] * x[2][i * h + o];
                    }
                    let v = s.max(0.0);
                    let dst = &mut out[(r / k) * h + o];
                    *dst = dst.max(v);
                }
            }
            out
        },
        1e-4,
        1e-3,
    );
}
