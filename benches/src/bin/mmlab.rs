// TEMPORARY lab harness (to be deleted): mmlab file.wgsl TM TN WGX [check|time|both]
use logan_engine::device::Kernel;
use logan_engine::ops::matmul::matmul_cpu;
use logan_engine::{gpu, DType, Tensor};
use rand::{Rng, SeedableRng};
use std::time::Instant;

fn randn(n: usize, seed: u64) -> Vec<f32> {
    let mut r = rand::rngs::StdRng::seed_from_u64(seed);
    (0..n).map(|_| r.random_range(-1.0f32..1.0)).collect()
}

struct Lab {
    k: Kernel,
    tm: usize,
    tn: usize,
    wgx: usize,
}

impl Lab {
    fn run(
        &self,
        a: &Tensor,
        b: &Tensor,
        bias: Option<&Tensor>,
        m: usize,
        n: usize,
        k: usize,
        ta: bool,
        tb: bool,
        relu: bool,
    ) -> Tensor {
        let out = Tensor::empty(&[m, n], DType::F32, "c").unwrap();
        if let Ok(kc) = std::env::var("CHUNK") {
            let kc: usize = kc.parse().unwrap();
            let gx = n.div_ceil(self.tn * 8);
            let gy = m.div_ceil(self.tm);
            let (gy, gz) = if gy > 65535 {
                let z = gy.div_ceil(65535);
                (gy.div_ceil(z), z)
            } else {
                (gy, 1)
            };
            let bb = bias.map(|t| t.buffer()).unwrap_or(a.buffer());
            let chunks = k.div_ceil(kc).max(1);
            for ci in 0..chunks {
                gpu()
                    .unwrap()
                    .dispatch(
                        &self.k,
                        &[("BIAS", bias.is_some() as u32 as f64), ("RELU", relu as u32 as f64)],
                        &[m as u32, n as u32, k as u32, (ci * kc) as u32, (ci == 0) as u32, (ci + 1 == chunks) as u32],
                        &[(1, a.buffer()), (2, b.buffer()), (3, bb), (4, out.buffer())],
                        [gx as u32, gy as u32, gz as u32],
                    )
                    .unwrap();
            }
            return out;
        }
        let va = if ta { m % 4 == 0 } else { k % 4 == 0 };
        let vb = if tb { k % 4 == 0 } else { n % 4 == 0 };
        let va = va && std::env::var("NOVA").is_err();
        let vb = vb && std::env::var("NOVB").is_err();
        let gx = n.div_ceil(self.tn * self.wgx);
        let gy = m.div_ceil(self.tm);
        let (gy, gz) = if gy > 65535 {
            let z = gy.div_ceil(65535);
            (gy.div_ceil(z), z)
        } else {
            (gy, 1)
        };
        let bb = bias.map(|t| t.buffer()).unwrap_or(a.buffer());
        gpu()
            .unwrap()
            .dispatch(
                &self.k,
                &[
                    ("TA", ta as u32 as f64),
                    ("TB", tb as u32 as f64),
                    ("VA", va as u32 as f64),
                    ("VB", vb as u32 as f64),
                    ("BIAS", bias.is_some() as u32 as f64),
                    ("RELU", relu as u32 as f64),
                ],
                &[m as u32, n as u32, k as u32],
                &[(1, a.buffer()), (2, b.buffer()), (3, bb), (4, out.buffer()), (5, a.buffer()), (6, b.buffer())],
                [gx as u32, gy as u32, gz as u32],
            )
            .unwrap();
        out
    }
}

fn cpu_ns() -> u64 {
    let mut t = 0;
    for e in std::fs::read_dir("/proc/self/task").unwrap() {
        let p = e.unwrap().path().join("schedstat");
        if let Ok(s) = std::fs::read_to_string(p) {
            t += s.split_whitespace().next().unwrap().parse::<u64>().unwrap();
        }
    }
    t
}

