//! Pictures: point clouds to PNG, side-by-side strips, contact sheets, curves, bar charts.
//!
//! Everything here is plain CPU raster work on an RGB8 [`Image`]; PNG files are written with
//! the `png` crate, atomically (a temporary file in the same folder, then a rename), so a
//! reader never sees half a picture. Text (labels, ticks, legends) uses a tiny built-in 5x7
//! bitmap font: digits, upper-case letters (lower case is drawn as upper case) and a few
//! punctuation marks; anything else is drawn as `?`.

use crate::error::{Context, Error, Result};
use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// An RGB picture, 8 bits per channel, rows top to bottom.
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    pub w: u32,
    pub h: u32,
    /// `w * h * 3` bytes, row-major, top row first.
    pub rgb: Vec<u8>,
}

pub type Rgb = [u8; 3];

pub const WHITE: Rgb = [255, 255, 255];
pub const BLACK: Rgb = [0, 0, 0];
const INK: Rgb = [25, 25, 35];
const AXIS: Rgb = [60, 60, 60];
const GRID: Rgb = [228, 228, 228];

/// Series colours for charts (a colour-blind-friendly cycle).
pub const PALETTE: [Rgb; 8] = [
    [0, 114, 178],
    [213, 94, 0],
    [0, 158, 115],
    [204, 121, 167],
    [230, 159, 0],
    [86, 180, 233],
    [120, 120, 120],
    [240, 228, 66],
];

impl Image {
    /// A picture filled with one colour.
    pub fn new(w: u32, h: u32, fill: Rgb) -> Image {
        let n = w as usize * h as usize;
        let mut rgb = Vec::with_capacity(n * 3);
        for _ in 0..n {
            rgb.extend_from_slice(&fill);
        }
        Image { w, h, rgb }
    }

