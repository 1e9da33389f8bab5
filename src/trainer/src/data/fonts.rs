//! The font data set builder (`logan-gpu data fonts`): Debian font packages -> faces ->
//! rendered capital letters -> point clouds in the release's pair layout.
//!
//! Steps, each usable alone:
//! 1. [`fetch_debian_fonts`]: `apt-get download` each package of a list, extract only the
//!    font files (.ttf/.otf/.ttc/.otc) into `<work_dir>/fonts/<package>/`.
//! 2. [`scan_faces`]: load every face with `ab_glyph` (collections by index), read its names
//!    from the raw 'name' table, drop duplicates (same PostScript name, or identical 64x64
//!    letters), keep faces whose A-Z all have outlines and whose letters pass a shape check
//!    (connected ink pieces and holes of O B D I L T P Q), and measure style statistics. Broken
//!    or slow faces are skipped with a warning: every face runs in its own thread, under
//!    `catch_unwind`, with a time budget.
//! 3. [`render_glyph`]: a letter as in the paper, 256 x 256, longest bounding-box edge =
//!    248 px, centred; [`sample_glyph`]: points uniform over its inked pixels.
//! 4. [`build_pair`]: a content pair (letter A vs letter B from the same fonts, with ground
//!    truth) or a style pair (thin/thick, regular/italic, wide/narrow), split into train and
//!    test by design group (font family, joined with look-alike faces of other families),
//!    deterministic from a seed.
//!
//! Coordinates: a pixel (col, row) of a `size` mask covers x in [col, col+1)/size - 0.5,
//! y in 0.5 - [row, row+1)/size (y up), z = 0.

use crate::error::{Context, Error, Result};
use ab_glyph::{Font, FontVec, GlyphId, OutlinedGlyph, PxScaleFactor};
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Image size of a rendered letter (the paper's 256).
pub const GLYPH_SIZE: usize = 256;
/// Longest bounding-box edge of a rendered letter at 256 px (the paper's 248).
pub const GLYPH_EXTENT: f32 = 248.0;
/// Letters whose connected ink pieces and holes are checked: (letter, pieces, holes).
/// P and Q also catch Symbol-encoded fonts that put Greek letters on A-Z (P -> Pi,
/// Q -> Theta). At most one of these may fail.
pub const SHAPE_CHECKS: [(char, usize, usize); 8] =
    [('O', 1, 1), ('B', 1, 2), ('D', 1, 1), ('I', 1, 0), ('L', 1, 0), ('T', 1, 0), ('P', 1, 1), ('Q', 1, 1)];
/// Faces whose family or PostScript name contains one of these (any case) are not letters.
pub const NON_TEXT_NAMES: [&str; 6] = ["symbol", "dingbat", "wingding", "webding", "ornament", "emoji"];
/// Letters the style statistics (stroke width) and look-alike grouping are measured on.
pub const STAT_LETTERS: &str = "BDEHILNOT";

fn warn(msg: impl AsRef<str>) {
    eprintln!("[fonts] warning: {}", msg.as_ref());
}

fn info(msg: impl AsRef<str>) {
    eprintln!("[fonts] {}", msg.as_ref());
}

// ---------------------------------------------------------------------------------------
// 1. Fetching Debian packages
// ---------------------------------------------------------------------------------------

fn is_font_file(p: &Path) -> bool {
    matches!(
        p.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase()).as_deref(),
        Some("ttf" | "otf" | "ttc" | "otc")
    )
}

/// Reads a package list: one name a line; blank lines and `#` comments are skipped.
pub fn read_package_list(list: &Path) -> Result<Vec<String>> {
    let text = fs::read_to_string(list).ctx(list.display())?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let l = line.split('#').next().unwrap_or("").trim();
        if l.is_empty() {
            continue;
        }
        if !l.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '+' | '.' | ':' | '=')) {
            return Err(Error::new(format!("{}:{}: not a Debian package name: {l:?}", list.display(), i + 1)));
        }
        out.push(l.to_string());
    }
    Ok(out)
}

