//! Pictures: point clouds to PNG, side-by-side strips, contact sheets, charts, bar charts.
//!
//! Everything here is plain CPU raster work on an RGB8 [`Image`], deterministic and free of
//! the device; PNG files are written with the `png` crate, atomically (a temporary file in
//! the same folder, then a rename), so a reader never sees half a picture. Text is DejaVu
//! Sans, embedded in the binary and rasterised with `ab_glyph` (anti-aliased, kerned).
//!
//! Drawn here rather than with a plotting crate: the sheets need text on our own pictures
//! anyway, the charts need only lines, ticks and text, and plotters' `ab_glyph` text path
//! drops each glyph's side bearing and would need a global font registration and a PNG
//! writer of its own (its encoder brings the `image` crate).

use crate::error::{Context, Error, Result};
use std::fs;
use std::path::Path;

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
/// The thin border around each picture of a sheet.
const FRAME: Rgb = [200, 200, 205];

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

    /// Mixes colour `c` into the pixel at (x, y) with weight `a` (0 = unchanged, 1 = `c`);
    /// coordinates outside the picture are ignored.
    pub fn blend(&mut self, x: i64, y: i64, c: Rgb, a: f32) {
        // NaN weights are skipped with the rest.
        if x < 0 || y < 0 || x >= self.w as i64 || y >= self.h as i64 || a.is_nan() || a <= 0.0 {
            return;
        }
        let a = a.min(1.0);
        let i = (y as usize * self.w as usize + x as usize) * 3;
        for (px, &ck) in self.rgb[i..i + 3].iter_mut().zip(&c) {
            let old = *px as f32;
            *px = (old + (ck as f32 - old) * a).round().clamp(0.0, 255.0) as u8;
        }
    }

    /// Draws `text` in the embedded sans-serif font, `px` pixels tall (ascender to
    /// descender), with the top-left corner of its line box at (x, y). Returns the width
    /// drawn in pixels.
    pub fn text(&mut self, x: i64, y: i64, text: &str, px: f32, c: Rgb) -> i64 {
        let m = TextMask::new(text, px);
        for my in 0..m.h {
            for mx in 0..m.w {
                self.blend(x + mx as i64, y + my as i64, c, m.at(mx, my));
            }
        }
        m.w as i64
    }

    /// [`Image::text`] turned a quarter left (reading upwards, as a y-axis title), with the
    /// top-left corner of the turned box at (x, y). Returns the height drawn.
    pub fn text_up(&mut self, x: i64, y: i64, text: &str, px: f32, c: Rgb) -> i64 {
        let m = TextMask::new(text, px);
        for my in 0..m.h {
            for mx in 0..m.w {
                self.blend(x + my as i64, y + (m.w - 1 - mx) as i64, c, m.at(mx, my));
            }
        }
        m.w as i64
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
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            fs::create_dir_all(dir).ctx(format!("{}: cannot create folder", path.display()))?;
        }
        crate::io::write_png(path, self.w, self.h, png::ColorType::Rgb, &self.rgb)
    }
}

// ---------------------------------------------------------------------------------------
// Text
// ---------------------------------------------------------------------------------------

/// DejaVu Sans (licence in `data/test-fonts/LICENSE-DejaVu.txt`), embedded so pictures read
/// the same on every machine without a system font.
static FONT_BYTES: &[u8] = include_bytes!("../../../data/test-fonts/DejaVuSans.ttf");

fn font() -> Option<&'static ab_glyph::FontRef<'static>> {
    static FONT: std::sync::OnceLock<Option<ab_glyph::FontRef<'static>>> = std::sync::OnceLock::new();
    FONT.get_or_init(|| ab_glyph::FontRef::try_from_slice(FONT_BYTES).ok()).as_ref()
}

/// True when the embedded font parsed (it always should: it is part of the binary).
pub fn font_ok() -> bool {
    font().is_some()
}

/// The coverage (0..1) of one line of text, `w` x `h` pixels, row-major.
struct TextMask {
    w: usize,
    h: usize,
    cov: Vec<f32>,
}

/// A font size in pixels made safe (finite, 4 to 400).
fn clean_px(px: f32) -> f32 {
    if px.is_finite() {
        px.clamp(4.0, 400.0)
    } else {
        12.0
    }
}

/// The glyphs of one line of text at `px`, placed left to right with kerning, baseline at
/// the ascent (so the line box starts at y = 0), and the line's advance width.
fn layout(text: &str, px: f32) -> Option<(Vec<ab_glyph::Glyph>, f32)> {
    use ab_glyph::{Font, ScaleFont};
    let sf = font()?.as_scaled(px);
    let mut glyphs = Vec::new();
    let mut x = 0f32;
    let mut prev = None;
    for ch in text.chars() {
        let id = sf.glyph_id(ch);
        if let Some(p) = prev {
            x += sf.kern(p, id);
        }
        glyphs.push(id.with_scale_and_position(px, ab_glyph::point(x, sf.ascent())));
        x += sf.h_advance(id);
        prev = Some(id);
    }
    Some((glyphs, x))
}

