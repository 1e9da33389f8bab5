//! Furniture pairs (`chair-table`, `sofa-bed`) from Debian's Sweet Home 3D packages.
//!
//! `sweethome3d-furniture` ships five plugin catalogs (`/usr/share/sweethome3d/furniture/
//! *.sh3f`, zip archives holding `PluginFurnitureCatalog.properties` and OBJ models);
//! `sweethome3d` ships the default catalog inside `sweethome3d.jar`
//! (`com/eteks/sweethome3d/io/DefaultFurnitureCatalog.properties` and its OBJ models).
//! A catalog is a Java properties file (ISO-8859-1, `\uXXXX` escapes) with keys `id#N`,
//! `name#N`, `category#N` (a room: "Living room", "Bedroom", ...), `model#N` (a path inside
//! the same archive), optional `modelRotation#N` (9 numbers, row-major 3x3) and
//! `width#N`, `depth#N`, `height#N` (the size Sweet Home 3D scales the model to).
//! Categories are rooms, so the class comes from the English name.
//!
//! Each model: rotated by `modelRotation`, unused vertices dropped, scaled per axis to
//! width x height x depth as Sweet Home 3D shows it (Y stays up), normalised to a unit
//! bounding-box diagonal, then sampled area-uniformly. The split is deterministic by a hash
//! of the model id; sampling is seeded by `seed` and the id, so a model's points do not
//! depend on which other models were read.

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::fs;
use std::io::{Cursor, Read};
use std::path::{Path, PathBuf};
use std::process::Command;

use rand::SeedableRng;

use crate::data::pairs::fnv1a;
use crate::error::{Error, Result};
use crate::io::mesh::{
    apply_rotation, bounding_box, compact, normalize_unit_diagonal, parse_obj, sample_surface, Mesh,
};
use crate::io::ply::write_ply;
use crate::io::write_atomic;

/// The four furniture classes the pairs are built from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum FurnitureClass {
    Chair,
    Table,
    Sofa,
    Bed,
}

impl FurnitureClass {
    pub fn name(self) -> &'static str {
        match self {
            FurnitureClass::Chair => "chair",
            FurnitureClass::Table => "table",
            FurnitureClass::Sofa => "sofa",
            FurnitureClass::Bed => "bed",
        }
    }
}

impl fmt::Display for FurnitureClass {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The pairs built: (folder name, domain A, domain B).
pub const PAIRS: [(FurnitureClass, FurnitureClass); 2] =
    [(FurnitureClass::Chair, FurnitureClass::Table), (FurnitureClass::Sofa, FurnitureClass::Bed)];

/// Classifies a catalog entry by its (English) name. Categories are rooms, so they do not
/// help. A name that matches two classes ("sofa bed", "table and chairs") gives `None`.
pub fn classify(name: &str) -> Option<FurnitureClass> {
    let lower = name.to_lowercase();
    let words: Vec<&str> = lower.split(|c: char| !c.is_alphanumeric()).filter(|w| !w.is_empty()).collect();
    let any = |set: &[&str]| words.iter().any(|w| set.contains(w));
    let mut found = Vec::new();
    // Chairs: not baby high chairs (a tray on stilts).
    if any(&["chair", "chairs", "armchair", "armchairs", "stool", "stools"]) && !any(&["high", "baby"]) {
        found.push(FurnitureClass::Chair);
    }
    // Tables: not lamps or fans standing on one, not games played on one, not cabinets
    // called tables (bedside, changing, dressing).
    if any(&["table", "tables", "desk", "desks"])
        && !any(&[
            "lamp",
            "light",
            "fan",
            "tennis",
            "bat",
            "pool",
            "football",
            "bedside",
            "changing",
            "dressing",
            "tv",
            "television",
        ])
    {
        found.push(FurnitureClass::Table);
    }
    if any(&["sofa", "sofas", "couch", "couches", "settee", "loveseat"]) && !any(&["opened"]) {
        found.push(FurnitureClass::Sofa);
    }
    if any(&["bed", "beds", "crib"]) && !any(&["flower", "dog", "cat"]) {
        found.push(FurnitureClass::Bed);
    }
    match found.as_slice() {
        [c] => Some(*c),
        _ => None,
    }
}

/// Decodes a properties file: UTF-8 when it is valid UTF-8, else ISO-8859-1 (what Java's
/// properties format specifies and what these catalogs use).
pub fn decode_properties_bytes(bytes: &[u8]) -> String {
    match std::str::from_utf8(bytes) {
        Ok(s) => s.to_string(),
        Err(_) => bytes.iter().map(|&b| b as char).collect(),
    }
}

fn unescape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut it = s.chars().peekable();
    while let Some(c) = it.next() {
        if c != '\\' {
            out.push(c);
            continue;
        }
        match it.next() {
            Some('t') => out.push('\t'),
            Some('n') => out.push('\n'),
            Some('r') => out.push('\r'),
            Some('f') => out.push('\u{c}'),
            Some('u') => {
                let hex: String = (0..4).filter_map(|_| it.next_if(|c| c.is_ascii_hexdigit())).collect();
                match u32::from_str_radix(&hex, 16).ok().and_then(char::from_u32) {
                    Some(ch) if hex.len() == 4 => out.push(ch),
                    _ => {
                        out.push_str("\\u");
                        out.push_str(&hex);
                    }
                }
            }
            Some(other) => out.push(other),
            None => {}
        }
    }
    out
}

