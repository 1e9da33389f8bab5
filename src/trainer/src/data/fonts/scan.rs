//! Step 2: every face of the font files, checked, de-duplicated, measured and grouped.

use super::{
    check_letter_shape, collect_font_files, face_count, face_names, info, is_font_file, render_glyph, slant_degrees,
    stroke_width, warn, FaceNames, GlyphMask, GLYPH_SIZE, NON_TEXT_NAMES, SHAPE_CHECKS, STAT_LETTERS,
};
use crate::error::{Context, Error, Result};
use ab_glyph::{Font, FontVec, GlyphId};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::fs;
use std::path::PathBuf;
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Style statistics of a face.
#[derive(Clone, Debug, PartialEq)]
pub struct StyleStats {
    /// Mean [`stroke_width`] over [`STAT_LETTERS`].
    pub stroke: f32,
    /// [`slant_degrees`] of the letter I.
    pub slant_deg: f32,
    /// The 'post' table's italicAngle (degrees, negative = leaning right, as stored).
    pub post_italic_angle: f32,
    /// Mean width / height of the A-Z outline bounding boxes (font units).
    pub width_ratio: f32,
}

/// One usable face of a font file.
#[derive(Clone, Debug)]
pub struct Face {
    pub path: PathBuf,
    /// Face index inside a collection (0 for plain files).
    pub index: u32,
    /// PostScript name (name id 6), else the file stem (plus `-<index>` in a collection).
    pub postscript: String,
    /// Family (name id 16, else 1), else the PostScript name up to its first '-'.
    pub family: String,
    /// Sub-family / style (name id 17, else 2).
    pub style: String,
    pub stats: StyleStats,
    /// Split group: faces of one family, joined with look-alike faces of other families
    /// (mean 64x64 IOU over [`STAT_LETTERS`] >= [`LOOKALIKE_IOU`]). Train/test never share
    /// a group. Set by [`scan_faces`].
    pub group: usize,
    thumbs: Vec<Vec<u64>>,
}

/// Faces whose letters look this alike (mean IOU of 64x64 thumbnails) share a split group.
pub const LOOKALIKE_IOU: f32 = 0.95;

impl Face {
    /// Loads the face's font.
    pub fn load(&self) -> Result<FontVec> {
        let data = fs::read(&self.path).ctx(self.path.display())?;
        FontVec::try_from_vec_and_index(data, self.index)
            .map_err(|e| Error::new(format!("{} (face {}): {e}", self.path.display(), self.index)))
    }

    /// A file-name-safe version of the PostScript name.
    pub fn file_stem(&self) -> String {
        safe_name(&self.postscript)
    }
}

fn safe_name(s: &str) -> String {
    let t: String = s
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.' | '+') { c } else { '_' })
        .collect();
    let t = t.trim_start_matches('.').to_string();
    if t.is_empty() {
        "font".into()
    } else {
        t
    }
}

/// Options for [`scan_faces_with`].
#[derive(Clone, Debug)]
pub struct ScanOptions {
    /// Time budget for loading and checking one face.
    pub face_timeout: Duration,
    /// Worker threads (0 = available parallelism).
    pub threads: usize,
    /// Print progress to stderr.
    pub progress: bool,
}

impl Default for ScanOptions {
    fn default() -> Self {
        ScanOptions { face_timeout: Duration::from_secs(10), threads: 0, progress: true }
    }
}

/// Why a face was not kept (for reports and tests).
#[derive(Clone, Debug, PartialEq)]
pub enum Reject {
    Load(String),
    MissingLetter(char),
    DuplicateGlyphs,
    Shape(String),
    Panic,
    Timeout,
}

impl std::fmt::Display for Reject {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Reject::Load(e) => write!(f, "cannot load: {e}"),
            Reject::MissingLetter(c) => write!(f, "no outline for '{c}'"),
            Reject::DuplicateGlyphs => write!(f, "several capitals share one glyph"),
            Reject::Shape(s) => write!(f, "shape check failed: {s}"),
            Reject::Panic => write!(f, "the font parser panicked"),
            Reject::Timeout => write!(f, "over the time budget"),
        }
    }
}

