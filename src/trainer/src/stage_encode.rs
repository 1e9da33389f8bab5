//! `encode` and `reconstruct`: the frozen autoencoder applied to every shape.

use crate::checkpoint::{Checkpoint, Kind};
use crate::data::pairs::{load_clouds, Domain, PairLayout, Split};
use crate::error::{Error, Result};
use crate::model::autoencoder::Autoencoder;
use crate::render::{grid_sheet, Cell, Picture, SheetStyle, CLOUD_INK};
use crate::run::{self, CODES};
use crate::stage_ae::load_ae;
use logan_engine::ops::emd::AuctionParams;
use logan_engine::Tensor;
use rand::SeedableRng;
use serde_json::json;
use std::path::{Path, PathBuf};

/// The four sets of codes, named `<A>_train`, `<A>_test`, `<B>_train`, `<B>_test`.
pub struct CodeSets {
    pub a: String,
    pub b: String,
    pub sets: std::collections::BTreeMap<String, (Vec<f32>, Vec<String>)>,
    pub dim: usize,
}

impl CodeSets {
    pub fn get(&self, domain: Domain, split: Split) -> Result<(&[f32], &[String])> {
        let key = set_name(if domain == Domain::A { &self.a } else { &self.b }, split);
        let (c, f) = self.sets.get(&key).ok_or_else(|| Error::new(format!("codes file has no set '{key}'")))?;
        Ok((c, f))
    }
}

pub fn set_name(domain: &str, split: Split) -> String {
    format!("{domain}_{}", if split == Split::Train { "train" } else { "test" })
}

/// Encodes clouds in batches in inference mode; returns codes `[n, dim]` row-major.
pub fn encode_clouds(ae: &Autoencoder, clouds: &[Vec<[f32; 3]>], batch: usize) -> Result<Vec<f32>> {
    let n = ae.cfg.points;
    let mut out = Vec::with_capacity(clouds.len() * ae.cfg.code_dim());
    for chunk in clouds.chunks(batch.max(1)) {
        let data: Vec<f32> = chunk.iter().flat_map(|c| c.iter().flatten().copied()).collect();
        let x = Tensor::from_f32(&data, &[chunk.len(), n, 3])?;
        out.extend(ae.encode(&x)?.z.to_vec_f32()?);
    }
    Ok(out)
}

/// Decodes codes `[n, dim]` to clouds.
pub fn decode_codes(ae: &Autoencoder, codes: &[f32], batch: usize) -> Result<Vec<Vec<[f32; 3]>>> {
    let dim = ae.cfg.code_dim();
    let mut out = Vec::new();
    for chunk in codes.chunks(batch.max(1) * dim) {
        let z = Tensor::from_f32(chunk, &[chunk.len() / dim, dim])?;
        let y = logan_engine::no_grad(|| ae.decoder.forward(&z))?.to_vec_f32()?;
        out.extend(y.chunks(ae.cfg.points * 3).map(|c| c.chunks(3).map(|p| [p[0], p[1], p[2]]).collect()));
    }
    Ok(out)
}

/// `logan-gpu encode`: codes of every shape into `<run>/codes.safetensors`, and the test
/// reconstruction error (EMD/n and Chamfer per shape, averaged) into recon_metrics.json.
pub fn encode(run_dir: &Path, data: &Path, skip_bad: bool, emd: &AuctionParams) -> Result<serde_json::Value> {
    let (ae, _) = load_ae(run_dir, None)?;
    let layout = PairLayout::open(data)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let mut ck = Checkpoint::of_kind(Kind::Codes);
    ck.meta.insert("a".into(), layout.a.clone());
    ck.meta.insert("b".into(), layout.b.clone());
    let mut metrics = serde_json::Map::new();
    let batch = 32;
    // Every input is read (and checked) before the run is held and written.
    let mut sets = Vec::new();
    for d in [Domain::A, Domain::B] {
        for split in [Split::Train, Split::Test] {
            let files = layout.files(d, split)?;
            sets.push((d, split, load_clouds(&files, ae.cfg.points, skip_bad, &mut rng)?));
        }
    }
    let _held = run::lock(run_dir)?;
    for (d, split, (clouds, used, _)) in sets {
        let codes = encode_clouds(&ae, &clouds, batch)?;
        let name = set_name(layout.name(d), split);
        let names: Vec<String> = used.iter().map(|p| file_stem(p)).collect();
        ck.meta.insert(format!("files.{name}"), serde_json::to_string(&names).unwrap_or_default());
        ck.tensors.insert(name.clone(), (vec![clouds.len(), ae.cfg.code_dim()], codes));
        if split == Split::Test {
            let mut emds = Vec::new();
            let mut chamfers = Vec::new();
            for chunk in clouds.chunks(batch) {
                let flat: Vec<f32> = chunk.iter().flat_map(|c| c.iter().flatten().copied()).collect();
                let x = Tensor::from_f32(&flat, &[chunk.len(), ae.cfg.points, 3])?;
                let (e, c) = ae.eval_errors(&x, emd)?;
                emds.extend(e);
                chamfers.extend(c);
            }
            let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len().max(1) as f32;
            eprintln!(
                "{name}: reconstruction EMD/n {:.5}, Chamfer {:.6} over {} shapes",
                mean(&emds),
                mean(&chamfers),
                emds.len()
            );
            metrics.insert(
                name,
                json!({"emd_per_point_mean": mean(&emds), "chamfer_mean": mean(&chamfers),
                           "files": names, "emd_per_point": emds, "chamfer": chamfers}),
            );
        }
    }
    ck.save(&run_dir.join(CODES))?;
    let m = serde_json::Value::Object(metrics);
    run::write_json(&run_dir.join("recon_metrics.json"), &m)?;
    Ok(m)
}