/// Parses Java properties text: `#`/`!` comments, `key=value`, `key: value`,
/// `key value`, backslash line continuation, `\uXXXX` and the other escapes. Later keys
/// win.
pub fn parse_properties(text: &str) -> BTreeMap<String, String> {
    let mut map = BTreeMap::new();
    let mut logical = String::new();
    for first in text.lines() {
        let line = first.trim_start();
        if logical.is_empty() && (line.is_empty() || line.starts_with('#') || line.starts_with('!')) {
            continue;
        }
        let trailing = line.chars().rev().take_while(|&c| c == '\\').count();
        if trailing % 2 == 1 {
            logical.push_str(&line[..line.len() - 1]);
            continue;
        }
        logical.push_str(line);
        let l = std::mem::take(&mut logical);
        // The key ends at the first unescaped '=', ':' or whitespace.
        let mut key_end = l.len();
        let mut esc = false;
        for (i, c) in l.char_indices() {
            if esc {
                esc = false;
                continue;
            }
            if c == '\\' {
                esc = true;
            } else if c == '=' || c == ':' || c.is_whitespace() {
                key_end = i;
                break;
            }
        }
        let key = unescape(&l[..key_end]);
        let mut rest = l[key_end..].trim_start();
        if let Some(r) = rest.strip_prefix(['=', ':']) {
            rest = r.trim_start();
        }
        map.insert(key, unescape(rest));
    }
    if !logical.is_empty() {
        let l = logical;
        let (k, v) = l.split_once('=').unwrap_or((&l, ""));
        map.insert(unescape(k.trim()), unescape(v.trim()));
    }
    map
}

/// One piece of furniture in a catalog.
#[derive(Debug, Clone, PartialEq)]
pub struct CatalogEntry {
    /// The `N` of `id#N`.
    pub index: u32,
    pub id: String,
    pub name: String,
    pub category: String,
    pub creator: String,
    /// The model path as written (`/scopia/bed1/bed1.obj`).
    pub model: String,
    pub model_rotation: Option<[[f32; 3]; 3]>,
    /// width (x), height (y), depth (z) in cm, when all three are given and positive.
    pub size: Option<[f32; 3]>,
}

/// A model left out, and why.
#[derive(Debug, Clone, PartialEq)]
pub struct Skipped {
    pub id: String,
    pub reason: String,
}

