//! `logan-gpu eval`: the paper's quantitative evaluation against ground truth.
//!
//! For a run trained on a pair whose folder holds ground truth — `gt_<B>_test/<name>.ply`
//! for each `<A>_test/<name>.ply` and `gt_<A>_test/<name>.ply` for each `<B>_test/<name>.ply`
//! (the font content pairs have them) — every test shape is translated, Y_x = D(T(E(X))),
//! and compared with its ground truth:
//!
//! - Chamfer (`ops::chamfer::chamfer`: mean squared nearest-neighbour distance, both ways,
//!   summed; data units) and EMD/n (`ops::emd::emd`, auction, default parameters; the mean
//!   matched Euclidean distance), the ground truth resampled to the model's point count
//!   (Table 1's measures);
//! - for flat (2D) clouds, the paper's image metrics of Table 2 (`metrics`): both clouds
//!   turned into 256 x 256 images by [`cloud_to_image`] (bounding box fitted to the glyph
//!   frame, each point's r-pixel neighbourhood filled by its convex hull), then MSE and IOU.
//!   The radius is `metrics::hull_radius_for_points(n)` by default (or `--radius`), and
//!   r = 10 (the paper's) is always reported too.
//!
//! The ground-truth *image* is made from the ground-truth *cloud* in the same way as the
//! output's: the paper compared with the rendered glyph images, but a pair folder holds only
//! clouds, so rendering the ground-truth cloud with the same method (same point count, same
//! radius) is the fair comparison; a perfect translation then scores IOU 1 / MSE 0.
//!
//! The untranslated input against the same ground truth is reported as a baseline. Results
//! per direction and averaged over the two directions (equal weight) go to `eval.json` and
//! `eval.md` (a table like the paper's, with its LOGAN numbers beside ours for reference).

use crate::data::pairs::{load_clouds, Domain, PairLayout, Split};
use crate::error::{Error, Result};
use crate::io::ply::is_flat_2d;
use crate::metrics::{cloud_to_image, hull_radius_for_points, mse_iou, HULL_RADIUS, IMAGE_SIZE};
use crate::run;
use crate::stage_ae::load_ae;
use crate::stage_encode::{decode_codes, encode_clouds, file_stem};
use crate::stage_gan::{load_gan, translate_codes};
use logan_engine::ops::emd::AuctionParams;
use logan_engine::Tensor;
use rand::SeedableRng;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

/// Options of `logan-gpu eval`.
#[derive(Debug, Clone, Default)]
pub struct EvalOptions {
    /// Where eval.json and eval.md go (default: the run directory).
    pub out: Option<PathBuf>,
    /// Hull radius in pixels for the image metrics (default: `hull_radius_for_points(n)`).
    pub radius: Option<f32>,
    /// Auction parameters of the EMD.
    pub emd: AuctionParams,
}

/// The paper's Table 2 (fonts, MSE / IOU): (pair, LOGAN, CycleGAN).
/// (domain, domain, (MSE, IOU) of LOGAN, (MSE, IOU) of CycleGAN).
type Table2Row = (&'static str, &'static str, (f32, f32), (f32, f32));
const PAPER_TABLE2: [Table2Row; 3] = [
    ("A", "H", (0.195, 0.490), (0.246, 0.385)),
    ("G", "R", (0.213, 0.472), (0.229, 0.412)),
    ("M", "N", (0.207, 0.506), (0.266, 0.383)),
];

/// The paper's Table 1 (P2P-NET pairs, LOGAN, Chamfer / EMD/n in the paper's units).
const PAPER_TABLE1: [(&str, &str, (f32, f32)); 3] =
    [("skeleton", "shape", (2.11, 0.046)), ("scan", "shape", (2.18, 0.048)), ("profiles", "surface", (3.09, 0.061))];

fn paper_table2(a: &str, b: &str) -> Option<((f32, f32), (f32, f32))> {
    PAPER_TABLE2
        .iter()
        .find(|(x, y, _, _)| {
            (x.eq_ignore_ascii_case(a) && y.eq_ignore_ascii_case(b))
                || (x.eq_ignore_ascii_case(b) && y.eq_ignore_ascii_case(a))
        })
        .map(|&(_, _, l, c)| (l, c))
}

fn paper_table1(a: &str, b: &str) -> Option<(f32, f32)> {
    PAPER_TABLE1
        .iter()
        .find(|(x, y, _)| (a.contains(x) && b.contains(y)) || (b.contains(x) && a.contains(y)))
        .map(|&(_, _, v)| v)
}

