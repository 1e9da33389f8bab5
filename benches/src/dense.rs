//! Dense kernels: the device's FMA peak (`shaders/fma_peak.wgsl`), then the matmul shapes
//! of the model, forward and the two backward products of `linear`, as ms per call,
//! GFLOP/s (2MNK/t) and share of that peak.

use crate::row::Row;
use logan_engine::device::Kernel;
use logan_engine::ops::linear;
use logan_engine::ops::matmul::{matmul_cpu, matmul_planned, plan_for, tile_for, Plan};
use logan_engine::{gpu, no_grad, DType, Tensor};
use rand::{Rng, SeedableRng};
use std::time::Instant;

const FMA_PEAK: Kernel =
    Kernel { name: "fma_peak.wgsl::fma_peak", source: include_str!("../../shaders/fma_peak.wgsl"), entry: "fma_peak" };
const FMA_PEAK3: Kernel = Kernel {
    name: "fma_peak.wgsl::fma_peak3",
    source: include_str!("../../shaders/fma_peak.wgsl"),
    entry: "fma_peak3",
};
const PEAK_WG: u32 = 64;
/// Flops of one round of 8 vec4 FMAs; the peak kernel does `ROUNDS` a loop trip.
const PEAK_FLOPS_PER_ROUND: f64 = 64.0;

/// Time per call in ms: `wall` (what a caller waits), and on a CPU adapter `device`, the
/// process's CPU time spread over the device's threads: llvmpipe runs the kernels on this
/// process's threads, so this is what the call would take with the machine to itself.
#[derive(Debug, Clone, Copy)]
pub struct Timing {
    pub wall: f64,
    pub device: Option<f64>,
}

/// Whole-process CPU time in ns (all threads), from /proc; None where unavailable.
pub fn process_cpu_ns() -> Option<u64> {
    let mut total = 0u64;
    for e in std::fs::read_dir("/proc/self/task").ok()? {
        total += schedstat_ns(&e.ok()?.path().join("schedstat"))?;
    }
    Some(total)
}

/// The CPU time (ns) a `schedstat` file of /proc gives: its first field.
fn schedstat_ns(path: &std::path::Path) -> Option<u64> {
    std::fs::read_to_string(path).ok()?.split_whitespace().next()?.parse::<u64>().ok()
}

/// The calling thread's CPU time in ns, from /proc; None where unavailable. Beside
/// [`process_cpu_ns`] it separates the engine's own host work (the tape, recording,
/// submits) from the driver's threads.
pub fn thread_cpu_ns() -> Option<u64> {
    schedstat_ns(std::path::Path::new("/proc/thread-self/schedstat"))
}

/// Threads llvmpipe runs kernels on (its default: one per CPU).
pub fn device_threads() -> f64 {
    std::env::var("LP_NUM_THREADS")
        .ok()
        .and_then(|s| s.parse::<f64>().ok())
        .filter(|&t| t >= 1.0)
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()) as f64)
}

/// Times `f` (synced): one warm-up call (pipeline creation), then `reps` batches of enough
/// calls to last ~20 ms each; the best batch of each measure. The best rather than the
/// median: on a shared host other load only ever adds time.
pub fn time_ms<T>(reps: usize, mut f: impl FnMut() -> T) -> Timing {
    let g = gpu().expect("device");
    // (wgpu is not a direct dependency of this crate, hence the Debug name.)
    let cpu_adapter = format!("{:?}", g.info.device_type) == "Cpu";
    drop(f());
    g.sync().expect("sync");
    let t = Instant::now();
    drop(f());
    g.sync().expect("sync");
    let one = t.elapsed().as_secs_f64();
    let calls = ((0.02 / one.max(1e-6)).ceil() as usize).clamp(1, 64);
    let threads = device_threads();
    let mut best = Timing { wall: f64::INFINITY, device: None };
    for _ in 0..reps.max(1) {
        let c0 = if cpu_adapter { process_cpu_ns() } else { None };
        let t = Instant::now();
        for _ in 0..calls {
            drop(f());
        }
        g.sync().expect("sync");
        let wall = t.elapsed().as_secs_f64() * 1e3 / calls as f64;
        best.wall = best.wall.min(wall);
        if let (Some(c0), Some(c1)) = (c0, process_cpu_ns()) {
            let dev = (c1 - c0) as f64 / 1e6 / calls as f64 / threads;
            best.device = Some(best.device.map_or(dev, |d: f64| d.min(dev)));
        }
    }
    best
}