/// Parses `modelRotation`: 9 finite numbers, row-major.
pub fn parse_rotation(s: &str) -> Result<[[f32; 3]; 3]> {
    let v: Vec<f32> = s
        .split_whitespace()
        .map(|t| t.parse::<f32>().map_err(|_| Error::new(format!("modelRotation: '{t}' is not a number"))))
        .collect::<Result<_>>()?;
    if v.len() != 9 || !v.iter().all(|x| x.is_finite()) {
        return Err(Error::new(format!("modelRotation: want 9 finite numbers, got '{s}'")));
    }
    Ok([[v[0], v[1], v[2]], [v[3], v[4], v[5]], [v[6], v[7], v[8]]])
}

/// The pieces of a parsed catalog, in index order. Entries without a name or model, or
/// with a malformed rotation, are returned as skipped. `catalog` names the catalog in ids
/// made up for entries that have none.
pub fn catalog_entries(props: &BTreeMap<String, String>, catalog: &str) -> (Vec<CatalogEntry>, Vec<Skipped>) {
    let mut idx: Vec<u32> = props
        .keys()
        .filter_map(|k| {
            let (head, n) = k.rsplit_once('#')?;
            if matches!(head, "id" | "name" | "model") {
                n.parse().ok()
            } else {
                None
            }
        })
        .collect();
    idx.sort_unstable();
    idx.dedup();
    let mut entries = Vec::new();
    let mut skipped = Vec::new();
    for n in idx {
        let get = |k: &str| props.get(&format!("{k}#{n}")).cloned().unwrap_or_default();
        let id = match get("id") {
            s if s.is_empty() => format!("{catalog}#{n}"),
            s => s,
        };
        let (name, model) = (get("name"), get("model"));
        if name.is_empty() || model.is_empty() {
            skipped.push(Skipped { id, reason: format!("entry {n} has no name or no model") });
            continue;
        }
        let model_rotation = match props.get(&format!("modelRotation#{n}")) {
            None => None,
            Some(s) => match parse_rotation(s) {
                Ok(m) => Some(m),
                Err(e) => {
                    skipped.push(Skipped { id, reason: e.to_string() });
                    continue;
                }
            },
        };
        let num = |k: &str| get(k).trim().parse::<f32>().ok().filter(|v| v.is_finite() && *v > 0.0);
        let size = match (num("width"), num("height"), num("depth")) {
            (Some(w), Some(h), Some(d)) => Some([w, h, d]),
            _ => None,
        };
        entries.push(CatalogEntry {
            index: n,
            id,
            name,
            category: get("category"),
            creator: get("creator"),
            model,
            model_rotation,
            size,
        });
    }
    (entries, skipped)
}

/// What `build_furniture` did.
#[derive(Debug, Clone, Default)]
pub struct Report {
    /// The catalogs read: `archive!entry`.
    pub catalogs: Vec<String>,
    /// Catalog entries seen in all.
    pub entries: usize,
    /// Entries per class found by name (before reading models).
    pub found: BTreeMap<FurnitureClass, usize>,
    /// Models written per class: [train, test].
    pub written: BTreeMap<FurnitureClass, [usize; 2]>,
    /// Models left out (unreadable, duplicate, zero area, unsupported format...).
    pub skipped: Vec<Skipped>,
    /// The pair folders written.
    pub pairs: Vec<PathBuf>,
}

impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} catalogs, {} entries;", self.catalogs.len(), self.entries)?;
        for (c, [tr, te]) in &self.written {
            let found = self.found.get(c).copied().unwrap_or(0);
            write!(f, " {c}: {found} found, {tr} train + {te} test;")?;
        }
        write!(f, " {} skipped", self.skipped.len())
    }
}

fn run(cmd: &mut Command, what: &str) -> Result<()> {
    let out = cmd.output().map_err(|e| Error::new(format!("cannot run {what}: {e}")))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let last = err.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("").trim().to_string();
        let hint = if what.starts_with("apt-get") { " (run apt-get update first?)" } else { "" };
        return Err(Error::new(format!("{what} failed ({}): {last}{hint}", out.status)));
    }
    Ok(())
}