/// Downloads each package of `list` with `apt-get download` into `<work_dir>/debs` (a
/// package whose .deb is already there is not downloaded again; a missing package is
/// skipped with a warning) and extracts only its font files (.ttf, .otf, .ttc, .otc, any
/// case) into `<work_dir>/fonts/<package>/`. Returns every font file found there, sorted.
/// Needs `apt-get` (after `apt-get update`), `dpkg-deb` and `tar`.
pub fn fetch_debian_fonts(list: &Path, work_dir: &Path) -> Result<Vec<PathBuf>> {
    let pkgs = read_package_list(list)?;
    let debs = work_dir.join("debs");
    let fonts = work_dir.join("fonts");
    fs::create_dir_all(&debs).ctx(debs.display())?;
    fs::create_dir_all(&fonts).ctx(fonts.display())?;
    let t0 = Instant::now();
    let mut failed = 0usize;
    for (k, pkg) in pkgs.iter().enumerate() {
        let dest = fonts.join(pkg);
        if dest.join(".extracted").exists() {
            continue;
        }
        let deb = match find_deb(&debs, pkg)? {
            Some(d) => d,
            None => {
                let out = Command::new("apt-get")
                    .arg("download")
                    .arg(pkg)
                    .current_dir(&debs)
                    .stdin(Stdio::null())
                    .output()
                    .ctx("apt-get download: cannot run apt-get")?;
                if !out.status.success() {
                    let msg = String::from_utf8_lossy(&out.stderr);
                    let last = msg.lines().rev().find(|l| l.starts_with("E:")).unwrap_or("failed");
                    warn(format!("package {pkg} skipped: apt-get download: {last}"));
                    failed += 1;
                    continue;
                }
                match find_deb(&debs, pkg)? {
                    Some(d) => d,
                    None => {
                        warn(format!("package {pkg} skipped: no .deb after apt-get download"));
                        failed += 1;
                        continue;
                    }
                }
            }
        };
        if let Err(e) = extract_fonts(&deb, &dest) {
            warn(format!("package {pkg} skipped: {e}"));
            failed += 1;
            continue;
        }
        if (k + 1) % 10 == 0 || k + 1 == pkgs.len() {
            info(format!("fetched {}/{} packages ({:.0} s)", k + 1, pkgs.len(), t0.elapsed().as_secs_f64()));
        }
    }
    if failed > 0 {
        warn(format!("{failed} of {} packages skipped", pkgs.len()));
    }
    let mut files = Vec::new();
    for pkg in &pkgs {
        collect_font_files(&fonts.join(pkg), &mut files);
    }
    files.sort();
    Ok(files)
}

fn find_deb(debs: &Path, pkg: &str) -> Result<Option<PathBuf>> {
    let prefix = format!("{pkg}_");
    let mut found = None;
    for e in fs::read_dir(debs).ctx(debs.display())? {
        let e = e.ctx(debs.display())?;
        let name = e.file_name().to_string_lossy().to_string();
        if name.starts_with(&prefix) && name.ends_with(".deb") {
            found = Some(e.path());
        }
    }
    Ok(found)
}

/// Extracts the font files of one .deb into `dest` (via a temporary folder, then a rename).
fn extract_fonts(deb: &Path, dest: &Path) -> Result<()> {
    let tmp = dest.with_extension("partial");
    let _ = fs::remove_dir_all(&tmp);
    fs::create_dir_all(&tmp).ctx(tmp.display())?;
    let mut dpkg = Command::new("dpkg-deb")
        .arg("--fsys-tarfile")
        .arg(deb)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .ctx(format!("{}: cannot run dpkg-deb", deb.display()))?;
    let pipe = dpkg.stdout.take().ok_or_else(|| Error::new(format!("{}: no dpkg-deb output", deb.display())))?;
    let tar = Command::new("tar")
        .arg("-x")
        .arg("-C")
        .arg(&tmp)
        .arg("--wildcards")
        .arg("--no-anchored")
        .args(["*.ttf", "*.otf", "*.TTF", "*.OTF", "*.ttc", "*.TTC", "*.otc", "*.OTC"])
        .stdin(Stdio::from(pipe))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .output()
        .ctx(format!("{}: cannot run tar", deb.display()))?;
    let st = dpkg.wait().ctx(format!("{}: dpkg-deb", deb.display()))?;
    if !st.success() {
        return Err(Error::new(format!("{}: dpkg-deb --fsys-tarfile failed ({st})", deb.display())));
    }
    let mut n = Vec::new();
    collect_font_files(&tmp, &mut n);
    if !tar.status.success() && n.is_empty() {
        let msg = String::from_utf8_lossy(&tar.stderr);
        if !msg.contains("Not found in archive") {
            return Err(Error::new(format!("{}: tar failed: {}", deb.display(), msg.lines().next().unwrap_or(""))));
        }
    }
    if n.is_empty() {
        warn(format!("{}: no font files", deb.display()));
    }
    fs::write(tmp.join(".extracted"), format!("{}\n", n.len())).ctx(tmp.display())?;
    let _ = fs::remove_dir_all(dest);
    fs::rename(&tmp, dest).ctx(dest.display())?;
    Ok(())
}