impl TextMask {
    fn new(text: &str, px: f32) -> TextMask {
        use ab_glyph::Font;
        let px = clean_px(px);
        let h = px.ceil() as usize;
        let (Some(f), Some((glyphs, adv))) = (font(), layout(text, px)) else {
            return TextMask { w: 0, h, cov: Vec::new() };
        };
        let w = adv.ceil().max(0.0) as usize;
        let mut cov = vec![0f32; w * h];
        for g in glyphs {
            let Some(o) = f.outline_glyph(g) else { continue };
            let b = o.px_bounds();
            o.draw(|gx, gy, c| {
                let (x, y) = (b.min.x as i64 + gx as i64, b.min.y as i64 + gy as i64);
                if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
                    let v = &mut cov[y as usize * w + x as usize];
                    *v = (*v + c).min(1.0);
                }
            });
        }
        TextMask { w, h, cov }
    }

    fn at(&self, x: usize, y: usize) -> f32 {
        self.cov[y * self.w + x]
    }
}

/// The width in pixels of `text` drawn `px` tall.
pub fn text_width(text: &str, px: f32) -> i64 {
    layout(text, clean_px(px)).map_or(0, |(_, w)| w.ceil().max(0.0) as i64)
}

/// `text` shortened with a trailing ellipsis so it is at most `max_w` pixels wide at `px`.
pub fn fit_text(text: &str, px: f32, max_w: i64) -> String {
    if text_width(text, px) <= max_w {
        return text.to_string();
    }
    let chars: Vec<char> = text.chars().collect();
    for keep in (0..chars.len()).rev() {
        let s: String = chars[..keep].iter().chain(std::iter::once(&'…')).collect();
        if text_width(&s, px) <= max_w {
            return s;
        }
    }
    String::new()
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

/// The square of the (projected) plane a cloud picture shows: centre and half-width, y up.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct View {
    pub cx: f32,
    pub cy: f32,
    pub half: f32,
}

impl View {
    /// The frame glyph clouds are sampled in (x, y in [-0.5, 0.5], as the 256 x 256 glyph
    /// images): input, output and ground truth drawn in it line up pixel for pixel.
    pub const GLYPH: View = View { cx: 0.0, cy: 0.0, half: 0.5 };