    /// The colour at (x, y), or `None` outside the picture.
    pub fn get(&self, x: u32, y: u32) -> Option<Rgb> {
        if x >= self.w || y >= self.h {
            return None;
        }
        let i = (y as usize * self.w as usize + x as usize) * 3;
        Some([self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]])
    }

    /// Sets a pixel; coordinates outside the picture are ignored.
    pub fn put(&mut self, x: i64, y: i64, c: Rgb) {
        if x < 0 || y < 0 || x >= self.w as i64 || y >= self.h as i64 {
            return;
        }
        let i = (y as usize * self.w as usize + x as usize) * 3;
        self.rgb[i..i + 3].copy_from_slice(&c);
    }

    /// Fills the rectangle [x0, x1) x [y0, y1), clipped to the picture.
    pub fn fill_rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb) {
        let (x0, x1) = (x0.max(0), x1.min(self.w as i64));
        let (y0, y1) = (y0.max(0), y1.min(self.h as i64));
        for y in y0..y1 {
            for x in x0..x1 {
                self.put(x, y, c);
            }
        }
    }

    /// A filled disc centred at (cx, cy) (pixel-centre coordinates) of radius r.
    pub fn disc(&mut self, cx: f32, cy: f32, r: f32, c: Rgb) {
        if !(cx.is_finite() && cy.is_finite() && r.is_finite()) {
            return;
        }
        let r = r.max(0.5);
        let x0 = (cx - r).floor() as i64;
        let x1 = (cx + r).ceil() as i64;
        let y0 = (cy - r).floor() as i64;
        let y1 = (cy + r).ceil() as i64;
        let r2 = r * r;
        for y in y0..=y1 {
            for x in x0..=x1 {
                let dx = x as f32 + 0.5 - cx;
                let dy = y as f32 + 0.5 - cy;
                if dx * dx + dy * dy <= r2 {
                    self.put(x, y, c);
                }
            }
        }
    }

    /// A line of the given thickness (in pixels) from (x0, y0) to (x1, y1).
    pub fn line(&mut self, x0: f32, y0: f32, x1: f32, y1: f32, thick: f32, c: Rgb) {
        if !(x0.is_finite() && y0.is_finite() && x1.is_finite() && y1.is_finite()) {
            return;
        }
        let len = ((x1 - x0).powi(2) + (y1 - y0).powi(2)).sqrt();
        let steps = (len * 2.0).ceil().max(1.0) as usize;
        let half = (thick * 0.5).max(0.5);
        for i in 0..=steps {
            let t = i as f32 / steps as f32;
            let x = x0 + (x1 - x0) * t;
            let y = y0 + (y1 - y0) * t;
            if thick <= 1.0 {
                self.put(x.floor() as i64, y.floor() as i64, c);
            } else {
                self.disc(x, y, half, c);
            }
        }
    }

    /// Copies `src` with its top-left corner at (x, y), clipped.
    pub fn blit(&mut self, src: &Image, x: i64, y: i64) {
        for sy in 0..src.h {
            for sx in 0..src.w {
                if let Some(c) = src.get(sx, sy) {
                    self.put(x + sx as i64, y + sy as i64, c);
                }
            }
        }
    }

    /// Nearest-neighbour resize to `w` x `h`.
    pub fn resized(&self, w: u32, h: u32) -> Image {
        let mut out = Image::new(w, h, WHITE);
        if self.w == 0 || self.h == 0 {
            return out;
        }
        for y in 0..h {
            let sy = ((y as u64 * self.h as u64) / h.max(1) as u64) as u32;
            for x in 0..w {
                let sx = ((x as u64 * self.w as u64) / w.max(1) as u64) as u32;
                if let Some(c) = self.get(sx.min(self.w - 1), sy.min(self.h - 1)) {
                    out.put(x as i64, y as i64, c);
                }
            }
        }
        out
    }

    /// Resizes to fit inside a `cell` x `cell` square, keeping the aspect ratio, centred on
    /// white.
    pub fn fitted(&self, cell: u32) -> Image {
        if self.w == cell && self.h == cell {
            return self.clone();
        }
        let mut out = Image::new(cell, cell, WHITE);
        if self.w == 0 || self.h == 0 || cell == 0 {
            return out;
        }
        let s = cell as f32 / self.w.max(self.h) as f32;
        let w = ((self.w as f32 * s).round() as u32).clamp(1, cell);
        let h = ((self.h as f32 * s).round() as u32).clamp(1, cell);
        let r = self.resized(w, h);
        out.blit(&r, ((cell - w) / 2) as i64, ((cell - h) / 2) as i64);
        out
    }

    /// Draws `text` with the built-in 5x7 font, top-left at (x, y), each font pixel drawn as
    /// a `scale` x `scale` block. Returns the width drawn.
    pub fn text(&mut self, x: i64, y: i64, text: &str, scale: u32, c: Rgb) -> i64 {
        let s = scale.max(1) as i64;
        let mut cx = x;
        for ch in text.chars() {
            let rows = glyph5x7(ch);
            for (ry, row) in rows.iter().enumerate() {
                for rx in 0..5 {
                    if row & (0b10000 >> rx) != 0 {
                        self.fill_rect(cx + rx * s, y + ry as i64 * s, cx + (rx + 1) * s, y + (ry as i64 + 1) * s, c);
                    }
                }
            }
            cx += 6 * s;
        }
        cx - x
    }

    /// Writes the picture as an 8-bit RGB PNG, atomically: a temporary file in the same
    /// folder, then a rename over `path`. The folder is created if missing.
    pub fn save_png(&self, path: &Path) -> Result<()> {
        let expected = self.w as usize * self.h as usize * 3;
        if self.rgb.len() != expected || self.w == 0 || self.h == 0 {
            return Err(Error::new(format!(
                "{}: cannot save a {}x{} picture with {} bytes (expected {expected}, non-empty)",
                path.display(),
                self.w,
                self.h,
                self.rgb.len()
            )));
        }
        write_atomic(path, |w| {
            let mut enc = png::Encoder::new(w, self.w, self.h);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut writer = enc.write_header().map_err(|e| Error::new(e.to_string()))?;
            writer.write_image_data(&self.rgb).map_err(|e| Error::new(e.to_string()))?;
            writer.finish().map_err(|e| Error::new(e.to_string()))?;
            Ok(())
        })
    }
}