/// Font files under `dir`, recursively; symbolic links are not followed (a link inside an
/// extracted package may point at the host's fonts).
fn collect_font_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(rd) = fs::read_dir(dir) else { return };
    let mut entries: Vec<_> = rd.flatten().collect();
    entries.sort_by_key(|e| e.file_name());
    for e in entries {
        let Ok(ft) = e.file_type() else { continue };
        let p = e.path();
        if ft.is_dir() {
            collect_font_files(&p, out);
        } else if ft.is_file() && is_font_file(&p) {
            out.push(p);
        }
    }
}

// ---------------------------------------------------------------------------------------
// Raw sfnt tables: collections, names
// ---------------------------------------------------------------------------------------

fn be16(d: &[u8], o: usize) -> Option<u16> {
    Some(u16::from_be_bytes([*d.get(o)?, *d.get(o + 1)?]))
}

fn be32(d: &[u8], o: usize) -> Option<u32> {
    Some(u32::from_be_bytes([*d.get(o)?, *d.get(o + 1)?, *d.get(o + 2)?, *d.get(o + 3)?]))
}

/// Number of faces in a font file: the 'ttcf' header's count for collections, else 1.
pub fn face_count(data: &[u8]) -> u32 {
    if data.get(0..4) == Some(b"ttcf") {
        be32(data, 8).unwrap_or(0).min(1024)
    } else {
        1
    }
}

fn table<'a>(data: &'a [u8], index: u32, tag: &[u8; 4]) -> Option<&'a [u8]> {
    let off = if data.get(0..4) == Some(b"ttcf") { be32(data, 12 + 4 * index as usize)? as usize } else { 0 };
    let n = be16(data, off + 4)? as usize;
    for i in 0..n {
        let r = off + 12 + 16 * i;
        if data.get(r..r + 4)? == tag {
            let o = be32(data, r + 8)? as usize;
            let l = be32(data, r + 12)? as usize;
            return data.get(o..o.checked_add(l)?);
        }
    }
    None
}

/// Names of a face read from the 'name' table.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FaceNames {
    /// Name id 6.
    pub postscript: Option<String>,
    /// Name id 16 (typographic family) if present, else id 1.
    pub family: Option<String>,
    /// Name id 17 if present, else id 2.
    pub subfamily: Option<String>,
}

/// Reads names 1, 2, 6, 16, 17 from the raw 'name' table of face `index` (Windows Unicode
/// English preferred, then any Windows or Unicode record, then Macintosh Roman).
pub fn face_names(data: &[u8], index: u32) -> FaceNames {
    let mut best: HashMap<u16, (u8, String)> = HashMap::new();
    if let Some(t) = table(data, index, b"name") {
        let count = be16(t, 2).unwrap_or(0) as usize;
        let so = be16(t, 4).unwrap_or(0) as usize;
        for i in 0..count {
            let r = 6 + 12 * i;
            let (Some(pid), Some(eid), Some(lid), Some(nid), Some(len), Some(off)) =
                (be16(t, r), be16(t, r + 2), be16(t, r + 4), be16(t, r + 6), be16(t, r + 8), be16(t, r + 10))
            else {
                break;
            };
            if !matches!(nid, 1 | 2 | 6 | 16 | 17) {
                continue;
            }
            let start = so + off as usize;
            let Some(bytes) = t.get(start..start + len as usize) else {
                continue;
            };
            let (rank, text) = match (pid, eid) {
                (3, 0 | 1 | 10) | (0, _) => {
                    let u: Vec<u16> = bytes.chunks_exact(2).map(|c| u16::from_be_bytes([c[0], c[1]])).collect();
                    let rank = if pid == 3 && lid == 0x409 {
                        3
                    } else if pid == 3 {
                        2
                    } else {
                        1
                    };
                    (rank, String::from_utf16_lossy(&u))
                }
                (1, 0) => (0, bytes.iter().map(|&b| b as char).collect()),
                _ => continue,
            };
            let text: String = text.chars().filter(|c| !c.is_control()).collect();
            let text = text.trim().to_string();
            if !text.chars().any(|c| c.is_alphanumeric()) {
                continue;
            }
            if best.get(&nid).is_none_or(|(r0, _)| rank > *r0) {
                best.insert(nid, (rank, text));
            }
        }
    }
    let get = |id: u16| best.get(&id).map(|v| v.1.clone());
    FaceNames { postscript: get(6), family: get(16).or_else(|| get(1)), subfamily: get(17).or_else(|| get(2)) }
}

