//! Step 4: content and style pairs, split into train and test by design group, written
//! in the release's pair layout.

use super::{info, render_glyph, sample_glyph, Face, GlyphMask, GLYPH_SIZE};
use crate::error::{Context, Error, Result};
use ab_glyph::FontVec;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use std::collections::{BTreeMap, HashSet};
use std::fs;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The domain pair to build.
#[derive(Clone, Debug, PartialEq)]
pub enum PairKind {
    /// Letter A vs letter B, both from every face; ground truth written for the test sets.
    Content(char, char),
    /// Faces split at the median stroke width; each face gives these letters.
    ThinThick(Vec<char>),
    /// Upright vs slanted letter I; each face gives these letters.
    RegularItalic(Vec<char>),
    /// Wide vs narrow letters (width / height ratio split at the median).
    WideNarrow(Vec<char>),
}

impl PairKind {
    /// Parses "G-R" (two capital letters), "Thin-Thick", "Regular-Italic", "Wide-Narrow"
    /// (any case). `letters` (e.g. "ABC"; empty = all A-Z) applies to style pairs.
    pub fn parse(pair: &str, letters: &str) -> Result<PairKind> {
        let parts: Vec<&str> = pair.split('-').collect();
        if parts.len() != 2 {
            return Err(Error::new(format!(
                "pair {pair:?}: expected A-B (two letters) or Thin-Thick, Regular-Italic, Wide-Narrow"
            )));
        }
        let mut ls: Vec<char> = letters.chars().filter(|c| !c.is_whitespace() && *c != ',').collect();
        if ls.is_empty() {
            ls = ('A'..='Z').collect();
        }
        for c in &ls {
            if !c.is_ascii_uppercase() {
                return Err(Error::new(format!("letters {letters:?}: {c:?} is not a capital A-Z")));
            }
        }
        let one = |s: &str| {
            let mut it = s.chars();
            match (it.next(), it.next()) {
                (Some(c), None) if c.is_ascii_uppercase() => Some(c),
                _ => None,
            }
        };
        if let (Some(a), Some(b)) = (one(parts[0]), one(parts[1])) {
            if a == b {
                return Err(Error::new(format!("pair {pair:?}: the two letters must differ")));
            }
            return Ok(PairKind::Content(a, b));
        }
        match (parts[0].to_lowercase().as_str(), parts[1].to_lowercase().as_str()) {
            ("thin", "thick") => Ok(PairKind::ThinThick(ls)),
            ("regular", "italic") => Ok(PairKind::RegularItalic(ls)),
            ("wide", "narrow") => Ok(PairKind::WideNarrow(ls)),
            _ => Err(Error::new(format!(
                "pair {pair:?}: expected two capital letters (e.g. G-R) or Thin-Thick, Regular-Italic, Wide-Narrow"
            ))),
        }
    }

    /// The two domain names, e.g. ("G", "R") or ("Thin", "Thick").
    pub fn names(&self) -> (String, String) {
        match self {
            PairKind::Content(a, b) => (a.to_string(), b.to_string()),
            PairKind::ThinThick(_) => ("Thin".into(), "Thick".into()),
            PairKind::RegularItalic(_) => ("Regular".into(), "Italic".into()),
            PairKind::WideNarrow(_) => ("Wide".into(), "Narrow".into()),
        }
    }
}

/// Thresholds of the style splits.
pub mod style {
    /// Faces between these quantiles of the statistic are dropped (the gap in the middle).
    pub const GAP_LO: f32 = 0.4;
    pub const GAP_HI: f32 = 0.6;
    /// Regular: |slant of I| at most this many degrees.
    pub const REGULAR_MAX_DEG: f32 = 1.5;
    /// Italic: slant of I (leaning right) between these.
    pub const ITALIC_MIN_DEG: f32 = 6.0;
    pub const ITALIC_MAX_DEG: f32 = 30.0;
}

/// What [`build_pair`] wrote.
#[derive(Clone, Debug, Default)]
pub struct Report {
    pub pair_dir: PathBuf,
    /// Files per sub-folder, e.g. ("G_train", 300).
    pub counts: Vec<(String, usize)>,
    pub faces_used: usize,
    pub groups_train: usize,
    pub groups_test: usize,
    pub bytes: u64,
    pub seconds: f64,
    /// Faces or letters skipped, with the reason.
    pub skipped: Vec<String>,
}

