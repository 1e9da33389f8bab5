//! The device's buffer pool, its size limits and the errors ops return for bad shapes:
//! values naming the cause, never panics.
//!
//! The buffer-pool test reads a process-wide counter, so it takes the device
//! `exclusive`ly and every other test `shared`.

use kernels_tests::*;
use logan_engine::nn::Param;
use logan_engine::optim::{Adam, AdamConfig};
use logan_engine::{gpu, ops, DType, EngineError, Tensor};

fn training_step(w1: &Tensor, b1: &Tensor, w2: &Tensor, b2: &Tensor, adam: &mut Adam, x: &Tensor, y: &Tensor) -> f32 {
    let h = ops::linear(x, w1, b1, true).unwrap();
    let out = ops::linear(&h, w2, b2, false).unwrap();
    let loss = ops::l1_loss(&out, y).unwrap();
    let grads = logan_engine::grad(&loss, &[w1, b1, w2, b2], false).unwrap();
    adam.step(&grads).unwrap();
    loss.item().unwrap()
}

#[test]
fn buffer_pool_reuses_buffers_across_steps() {
    let _g = exclusive();
    let (w1, b1) = (Tensor::param(&randn(12, 1), &[3, 4]).unwrap(), Tensor::param(&randn(4, 2), &[4]).unwrap());
    let (w2, b2) = (Tensor::param(&randn(8, 3), &[4, 2]).unwrap(), Tensor::param(&randn(2, 4), &[2]).unwrap());
    let params = [&w1, &b1, &w2, &b2]
        .iter()
        .enumerate()
        .map(|(i, p)| Param { name: format!("p{i}"), tensor: (*p).clone() })
        .collect();
    let mut adam = Adam::new(params, AdamConfig::default()).unwrap();
    let x = tensor(&randn(15, 5), &[5, 3]);
    let y = tensor(&randn(10, 6), &[5, 2]);
    let mut created = Vec::new();
    let mut losses = Vec::new();
    for _ in 0..3 {
        losses.push(training_step(&w1, &b1, &w2, &b2, &mut adam, &x, &y));
        gpu().unwrap().sync().unwrap();
        created.push(gpu().unwrap().stats().buffers_created);
    }
    assert!(losses.iter().all(|l| l.is_finite()));
    assert_eq!(created[1], created[0], "buffers created in step 2: {created:?}");
    assert_eq!(created[2], created[0], "buffers created in step 3: {created:?}");
}

#[test]
fn too_large_tensors_are_an_error_naming_the_tensor() {
    let _g = shared();
    // Past one storage binding ops split their work; past one buffer a tensor is refused.
    let limit = gpu().unwrap().max_buffer();
    let n = (limit / 4) as usize + 1;
    match Tensor::empty(&[n], DType::F32, "huge_activation") {
        Err(EngineError::TooLarge { tensor, bytes, limit: l }) => {
            assert_eq!(tensor, "huge_activation");
            assert_eq!(bytes, n as u64 * 4);
            assert_eq!(l, limit);
        }
        other => panic!("expected TooLarge, got {other:?}"),
    }
    let msg = Tensor::empty(&[n], DType::F32, "huge_activation").unwrap_err().to_string();
    assert!(msg.contains("huge_activation"), "{msg}");
    // An op whose output is too large fails the same way, naming its output.
    let x = tensor(&[1.0, 2.0], &[1, 2]);
    match ops::expand_mid(&x, 1, n, 2) {
        Err(EngineError::TooLarge { tensor, .. }) => assert_eq!(tensor, "expand"),
        other => panic!("expected TooLarge, got {other:?}"),
    }
}

#[test]
fn shape_mismatches_are_errors_not_panics() {
    let _g = shared();
    let a = tensor(&randn(6, 1), &[2, 3]);
    let b = tensor(&randn(6, 2), &[3, 2]);
    let r4 = tensor(&randn(4, 3), &[4]);
    let is_shape = |r: logan_engine::Result<Tensor>, what: &str| match r {
        Err(EngineError::Shape { .. }) => {}
        other => panic!("{what}: expected a shape error, got {other:?}"),
    };
    is_shape(ops::add(&a, &b), "add [2,3] + [3,2]");
    is_shape(ops::mul(&a, &r4), "mul [2,3] * [4]");
    is_shape(ops::add_row(&a, &r4), "add_row with 4 values for 3 columns");
    is_shape(ops::mul_col(&a, &r4), "mul_col with 4 values for 2 rows");
    is_shape(ops::add_row(&r4, &r4), "add_row on a vector");
    is_shape(ops::matmul(&a, &a, false, false), "matmul [2,3] x [2,3]");
    is_shape(ops::matmul(&a, &r4, false, false), "matmul with a vector");
    is_shape(
        ops::linear(&a, &tensor(&randn(12, 4), &[3, 4]), &tensor(&[0.0; 3], &[3]), false),
        "linear bias 3 for 4 outputs",
    );
    is_shape(ops::sum_mid(&a, 2, 2, 2), "sum_mid of 6 values as [2,2,2]");
    is_shape(ops::expand_mid(&a, 2, 3, 2), "expand_mid of 6 values as [2,1,2]");
    is_shape(ops::sum_rows(&r4), "sum_rows of a vector");
    is_shape(ops::slice_cols(&a, 2, 2), "slice_cols past the end");
    is_shape(ops::pad_cols(&a, 1, 3), "pad_cols past the end");
    is_shape(ops::concat_cols(&[&a, &b]), "concat_cols with 2 and 3 rows");
    is_shape(ops::concat_cols(&[]), "concat_cols of nothing");
    is_shape(a.reshape(&[4, 2]), "reshape 6 values as [4,2]");
    is_shape(Tensor::from_f32(&[1.0, 2.0], &[3]), "from_f32 with 2 values for [3]");
    is_shape(ops::relu(&Tensor::from_u32(&[1, 2], &[2]).unwrap()), "relu of a u32 tensor");
    assert!(matches!(a.item(), Err(EngineError::Shape { .. })), "item of [2,3]");
    assert!(matches!(a.write_f32(&[0.0; 5]), Err(EngineError::Shape { .. })), "write_f32 with 5 values for 6");
    let p = Tensor::param(&randn(6, 5), &[2, 3]).unwrap();
    let y = ops::square(&p).unwrap();
    assert!(matches!(logan_engine::grad(&y, &[&p], false), Err(EngineError::Shape { .. })), "grad of a non-scalar");
    assert!(matches!(ops::max_mid(&a, 1, 4, 1), Err(EngineError::Shape { .. })), "max_mid of 6 values as [1,4,1]");
    // Nothing above left a device error behind.
    gpu().unwrap().sync().unwrap();
}
