//! End-to-end at tiny sizes on whatever adapter is present (lavapipe in CI): the
//! autoencoder's loss falls and its reconstructions resemble their inputs; the
//! translators move codes of A into B's distribution and leave B's codes nearly alone.

mod common;
use common::{shape, tiny_model};
use logan_gpu::checkpoint::Checkpoint;
use logan_gpu::config::{AeTrainConfig, TranslatorConfig};
use logan_gpu::data::pairs::PairLayout;
use logan_gpu::io::ply::{read_ply, write_ply};
use logan_gpu::{stage_ae, stage_encode, stage_gan, stage_translate};
use rand::{Rng, SeedableRng};
use std::path::Path;

fn make_pair(root: &Path, per_split: usize, n: usize) -> std::path::PathBuf {
    let layout = PairLayout::create(root, "ring", "bar").unwrap();
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    for (d, kind) in [(logan_gpu::data::pairs::Domain::A, 0), (logan_gpu::data::pairs::Domain::B, 1)] {
        for split in [logan_gpu::data::pairs::Split::Train, logan_gpu::data::pairs::Split::Test] {
            let dir = layout.dir(d, split);
            let count = if split == logan_gpu::data::pairs::Split::Train { per_split } else { 4 };
            for i in 0..count {
                write_ply(&dir.join(format!("s{i:03}.ply")), &shape(kind, n, &mut rng)).unwrap();
            }
        }
    }
    layout.root.clone()
}

