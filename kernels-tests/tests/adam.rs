//! Adam (`optim::Adam`, shaders/adam.wgsl) against its CPU reference over several steps,
//! with gradients in parts (one dispatch for every parameter) and the unfused path.
//!
//! The parts test counts dispatches and switches the fused path off for a while, so it
//! takes the device `exclusive`ly and the other test `shared`.

use kernels_tests::*;
use logan_engine::nn::Param;
use logan_engine::optim::{adam_cpu, Adam, AdamConfig};
use logan_engine::{gpu, Tensor};

#[test]
fn adam_matches_cpu_over_three_steps() {
    let _g = shared();
    let cfg = AdamConfig { lr: 1e-2, ..AdamConfig::default() };
    let sizes = [1usize, 7, 300];
    let init: Vec<Vec<f32>> = sizes.iter().enumerate().map(|(i, &n)| randn(n, 1500 + i as u64)).collect();
    let params: Vec<Param> = init
        .iter()
        .enumerate()
        .map(|(i, d)| Param { name: format!("p{i}"), tensor: Tensor::param(d, &[d.len()]).unwrap() })
        .collect();
    let mut adam = Adam::new(params.clone(), cfg).unwrap();
    let mut cpu_p = init.clone();
    let mut cpu_m: Vec<Vec<f32>> = sizes.iter().map(|&n| vec![0.0; n]).collect();
    let mut cpu_v = cpu_m.clone();
    for step in 1..=3u64 {
        let grads: Vec<Vec<f32>> =
            sizes.iter().enumerate().map(|(i, &n)| randn(n, 1600 + 10 * step + i as u64)).collect();
        let gt: Vec<Tensor> = grads.iter().map(|g| tensor(g, &[g.len()])).collect();
        adam.step(&gt).unwrap();
        for i in 0..sizes.len() {
            adam_cpu(&mut cpu_p[i], &grads[i], &mut cpu_m[i], &mut cpu_v[i], cfg, step);
        }
        for i in 0..sizes.len() {
            // Tolerance: abs 1e-6 + rel 1e-5 (f32 kernel vs the f64 reference; each step
            // moves a parameter by about lr = 1e-2).
            assert_close(&format!("adam p{i} step {step}"), &values(&params[i].tensor), &cpu_p[i], 1e-6, 1e-5);
            assert_close(&format!("adam m{i} step {step}"), &values(&adam.m[i]), &cpu_m[i], 1e-7, 1e-5);
            assert_close(&format!("adam v{i} step {step}"), &values(&adam.v[i]), &cpu_v[i], 1e-9, 1e-5);
        }
    }
    assert_eq!(adam.step, 3);
    // Wrong gradient count or shape: an error.
    assert!(adam.step(&[tensor(&[0.0], &[1])]).is_err());
    let wrong: Vec<Tensor> = sizes.iter().map(|&n| tensor(&vec![0.0; n + 1], &[n + 1])).collect();
    assert!(adam.step(&wrong).is_err());
}

/// Adam with several gradient contributions per parameter (one per use, as
/// `grad_parts` returns them) and none for one: the update of the summed gradient, in one
/// dispatch, bitwise the same as the unfused path (sums first, one dispatch per
/// parameter), and both against the CPU reference.
#[test]
fn adam_sums_gradient_parts_in_one_dispatch() {
    let _g = exclusive();
    let cfg = AdamConfig { lr: 1e-2, ..AdamConfig::default() };
    let sizes = [1usize, 7, 300, 64];
    let counts = [3usize, 1, 2, 0];
    let init: Vec<Vec<f32>> = sizes.iter().enumerate().map(|(i, &n)| randn(n, 1700 + i as u64)).collect();
    let make = || -> (Vec<Param>, Adam) {
        let params: Vec<Param> = init
            .iter()
            .enumerate()
            .map(|(i, d)| Param { name: format!("p{i}"), tensor: Tensor::param(d, &[d.len()]).unwrap() })
            .collect();
        let adam = Adam::new(params.clone(), cfg).unwrap();
        (params, adam)
    };
    let (fused_p, mut fused) = make();
    let (unfused_p, mut unfused) = make();
    let mut cpu_p = init.clone();
    let mut cpu_m: Vec<Vec<f32>> = sizes.iter().map(|&n| vec![0.0; n]).collect();
    let mut cpu_v = cpu_m.clone();
    for step in 1..=3u64 {
        let parts: Vec<Vec<Vec<f32>>> = sizes
            .iter()
            .zip(counts)
            .enumerate()
            .map(|(i, (&n, c))| (0..c).map(|k| randn(n, 1800 + 100 * step + 10 * i as u64 + k as u64)).collect())
            .collect();
        let tensors: Vec<Vec<Tensor>> =
            parts.iter().map(|ps| ps.iter().map(|g| tensor(g, &[g.len()])).collect()).collect();
        let before = gpu().unwrap().stats().dispatches;
        fused.step_parts(&tensors).unwrap();
        assert_eq!(gpu().unwrap().stats().dispatches - before, 1, "one Adam dispatch for every parameter");
        logan_engine::set_fused(false);
        let r = unfused.step_parts(&tensors);
        logan_engine::set_fused(true);
        r.unwrap();
        for i in 0..sizes.len() {
            // The f32 sum in order, as the kernel and `grad` make it.
            let mut g = vec![0f32; sizes[i]];
            for p in &parts[i] {
                g.iter_mut().zip(p).for_each(|(a, b)| *a += b);
            }
            adam_cpu(&mut cpu_p[i], &g, &mut cpu_m[i], &mut cpu_v[i], cfg, step);
        }
        for i in 0..sizes.len() {
            let got = values(&fused_p[i].tensor);
            assert_eq!(got, values(&unfused_p[i].tensor), "p{i} step {step}: fused and unfused");
            assert_eq!(values(&fused.m[i]), values(&unfused.m[i]), "m{i} step {step}: fused and unfused");
            assert_eq!(values(&fused.v[i]), values(&unfused.v[i]), "v{i} step {step}: fused and unfused");
            // Tolerance as above.
            assert_close(&format!("adam parts p{i} step {step}"), &got, &cpu_p[i], 1e-6, 1e-5);
            assert_close(&format!("adam parts m{i} step {step}"), &values(&fused.m[i]), &cpu_m[i], 1e-7, 1e-5);
        }
    }
    // The moments are views of one arena: writing one (a checkpoint restore) leaves the
    // others alone and is what the next step reads.
    let others: Vec<Vec<f32>> = fused.m.iter().map(values).collect();
    fused.m[2].write_f32(&vec![0.5; 300]).unwrap();
    assert_eq!(values(&fused.m[2]), vec![0.5; 300]);
    for i in [0, 1, 3] {
        assert_eq!(values(&fused.m[i]), others[i], "m{i} after writing m2");
    }
}