/// CPU ms (all threads) per call, min over 5 batches: robust to other load on the machine.
fn time_ms(mut f: impl FnMut() -> Tensor) -> f64 {
    let g = gpu().unwrap();
    drop(f());
    g.sync().unwrap();
    let t = Instant::now();
    drop(f());
    g.sync().unwrap();
    let one = t.elapsed().as_secs_f64();
    let calls = ((0.05 / one).ceil() as usize).clamp(1, 64);
    let v: Vec<f64> = (0..5)
        .map(|_| {
            let c = cpu_ns();
            for _ in 0..calls {
                drop(f());
            }
            g.sync().unwrap();
            (cpu_ns() - c) as f64 / 1e6 / calls as f64 / 2.0
        })
        .collect();
    v.iter().cloned().fold(f64::INFINITY, f64::min)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let src: &'static str = Box::leak(std::fs::read_to_string(&args[1]).unwrap().into_boxed_str());
    let name: &'static str = Box::leak(format!("{}::matmul", args[1]).into_boxed_str());
    let lab = Lab {
        k: Kernel { name, source: src, entry: "matmul" },
        tm: args[2].parse().unwrap(),
        tn: args[3].parse().unwrap(),
        wgx: args[4].parse().unwrap(),
    };
    let mode = args.get(5).map(|s| s.as_str()).unwrap_or("both");
    let g = gpu().unwrap();
    if mode != "time" {
        let sizes = [
            (1, 1, 1),
            (3, 5, 7),
            (17, 33, 9),
            (64, 64, 64),
            (13, 0, 6),
            (33, 131, 70),
            (8, 12, 40),
            (100, 4, 3),
            (5, 257, 129),
        ];
        let mut bad = 0;
        for &(m, k, n) in &sizes {
            let nt = if std::env::var("CHUNK").is_ok() { 1 } else { 2 };
            for ta in [false, true].into_iter().take(nt) {
                for tb in [false, true].into_iter().take(nt) {
                    for (bias, relu) in [(false, false), (true, true)] {
                        let av = randn(m * k, 1);
                        let bv = randn(k * n, 2);
                        let biv = randn(n, 3);
                        let a = Tensor::from_f32(&av, &(if ta { [k, m] } else { [m, k] })).unwrap();
                        let b = Tensor::from_f32(&bv, &(if tb { [n, k] } else { [k, n] })).unwrap();
                        let bi = Tensor::from_f32(&biv, &[n]).unwrap();
                        let c = lab
                            .run(&a, &b, if bias { Some(&bi) } else { None }, m, n, k, ta, tb, relu)
                            .to_vec_f32()
                            .unwrap();
                        let want = matmul_cpu(&av, &bv, if bias { Some(&biv) } else { None }, m, n, k, ta, tb, relu);
                        let err =
                            c.iter().zip(&want).map(|(x, y)| (x - y).abs() / (1e-3 + y.abs())).fold(0f32, f32::max);
                        if err > 1e-3 {
                            bad += 1;
                            println!("BAD m{m} k{k} n{n} ta{ta} tb{tb} bias{bias}: rel err {err}");
                        }
                    }
                }
            }
        }
        g.check().unwrap();
        println!("check: {} failures", bad);
    }
    if mode == "count" {
        let (m, k, n): (usize, usize, usize) = (
            std::env::var("M").unwrap().parse().unwrap(),
            std::env::var("K").unwrap().parse().unwrap(),
            std::env::var("N").unwrap().parse().unwrap(),
        );
        let calls: usize = std::env::var("CALLS").unwrap().parse().unwrap();
        let prod = std::env::var("PROD").unwrap_or("fwd".into());
        let x = Tensor::from_f32(&randn(m * k, 1), &[m, k]).unwrap();
        let w = Tensor::from_f32(&randn(k * n, 2), &[k, n]).unwrap();
        let bi = Tensor::from_f32(&randn(n, 3), &[n]).unwrap();
        let gy = Tensor::from_f32(&randn(m * n, 4), &[m, n]).unwrap();
        let f = |i: usize| match prod.as_str() {
            "fwd" => lab.run(&x, &w, Some(&bi), m, n, k, false, false, i > 0),
            "dx" => lab.run(&gy, &w, None, m, k, n, false, true, false),
            _ => lab.run(&x, &gy, None, k, n, m, true, false, false),
        };
        drop(f(0));
        g.sync().unwrap();
        for _ in 0..calls {
            drop(f(0));
            g.sync().unwrap();
        }
        return;
    }
    if mode != "check" {
        let pk = if let Ok(pf) = std::env::var("PEAKFILE") {
            Kernel {
                name: "pk.wgsl::fma_peak",
                source: Box::leak(std::fs::read_to_string(pf).unwrap().into_boxed_str()),
                entry: "fma_peak",
            }
        } else {
            Kernel {
                name: "fma_peak.wgsl::fma_peak",
                source: include_str!("../../../shaders/fma_peak.wgsl"),
                entry: "fma_peak",
            }
        };
        let pdiv: f64 = std::env::var("PEAKDIV").map(|s| s.parse().unwrap()).unwrap_or(1.0);
        let outp = Tensor::empty(&[512 * 64], DType::F32, "p").unwrap();
        let pt = time_ms(|| {
            g.dispatch(
                &pk,
                &[("WG", 64.0)],
                &[128, 0.9999f32.to_bits(), 1e-4f32.to_bits()],
                &[(1, outp.buffer())],
                [512, 1, 1],
            )
            .unwrap();
            Tensor::empty(&[1], DType::F32, "x").unwrap()
        });
        let peak = 512.0 * 64.0 * 128.0 * 256.0 / pdiv / pt / 1e6;
        println!("peak {peak:.1} GF");
        let shapes = [(32usize, 256usize, 256usize), (65536, 128, 128), (32, 1024, 6144)];
        for &(m, k, n) in &shapes {
            if let Ok(only) = std::env::var("SHAPE") {
                if only != format!("{m}") && only != format!("{n}") {
                    continue;
                }
            }
            let x = Tensor::from_f32(&randn(m * k, 1), &[m, k]).unwrap();
            let w = Tensor::from_f32(&randn(k * n, 2), &[k, n]).unwrap();
            let bi = Tensor::from_f32(&randn(n, 3), &[n]).unwrap();
            let gy = Tensor::from_f32(&randn(m * n, 4), &[m, n]).unwrap();
            let f = 2.0 * (m * n * k) as f64;
            let only = std::env::var("PROD").unwrap_or_default();
            let t1 = if only.is_empty() || only == "fwd" {
                time_ms(|| lab.run(&x, &w, Some(&bi), m, n, k, false, false, true))
            } else {
                f64::NAN
            };
            let t2 = if only.is_empty() || only == "dx" {
                time_ms(|| lab.run(&gy, &w, None, m, k, n, false, true, false))
            } else {
                f64::NAN
            };
            let t3 = if only.is_empty() || only == "dw" {
                time_ms(|| lab.run(&x, &gy, None, k, n, m, true, false, false))
            } else {
                f64::NAN
            };
            println!("{m}x{k}x{n}: fwd {t1:.2} ms {:.2} GF {:.0}% | dx {t2:.2} ms {:.2} GF {:.0}% | dW {t3:.2} ms {:.2} GF {:.0}%", f / t1 / 1e6, f / t1 / 1e4 / peak, f / t2 / 1e6, f / t2 / 1e4 / peak, f / t3 / 1e6, f / t3 / 1e4 / peak);
        }
    }
}
