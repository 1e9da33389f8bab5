//! Step 3: a letter rendered as the paper does, its shape checks and style measures, and
//! points sampled over its ink.

use super::GLYPH_EXTENT;
use ab_glyph::{Font, OutlinedGlyph, PxScaleFactor};
use rand::seq::SliceRandom;
use rand::Rng;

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

    /// Down-sampled to `n` x `n` bits (a cell is set when at least a quarter of it is inked),
    /// packed row-major into u64 words.
    pub(super) fn thumbnail_bits(&self, n: usize) -> Vec<u64> {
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
