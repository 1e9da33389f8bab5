//! `logan-gpu translate`: shapes through encoder, translator and decoder:
//! Y_x = D(T_XY(E(X))), written as PLY with a picture of input beside output.

use crate::data::pairs::{load_clouds, Domain, PairLayout, Split};
use crate::error::{Error, Result};
use crate::io::ply::write_ply;
use crate::render::{grid_sheet, Cell, Picture, SheetStyle, CLOUD_INK};
use crate::run;
use crate::stage_ae::load_ae;
use crate::stage_encode::{decode_codes, encode_clouds, file_stem, keep_flat};
use crate::stage_gan::{load_gan, translate_codes};
use logan_engine::ops::emd::AuctionParams;
use logan_engine::Tensor;
use rand::SeedableRng;
use serde_json::json;
use std::path::{Path, PathBuf};

/// Which way to translate, from the `--to` argument (a domain name, or A / B).
pub fn direction(run_dir: &Path, to: &str) -> Result<bool> {
    let run = run::read_json(&run_dir.join("run.json"))?;
    let data = run.get("data").and_then(|d| d.as_str()).unwrap_or_default().to_string();
    let name = Path::new(&data).file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let (a, b) = name.split_once('-').unwrap_or(("A", "B"));
    if to == b || to.eq_ignore_ascii_case("b") {
        Ok(true)
    } else if to == a || to.eq_ignore_ascii_case("a") {
        Ok(false)
    } else {
        Err(Error::new(format!("--to {to}: this run translates between {a} and {b}")))
    }
}

/// Translates one file or a folder of PLYs into `out`.
/// With `upsample`, also the dense clouds `<stem>_dense.ply` / `.png` (the run's upsampler).
pub fn translate_files(run_dir: &Path, to_b: bool, input: &Path, out: &Path, upsample: bool) -> Result<usize> {
    let (ae, _) = load_ae(run_dir, None)?;
    let (gan, _) = load_gan(run_dir, None)?;
    let target = if to_b { Domain::B } else { Domain::A };
    let up = if upsample { Some(crate::stage_upsample::load_for_translate(run_dir, &ae, target)?) } else { None };
    let files = crate::io::ply_inputs(&[input.to_path_buf()])?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    // Every input is read (and checked) before anything is written.
    let (clouds, used, _) = load_clouds(&files, ae.cfg.points, false, &mut rng)?;
    std::fs::create_dir_all(out).map_err(|e| Error::new(format!("{}: {e}", out.display())))?;
    let codes = encode_clouds(&ae, &clouds, 32)?;
    let moved = translate_codes(&gan, &codes, ae.cfg.code_dim(), to_b)?;
    let mut outputs = decode_codes(&ae, &moved, 32)?;
    for (c, y) in clouds.iter().zip(outputs.iter_mut()) {
        keep_flat(c, y);
    }
    for ((cloud, file), y) in clouds.iter().zip(&used).zip(&outputs) {
        let stem = file_stem(file);
        write_ply(&out.join(format!("{stem}.ply")), y)?;
        let cell = Cell {
            name: stem.clone(),
            pictures: vec![Picture::Cloud(cloud.clone(), CLOUD_INK), Picture::Cloud(y.clone(), CLOUD_INK)],
        };
        grid_sheet(&single_style(&["input", "output"]), &[cell]).save_png(&out.join(format!("{stem}.png")))?;
    }
    if let Some(up) = &up {
        let stems: Vec<String> = used.iter().map(|f| file_stem(f)).collect();
        crate::stage_upsample::write_dense(&ae, up, &moved, &clouds, &stems, out)?;
    }
    eprintln!("translated {} shapes into {}", used.len(), out.display());
    Ok(used.len())
}