/// Keeps a 2D input 2D on output: a decoded cloud gets the input's flat axis value back
/// (the decoder only approximates the zero third coordinate).
pub fn keep_flat(input: &[[f32; 3]], output: &mut [[f32; 3]]) {
    if crate::io::ply::is_flat_2d(input) {
        let z = input.iter().map(|p| p[2]).sum::<f32>() / input.len().max(1) as f32;
        output.iter_mut().for_each(|p| p[2] = z);
    }
}

pub fn file_stem(p: &Path) -> String {
    p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default()
}

pub fn load_codes(run_dir: &Path) -> Result<CodeSets> {
    let ck = Checkpoint::load_kind(&run_dir.join(CODES), Kind::Codes)?;
    let (a, b) = (ck.get("a")?.to_string(), ck.get("b")?.to_string());
    let mut sets = std::collections::BTreeMap::new();
    let mut dim = 0;
    for (name, (shape, data)) in &ck.tensors {
        let files: Vec<String> = serde_json::from_str(ck.get(&format!("files.{name}"))?).unwrap_or_default();
        dim = shape[1];
        sets.insert(name.clone(), (data.clone(), files));
    }
    Ok(CodeSets { a, b, sets, dim })
}

/// `logan-gpu reconstruct`: decoded PLYs from z and from each z_k alone, and a PNG grid
/// of input / z1..z4 / z for each shape (the paper's overcompleteness figure).
pub fn reconstruct(run_dir: &Path, inputs: &[PathBuf], out: &Path) -> Result<()> {
    let (ae, _) = load_ae(run_dir, None)?;
    std::fs::create_dir_all(out).map_err(|e| Error::new(format!("{}: {e}", out.display())))?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let (clouds, used, _) = load_clouds(inputs, ae.cfg.points, false, &mut rng)?;
    let mut cells = Vec::new();
    for (cloud, file) in clouds.iter().zip(&used) {
        let flat: Vec<f32> = cloud.iter().flatten().copied().collect();
        let x = Tensor::from_f32(&flat, &[1, ae.cfg.points, 3])?;
        let codes = ae.encode(&x)?;
        let inputs = logan_engine::no_grad(|| ae.decoder_inputs(&codes))?;
        let y = logan_engine::no_grad(|| ae.decoder.forward(&inputs))?.to_vec_f32()?;
        let stem = file_stem(file);
        let mut row = vec![Picture::Cloud(cloud.clone(), CLOUD_INK)];
        let names = ["z", "z1", "z2", "z3", "z4"];
        let mut decoded = Vec::new();
        for (k, c) in y.chunks(ae.cfg.points * 3).enumerate() {
            let mut pts: Vec<[f32; 3]> = c.chunks(3).map(|p| [p[0], p[1], p[2]]).collect();
            keep_flat(cloud, &mut pts);
            crate::io::ply::write_ply(&out.join(format!("{stem}_{}.ply", names[k])), &pts)?;
            decoded.push(Picture::Cloud(pts, CLOUD_INK));
        }
        // Grid order: input, z1..z4, z.
        row.extend(decoded.drain(1..));
        row.push(decoded.remove(0));
        cells.push(Cell { name: stem, pictures: row });
    }
    let run_name = run_dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let title = format!("run {run_name}: each shape decoded from each part code z_k alone and from the whole code z");
    let headers = ["input", "from z1", "from z2", "from z3", "from z4", "from z"];
    let style = SheetStyle { title: &title, headers: &headers, per_row: 2, pic: 128, arrow: true };
    let sheet = grid_sheet(&style, &cells);
    sheet.save_png(&out.join("reconstruction.png"))?;
    eprintln!("wrote {} reconstructions and reconstruction.png to {}", used.len(), out.display());
    Ok(())
}
