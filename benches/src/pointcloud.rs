//! Point-cloud kernels of the LOGAN encoder at its shapes (B = 32 clouds of N = 2,048
//! points; SA1..SA4 = 512/0.1, 256/0.2, 128/0.3, 32/0.4 centroids/radius, k = 64):
//! farthest-point sampling, ball query, grouping (forward, backward), max-pooling over
//! each ball (forward, backward) and Chamfer distance (forward + backward, 32 x 2,048
//! against 32 x 2,048). Each GPU time is beside the same work done by the CPU reference
//! in the same run, multithreaded over the batch (`std::thread::scope`, one chunk of
//! clouds per available core); the note gives the ratio cpu / gpu.
//!
//! Data: points on a sphere of radius 0.29 (bounding-box diagonal ~1, as LOGAN normalises
//! shapes), so balls are about as full as on real surfaces. Each SA level samples from
//! the previous level's centroids; the grouped features are random, with the widths the
//! encoder has (SA1: xyz only; SA2: 128; SA3, SA4: 256), and the max-pool inputs have
//! the shared MLP's output widths (128, 256, 256, 256).
//!
//! Where a tensor at full batch would exceed the device's largest storage binding
//! (lavapipe: 128 MiB, e.g. SA1's pooled activations 32 x 512 x 64 x 128 floats), the
//! row runs with a smaller batch and its name says so ("B=4").

use crate::row::Row;
use logan_engine::autograd::grad_with_seed;
use logan_engine::ops::ball_query::{ball_query, ball_query_cpu};
use logan_engine::ops::chamfer::{chamfer, chamfer_with_grad_cpu};
use logan_engine::ops::fps::{farthest_point_sample, fps_cpu};
use logan_engine::ops::group::{gather_points, gather_points_cpu, group, group_cpu, scatter_add_cpu};
use logan_engine::ops::reduce::{max_mid, max_mid_cpu};
use logan_engine::ops::sum_all;
use logan_engine::{gpu, grad, Tensor};
use rand::{Rng, SeedableRng};
use std::ops::Range;
use std::time::Instant;

/// One set-abstraction level: centroids, radius, neighbours, input feature width,
/// shared-MLP output width.
#[derive(Clone, Copy)]
struct Level {
    m: usize,
    r: f32,
    k: usize,
    c_in: usize,
    c_out: usize,
}

struct Config {
    b: usize,
    n: usize,
    levels: Vec<Level>,
}

fn config(quick: bool) -> Config {
    let lv = |m, r, k, c_in, c_out| Level { m, r, k, c_in, c_out };
    if quick {
        Config { b: 2, n: 256, levels: vec![lv(64, 0.1, 16, 0, 16), lv(32, 0.2, 16, 16, 32), lv(8, 0.4, 16, 32, 32)] }
    } else {
        Config {
            b: 32,
            n: 2048,
            levels: vec![
                lv(512, 0.1, 64, 0, 128),
                lv(256, 0.2, 64, 128, 256),
                lv(128, 0.3, 64, 256, 256),
                lv(32, 0.4, 64, 256, 256),
            ],
        }
    }
}

fn rng(seed: u64) -> rand::rngs::StdRng {
    rand::rngs::StdRng::seed_from_u64(seed)
}

fn randn(n: usize, seed: u64) -> Vec<f32> {
    let mut r = rng(seed);
    (0..n).map(|_| r.random_range(-1.0f32..1.0)).collect()
}

/// `b` clouds of `n` points on a sphere of radius 0.29 (bounding-box diagonal ~1).
pub fn sphere(b: usize, n: usize, seed: u64) -> Vec<f32> {
    let mut r = rng(seed);
    let mut out = Vec::with_capacity(b * n * 3);
    while out.len() < b * n * 3 {
        let v = [r.random_range(-1.0f32..1.0), r.random_range(-1.0f32..1.0), r.random_range(-1.0f32..1.0)];
        let len = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        if (0.1..=1.0).contains(&len) {
            out.extend(v.iter().map(|x| 0.29 * x / len));
        }
    }
    out
}