impl std::fmt::Display for Report {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let c: Vec<String> = self.counts.iter().map(|(k, n)| format!("{k} {n}")).collect();
        write!(
            f,
            "{}: {}; {} faces, {} train / {} test split groups, {:.2} MB, {:.1} s, {} skipped",
            self.pair_dir.display(),
            c.join(", "),
            self.faces_used,
            self.groups_train,
            self.groups_test,
            self.bytes as f64 / 1e6,
            self.seconds,
            self.skipped.len()
        )
    }
}

fn fnv(seed: u64, parts: &[&str]) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325 ^ seed.wrapping_mul(0x9E3779B97F4A7C15);
    for p in parts {
        for b in p.bytes().chain(std::iter::once(0xff)) {
            h ^= b as u64;
            h = h.wrapping_mul(0x100000001b3);
        }
    }
    h
}

/// Picks at most `max` faces spread over as many split groups as possible: groups in a
/// seeded random order, one face from each in turn (faces within a group also shuffled).
/// Deterministic from `seed`; the result is sorted like the input.
pub fn select_faces(faces: &[Face], max: usize, seed: u64) -> Vec<Face> {
    if faces.len() <= max {
        return faces.to_vec();
    }
    let mut groups: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for (i, f) in faces.iter().enumerate() {
        groups.entry(f.group).or_default().push(i);
    }
    let mut rng = StdRng::seed_from_u64(fnv(seed, &["select"]));
    let mut lists: Vec<Vec<usize>> = groups.into_values().collect();
    lists.shuffle(&mut rng);
    for l in lists.iter_mut() {
        l.shuffle(&mut rng);
    }
    let mut chosen = Vec::new();
    let mut round = 0;
    while chosen.len() < max {
        let mut any = false;
        for l in &lists {
            if let Some(&i) = l.get(round) {
                any = true;
                chosen.push(i);
                if chosen.len() == max {
                    break;
                }
            }
        }
        if !any {
            break;
        }
        round += 1;
    }
    chosen.sort();
    chosen.into_iter().map(|i| faces[i].clone()).collect()
}

/// Splits split groups into test (about `test_fraction` of the faces) and train, from a
/// seeded random order of the groups. Returns the set of test groups.
fn split_groups(faces: &[&Face], test_fraction: f32, seed: u64) -> HashSet<usize> {
    let mut sizes: BTreeMap<usize, usize> = BTreeMap::new();
    for f in faces {
        *sizes.entry(f.group).or_default() += 1;
    }
    let mut order: Vec<(usize, usize)> = sizes.into_iter().collect();
    let mut rng = StdRng::seed_from_u64(fnv(seed, &["split"]));
    order.shuffle(&mut rng);
    let target = (faces.len() as f32 * test_fraction.clamp(0.0, 1.0)).round() as usize;
    let mut test = HashSet::new();
    let mut n = 0;
    for &(g, k) in &order {
        if n + k <= target {
            test.insert(g);
            n += k;
        }
    }
    // Every group larger than the target: still hold out the smallest one (if it leaves a
    // training set).
    if test.is_empty() && test_fraction > 0.0 && order.len() > 1 {
        if let Some(&(g, _)) = order.iter().min_by_key(|(_, k)| *k) {
            test.insert(g);
        }
    }
    test
}

/// Quantile of a sorted-able list (linear interpolation).
fn quantile(v: &[f32], q: f32) -> f32 {
    let mut s: Vec<f32> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return 0.0;
    }
    s.sort_by(|a, b| a.total_cmp(b));
    let pos = q.clamp(0.0, 1.0) * (s.len() - 1) as f32;
    let (i, t) = (pos.floor() as usize, pos.fract());
    if i + 1 < s.len() {
        s[i] * (1.0 - t) + s[i + 1] * t
    } else {
        s[i]
    }
}

/// Writes one domain pair in the release layout under `out_root`:
/// `<A>-<B>/<A>_train, <A>_test, <B>_train, <B>_test` (one binary PLY of `points` points per
/// shape), plus for content pairs `gt_<B>_test/<name>.ply` (for each test shape of A, the
/// same face's B) and `gt_<A>_test`, and `manifest.tsv` (face, family, group, split, side,
/// statistics). Files are named by the face's PostScript name (style pairs add `_<letter>`).
/// Train and test never share a split group (family or look-alike set); the split and every
/// sample are deterministic from `seed`. The pair folder is built beside its final place and
/// then swapped in, so a failed build leaves the old one.
pub fn build_pair(faces: &[Face], kind: &PairKind, opts: &PairOptions) -> Result<Report> {
    let (a, b) = classify(faces, kind);
    build_pair_sides(&a, &b, kind, opts)
}

