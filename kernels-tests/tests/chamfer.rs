//! Chamfer distance: exact nearest-neighbour agreement (ties included), loss values and
//! gradients against the CPU reference and finite differences.

use kernels_tests::*;
use logan_engine::ops::chamfer::{chamfer, chamfer_cpu, chamfer_with_grad_cpu, nn_index, nn_index_cpu};
use logan_engine::{ops, Tensor};
use rand::Rng;

#[test]
fn nn_index_matches_cpu() {
    device();
    for &(b, n, m, seed) in &[(3usize, 100usize, 70usize, 1u64), (2, 1, 300, 2), (2, 257, 1, 3)] {
        let a = randn(b * n * 3, seed);
        let q = randn(b * m * 3, seed + 10);
        let got =
            nn_index(&Tensor::from_f32(&a, &[b, n, 3]).unwrap(), &Tensor::from_f32(&q, &[b, m, 3]).unwrap()).unwrap();
        assert_eq!(got.shape(), &[b, n]);
        assert_eq!(got.to_vec_u32().unwrap(), nn_index_cpu(&a, &q, b, n, m), "B {b} N {n} M {m}");
    }
}

#[test]
fn nn_index_ties_go_to_the_lowest_index() {
    device();
    // Coarse lattices: many equidistant targets, and duplicated targets.
    let mut r = rng(4);
    let (b, n, m) = (2, 200, 150);
    let a: Vec<f32> = (0..b * n * 3).map(|_| r.random_range(-2i32..=2) as f32 * 0.5).collect();
    let mut q: Vec<f32> = (0..b * m * 3).map(|_| r.random_range(-2i32..=2) as f32 * 0.5 + 0.25).collect();
    for j in 0..20 {
        let (src, dst) = (j * 3, (m - 1 - j) * 3);
        let v = [q[src], q[src + 1], q[src + 2]];
        q[dst..dst + 3].copy_from_slice(&v);
    }
    let got = nn_index(&Tensor::from_f32(&a, &[b, n, 3]).unwrap(), &Tensor::from_f32(&q, &[b, m, 3]).unwrap()).unwrap();
    assert_eq!(got.to_vec_u32().unwrap(), nn_index_cpu(&a, &q, b, n, m));
    let t = Tensor::from_f32(&[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, -1.0, 0.0, 0.0], &[1, 3, 3]).unwrap();
    let p = Tensor::from_f32(&[0.0, 0.0, 0.0], &[1, 1, 3]).unwrap();
    assert_eq!(nn_index(&p, &t).unwrap().to_vec_u32().unwrap(), vec![0]);
    // Two equidistant targets: the lower index.
    let t2 = Tensor::from_f32(&[1.0, 0.0, 0.0, -1.0, 0.0, 0.0], &[1, 2, 3]).unwrap();
    assert_eq!(nn_index(&p, &t2).unwrap().to_vec_u32().unwrap(), vec![0]);
}

#[test]
fn chamfer_values_match_cpu() {
    device();
    let (b, n, m) = (3, 50, 37);
    let a = randn(b * n * 3, 7);
    let q = randn(b * m * 3, 8);
    let at = Tensor::param(&a, &[b, n, 3]).unwrap();
    let qt = Tensor::param(&q, &[b, m, 3]).unwrap();
    let loss = chamfer(&at, &qt).unwrap();
    assert_eq!(loss.shape(), &[b]);
    let want = chamfer_cpu(&a, &q, b, n, m);
    assert_close("chamfer", &loss.to_vec_f32().unwrap(), &want, 1e-6, 1e-5);
    // Gradients against the CPU's analytic gradient (same nearest neighbours).
    let g = randn(b, 9);
    let gt = Tensor::from_f32(&g, &[b]).unwrap();
    let total = ops::sum_all(&ops::mul(&loss, &gt).unwrap()).unwrap();
    let grads = logan_engine::grad(&total, &[&at, &qt], false).unwrap();
    let (_, ga, gb) = chamfer_with_grad_cpu(&a, &q, b, n, m, Some(&g));
    assert_close("d chamfer / d a", &grads[0].to_vec_f32().unwrap(), &ga, 1e-6, 1e-4);
    assert_close("d chamfer / d b", &grads[1].to_vec_f32().unwrap(), &gb, 1e-6, 1e-4);
    // Identical clouds: zero.
    let z = chamfer(&at, &at).unwrap().to_vec_f32().unwrap();
    assert!(z.iter().all(|&v| v == 0.0), "{z:?}");
}

/// Finite differences need a stable assignment: points sit near well-separated anchors
/// (spacing 1) and the parameters move them by at most 0.05.
#[test]
fn chamfer_gradient() {
    let (b, n, m) = (2, 5, 4);
    let anchors = |cnt: usize, shift: f32, seed: u64| -> Vec<f32> {
        let mut r = rng(seed);
        let mut v = Vec::new();
        for bb in 0..b {
            for i in 0..cnt {
                // Distinct lattice sites per cloud, a fixed offset between the clouds.
                let site = (i * 7 + bb * 3) % 27;
                let base = [(site % 3) as f32, ((site / 3) % 3) as f32, (site / 9) as f32];
                for c in base {
                    v.push(c + shift + r.random_range(-0.1f32..0.1));
                }
            }
        }
        v
    };
    let ba = anchors(n, 0.0, 1);
    let bb = anchors(m, 0.2, 2);
    let (ba2, bb2) = (ba.clone(), bb.clone());
    let s = 0.05;
    check_gradient(
        "chamfer",
        &[vec![b, n, 3], vec![b, m, 3]],
        70,
        &|p| {
            let a = ops::add(&Tensor::from_f32(&ba2, &[b, n, 3])?, &ops::scale(&p[0], s)?)?;
            let q = ops::add(&Tensor::from_f32(&bb2, &[b, m, 3])?, &ops::scale(&p[1], s)?)?;
            chamfer(&a, &q)
        },
        &|x| {
            let a: Vec<f64> = ba.iter().zip(&x[0]).map(|(&o, &p)| o as f64 + s as f64 * p).collect();
            let q: Vec<f64> = bb.iter().zip(&x[1]).map(|(&o, &p)| o as f64 + s as f64 * p).collect();
            let d = |u: &[f64], v: &[f64]| (0..3).map(|i| (u[i] - v[i]).powi(2)).sum::<f64>();
            (0..b)
                .map(|c| {
                    let pa = |i: usize| &a[(c * n + i) * 3..(c * n + i) * 3 + 3];
                    let pq = |j: usize| &q[(c * m + j) * 3..(c * m + j) * 3 + 3];
                    let t1: f64 =
                        (0..n).map(|i| (0..m).map(|j| d(pa(i), pq(j))).fold(f64::INFINITY, f64::min)).sum::<f64>()
                            / n as f64;
                    let t2: f64 =
                        (0..m).map(|j| (0..n).map(|i| d(pa(i), pq(j))).fold(f64::INFINITY, f64::min)).sum::<f64>()
                            / m as f64;
                    t1 + t2
                })
                .collect()
        },
        1e-4,
        1e-3,
    );
}

#[test]
fn shape_errors() {
    device();
    let a = Tensor::from_f32(&randn(2 * 4 * 3, 1), &[2, 4, 3]).unwrap();
    let q = Tensor::from_f32(&randn(3 * 4 * 3, 2), &[3, 4, 3]).unwrap();
    assert!(chamfer(&a, &q).is_err());
    let e = Tensor::from_f32(&[], &[2, 0, 3]).unwrap();
    assert!(nn_index(&a, &e).is_err());
    assert!(chamfer(&e, &a).is_err());
}