/// Writes a file through a temporary sibling and a rename, so `path` is either the old file
/// or the complete new one. Errors name `path`.
pub(crate) fn write_atomic(path: &Path, body: impl FnOnce(&mut BufWriter<fs::File>) -> Result<()>) -> Result<()> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    fs::create_dir_all(&dir).ctx(format!("{}: cannot create folder", path.display()))?;
    let name = path.file_name().ok_or_else(|| Error::new(format!("{}: not a file path", path.display())))?;
    let tmp = dir.join(format!(".{}.tmp{}", name.to_string_lossy(), std::process::id()));
    let result = (|| -> Result<()> {
        let f = fs::File::create(&tmp)?;
        let mut w = BufWriter::new(f);
        body(&mut w)?;
        w.flush()?;
        let f = w.into_inner().map_err(|e| Error::new(e.to_string()))?;
        f.sync_all()?;
        fs::rename(&tmp, path)?;
        Ok(())
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result.map_err(|e| e.context(path.display()))
}

// ---------------------------------------------------------------------------------------
// Point clouds
// ---------------------------------------------------------------------------------------

/// True when a cloud is a 2D shape stored with a flat third axis: its z range is tiny
/// (under 1e-4 of its x/y extent, or exactly zero).
pub fn is_flat(points: &[[f32; 3]]) -> bool {
    let b = bounds(points);
    let Some((lo, hi)) = b else { return true };
    let zr = hi[2] - lo[2];
    let xy = (hi[0] - lo[0]).max(hi[1] - lo[1]);
    zr <= 1e-4 * xy || zr == 0.0
}

fn bounds(points: &[[f32; 3]]) -> Option<([f32; 3], [f32; 3])> {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    let mut any = false;
    for p in points {
        if !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()) {
            continue;
        }
        any = true;
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    any.then_some((lo, hi))
}

/// Maps 2D coordinates (x right, y up) into a `size` square with a margin, keeping the
/// aspect ratio and centring the bounds. Returns pixel-centre coordinates (y down).
fn fit_2d(pts: &[(f32, f32)], size: u32, margin: f32) -> Vec<(f32, f32)> {
    let (mut x0, mut y0, mut x1, mut y1) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
    for &(x, y) in pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    let ext = (x1 - x0).max(y1 - y0);
    let avail = size as f32 * (1.0 - 2.0 * margin);
    let s = if ext > 0.0 { avail / ext } else { 1.0 };
    let (cx, cy) = ((x0 + x1) * 0.5, (y0 + y1) * 0.5);
    let c = size as f32 * 0.5;
    pts.iter().map(|&(x, y)| (c + (x - cx) * s, c - (y - cy) * s)).collect()
}

/// Draws a point cloud as a `size` x `size` picture, auto-fitted to the cloud's bounds with a
/// margin.
///
/// * 2D clouds (flat z, see [`is_flat`]): dark dots on white, y up, like a glyph.
/// * 3D clouds: a fixed oblique orthographic view (yaw 30 degrees about Y, then pitch 20
///   degrees, Y up as in ShapeNet), small discs drawn far to near (painter's order), shaded
///   by depth: nearer points are darker and bluer.
///
/// Non-finite points are skipped; an empty cloud gives a white picture.
pub fn render_cloud(points: &[[f32; 3]], size: u32) -> Image {
    let size = size.max(8);
    let mut img = Image::new(size, size, WHITE);
    let pts: Vec<[f32; 3]> =
        points.iter().copied().filter(|p| p[0].is_finite() && p[1].is_finite() && p[2].is_finite()).collect();
    if pts.is_empty() {
        return img;
    }
    let r = (size as f32 / 220.0).max(0.9);
    if is_flat(&pts) {
        let xy: Vec<(f32, f32)> = pts.iter().map(|p| (p[0], p[1])).collect();
        for (x, y) in fit_2d(&xy, size, 0.05) {
            img.disc(x, y, r, INK);
        }
        return img;
    }
    let (yaw, pitch) = (30f32.to_radians(), 20f32.to_radians());
    let (sy, cy) = yaw.sin_cos();
    let (sp, cp) = pitch.sin_cos();
    // Rotate about Y by yaw, then about X by pitch (camera looking down a little); the
    // viewer sits on +z, so larger rotated z is nearer.
    let view: Vec<(f32, f32, f32)> = pts
        .iter()
        .map(|p| {
            let x1 = cy * p[0] + sy * p[2];
            let z1 = -sy * p[0] + cy * p[2];
            let y2 = cp * p[1] - sp * z1;
            let z2 = sp * p[1] + cp * z1;
            (x1, y2, z2)
        })
        .collect();
    let xy: Vec<(f32, f32)> = view.iter().map(|v| (v.0, v.1)).collect();
    let px = fit_2d(&xy, size, 0.06);
    let (zmin, zmax) = view.iter().fold((f32::MAX, f32::MIN), |a, v| (a.0.min(v.2), a.1.max(v.2)));
    let mut order: Vec<usize> = (0..view.len()).collect();
    order.sort_by(|&a, &b| view[a].2.total_cmp(&view[b].2));
    let far: [f32; 3] = [190.0, 200.0, 215.0];
    let near: [f32; 3] = [15.0, 35.0, 140.0];
    let r3 = r * 1.4;
    for i in order {
        let t = if zmax > zmin { (view[i].2 - zmin) / (zmax - zmin) } else { 1.0 };
        let c = [
            (far[0] + (near[0] - far[0]) * t) as u8,
            (far[1] + (near[1] - far[1]) * t) as u8,
            (far[2] + (near[2] - far[2]) * t) as u8,
        ];
        img.disc(px[i].0, px[i].1, r3, c);
    }
    img
}

const LABEL_SCALE: u32 = 2;
const LABEL_H: u32 = 7 * LABEL_SCALE + 8;

/// Places pictures left to right on white with a 4-pixel gap, each with an optional label
/// above it (`labels` may be shorter than `images` or empty). Heights may differ; pictures
/// are top-aligned.
pub fn side_by_side(images: &[Image], labels: &[&str]) -> Image {
    let gap = 4u32;
    let has_labels = labels.iter().any(|l| !l.is_empty());
    let top = if has_labels { LABEL_H } else { 0 };
    let w: u32 = images.iter().map(|i| i.w).sum::<u32>() + gap * (images.len() as u32 + 1);
    let h = images.iter().map(|i| i.h).max().unwrap_or(0) + top + 2 * gap;
    let mut out = Image::new(w.max(1), h.max(1), WHITE);
    let mut x = gap as i64;
    for (k, im) in images.iter().enumerate() {
        if let Some(l) = labels.get(k) {
            out.text(x, gap as i64, l, LABEL_SCALE, INK);
        }
        out.blit(im, x, (gap + top) as i64);
        x += (im.w + gap) as i64;
    }
    out
}

/// A grid of pictures: one row per entry of `rows`, each picture fitted into a `cell` x
/// `cell` square (aspect kept), 2-pixel grey grid lines between cells.
pub fn contact_sheet(rows: &[Vec<Image>], cell: u32) -> Image {
    contact_sheet_labeled(rows, cell, &[], &[])
}

/// [`contact_sheet`] with optional row labels (left) and column labels (top).
pub fn contact_sheet_labeled(rows: &[Vec<Image>], cell: u32, row_labels: &[&str], col_labels: &[&str]) -> Image {
    let cell = cell.max(8);
    let line = 2u32;
    let ncol = rows.iter().map(|r| r.len()).max().unwrap_or(0) as u32;
    let nrow = rows.len() as u32;
    let left = if row_labels.iter().any(|l| !l.is_empty()) {
        let chars = row_labels.iter().map(|l| l.chars().count()).max().unwrap_or(0) as u32;
        chars * 6 * LABEL_SCALE + 8
    } else {
        0
    };
    let top = if col_labels.iter().any(|l| !l.is_empty()) { LABEL_H } else { 0 };
    let w = left + ncol * cell + (ncol + 1) * line;
    let h = top + nrow * cell + (nrow + 1) * line;
    let mut out = Image::new(w.max(1), h.max(1), [200, 200, 200]);
    out.fill_rect(0, 0, left as i64, h as i64, WHITE);
    out.fill_rect(0, 0, w as i64, top as i64, WHITE);
    for (c, l) in col_labels.iter().enumerate().take(ncol as usize) {
        let x = left + line + c as u32 * (cell + line);
        out.text(x as i64 + 2, 4, l, LABEL_SCALE, INK);
    }
    for (r, row) in rows.iter().enumerate() {
        let y = top + line + r as u32 * (cell + line);
        if let Some(l) = row_labels.get(r) {
            let ty = y + cell / 2 - 7 * LABEL_SCALE / 2;
            out.text(4, ty as i64, l, LABEL_SCALE, INK);
        }
        for c in 0..ncol as usize {
            let x = left + line + c as u32 * (cell + line);
            match row.get(c) {
                Some(im) => out.blit(&im.fitted(cell), x as i64, y as i64),
                None => out.fill_rect(x as i64, y as i64, (x + cell) as i64, (y + cell) as i64, WHITE),
            }
        }
    }
    out
}

// ---------------------------------------------------------------------------------------
// Charts
// ---------------------------------------------------------------------------------------

/// "Nice" tick values covering [lo, hi]: steps of 1, 2 or 5 times a power of ten.
fn nice_ticks(lo: f32, hi: f32, target: usize) -> Vec<f32> {
    if !(lo.is_finite() && hi.is_finite()) || hi <= lo {
        return vec![lo];
    }
    let raw = (hi - lo) / target.max(1) as f32;
    let mag = 10f32.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0].iter().map(|m| m * mag).find(|s| *s >= raw).unwrap_or(10.0 * mag);
    let start = (lo / step).ceil() * step;
    let mut v = Vec::new();
    let mut t = start;
    while t <= hi + step * 1e-3 && v.len() < 50 {
        v.push(if t.abs() < step * 1e-6 { 0.0 } else { t });
        t += step;
    }
    v
}

