//! Translation must beat identity: on a tiny ring-bar pair where each face's ring and bar
//! share a size and position (the pair's "style"), a tiny autoencoder and translators are
//! trained, and `eval` must score the translations nearer the real target glyph than the
//! untranslated input in both directions. Then `eval --data` scores the run on another
//! folder of the same domains (`--split all`), and refuses a folder of other domains.

mod common;
use common::{make_styled_pair, tiny_model};
use logan_gpu::config::{AeTrainConfig, TranslatorConfig};
use logan_gpu::stage_eval::{evaluate, EvalOptions, EvalSplit};
use logan_gpu::{stage_ae, stage_encode, stage_gan};

#[test]
fn translation_beats_identity_on_the_glyph_images() {
    let tmp = std::env::temp_dir().join(format!("logan-quality-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let n = 128;
    let data = make_styled_pair(&tmp.join("train"), 32, 6, n, 3);
    let run = tmp.join("run");
    let train =
        AeTrainConfig { epochs: 10, batch: 8, lr: 2e-3, seed: 5, checkpoint_every: 10, ..AeTrainConfig::default() };
    let opts = stage_ae::AeOptions::new(data.clone(), run.clone(), tiny_model(n), train.clone());
    stage_ae::train_ae(&opts).unwrap();
    stage_encode::encode(&run, &data, false, &stage_ae::emd_params(&train)).unwrap();
    let cfg = TranslatorConfig {
        translator_hidden: vec![64; 4],
        critic_hidden: vec![64; 3],
        epochs: 40,
        batch: 16,
        seed: 2,
        checkpoint_every: 40,
        ..TranslatorConfig::default()
    };
    stage_gan::train_translator(&run, &stage_gan::GanOptions { cfg, resume: false, force: false }).unwrap();

    let r = evaluate(&run, &EvalOptions::default()).unwrap();
    assert_eq!(r["glyph_images"], serde_json::Value::Bool(true), "the fixture has glyph images");
    let key = r["radii"][0].as_str().unwrap().to_string();
    for dir in ["ring-to-bar", "bar-to-ring"] {
        let d = &r["directions"][dir];
        let iou = |m: &str| d[m]["glyph_images"][&key]["iou"].as_f64().unwrap();
        let (t, i, ceiling) = (
            iou("translated"),
            iou("input_baseline"),
            d["ground_truth_cloud"]["glyph_images"][&key]["iou"].as_f64().unwrap(),
        );
        eprintln!("{dir}: glyph IOU translated {t:.3}, untranslated {i:.3}, ground-truth cloud {ceiling:.3}");
        // A clear margin over identity, not a tuned threshold: ring and bar barely overlap.
        assert!(t > i + 0.1, "{dir}: translation does not beat identity (IOU {t} vs {i})");
        assert!(ceiling > t - 0.05 && ceiling <= 1.0, "{dir}: the ground truth's own score {ceiling} vs {t}");
        let ch = |m: &str| d[m]["chamfer"].as_f64().unwrap();
        assert!(ch("translated") < ch("input_baseline"), "{dir}: Chamfer not below the input's");
    }
    let md = std::fs::read_to_string(run.join("eval.md")).unwrap();
    assert!(md.contains("Against the real glyph images") && md.contains("ceiling"), "{md}");

    // Another folder of the same two domains: every shape of both splits is scored.
    let other = make_styled_pair(&tmp.join("other"), 5, 3, n, 77);
    let out = tmp.join("eval-other");
    let r2 = evaluate(
        &run,
        &EvalOptions { data: Some(other.clone()), split: EvalSplit::All, out: Some(out.clone()), ..Default::default() },
    )
    .unwrap();
    for dir in ["ring-to-bar", "bar-to-ring"] {
        assert_eq!(r2["directions"][dir]["shapes_evaluated"], 8, "{dir}: 5 train + 3 test shapes");
    }
    assert_eq!(r2["split"], "all");
    assert!(out.join("eval.md").is_file() && !run.join("eval-other").exists());
    // The test split alone.
    let r3 = evaluate(&run, &EvalOptions { data: Some(other), out: Some(out.clone()), ..Default::default() }).unwrap();
    assert_eq!(r3["directions"]["ring-to-bar"]["shapes_evaluated"], 3);

    // A folder of other domains is refused in one line naming it, and nothing is written.
    let alien = logan_gpu::data::pairs::PairLayout::create(&tmp.join("alien"), "cup", "mug").unwrap();
    let before = std::fs::read(out.join("eval.json")).unwrap();
    let e =
        evaluate(&run, &EvalOptions { data: Some(alien.root.clone()), out: Some(out.clone()), ..Default::default() })
            .unwrap_err()
            .to_string();
    assert!(e.contains("cup-mug") && e.contains("ring") && !e.contains('\n'), "{e}");
    assert_eq!(std::fs::read(out.join("eval.json")).unwrap(), before);
    let _ = std::fs::remove_dir_all(&tmp);
}
