//! `logan-gpu eval`: the paper's quantitative evaluation against ground truth.
//!
//! For a run and a pair folder of the same two domains (the run's own data by default, or
//! `--data PAIR`), every shape of the test split (or of both splits, `--split all`) is
//! translated, Y_x = D(T(E(X))), and compared with its ground truth: for
//! `<A>_<split>/<name>.ply` that is `gt_<B>_<split>/<name>.ply`, and for the train split,
//! whose ground truth the font builder does not duplicate, `<B>_train/<name>.ply` (content
//! pairs name both letters of a face alike). Measures:
//!
//! - Chamfer (`ops::chamfer::chamfer`: mean squared nearest-neighbour distance, both ways,
//!   summed; data units) and EMD/n (`ops::emd::emd`, auction, default parameters; the mean
//!   matched Euclidean distance), the ground truth resampled to the model's point count
//!   (Table 1's measures);
//! - for flat (2D) clouds, the paper's image metrics of Table 2 (`metrics`): the output
//!   turned into a 256 x 256 image by [`cloud_to_image`] (bounding box fitted to the glyph
//!   frame, each point's r-pixel neighbourhood filled by its convex hull), then MSE and IOU
//!   against the real glyph image the font builder wrote beside the ground-truth cloud
//!   (`<name>.png`, `io::glyph`), as the paper compared with the rendered glyphs. The
//!   ground-truth cloud itself, at the model's point count and rendered the same way,
//!   scores below 1 against its glyph: that ceiling is reported too. The comparison with
//!   the ground-truth *cloud* rendered by the same method (a perfect translation scores
//!   IOU 1 there) is still reported, and is the only image measure where no glyph images
//!   exist. The radius is `metrics::hull_radius_for_points(n)` by default (or `--radius`),
//!   and r = 10 (the paper's) is always reported too.
//!
//! Baselines beside every measure: the untranslated input, and the autoencoder's own
//! reconstruction D(E(X)), both against the same ground truth; and the autoencoder alone
//! (D(E(X)) against X and against X's own glyph), which bounds what any translator decoded
//! by it can reach. Results per direction and averaged over the two directions (equal
//! weight) go to `eval.json` and `eval.md`.

use crate::data::pairs::{load_clouds, Domain, PairLayout, Split};
use crate::error::{Error, Result};
use crate::io::glyph::{glyph_path, read_mask_png};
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

/// Which shapes of the pair folder `eval` scores.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum EvalSplit {
    /// The test split (shapes no training run has seen).
    #[default]
    Test,
    /// Both splits: for a folder of shapes the run was not trained on (e.g. a user's fonts).
    All,
}