/// Checks one face fully: outlines of A-Z, distinct glyphs, no lower-case-height capitals
/// (unicase fonts), the shape check (at most one of
/// [`SHAPE_CHECKS`] may fail), style statistics and look-alike thumbnails.
pub fn analyse_face<F: Font>(font: &F) -> std::result::Result<(StyleStats, Vec<Vec<u64>>), Reject> {
    let mut ids: HashSet<GlyphId> = HashSet::new();
    let (mut wr, mut nwr) = (0.0f32, 0usize);
    let mut heights: Vec<(char, f32)> = Vec::with_capacity(26);
    for ch in 'A'..='Z' {
        let id = font.glyph_id(ch);
        if id.0 == 0 {
            return Err(Reject::MissingLetter(ch));
        }
        let Some(o) = font.outline(id) else {
            return Err(Reject::MissingLetter(ch));
        };
        if o.curves.is_empty() {
            return Err(Reject::MissingLetter(ch));
        }
        ids.insert(id);
        let w = o.bounds.max.x - o.bounds.min.x;
        let h = o.bounds.min.y - o.bounds.max.y;
        heights.push((ch, h));
        if w > 0.0 && h > 0.0 && (w / h).is_finite() {
            wr += w / h;
            nwr += 1;
        }
    }
    if ids.len() < 26 {
        return Err(Reject::DuplicateGlyphs);
    }
    // Unicase fonts draw some capitals as lower case (x-height 'r', 'a'): every capital but
    // J and Q (which may descend) must be at least 3/4 of the median capital height.
    let mut sorted = heights.clone();
    sorted.sort_by(|a, b| a.1.total_cmp(&b.1));
    let median = sorted[sorted.len() / 2].1;
    if let Some((c, h)) = heights.iter().find(|(c, h)| !matches!(c, 'J' | 'Q') && *h < 0.75 * median) {
        return Err(Reject::Shape(format!(
            "'{c}' is {:.0} % of the capital height (lower-case form?)",
            100.0 * h / median
        )));
    }
    let mut masks: HashMap<char, GlyphMask> = HashMap::new();
    for ch in STAT_LETTERS.chars() {
        let m = render_glyph(font, ch, GLYPH_SIZE).ok_or(Reject::MissingLetter(ch))?;
        if m.area() == 0 {
            return Err(Reject::MissingLetter(ch));
        }
        masks.insert(ch, m);
    }
    let mut fails = Vec::new();
    for (ch, p, h) in SHAPE_CHECKS {
        let m = match masks.get(&ch) {
            Some(m) => m.clone(),
            None => render_glyph(font, ch, GLYPH_SIZE).ok_or(Reject::MissingLetter(ch))?,
        };
        if let Err(e) = check_letter_shape(&m, p, h) {
            fails.push(format!("{ch}: {e}"));
        }
    }
    if fails.len() > 1 {
        return Err(Reject::Shape(fails.join(", ")));
    }
    let stroke = STAT_LETTERS.chars().map(|c| stroke_width(&masks[&c])).sum::<f32>() / STAT_LETTERS.len() as f32;
    let stats = StyleStats {
        stroke,
        slant_deg: slant_degrees(&masks[&'I']),
        post_italic_angle: font.italic_angle(),
        width_ratio: if nwr > 0 { wr / nwr as f32 } else { 0.0 },
    };
    let thumbs = STAT_LETTERS.chars().map(|c| masks[&c].thumbnail_bits(64)).collect();
    Ok((stats, thumbs))
}

fn thumb_iou(a: &[Vec<u64>], b: &[Vec<u64>]) -> f32 {
    let mut sum = 0.0;
    for (x, y) in a.iter().zip(b) {
        let (mut i, mut u) = (0u32, 0u32);
        for (p, q) in x.iter().zip(y) {
            i += (p & q).count_ones();
            u += (p | q).count_ones();
        }
        sum += if u == 0 { 1.0 } else { i as f32 / u as f32 };
    }
    sum / a.len().max(1) as f32
}

/// Like [`scan_faces_with`] with default options.
pub fn scan_faces(dirs: &[PathBuf]) -> Vec<Face> {
    scan_faces_with(dirs, &ScanOptions::default()).0
}

/// Counts of a scan.
#[derive(Clone, Debug, Default)]
pub struct ScanReport {
    pub files: usize,
    pub faces_seen: usize,
    pub duplicate_names: usize,
    pub duplicate_shapes: usize,
    pub rejected: BTreeMap<String, usize>,
    /// Each rejected face: (file, face index, PostScript name, reason).
    pub rejects: Vec<(PathBuf, u32, String, String)>,
    pub kept: usize,
    pub families: usize,
    pub groups: usize,
    pub seconds: f64,
}