#[test]
fn autoencoder_learns_and_translators_move_codes() {
    let tmp = std::env::temp_dir().join(format!("logan-pipeline-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let data = make_pair(&tmp, 24, 128);
    let run = tmp.join("run");
    let train =
        AeTrainConfig { epochs: 8, batch: 8, lr: 2e-3, seed: 5, checkpoint_every: 4, ..AeTrainConfig::default() };
    let opts = stage_ae::AeOptions::new(data.clone(), run.clone(), tiny_model(128), train.clone());
    let losses = stage_ae::train_ae(&opts).unwrap();
    let (first, last) = (losses[0], *losses.last().unwrap());
    // A clear margin, not a timing: the loss must fall by at least a quarter.
    assert!(last < 0.75 * first, "autoencoder loss did not fall enough: {losses:?}");
    assert!(run.join("ae_loss.png").exists() && run.join("ae_log.jsonl").exists());

    // A run directory is never overwritten without --force.
    assert!(stage_ae::train_ae(&opts).is_err());

    let metrics = stage_encode::encode(&run, &data, false, &stage_ae::emd_params(&train)).unwrap();
    let ring = metrics["ring_test"]["emd_per_point_mean"].as_f64().unwrap();
    let square = metrics["bar_test"]["emd_per_point_mean"].as_f64().unwrap();
    assert!(ring < 0.1 && square < 0.1, "reconstruction EMD/n too high: ring {ring}, square {square}");
    // Each reconstruction must resemble its own input more than any shape of the other class.
    let (ae, _) = stage_ae::load_ae(&run, None).unwrap();
    let layout = PairLayout::open(&data).unwrap();
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    let load = |d, rng: &mut rand::rngs::StdRng| {
        logan_gpu::data::pairs::load_clouds(
            &layout.files(d, logan_gpu::data::pairs::Split::Test).unwrap(),
            128,
            false,
            rng,
        )
        .unwrap()
        .0
    };
    let rings = load(logan_gpu::data::pairs::Domain::A, &mut rng);
    let squares = load(logan_gpu::data::pairs::Domain::B, &mut rng);
    let emd_n = |x: &[[f32; 3]], y: &[[f32; 3]]| -> f32 {
        let t = |p: &[[f32; 3]]| {
            logan_engine::Tensor::from_f32(&p.iter().flatten().copied().collect::<Vec<_>>(), &[1, p.len(), 3]).unwrap()
        };
        let p = logan_engine::ops::emd::AuctionParams::default();
        logan_engine::ops::emd::emd(&t(x), &t(y), &p).unwrap().cost.item().unwrap() / x.len() as f32
    };
    for (own, other) in [(&rings, &squares), (&squares, &rings)] {
        let codes = stage_encode::encode_clouds(&ae, own, 8).unwrap();
        let recon = stage_encode::decode_codes(&ae, &codes, 8).unwrap();
        for (r, x) in recon.iter().zip(own.iter()) {
            let to_own = emd_n(r, x);
            let to_other = other.iter().map(|o| emd_n(r, o)).fold(f32::INFINITY, f32::min);
            assert!(
                to_own < to_other,
                "a reconstruction is nearer the other class ({to_other}) than its input ({to_own})"
            );
        }
    }

    let cfg = TranslatorConfig { epochs: 4, batch: 16, seed: 2, checkpoint_every: 2, ..TranslatorConfig::default() };
    stage_gan::train_translator(&run, &stage_gan::GanOptions { cfg, resume: false, force: false }).unwrap();
    assert!(run.join("gan.safetensors").exists() && run.join("gan_loss.png").exists());

    // One shape alone translates exactly as it does among others in a folder (the
    // translators normalise by stored statistics; resampling is seeded per cloud). The
    // files hold more points than the model, so resampling is exercised too.
    let folder = tmp.join("inputs");
    std::fs::create_dir_all(&folder).unwrap();
    let mut rng = rand::rngs::StdRng::seed_from_u64(21);
    for i in 0..5 {
        write_ply(&folder.join(format!("x{i}.ply")), &shape(i % 2, 200, &mut rng)).unwrap();
    }
    stage_translate::translate_files(&run, true, &folder, &tmp.join("out_all"), false).unwrap();
    for i in [0, 3] {
        let single = tmp.join(format!("out_{i}"));
        stage_translate::translate_files(&run, true, &folder.join(format!("x{i}.ply")), &single, false).unwrap();
        let alone = read_ply(&single.join(format!("x{i}.ply"))).unwrap();
        let among = read_ply(&tmp.join("out_all").join(format!("x{i}.ply"))).unwrap();
        assert_eq!(alone, among, "x{i}: translated alone and in its folder differ");
    }
    let _ = std::fs::remove_dir_all(&tmp);
}

/// Two clusters of codes: T_AB must carry A's cluster to B's and keep B's codes.
#[test]
fn translator_maps_cluster_a_onto_cluster_b() {
    let tmp = std::env::temp_dir().join(format!("logan-clusters-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).unwrap();
    let dim = 16;
    let mut rng = rand::rngs::StdRng::seed_from_u64(9);
    let centre = |sign: f32| -> Vec<f32> { (0..dim).map(|k| if k < 4 { sign } else { 0.2 }).collect() };
    let (ca, cb) = (centre(1.0), centre(-1.0));
    let mut set = |c: &Vec<f32>, n: usize| -> Vec<f32> {
        (0..n).flat_map(|_| c.iter().map(|v| v + rng.random_range(-0.15f32..0.15)).collect::<Vec<_>>()).collect()
    };
    let mut ck = Checkpoint::new();
    ck.meta.insert("kind".into(), "logan-codes".into());
    ck.meta.insert("a".into(), "A".into());
    ck.meta.insert("b".into(), "B".into());
    for (name, c, n) in [("A_train", &ca, 256), ("A_test", &ca, 32), ("B_train", &cb, 256), ("B_test", &cb, 32)] {
        ck.tensors.insert(name.into(), (vec![n, dim], set(c, n)));
        let files: Vec<String> = (0..n).map(|i| format!("{name}{i}")).collect();
        ck.meta.insert(format!("files.{name}"), serde_json::to_string(&files).unwrap());
    }
    ck.save(&tmp.join(logan_gpu::run::CODES)).unwrap();
    let cfg = TranslatorConfig {
        translator_hidden: vec![32; 4],
        critic_hidden: vec![32; 3],
        epochs: 60,
        batch: 64,
        seed: 4,
        checkpoint_every: 30,
        ..TranslatorConfig::default()
    };
    stage_gan::train_translator(&tmp, &stage_gan::GanOptions { cfg, resume: false, force: false }).unwrap();
    let (gan, _) = stage_gan::load_gan(&tmp, None).unwrap();
    let codes = stage_encode::load_codes(&tmp).unwrap();
    let (a_test, _) = codes.get(logan_gpu::data::pairs::Domain::A, logan_gpu::data::pairs::Split::Test).unwrap();
    let (b_test, _) = codes.get(logan_gpu::data::pairs::Domain::B, logan_gpu::data::pairs::Split::Test).unwrap();
    let moved = stage_gan::translate_codes(&gan, a_test, dim, true).unwrap();
    // Feature preservation holds for B codes normalised as B's own (training normalised
    // each batch by itself); inference normalises by the stored statistics, which are A's
    // for T_AB, so store B's for this check.
    let (b_train, _) = codes.get(logan_gpu::data::pairs::Domain::B, logan_gpu::data::pairs::Split::Train).unwrap();
    gan.t_ab.calibrate(&logan_engine::Tensor::from_f32(b_train, &[b_train.len() / dim, dim]).unwrap()).unwrap();
    let kept = stage_gan::translate_codes(&gan, b_test, dim, true).unwrap();
    let mean_dist = |x: &[f32], c: &[f32]| -> f32 {
        x.chunks(dim).map(|r| r.iter().zip(c).map(|(a, b)| (a - b) * (a - b)).sum::<f32>().sqrt()).sum::<f32>()
            / (x.len() / dim) as f32
    };
    let to_b = mean_dist(&moved, &cb);
    let to_a = mean_dist(&moved, &ca);
    // The clusters are 4 apart; translated A codes must end far nearer B's centre.
    assert!(to_b < 1.0 && to_b < 0.4 * to_a, "A codes not moved to B: dist to B {to_b}, to A {to_a}");
    let change: f32 = kept.iter().zip(b_test).map(|(a, b)| (a - b).abs()).sum::<f32>() / kept.len() as f32;
    assert!(change < 0.25, "feature preservation: B codes changed by {change} on average");
    let _ = std::fs::remove_dir_all(&tmp);
}
