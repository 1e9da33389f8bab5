//! The paper's image metrics for 2D letters (Table 2): a point cloud becomes a binary image,
//! then MSE and IOU against the ground-truth letter's image.
//!
//! ## Point cloud -> image
//! Glyphs were rendered into a 256 x 256 frame with the longest bounding-box edge = 248 px,
//! centred (see `data::fonts`). [`cloud_to_image`] maps a cloud back into that frame the same
//! way: it takes the cloud's x/y bounding box (z is ignored), scales it uniformly so its
//! longest edge spans `248/256 * size` pixels and centres it, with y up (image row 0 at the
//! top). In continuous pixel coordinates (pixel (i, j) covers [i, i+1) x [j, j+1)):
//!
//! ```text
//! s = (248/256 * size) / max(xmax - xmin, ymax - ymin)
//! u = size/2 + (x - (xmin + xmax)/2) * s          // column, to the right
//! v = size/2 - (y - (ymin + ymax)/2) * s          // row, downwards
//! ```
//!
//! Then, as in the paper, for each point all its neighbours within `r` pixels (itself
//! included) are collected and the convex hull of that neighbourhood is filled: a pixel is
//! set when its centre (i + 0.5, j + 0.5) lies inside or on the hull. A neighbourhood of one
//! point sets the pixel under it; of collinear points, the pixels along the segment.
//!
//! [`glyph_mask_from_cloud`] does the same with the fixed frame of
//! `data::fonts::sample_glyph` (u = (x + 0.5) * size, v = (0.5 - y) * size) instead of
//! re-fitting the bounding box: use it for clouds known to be in the sampling frame.

/// The paper's pixel radius for the neighbourhood hulls.
pub const HULL_RADIUS: f32 = 10.0;
/// The neighbourhood radius that keeps the paper's density for clouds of `n` points:
/// `10 * sqrt(2048 / n)` pixels (20 for 512 points), so a neighbourhood holds about as many
/// points as the paper's r = 10 did at 2,048 points.
///
/// Why it matters: on the bundled G-R set (512 points a shape), the ground-truth R clouds
/// themselves score IOU 0.52 / MSE 0.18 against their rendered glyphs at r = 10 (the hulls
/// of sparse neighbourhoods leave holes), but IOU 0.83 / MSE 0.05 at r = 20; at 2,048
/// points and r = 10 they score about 0.9. Report which radius was used; only 2,048 points
/// with r = 10 is comparable to the paper's Table 2.
pub fn hull_radius_for_points(n: usize) -> f32 {
    HULL_RADIUS * (2048.0 / n.max(1) as f32).sqrt()
}

/// The paper's image size.
pub const IMAGE_SIZE: usize = 256;
/// The longest bounding-box edge of a rendered glyph in a 256-pixel frame.
pub const GLYPH_EXTENT: f32 = 248.0;

/// A cloud as a `size` x `size` binary image (row-major, top row first), fitted to the glyph
/// frame (longest bounding-box edge = 248/256 of the frame, centred, y up), each point's
/// `r`-pixel neighbourhood filled by its convex hull. Non-finite points are ignored; an empty
/// cloud gives an empty image. The paper uses `size = 256`, `r = 10.0`.
pub fn cloud_to_image(points: &[[f32; 3]], size: usize, r: f32) -> Vec<bool> {
    let pts: Vec<[f32; 3]> = finite(points);
    if pts.is_empty() || size == 0 {
        return vec![false; size * size];
    }
    let (mut x0, mut y0, mut x1, mut y1) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
    for p in &pts {
        x0 = x0.min(p[0]);
        x1 = x1.max(p[0]);
        y0 = y0.min(p[1]);
        y1 = y1.max(p[1]);
    }
    let ext = (x1 - x0).max(y1 - y0);
    let s = if ext > 0.0 { GLYPH_EXTENT / 256.0 * size as f32 / ext } else { 1.0 };
    let (cx, cy) = ((x0 + x1) * 0.5, (y0 + y1) * 0.5);
    let half = size as f32 * 0.5;
    let px: Vec<(f32, f32)> = pts.iter().map(|p| (half + (p[0] - cx) * s, half - (p[1] - cy) * s)).collect();
    hull_fill_neighbourhoods(&px, size, r)
}

