//! The translator stage's training iteration (`stage_gan::iteration`: critic steps with
//! the gradient penalty, then the translator step) on twin models from one seed, at tiny
//! widths the fused layers take: the same seed gives bitwise the same losses and weights
//! (reproducibility run to run), and the fused path agrees with the unfused one to
//! float rounding.

use logan_engine::optim::{Adam, AdamConfig};
use logan_gpu::config::TranslatorConfig;
use logan_gpu::model::translator::LatentGan;
use logan_gpu::stage_gan::{iteration, GanOptimisers};
use rand::{Rng, SeedableRng};

fn cfg() -> TranslatorConfig {
    TranslatorConfig {
        code_dim: 16,
        translator_hidden: vec![16, 16],
        critic_hidden: vec![16, 16],
        batch: 8,
        ..TranslatorConfig::default()
    }
}

/// Three iterations from scratch: every logged loss, then every weight by name.
fn run(fused: bool) -> (Vec<f32>, Vec<(String, Vec<f32>)>) {
    logan_engine::set_fused(fused);
    let cfg = cfg();
    let gan = LatentGan::new(&cfg).unwrap();
    let adam = |p| Adam::new(p, AdamConfig { lr: cfg.lr, beta1: cfg.beta1, ..AdamConfig::default() }).unwrap();
    let mut opt =
        GanOptimisers { fa: adam(gan.f_a.params()), fb: adam(gan.f_b.params()), t: adam(gan.translator_params()) };
    let mut data = rand::rngs::StdRng::seed_from_u64(11);
    let d = cfg.code_dim;
    let xa: Vec<f32> = (0..40 * d).map(|_| data.random_range(-1.0f32..1.0)).collect();
    let xb: Vec<f32> = (0..40 * d).map(|_| data.random_range(-0.5f32..1.5)).collect();
    let mut rng = rand::rngs::StdRng::seed_from_u64(12);
    let mut losses = Vec::new();
    for it in 0..3u32 {
        let l = iteration(&gan, &mut opt, &xa, &xb, d, cfg.batch, &mut rng, it * 977).unwrap();
        for t in [&l.critic, &l.wasserstein, &l.translator] {
            losses.push(t.item().unwrap());
        }
    }
    let weights = [&gan.t_ab, &gan.t_ba, &gan.f_a, &gan.f_b]
        .iter()
        .flat_map(|n| n.params())
        .map(|p| (p.name.clone(), p.tensor.to_vec_f32().unwrap()))
        .collect();
    logan_engine::set_fused(true);
    (losses, weights)
}

#[test]
fn same_seed_same_bits_and_fused_agrees_with_unfused() {
    logan_engine::gpu().expect("a GPU adapter (on CI: lavapipe)");
    let (l1, w1) = run(true);
    let (l2, w2) = run(true);
    assert_eq!(l1, l2, "losses of two same-seed runs");
    assert_eq!(w1, w2, "weights of two same-seed runs");
    assert!(l1.iter().all(|v| v.is_finite()), "losses {l1:?}");
    let (lu, wu) = run(false);
    // To float rounding: abs 1e-4 + rel 1e-3 after three Adam steps (Adam divides by the
    // root of the second moment, which magnifies rounding of small gradients).
    for (i, (f, u)) in l1.iter().zip(&lu).enumerate() {
        assert!((f - u).abs() <= 1e-4 + 1e-3 * u.abs(), "loss {i}: fused {f}, unfused {u}");
    }
    // Weights to within what Adam can make of rounding: its first steps move a weight by
    // about lr whatever the gradient's size, so where a gradient is near 0 (the biases
    // before batch norm, which subtracts them again, have exactly 0 but for rounding) the
    // two paths may step by lr in opposite directions: |difference| <= 2 lr a step (the
    // critics take `critic_steps` a iteration).
    let tol = 2.0 * (3 * cfg().critic_steps) as f32 * cfg().lr;
    for ((name, f), (_, u)) in w1.iter().zip(&wu) {
        for (j, (a, b)) in f.iter().zip(u).enumerate() {
            assert!((a - b).abs() <= tol, "{name}[{j}]: fused {a}, unfused {b} (tolerance {tol})");
        }
    }
}