    /// The square around 2D points (x, y) with `margin` (a fraction of the side) on each side.
    fn fit(pts: impl Iterator<Item = (f32, f32)>, margin: f32) -> View {
        let (mut x0, mut y0, mut x1, mut y1) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
        for (x, y) in pts {
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
        if x0 > x1 {
            return View::GLYPH;
        }
        let ext = (x1 - x0).max(y1 - y0);
        let half = if ext > 0.0 { ext * 0.5 / (1.0 - 2.0 * margin) } else { 0.5 };
        View { cx: (x0 + x1) * 0.5, cy: (y0 + y1) * 0.5, half }
    }

    /// Pixel-centre coordinates (y down) of a plane point in a `size` square.
    fn map(&self, x: f32, y: f32, size: u32) -> (f32, f32) {
        let s = size as f32 / (2.0 * self.half);
        ((x - self.cx + self.half) * s, (self.cy + self.half - y) * s)
    }
}

/// The finite points of a cloud in the plane of its picture: (x, y, depth). 2D clouds keep
/// x and y; 3D clouds get a fixed oblique orthographic view (yaw 30 degrees about Y, then
/// pitch 20 degrees, Y up as in ShapeNet), larger depth nearer the viewer.
fn project(points: &[[f32; 3]], flat: bool) -> Vec<(f32, f32, f32)> {
    let pts = points.iter().filter(|p| p[0].is_finite() && p[1].is_finite() && p[2].is_finite());
    if flat {
        return pts.map(|p| (p[0], p[1], 0.0)).collect();
    }
    let (sy, cy) = 30f32.to_radians().sin_cos();
    let (sp, cp) = 20f32.to_radians().sin_cos();
    pts.map(|p| {
        let x1 = cy * p[0] + sy * p[2];
        let z1 = -sy * p[0] + cy * p[2];
        (x1, cp * p[1] - sp * z1, sp * p[1] + cp * z1)
    })
    .collect()
}

/// The view that shows every cloud of `clouds` whole, in one frame so their sizes compare:
/// the glyph frame ([`View::GLYPH`]) when they are all flat and the first one fills that frame
/// as a sampled glyph does (longest edge 0.8 to 1.1, inside [-0.55, 0.55]); otherwise the
/// square around all of them (projected, for 3D clouds) with a 5% margin.
pub fn common_view(clouds: &[&[[f32; 3]]]) -> View {
    let flat = clouds.iter().all(|c| is_flat(c));
    if flat {
        if let Some((lo, hi)) = clouds.first().and_then(|c| bounds(c)) {
            let ext = (hi[0] - lo[0]).max(hi[1] - lo[1]);
            let inside = lo[0] >= -0.55 && lo[1] >= -0.55 && hi[0] <= 0.55 && hi[1] <= 0.55;
            if inside && (0.8..=1.1).contains(&ext) {
                return View::GLYPH;
            }
        }
    }
    let all: Vec<(f32, f32)> = clouds.iter().flat_map(|c| project(c, flat)).map(|p| (p.0, p.1)).collect();
    View::fit(all.into_iter(), if flat { 0.05 } else { 0.06 })
}

/// Draws a point cloud as a `size` x `size` picture, auto-fitted to the cloud's bounds with a
/// margin; see [`render_cloud_in`].
pub fn render_cloud(points: &[[f32; 3]], size: u32) -> Image {
    let flat = is_flat(points);
    let xy: Vec<(f32, f32)> = project(points, flat).into_iter().map(|p| (p.0, p.1)).collect();
    let view = View::fit(xy.into_iter(), if flat { 0.05 } else { 0.06 });
    render_cloud_in(points, size, &view, INK)
}

/// Draws a point cloud as a `size` x `size` picture of the square `view`.
///
/// * 2D clouds (flat z, see [`is_flat`]): filled dots of colour `ink` on white, y up, like a
///   glyph; the dot radius is 1.4 times the cloud's median nearest-neighbour distance, so
///   neighbouring dots touch and a letter reads as strokes (thin for a thin face, filled for a
///   bold one), not as speckle.
/// * 3D clouds: the oblique view of [`common_view`], small discs drawn far to near (painter's
///   order), shaded by depth: nearer points are darker and bluer (`ink` is not used).
///
/// Non-finite points are skipped; an empty cloud gives a white picture.
pub fn render_cloud_in(points: &[[f32; 3]], size: u32, view: &View, ink: Rgb) -> Image {
    let size = size.max(8);
    let mut img = Image::new(size, size, WHITE);
    let flat = is_flat(points);
    let view_pts = project(points, flat);
    if view_pts.is_empty() || !(view.half > 0.0 && view.half.is_finite()) {
        return img;
    }
    let scale = size as f32 / (2.0 * view.half);
    if flat {
        let r = (1.4 * median_spacing(&view_pts) * scale).clamp(0.8, size as f32 / 32.0);
        for p in &view_pts {
            let (x, y) = view.map(p.0, p.1, size);
            img.disc(x, y, r, ink);
        }
        return img;
    }
    let (zmin, zmax) = view_pts.iter().fold((f32::MAX, f32::MIN), |a, v| (a.0.min(v.2), a.1.max(v.2)));
    let mut order: Vec<usize> = (0..view_pts.len()).collect();
    order.sort_by(|&a, &b| view_pts[a].2.total_cmp(&view_pts[b].2));
    let far: [f32; 3] = [190.0, 200.0, 215.0];
    let near: [f32; 3] = [15.0, 35.0, 140.0];
    let r3 = (size as f32 / 220.0).max(0.9) * 1.4;
    for i in order {
        let t = if zmax > zmin { (view_pts[i].2 - zmin) / (zmax - zmin) } else { 1.0 };
        let c = [
            (far[0] + (near[0] - far[0]) * t) as u8,
            (far[1] + (near[1] - far[1]) * t) as u8,
            (far[2] + (near[2] - far[2]) * t) as u8,
        ];
        let (x, y) = view.map(view_pts[i].0, view_pts[i].1, size);
        img.disc(x, y, r3, c);
    }
    img
}

/// The median distance from a point to its nearest neighbour (plane coordinates), over at
/// most 512 evenly spaced query points; 0 for fewer than two points.
fn median_spacing(pts: &[(f32, f32, f32)]) -> f32 {
    if pts.len() < 2 {
        return 0.0;
    }
    let step = pts.len().div_ceil(512);
    let mut d: Vec<f32> = (0..pts.len())
        .step_by(step)
        .map(|i| {
            let (x, y) = (pts[i].0, pts[i].1);
            let mut best = f32::INFINITY;
            for (j, q) in pts.iter().enumerate() {
                let e = (q.0 - x).powi(2) + (q.1 - y).powi(2);
                if j != i && e < best {
                    best = e;
                }
            }
            best.sqrt()
        })
        .collect();
    d.sort_by(f32::total_cmp);
    d[d.len() / 2]
}

// ---------------------------------------------------------------------------------------
// Strips and sheets
// ---------------------------------------------------------------------------------------

const LABEL_PX: f32 = 15.0;
const LABEL_H: u32 = 22;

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
            out.text(x, gap as i64, &fit_text(l, LABEL_PX, im.w as i64), LABEL_PX, INK);
        }
        out.blit(im, x, (gap + top) as i64);
        x += (im.w + gap) as i64;
    }
    out
}

/// One picture of a sheet cell.
#[derive(Clone, Debug)]
pub enum Picture {
    /// A point cloud, drawn in the cell's common view (see [`common_view`]) in `ink`.
    Cloud(Vec<[f32; 3]>, Rgb),
    /// A ready picture (e.g. a 256 x 256 glyph image in the glyph frame), fitted to the cell.
    Image(Image),
    /// Nothing to show (e.g. no ground truth for this shape): a pale empty box.
    Missing,
}

