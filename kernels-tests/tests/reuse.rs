//! What the fused path reuses between dispatches: parameter uniforms (one slot per
//! distinct content, recycled after a submit when the pages fill) and bind groups (one
//! per pipeline, slot and buffers). A repeated training step creates no bind group after
//! its first runs and gives the same values each time (and, to rounding, those of the
//! unfused path, which makes them anew every time). One test: the device's counters are global and tests run in parallel.

use kernels_tests::*;
use logan_engine::nn::BatchNorm;
use logan_engine::{gpu, grad, ops, set_fused, Tensor};

fn step(x: &Tensor, w: &Tensor, b: &Tensor, bn: &BatchNorm) -> Vec<Vec<f32>> {
    let z = ops::linear(x, w, b, false).unwrap();
    let h = ops::relu(&bn.forward_train(&z, false).unwrap()).unwrap();
    let loss = ops::sum_all(&ops::square(&h).unwrap()).unwrap();
    let mut out = vec![loss.to_vec_f32().unwrap()];
    for g in grad(&loss, &[w, b, &bn.gamma], false).unwrap() {
        out.push(g.to_vec_f32().unwrap());
    }
    out
}

#[test]
fn repeated_steps_reuse_bind_groups_and_slots_are_recycled_safely() {
    device();
    let g = gpu().unwrap();
    let (r, i, o) = (8, 12, 16);
    let x = Tensor::from_f32(&randn(r * i, 1), &[r, i]).unwrap();
    let w = Tensor::param(&randn(i * o, 2), &[i, o]).unwrap();
    let b = Tensor::param(&randn(o, 3), &[o]).unwrap();
    let bn = BatchNorm::new("bn", o).unwrap();

    set_fused(false);
    let want = step(&x, &w, &b, &bn);
    set_fused(true);
    let first = step(&x, &w, &b, &bn);
    let _ = step(&x, &w, &b, &bn);
    let before = g.stats();
    let again = step(&x, &w, &b, &bn);
    let after = g.stats();
    // The fused path sums short axes in one pass, so it agrees with the unfused one to
    // rounding (abs 1e-5 + rel 1e-5), and with itself exactly.
    for (f, u) in first.iter().zip(&want) {
        assert_close("fused (cached bind groups) against unfused", f, u, 1e-5, 1e-5);
    }
    assert_eq!(again, first, "a repeated step, its bind groups found in the cache");
    let (made, dispatched) = (after.bind_groups - before.bind_groups, after.dispatches - before.dispatches);
    assert!(dispatched > 10, "the step should record some dispatches ({dispatched})");
    assert_eq!(made, 0, "a repeated step made {made} bind groups for {dispatched} dispatches");

    // More distinct parameter contents than the slot pages hold: the slots are reused
    // after a submit, and every result computed before that still reads its own value.
    let ones = Tensor::from_f32(&[1.0; 4], &[4]).unwrap();
    let n = 20_000;
    let kept: Vec<(usize, Tensor)> = (0..n)
        .filter_map(|k| {
            let y = ops::affine(&ones, k as f32, 0.5).unwrap();
            (k % 997 == 0 || k == n - 1).then_some((k, y))
        })
        .collect();
    for (k, y) in kept {
        assert_eq!(y.to_vec_f32().unwrap(), vec![k as f32 + 0.5; 4], "affine with a = {k}");
    }
}
