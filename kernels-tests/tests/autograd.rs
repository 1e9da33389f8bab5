//! `grad` computes only what is asked for: ops off every path from a wanted tensor to the
//! loss are not differentiated, and a rule's unneeded outputs are not computed (counted
//! in dispatches). The gradients asked for are bitwise the same as those of a walk that
//! differentiates everything (the unfused path, `set_fused(false)`). And a backward rule that returns the wrong number of
//! gradients is an error naming the op. The tests take turns (`serial`): the device's
//! dispatch counter is global.

use kernels_tests::*;
use logan_engine::nn::BatchNorm;
use logan_engine::{gpu, grad, ops, set_fused, Tensor};

/// Dispatches recorded by `f`.
fn dispatches<R>(f: impl FnOnce() -> R) -> (R, u64) {
    let before = gpu().unwrap().stats().dispatches;
    let r = f();
    (r, gpu().unwrap().stats().dispatches - before)
}

fn values(ts: &[Tensor]) -> Vec<Vec<f32>> {
    ts.iter().map(|t| t.to_vec_f32().unwrap()).collect()
}

#[test]
fn grad_differentiates_only_what_reaches_the_wanted_tensors() {
    let _s = exclusive();
    // A critic-like graph: linear -> batch norm -> relu -> linear -> sum.
    let (b, i, h) = (6, 4, 8);
    let x = Tensor::param(&randn(b * i, 1), &[b, i]).unwrap();
    let w1 = Tensor::param(&randn(i * h, 2), &[i, h]).unwrap();
    let b1 = Tensor::param(&randn(h, 3), &[h]).unwrap();
    let w2 = Tensor::param(&randn(h, 4), &[h, 1]).unwrap();
    let b2 = Tensor::param(&randn(1, 5), &[1]).unwrap();
    let bn = BatchNorm::new("bn", h).unwrap();
    let loss = {
        let z = ops::linear(&x, &w1, &b1, false).unwrap();
        let a = ops::relu(&bn.forward_train(&z, false).unwrap()).unwrap();
        ops::sum_all(&ops::linear(&a, &w2, &b2, false).unwrap()).unwrap()
    };
    let all = [&x, &w1, &b1, &bn.gamma, &bn.beta, &w2, &b2];

    // Everything, with marking, and the same walk unmarked: equal bitwise.
    let (full, n_full) = dispatches(|| grad(&loss, &all, false).unwrap());
    set_fused(false);
    let (unpruned, n_unpruned) = dispatches(|| grad(&loss, &all, false).unwrap());
    let (x_unpruned, n_x_unpruned) = dispatches(|| grad(&loss, &[&x], false).unwrap());
    set_fused(true);
    assert_eq!(values(&full), values(&unpruned), "every gradient, marked and unmarked");
    // Asked for everything, marking has nothing to skip; the one difference is the ReLU's
    // backward, one kernel on the fused path (relu_mask) and two (step, product) unfused.
    assert_eq!(n_full + 1, n_unpruned, "asked for everything, marking has nothing to skip");

    // Only the input: the same values, without any weight-gradient product or sum.
    let (only_x, n_x) = dispatches(|| grad(&loss, &[&x], false).unwrap());
    assert_eq!(values(&only_x), values(&full[..1]), "d loss / d x alone");
    assert_eq!(values(&only_x), values(&x_unpruned), "d loss / d x, unmarked");
    assert_eq!(n_x_unpruned, n_unpruned, "unmarked, asking for x alone computes everything");
    assert!(n_x < n_full, "d/dx alone ({n_x} dispatches) should cost less than everything ({n_full})");

    // Only the last layer's weight: nothing below that layer is differentiated, so the
    // cost does not depend on the depth below (the first linear, batch norm, relu).
    let (only_w2, n_w2) = dispatches(|| grad(&loss, &[&w2], false).unwrap());
    assert_eq!(values(&only_w2), values(&full[5..6]), "d loss / d w2 alone");
    assert!(n_w2 <= 3, "d/dw2 alone took {n_w2} dispatches: the seed, its expansion, one product");

    // linear's rule computes the weight and bias gradients only when asked.
    let lin = ops::sum_all(&ops::linear(&x, &w1, &b1, false).unwrap()).unwrap();
    let (_, n_lin_x) = dispatches(|| grad(&lin, &[&x], false).unwrap());
    let (_, n_lin_all) = dispatches(|| grad(&lin, &[&x, &w1, &b1], false).unwrap());
    assert!(n_lin_x + 2 <= n_lin_all, "linear: d/dx alone {n_lin_x}, all three {n_lin_all}");

    // The gradient penalty's inner gradient with respect to the critic's input, taped:
    // no weight gradient is computed, so it records fewer ops than a walk that computes
    // them, and still carries the weights (its gradient with respect to w1 is nonzero).
    let xl = x.detach().leaf();
    let f = {
        let z = ops::linear(&xl, &w1, &b1, false).unwrap();
        let a = ops::relu(&bn.forward_train(&z, false).unwrap()).unwrap();
        ops::sum_all(&ops::linear(&a, &w2, &b2, false).unwrap()).unwrap()
    };
    let (gx, n_inner) = dispatches(|| grad(&f, &[&xl], true).unwrap().remove(0));
    set_fused(false);
    let (gx_unpruned, n_inner_unpruned) = dispatches(|| grad(&f, &[&xl], true).unwrap().remove(0));
    set_fused(true);
    assert_eq!(gx.to_vec_f32().unwrap(), gx_unpruned.to_vec_f32().unwrap(), "inner gradient");
    assert!(n_inner < n_inner_unpruned, "inner gradient: {n_inner} dispatches, unmarked {n_inner_unpruned}");
    let pen = ops::sum_all(&ops::square(&gx).unwrap()).unwrap();
    let gw = grad(&pen, &[&w1], false).unwrap().remove(0).to_vec_f32().unwrap();
    assert!(gw.iter().any(|v| v.abs() > 1e-6), "the penalty's gradient with respect to w1 vanished");
    eprintln!(
        "dispatches: all {n_full}, x alone {n_x}, w2 alone {n_w2}; linear x {n_lin_x} / all {n_lin_all}; \
         inner {n_inner} / unmarked {n_inner_unpruned}"
    );
}