/// One cell of a [`grid_sheet`]: pictures side by side (input, output, ground truth...) and
/// the name written under them.
#[derive(Clone, Debug)]
pub struct Cell {
    pub name: String,
    pub pictures: Vec<Picture>,
}

/// The colour of ground-truth pictures, so they are told apart from the model's at a glance.
pub const TRUTH_INK: Rgb = [0, 120, 90];
/// The ink of the model's inputs and outputs.
pub const CLOUD_INK: Rgb = INK;

/// How a [`grid_sheet`] is laid out.
#[derive(Clone, Debug)]
pub struct SheetStyle<'a> {
    /// The line over the grid (empty: none), e.g. direction, run and count.
    pub title: &'a str,
    /// The name of each picture position of a cell (e.g. "input", "output", "ground
    /// truth"), written over every column of cells.
    pub headers: &'a [&'a str],
    /// Cells per row.
    pub per_row: usize,
    /// Side of each picture in pixels.
    pub pic: u32,
    /// An arrow between a cell's first and second picture (input -> output).
    pub arrow: bool,
}

const SHEET_PAD: u32 = 12;
const TITLE_PX: f32 = 20.0;
const HEAD_PX: f32 = 13.0;
const NAME_PX: f32 = 13.0;
const CELL_GAP_X: u32 = 18;
const CELL_GAP_Y: u32 = 10;
const PIC_GAP: u32 = 4;
const ARROW_GAP: u32 = 18;
const NAME_H: u32 = 20;

/// Where things are on a [`grid_sheet`], for callers and tests: the sheet's size, the
/// top-left corner of each cell's first picture, the width of a cell's pictures (all of
/// them, gaps included) and the top of its name line.
#[derive(Clone, Debug, PartialEq)]
pub struct SheetLayout {
    pub w: u32,
    pub h: u32,
    pub cells: Vec<(u32, u32)>,
    pub cell_w: u32,
    pub name_dy: u32,
}

/// The layout of a [`grid_sheet`] of `n` cells of `k` pictures.
pub fn sheet_layout(style: &SheetStyle, n: usize, k: usize) -> SheetLayout {
    let pic = style.pic.max(8);
    let k = k.max(1) as u32;
    let per_row = style.per_row.clamp(1, n.max(1)) as u32;
    let rows = (n as u32).div_ceil(per_row);
    let joins = if style.arrow && k > 1 { ARROW_GAP + (k - 2) * PIC_GAP } else { (k - 1) * PIC_GAP };
    let cell_w = k * pic + joins;
    let title_h = if style.title.is_empty() { 0 } else { TITLE_PX.ceil() as u32 + 12 };
    let head_h = if style.headers.iter().any(|h| !h.is_empty()) { HEAD_PX.ceil() as u32 + 6 } else { 0 };
    let row_h = pic + NAME_H;
    let w = 2 * SHEET_PAD + per_row * cell_w + (per_row - 1) * CELL_GAP_X;
    let h = 2 * SHEET_PAD + title_h + head_h + rows * row_h + rows.saturating_sub(1) * CELL_GAP_Y;
    let cells = (0..n as u32)
        .map(|i| {
            let (r, c) = (i / per_row, i % per_row);
            (SHEET_PAD + c * (cell_w + CELL_GAP_X), SHEET_PAD + title_h + head_h + r * (row_h + CELL_GAP_Y))
        })
        .collect();
    SheetLayout { w, h, cells, cell_w, name_dy: pic + 3 }
}

/// The pictures of one cell, each `pic` square: clouds in the cell's common view.
fn cell_pictures(cell: &Cell, pic: u32) -> Vec<Image> {
    let clouds: Vec<&[[f32; 3]]> =
        cell.pictures.iter().filter_map(|p| if let Picture::Cloud(c, _) = p { Some(&c[..]) } else { None }).collect();
    let view = common_view(&clouds);
    cell.pictures
        .iter()
        .map(|p| match p {
            Picture::Cloud(c, ink) => render_cloud_in(c, pic, &view, *ink),
            Picture::Image(im) => im.fitted(pic),
            Picture::Missing => Image::new(pic, pic, [246, 246, 246]),
        })
        .collect()
}