/// Where and how [`build_pair`] and [`build_pair_sides`] write a pair.
#[derive(Debug, Clone, Copy)]
pub struct PairOptions<'a> {
    /// The pair folder `<A>-<B>` is made in here.
    pub out_root: &'a Path,
    /// Points per shape.
    pub points: usize,
    /// About this share of the faces goes to test (whole split groups at a time).
    pub test_fraction: f32,
    /// Seeds the split and every sample.
    pub seed: u64,
}

/// The two sides of a pair: for content pairs every face on both; for style pairs the
/// faces below / above the statistic's 40 % / 60 % quantiles (the middle is dropped), or
/// upright / slanted letter I (see [`style`]). Side A is Thin, Regular or Wide.
pub fn classify(faces: &[Face], kind: &PairKind) -> (Vec<Face>, Vec<Face>) {
    let (mut side_a, mut side_b) = (Vec::new(), Vec::new());
    match kind {
        PairKind::Content(_, _) => {
            side_a = faces.to_vec();
            side_b = faces.to_vec();
        }
        PairKind::ThinThick(_) | PairKind::WideNarrow(_) => {
            let stat = |f: &Face| match kind {
                PairKind::ThinThick(_) => f.stats.stroke,
                _ => f.stats.width_ratio,
            };
            let v: Vec<f32> = faces.iter().map(stat).collect();
            let (lo, hi) = (quantile(&v, style::GAP_LO), quantile(&v, style::GAP_HI));
            for f in faces {
                let x = stat(f);
                // Thin (low stroke) is A; Wide (high ratio) is A.
                let (is_a, is_b) = match kind {
                    PairKind::ThinThick(_) => (x < lo, x > hi),
                    _ => (x > hi, x < lo),
                };
                if is_a {
                    side_a.push(f.clone());
                } else if is_b {
                    side_b.push(f.clone());
                }
            }
        }
        PairKind::RegularItalic(_) => {
            for f in faces {
                let s = f.stats.slant_deg;
                if s.abs() <= style::REGULAR_MAX_DEG {
                    side_a.push(f.clone());
                } else if (style::ITALIC_MIN_DEG..=style::ITALIC_MAX_DEG).contains(&s) {
                    side_b.push(f.clone());
                }
            }
        }
    }
    (side_a, side_b)
}