/// Options of `logan-gpu eval`.
#[derive(Debug, Clone, Default)]
pub struct EvalOptions {
    /// Where eval.json and eval.md go (default: the run directory).
    pub out: Option<PathBuf>,
    /// Hull radius in pixels for the image metrics (default: `hull_radius_for_points(n)`).
    pub radius: Option<f32>,
    /// Auction parameters of the EMD.
    pub emd: AuctionParams,
    /// The pair folder to score (default: the one the run was trained on).
    pub data: Option<PathBuf>,
    pub split: EvalSplit,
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

/// Per-radius (MSE, IOU) of each shape: `(radius key, values)`.
type ImageScores = Vec<(String, Vec<(f32, f32)>)>;

/// Means of per-radius image scores, as `{"r=..": {"mse", "iou"}}`.
fn image_means(images: &ImageScores) -> Value {
    let mut img = serde_json::Map::new();
    for (key, v) in images {
        let m: Vec<f32> = v.iter().map(|p| p.0).collect();
        let i: Vec<f32> = v.iter().map(|p| p.1).collect();
        img.insert(key.clone(), json!({"mse": mean(&m), "iou": mean(&i)}));
    }
    Value::Object(img)
}

/// Mean metrics of one method over one direction's shapes.
fn summary(chamfer: &[f32], emd: &[f32], images: &ImageScores, glyph: &ImageScores) -> Value {
    let mut v = json!({"chamfer": mean(chamfer), "emd_per_point": mean(emd), "images": image_means(images)});
    if !glyph.is_empty() {
        v["glyph_images"] = image_means(glyph);
    }
    v
}

/// (MSE, IOU) of each image against its target.
fn scores(images: &[Vec<bool>], targets: &[Vec<bool>]) -> Vec<(f32, f32)> {
    images.iter().zip(targets).map(|(i, t)| mse_iou(i, t)).collect()
}

/// Every cloud rendered as the outputs are, at radius `r`.
fn render_all(clouds: &[Vec<[f32; 3]>], r: f32) -> Vec<Vec<bool>> {
    clouds.iter().map(|c| cloud_to_image(c, IMAGE_SIZE, r)).collect()
}

/// The glyph images beside `clouds`, or `None` when any is missing (pairs made before the
/// builder wrote them). A glyph image of another size is an error naming it.
fn load_glyphs(clouds: &[PathBuf]) -> Result<Option<Vec<Vec<bool>>>> {
    let mut out = Vec::with_capacity(clouds.len());
    for c in clouds {
        let p = glyph_path(c);
        if !p.is_file() {
            return Ok(None);
        }
        let (ink, size) = read_mask_png(&p)?;
        if size != IMAGE_SIZE {
            return Err(Error::new(format!(
                "{}: glyph images are {IMAGE_SIZE} x {IMAGE_SIZE}, this one is {size}",
                p.display()
            )));
        }
        out.push(ink);
    }
    Ok(Some(out))
}

/// The shapes of one direction with their ground truth: (inputs, ground truths).
fn plan_direction(
    layout: &PairLayout,
    from: Domain,
    to: Domain,
    split: EvalSplit,
) -> Result<(Vec<PathBuf>, Vec<PathBuf>)> {
    let splits: &[Split] = match split {
        EvalSplit::Test => &[Split::Test],
        EvalSplit::All => &[Split::Train, Split::Test],
    };
    let (mut inputs, mut gts) = (Vec::new(), Vec::new());
    for &s in splits {
        let gdir = layout.root.join(format!("gt_{}_{s}", layout.name(to)));
        let files = layout.files(from, s)?;
        if s == Split::Test {
            // The test split's ground truth is explicit: every shape must have one.
            if !gdir.is_dir() {
                return Err(Error::new(format!(
                    "{}: no ground-truth folder (eval needs gt_{}_test/<name>.ply for each {}_test/<name>.ply)",
                    gdir.display(),
                    layout.name(to),
                    layout.name(from)
                )));
            }
            for f in files {
                let g = gdir.join(f.file_name().unwrap_or_default());
                if !g.is_file() {
                    return Err(Error::new(format!("{}: missing ground truth for {}", g.display(), f.display())));
                }
                inputs.push(f);
                gts.push(g);
            }
        } else {
            let other = layout.dir(to, s);
            let before = inputs.len();
            for f in files {
                let name = f.file_name().unwrap_or_default().to_owned();
                let g = [gdir.join(&name), other.join(&name)].into_iter().find(|g| g.is_file());
                if let Some(g) = g {
                    inputs.push(f);
                    gts.push(g);
                }
            }
            if inputs.len() == before {
                return Err(Error::new(format!(
                    "{}: no {}_train shape has a ground truth of the same name there (or in gt_{}_train)",
                    other.display(),
                    layout.name(from),
                    layout.name(to)
                )));
            }
        }
    }
    Ok((inputs, gts))
}

/// `logan-gpu eval`: translates every shape of the chosen split and compares it with its
/// ground truth. Writes `eval.json` and `eval.md` into `opts.out` (default the run) and
/// returns the JSON.
pub fn evaluate(run_dir: &Path, opts: &EvalOptions) -> Result<Value> {
    let runj = run::read_json(&run_dir.join("run.json"))?;
    let trained_on = PathBuf::from(runj.get("data").and_then(|d| d.as_str()).unwrap_or_default());
    let data = opts.data.clone().unwrap_or_else(|| trained_on.clone());
    let layout = PairLayout::open(&data)?;
    if opts.data.is_some() {
        let own = PairLayout::open(&trained_on).ok();
        if let Some(own) = own.filter(|o| (o.a.as_str(), o.b.as_str()) != (layout.a.as_str(), layout.b.as_str())) {
            return Err(Error::new(format!(
                "{}: holds {} <-> {}, but the run translates {} <-> {}",
                data.display(),
                layout.a,
                layout.b,
                own.a,
                own.b
            )));
        }
    }
    // Ground truth first (cheap), before any model is loaded.
    let mut plan = Vec::new();
    for (from, to) in [(Domain::A, Domain::B), (Domain::B, Domain::A)] {
        let (inputs, gts) = plan_direction(&layout, from, to, opts.split)?;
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
    let mut directions = serde_json::Map::new();
    let (mut all_flat, mut all_glyphs) = (true, true);
    let mut names = Vec::new();
    for (from, to, inputs, gts) in &plan {
        let (src, dst) = (layout.name(*from).to_string(), layout.name(*to).to_string());
        // Inputs resampled as `translate` does (seed 11), ground truth with its own seed.
        let (clouds, used, _) = load_clouds(inputs, n, false, &mut rand::rngs::StdRng::seed_from_u64(11))?;
        let (gt, _, _) = load_clouds(gts, n, false, &mut rand::rngs::StdRng::seed_from_u64(13))?;
        let codes = encode_clouds(&ae, &clouds, 32)?;
        let moved = translate_codes(&gan, &codes, dim, *to == Domain::B)?;
        let outputs = decode_codes(&ae, &moved, 32)?;
        // The autoencoder alone, D(E(X)): separates its reconstruction error from the translator's effect.
        let recon = decode_codes(&ae, &codes, 32)?;
        let (ch_t, em_t) = distances(&outputs, &gt, &opts.emd)?;
        let (ch_i, em_i) = distances(&clouds, &gt, &opts.emd)?;
        let (ch_r, em_r) = distances(&recon, &gt, &opts.emd)?;
        let (ch_ae, em_ae) = distances(&recon, &clouds, &opts.emd)?;
        let is_flat = gt.iter().chain(&clouds).all(|c| is_flat_2d(c));
        all_flat &= is_flat;
        // Real glyph images: the target's (Table 2) and the input's own (the autoencoder's bound).
        let (target_glyphs, own_glyphs) =
            if is_flat { (load_glyphs(gts)?, load_glyphs(inputs)?) } else { (None, None) };
        let glyphs = target_glyphs.zip(own_glyphs);
        all_glyphs &= glyphs.is_some();
        let has_glyphs = glyphs.is_some();
        // Each cloud is rendered once a radius and scored against both targets: the
        // ground-truth cloud rendered the same way, and the real glyphs where they exist.
        let (mut img_t, mut img_i, mut img_r) = (Vec::new(), Vec::new(), Vec::new());
        let (mut glyph_t, mut glyph_i, mut glyph_r) = (Vec::new(), Vec::new(), Vec::new());
        let (mut glyph_gt, mut own_r, mut own_in) = (Vec::new(), Vec::new(), Vec::new());
        if is_flat {
            for &r in &radii {
                let k = radius_key(r);
                let (gi, oi) = (render_all(&gt, r), render_all(&outputs, r));
                let (ii, ri) = (render_all(&clouds, r), render_all(&recon, r));
                img_t.push((k.clone(), scores(&oi, &gi)));
                img_i.push((k.clone(), scores(&ii, &gi)));
                img_r.push((k.clone(), scores(&ri, &gi)));
                if let Some((tg, og)) = &glyphs {
                    glyph_t.push((k.clone(), scores(&oi, tg)));
                    glyph_i.push((k.clone(), scores(&ii, tg)));
                    glyph_r.push((k.clone(), scores(&ri, tg)));
                    glyph_gt.push((k.clone(), scores(&gi, tg)));
                    own_r.push((k.clone(), scores(&ri, og)));
                    own_in.push((k, scores(&ii, og)));
                }
            }
        }
        let per_shape = |i: usize, ch: &[f32], em: &[f32], img: &ImageScores, glyph: &ImageScores| -> Value {
            let mut e = json!({"chamfer": ch[i], "emd_per_point": em[i]});
            for (k, v) in img {
                e["images"][k] = json!({"mse": v[i].0, "iou": v[i].1});
            }
            for (k, v) in glyph {
                e["glyph_images"][k] = json!({"mse": v[i].0, "iou": v[i].1});
            }
            e
        };
        let shapes: Vec<Value> = used
            .iter()
            .enumerate()
            .map(|(i, f)| {
                json!({
                    "file": file_stem(f),
                    "translated": per_shape(i, &ch_t, &em_t, &img_t, &glyph_t),
                    "input": per_shape(i, &ch_i, &em_i, &img_i, &glyph_i),
                    "reconstructed": per_shape(i, &ch_r, &em_r, &img_r, &glyph_r),
                    "autoencoder": per_shape(i, &ch_ae, &em_ae, &Vec::new(), &own_r),
                })
            })
            .collect();
        let key = format!("{src}-to-{dst}");
        eprintln!("{key}: {} shapes evaluated", used.len());
        let mut entry = json!({
            "shapes_evaluated": used.len(),
            "flat_2d": is_flat,
            "glyph_images": has_glyphs,
            "translated": summary(&ch_t, &em_t, &img_t, &glyph_t),
            "input_baseline": summary(&ch_i, &em_i, &img_i, &glyph_i),
            "reconstructed_baseline": summary(&ch_r, &em_r, &img_r, &glyph_r),
            "autoencoder": {"chamfer": mean(&ch_ae), "emd_per_point": mean(&em_ae)},
            "shapes": shapes,
        });
        if has_glyphs {
            entry["ground_truth_cloud"] = json!({"glyph_images": image_means(&glyph_gt)});
            entry["autoencoder"]["own_glyph_images"] = image_means(&own_r);
            entry["input_cloud"] = json!({"own_glyph_images": image_means(&own_in)});
        }
        directions.insert(key.clone(), entry);
        names.push(key);
    }
    // Mean over the two directions, equal weight.
    let avg = |path: &[&str]| -> Option<f64> {
        let vals: Vec<f64> = names
            .iter()
            .filter_map(|d| {
                let mut v = &directions[d];
                for p in path {
                    v = v.get(*p)?;
                }
                v.as_f64()
            })
            .collect();
        (vals.len() == names.len()).then(|| vals.iter().sum::<f64>() / vals.len() as f64)
    };
    let image_avg = |prefix: &[&str]| -> Value {
        let mut img = serde_json::Map::new();
        for &r in &radii {
            let k = radius_key(r);
            let mse = [prefix, &[k.as_str(), "mse"]].concat();
            let iou = [prefix, &[k.as_str(), "iou"]].concat();
            img.insert(k.clone(), json!({"mse": avg(&mse), "iou": avg(&iou)}));
        }
        Value::Object(img)
    };
    let mut mean_v = serde_json::Map::new();
    for method in ["translated", "input_baseline", "reconstructed_baseline"] {
        let mut m = json!({"chamfer": avg(&[method, "chamfer"]), "emd_per_point": avg(&[method, "emd_per_point"])});
        if all_flat {
            m["images"] = image_avg(&[method, "images"]);
        }
        if all_flat && all_glyphs {
            m["glyph_images"] = image_avg(&[method, "glyph_images"]);
        }
        mean_v.insert(method.to_string(), m);
    }
    let mut ae_mean =
        json!({"chamfer": avg(&["autoencoder", "chamfer"]), "emd_per_point": avg(&["autoencoder", "emd_per_point"])});
    if all_flat && all_glyphs {
        ae_mean["own_glyph_images"] = image_avg(&["autoencoder", "own_glyph_images"]);
        mean_v.insert(
            "ground_truth_cloud".into(),
            json!({"glyph_images": image_avg(&["ground_truth_cloud", "glyph_images"])}),
        );
        mean_v
            .insert("input_cloud".into(), json!({"own_glyph_images": image_avg(&["input_cloud", "own_glyph_images"])}));
    }
    mean_v.insert("autoencoder".into(), ae_mean);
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
        "split": if opts.split == EvalSplit::All { "all" } else { "test" },
        "pair": [layout.a, layout.b],
        "points": n,
        "flat_2d": all_flat,
        "glyph_images": all_flat && all_glyphs,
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
            "glyph_images: against the real glyph image beside the ground-truth cloud (<name>.png), as the paper's Table 2",
            "images: against the ground-truth cloud rendered by the same method and radius (a perfect translation scores IOU 1)",
            "ground_truth_cloud: the ground-truth cloud at the model's point count against its own glyph: the ceiling at that n",
            "input_baseline: the untranslated input against the same ground truth",
            "reconstructed_baseline: the input through the autoencoder without translation, D(E(X)), against the same ground truth",
            "autoencoder: D(E(X)) against X itself (Chamfer, EMD/n) and against X's own glyph image",
            "mean_over_directions: the two directions' means, equal weight",
        ],
    });
    let out = opts.out.clone().unwrap_or_else(|| run_dir.to_path_buf());
    std::fs::create_dir_all(&out).map_err(|e| Error::new(format!("{}: {e}", out.display())))?;
    let md = markdown(&report);
    run::write_json(&out.join("eval.json"), &report)?;
    crate::io::write_atomic(&out.join("eval.md"), md.as_bytes())?;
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