/// Finds the font files under `dirs` (or the files themselves), loads every face, and keeps
/// the usable ones (see the module doc). Faces are returned sorted by file path and index;
/// among faces with the same PostScript name, or with identical 64x64 thumbnails of the
/// letters of [`STAT_LETTERS`], the first is kept. A face that fails to load, panics the parser, or runs past
/// `opts.face_timeout` is skipped with a warning.
pub fn scan_faces_with(dirs: &[PathBuf], opts: &ScanOptions) -> (Vec<Face>, ScanReport) {
    let t0 = Instant::now();
    let mut rep = ScanReport::default();
    let mut files = Vec::new();
    for d in dirs {
        match fs::symlink_metadata(d) {
            Ok(m) if m.is_file() && is_font_file(d) => files.push(d.clone()),
            Ok(m) if m.is_dir() => collect_font_files(d, &mut files),
            Ok(_) => warn(format!("{}: not a font file or folder", d.display())),
            Err(e) => warn(format!("{}: {e}", d.display())),
        }
    }
    files.sort();
    files.dedup();
    rep.files = files.len();

    // Jobs: (file, face index, names), skipping duplicate PostScript names early.
    struct Job {
        path: PathBuf,
        index: u32,
        data: Arc<Vec<u8>>,
        names: FaceNames,
    }
    let mut jobs: Vec<Job> = Vec::new();
    let mut seen_names: HashSet<String> = HashSet::new();
    for path in &files {
        let data = match fs::read(path) {
            Ok(d) => Arc::new(d),
            Err(e) => {
                warn(format!("{}: {e}", path.display()));
                *rep.rejected.entry("unreadable".into()).or_default() += 1;
                continue;
            }
        };
        let n = face_count(&data);
        if n == 0 {
            warn(format!("{}: empty font collection", path.display()));
            continue;
        }
        for index in 0..n {
            rep.faces_seen += 1;
            let names = face_names(&data, index);
            let ps = names.postscript.clone().unwrap_or_else(|| {
                let stem = path.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_else(|| "font".into());
                if n > 1 {
                    format!("{stem}-{index}")
                } else {
                    stem
                }
            });
            if !seen_names.insert(ps.clone()) {
                rep.duplicate_names += 1;
                continue;
            }
            let lower = format!("{} {}", ps.to_lowercase(), names.family.as_deref().unwrap_or("").to_lowercase());
            if let Some(w) = NON_TEXT_NAMES.iter().find(|w| lower.contains(*w)) {
                *rep.rejected.entry("non-text name".into()).or_default() += 1;
                rep.rejects.push((path.clone(), index, ps.clone(), format!("name contains {w:?}")));
                continue;
            }
            let mut names = names;
            names.postscript = Some(ps);
            jobs.push(Job { path: path.clone(), index, data: data.clone(), names });
        }
    }

    // Run the checks, each face in its own thread with a deadline.
    let threads = if opts.threads == 0 {
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(2)
    } else {
        opts.threads
    };
    type Out = std::result::Result<(StyleStats, Vec<Vec<u64>>), Reject>;
    let (tx, rx) = mpsc::channel::<(usize, Out)>();
    let mut results: Vec<Option<Out>> = vec![None; jobs.len()];
    let mut in_flight: HashMap<usize, Instant> = HashMap::new();
    let mut next = 0usize;
    let mut done = 0usize;
    let mut last_report = Instant::now();
    while done < jobs.len() {
        while in_flight.len() < threads && next < jobs.len() {
            let k = next;
            next += 1;
            let data = jobs[k].data.clone();
            let index = jobs[k].index;
            let tx = tx.clone();
            in_flight.insert(k, Instant::now());
            let spawned = std::thread::Builder::new().name(format!("font-{k}")).spawn(move || {
                let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    let font = FontVec::try_from_vec_and_index((*data).clone(), index)
                        .map_err(|e| Reject::Load(e.to_string()))?;
                    analyse_face(&font)
                }))
                .unwrap_or(Err(Reject::Panic));
                let _ = tx.send((k, r));
            });
            if spawned.is_err() {
                in_flight.remove(&k);
                results[k] = Some(Err(Reject::Load("cannot start a thread".into())));
                done += 1;
            }
        }
        let deadline = in_flight.values().map(|t| *t + opts.face_timeout).min().unwrap_or_else(Instant::now);
        let wait = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(wait.max(Duration::from_millis(1))) {
            Ok((k, r)) => {
                if in_flight.remove(&k).is_some() {
                    results[k] = Some(r);
                    done += 1;
                }
            }
            Err(_) => {
                let now = Instant::now();
                let late: Vec<usize> =
                    in_flight.iter().filter(|(_, t)| now >= **t + opts.face_timeout).map(|(k, _)| *k).collect();
                for k in late {
                    in_flight.remove(&k);
                    results[k] = Some(Err(Reject::Timeout));
                    done += 1;
                }
            }
        }
        if opts.progress && last_report.elapsed() > Duration::from_secs(10) {
            last_report = Instant::now();
            info(format!("scanned {done}/{} faces ({:.0} s)", jobs.len(), t0.elapsed().as_secs_f64()));
        }
    }

    // Collect, dedupe identical shapes, group.
    let mut faces: Vec<Face> = Vec::new();
    let mut shape_seen: HashSet<Vec<Vec<u64>>> = HashSet::new();
    for (job, r) in jobs.into_iter().zip(results) {
        let ps = job.names.postscript.clone().unwrap_or_default();
        match r.unwrap_or(Err(Reject::Timeout)) {
            Ok((stats, thumbs)) => {
                if !shape_seen.insert(thumbs.clone()) {
                    rep.duplicate_shapes += 1;
                    continue;
                }
                let family =
                    job.names.family.clone().unwrap_or_else(|| ps.split('-').next().unwrap_or(&ps).to_string());
                faces.push(Face {
                    path: job.path,
                    index: job.index,
                    postscript: ps,
                    family,
                    style: job.names.subfamily.clone().unwrap_or_default(),
                    stats,
                    group: 0,
                    thumbs,
                });
            }
            Err(e) => {
                let key = match &e {
                    Reject::Load(_) => "load",
                    Reject::MissingLetter(_) => "missing letter",
                    Reject::DuplicateGlyphs => "shared glyphs",
                    Reject::Shape(_) => "shape check",
                    Reject::Panic => "panic",
                    Reject::Timeout => "timeout",
                };
                *rep.rejected.entry(key.into()).or_default() += 1;
                rep.rejects.push((job.path.clone(), job.index, ps.clone(), e.to_string()));
                if matches!(e, Reject::Load(_) | Reject::Panic | Reject::Timeout) {
                    warn(format!("{} (face {}, {ps}) skipped: {e}", job.path.display(), job.index));
                }
            }
        }
    }
    assign_groups(&mut faces);
    rep.kept = faces.len();
    rep.families = faces.iter().map(|f| f.family.to_lowercase()).collect::<HashSet<_>>().len();
    rep.groups = faces.iter().map(|f| f.group).collect::<HashSet<_>>().len();
    rep.seconds = t0.elapsed().as_secs_f64();
    if opts.progress {
        info(format!(
            "scan: {} files, {} faces, kept {} ({} families, {} split groups); duplicates: {} names, {} shapes; rejected: {:?} ({:.1} s)",
            rep.files, rep.faces_seen, rep.kept, rep.families, rep.groups, rep.duplicate_names,
            rep.duplicate_shapes, rep.rejected, rep.seconds
        ));
    }
    (faces, rep)
}

