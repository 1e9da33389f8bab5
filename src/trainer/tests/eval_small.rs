//! `logan-gpu eval` at tiny sizes: a ring/bar pair with ground-truth folders, a tiny
//! autoencoder and translator, then the evaluation. Where the ground truth of a shape is the
//! input itself, the untranslated baseline must score Chamfer 0, EMD 0, IOU 1, MSE 0; every
//! number must be finite; a pair without ground truth is a one-line error naming the folder.

mod common;
use common::{shape, tiny_model};
use logan_gpu::config::{AeTrainConfig, TranslatorConfig};
use logan_gpu::data::pairs::{Domain, PairLayout, Split};
use logan_gpu::io::ply::write_ply;
use logan_gpu::{stage_ae, stage_encode, stage_eval, stage_gan};
use rand::SeedableRng;
use serde_json::Value;

fn all_numbers_finite(v: &Value) -> bool {
    match v {
        Value::Number(n) => n.as_f64().is_some_and(f64::is_finite),
        Value::Array(a) => a.iter().all(all_numbers_finite),
        Value::Object(o) => o.values().all(all_numbers_finite),
        _ => true,
    }
}

#[test]
fn eval_reports_finite_metrics_and_exact_baseline() {
    let tmp = std::env::temp_dir().join(format!("logan-eval-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let n = 64;
    let layout = PairLayout::create(&tmp, "ring", "bar").unwrap();
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    for (d, kind) in [(Domain::A, 0), (Domain::B, 1)] {
        for i in 0..16 {
            write_ply(&layout.dir(d, Split::Train).join(format!("t{i:03}.ply")), &shape(kind, n, &mut rng)).unwrap();
        }
    }
    // Test shapes and ground truth. gt_bar_test (for ring_test) holds the ring itself, so the
    // untranslated ring -> bar baseline is exact; gt_ring_test (for bar_test) holds real rings.
    let gt_bar = layout.root.join("gt_bar_test");
    let gt_ring = layout.root.join("gt_ring_test");
    std::fs::create_dir_all(&gt_bar).unwrap();
    std::fs::create_dir_all(&gt_ring).unwrap();
    for i in 0..3 {
        let ring = shape(0, n, &mut rng);
        write_ply(&layout.dir(Domain::A, Split::Test).join(format!("s{i}.ply")), &ring).unwrap();
        write_ply(&gt_bar.join(format!("s{i}.ply")), &ring).unwrap();
        write_ply(&layout.dir(Domain::B, Split::Test).join(format!("s{i}.ply")), &shape(1, n, &mut rng)).unwrap();
        write_ply(&gt_ring.join(format!("s{i}.ply")), &shape(0, n, &mut rng)).unwrap();
    }

    let run = tmp.join("run");
    let train =
        AeTrainConfig { epochs: 2, batch: 8, lr: 2e-3, seed: 5, checkpoint_every: 2, ..AeTrainConfig::default() };
    let opts = stage_ae::AeOptions::new(layout.root.clone(), run.clone(), tiny_model(n), train.clone());
    stage_ae::train_ae(&opts).unwrap();
    stage_encode::encode(&run, &layout.root, false, &stage_ae::emd_params(&train)).unwrap();
    let cfg = TranslatorConfig { epochs: 2, batch: 16, seed: 2, checkpoint_every: 2, ..TranslatorConfig::default() };
    stage_gan::train_translator(&run, &stage_gan::GanOptions { cfg, resume: false, force: false }).unwrap();

    let out = tmp.join("eval");
    let r =
        stage_eval::evaluate(&run, &stage_eval::EvalOptions { out: Some(out.clone()), ..Default::default() }).unwrap();
    assert!(out.join("eval.json").exists() && out.join("eval.md").exists());
    let on_disk: Value = serde_json::from_str(&std::fs::read_to_string(out.join("eval.json")).unwrap()).unwrap();
    // Same report on disk (floats compared loosely: the JSON text round-trips to the last digit only).
    let close = |x: &Value, y: &Value| (x.as_f64().unwrap() - y.as_f64().unwrap()).abs() < 1e-9;
    assert!(close(
        &on_disk["mean_over_directions"]["translated"]["chamfer"],
        &r["mean_over_directions"]["translated"]["chamfer"]
    ));
    assert_eq!(on_disk["radii"], r["radii"]);
    assert!(all_numbers_finite(&r) && all_numbers_finite(&on_disk), "a non-finite number in eval.json: {r}");
    let shape0 = &r["directions"]["ring-to-bar"]["shapes"][0];
    assert!(shape0["translated"]["images"].as_object().is_some_and(|o| o.len() == 2), "{shape0}");
    assert_eq!(r["flat_2d"], Value::Bool(true));
    let r_default = logan_gpu::metrics::hull_radius_for_points(n);
    assert!((r["radius_default"].as_f64().unwrap() - r_default as f64).abs() < 1e-4);
    let keys: Vec<String> = r["radii"].as_array().unwrap().iter().map(|k| k.as_str().unwrap().to_string()).collect();
    assert_eq!(keys.len(), 2, "the default radius and the paper's r = 10: {keys:?}");
    for dir in ["ring-to-bar", "bar-to-ring"] {
        let d = &r["directions"][dir];
        assert_eq!(d["shapes_evaluated"], 3);
        for m in ["translated", "input_baseline"] {
            assert!(d[m]["chamfer"].as_f64().unwrap() >= 0.0);
            assert!(d[m]["emd_per_point"].as_f64().unwrap() >= 0.0);
            for k in &keys {
                let iou = d[m]["images"][k]["iou"].as_f64().unwrap();
                let mse = d[m]["images"][k]["mse"].as_f64().unwrap();
                assert!((0.0..=1.0).contains(&iou) && (0.0..=1.0).contains(&mse), "{dir} {m} {k}: {iou} {mse}");
            }
        }
        assert!(r["mean_over_directions"]["translated"]["images"][&keys[0]]["iou"].is_number());
    }
    // The exact case: input == ground truth.
    let base = &r["directions"]["ring-to-bar"]["input_baseline"];
    assert!(base["chamfer"].as_f64().unwrap() < 1e-9, "{base}");
    assert!(base["emd_per_point"].as_f64().unwrap() < 1e-6, "{base}");
    for k in &keys {
        assert_eq!(base["images"][k]["iou"].as_f64().unwrap(), 1.0, "{base}");
        assert_eq!(base["images"][k]["mse"].as_f64().unwrap(), 0.0, "{base}");
    }
    // A ring against a different ring (bar -> ring's baseline is a bar): not exact.
    let other = &r["directions"]["bar-to-ring"]["input_baseline"];
    assert!(other["chamfer"].as_f64().unwrap() > 1e-4 && other["images"][&keys[0]]["iou"].as_f64().unwrap() < 1.0);
    let md = std::fs::read_to_string(out.join("eval.md")).unwrap();
    assert!(md.contains("| LOGAN (ours) |") && md.contains("input, untranslated"), "{md}");

    // Without ground truth: a one-line error naming the missing folder.
    std::fs::remove_dir_all(&gt_ring).unwrap();
    let err = stage_eval::evaluate(&run, &stage_eval::EvalOptions::default()).unwrap_err().to_string();
    assert!(err.contains("gt_ring_test") && !err.contains('\n'), "{err}");
    assert!(!run.join("eval.json").exists());
    let _ = std::fs::remove_dir_all(&tmp);
}