/// One image table: a row per (method, radius), MSE and IOU per direction and their mean.
/// `rows`: (label, path to the per-radius object under a direction / the mean).
fn image_table(r: &Value, dirs: &[String], radii: &[String], rows: &[(&str, Vec<&str>)]) -> String {
    let arrow = |d: &str| d.replace("-to-", "→");
    let mut s = String::from("| method | radius | ");
    for d in dirs {
        s += &format!("{} MSE | {} IOU | ", arrow(d), arrow(d));
    }
    s += "mean MSE | mean IOU |\n|---|---|";
    s += &"---:|".repeat(2 * dirs.len() + 2);
    s += "\n";
    let get = |mut v: &Value, path: &[&str]| -> Value {
        for p in path {
            v = &v[*p];
        }
        v.clone()
    };
    for (label, path) in rows {
        for (i, k) in radii.iter().enumerate() {
            let note = if i == 0 {
                format!("{k} ({})", r["radius_source"].as_str().unwrap_or(""))
            } else {
                format!("{k} (the paper's)")
            };
            s += &format!("| {label} | {note} | ");
            for d in dirs {
                let v = get(&r["directions"][d], path);
                s += &format!("{} | {} | ", f(&v[k]["mse"], 3), f(&v[k]["iou"], 3));
            }
            let v = get(&r["mean_over_directions"], path);
            s += &format!("{} | {} |\n", f(&v[k]["mse"], 3), f(&v[k]["iou"], 3));
        }
    }
    s
}