/// The ground-truth folder for translations into `to`: `<root>/gt_<to>_test`.
pub fn gt_dir(layout: &PairLayout, to: Domain) -> PathBuf {
    layout.root.join(format!("gt_{}_test", layout.name(to)))
}

fn mean(v: &[f32]) -> f32 {
    v.iter().sum::<f32>() / v.len().max(1) as f32
}

fn flat(clouds: &[Vec<[f32; 3]>]) -> Vec<f32> {
    clouds.iter().flat_map(|c| c.iter().flatten().copied()).collect()
}

/// Chamfer and EMD/n of each pair `(x[i], y[i])`, in batches.
fn distances(x: &[Vec<[f32; 3]>], y: &[Vec<[f32; 3]>], emd: &AuctionParams) -> Result<(Vec<f32>, Vec<f32>)> {
    let (mut ch, mut em) = (Vec::new(), Vec::new());
    for (cx, cy) in x.chunks(32).zip(y.chunks(32)) {
        let n = cx[0].len();
        let a = Tensor::from_f32(&flat(cx), &[cx.len(), n, 3])?;
        let b = Tensor::from_f32(&flat(cy), &[cy.len(), n, 3])?;
        ch.extend(logan_engine::no_grad(|| logan_engine::ops::chamfer::chamfer(&a, &b))?.to_vec_f32()?);
        let cost = logan_engine::no_grad(|| logan_engine::ops::emd::emd(&a, &b, emd))?.cost.to_vec_f32()?;
        em.extend(cost.iter().map(|c| c / n as f32));
    }
    Ok((ch, em))
}

fn radius_key(r: f32) -> String {
    format!("r={}", (r * 100.0).round() / 100.0)
}

/// Mean metrics of one method (translated or input) over one direction's shapes.
fn summary(chamfer: &[f32], emd: &[f32], images: &[(String, Vec<(f32, f32)>)]) -> Value {
    let mut img = serde_json::Map::new();
    for (key, v) in images {
        let m: Vec<f32> = v.iter().map(|p| p.0).collect();
        let i: Vec<f32> = v.iter().map(|p| p.1).collect();
        img.insert(key.clone(), json!({"mse": mean(&m), "iou": mean(&i)}));
    }
    json!({"chamfer": mean(chamfer), "emd_per_point": mean(emd), "images": Value::Object(img)})
}