/// [`build_pair`] with the sides already chosen (e.g. by [`classify`], then
/// [`select_faces`] on each side). For content pairs the faces of `side_a` are used for
/// both letters and `side_b` is ignored.
pub fn build_pair_sides(side_a: &[Face], side_b: &[Face], kind: &PairKind, opts: &PairOptions) -> Result<Report> {
    let PairOptions { out_root, points, test_fraction, seed } = *opts;
    let t0 = Instant::now();
    if points == 0 {
        return Err(Error::new("build_pair: points must be at least 1"));
    }
    let (na, nb) = kind.names();
    let pair_name = format!("{na}-{nb}");
    let side_b = if let PairKind::Content(..) = kind { side_a } else { side_b };
    let letters: Vec<char> = match kind {
        PairKind::Content(..) => Vec::new(),
        PairKind::ThinThick(l) | PairKind::RegularItalic(l) | PairKind::WideNarrow(l) => l.clone(),
    };
    let key = |f: &Face| (f.path.clone(), f.index);
    let keys_a: HashSet<(PathBuf, u32)> = side_a.iter().map(key).collect();
    let keys_b: HashSet<(PathBuf, u32)> = side_b.iter().map(key).collect();
    let mut all: Vec<&Face> = side_a.iter().chain(side_b.iter()).collect();
    all.sort_by(|a, b| (&a.path, a.index).cmp(&(&b.path, b.index)));
    all.dedup_by(|a, b| a.path == b.path && a.index == b.index);
    if side_a.is_empty() || side_b.is_empty() {
        return Err(Error::new(
            format!("pair {pair_name}: a side has no faces ({} / {})", side_a.len(), side_b.len(),),
        ));
    }
    let test_groups = split_groups(&all, test_fraction, seed);

    // Build in a fresh folder beside the final one.
    fs::create_dir_all(out_root).ctx(out_root.display())?;
    let staging = out_root.join(format!(".{pair_name}.building{}", std::process::id()));
    let _ = fs::remove_dir_all(&staging);
    let built = (|| -> Result<Report> {
        let pair_dir = make_layout(&staging, &na, &nb)?;
        if let PairKind::Content(..) = kind {
            for d in [&na, &nb] {
                let g = pair_dir.join(format!("gt_{d}_test"));
                fs::create_dir_all(&g).ctx(g.display())?;
            }
        }
        let mut rep = Report::default();
        let mut counts: BTreeMap<String, usize> = BTreeMap::new();
        let mut manifest = String::from(
            "postscript\tfamily\tstyle\tgroup\tsplit\tside\tstroke\tslant_deg\tpost_italic_angle\twidth_ratio\tfile\n",
        );
        let mut used = HashSet::new();
        let (mut gtr, mut gte) = (HashSet::new(), HashSet::new());
        let total = all.len();
        for (k, f) in all.iter().enumerate() {
            let split = if test_groups.contains(&f.group) { "test" } else { "train" };
            let font = match load_guarded(f) {
                Ok(font) => font,
                Err(e) => {
                    rep.skipped.push(format!("{}: {e}", f.postscript));
                    continue;
                }
            };
            let in_a = keys_a.contains(&key(f));
            let in_b = keys_b.contains(&key(f));
            let stem = f.file_stem();
            let mut wrote = false;
            match kind {
                PairKind::Content(a, b) => {
                    // Both letters first, so a face lacking one is skipped on both sides.
                    let ca = sample_letter(&font, *a, points, seed, &f.postscript);
                    let cb = sample_letter(&font, *b, points, seed, &f.postscript);
                    match (ca, cb) {
                        (Ok(ca), Ok(cb)) => {
                            let file = format!("{stem}.ply");
                            for (dom, cloud) in [(&na, &ca), (&nb, &cb)] {
                                let sub = format!("{dom}_{split}");
                                write_cloud(&pair_dir.join(&sub).join(&file), cloud)?;
                                *counts.entry(sub).or_default() += 1;
                            }
                            if split == "test" {
                                for (dom, cloud) in [(&nb, &cb), (&na, &ca)] {
                                    let sub = format!("gt_{dom}_test");
                                    write_cloud(&pair_dir.join(&sub).join(&file), cloud)?;
                                    *counts.entry(sub).or_default() += 1;
                                }
                            }
                            wrote = true;
                        }
                        (Err(e), _) | (_, Err(e)) => rep.skipped.push(format!("{}: {e}", f.postscript)),
                    }
                }
                _ => {
                    let dom = if in_a { &na } else { &nb };
                    for &l in &letters {
                        match sample_letter(&font, l, points, seed, &f.postscript) {
                            Ok(letter) => {
                                let sub = format!("{dom}_{split}");
                                let file = format!("{stem}_{l}.ply");
                                write_cloud(&pair_dir.join(&sub).join(&file), &letter)?;
                                *counts.entry(sub).or_default() += 1;
                                wrote = true;
                            }
                            Err(e) => rep.skipped.push(format!("{} {l}: {e}", f.postscript)),
                        }
                    }
                }
            }
            if wrote {
                used.insert((f.path.clone(), f.index));
                if split == "test" {
                    gte.insert(f.group);
                } else {
                    gtr.insert(f.group);
                }
                let side = match (in_a, in_b) {
                    (true, true) => "both".to_string(),
                    (true, false) => na.clone(),
                    _ => nb.clone(),
                };
                let tsv = |s: &str| s.replace(['\t', '\n'], " ");
                manifest.push_str(&format!(
                    "{}\t{}\t{}\t{}\t{split}\t{side}\t{:.5}\t{:.2}\t{:.2}\t{:.4}\t{}\n",
                    tsv(&f.postscript),
                    tsv(&f.family),
                    tsv(&f.style),
                    f.group,
                    f.stats.stroke,
                    f.stats.slant_deg,
                    f.stats.post_italic_angle,
                    f.stats.width_ratio,
                    tsv(&source_name(&f.path)),
                ));
            }
            if (k + 1) % 100 == 0 || k + 1 == total {
                info(format!("{pair_name}: {}/{total} faces written", k + 1));
            }
        }
        let mpath = pair_dir.join("manifest.tsv");
        crate::io::write_atomic(&mpath, manifest.as_bytes())?;
        rep.counts = counts.into_iter().collect();
        rep.faces_used = used.len();
        rep.groups_train = gtr.len();
        rep.groups_test = gte.len();
        Ok(rep)
    })();
    let mut rep = match built {
        Ok(r) => r,
        Err(e) => {
            let _ = fs::remove_dir_all(&staging);
            return Err(e);
        }
    };
    // Swap in.
    let final_dir = out_root.join(&pair_name);
    let old = out_root.join(format!(".{pair_name}.old{}", std::process::id()));
    if final_dir.exists() {
        fs::rename(&final_dir, &old).ctx(final_dir.display())?;
    }
    if let Err(e) = fs::rename(staging.join(&pair_name), &final_dir) {
        if old.exists() {
            let _ = fs::rename(&old, &final_dir);
        }
        return Err(Error::from(e).context(final_dir.display()));
    }
    let _ = fs::remove_dir_all(&old);
    let _ = fs::remove_dir_all(&staging);
    rep.pair_dir = final_dir.clone();
    rep.bytes = dir_bytes(&final_dir);
    rep.seconds = t0.elapsed().as_secs_f64();
    Ok(rep)
}