// ---------------------------------------------------------------------------------------
// 2. Rendering and shape analysis
// ---------------------------------------------------------------------------------------

/// A binary glyph image, `size` x `size`, row-major, top row first.
#[derive(Clone, Debug, PartialEq)]
pub struct GlyphMask {
    pub size: usize,
    pub ink: Vec<bool>,
}

impl GlyphMask {
    pub fn new(size: usize) -> GlyphMask {
        GlyphMask { size, ink: vec![false; size * size] }
    }

    /// Number of inked pixels.
    pub fn area(&self) -> usize {
        self.ink.iter().filter(|&&b| b).count()
    }

    /// Inked bounding box (col0, row0, col1, row1), inclusive; `None` when empty.
    pub fn bbox(&self) -> Option<(usize, usize, usize, usize)> {
        let s = self.size;
        let (mut c0, mut r0, mut c1, mut r1) = (usize::MAX, usize::MAX, 0, 0);
        for (i, _) in self.ink.iter().enumerate().filter(|(_, &b)| b) {
            let (c, r) = (i % s, i / s);
            c0 = c0.min(c);
            c1 = c1.max(c);
            r0 = r0.min(r);
            r1 = r1.max(r);
        }
        (c0 != usize::MAX).then_some((c0, r0, c1, r1))
    }

    /// Boundary length in pixel edges: inked pixels' sides that face a blank pixel or the
    /// frame (a 4-connected estimate).
    pub fn perimeter(&self) -> usize {
        let s = self.size;
        let at = |c: isize, r: isize| {
            c >= 0 && r >= 0 && (c as usize) < s && (r as usize) < s && self.ink[r as usize * s + c as usize]
        };
        let mut p = 0;
        for r in 0..s as isize {
            for c in 0..s as isize {
                if at(c, r) {
                    p += [(1, 0), (-1, 0), (0, 1), (0, -1)].iter().filter(|(dc, dr)| !at(c + dc, r + dr)).count();
                }
            }
        }
        p
    }

    /// Connected ink pieces (8-connected) and holes (4-connected blank regions not touching
    /// the frame), ignoring pieces under `min_piece` pixels and holes under `min_hole`.
    pub fn pieces_and_holes(&self, min_piece: usize, min_hole: usize) -> (usize, usize) {
        let ink = components(&self.ink, self.size, true, true);
        let blank = components(&self.ink, self.size, false, false);
        let pieces = ink.iter().filter(|c| c.0 >= min_piece).count();
        let holes = blank.iter().filter(|c| !c.1 && c.0 >= min_hole).count();
        (pieces, holes)
    }

    /// The mask as a picture, ink black on white.
    pub fn to_image(&self) -> crate::render::Image {
        crate::metrics::mask_to_image(&self.ink, self.size)
    }

