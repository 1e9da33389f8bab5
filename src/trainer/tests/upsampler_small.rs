//! The upsampling layer at tiny sizes on whatever adapter is present (lavapipe in CI):
//! a tiny autoencoder, then the upsampler against dense synthetic clouds. Its loss must
//! fall, every displacement must stay within the bound, and the dense output must be
//! nearer the dense ground truth than the sparse output repeated m times.

mod common;
use common::{sample, shape_params, tiny_model};
use logan_gpu::config::{AeTrainConfig, TranslatorConfig, UpsamplerConfig};
use logan_gpu::data::pairs::{Domain, PairLayout, Split};
use logan_gpu::io::ply::write_ply;
use logan_gpu::{stage_ae, stage_encode, stage_gan, stage_translate, stage_upsample};
use rand::SeedableRng;
use std::path::{Path, PathBuf};

const SPARSE: usize = 128;
const M: usize = 4;

/// `<root>/sparse/ring-bar` (SPARSE points) and `<root>/dense/ring-bar` (SPARSE * M points
/// of the same shapes, same file names).
fn make_pairs(root: &Path, per_split: usize) -> (PathBuf, PathBuf) {
    let sparse = PairLayout::create(&root.join("sparse"), "ring", "bar").unwrap();
    let dense = PairLayout::create(&root.join("dense"), "ring", "bar").unwrap();
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    for (d, kind) in [(Domain::A, 0), (Domain::B, 1)] {
        for split in [Split::Train, Split::Test] {
            let count = if split == Split::Train { per_split } else { 4 };
            for i in 0..count {
                let p = shape_params(&mut rng);
                let name = format!("s{i:03}.ply");
                write_ply(&sparse.dir(d, split).join(&name), &sample(kind, p, SPARSE, &mut rng)).unwrap();
                write_ply(&dense.dir(d, split).join(&name), &sample(kind, p, SPARSE * M, &mut rng)).unwrap();
            }
        }
    }
    (sparse.root.clone(), dense.root.clone())
}

fn emd_n(x: &[[f32; 3]], y: &[[f32; 3]]) -> f32 {
    let t = |p: &[[f32; 3]]| {
        logan_engine::Tensor::from_f32(&p.iter().flatten().copied().collect::<Vec<_>>(), &[1, p.len(), 3]).unwrap()
    };
    let p = logan_engine::ops::emd::AuctionParams::default();
    logan_engine::ops::emd::emd(&t(x), &t(y), &p).unwrap().cost.item().unwrap() / x.len() as f32
}