/// A font file's path below its shallowest ancestor folder named `fonts` (for fetched
/// packages: `<package>/usr/share/fonts/...`), else the whole path.
fn source_name(p: &Path) -> String {
    let comps: Vec<_> = p.components().collect();
    match comps.iter().position(|c| c.as_os_str() == "fonts") {
        Some(i) if i + 1 < comps.len() => {
            comps[i + 1..].iter().map(|c| c.as_os_str().to_string_lossy()).collect::<Vec<_>>().join("/")
        }
        _ => p.display().to_string(),
    }
}

fn dir_bytes(d: &Path) -> u64 {
    let mut n = 0;
    if let Ok(rd) = fs::read_dir(d) {
        for e in rd.flatten() {
            match e.file_type() {
                Ok(t) if t.is_dir() => n += dir_bytes(&e.path()),
                Ok(t) if t.is_file() => n += e.metadata().map(|m| m.len()).unwrap_or(0),
                _ => {}
            }
        }
    }
    n
}

/// Creates `<root>/<A>-<B>/{A,B}_{train,test}` and returns `<root>/<A>-<B>`.
fn make_layout(root: &Path, a: &str, b: &str) -> Result<PathBuf> {
    Ok(crate::data::pairs::PairLayout::create(root, a, b)?.root)
}

fn load_guarded(f: &Face) -> Result<FontVec> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f.load())).unwrap_or_else(|_| {
        Err(Error::new(format!("{} (face {}): the font parser panicked", f.path.display(), f.index)))
    })
}

/// Renders letter `l` and samples `points` points, with an RNG seeded from (seed, face,
/// letter), so a shape does not depend on which other faces are built.
fn sample_letter(font: &FontVec, l: char, points: usize, seed: u64, face: &str) -> Result<Letter> {
    let mask = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| render_glyph(font, l, GLYPH_SIZE)))
        .map_err(|_| Error::new(format!("'{l}': the rasteriser panicked")))?
        .ok_or_else(|| Error::new(format!("no outline for '{l}'")))?;
    let mut rng = StdRng::seed_from_u64(fnv(seed, &[face, &l.to_string()]));
    let cloud = sample_glyph(&mask, points, &mut rng);
    if cloud.is_empty() {
        return Err(Error::new(format!("'{l}' renders empty")));
    }
    Ok(Letter { mask, cloud })
}

/// A rendered letter and the cloud sampled from it.
struct Letter {
    mask: GlyphMask,
    cloud: Vec<[f32; 3]>,
}

/// Writes the cloud as `<path>` (PLY) and its glyph image beside it (`.png`, the same frame).
fn write_cloud(path: &Path, letter: &Letter) -> Result<()> {
    crate::io::ply::write_ply(path, &letter.cloud)?;
    crate::io::glyph::write_mask_png(&crate::io::glyph::glyph_path(path), &letter.mask.ink, letter.mask.size)
}