/// A contact sheet: cells (input -> output [-> ground truth], or any pictures) in a grid of
/// `style.per_row` cells a row, each picture framed, the cell's name under it, the picture
/// headers over each column of cells and a title line on top. Cells with fewer pictures than
/// the widest leave the rest blank. Pure CPU raster work, deterministic.
pub fn grid_sheet(style: &SheetStyle, cells: &[Cell]) -> Image {
    let k = cells.iter().map(|c| c.pictures.len()).max().unwrap_or(1).max(style.headers.len()).max(1);
    let lay = sheet_layout(style, cells.len(), k);
    let pic = style.pic.max(8);
    let mut out = Image::new(lay.w, lay.h, WHITE);
    let step = |j: u32| -> u32 {
        // Offset of picture j inside a cell.
        if j == 0 {
            0
        } else if style.arrow {
            j * pic + ARROW_GAP + (j - 1) * PIC_GAP
        } else {
            j * (pic + PIC_GAP)
        }
    };
    if !style.title.is_empty() {
        let t = fit_text(style.title, TITLE_PX, (lay.w - 2 * SHEET_PAD) as i64);
        out.text(SHEET_PAD as i64, SHEET_PAD as i64, &t, TITLE_PX, INK);
    }
    // Headers over the first row of cells (every column of cells).
    if let Some(&(_, y0)) = lay.cells.first() {
        let hy = y0 as i64 - HEAD_PX.ceil() as i64 - 5;
        for &(x0, _) in lay.cells.iter().take(style.per_row.max(1)) {
            for (j, h) in style.headers.iter().enumerate() {
                let colour = if h.contains("truth") { TRUTH_INK } else { AXIS };
                let t = fit_text(h, HEAD_PX, pic as i64);
                let tw = text_width(&t, HEAD_PX);
                out.text((x0 + step(j as u32)) as i64 + (pic as i64 - tw) / 2, hy, &t, HEAD_PX, colour);
            }
        }
    }
    for (cell, &(x0, y0)) in cells.iter().zip(&lay.cells) {
        for (j, im) in cell_pictures(cell, pic).iter().enumerate() {
            let x = (x0 + step(j as u32)) as i64;
            out.fill_rect(x - 1, y0 as i64 - 1, x + pic as i64 + 1, (y0 + pic) as i64 + 1, FRAME);
            out.blit(im, x, y0 as i64);
        }
        if style.arrow && cell.pictures.len() > 1 {
            let ax = (x0 + pic) as f32 + 3.0;
            let ay = y0 as f32 + pic as f32 * 0.5;
            let bx = ax + ARROW_GAP as f32 - 6.0;
            out.line(ax, ay, bx, ay, 2.0, AXIS);
            out.line(bx - 4.0, ay - 4.0, bx, ay, 2.0, AXIS);
            out.line(bx - 4.0, ay + 4.0, bx, ay, 2.0, AXIS);
        }
        let name = fit_text(&cell.name, NAME_PX, lay.cell_w as i64);
        let tw = text_width(&name, NAME_PX);
        out.text(x0 as i64 + (lay.cell_w as i64 - tw) / 2, (y0 + lay.name_dy) as i64, &name, NAME_PX, INK);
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

/// Short number text for axes: "0.25", "1200", "1e-3", "-4.5".
fn fmt_num(v: f32) -> String {
    let a = v.abs();
    if v == 0.0 {
        "0".into()
    } else if !(1e-3..1e6).contains(&a) {
        format!("{v:.0e}")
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

/// One panel of a [`Chart`]: its own y axis, so a quantity of any scale fills its panel.
#[derive(Clone, Debug)]
pub struct Panel<'a> {
    /// Over the panel, e.g. "critic".
    pub title: &'a str,
    /// The y axis title: the quantity's name (and unit).
    pub y_label: &'a str,
    /// (legend name, values); value i is at x = `Chart::x_first` + i.
    pub series: Vec<(&'a str, &'a [f32])>,
}

/// A chart of panels stacked over a shared x axis (e.g. epoch).
#[derive(Clone, Debug)]
pub struct Chart<'a> {
    pub title: &'a str,
    /// The x axis title, e.g. "epoch".
    pub x_label: &'a str,
    /// The x of each series' first value (1 for epochs counted from one).
    pub x_first: f32,
    pub panels: Vec<Panel<'a>>,
}

const CHART_W: u32 = 960;
const CHART_TOP: u32 = 44;
const PANEL_H: u32 = 280;
const PANEL_LEFT: f32 = 96.0;
const PANEL_RIGHT: f32 = 28.0;
const PANEL_TITLE_H: f32 = 26.0;
const PANEL_BOTTOM: f32 = 42.0;
const X_TITLE_H: u32 = 26;
const TICK_PX: f32 = 13.0;
const AXIS_TITLE_PX: f32 = 14.0;

/// A panel of positive values spanning more than this factor gets a logarithmic y axis (a
/// loss falling from 140 to 3 keeps its tail readable).
const LOG_SPAN: f32 = 30.0;

/// Pixel rectangle [x0, x1) x [y0, y1).
pub type Rect = [u32; 4];

/// Draws a [`Chart`]; returns the picture and each panel's plot area. Each panel has its own
/// y range (padded by 5%; a constant series gets a range around its value) and is
/// logarithmic when all its values are positive and span more than a factor of 30 (its
/// axis title says so). Non-finite values break a line; a panel without a finite value says
/// "no data". Series may differ in length.
pub fn draw_chart(chart: &Chart) -> (Image, Vec<Rect>) {
    let np = chart.panels.len().max(1) as u32;
    // A lone panel gets more height, so its axis title fits beside it.
    let panel_h = if np == 1 { PANEL_H * 3 / 2 } else { PANEL_H };
    let h = CHART_TOP + np * panel_h + X_TITLE_H;
    let mut img = Image::new(CHART_W, h, WHITE);
    img.text(PANEL_LEFT as i64, 12, &fit_text(chart.title, TITLE_PX, CHART_W as i64 - 120), TITLE_PX, INK);
    let n = chart.panels.iter().flat_map(|p| p.series.iter().map(|s| s.1.len())).max().unwrap_or(0);
    let (xa, xb) = (chart.x_first, chart.x_first + (n.max(2) - 1) as f32);
    let mut rects = Vec::new();
    let mut colour = 0;
    for (k, panel) in chart.panels.iter().enumerate() {
        let top = (CHART_TOP + k as u32 * panel_h) as f32;
        let fr = [PANEL_LEFT, top + PANEL_TITLE_H, CHART_W as f32 - PANEL_RIGHT, top + panel_h as f32 - PANEL_BOTTOM];
        rects.push([fr[0] as u32, fr[1] as u32, fr[2] as u32, fr[3] as u32]);
        draw_panel(&mut img, panel, fr, (xa, xb), colour);
        colour += panel.series.len();
    }
    if chart.panels.is_empty() {
        img.text(PANEL_LEFT as i64, (CHART_TOP + panel_h / 2) as i64, "no data", AXIS_TITLE_PX, AXIS);
    }
    let xl = chart.x_label;
    let tw = text_width(xl, AXIS_TITLE_PX);
    let cx = (PANEL_LEFT + (CHART_W as f32 - PANEL_RIGHT)) * 0.5;
    img.text(cx as i64 - tw / 2, (h - X_TITLE_H) as i64, xl, AXIS_TITLE_PX, INK);
    (img, rects)
}

/// One panel into `fr` = [x0, y0, x1, y1] (the plot area); series colours start at
/// `PALETTE[colour0]`.
fn draw_panel(img: &mut Image, panel: &Panel, fr: [f32; 4], (xa, xb): (f32, f32), colour0: usize) {
    let [x0, y0, x1, y1] = fr;
    let vals: Vec<f32> = panel.series.iter().flat_map(|s| s.1.iter().copied()).filter(|v| v.is_finite()).collect();
    let (lo, hi) = vals.iter().fold((f32::MAX, f32::MIN), |a, &v| (a.0.min(v), a.1.max(v)));
    let log = !vals.is_empty() && lo > 0.0 && hi / lo > LOG_SPAN;
    let tf = |v: f32| if log { v.log10() } else { v };
    let (mut tlo, mut thi) = if vals.is_empty() { (0.0, 1.0) } else { (tf(lo), tf(hi)) };
    if thi - tlo <= 1e-6 * tlo.abs().max(1e-30) {
        let pad = if tlo.abs() > 0.0 { tlo.abs() * 0.1 } else { 1.0 };
        tlo -= pad;
        thi += pad;
    } else {
        let pad = (thi - tlo) * 0.05;
        tlo -= pad;
        thi += pad;
    }
    let map_x = |x: f32| x0 + (x1 - x0) * (x - xa) / (xb - xa);
    let map_y = |t: f32| y1 - (y1 - y0) * (t - tlo) / (thi - tlo);
    // Panel title and the y axis title (turned, left of the tick labels).
    img.text(x0 as i64, (y0 - PANEL_TITLE_H + 4.0) as i64, &fit_text(panel.title, 16.0, (x1 - x0) as i64), 16.0, INK);
    let yl = if log { format!("{} (log scale)", panel.y_label) } else { panel.y_label.to_string() };
    let yl = fit_text(&yl, AXIS_TITLE_PX, (y1 - y0) as i64);
    let th = text_width(&yl, AXIS_TITLE_PX);
    img.text_up(8, ((y0 + y1) * 0.5) as i64 - th / 2, &yl, AXIS_TITLE_PX, INK);
    // Grid and ticks.
    let yt: Vec<(f32, String)> = if log {
        // Decades, and 2 and 5 times them when the range holds fewer than three decades.
        let mults: &[f32] = if thi - tlo < 3.0 { &[1.0, 2.0, 5.0] } else { &[1.0] };
        let (a, b) = (tlo.floor() as i32, thi.ceil() as i32);
        (a..=b)
            .flat_map(|e| mults.iter().map(move |m| m * 10f32.powi(e)))
            .filter(|v| (tlo..=thi).contains(&v.log10()))
            .map(|v| (v.log10(), fmt_num(v)))
            .collect()
    } else {
        nice_ticks(tlo, thi, 5).into_iter().map(|t| (t, fmt_num(t))).collect()
    };
    for (t, label) in &yt {
        let y = map_y(*t);
        if !(y0 - 0.5..=y1 + 0.5).contains(&y) {
            continue;
        }
        img.line(x0, y, x1, y, 1.0, GRID);
        img.line(x0 - 5.0, y, x0, y, 1.0, AXIS);
        let tw = text_width(label, TICK_PX);
        img.text(x0 as i64 - 8 - tw, y as i64 - (TICK_PX * 0.5) as i64, label, TICK_PX, AXIS);
    }
    // x counts epochs or iterations: whole numbers only.
    for t in nice_ticks(xa, xb, 8).into_iter().filter(|t| t.fract() == 0.0) {
        let x = map_x(t);
        img.line(x, y0, x, y1, 1.0, GRID);
        img.line(x, y1, x, y1 + 5.0, 1.0, AXIS);
        let label = fmt_num(t);
        let tw = text_width(&label, TICK_PX);
        img.text(x as i64 - tw / 2, y1 as i64 + 8, &label, TICK_PX, AXIS);
    }
    img.line(x0, y0, x0, y1, 2.0, AXIS);
    img.line(x0, y1, x1, y1, 2.0, AXIS);
    if vals.is_empty() {
        let tw = text_width("no data", AXIS_TITLE_PX);
        img.text(((x0 + x1) * 0.5) as i64 - tw / 2, ((y0 + y1) * 0.5) as i64, "no data", AXIS_TITLE_PX, AXIS);
    }
    // Series.
    for (k, (_, ys)) in panel.series.iter().enumerate() {
        let c = PALETTE[(colour0 + k) % PALETTE.len()];
        let mut prev: Option<(f32, f32)> = None;
        for (i, &v) in ys.iter().enumerate() {
            if !v.is_finite() || (log && v <= 0.0) {
                prev = None;
                continue;
            }
            let p = (map_x(xa + i as f32), map_y(tf(v)));
            let isolated = ys.get(i + 1).is_none_or(|n| !n.is_finite());
            match prev {
                Some(q) => img.line(q.0, q.1, p.0, p.1, 2.0, c),
                None if isolated => img.disc(p.0, p.1, 3.0, c),
                None => {}
            }
            prev = Some(p);
        }
    }
    // Legend, when a panel holds more than one series.
    if panel.series.len() > 1 {
        let lw = panel.series.iter().map(|s| text_width(s.0, TICK_PX)).max().unwrap_or(0) + 40;
        let (lx, mut ly) = (x1 as i64 - lw - 10, y0 as i64 + 8);
        img.fill_rect(lx - 6, ly - 4, x1 as i64 - 4, ly + panel.series.len() as i64 * 20, [250, 250, 250]);
        for (k, (name, _)) in panel.series.iter().enumerate() {
            let c = PALETTE[(colour0 + k) % PALETTE.len()];
            img.fill_rect(lx, ly + 6, lx + 26, ly + 10, c);
            img.text(lx + 32, ly, name, TICK_PX, INK);
            ly += 20;
        }
    }
}

/// Draws a [`Chart`] and writes it as a PNG at `path`.
pub fn plot_chart(chart: &Chart, path: &Path) -> Result<()> {
    draw_chart(chart).0.save_png(path)
}

/// Axis and title text of a [`bar_chart`].
#[derive(Clone, Debug)]
pub struct BarLabels<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
}

/// A bar chart of `values` (e.g. per-dimension mean |change| of the latent code), one bar per
/// value, with the `highlight_top` largest values in orange and the rest in blue; written as a
/// PNG at `path`. Non-finite values are drawn as zero-height bars.
pub fn bar_chart(values: &[f32], highlight_top: usize, labels: &BarLabels, path: &Path) -> Result<()> {
    let n = values.len().max(1);
    let bw = (1200 / n).clamp(2, 24) as u32;
    let (x0, y0) = (PANEL_LEFT, CHART_TOP as f32);
    let (x1, y1) = (x0 + (bw as usize * n) as f32, y0 + 300.0);
    let (w, h) = (x1 as u32 + 24, y1 as u32 + 42 + X_TITLE_H);
    let mut img = Image::new(w.max(400), h, WHITE);
    let clean: Vec<f32> = values.iter().map(|v| if v.is_finite() { *v } else { 0.0 }).collect();
    let hi = clean.iter().fold(0f32, |a, &v| a.max(v));
    let lo = clean.iter().fold(0f32, |a, &v| a.min(v));
    let (lo, hi) = if hi - lo < 1e-12 { (lo, lo + 1.0) } else { (lo, hi * 1.05) };
    let map_y = |v: f32| y1 - (y1 - y0) * (v - lo) / (hi - lo);
    let mut idx: Vec<usize> = (0..clean.len()).collect();
    idx.sort_by(|&a, &b| clean[b].total_cmp(&clean[a]));
    let mut top = vec![false; clean.len()];
    for &i in idx.iter().take(highlight_top) {
        top[i] = true;
    }
    for t in nice_ticks(lo, hi, 5) {
        let y = map_y(t);
        img.line(x0, y, x1, y, 1.0, GRID);
        let label = fmt_num(t);
        let tw = text_width(&label, TICK_PX);
        img.text(x0 as i64 - 8 - tw, y as i64 - (TICK_PX * 0.5) as i64, &label, TICK_PX, AXIS);
    }
    let base = map_y(0f32.max(lo));
    for (i, &v) in clean.iter().enumerate() {
        let x = x0 as i64 + (i as u32 * bw) as i64;
        let c = if top[i] { PALETTE[1] } else { PALETTE[0] };
        let y = map_y(v);
        let (a, b) = if y < base { (y, base) } else { (base, y) };
        let inner = if bw > 3 { bw as i64 - 1 } else { bw as i64 };
        img.fill_rect(x, a.round() as i64, x + inner, b.round().max(a.round() + 1.0) as i64, c);
    }
    for t in nice_ticks(0.0, (n - 1) as f32, 8) {
        let x = x0 + (t + 0.5) * bw as f32;
        let label = fmt_num(t);
        let tw = text_width(&label, TICK_PX);
        img.line(x, y1, x, y1 + 5.0, 1.0, AXIS);
        img.text(x as i64 - tw / 2, y1 as i64 + 8, &label, TICK_PX, AXIS);
    }
    img.line(x0, y0, x0, y1, 2.0, AXIS);
    img.line(x0, y1, x1, y1, 2.0, AXIS);
    let note = if highlight_top > 0 {
        format!("{} values, the {} largest in orange", values.len(), highlight_top.min(values.len()))
    } else {
        format!("{} values", values.len())
    };
    let title = if labels.title.is_empty() { note } else { format!("{} ({note})", labels.title) };
    img.text(x0 as i64, 12, &fit_text(&title, 17.0, img.w as i64 - x0 as i64 - 8), 17.0, INK);
    let yl = fit_text(labels.y_label, AXIS_TITLE_PX, (y1 - y0) as i64);
    let th = text_width(&yl, AXIS_TITLE_PX);
    img.text_up(8, ((y0 + y1) * 0.5) as i64 - th / 2, &yl, AXIS_TITLE_PX, INK);
    let tw = text_width(labels.x_label, AXIS_TITLE_PX);
    img.text(((x0 + x1) * 0.5) as i64 - tw / 2, (h - X_TITLE_H) as i64, labels.x_label, AXIS_TITLE_PX, INK);
    img.save_png(path)
}

/// A one-panel chart of a stage's loss per epoch (`what`: "autoencoder", "upsampler"), the
/// y axis titled `y_label`.
pub fn plot_epoch_loss(what: &str, y_label: &str, loss: &[f32], path: &Path) -> Result<()> {
    let title = format!("{what} training");
    let panel_title = format!("{what} loss (mean over the epoch's batches)");
    let chart = Chart {
        title: &title,
        x_label: "epoch",
        x_first: 1.0,
        panels: vec![Panel { title: &panel_title, y_label, series: vec![("loss", loss)] }],
    };
    plot_chart(&chart, path)
}

/// The translator training chart: critic loss, translator loss and Wasserstein estimate, one
/// panel each (their scales differ by orders of magnitude), per `x_label` (e.g. "epoch").
pub fn plot_gan_losses(
    critic: &[f32],
    translator: &[f32],
    wasserstein: &[f32],
    x_label: &str,
    path: &Path,
) -> Result<()> {
    let chart = Chart {
        title: "translator training (each value: both directions summed)",
        x_label,
        x_first: 1.0,
        panels: vec![
            Panel {
                title: "critic loss", y_label: "E[F(T(x))] − E[F(y)] + λ2·GP", series: vec![("critic", critic)]
            },
            Panel {
                title: "translator loss",
                y_label: "adversarial + α·feature + β·cycle",
                series: vec![("translator", translator)],
            },
            Panel {
                title: "Wasserstein estimate",
                y_label: "E[F(y)] − E[F(T(x))]",
                series: vec![("Wasserstein", wasserstein)],
            },
        ],
    };
    plot_chart(&chart, path)
}

/// The ground-truth picture of shape `stem` in a ground-truth folder `dir` (e.g.
/// `gt_R_test`): the glyph image `<stem>.png` when there is one, else the cloud
/// `<stem>.ply` (read with `io::glyph` and `io::ply`), both in [`TRUTH_INK`]; [`Picture::Missing`] when neither exists. A file that
/// exists but cannot be read is an error naming it.
pub fn truth_picture(dir: &Path, stem: &str) -> Result<Picture> {
    let png = dir.join(format!("{stem}.png"));
    if png.is_file() {
        let (ink, size) = crate::io::glyph::read_mask_png(&png)?;
        let mut img = Image::new(size as u32, size as u32, WHITE);
        for (i, _) in ink.iter().enumerate().filter(|p| *p.1) {
            img.put((i % size) as i64, (i / size) as i64, TRUTH_INK);
        }
        return Ok(Picture::Image(img));
    }
    let ply = dir.join(format!("{stem}.ply"));
    if ply.is_file() {
        return Ok(Picture::Cloud(crate::io::ply::read_ply(&ply)?, TRUTH_INK));
    }
    Ok(Picture::Missing)
}