    /// Down-sampled to `n` x `n` bits (a cell is set when at least a quarter of it is inked),
    /// packed row-major into u64 words.
    fn thumbnail_bits(&self, n: usize) -> Vec<u64> {
        let mut bits = vec![0u64; (n * n).div_ceil(64)];
        let f = self.size / n.max(1);
        if f == 0 {
            return bits;
        }
        for r in 0..n {
            for c in 0..n {
                let mut k = 0;
                for y in r * f..(r + 1) * f {
                    for x in c * f..(c + 1) * f {
                        k += self.ink[y * self.size + x] as usize;
                    }
                }
                if 4 * k >= f * f {
                    let i = r * n + c;
                    bits[i / 64] |= 1 << (i % 64);
                }
            }
        }
        bits
    }
}

/// Connected regions of pixels equal to `value`: (area, touches the frame) for each.
fn components(img: &[bool], s: usize, value: bool, eight: bool) -> Vec<(usize, bool)> {
    let mut seen = vec![false; img.len()];
    let mut out = Vec::new();
    let mut stack = Vec::new();
    let n4: &[(isize, isize)] = &[(1, 0), (-1, 0), (0, 1), (0, -1)];
    let n8: &[(isize, isize)] = &[(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)];
    let nb = if eight { n8 } else { n4 };
    for start in 0..img.len() {
        if seen[start] || img[start] != value {
            continue;
        }
        seen[start] = true;
        stack.push(start);
        let (mut area, mut edge) = (0, false);
        while let Some(i) = stack.pop() {
            area += 1;
            let (c, r) = ((i % s) as isize, (i / s) as isize);
            if c == 0 || r == 0 || c as usize == s - 1 || r as usize == s - 1 {
                edge = true;
            }
            for (dc, dr) in nb {
                let (x, y) = (c + dc, r + dr);
                if x < 0 || y < 0 || x as usize >= s || y as usize >= s {
                    continue;
                }
                let j = y as usize * s + x as usize;
                if !seen[j] && img[j] == value {
                    seen[j] = true;
                    stack.push(j);
                }
            }
        }
        out.push((area, edge));
    }
    out
}

/// Renders capital letter `ch` of `font` as the paper does: a `size` x `size` binary image
/// (a pixel is ink when the outline covers at least half of it), scaled so the longest
/// edge of the glyph's bounding box is 248/256 of `size`, centred. `None` when the font has
/// no glyph or an empty outline for `ch`. May panic on a broken font (ab_glyph): callers that
/// load untrusted fonts wrap it in `catch_unwind` (as [`scan_faces`] and [`build_pair`] do).
pub fn render_glyph<F: Font>(font: &F, ch: char, size: usize) -> Option<GlyphMask> {
    let id = font.glyph_id(ch);
    if id.0 == 0 {
        return None;
    }
    let outline = font.outline(id)?;
    if outline.curves.is_empty() {
        return None;
    }
    // ab_glyph's unscaled bounds: min = (x_min, y_max), max = (x_max, y_min), font units, y up.
    let (x0, x1) = (outline.bounds.min.x, outline.bounds.max.x);
    let (y1, y0) = (outline.bounds.min.y, outline.bounds.max.y);
    let ext = (x1 - x0).max(y1 - y0);
    if !(ext.is_finite() && ext > 0.0) {
        return None;
    }
    let s = GLYPH_EXTENT / 256.0 * size as f32 / ext;
    let half = size as f32 * 0.5;
    let pos = ab_glyph::point(half - s * (x0 + x1) * 0.5, half + s * (y0 + y1) * 0.5);
    let glyph = id.with_scale_and_position(s, pos);
    let og = OutlinedGlyph::new(glyph, outline, PxScaleFactor { horizontal: s, vertical: s });
    let b = og.px_bounds();
    let mut mask = GlyphMask::new(size);
    let (bx, by) = (b.min.x as i64, b.min.y as i64);
    og.draw(|x, y, cov| {
        if cov >= 0.5 {
            let (c, r) = (bx + x as i64, by + y as i64);
            if c >= 0 && r >= 0 && (c as usize) < size && (r as usize) < size {
                mask.ink[r as usize * size + c as usize] = true;
            }
        }
    });
    Some(mask)
}

