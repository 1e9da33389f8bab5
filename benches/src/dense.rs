//! Dense kernels: the device's FMA peak (`shaders/fma_peak.wgsl`), then the matmul shapes
//! of the model, forward and the two backward products of `linear`, as ms per call,
//! GFLOP/s (2MNK/t) and share of that peak.

use crate::row::Row;
use logan_engine::device::Kernel;
use logan_engine::ops::matmul::matmul_cpu;
use logan_engine::ops::{linear, matmul};
use logan_engine::{gpu, no_grad, DType, Tensor};
use rand::{Rng, SeedableRng};
use std::time::Instant;

const FMA_PEAK: Kernel =
    Kernel { name: "fma_peak.wgsl::fma_peak", source: include_str!("../../shaders/fma_peak.wgsl"), entry: "fma_peak" };
const PEAK_WG: u32 = 64;
/// Flops one invocation does per loop trip (4 x 8 vec4 FMAs).
const PEAK_FLOPS_PER_TRIP: f64 = 256.0;

/// Wall time of one call of `f` in ms, the best of `reps` timed batches (each of enough
/// calls to last ~20 ms, synced at the end) after one warm-up call (pipeline creation).
/// The best rather than the median: on a shared CPU host other load only ever adds time.
pub fn time_ms<T>(reps: usize, mut f: impl FnMut() -> T) -> f64 {
    let g = gpu().expect("device");
    drop(f());
    g.sync().expect("sync");
    let t = Instant::now();
    drop(f());
    g.sync().expect("sync");
    let one = t.elapsed().as_secs_f64();
    let calls = ((0.02 / one.max(1e-6)).ceil() as usize).clamp(1, 64);
    let times: Vec<f64> = (0..reps.max(1))
        .map(|_| {
            let t = Instant::now();
            for _ in 0..calls {
                drop(f());
            }
            g.sync().expect("sync");
            t.elapsed().as_secs_f64() * 1e3 / calls as f64
        })
        .collect();
    times.iter().cloned().fold(f64::INFINITY, f64::min)
}

fn randn(n: usize, seed: u64) -> Vec<f32> {
    let mut r = rand::rngs::StdRng::seed_from_u64(seed);
    (0..n).map(|_| r.random_range(-1.0f32..1.0)).collect()
}

/// Device's practical FMA throughput in GFLOP/s, and the row reporting it.
pub fn fma_peak(quick: bool) -> (f64, Row) {
    let g = gpu().expect("device");
    let groups: u32 = 512;
    let iters: u32 = if quick { 64 } else { 256 };
    let n = (groups * PEAK_WG) as usize;
    let out = Tensor::empty(&[n], DType::F32, "fma_peak").expect("alloc");
    let params = [iters, 0.9999f32.to_bits(), 1e-4f32.to_bits()];
    let ms = time_ms(if quick { 3 } else { 5 }, || {
        g.dispatch(&FMA_PEAK, &[("WG", PEAK_WG as f64)], &params, &[(1, out.buffer())], [groups, 1, 1])
            .expect("dispatch")
    });
    let sum: f32 = out.to_vec_f32().expect("read").iter().sum();
    let flops = n as f64 * iters as f64 * PEAK_FLOPS_PER_TRIP;
    let gf = flops / (ms * 1e6);
    let row = Row::new("fma_peak (8 vec4 acc/inv)", ms, None)
        .gflops(gf)
        .note(format!("{n} inv x {iters} trips; checksum {sum:.3e}"));
    (gf, row)
}

/// The transposition variants of one `linear` layer with x [m, k], w [k, n].
#[derive(Clone, Copy)]
enum Prod {
    /// y = relu(x w + b): [m, k] @ [k, n].
    Forward,
    /// dx = g w^T: [m, n] @ [k, n]^T.
    GradX,
    /// dw = x^T g: [m, k]^T @ [m, n].
    GradW,
}

fn bench_shape(m: usize, k: usize, n: usize, prod: Prod, peak: f64, reps: usize) -> Row {
    let x = Tensor::from_f32(&randn(m * k, 1), &[m, k]).unwrap();
    let w = Tensor::from_f32(&randn(k * n, 2), &[k, n]).unwrap();
    let b = Tensor::from_f32(&randn(n, 3), &[n]).unwrap();
    let gy = Tensor::from_f32(&randn(m * n, 4), &[m, n]).unwrap();
    let (label, ms) = no_grad(|| match prod {
        Prod::Forward => {
            (format!("{m}x{k} @ {k}x{n} fwd (linear+relu)"), time_ms(reps, || linear(&x, &w, &b, true).unwrap()))
        }
        Prod::GradX => {
            (format!("{m}x{n} @ ({k}x{n})^T dx=g W^T"), time_ms(reps, || matmul(&gy, &w, false, true).unwrap()))
        }
        Prod::GradW => {
            (format!("({m}x{k})^T @ {m}x{n} dW=x^T g"), time_ms(reps, || matmul(&x, &gy, true, false).unwrap()))
        }
    });
    let gf = 2.0 * (m * n * k) as f64 / (ms * 1e6);
    Row::new(label, ms, None).gflops(gf).note(format!("{:.1}% of peak", 100.0 * gf / peak))
}

pub fn run(quick: bool) -> Vec<Row> {
    let (peak, peak_row) = fma_peak(quick);
    let mut rows = vec![peak_row];
    let reps = if quick { 3 } else { 5 };
    // (m, k, n) of x [m, k] @ w [k, n]: a 256-wide layer at batch 32, the grouped point
    // MLP (65,536 points, 128 -> 128) and the decoder's last layer (1024 -> 2048 x 3).
    let shapes: &[(usize, usize, usize)] = &[(32, 256, 256), (65536, 128, 128), (32, 1024, 6144)];
    for &(m, k, n) in shapes {
        for prod in [Prod::Forward, Prod::GradX, Prod::GradW] {
            let mut r = bench_shape(m, k, n, prod, peak, reps);
            if m == 32 && k == 256 && n == 256 && matches!(prod, Prod::Forward) {
                r.cpu_ms = Some(cpu_ref_ms(m, k, n));
                r.note += "; cpu: naive 1 thread (matmul_cpu)";
            }
            rows.push(r);
        }
    }
    rows
}

/// Single-threaded naive CPU product (the engine's f64-accumulating reference), for scale.
fn cpu_ref_ms(m: usize, k: usize, n: usize) -> f64 {
    let a = randn(m * k, 1);
    let b = randn(k * n, 2);
    let bias = randn(n, 3);
    let mut best = f64::INFINITY;
    for _ in 0..3 {
        let t = Instant::now();
        let c = matmul_cpu(&a, &b, Some(&bias), m, n, k, false, false, true);
        best = best.min(t.elapsed().as_secs_f64() * 1e3);
        std::hint::black_box(c);
    }
    best
}
