use kernels_tests::*;
use logan_engine::{ops, Tensor};

#[test]
fn add_and_matmul_run() {
    device();
    let a = Tensor::from_f32(&[1.0, 2.0, 3.0, 4.0], &[2, 2]).unwrap();
    let b = Tensor::from_f32(&[1.0, 0.0, 0.0, 1.0], &[2, 2]).unwrap();
    let c = ops::matmul(&a, &b, false, false).unwrap();
    assert_eq!(c.to_vec_f32().unwrap(), vec![1.0, 2.0, 3.0, 4.0]);
    let d = ops::add(&a, &b).unwrap();
    assert_eq!(d.to_vec_f32().unwrap(), vec![2.0, 2.0, 3.0, 5.0]);
    let s = ops::sum_all(&a).unwrap();
    assert_eq!(s.item().unwrap(), 10.0);
}
