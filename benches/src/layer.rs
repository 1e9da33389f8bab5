//! The translators' hidden layer (batch 128, 256 -> 256, batch statistics, dropout 0.1)
//! alone: its matrix product, then the whole layer forward and backward on the fused
//! path (`ops::bn_layer`) and on the unfused one (`set_fused(false)`), timed as
//! `dense::time_ms` does (wall time and, on a CPU adapter, the process's CPU time per
//! device thread: what the call would take with the machine to itself).

use crate::dense::{time_ms, Timing};
use crate::row::Row;
use logan_engine::autograd::grad_with_seed;
use logan_engine::nn::{self, BatchNorm, BnMode, Linear};
use logan_engine::ops::linear;
use logan_engine::{no_grad, set_fused, Result, Tensor};
use rand::{Rng, SeedableRng};

fn randn(n: usize, seed: u64) -> Vec<f32> {
    let mut r = rand::rngs::StdRng::seed_from_u64(seed);
    (0..n).map(|_| r.random_range(-1.0f32..1.0)).collect()
}

fn row(name: &str, t: Timing, flops: f64) -> Row {
    let mut note = String::new();
    if let Some(d) = t.device {
        note = format!("device time {d:.3} ms");
    }
    Row::new(name, t.wall, None).gflops(flops / (t.wall * 1e6)).note(note)
}

fn run_inner(quick: bool) -> Result<Vec<Row>> {
    let (b, k, n) = if quick { (32, 64, 64) } else { (128, 256, 256) };
    let reps = if quick { 2 } else { 5 };
    let mut rng = rand::rngs::StdRng::seed_from_u64(5);
    let fc = Linear::new("fc", k, n, &mut rng)?;
    let bn = BatchNorm::new("bn", n)?;
    let x = Tensor::param(&randn(b * k, 1), &[b, k])?;
    let dy = Tensor::from_f32(&randn(b * n, 2), &[b, n])?;
    let product = 2.0 * (b * k * n) as f64;
    let shape = format!("{b}x{k} -> {n}");
    let mut rows = vec![row(
        &format!("{shape}: linear (x W + b)"),
        time_ms(reps, || no_grad(|| linear(&x, &fc.w, &fc.b, false))),
        product,
    )];
    let layer = || nn::fc_bn_relu(&fc, &bn, &x, BnMode::Batch { update: false }, Some((0.1, 3)));
    let wrt = [&x, &fc.w, &fc.b, &bn.gamma, &bn.beta];
    for fused in [true, false] {
        set_fused(fused);
        let label = if fused { "fused" } else { "unfused" };
        let count = |f: &dyn Fn()| -> Result<u64> {
            let g = logan_engine::gpu()?;
            let d0 = g.stats().dispatches;
            f();
            Ok(g.stats().dispatches - d0)
        };
        let fwd = time_ms(reps, || no_grad(layer).expect("layer"));
        let n_fwd = count(&|| drop(no_grad(layer)))?;
        let fwd =
            row(&format!("{shape}: layer forward, {label}"), fwd, product).note_suffix(&format!("{n_fwd} dispatches"));
        // The headline (`gpu-check.sh`'s summary): the fused forward.
        rows.push(if fused { fwd.headline() } else { fwd });
        let y = layer()?;
        let bwd = time_ms(reps, || grad_with_seed(&y, &dy, &wrt, false).expect("backward"));
        let n_bwd = count(&|| drop(grad_with_seed(&y, &dy, &wrt, false)))?;
        rows.push(
            row(&format!("{shape}: layer backward (dx, dW, db, dgamma, dbeta), {label}"), bwd, 2.0 * product)
                .note_suffix(&format!("{n_bwd} dispatches")),
        );
    }
    set_fused(true);
    Ok(rows)
}

pub fn run(quick: bool) -> Vec<Row> {
    match run_inner(quick) {
        Ok(r) => r,
        Err(e) => {
            set_fused(true);
            vec![Row::new("layer", f64::NAN, None).note(format!("failed: {e}"))]
        }
    }
}