/// Downloads (unless already there) and extracts the two packages into `work_dir`.
/// Returns the extraction folder.
pub fn fetch_packages(work_dir: &Path) -> Result<PathBuf> {
    fs::create_dir_all(work_dir).map_err(|e| Error::new(format!("{}: cannot create: {e}", work_dir.display())))?;
    let debs = |dir: &Path| -> Result<Vec<PathBuf>> {
        let mut v: Vec<PathBuf> = fs::read_dir(dir)
            .map_err(|e| Error::new(format!("{}: {e}", dir.display())))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                let n = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                n.starts_with("sweethome3d") && n.ends_with(".deb")
            })
            .collect();
        v.sort();
        Ok(v)
    };
    let have = debs(work_dir)?;
    let has = |pkg: &str| {
        have.iter().any(|p| p.file_name().map(|n| n.to_string_lossy().starts_with(&format!("{pkg}_"))).unwrap_or(false))
    };
    if !(has("sweethome3d") && has("sweethome3d-furniture")) {
        run(
            Command::new("apt-get").args(["download", "sweethome3d-furniture", "sweethome3d"]).current_dir(work_dir),
            "apt-get download sweethome3d-furniture sweethome3d",
        )?;
    }
    let extracted = work_dir.join("extracted");
    fs::create_dir_all(&extracted).map_err(|e| Error::new(format!("{}: cannot create: {e}", extracted.display())))?;
    for deb in debs(work_dir)? {
        run(Command::new("dpkg-deb").arg("-x").arg(&deb).arg(&extracted), &format!("dpkg-deb -x {}", deb.display()))?;
    }
    Ok(extracted)
}

fn find_archives(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    let rd = fs::read_dir(dir).map_err(|e| Error::new(format!("{}: {e}", dir.display())))?;
    let mut ents: Vec<PathBuf> = rd.filter_map(|e| e.ok().map(|e| e.path())).collect();
    ents.sort();
    for p in ents {
        let meta = match fs::symlink_metadata(&p) {
            Ok(m) => m,
            Err(_) => continue,
        };
        if meta.is_dir() {
            find_archives(&p, out)?;
        } else if meta.is_file() {
            let ext = p.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
            if matches!(ext.as_str(), "sh3f" | "jar" | "zip") {
                out.push(p);
            }
        }
    }
    Ok(())
}

/// True for `.../XxxFurnitureCatalog.properties` (not a translation like `_fr`).
fn is_catalog_name(entry: &str) -> bool {
    let base = entry.rsplit('/').next().unwrap_or(entry);
    base.ends_with("FurnitureCatalog.properties")
}

type Zip = zip::ZipArchive<fs::File>;

fn zip_read(z: &mut Zip, name: &str, what: &str) -> Result<Vec<u8>> {
    let mut f = z.by_name(name).map_err(|e| Error::new(format!("{what}: no entry '{name}': {e}")))?;
    let mut buf = Vec::with_capacity(f.size().min(1 << 30) as usize);
    f.read_to_end(&mut buf).map_err(|e| Error::new(format!("{what}: cannot read '{name}': {e}")))?;
    Ok(buf)
}

/// Resolves a catalog model path to an entry name inside the archive.
fn resolve_model(model: &str, catalog_entry: &str) -> Option<String> {
    let m = match model.find("!/") {
        Some(i) => &model[i + 2..],
        None => model,
    };
    if m.contains("://") {
        return None;
    }
    if let Some(abs) = m.strip_prefix('/') {
        return Some(abs.to_string());
    }
    let dir = catalog_entry.rsplit_once('/').map(|(d, _)| d).unwrap_or("");
    Some(if dir.is_empty() { m.to_string() } else { format!("{dir}/{m}") })
}