/// `logan-gpu eval`: translates every test shape and compares it with its ground truth.
/// Writes `eval.json` and `eval.md` into `opts.out` (default the run) and returns the JSON.
pub fn evaluate(run_dir: &Path, opts: &EvalOptions) -> Result<Value> {
    let runj = run::read_json(&run_dir.join("run.json"))?;
    let data = PathBuf::from(runj.get("data").and_then(|d| d.as_str()).unwrap_or_default());
    let layout = PairLayout::open(&data)?;
    // Ground truth first (cheap), before any model is loaded.
    let mut plan = Vec::new();
    for (from, to) in [(Domain::A, Domain::B), (Domain::B, Domain::A)] {
        let gdir = gt_dir(&layout, to);
        if !gdir.is_dir() {
            return Err(Error::new(format!(
                "{}: no ground-truth folder (eval needs gt_{}_test/<name>.ply for each {}_test/<name>.ply)",
                gdir.display(),
                layout.name(to),
                layout.name(from)
            )));
        }
        let inputs = layout.files(from, Split::Test)?;
        let mut gts = Vec::with_capacity(inputs.len());
        for f in &inputs {
            let g = gdir.join(f.file_name().unwrap_or_default());
            if !g.is_file() {
                return Err(Error::new(format!("{}: missing ground truth for {}", g.display(), f.display())));
            }
            gts.push(g);
        }
        plan.push((from, to, inputs, gts));
    }
    let (ae, _) = load_ae(run_dir, None)?;
    let (gan, _) = load_gan(run_dir, None)?;
    let n = ae.cfg.points;
    let dim = ae.cfg.code_dim();
    let r_default = opts.radius.unwrap_or_else(|| hull_radius_for_points(n));
    if !r_default.is_finite() || r_default <= 0.0 {
        return Err(Error::new(format!("--radius {r_default}: expected a positive number of pixels")));
    }
    let mut radii = vec![r_default];
    if (r_default - HULL_RADIUS).abs() > 1e-3 {
        radii.push(HULL_RADIUS);
    }
    let mut rng_in = rand::rngs::StdRng::seed_from_u64(11);
    let mut rng_gt = rand::rngs::StdRng::seed_from_u64(13);
    let mut directions = serde_json::Map::new();
    let mut all_flat = true;
    let mut names = Vec::new();
    for (from, to, inputs, gts) in &plan {
        let (src, dst) = (layout.name(*from).to_string(), layout.name(*to).to_string());
        let (clouds, used, _) = load_clouds(inputs, n, false, &mut rng_in)?;
        let (gt, _, _) = load_clouds(gts, n, false, &mut rng_gt)?;
        let codes = encode_clouds(&ae, &clouds, 32)?;
        let moved = translate_codes(&gan, &codes, dim, *to == Domain::B)?;
        let outputs = decode_codes(&ae, &moved, 32)?;
        let (ch_t, em_t) = distances(&outputs, &gt, &opts.emd)?;
        let (ch_i, em_i) = distances(&clouds, &gt, &opts.emd)?;
        // The autoencoder alone, D(E(X)): separates its reconstruction error from the translator's effect.
        let recon = decode_codes(&ae, &codes, 32)?;
        let (ch_r, em_r) = distances(&recon, &gt, &opts.emd)?;
        let is_flat = gt.iter().chain(&clouds).all(|c| is_flat_2d(c));
        all_flat &= is_flat;
        let mut img_t: Vec<(String, Vec<(f32, f32)>)> = Vec::new();
        let mut img_i: Vec<(String, Vec<(f32, f32)>)> = Vec::new();
        let mut img_r: Vec<(String, Vec<(f32, f32)>)> = Vec::new();
        if is_flat {
            for &r in &radii {
                let (mut vt, mut vi, mut vr) = (Vec::new(), Vec::new(), Vec::new());
                for (((x, y), g), z) in clouds.iter().zip(&outputs).zip(&gt).zip(&recon) {
                    let gi = cloud_to_image(g, IMAGE_SIZE, r);
                    vt.push(mse_iou(&cloud_to_image(y, IMAGE_SIZE, r), &gi));
                    vi.push(mse_iou(&cloud_to_image(x, IMAGE_SIZE, r), &gi));
                    vr.push(mse_iou(&cloud_to_image(z, IMAGE_SIZE, r), &gi));
                }
                img_t.push((radius_key(r), vt));
                img_i.push((radius_key(r), vi));
                img_r.push((radius_key(r), vr));
            }
        }
        let shapes: Vec<Value> = used
            .iter()
            .enumerate()
            .map(|(i, f)| {
                let mut e = json!({
                    "file": file_stem(f),
                    "translated": {"chamfer": ch_t[i], "emd_per_point": em_t[i]},
                    "input": {"chamfer": ch_i[i], "emd_per_point": em_i[i]},
                    "reconstructed": {"chamfer": ch_r[i], "emd_per_point": em_r[i]},
                });
                for (k, v) in &img_t {
                    e["translated"]["images"][k] = json!({"mse": v[i].0, "iou": v[i].1});
                }
                for (k, v) in &img_i {
                    e["input"]["images"][k] = json!({"mse": v[i].0, "iou": v[i].1});
                }
                for (k, v) in &img_r {
                    e["reconstructed"]["images"][k] = json!({"mse": v[i].0, "iou": v[i].1});
                }
                e
            })
            .collect();
        let key = format!("{src}-to-{dst}");
        eprintln!("{key}: {} test shapes evaluated", used.len());
        directions.insert(
            key.clone(),
            json!({
                "shapes_evaluated": used.len(),
                "flat_2d": is_flat,
                "translated": summary(&ch_t, &em_t, &img_t),
                "input_baseline": summary(&ch_i, &em_i, &img_i),
                "reconstructed_baseline": summary(&ch_r, &em_r, &img_r),
                "shapes": shapes,
            }),
        );
        names.push(key);
    }
    // Mean over the two directions, equal weight.
    let avg = |method: &str, path: &[&str]| -> Option<f64> {
        let vals: Vec<f64> = names
            .iter()
            .filter_map(|d| {
                let mut v = &directions[d][method];
                for p in path {
                    v = v.get(*p)?;
                }
                v.as_f64()
            })
            .collect();
        (vals.len() == names.len()).then(|| vals.iter().sum::<f64>() / vals.len() as f64)
    };
    let mut mean_v = serde_json::Map::new();
    for method in ["translated", "input_baseline", "reconstructed_baseline"] {
        let mut m = json!({"chamfer": avg(method, &["chamfer"]), "emd_per_point": avg(method, &["emd_per_point"])});
        if all_flat {
            let mut img = serde_json::Map::new();
            for &r in &radii {
                let k = radius_key(r);
                img.insert(
                    k.clone(),
                    json!({"mse": avg(method, &["images", &k, "mse"]), "iou": avg(method, &["images", &k, "iou"])}),
                );
            }
            m["images"] = Value::Object(img);
        }
        mean_v.insert(method.to_string(), m);
    }
    let paper = json!({
        "table2_fonts_mse_iou": paper_table2(&layout.a, &layout.b).map(|(l, c)| json!({
            "logan": {"mse": l.0, "iou": l.1}, "cyclegan": {"mse": c.0, "iou": c.1},
            "setting": "2,048 points, r = 10, vs the rendered 256x256 glyph images"})),
        "table1_chamfer_emd": paper_table1(&layout.a, &layout.b).map(|v| json!({
            "logan": {"chamfer": v.0, "emd_per_point": v.1}, "setting": "2,048 points, the paper's units"})),
    });
    let report = json!({
        "run": run_dir.display().to_string(),
        "data": data.display().to_string(),
        "pair": [layout.a, layout.b],
        "points": n,
        "flat_2d": all_flat,
        "image_size": IMAGE_SIZE,
        "radius_default": r_default,
        "radius_source": if opts.radius.is_some() { "--radius".to_string() } else { format!("metrics::hull_radius_for_points({n})") },
        "radii": radii.iter().map(|&r| radius_key(r)).collect::<Vec<_>>(),
        "directions": Value::Object(directions),
        "mean_over_directions": Value::Object(mean_v),
        "paper": paper,
        "notes": [
            "chamfer: mean squared nearest-neighbour distance both ways, summed, in data units (no square root)",
            "emd_per_point: auction EMD (AuctionParams::default) / points: mean matched Euclidean distance, data units",
            "ground truth resampled to the model's point count (data::pairs::load_clouds, seed 13); inputs as in translate (seed 11)",
            "images: metrics::cloud_to_image (bounding box fitted to the 256x256 glyph frame, convex hull of each point's r-pixel neighbourhood)",
            "the ground-truth image is made from the ground-truth cloud by the same method and radius: the pair folder has clouds, not the glyph images the paper compared with",
            "input_baseline: the untranslated input against the same ground truth",
            "reconstructed_baseline: the input through the autoencoder without translation, D(E(X)), against the same ground truth",
            "mean_over_directions: the two directions' means, equal weight",
        ],
    });
    let out = opts.out.clone().unwrap_or_else(|| run_dir.to_path_buf());
    std::fs::create_dir_all(&out).map_err(|e| Error::new(format!("{}: {e}", out.display())))?;
    let md = markdown(&report);
    run::write_json(&out.join("eval.json"), &report)?;
    crate::io::ply::write_atomic(&out.join("eval.md"), md.as_bytes())?;
    println!("{md}");
    eprintln!("wrote {} and {}", out.join("eval.json").display(), out.join("eval.md").display());
    Ok(report)
}