/// The slant of a letter (degrees, positive = leaning right, y up): least-squares fit of each
/// row's ink centroid column against the row, over the middle 60 % of the inked rows (which
/// leaves out serifs).
pub fn slant_degrees(mask: &GlyphMask) -> f32 {
    let s = mask.size;
    let mut rows: Vec<(f32, f32)> = Vec::new();
    for r in 0..s {
        let (mut n, mut sum) = (0usize, 0usize);
        for c in 0..s {
            if mask.ink[r * s + c] {
                n += 1;
                sum += c;
            }
        }
        if n > 0 {
            rows.push((-(r as f32), sum as f32 / n as f32));
        }
    }
    if rows.len() < 5 {
        return 0.0;
    }
    let k0 = rows.len() / 5;
    let rows = &rows[k0..rows.len() - k0];
    let n = rows.len() as f32;
    let my = rows.iter().map(|p| p.0).sum::<f32>() / n;
    let mx = rows.iter().map(|p| p.1).sum::<f32>() / n;
    let (mut sxy, mut syy) = (0.0, 0.0);
    for &(y, x) in rows {
        sxy += (y - my) * (x - mx);
        syy += (y - my) * (y - my);
    }
    if syy <= 0.0 {
        return 0.0;
    }
    (sxy / syy).atan().to_degrees()
}

/// Relative stroke width of a letter: 2 * area / perimeter / height (height of the inked
/// bounding box, all in pixels). For a bar of width w and height h (h >> w) this is about
/// w / h.
pub fn stroke_width(mask: &GlyphMask) -> f32 {
    let Some((_, r0, _, r1)) = mask.bbox() else {
        return 0.0;
    };
    let p = mask.perimeter();
    if p == 0 {
        return 0.0;
    }
    2.0 * mask.area() as f32 / p as f32 / (r1 - r0 + 1) as f32
}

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