#[test]
fn upsampler_learns_bounded_displacements() {
    let tmp = std::env::temp_dir().join(format!("logan-upsampler-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let (data, dense_data) = make_pairs(&tmp, 24);
    let run = tmp.join("run");
    let train =
        AeTrainConfig { epochs: 8, batch: 8, lr: 2e-3, seed: 5, checkpoint_every: 8, ..AeTrainConfig::default() };
    let opts = stage_ae::AeOptions::new(data.clone(), run.clone(), tiny_model(SPARSE), train);
    stage_ae::train_ae(&opts).unwrap();

    let cfg = UpsamplerConfig {
        m: M,
        epochs: 14,
        batch: 8,
        lr: 5e-3,
        sample_points: 256, // of SPARSE * M = 512: the random-subset path
        seed: 2,
        checkpoint_every: 4,
        ..UpsamplerConfig::default()
    };
    let up_opts = stage_upsample::UpsampleOptions {
        cfg: cfg.clone(),
        dense_data: Some(dense_data.clone()),
        domains: stage_upsample::parse_domains(&run, "both").unwrap(),
        limit: None,
        resume: false,
        force: false,
    };
    let losses = stage_upsample::train_upsampler(&run, &up_opts).unwrap();
    eprintln!("upsampler losses: {losses:?}");
    // A clear margin, not a timing: the mean of the last three epochs (the loss on random
    // subsets is noisy) must be at least 10% below the first epoch's.
    let last: f32 = losses[losses.len() - 3..].iter().sum::<f32>() / 3.0;
    assert!(last < 0.9 * losses[0], "upsampler loss did not fall enough: {losses:?}");
    for f in [logan_gpu::run::UPSAMPLER_CKPT, "upsampler_log.jsonl", "upsampler_loss.png"] {
        assert!(run.join(f).exists(), "{f} not written");
    }
    // An existing upsampler is never overwritten without --force.
    assert!(stage_upsample::train_upsampler(&run, &up_opts).is_err());
    assert_eq!(stage_upsample::parse_domains(&run, "bar").unwrap(), vec![Domain::B]);
    assert!(stage_upsample::parse_domains(&run, "chair").is_err());

    // Test shapes: dense output vs the sparse output repeated M times, against dense truth.
    let (ae, _) = stage_ae::load_ae(&run, None).unwrap();
    let (up, _) = stage_upsample::load_upsampler(&run, &ae).unwrap();
    assert_eq!(up.dense_points(), SPARSE * M);
    let (sl, dl) = (PairLayout::open(&data).unwrap(), PairLayout::open(&dense_data).unwrap());
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    let (mut dense_err, mut repeat_err, mut count) = (0f32, 0f32, 0);
    for d in [Domain::A, Domain::B] {
        let load = |l: &PairLayout, n, rng: &mut rand::rngs::StdRng| {
            logan_gpu::data::pairs::load_clouds(&l.files(d, Split::Test).unwrap(), n, false, rng).unwrap().0
        };
        let inputs = load(&sl, SPARSE, &mut rng);
        let truths = load(&dl, SPARSE * M, &mut rng);
        let codes = stage_encode::encode_clouds(&ae, &inputs, 8).unwrap();
        let (sparse, dense) = stage_upsample::upsample_codes(&ae, &up, &codes, 8).unwrap();
        for ((s, dn), gt) in sparse.iter().zip(&dense).zip(&truths) {
            assert_eq!(dn.len(), SPARSE * M);
            for (i, p) in s.iter().enumerate() {
                for j in 0..M {
                    for c in 0..3 {
                        let off = (dn[i * M + j][c] - p[c]).abs();
                        assert!(off <= cfg.bound + 1e-6, "displacement {off} beyond the bound {}", cfg.bound);
                    }
                }
            }
            let repeated: Vec<[f32; 3]> = s.iter().flat_map(|p| std::iter::repeat_n(*p, M)).collect();
            dense_err += emd_n(dn, gt);
            repeat_err += emd_n(&repeated, gt);
            count += 1;
        }
    }
    let (dense_err, repeat_err) = (dense_err / count as f32, repeat_err / count as f32);
    eprintln!("test EMD/n to dense truth: upsampled {dense_err:.5}, sparse repeated {repeat_err:.5}");
    assert!(dense_err < repeat_err, "upsampling did not help: dense {dense_err} vs repeated sparse {repeat_err}");

    // `translate --upsample` writes the dense clouds beside the sparse ones.
    stage_encode::encode(&run, &data, false, &logan_engine::ops::emd::AuctionParams::fast()).unwrap();
    let gan = TranslatorConfig { epochs: 2, batch: 16, seed: 2, checkpoint_every: 2, ..TranslatorConfig::default() };
    stage_gan::train_translator(&run, &stage_gan::GanOptions { cfg: gan, resume: false, force: false }).unwrap();
    let out = tmp.join("translated");
    let input = sl.dir(Domain::A, Split::Test);
    assert_eq!(stage_translate::translate_files(&run, true, &input, &out, true).unwrap(), 4);
    let dense_out = logan_gpu::io::ply::read_ply(&out.join("s000_dense.ply")).unwrap();
    assert_eq!(dense_out.len(), SPARSE * M);
    assert!(out.join("s000_dense.png").exists() && out.join("s000.ply").exists());
    let _ = std::fs::remove_dir_all(&tmp);
}