/// Reads an OBJ model (or the first OBJ in a nested .zip model) from an archive.
fn load_model(z: &mut Zip, entry: &str, what: &str) -> Result<Mesh> {
    let lower = entry.to_ascii_lowercase();
    let bytes = zip_read(z, entry, what)?;
    let name = format!("{what}!{entry}");
    if lower.ends_with(".obj") {
        return parse_obj(Cursor::new(bytes), &name);
    }
    if lower.ends_with(".zip") {
        let mut inner = zip::ZipArchive::new(Cursor::new(bytes))
            .map_err(|e| Error::new(format!("{name}: not a zip archive: {e}")))?;
        let obj = inner
            .file_names()
            .filter_map(|n| n.ok().map(|n| n.into_owned()))
            .filter(|n| n.to_ascii_lowercase().ends_with(".obj"))
            .min()
            .ok_or_else(|| Error::new(format!("{name}: no .obj inside")))?;
        let mut f = inner.by_name(&obj).map_err(|e| Error::new(format!("{name}!{obj}: {e}")))?;
        let mut b = Vec::new();
        f.read_to_end(&mut b).map_err(|e| Error::new(format!("{name}!{obj}: {e}")))?;
        return parse_obj(Cursor::new(b), &format!("{name}!{obj}"));
    }
    let ext = lower.rsplit('.').next().unwrap_or("");
    Err(Error::new(format!("{name}: unsupported model format '.{ext}' (only OBJ is read)")))
}

/// Rotation, unused vertices dropped, per-axis scale to the catalog size, unit diagonal.
pub fn prepare_mesh(mesh: &mut Mesh, rotation: Option<[[f32; 3]; 3]>, size: Option<[f32; 3]>) -> Result<()> {
    if let Some(m) = rotation {
        apply_rotation(mesh, m);
    }
    compact(mesh);
    let (lo, hi) = bounding_box(&mesh.vertices).ok_or_else(|| Error::new("mesh has no used vertices"))?;
    if let Some(s) = size {
        let ext = [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]];
        let diag = (ext[0].powi(2) + ext[1].powi(2) + ext[2].powi(2)).sqrt();
        let k: Vec<f32> =
            (0..3).map(|a| if ext[a] > 1e-6 * diag && ext[a] > 0.0 { s[a] / ext[a] } else { 1.0 }).collect();
        for v in mesh.vertices.iter_mut() {
            for a in 0..3 {
                v[a] *= k[a];
            }
        }
    }
    normalize_unit_diagonal(&mut mesh.vertices);
    Ok(())
}

/// A file name from a model id: `Scopia#bed1` -> `Scopia_bed1`.
pub fn file_stem(id: &str) -> String {
    id.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '.' { c } else { '_' }).collect()
}

/// Deterministic split: sorted by FNV-1a of the id, the first round(fraction x n) are test
/// (at least 1 when fraction > 0 and n >= 2, always at least one train shape).
pub fn split_test(ids: &[&str], test_fraction: f32) -> Vec<bool> {
    let n = ids.len();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by_key(|&i| (fnv1a(ids[i].as_bytes()), ids[i]));
    let mut k = (test_fraction as f64 * n as f64).round() as usize;
    if test_fraction > 0.0 && n >= 2 {
        k = k.max(1);
    }
    k = k.min(n.saturating_sub(1));
    let mut test = vec![false; n];
    for &i in order.iter().take(k) {
        test[i] = true;
    }
    test
}

struct Shape {
    id: String,
    name: String,
    catalog: String,
    creator: String,
    class: FurnitureClass,
    points: Vec<[f32; 3]>,
    dense: Option<Vec<[f32; 3]>>,
}

fn clear_ply(dir: &Path) -> Result<()> {
    if let Ok(rd) = fs::read_dir(dir) {
        for e in rd.flatten() {
            let p = e.path();
            if p.extension().map(|x| x.eq_ignore_ascii_case("ply")).unwrap_or(false) && p.is_file() {
                fs::remove_file(&p)
                    .map_err(|er| Error::new(format!("{}: cannot remove old file: {er}", p.display())))?;
            }
        }
    }
    Ok(())
}