/// The shape check of one letter: pieces and holes within tolerance (pieces under 1 % of the
/// ink and holes under 0.3 % of the ink, at least 8 px, are ignored).
pub fn check_letter_shape(mask: &GlyphMask, pieces: usize, holes: usize) -> std::result::Result<(), String> {
    let area = mask.area();
    let (p, h) = mask.pieces_and_holes((area / 100).max(4), (area * 3 / 1000).max(8));
    if p == pieces && h == holes {
        Ok(())
    } else {
        Err(format!("{p} pieces / {h} holes (want {pieces}/{holes})"))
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

// ---------------------------------------------------------------------------------------
// 3. Sampling
// ---------------------------------------------------------------------------------------

/// `n` points uniform over the inked pixels of `mask` (distinct pixels while there are at
/// least `n`, then with repetition), each jittered uniformly within its pixel, mapped to
/// x = (col + u) / size - 0.5, y = 0.5 - (row + v) / size (y up), z = 0. An empty mask gives
/// no points.
pub fn sample_glyph<R: Rng + ?Sized>(mask: &GlyphMask, n: usize, rng: &mut R) -> Vec<[f32; 3]> {
    let s = mask.size;
    let mut inked: Vec<usize> = (0..mask.ink.len()).filter(|&i| mask.ink[i]).collect();
    if inked.is_empty() || n == 0 || s == 0 {
        return Vec::new();
    }
    let mut picks = Vec::with_capacity(n);
    if n <= inked.len() {
        let (chosen, _) = inked.partial_shuffle(rng, n);
        picks.extend_from_slice(chosen);
    } else {
        for _ in 0..n {
            picks.push(inked[rng.random_range(0..inked.len())]);
        }
    }
    let sf = s as f32;
    picks
        .into_iter()
        .map(|i| {
            let (c, r) = ((i % s) as f32, (i / s) as f32);
            let (u, v): (f32, f32) = (rng.random(), rng.random());
            [(c + u) / sf - 0.5, 0.5 - (r + v) / sf, 0.0]
        })
        .collect()
}

// ---------------------------------------------------------------------------------------
// 4. Building pairs
// ---------------------------------------------------------------------------------------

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
pub fn build_pair(
    faces: &[Face],
    kind: &PairKind,
    out_root: &Path,
    points: usize,
    test_fraction: f32,
    seed: u64,
) -> Result<Report> {
    let (a, b) = classify(faces, kind);
    build_pair_sides(&a, &b, kind, out_root, points, test_fraction, seed)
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
pub fn build_pair_sides(
    side_a: &[Face],
    side_b: &[Face],
    kind: &PairKind,
    out_root: &Path,
    points: usize,
    test_fraction: f32,
    seed: u64,
) -> Result<Report> {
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
        crate::render::write_atomic(&mpath, |w| {
            use std::io::Write;
            w.write_all(manifest.as_bytes())?;
            Ok(())
        })?;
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

// ---------------------------------------------------------------------------------------
// 5. The command
// ---------------------------------------------------------------------------------------

/// Arguments of `logan-gpu data fonts`.
#[derive(Clone, Debug)]
pub struct FontsArgs {
    /// Debian package list (one name a line); `None` = scan `font_dirs` only.
    pub list: Option<PathBuf>,
    /// Extra font folders or files to scan (e.g. /usr/share/fonts).
    pub font_dirs: Vec<PathBuf>,
    /// Where .deb files and extracted fonts go (kept between runs).
    pub work_dir: PathBuf,
    /// "G-R", "Thin-Thick", "Regular-Italic" or "Wide-Narrow".
    pub pair: String,
    /// Letters for style pairs ("" = A-Z).
    pub letters: String,
    /// Points per shape.
    pub points: usize,
    /// At most this many faces, spread over split groups (style pairs: a side); `None` = all.
    pub max_fonts: Option<usize>,
    /// Output root; the pair goes to `<out>/<A>-<B>`.
    pub out: PathBuf,
    pub test_fraction: f32,
    pub seed: u64,
    /// Time budget per face while scanning, seconds.
    pub face_timeout_s: f32,
}

impl Default for FontsArgs {
    fn default() -> Self {
        FontsArgs {
            list: None,
            font_dirs: Vec::new(),
            work_dir: std::env::temp_dir().join("logan-fonts"),
            pair: "G-R".into(),
            letters: String::new(),
            points: 2048,
            max_fonts: None,
            out: PathBuf::from("data"),
            test_fraction: 1.0 / 6.0,
            seed: 0,
            face_timeout_s: 10.0,
        }
    }
}

/// `logan-gpu data fonts`: fetch (when `list` is given), scan, select, build; progress on
/// stderr; returns the build report (also printed).
pub fn run_fonts_command(args: &FontsArgs) -> Result<Report> {
    let t0 = Instant::now();
    let kind = PairKind::parse(&args.pair, &args.letters)?;
    if !(0.0..1.0).contains(&args.test_fraction) {
        return Err(Error::new(format!("test fraction {}: must be in [0, 1)", args.test_fraction)));
    }
    let mut dirs = args.font_dirs.clone();
    if let Some(list) = &args.list {
        info(format!("fetching the packages of {} into {}", list.display(), args.work_dir.display()));
        let files = fetch_debian_fonts(list, &args.work_dir)?;
        info(format!("{} font files ({:.0} s)", files.len(), t0.elapsed().as_secs_f64()));
        let pkgs = read_package_list(list)?;
        dirs.extend(pkgs.iter().map(|p| args.work_dir.join("fonts").join(p)).filter(|d| d.is_dir()));
    }
    if dirs.is_empty() {
        return Err(Error::new("data fonts: nothing to scan: give a package list or font folders"));
    }
    let opts =
        ScanOptions { face_timeout: Duration::from_secs_f32(args.face_timeout_s.max(0.1)), ..ScanOptions::default() };
    let (faces, _) = scan_faces_with(&dirs, &opts);
    if faces.is_empty() {
        return Err(Error::new("data fonts: no usable faces found"));
    }
    // Content pairs: at most max_fonts faces. Style pairs: at most max_fonts a side, chosen
    // after classifying all faces (so the split statistics come from the whole collection).
    let (mut a, mut b) = classify(&faces, &kind);
    if let Some(m) = args.max_fonts {
        let (na, nb) = (a.len(), b.len());
        a = select_faces(&a, m, args.seed);
        b = select_faces(&b, m, args.seed ^ 1);
        if let PairKind::Content(..) = kind {
            info(format!("selected {} of {na} faces", a.len()));
        } else {
            info(format!("selected {} of {na} / {} of {nb} faces", a.len(), b.len()));
        }
    }
    let rep = build_pair_sides(&a, &b, &kind, &args.out, args.points, args.test_fraction, args.seed)?;
    info(format!("built {rep} (total {:.0} s)", t0.elapsed().as_secs_f64()));
    Ok(rep)
}