/// Runs `f` on chunks of the batch `0..b` on all cores and concatenates the results
/// (each chunk's output is the rows of its clouds, in order).
fn par_batch<T: Send>(b: usize, f: impl Fn(Range<usize>) -> Vec<T> + Sync) -> Vec<T> {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(b.max(1));
    let per = b.div_ceil(threads);
    std::thread::scope(|s| {
        let handles: Vec<_> =
            (0..threads).map(|t| (t * per).min(b)..((t + 1) * per).min(b)).map(|r| s.spawn(|| f(r))).collect();
        handles.into_iter().flat_map(|h| h.join().expect("cpu reference thread")).collect()
    })
}

/// Batches of calls lasting at least ~`target` s, the median of `reps` batches, per call.
fn median_ms(reps: usize, target: f64, mut batch: impl FnMut(usize) -> f64) -> f64 {
    let one = batch(1).max(1e-6);
    let calls = ((target / one).ceil() as usize).clamp(1, 32);
    let mut t: Vec<f64> = (0..reps.max(1)).map(|_| batch(calls) / calls as f64).collect();
    t.sort_by(|a, b| a.partial_cmp(b).unwrap());
    t[t.len() / 2] * 1e3
}

/// GPU ms per call of `f` (recorded work synced around the batch), after a warm-up call.
fn gpu_ms<T>(quick: bool, mut f: impl FnMut() -> T) -> f64 {
    let g = gpu().expect("device");
    drop(f());
    g.sync().expect("sync");
    median_ms(if quick { 1 } else { 3 }, 0.05, |calls| {
        g.sync().expect("sync");
        let t = Instant::now();
        for _ in 0..calls {
            drop(f());
        }
        g.sync().expect("sync");
        t.elapsed().as_secs_f64()
    })
}

/// GPU ms of `run(prepared)` alone: `prepare` (untimed, synced) builds a fresh input
/// each call, e.g. the forward graph that a backward consumes.
fn gpu_ms_prepared<P, T>(quick: bool, mut prepare: impl FnMut() -> P, mut run: impl FnMut(P) -> T) -> f64 {
    let g = gpu().expect("device");
    drop(run(prepare()));
    g.sync().expect("sync");
    median_ms(if quick { 1 } else { 3 }, 0.05, |calls| {
        let mut total = 0.0;
        for _ in 0..calls {
            let p = prepare();
            g.sync().expect("sync");
            let t = Instant::now();
            drop(run(p));
            g.sync().expect("sync");
            total += t.elapsed().as_secs_f64();
        }
        total
    })
}

fn cpu_ms<T>(quick: bool, mut f: impl FnMut() -> T) -> f64 {
    drop(f());
    median_ms(if quick { 1 } else { 3 }, 0.05, |calls| {
        let t = Instant::now();
        for _ in 0..calls {
            drop(f());
        }
        t.elapsed().as_secs_f64()
    })
}

fn row(name: String, gpu: f64, cpu: f64) -> Row {
    Row::new(name, gpu, Some(cpu)).note(format!("cpu/gpu {:.2}", cpu / gpu))
}

/// The largest batch (the full one halved until it fits) whose biggest tensor of
/// `floats_per_cloud` f32 values fits one storage binding, and the name suffix.
fn fit_batch(b: usize, floats_per_cloud: usize) -> (usize, String) {
    let limit = gpu().expect("device").max_binding() as usize;
    let mut bb = b;
    while bb > 1 && bb * floats_per_cloud * 4 > limit {
        bb /= 2;
    }
    (bb, if bb == b { String::new() } else { format!(" B={bb}") })
}

/// Per-cloud slice of a `[b, rows, width]` array.
fn clouds<'a, T>(x: &'a [T], r: &Range<usize>, per_cloud: usize) -> &'a [T] {
    &x[r.start * per_cloud..r.end * per_cloud]
}