/// Union-find over families and look-alike faces; `group` = smallest face index of the set.
fn assign_groups(faces: &mut [Face]) {
    let n = faces.len();
    let mut parent: Vec<usize> = (0..n).collect();
    fn find(p: &mut [usize], mut i: usize) -> usize {
        while p[i] != i {
            p[i] = p[p[i]];
            i = p[i];
        }
        i
    }
    let union = |p: &mut Vec<usize>, a: usize, b: usize| {
        let (ra, rb) = (find(p, a), find(p, b));
        if ra != rb {
            let (lo, hi) = (ra.min(rb), ra.max(rb));
            p[hi] = lo;
        }
    };
    let mut by_family: HashMap<String, usize> = HashMap::new();
    for (i, f) in faces.iter().enumerate() {
        let key = f.family.trim().to_lowercase();
        match by_family.get(&key) {
            Some(&j) => union(&mut parent, i, j),
            None => {
                by_family.insert(key, i);
            }
        }
    }
    for i in 0..n {
        for j in i + 1..n {
            if find(&mut parent, i) == find(&mut parent, j) {
                continue;
            }
            if thumb_iou(&faces[i].thumbs, &faces[j].thumbs) >= LOOKALIKE_IOU {
                union(&mut parent, i, j);
            }
        }
    }
    for (i, f) in faces.iter_mut().enumerate() {
        f.group = find(&mut parent, i);
    }
}