/// Short number text for axes: "0.25", "1200", "1E-3".
fn fmt_num(v: f32) -> String {
    let a = v.abs();
    if v == 0.0 {
        "0".into()
    } else if !(1e-3..1e6).contains(&a) {
        let s = format!("{v:.0e}");
        s.to_uppercase()
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else if a >= 1.0 {
        let s = format!("{v:.2}");
        s.trim_end_matches('0').trim_end_matches('.').into()
    } else {
        let s = format!("{v:.4}");
        s.trim_end_matches('0').trim_end_matches('.').into()
    }
}

struct Frame {
    x0: f32,
    y0: f32,
    x1: f32,
    y1: f32,
}

/// A line chart of one or more series (x = index, e.g. epoch) as a PNG at `path`: axes, ticks,
/// grid, title and a colour legend. When every value is positive and they span more than a
/// factor of 100, the y axis is logarithmic (the title says so). Non-finite values break the
/// line. Series may have different lengths.
pub fn plot_curves(series: &[(&str, &[f32])], title: &str, path: &Path) -> Result<()> {
    let (w, h) = (900u32, 540u32);
    let mut img = Image::new(w, h, WHITE);
    let vals: Vec<f32> = series.iter().flat_map(|s| s.1.iter().copied()).filter(|v| v.is_finite()).collect();
    let n = series.iter().map(|s| s.1.len()).max().unwrap_or(0);
    let (mut lo, mut hi) = vals.iter().fold((f32::MAX, f32::MIN), |a, &v| (a.0.min(v), a.1.max(v)));
    if vals.is_empty() {
        lo = 0.0;
        hi = 1.0;
    }
    let log = !vals.is_empty() && lo > 0.0 && hi / lo > 100.0;
    let tf = |v: f32| if log { v.log10() } else { v };
    let (mut tlo, mut thi) = (tf(lo), tf(hi));
    if thi - tlo < 1e-12 {
        let pad = if tlo.abs() > 0.0 { tlo.abs() * 0.1 } else { 1.0 };
        tlo -= pad;
        thi += pad;
    } else {
        let pad = (thi - tlo) * 0.05;
        tlo -= pad;
        thi += pad;
    }
    let fr = Frame { x0: 86.0, y0: 40.0, x1: w as f32 - 24.0, y1: h as f32 - 48.0 };
    let xmax = (n.max(2) - 1) as f32;
    let map_x = |i: f32| fr.x0 + (fr.x1 - fr.x0) * i / xmax;
    let map_y = |t: f32| fr.y1 - (fr.y1 - fr.y0) * (t - tlo) / (thi - tlo);

    // Grid and y ticks.
    let yt: Vec<(f32, String)> = if log {
        let (a, b) = (tlo.ceil() as i32, thi.floor() as i32);
        (a..=b).map(|e| (e as f32, fmt_num(10f32.powi(e)))).collect()
    } else {
        nice_ticks(tlo, thi, 6).into_iter().map(|t| (t, fmt_num(t))).collect()
    };
    for (t, label) in &yt {
        let y = map_y(*t);
        img.line(fr.x0, y, fr.x1, y, 1.0, GRID);
        img.line(fr.x0 - 5.0, y, fr.x0, y, 1.0, AXIS);
        let tw = label.chars().count() as i64 * 12;
        img.text(fr.x0 as i64 - 8 - tw, y as i64 - 7, label, 2, AXIS);
    }
    for t in nice_ticks(0.0, xmax, 8) {
        let x = map_x(t);
        img.line(x, fr.y0, x, fr.y1, 1.0, GRID);
        img.line(x, fr.y1, x, fr.y1 + 5.0, 1.0, AXIS);
        let label = fmt_num(t);
        let tw = label.chars().count() as i64 * 12;
        img.text(x as i64 - tw / 2, fr.y1 as i64 + 10, &label, 2, AXIS);
    }
    // Axes.
    img.line(fr.x0, fr.y0, fr.x0, fr.y1, 2.0, AXIS);
    img.line(fr.x0, fr.y1, fr.x1, fr.y1, 2.0, AXIS);
    // Series.
    for (k, (_, ys)) in series.iter().enumerate() {
        let c = PALETTE[k % PALETTE.len()];
        let mut prev: Option<(f32, f32)> = None;
        for (i, &v) in ys.iter().enumerate() {
            if !v.is_finite() || (log && v <= 0.0) {
                prev = None;
                continue;
            }
            let p = (map_x(i as f32), map_y(tf(v)));
            match prev {
                Some(q) => img.line(q.0, q.1, p.0, p.1, 2.0, c),
                None if ys.len() == 1 => img.disc(p.0, p.1, 3.0, c),
                None => {}
            }
            prev = Some(p);
        }
    }
    // Title and legend.
    let t = if log { format!("{title} (LOG Y)") } else { title.to_string() };
    img.text(fr.x0 as i64, 12, &t, 2, INK);
    let mut ly = fr.y0 as i64 + 8;
    let lw = series.iter().map(|s| s.0.chars().count()).max().unwrap_or(0) as i64 * 12 + 44;
    let lx = fr.x1 as i64 - lw - 8;
    if !series.is_empty() {
        img.fill_rect(lx - 6, ly - 6, fr.x1 as i64 - 4, ly + series.len() as i64 * 22, [250, 250, 250]);
    }
    for (k, (name, _)) in series.iter().enumerate() {
        let c = PALETTE[k % PALETTE.len()];
        img.fill_rect(lx, ly + 4, lx + 28, ly + 9, c);
        img.text(lx + 36, ly, name, 2, INK);
        ly += 22;
    }
    img.save_png(path)
}

/// A bar chart of `values` (e.g. per-dimension mean |change| of the latent code), one bar per
/// value, with the `highlight_top` largest values in orange and the rest in blue; written as a
/// PNG at `path`. Non-finite values are drawn as zero-height bars.
pub fn bar_chart(values: &[f32], highlight_top: usize, path: &Path) -> Result<()> {
    let n = values.len().max(1);
    let bw = (1200 / n).clamp(2, 24) as u32;
    let fr = Frame { x0: 86.0, y0: 30.0, x1: 86.0 + (bw as usize * n) as f32, y1: 330.0 };
    let (w, h) = (fr.x1 as u32 + 24, 378u32);
    let mut img = Image::new(w, h, WHITE);
    let clean: Vec<f32> = values.iter().map(|v| if v.is_finite() { *v } else { 0.0 }).collect();
    let hi = clean.iter().fold(0f32, |a, &v| a.max(v));
    let lo = clean.iter().fold(0f32, |a, &v| a.min(v));
    let (lo, hi) = if hi - lo < 1e-12 { (lo, lo + 1.0) } else { (lo, hi * 1.05) };
    let map_y = |v: f32| fr.y1 - (fr.y1 - fr.y0) * (v - lo) / (hi - lo);
    let mut idx: Vec<usize> = (0..clean.len()).collect();
    idx.sort_by(|&a, &b| clean[b].total_cmp(&clean[a]));
    let mut top = vec![false; clean.len()];
    for &i in idx.iter().take(highlight_top) {
        top[i] = true;
    }
    for t in nice_ticks(lo, hi, 5) {
        let y = map_y(t);
        img.line(fr.x0, y, fr.x1, y, 1.0, GRID);
        let label = fmt_num(t);
        let tw = label.chars().count() as i64 * 12;
        img.text(fr.x0 as i64 - 8 - tw, y as i64 - 7, &label, 2, AXIS);
    }
    let y0 = map_y(0f32.max(lo));
    for (i, &v) in clean.iter().enumerate() {
        let x = fr.x0 as i64 + (i as u32 * bw) as i64;
        let c = if top[i] { PALETTE[1] } else { PALETTE[0] };
        let y = map_y(v);
        let (a, b) = if y < y0 { (y, y0) } else { (y0, y) };
        let inner = if bw > 3 { bw as i64 - 1 } else { bw as i64 };
        img.fill_rect(x, a.round() as i64, x + inner, b.round().max(a.round() + 1.0) as i64, c);
    }
    for t in nice_ticks(0.0, (n - 1) as f32, 8) {
        let x = fr.x0 + (t + 0.5) * bw as f32;
        let label = fmt_num(t);
        let tw = label.chars().count() as i64 * 12;
        img.line(x, fr.y1, x, fr.y1 + 5.0, 1.0, AXIS);
        img.text(x as i64 - tw / 2, fr.y1 as i64 + 10, &label, 2, AXIS);
    }
    img.line(fr.x0, fr.y0, fr.x0, fr.y1, 2.0, AXIS);
    img.line(fr.x0, fr.y1, fr.x1, fr.y1, 2.0, AXIS);
    let title = if highlight_top > 0 {
        format!("{} VALUES, TOP {} HIGHLIGHTED", values.len(), highlight_top.min(values.len()))
    } else {
        format!("{} VALUES", values.len())
    };
    img.text(fr.x0 as i64, 8, &title, 2, INK);
    img.save_png(path)
}

// ---------------------------------------------------------------------------------------
// The 5x7 bitmap font
// ---------------------------------------------------------------------------------------

/// Rows of a 5x7 glyph, bit 4 = leftmost column. Lower case maps to upper case; unknown
/// characters draw as '?'.
fn glyph5x7(c: char) -> [u8; 7] {
    let c = c.to_ascii_uppercase();
    match c {
        ' ' => [0; 7],
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        'A' => [0x0E, 0x11, 0x11, 0x11, 0x1F, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        '.' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C],
        ',' => [0x00, 0x00, 0x00, 0x00, 0x0C, 0x04, 0x08],
        '-' => [0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00],
        '+' => [0x00, 0x04, 0x04, 0x1F, 0x04, 0x04, 0x00],
        ':' => [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x00],
        '/' => [0x00, 0x01, 0x02, 0x04, 0x08, 0x10, 0x00],
        '_' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x1F],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        '[' => [0x0E, 0x08, 0x08, 0x08, 0x08, 0x08, 0x0E],
        ']' => [0x0E, 0x02, 0x02, 0x02, 0x02, 0x02, 0x0E],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03],
        '=' => [0x00, 0x00, 0x1F, 0x00, 0x1F, 0x00, 0x00],
        '<' => [0x02, 0x04, 0x08, 0x10, 0x08, 0x04, 0x02],
        '>' => [0x08, 0x04, 0x02, 0x01, 0x02, 0x04, 0x08],
        '\'' => [0x0C, 0x04, 0x08, 0x00, 0x00, 0x00, 0x00],
        '!' => [0x04, 0x04, 0x04, 0x04, 0x04, 0x00, 0x04],
        '#' => [0x0A, 0x0A, 0x1F, 0x0A, 0x1F, 0x0A, 0x0A],
        '*' => [0x00, 0x04, 0x15, 0x0E, 0x15, 0x04, 0x00],
        _ => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x00, 0x04],
    }
}