#[test]
fn grad_parts_lists_one_contribution_per_use() {
    let _s = exclusive();
    // w is used three times (two products and a sum), b once, c never.
    let x = Tensor::from_f32(&randn(12, 10), &[3, 4]).unwrap();
    let w = Tensor::param(&randn(8, 11), &[4, 2]).unwrap();
    let b = Tensor::param(&randn(2, 12), &[2]).unwrap();
    let c = Tensor::param(&[1.0], &[1]).unwrap();
    let h = ops::linear(&x, &w, &b, false).unwrap();
    let loss = ops::add(&ops::sum_all(&ops::matmul(&h, &w, false, true).unwrap()).unwrap(), &ops::sum_all(&w).unwrap())
        .unwrap();
    let parts = logan_engine::autograd::grad_parts(&loss, &[&w, &b, &c]).unwrap();
    assert_eq!(parts.iter().map(|p| p.len()).collect::<Vec<_>>(), vec![3, 1, 0]);
    let summed = grad(&loss, &[&w, &b], false).unwrap();
    // In order, the f32 sum of the parts is grad's (it adds them as they arrive).
    let mut acc = parts[0][0].to_vec_f32().unwrap();
    for p in &parts[0][1..] {
        acc.iter_mut().zip(p.to_vec_f32().unwrap()).for_each(|(a, v)| *a += v);
    }
    assert_eq!(acc, summed[0].to_vec_f32().unwrap(), "w: parts summed in order");
    assert_eq!(parts[1][0].to_vec_f32().unwrap(), summed[1].to_vec_f32().unwrap(), "b");
}

#[test]
fn a_rule_returning_the_wrong_number_of_gradients_is_an_error() {
    let _s = exclusive();
    let x = Tensor::param(&[1.0, 2.0], &[2]).unwrap();
    let y = ops::scale(&x, 2.0).unwrap().detach().record("short_rule", vec![x.clone()], Box::new(|_, _| Ok(vec![])));
    let loss = ops::sum_all(&y).unwrap();
    let err = grad(&loss, &[&x], false).unwrap_err().to_string();
    assert!(err.contains("short_rule") && err.contains("0 gradients for 1 inputs"), "{err}");
}