fn randn(n: usize, seed: u64) -> Vec<f32> {
    let mut r = rand::rngs::StdRng::seed_from_u64(seed);
    (0..n).map(|_| r.random_range(-1.0f32..1.0)).collect()
}

/// The device's practical FMA throughput in GFLOP/s, on wall and on device time.
#[derive(Debug, Clone, Copy)]
pub struct Peak {
    pub wall: f64,
    pub device: Option<f64>,
}

/// The two FMA-peak kernels of `shaders/fma_peak.wgsl`.
#[derive(Clone, Copy)]
pub enum PeakKernel {
    /// 8 vec4 accumulators, `rounds` (1..=4) rounds of 8 vec4 FMAs a loop trip.
    Acc8 { rounds: u32 },
    /// 3 vec4 accumulators, 12 rounds a trip (fixed in the shader).
    Acc3,
}

/// Measures the FMA throughput of one peak kernel, and the row reporting it. The faster
/// of `Acc8 { rounds: 4 }` and `Acc3` is the peak the matmul rows are compared with (on
/// llvmpipe 8 accumulators spill: the 3-accumulator kernel is about 1.5x faster there).
pub fn fma_peak(quick: bool, which: PeakKernel) -> (Peak, Row) {
    let g = gpu().expect("device");
    let groups: u32 = 512;
    // ~20 ms a dispatch even with --quick: shorter ones understate the peak on wall time.
    let (kernel, acc, rounds, iters) = match which {
        PeakKernel::Acc8 { rounds } => (&FMA_PEAK, 8, rounds, 256 * 4 / rounds),
        PeakKernel::Acc3 => (&FMA_PEAK3, 3, 12, 256),
    };
    let n = (groups * PEAK_WG) as usize;
    let out = Tensor::empty(&[n], DType::F32, "fma_peak").expect("alloc");
    let params = [iters, 0.9999f32.to_bits(), 1e-4f32.to_bits()];
    let t = time_ms(if quick { 3 } else { 5 }, || {
        let constants = [("WG", PEAK_WG as f64), ("ROUNDS", rounds as f64)];
        // fma_peak3's rounds are fixed: it takes WG only.
        let constants = if acc == 3 { &constants[..1] } else { &constants[..] };
        g.dispatch(kernel, constants, &params, &[(1, out.buffer())], [groups, 1, 1]).expect("dispatch")
    });
    let sum: f32 = out.to_vec_f32().expect("read").iter().sum();
    let flops = n as f64 * iters as f64 * rounds as f64 * PEAK_FLOPS_PER_ROUND * acc as f64 / 8.0;
    let peak = Peak { wall: flops / (t.wall * 1e6), device: t.device.map(|d| flops / (d * 1e6)) };
    let mut note = format!("{n} inv x {iters} trips, checksum {sum:.3e}");
    if let Some(d) = peak.device {
        note += &format!("; {d:.1} GFLOP/s on device time");
    }
    let name = format!("fma_peak ({acc} vec4 acc/inv, {rounds} round{}/trip)", if rounds > 1 { "s" } else { "" });
    (peak, Row::new(name, t.wall, None).gflops(peak.wall).note(note))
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

/// One product timed through the ops (`plan: None`, the kernel `plan_for` picks) or with
/// a forced plan (to compare kernels in the same run).
fn bench_shape(m: usize, k: usize, n: usize, prod: Prod, peak: Peak, reps: usize, plan: Option<Plan>) -> Row {
    let x = Tensor::from_f32(&randn(m * k, 1), &[m, k]).unwrap();
    let w = Tensor::from_f32(&randn(k * n, 2), &[k, n]).unwrap();
    let b = Tensor::from_f32(&randn(n, 3), &[n]).unwrap();
    let gy = Tensor::from_f32(&randn(m * n, 4), &[m, n]).unwrap();
    let g = gpu().expect("device");
    let used = plan.unwrap_or(match prod {
        Prod::Forward => plan_for(g, m, n, k, false, false),
        Prod::GradX => plan_for(g, m, k, n, false, true),
        Prod::GradW => plan_for(g, k, n, m, true, false),
    });
    let (label, t) = no_grad(|| match (prod, plan) {
        (Prod::Forward, None) => {
            (format!("{m}x{k} @ {k}x{n} fwd (linear+relu)"), time_ms(reps, || linear(&x, &w, &b, true).unwrap()))
        }
        (Prod::Forward, Some(p)) => (
            format!("{m}x{k} @ {k}x{n} fwd (linear+relu)"),
            time_ms(reps, || matmul_planned(&x, &w, Some(&b), false, false, true, Some(p)).unwrap()),
        ),
        (Prod::GradX, _) => (
            format!("{m}x{n} @ ({k}x{n})^T dx=g W^T"),
            time_ms(reps, || matmul_planned(&gy, &w, None, false, true, false, plan).unwrap()),
        ),
        (Prod::GradW, _) => (
            format!("({m}x{k})^T @ {m}x{n} dW=x^T g"),
            time_ms(reps, || matmul_planned(&x, &gy, None, true, false, false, plan).unwrap()),
        ),
    });
    let flops = 2.0 * (m * n * k) as f64;
    let gf = flops / (t.wall * 1e6);
    let mut note = format!("{:.1}% of peak", 100.0 * gf / peak.wall);
    if let (Some(d), Some(pd)) = (t.device, peak.device) {
        let gd = flops / (d * 1e6);
        note += &format!("; device time {d:.3} ms, {gd:.2} GFLOP/s, {:.1}% of peak", 100.0 * gd / pd);
    }
    note += &format!("; kernel {}", describe(used));
    Row::new(label, t.wall, None).gflops(gf).note(note)
}

fn describe(p: Plan) -> String {
    match p {
        Plan::Tiled(t) => format!(
            "matmul.wgsl {}x{} a lane, {} lanes{}",
            t.tm,
            4 * t.tq,
            t.wg,
            if t.lanes_on_rows { " on rows" } else { "" }
        ),
        Plan::Subgroup { rows, tq, uniform_b } => {
            format!("matmul_sg.wgsl {rows}x{} a lane, B from {}", 4 * tq, if uniform_b { "uniform" } else { "storage" })
        }
    }
}

pub fn run(quick: bool) -> Vec<Row> {
    let (p8, row8) = fma_peak(quick, PeakKernel::Acc8 { rounds: 4 });
    let (p3, row3) = fma_peak(quick, PeakKernel::Acc3);
    let (_, one_round) = fma_peak(quick, PeakKernel::Acc8 { rounds: 1 });
    // The peak is the faster kernel's (on wall time; its device time beside it).
    let (peak, peak_row, other) = if p3.wall > p8.wall { (p3, row3, row8) } else { (p8, row8, row3) };
    let mut rows = vec![
        peak_row.note_prefix("the peak; "),
        other.note_prefix("not the peak; "),
        one_round.note_prefix("for scale, not the peak; "),
    ];
    let reps = if quick { 3 } else { 5 };
    // (m, k, n) of x [m, k] @ w [k, n]: a 256-wide layer at batch 32, the grouped point
    // MLP (65,536 points, 128 -> 128), the decoder's last layer (1024 -> 2048 x 3), and a
    // translator layer at batch 128 beside two such batches in one product (what running
    // the two directions' chains in one dispatch would give their products).
    let shapes: &[(usize, usize, usize)] =
        &[(32, 256, 256), (65536, 128, 128), (32, 1024, 6144), (128, 256, 256), (256, 256, 256)];
    for &(m, k, n) in shapes {
        for prod in [Prod::Forward, Prod::GradX, Prod::GradW] {
            let mut r = bench_shape(m, k, n, prod, peak, reps, None);
            if m == 32 && k == 256 && n == 256 && matches!(prod, Prod::Forward) {
                r.cpu_ms = Some(cpu_ref_ms(m, k, n));
                r.note += "; cpu: naive 1 thread (matmul_cpu)";
            }
            if m == 65536 && matches!(prod, Prod::Forward) {
                // The grouped point MLP's layer: most of a training step's FMAs.
                r = r.headline();
            }
            rows.push(r);
        }
    }
    // The grouped-MLP layer on the general tiled kernel too, when the default is another
    // one: the speed-up measured in the same run.
    let (m, k, n) = (65536, 128, 128);
    let g = gpu().expect("device");
    if let Plan::Subgroup { .. } = plan_for(g, m, n, k, false, false) {
        let tiled = Plan::Tiled(tile_for(g.info.device_type, m, n));
        rows.push(bench_shape(m, k, n, Prod::Forward, peak, reps, Some(tiled)).note_prefix("for comparison; "));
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