/// The style of a one-shape picture `<stem>.png`: the cell alone, 256-pixel pictures.
fn single_style<'a>(headers: &'a [&'a str]) -> SheetStyle<'a> {
    SheetStyle { title: "", headers, per_row: 1, pic: 256, arrow: true }
}

/// At most this many shapes on a contact sheet (12 rows of 8 pairs).
const SHEET_MAX: usize = 96;

/// EMD/n of `query` to each of `pool`; returns (index, EMD/n) of the nearest.
fn nearest(query: &[[f32; 3]], pool: &[Vec<[f32; 3]>], emd: &AuctionParams) -> Result<(usize, f32)> {
    let n = query.len();
    let q: Vec<f32> = query.iter().flatten().copied().collect();
    let mut best = (0, f32::INFINITY);
    for (c, chunk) in pool.chunks(64).enumerate() {
        let rep: Vec<f32> = (0..chunk.len()).flat_map(|_| q.iter().copied()).collect();
        let other: Vec<f32> = chunk.iter().flat_map(|p| p.iter().flatten().copied()).collect();
        let a = Tensor::from_f32(&rep, &[chunk.len(), n, 3])?;
        let b = Tensor::from_f32(&other, &[chunk.len(), n, 3])?;
        let cost = logan_engine::no_grad(|| logan_engine::ops::emd::emd(&a, &b, emd))?.cost.to_vec_f32()?;
        for (i, v) in cost.iter().enumerate() {
            if v / (n as f32) < best.1 {
                best = (c * 64 + i, v / n as f32);
            }
        }
    }
    Ok(best)
}

/// The whole test split in both directions: outputs, contact sheets, retrieval check and
/// latent analysis, under `<out>` (default `<run>/translations`); with `upsample`, also the
/// dense clouds `<stem>_dense.ply` / `.png` of the run's upsampler.
pub fn translate_test_set(
    run_dir: &Path,
    out: &Path,
    retrieval: bool,
    emd: &AuctionParams,
    upsample: bool,
) -> Result<serde_json::Value> {
    let (ae, _) = load_ae(run_dir, None)?;
    let (gan, _) = load_gan(run_dir, None)?;
    let up = if upsample { Some(crate::stage_upsample::load_upsampler(run_dir, &ae)?.0) } else { None };
    let run = run::read_json(&run_dir.join("run.json"))?;
    let data = PathBuf::from(run.get("data").and_then(|d| d.as_str()).unwrap_or_default());
    let layout = PairLayout::open(&data)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    let mut report = serde_json::Map::new();
    let dim = ae.cfg.code_dim();
    for (from, to, to_b) in [(Domain::A, Domain::B, true), (Domain::B, Domain::A, false)] {
        let (src, dst) = (layout.name(from).to_string(), layout.name(to).to_string());
        let (clouds, used, _) = load_clouds(&layout.files(from, Split::Test)?, ae.cfg.points, false, &mut rng)?;
        let codes = encode_clouds(&ae, &clouds, 32)?;
        let moved = translate_codes(&gan, &codes, dim, to_b)?;
        let mut outputs = decode_codes(&ae, &moved, 32)?;
        for (c, y) in clouds.iter().zip(outputs.iter_mut()) {
            keep_flat(c, y);
        }
        // Ground truth for the pictures, read (and checked) before this direction writes anything.
        let gt = crate::stage_eval::gt_dir(&layout, to);
        let truths: Vec<Picture> =
            used.iter().map(|f| crate::render::truth_picture(&gt, &file_stem(f))).collect::<Result<_>>()?;
        let has_truth = truths.iter().any(|t| !matches!(t, Picture::Missing));
        let headers: &[&str] = if has_truth { &["input", "output", "ground truth"] } else { &["input", "output"] };
        let dir = out.join(format!("{src}-to-{dst}"));
        std::fs::create_dir_all(&dir).map_err(|e| Error::new(format!("{}: {e}", dir.display())))?;
        if let Some(up) = &up {
            let stems: Vec<String> = used.iter().map(|f| file_stem(f)).collect();
            crate::stage_upsample::write_dense(&ae, up, &moved, &clouds, &stems, &dir)?;
        }
        let targets = if retrieval {
            load_clouds(&layout.files(to, Split::Train)?, ae.cfg.points, false, &mut rng)?.0
        } else {
            Vec::new()
        };
        let target_names: Vec<String> = layout.files(to, Split::Train)?.iter().map(|p| file_stem(p)).collect();
        let mut cells = Vec::new();
        let mut shapes = Vec::new();
        for ((cloud, file), (y, truth)) in clouds.iter().zip(&used).zip(outputs.iter().zip(&truths)) {
            let stem = file_stem(file);
            write_ply(&dir.join(format!("{stem}.ply")), y)?;
            let mut pictures = vec![Picture::Cloud(cloud.clone(), CLOUD_INK), Picture::Cloud(y.clone(), CLOUD_INK)];
            if has_truth {
                pictures.push(truth.clone());
            }
            let cell = Cell { name: stem.clone(), pictures };
            grid_sheet(&single_style(headers), std::slice::from_ref(&cell))
                .save_png(&dir.join(format!("{stem}.png")))?;
            if cells.len() < SHEET_MAX {
                cells.push(cell);
            }
            let mut entry = json!({"file": stem});
            if retrieval && !targets.is_empty() {
                let (ni, ne) = nearest(cloud, &targets, emd)?;
                let (no, oe) = nearest(y, &targets, emd)?;
                entry["nearest_to_input"] = json!({"shape": target_names.get(ni), "emd_per_point": ne});
                entry["nearest_to_output"] = json!({"shape": target_names.get(no), "emd_per_point": oe});
            }
            shapes.push(entry);
        }
        let run_name = run_dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let shown = if used.len() > cells.len() { format!("the first {} of ", cells.len()) } else { String::new() };
        let title = format!("{src} → {dst}, test set, run {run_name}: {shown}{} shapes", used.len());
        let style = SheetStyle { title: &title, headers, per_row: if has_truth { 6 } else { 8 }, pic: 96, arrow: true };
        grid_sheet(&style, &cells).save_png(&dir.join("contact_sheet.png"))?;
        // Latent analysis: mean |T(z) - z| per code dimension over the test set.
        let n = codes.len() / dim;
        let mut change = vec![0f32; dim];
        for (a, b) in codes.chunks(dim).zip(moved.chunks(dim)) {
            for k in 0..dim {
                change[k] += (b[k] - a[k]).abs() / n.max(1) as f32;
            }
        }
        let mut order: Vec<usize> = (0..dim).collect();
        order.sort_by(|&x, &y| change[y].total_cmp(&change[x]));
        let bar_title = format!("{src} → {dst}: mean |T(z) − z| per code dimension over the test set");
        let labels =
            crate::render::BarLabels { title: &bar_title, x_label: "code dimension", y_label: "mean |T(z) − z|" };
        crate::render::bar_chart(&change, 64, &labels, &dir.join("latent_change.png"))?;
        let latent = json!({"mean_abs_change": change, "top64": &order[..64.min(dim)], "bottom64": &order[dim.saturating_sub(64)..]});
        run::write_json(&dir.join("latent_analysis.json"), &latent)?;
        eprintln!("{src} -> {dst}: {} test shapes translated into {}", used.len(), dir.display());
        report.insert(format!("{src}-to-{dst}"), json!({"shapes": shapes, "latent": latent}));
    }
    let v = serde_json::Value::Object(report);
    run::write_json(&out.join("translate_report.json"), &v)?;
    Ok(v)
}
