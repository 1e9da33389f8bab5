//! The exact network of the paper (`AeConfig::default()`: 2,048 points, four SA layers
//! of 512/256/128/32 centroids with 64 neighbours and the paper's widths, the decoder
//! 256-256-512-1024-6144) trains a step on whatever adapter is present (lavapipe in CI),
//! at batch 2. The same step with the engine's split thresholds lowered, so that every
//! SA layer's grouped tensors split into pieces and its weight gradients over K, gives
//! the same loss bit for bit (the forward pass splits only into independent rows) and
//! the same gradients within a stated tolerance (the K ranges add in another order).

mod common;
use common::shape;
use logan_engine::device::{with_split_limits, SplitLimits};
use logan_engine::optim::{Adam, AdamConfig};
use logan_engine::{gpu, grad, Tensor};
use logan_gpu::config::{AeConfig, AeTrainConfig};
use logan_gpu::model::autoencoder::Autoencoder;
use logan_gpu::stage_ae::emd_params;
use rand::SeedableRng;

#[test]
fn paper_network_trains_a_step_and_its_split_agrees() {
    let cfg = AeConfig::default();
    let (b, n) = (2, cfg.points);
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let x: Vec<f32> = (0..b).flat_map(|i| shape(i % 2, n, &mut rng)).flatten().collect();
    let train = AeTrainConfig::default();
    let ae = Autoencoder::new(&cfg, train.seed).unwrap();
    let params: Vec<Tensor> = ae.params().into_iter().map(|p| p.tensor).collect();
    let emd = emd_params(&train);
    let xt = Tensor::from_f32(&x, &[b, n, 3]).unwrap();
    let step = || -> logan_engine::Result<(f32, Vec<Tensor>, u64)> {
        let d0 = gpu()?.stats().dispatches;
        let out = ae.loss(&xt, &emd)?;
        let refs: Vec<&Tensor> = params.iter().collect();
        let grads = grad(&out.loss, &refs, false)?;
        let loss = out.loss.item()?;
        Ok((loss, grads, gpu()?.stats().dispatches - d0))
    };
    let (loss, grads, whole_dispatches) = step().unwrap();
    // 26 MiB bindings: SA1's and SA2's widest activations (32 MiB) and their adjoints
    // split in 2 pieces, while the decoder's 24 MiB weight still fits one (a larger
    // weight would split its product over K); 4,096 loop trips: the weight gradients of
    // SA1 (65,536 rows), SA2 (32,768) and SA3 (16,384) in K ranges of 16,380.
    let limits = SplitLimits { binding_bytes: 26 << 20, loop_trips: 4096 };
    let (split_loss, split_grads, split_dispatches) = with_split_limits(limits, step).unwrap();
    assert!(loss.is_finite() && loss > 0.0, "loss {loss}");
    assert!(split_dispatches > whole_dispatches, "split {split_dispatches} vs {whole_dispatches} dispatches");
    assert_eq!(loss.to_bits(), split_loss.to_bits(), "loss whole {loss} vs split {split_loss}");
    // Tolerance per parameter: 1e-4 of its gradient's largest magnitude (f32 sums over
    // up to 65,536 rows, in two orders).
    for ((p, g), s) in ae.params().iter().zip(&grads).zip(&split_grads) {
        let (g, s) = (g.to_vec_f32().unwrap(), s.to_vec_f32().unwrap());
        let scale = g.iter().fold(0f32, |m, v| m.max(v.abs()));
        assert!(g.iter().all(|v| v.is_finite()), "{}: gradient not finite", p.name);
        for (i, (a, c)) in g.iter().zip(&s).enumerate() {
            assert!((a - c).abs() <= 1e-4 * scale + 1e-12, "{} [{i}]: whole {a} vs split {c}", p.name);
        }
    }
    assert!(grads.iter().any(|g| g.to_vec_f32().unwrap().iter().any(|v| *v != 0.0)), "all gradients zero");
    // The step itself: Adam moves every weight matrix.
    let before: Vec<Vec<f32>> = params.iter().map(|p| p.to_vec_f32().unwrap()).collect();
    let mut adam = Adam::new(ae.params(), AdamConfig { lr: train.lr, ..AdamConfig::default() }).unwrap();
    adam.step(&grads).unwrap();
    for ((p, b0), t) in ae.params().iter().zip(&before).zip(&params) {
        let after = t.to_vec_f32().unwrap();
        assert!(after.iter().all(|v| v.is_finite()), "{}: not finite after the step", p.name);
        if p.name.ends_with(".w") {
            assert_ne!(&after, b0, "{}: unchanged by the step", p.name);
        }
    }
    let (next, _, _) = step().unwrap();
    assert!(next.is_finite(), "loss after the step {next}");
}