/// Builds `chair-table` and `sofa-bed` under `out_root` (and `chair-table-dense`,
/// `sofa-bed-dense` with `dense_points` per shape when asked) from the Sweet Home 3D
/// packages, downloaded with `apt-get download` and extracted into `work_dir`. Old
/// `.ply` files in the target folders are removed first. Also writes
/// `out_root/furniture-sources.tsv` (file, class, split, id, name, catalog, creator),
/// for attribution: the models are CC-BY / CC0 / GPL.
pub fn build_furniture(
    out_root: &Path,
    work_dir: &Path,
    points: usize,
    dense_points: Option<usize>,
    test_fraction: f32,
    seed: u64,
) -> Result<Report> {
    if points == 0 || dense_points == Some(0) {
        return Err(Error::new("build_furniture: the point counts must be positive"));
    }
    if !(0.0..1.0).contains(&test_fraction) {
        return Err(Error::new(format!("build_furniture: test fraction {test_fraction} is not in [0, 1)")));
    }
    let extracted = fetch_packages(work_dir)?;
    build_furniture_from(&extracted, out_root, points, dense_points, test_fraction, seed)
}

/// `build_furniture` on an already extracted tree (or any folder holding catalog
/// archives: `.sh3f`, `.jar`, `.zip`).
pub fn build_furniture_from(
    extracted: &Path,
    out_root: &Path,
    points: usize,
    dense_points: Option<usize>,
    test_fraction: f32,
    seed: u64,
) -> Result<Report> {
    let mut archives = Vec::new();
    find_archives(extracted, &mut archives)?;
    let mut report = Report::default();
    let mut shapes: Vec<Shape> = Vec::new();
    let mut seen_ids: HashMap<String, String> = HashMap::new();
    let mut seen_models: HashMap<(PathBuf, String, String), String> = HashMap::new();
    for arch in &archives {
        let file = match fs::File::open(arch) {
            Ok(f) => f,
            Err(e) => {
                eprintln!("warning: {}: cannot open: {e}", arch.display());
                continue;
            }
        };
        // Not every .jar/.zip is a zip archive we care about; unreadable ones are passed over.
        let Ok(mut z) = zip::ZipArchive::new(file) else {
            continue;
        };
        let cats: Vec<String> =
            z.file_names().filter_map(|n| n.ok().map(|n| n.into_owned())).filter(|n| is_catalog_name(n)).collect();
        for cat in cats {
            let what = arch.display().to_string();
            let text = match zip_read(&mut z, &cat, &what) {
                Ok(b) => decode_properties_bytes(&b),
                Err(e) => {
                    eprintln!("warning: {e}");
                    continue;
                }
            };
            let arch_name = arch.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            report.catalogs.push(format!("{}!{cat}", arch.display()));
            let props = parse_properties(&text);
            let (entries, bad) = catalog_entries(&props, &arch_name);
            report.entries += entries.len() + bad.len();
            report.skipped.extend(bad);
            for e in entries {
                let Some(class) = classify(&e.name) else {
                    continue;
                };
                *report.found.entry(class).or_default() += 1;
                let mut skip = |reason: String| {
                    eprintln!("warning: skipping {} ({}): {reason}", e.id, e.name);
                    report.skipped.push(Skipped { id: e.id.clone(), reason });
                };
                if let Some(first) = seen_ids.get(&e.id) {
                    skip(format!("duplicate id (first in {first})"));
                    continue;
                }
                let Some(entry) = resolve_model(&e.model, &cat) else {
                    skip(format!("model '{}' is not inside the catalog archive", e.model));
                    continue;
                };
                let key = (arch.clone(), entry.clone(), format!("{:?}", e.model_rotation));
                if let Some(first) = seen_models.get(&key) {
                    skip(format!("same model as {first}"));
                    continue;
                }
                let mut mesh = match load_model(&mut z, &entry, &what) {
                    Ok(m) => m,
                    Err(er) => {
                        skip(er.to_string());
                        continue;
                    }
                };
                if let Err(er) = prepare_mesh(&mut mesh, e.model_rotation, e.size) {
                    skip(er.to_string());
                    continue;
                }
                let h = fnv1a(e.id.as_bytes());
                let mut rng = rand::rngs::StdRng::seed_from_u64(seed ^ h);
                let pts = match sample_surface(&mesh, points, &mut rng) {
                    Ok(p) => p,
                    Err(er) => {
                        skip(er.to_string());
                        continue;
                    }
                };
                let dense = match dense_points {
                    None => None,
                    Some(nd) => {
                        let mut rng = rand::rngs::StdRng::seed_from_u64(seed ^ h.rotate_left(17) ^ 0x9e37_79b9);
                        match sample_surface(&mesh, nd, &mut rng) {
                            Ok(p) => Some(p),
                            Err(er) => {
                                skip(er.to_string());
                                continue;
                            }
                        }
                    }
                };
                seen_ids.insert(e.id.clone(), arch_name.clone());
                seen_models.insert(key, e.id.clone());
                shapes.push(Shape {
                    id: e.id.clone(),
                    name: e.name.clone(),
                    catalog: arch_name.clone(),
                    creator: e.creator.clone(),
                    class,
                    points: pts,
                    dense,
                });
            }
        }
    }
    if report.catalogs.is_empty() {
        return Err(Error::new(format!(
            "{}: no furniture catalog (*FurnitureCatalog.properties in a .sh3f/.jar/.zip) found",
            extracted.display()
        )));
    }
    if shapes.is_empty() {
        return Err(Error::new(format!(
            "{}: no chair, table, sofa or bed model could be read ({} skipped)",
            extracted.display(),
            report.skipped.len()
        )));
    }

    fs::create_dir_all(out_root).map_err(|e| Error::new(format!("{}: cannot create: {e}", out_root.display())))?;
    let mut tsv = String::from("file\tclass\tsplit\tid\tname\tcatalog\tcreator\n");
    let mut stems: HashMap<String, usize> = HashMap::new();
    for (ca, cb) in PAIRS {
        let pair = format!("{ca}-{cb}");
        let mut trees = vec![(out_root.join(&pair), false)];
        if dense_points.is_some() {
            trees.push((out_root.join(format!("{pair}-dense")), true));
        }
        for (root, _) in &trees {
            for c in [ca, cb] {
                for s in ["train", "test"] {
                    let d = root.join(format!("{c}_{s}"));
                    fs::create_dir_all(&d).map_err(|e| Error::new(format!("{}: cannot create: {e}", d.display())))?;
                    clear_ply(&d)?;
                }
            }
        }
        for c in [ca, cb] {
            let idx: Vec<usize> = (0..shapes.len()).filter(|&i| shapes[i].class == c).collect();
            let ids: Vec<&str> = idx.iter().map(|&i| shapes[i].id.as_str()).collect();
            let test = split_test(&ids, test_fraction);
            let counts = report.written.entry(c).or_insert([0, 0]);
            for (k, &i) in idx.iter().enumerate() {
                let sh = &shapes[i];
                let split = if test[k] { "test" } else { "train" };
                let mut stem = file_stem(&sh.id);
                let n = stems.entry(stem.clone()).or_insert(0);
                *n += 1;
                if *n > 1 {
                    stem = format!("{stem}_{:08x}", fnv1a(sh.id.as_bytes()) as u32);
                }
                let rel = format!("{c}_{split}/{stem}.ply");
                for (root, dense) in &trees {
                    let cloud = if *dense { sh.dense.as_ref().unwrap_or(&sh.points) } else { &sh.points };
                    write_ply(&root.join(&rel), cloud)?;
                }
                counts[test[k] as usize] += 1;
                let clean = |s: &str| s.replace(['\t', '\n', '\r'], " ");
                tsv.push_str(&format!(
                    "{pair}/{rel}\t{c}\t{split}\t{}\t{}\t{}\t{}\n",
                    clean(&sh.id),
                    clean(&sh.name),
                    clean(&sh.catalog),
                    clean(&sh.creator)
                ));
            }
        }
        for (root, _) in trees {
            report.pairs.push(root);
        }
    }
    write_atomic(&out_root.join("furniture-sources.tsv"), tsv.as_bytes())?;
    Ok(report)
}