/// Like [`cloud_to_image`], but in the fixed frame of `data::fonts::sample_glyph`
/// (u = (x + 0.5) * size, v = (0.5 - y) * size), without re-fitting the bounding box.
pub fn glyph_mask_from_cloud(points: &[[f32; 3]], size: usize, r: f32) -> Vec<bool> {
    let px: Vec<(f32, f32)> =
        finite(points).iter().map(|p| ((p[0] + 0.5) * size as f32, (0.5 - p[1]) * size as f32)).collect();
    hull_fill_neighbourhoods(&px, size, r)
}

fn finite(points: &[[f32; 3]]) -> Vec<[f32; 3]> {
    points.iter().copied().filter(|p| p[0].is_finite() && p[1].is_finite()).collect()
}

/// For each point (pixel coordinates), fills the convex hull of all points within `r` of it.
pub fn hull_fill_neighbourhoods(px: &[(f32, f32)], size: usize, r: f32) -> Vec<bool> {
    let mut img = vec![false; size * size];
    if px.is_empty() || size == 0 {
        return img;
    }
    let r = if r.is_finite() { r.max(0.0) } else { 0.0 };
    // Uniform grid of cell r for the neighbour search.
    let cell = r.max(1.0);
    let (mut gx0, mut gy0) = (f32::MAX, f32::MAX);
    for &(x, y) in px {
        gx0 = gx0.min(x);
        gy0 = gy0.min(y);
    }
    let key = |x: f32, y: f32| -> (i64, i64) { (((x - gx0) / cell).floor() as i64, ((y - gy0) / cell).floor() as i64) };
    let mut grid: std::collections::HashMap<(i64, i64), Vec<usize>> = std::collections::HashMap::new();
    for (i, &(x, y)) in px.iter().enumerate() {
        grid.entry(key(x, y)).or_default().push(i);
    }
    let r2 = r * r;
    let mut nb: Vec<(f32, f32)> = Vec::new();
    for &(x, y) in px {
        nb.clear();
        let (kx, ky) = key(x, y);
        for dy in -1..=1 {
            for dx in -1..=1 {
                if let Some(list) = grid.get(&(kx + dx, ky + dy)) {
                    for &j in list {
                        let q = px[j];
                        if (q.0 - x).powi(2) + (q.1 - y).powi(2) <= r2 {
                            nb.push(q);
                        }
                    }
                }
            }
        }
        let hull = convex_hull(&nb);
        fill_convex_polygon(&mut img, size, size, &hull);
    }
    img
}

fn cross(o: (f32, f32), a: (f32, f32), b: (f32, f32)) -> f32 {
    (a.0 - o.0) * (b.1 - o.1) - (a.1 - o.1) * (b.0 - o.0)
}

/// The convex hull of 2D points (Andrew's monotone chain), counter-clockwise in a y-up frame
/// (clockwise on screen), without collinear points. One point gives itself; collinear points
/// give the two ends of their segment; no points, none.
pub fn convex_hull(points: &[(f32, f32)]) -> Vec<(f32, f32)> {
    let mut p: Vec<(f32, f32)> = points.iter().copied().filter(|q| q.0.is_finite() && q.1.is_finite()).collect();
    p.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    p.dedup();
    if p.len() <= 2 {
        return p;
    }
    let mut hull: Vec<(f32, f32)> = Vec::with_capacity(2 * p.len());
    for &q in &p {
        while hull.len() >= 2 && cross(hull[hull.len() - 2], hull[hull.len() - 1], q) <= 0.0 {
            hull.pop();
        }
        hull.push(q);
    }
    let lower = hull.len() + 1;
    for &q in p.iter().rev().skip(1) {
        while hull.len() >= lower && cross(hull[hull.len() - 2], hull[hull.len() - 1], q) <= 0.0 {
            hull.pop();
        }
        hull.push(q);
    }
    hull.pop();
    hull
}