const METHODS: [(&str, &str); 3] = [
    ("LOGAN (ours)", "translated"),
    ("input, untranslated", "input_baseline"),
    ("D(E(input)), untranslated", "reconstructed_baseline"),
];

fn f(v: &Value, digits: usize) -> String {
    v.as_f64().map(|x| format!("{x:.digits$}")).unwrap_or_else(|| "—".into())
}

/// The report as Markdown: distances per direction, then a Table-2-style image table.
pub fn markdown(r: &Value) -> String {
    let a = r["pair"][0].as_str().unwrap_or("A");
    let b = r["pair"][1].as_str().unwrap_or("B");
    let dirs = [format!("{a}-to-{b}"), format!("{b}-to-{a}")];
    let arrow = |d: &str| d.replace("-to-", "→");
    let mut s = String::new();
    s += &format!("# Evaluation of `{}` ({a} ↔ {b})\n\n", r["run"].as_str().unwrap_or(""));
    s += &format!(
        "Data `{}`, {} points a shape; test shapes: {}.\n\n",
        r["data"].as_str().unwrap_or(""),
        r["points"],
        dirs.iter()
            .map(|d| format!("{} {}", arrow(d), r["directions"][d]["shapes_evaluated"]))
            .collect::<Vec<_>>()
            .join(", ")
    );
    s += "## Point-cloud distances to the ground truth (Table 1's measures)\n\n";
    s += "| method | ";
    for d in &dirs {
        s += &format!("{} Chamfer | {} EMD/n | ", arrow(d), arrow(d));
    }
    s += "mean Chamfer | mean EMD/n |\n|---|";
    s += &"---:|".repeat(2 * dirs.len() + 2);
    s += "\n";
    for (label, m) in METHODS {
        s += &format!("| {label} | ");
        for d in &dirs {
            let v = &r["directions"][d][m];
            s += &format!("{} | {} | ", f(&v["chamfer"], 5), f(&v["emd_per_point"], 4));
        }
        let v = &r["mean_over_directions"][m];
        s += &format!("{} | {} |\n", f(&v["chamfer"], 5), f(&v["emd_per_point"], 4));
    }
    if let Some(p) = r["paper"]["table1_chamfer_emd"].get("logan") {
        s += &format!(
            "| LOGAN (paper, Table 1, 2,048 points, its units) | {}| {} | {} |\n",
            "— | — | ".repeat(dirs.len()),
            f(&p["chamfer"], 2),
            f(&p["emd_per_point"], 3)
        );
    } else {
        s += "\n(The paper reports no Chamfer / EMD for this pair.)\n";
    }
    s += "\nChamfer: mean squared nearest-neighbour distance both ways, summed (data units, no square root); \
          EMD/n: mean matched distance of the auction EMD. Ground truth resampled to the model's point count. \
          D(E(input)): the autoencoder's reconstruction of the input, not translated (separates the autoencoder's error \
          from the translator's effect).\n";
    if r["flat_2d"].as_bool() == Some(true) {
        let radii: Vec<String> = r["radii"]
            .as_array()
            .map(|v| v.iter().filter_map(|x| x.as_str().map(String::from)).collect())
            .unwrap_or_default();
        s += &format!(
            "\n## Image metrics (Table 2's measures), {0} x {0} images\n\n",
            r["image_size"].as_u64().unwrap_or(256)
        );
        s += "| method | radius | ";
        for d in &dirs {
            s += &format!("{} MSE | {} IOU | ", arrow(d), arrow(d));
        }
        s += "mean MSE | mean IOU |\n|---|---|";
        s += &"---:|".repeat(2 * dirs.len() + 2);
        s += "\n";
        for (label, m) in METHODS {
            for (i, k) in radii.iter().enumerate() {
                let note = if i == 0 {
                    format!("{k} ({})", r["radius_source"].as_str().unwrap_or(""))
                } else {
                    format!("{k} (the paper's)")
                };
                s += &format!("| {label} | {note} | ");
                for d in &dirs {
                    let v = &r["directions"][d][m]["images"][k];
                    s += &format!("{} | {} | ", f(&v["mse"], 3), f(&v["iou"], 3));
                }
                let v = &r["mean_over_directions"][m]["images"][k];
                s += &format!("{} | {} |\n", f(&v["mse"], 3), f(&v["iou"], 3));
            }
        }
        let p = &r["paper"]["table2_fonts_mse_iou"];
        if p.is_object() {
            let dash = "— | — | ".repeat(dirs.len());
            for (label, k) in [("LOGAN (paper)", "logan"), ("CycleGAN (paper)", "cyclegan")] {
                s += &format!(
                    "| {label} | r=10, 2,048 points, vs glyph images | {dash}{} | {} |\n",
                    f(&p[k]["mse"], 3),
                    f(&p[k]["iou"], 3)
                );
            }
        } else {
            s += "\n(The paper's Table 2 has no numbers for this pair.)\n";
        }
        s += &format!(
            "\nBoth images are made by `metrics::cloud_to_image` (bounding box fitted to the glyph frame, convex hull of \
             each point's r-pixel neighbourhood). The ground-truth image is rendered from the ground-truth cloud ({} \
             points) by the same method and radius, because the pair folder holds clouds, not the glyph images the \
             paper compared with; so a perfect translation scores IOU 1 / MSE 0 here. The paper's numbers (2,048 \
             points, r = 10, vs the real glyph images) are for reference, not directly comparable. The mean is over \
             the two directions, equal weight.\n",
            r["points"]
        );
    } else {
        s += "\nThe clouds are not flat (2D), so the image metrics are not computed.\n";
    }
    s
}