/// Timings of every point-cloud kernel at LOGAN's shapes (`quick`: tiny sizes).
pub fn run(quick: bool) -> Vec<Row> {
    let cfg = config(quick);
    let b = cfg.b;
    let mut rows = Vec::new();
    let g = gpu().expect("device");

    // Level inputs: SA1 takes the cloud, SA k+1 the centroids SA k sampled.
    let mut xyz = sphere(b, cfg.n, 1);
    let mut n = cfg.n;
    for (li, lv) in cfg.levels.iter().enumerate() {
        let sa = format!("SA{} ", li + 1);
        let shape = format!("{b}x{n}");
        let xt = Tensor::from_f32(&xyz, &[b, n, 3]).expect("upload");

        // Farthest-point sampling.
        let fps_g = gpu_ms(quick, || farthest_point_sample(&xt, lv.m).expect("fps"));
        let fps_c = cpu_ms(quick, || par_batch(b, |r| fps_cpu(clouds(&xyz, &r, n * 3), r.len(), n, lv.m)));
        // SA1's sampling: one workgroup a cloud, the serial step of the encoder.
        let fps_row = row(format!("{sa}fps {shape} -> {}", lv.m), fps_g, fps_c);
        rows.push(if li == 0 { fps_row.headline() } else { fps_row });
        let fidx = fps_cpu(&xyz, b, n, lv.m);
        let fi_t = farthest_point_sample(&xt, lv.m).expect("fps");
        assert_eq!(fi_t.to_vec_u32().expect("read"), fidx, "fps: GPU and CPU disagree");
        let cen = gather_points_cpu(&xyz, &fidx, b, n, 3, lv.m);
        let ct = gather_points(&xt, &fi_t).expect("gather");

        // Ball query.
        let bq_g = gpu_ms(quick, || ball_query(&xt, &ct, lv.r, lv.k).expect("ball query"));
        let bq_c = cpu_ms(quick, || {
            par_batch(b, |r| {
                ball_query_cpu(clouds(&xyz, &r, n * 3), clouds(&cen, &r, lv.m * 3), r.len(), n, lv.m, lv.r, lv.k)
            })
        });
        rows.push(row(format!("{sa}ball query {}/{}/{} in {shape}", lv.m, lv.r, lv.k), bq_g, bq_c));
        let idx = ball_query_cpu(&xyz, &cen, b, n, lv.m, lv.r, lv.k);
        let filled: f64 = (0..b * lv.m)
            .map(|c| {
                let row = &idx[c * lv.k..(c + 1) * lv.k];
                1 + row.windows(2).take_while(|w| w[1] > w[0]).count()
            })
            .sum::<usize>() as f64
            / (b * lv.m) as f64;
        rows.last_mut().unwrap().note += &format!(", mean ball {filled:.1} of {}", lv.k);

        // Grouping, forward and backward, at a batch whose rows fit one binding.
        let (c_in, w) = (lv.c_in, 3 + lv.c_in);
        let (gb, suffix) = fit_batch(b, lv.m * lv.k * w);
        let feats = randn(b * n * c_in, 10 + li as u64);
        let (xs, fs, cs) = (xyz[..gb * n * 3].to_vec(), feats[..gb * n * c_in].to_vec(), cen[..gb * lv.m * 3].to_vec());
        let is = idx[..gb * lv.m * lv.k].to_vec();
        let xp = Tensor::param(&xs, &[gb, n, 3]).expect("upload");
        let fp = Tensor::param(&fs, &[gb, n, c_in]).expect("upload");
        let cgt = Tensor::from_f32(&cs, &[gb, lv.m, 3]).expect("upload");
        let igt = Tensor::from_u32(&is, &[gb, lv.m, lv.k]).expect("upload");
        let fopt = (c_in > 0).then_some(&fp);
        let gname = format!("{sa}group {gb}x{}x{}x{w}{suffix}", lv.m, lv.k);
        let grp_g = gpu_ms(quick, || group(&xp, fopt, &cgt, &igt).expect("group"));
        let grp_c = cpu_ms(quick, || {
            par_batch(gb, |r| {
                let f = (c_in > 0).then(|| clouds(&fs, &r, n * c_in));
                group_cpu(
                    clouds(&xs, &r, n * 3),
                    f,
                    clouds(&cs, &r, lv.m * 3),
                    clouds(&is, &r, lv.m * lv.k),
                    r.len(),
                    n,
                    lv.m,
                    lv.k,
                    c_in,
                )
            })
        });
        rows.push(row(format!("{gname} fwd"), grp_g, grp_c));
        // Backward: gradients for coordinates and features (with the inverse index,
        // which each new forward graph computes once, in its backward).
        let seed = randn(gb * lv.m * lv.k * w, 20 + li as u64);
        let seed_t = Tensor::from_f32(&seed, &[gb * lv.m * lv.k, w]).expect("upload");
        let wrt: Vec<&Tensor> = if c_in > 0 { vec![&xp, &fp] } else { vec![&xp] };
        let grp_bg = gpu_ms_prepared(
            quick,
            || group(&xp, fopt, &cgt, &igt).expect("group"),
            |out| grad_with_seed(&out, &seed_t, &wrt, false).expect("backward"),
        );
        let l = lv.m * lv.k;
        let grp_bc = cpu_ms(quick, || {
            par_batch(gb, |r| {
                let rows_g = clouds(&seed, &r, l * w);
                let ir = clouds(&is, &r, l);
                let gx: Vec<f32> = rows_g.chunks(w).flat_map(|row| row[..3].to_vec()).collect();
                let mut out = scatter_add_cpu(&gx, ir, r.len(), n, 3, l);
                if c_in > 0 {
                    let gf: Vec<f32> = rows_g.chunks(w).flat_map(|row| row[3..].to_vec()).collect();
                    out.extend(scatter_add_cpu(&gf, ir, r.len(), n, c_in, l));
                }
                out
            })
        });
        rows.push(row(format!("{gname} bwd"), grp_bg, grp_bc));

        // Max-pool over each ball of the shared MLP's output, forward and backward.
        let co = lv.c_out;
        let (pb, suffix) = fit_batch(b, lv.m * lv.k * co);
        let act = randn(pb * lv.m * lv.k * co, 30 + li as u64);
        let ap = Tensor::param(&act, &[pb * lv.m * lv.k, co]).expect("upload");
        let pname = format!("{sa}max over k {pb}x{}x{}x{co}{suffix}", lv.m, lv.k);
        let mp_g = gpu_ms(quick, || max_mid(&ap, pb * lv.m, lv.k, co).expect("max"));
        let per = lv.m * lv.k * co;
        let mp_c = cpu_ms(quick, || par_batch(pb, |r| max_mid_cpu(clouds(&act, &r, per), r.len() * lv.m, lv.k, co).0));
        rows.push(row(format!("{pname} fwd"), mp_g, mp_c));
        let gout = randn(pb * lv.m * co, 40 + li as u64);
        let gout_t = Tensor::from_f32(&gout, &[pb * lv.m, co]).expect("upload");
        let mp_bg = gpu_ms_prepared(
            quick,
            || max_mid(&ap, pb * lv.m, lv.k, co).expect("max").0,
            |v| grad_with_seed(&v, &gout_t, &[&ap], false).expect("backward"),
        );
        let (_, arg) = max_mid_cpu(&act, pb * lv.m, lv.k, co);
        let mp_bc = cpu_ms(quick, || {
            par_batch(pb, |r| {
                let mut dx = vec![0f32; r.len() * per];
                for (o, c) in (r.start * lv.m..r.end * lv.m).enumerate() {
                    for ch in 0..co {
                        let kk = arg[c * co + ch] as usize;
                        dx[(o * lv.k + kk) * co + ch] = gout[c * co + ch];
                    }
                }
                dx
            })
        });
        rows.push(row(format!("{pname} bwd"), mp_bg, mp_bc));

        xyz = cen;
        n = lv.m;
        g.sync().expect("sync");
    }

    // Chamfer, forward + backward, a against b of the same size.
    let (cn, cm) = (cfg.n, cfg.n);
    let a = sphere(b, cn, 50);
    let q: Vec<f32> = sphere(b, cm, 51).iter().map(|v| v * 1.1).collect();
    let at = Tensor::param(&a, &[b, cn, 3]).expect("upload");
    let qt = Tensor::param(&q, &[b, cm, 3]).expect("upload");
    let ch_g = gpu_ms(quick, || {
        let loss = sum_all(&chamfer(&at, &qt).expect("chamfer")).expect("sum");
        grad(&loss, &[&at, &qt], false).expect("backward")
    });
    let ones = vec![1f32; b];
    let ch_c = cpu_ms(quick, || {
        par_batch(b, |r| {
            let (l, ga, gb) = chamfer_with_grad_cpu(
                clouds(&a, &r, cn * 3),
                clouds(&q, &r, cm * 3),
                r.len(),
                cn,
                cm,
                Some(&ones[r.clone()]),
            );
            vec![(l, ga, gb)]
        })
    });
    rows.push(row(format!("chamfer fwd+bwd {b}x{cn} vs {b}x{cm}"), ch_g, ch_c));
    rows
}