/// Sets every pixel of a `w` x `h` row-major image whose centre lies inside or on the convex
/// polygon `poly` (any orientation). One vertex sets the pixel containing it; two, the pixels
/// along the segment.
pub fn fill_convex_polygon(img: &mut [bool], w: usize, h: usize, poly: &[(f32, f32)]) {
    let set = |img: &mut [bool], x: f32, y: f32| {
        if x >= 0.0 && y >= 0.0 && (x as usize) < w && (y as usize) < h {
            img[y as usize * w + x as usize] = true;
        }
    };
    match poly.len() {
        0 => return,
        1 => {
            set(img, poly[0].0, poly[0].1);
            return;
        }
        2 => {
            let (a, b) = (poly[0], poly[1]);
            let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()) * 2.0).ceil().max(1.0) as usize;
            for i in 0..=n {
                let t = i as f32 / n as f32;
                set(img, a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
            }
            return;
        }
        _ => {}
    }
    let ymin = poly.iter().fold(f32::MAX, |a, p| a.min(p.1));
    let ymax = poly.iter().fold(f32::MIN, |a, p| a.max(p.1));
    // Rows whose centre y + 0.5 lies in [ymin, ymax].
    let r0 = ((ymin - 0.5).ceil().max(0.0)) as usize;
    let r1 = (ymax - 0.5).floor();
    if r1 < 0.0 {
        return;
    }
    let r1 = (r1 as usize).min(h.saturating_sub(1));
    let eps = 1e-4;
    for row in r0..=r1 {
        let yc = row as f32 + 0.5;
        // Intersect the scan line with every edge; a convex polygon gives an interval.
        let (mut xl, mut xr) = (f32::MAX, f32::MIN);
        for k in 0..poly.len() {
            let a = poly[k];
            let b = poly[(k + 1) % poly.len()];
            let (lo, hi) = if a.1 <= b.1 { (a, b) } else { (b, a) };
            if yc < lo.1 - eps || yc > hi.1 + eps {
                continue;
            }
            if (hi.1 - lo.1).abs() < 1e-9 {
                xl = xl.min(lo.0.min(hi.0));
                xr = xr.max(lo.0.max(hi.0));
            } else {
                let t = ((yc - lo.1) / (hi.1 - lo.1)).clamp(0.0, 1.0);
                let x = lo.0 + (hi.0 - lo.0) * t;
                xl = xl.min(x);
                xr = xr.max(x);
            }
        }
        if xl > xr {
            continue;
        }
        // Columns whose centre x + 0.5 lies in [xl, xr].
        let c0 = (xl - 0.5 - eps).ceil().max(0.0);
        let c1 = (xr - 0.5 + eps).floor();
        if c1 < 0.0 || c0 >= w as f32 {
            continue;
        }
        let (c0, c1) = (c0 as usize, (c1 as usize).min(w - 1));
        for c in c0..=c1 {
            img[row * w + c] = true;
        }
    }
}

/// MSE and IOU of two binary images of the same size: MSE = mean over pixels of
/// (pred - gt)^2, i.e. the fraction of pixels that differ; IOU = |pred and gt| / |pred or gt|
/// (1 when both are empty). Images of different sizes compare over the shorter length, with
/// the extra pixels of the longer one counted as differing.
pub fn mse_iou(pred: &[bool], gt: &[bool]) -> (f32, f32) {
    let n = pred.len().max(gt.len());
    if n == 0 {
        return (0.0, 1.0);
    }
    let (mut diff, mut inter, mut union) = (0usize, 0usize, 0usize);
    for i in 0..n {
        let a = pred.get(i).copied().unwrap_or(false);
        let b = gt.get(i).copied().unwrap_or(false);
        let missing = i >= pred.len() || i >= gt.len();
        if a != b || missing {
            diff += 1;
        }
        if a && b {
            inter += 1;
        }
        if a || b {
            union += 1;
        }
    }
    let iou = if union == 0 { 1.0 } else { inter as f32 / union as f32 };
    (diff as f32 / n as f32, iou)
}