/// Whether the translation beats the untranslated input in each direction, on the
/// measures of issue-level acceptance: image IOU (at least 0.10 more), image MSE and
/// Chamfer (both lower), at the default radius, against the glyphs where present.
fn verdict(r: &Value, dirs: &[String], radius: &str, images: &str) -> String {
    let mut s = String::new();
    for d in dirs {
        let t = &r["directions"][d]["translated"];
        let i = &r["directions"][d]["input_baseline"];
        let num = |v: &Value| v.as_f64().unwrap_or(f64::NAN);
        let diou = num(&t[images][radius]["iou"]) - num(&i[images][radius]["iou"]);
        let dmse = num(&t[images][radius]["mse"]) - num(&i[images][radius]["mse"]);
        let (ct, ci) = (num(&t["chamfer"]), num(&i["chamfer"]));
        let ok = diou >= 0.10 && dmse < 0.0 && ct < ci;
        s += &format!(
            "- {}: IOU {:+.3}, MSE {:+.3} against the untranslated input; Chamfer {:.5} vs {:.5}: {}\n",
            d.replace("-to-", "→"),
            diou,
            dmse,
            ct,
            ci,
            if ok {
                "translation beats the input on all three"
            } else {
                "translation does NOT beat the input on all three"
            }
        );
    }
    s
}

