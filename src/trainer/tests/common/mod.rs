//! Helpers shared by the trainer's integration tests: tiny synthetic shapes and a tiny model.
#![allow(dead_code)]

use logan_gpu::config::AeConfig;
use logan_gpu::data::pairs::{Domain, PairLayout, Split};
use logan_gpu::io::ply::write_ply;
use rand::{Rng, SeedableRng};
use std::path::{Path, PathBuf};

/// A ring (A) or an upright bar (B) in the xy plane, randomly scaled and shifted.
pub fn shape(kind: usize, n: usize, rng: &mut impl Rng) -> Vec<[f32; 3]> {
    let params = shape_params(rng);
    sample(kind, params, n, rng)
}

/// A shape's (scale, cx, cy), as `shape` draws them.
pub fn shape_params(rng: &mut impl Rng) -> (f32, f32, f32) {
    let s = rng.random_range(0.25f32..0.45);
    (s, rng.random_range(-0.05f32..0.05), rng.random_range(-0.05f32..0.05))
}

/// `n` points of the ring (kind 0) or bar (kind 1) with these (scale, cx, cy): one
/// shape sampled at several densities (the upsampler test).
pub fn sample(kind: usize, (s, cx, cy): (f32, f32, f32), n: usize, rng: &mut impl Rng) -> Vec<[f32; 3]> {
    (0..n)
        .map(|_| {
            if kind == 0 {
                let t = rng.random_range(0.0..std::f32::consts::TAU);
                let r = s * rng.random_range(0.85f32..1.0);
                [cx + r * t.cos(), cy + r * t.sin(), 0.0]
            } else {
                [cx + rng.random_range(-0.03f32..0.03), cy + rng.random_range(-s..s), 0.0]
            }
        })
        .collect()
}

pub fn tiny_model(points: usize) -> AeConfig {
    let mut c = AeConfig::small(points, 8);
    c.sa[0].npoint = 32;
    c.sa[1].npoint = 16;
    c.sa[2].npoint = 8;
    c.sa[3].npoint = 4;
    for s in &mut c.sa {
        s.nsample = 8;
        s.radius *= 2.0;
    }
    c.decoder = vec![64, 64, 128];
    c
}

/// [`tiny_model`] with a narrower decoder: the reliability tests, which train many runs.
pub fn reliability_model(points: usize) -> AeConfig {
    AeConfig { decoder: vec![32, 32, 64], ..tiny_model(points) }
}

pub fn centred_shape(kind: usize, n: usize, rng: &mut impl Rng) -> Vec<[f32; 3]> {
    let s = rng.random_range(0.25f32..0.45);
    (0..n)
        .map(|_| {
            if kind == 0 {
                let t = rng.random_range(0.0..std::f32::consts::TAU);
                [s * t.cos(), s * t.sin(), 0.0]
            } else {
                [rng.random_range(-0.03f32..0.03), rng.random_range(-s..s), 0.0]
            }
        })
        .collect()
}

/// A tiny `ring-bar` pair of centred shapes: `train` shapes per domain in the train splits, 2 in the tests.
pub fn make_ring_bar_pair(parent: &Path, train: usize, points: usize) -> PathBuf {
    let layout = PairLayout::create(parent, "ring", "bar").unwrap();
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    for (d, kind) in [(Domain::A, 0), (Domain::B, 1)] {
        for split in [Split::Train, Split::Test] {
            let count = if split == Split::Train { train } else { 2 };
            for i in 0..count {
                write_ply(&layout.dir(d, split).join(format!("s{i:03}.ply")), &centred_shape(kind, points, &mut rng))
                    .unwrap();
            }
        }
    }
    layout.root
}

/// A glyph image for a synthetic shape: a dense sampling of it rendered in the glyph frame
/// (the tests' stand-in for the font builder's rendered letter).
pub fn glyph_of(kind: usize, params: (f32, f32, f32)) -> Vec<bool> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(99);
    logan_gpu::metrics::cloud_to_image(&sample(kind, params, 6000, &mut rng), 256, 3.0)
}

/// Writes `n` points of a shape as `<path>` and its glyph image beside it (`.png`).
pub fn write_shape_with_glyph(path: &Path, kind: usize, params: (f32, f32, f32), n: usize, rng: &mut impl Rng) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    write_ply(path, &sample(kind, params, n, rng)).unwrap();
    logan_gpu::io::glyph::write_mask_png(&logan_gpu::io::glyph::glyph_path(path), &glyph_of(kind, params), 256)
        .unwrap();
}

/// A ring-bar content pair with ground truth and glyph images: face `i` has a ring and a
/// bar of the same (scale, centre), so a translation that keeps the face's style scores
/// well against the other letter. Train faces `f{i}` in both domains, test faces `s{i}`
/// with `gt_<B>_test` / `gt_<A>_test`.
pub fn make_styled_pair(parent: &Path, train: usize, test: usize, points: usize, seed: u64) -> PathBuf {
    let layout = PairLayout::create(parent, "ring", "bar").unwrap();
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    for (split, count, prefix) in [(Split::Train, train, "f"), (Split::Test, test, "s")] {
        for i in 0..count {
            let params = shape_params(&mut rng);
            let name = format!("{prefix}{i:03}.ply");
            for (d, kind) in [(Domain::A, 0), (Domain::B, 1)] {
                write_shape_with_glyph(&layout.dir(d, split).join(&name), kind, params, points, &mut rng);
                if split == Split::Test {
                    let gt = layout.root.join(format!("gt_{}_test", layout.name(d)));
                    write_shape_with_glyph(&gt.join(&name), kind, params, points, &mut rng);
                }
            }
        }
    }
    layout.root
}