/// The report as Markdown: the glyph-image table (Table 2), the autoencoder's bound, the
/// point-cloud distances (Table 1) and the cloud-rendered image table.
pub fn markdown(r: &Value) -> String {
    let a = r["pair"][0].as_str().unwrap_or("A");
    let b = r["pair"][1].as_str().unwrap_or("B");
    let dirs = [format!("{a}-to-{b}"), format!("{b}-to-{a}")];
    let arrow = |d: &str| d.replace("-to-", "→");
    let radii: Vec<String> = r["radii"]
        .as_array()
        .map(|v| v.iter().filter_map(|x| x.as_str().map(String::from)).collect())
        .unwrap_or_default();
    let r0 = radii.first().cloned().unwrap_or_default();
    let mut s = String::new();
    s += &format!("# Evaluation of `{}` ({a} ↔ {b})\n\n", r["run"].as_str().unwrap_or(""));
    s += &format!(
        "Data `{}` ({} split), {} points a shape; shapes: {}.\n\n",
        r["data"].as_str().unwrap_or(""),
        r["split"].as_str().unwrap_or("test"),
        r["points"],
        dirs.iter()
            .map(|d| format!("{} {}", arrow(d), r["directions"][d]["shapes_evaluated"]))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let flat = r["flat_2d"].as_bool() == Some(true);
    let glyphs = r["glyph_images"].as_bool() == Some(true);
    if flat && glyphs {
        s += &format!(
            "## Against the real glyph images (Table 2's measure), {0} x {0}\n\n",
            r["image_size"].as_u64().unwrap_or(256)
        );
        s += &verdict(r, &dirs, &r0, "glyph_images");
        s += "\n";
        let rows = [
            ("LOGAN (ours)", vec!["translated", "glyph_images"]),
            ("input, untranslated", vec!["input_baseline", "glyph_images"]),
            ("D(E(input)), untranslated", vec!["reconstructed_baseline", "glyph_images"]),
            ("ground-truth cloud at this n (ceiling)", vec!["ground_truth_cloud", "glyph_images"]),
        ];
        s += &image_table(r, &dirs, &radii, &rows);
        let p = &r["paper"]["table2_fonts_mse_iou"];
        if p.is_object() {
            let dash = "— | — | ".repeat(dirs.len());
            for (label, k) in [("LOGAN (paper)", "logan"), ("CycleGAN (paper)", "cyclegan")] {
                s += &format!(
                    "| {label} | r=10, 2,048 points | {dash}{} | {} |\n",
                    f(&p[k]["mse"], 3),
                    f(&p[k]["iou"], 3)
                );
            }
        }
        s += &format!(
            "\nThe output's image (`metrics::cloud_to_image`: bounding box fitted to the glyph frame, convex hull of \
             each point's r-pixel neighbourhood) against the real glyph the font builder rendered (`<name>.png` beside \
             the ground-truth cloud). Even the ground-truth cloud at {} points does not reach IOU 1 against its glyph: \
             its row is the ceiling at this point count. The paper's numbers are at 2,048 points and r = 10.\n",
            r["points"]
        );
        s += "\n## The autoencoder alone: D(E(input)) against the input itself\n\n";
        s += "| shapes | EMD/n | Chamfer | ";
        for k in &radii {
            s += &format!("IOU vs own glyph, {k} | ceiling (input cloud) {k} | ");
        }
        s += "\n|---|---:|---:|";
        s += &"---:|".repeat(2 * radii.len());
        s += "\n";
        for d in &dirs {
            let ae = &r["directions"][d]["autoencoder"];
            let own = &r["directions"][d]["input_cloud"]["own_glyph_images"];
            s += &format!(
                "| {} | {} | {} | ",
                d.split("-to-").next().unwrap_or(""),
                f(&ae["emd_per_point"], 4),
                f(&ae["chamfer"], 5)
            );
            for k in &radii {
                s += &format!("{} | {} | ", f(&ae["own_glyph_images"][k]["iou"], 3), f(&own[k]["iou"], 3));
            }
            s += "\n";
        }
        s += "\nThe autoencoder's reconstruction of a domain's shapes bounds what a translation into that domain, \
              decoded by the same decoder, can be expected to reach.\n\n";
    } else if flat {
        s += "No glyph images beside the ground truth (`<name>.png`; rebuild the pair with `logan-gpu data fonts`): \
              the image measures below compare with the ground-truth cloud rendered the same way.\n\n";
        s += &verdict(r, &dirs, &r0, "images");
        s += "\n";
    }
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
    if flat {
        s += &format!(
            "\n## Images against the ground-truth cloud rendered the same way, {0} x {0}\n\n",
            r["image_size"].as_u64().unwrap_or(256)
        );
        let rows: Vec<(&str, Vec<&str>)> = METHODS.iter().map(|(l, m)| (*l, vec![*m, "images"])).collect();
        s += &image_table(r, &dirs, &radii, &rows);
        s += &format!(
            "\nBoth images by `metrics::cloud_to_image`; the ground-truth image is rendered from the ground-truth cloud \
             ({} points) by the same method and radius, so a perfect translation scores IOU 1 / MSE 0 here. The mean \
             is over the two directions, equal weight.\n",
            r["points"]
        );
    } else {
        s += "\nThe clouds are not flat (2D), so the image metrics are not computed.\n";
    }
    s
}
