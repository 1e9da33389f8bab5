//! Pictures: clouds to images, sheets, charts, atomic PNG writing.

use logan_gpu::render::*;
use std::path::{Path, PathBuf};

fn tmp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("logan-render-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn is_ink(c: [u8; 3]) -> bool {
    c != WHITE
}

fn ink_in(img: &Image, x0: u32, y0: u32, x1: u32, y1: u32) -> usize {
    let mut n = 0;
    for y in y0..y1 {
        for x in x0..x1 {
            if is_ink(img.get(x, y).unwrap()) {
                n += 1;
            }
        }
    }
    n
}

fn read_png_raw(path: &Path) -> (u32, u32, Vec<u8>) {
    let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
    let mut r = dec.read_info().unwrap();
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    let info = r.next_frame(&mut buf).unwrap();
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

/// An "L": a vertical bar on the left, a horizontal bar at the bottom (y up), z = 0.
fn letter_l() -> Vec<[f32; 3]> {
    let mut p = Vec::new();
    for i in 0..40 {
        for j in 0..4 {
            p.push([j as f32 * 0.025, i as f32 * 0.025, 0.0]);
        }
    }
    for i in 0..24 {
        for j in 0..4 {
            p.push([i as f32 * 0.025, j as f32 * 0.025, 0.0]);
        }
    }
    p
}

#[test]
fn flat_detection() {
    assert!(is_flat(&letter_l()));
    let mut p = letter_l();
    p[0][2] = 0.3;
    assert!(!is_flat(&p));
    assert!(is_flat(&[]));
}

#[test]
fn render_2d_cloud_is_a_glyph_with_y_up() {
    let img = render_cloud(&letter_l(), 128);
    assert_eq!((img.w, img.h, img.rgb.len()), (128, 128, 128 * 128 * 3));
    // Left column full height, bottom row, nothing in the top right.
    assert!(ink_in(&img, 0, 0, 40, 30) > 20, "top of the vertical bar");
    assert!(ink_in(&img, 0, 98, 40, 128) > 20, "bottom left");
    assert!(ink_in(&img, 60, 100, 128, 128) > 20, "bottom bar, right part");
    assert_eq!(ink_in(&img, 60, 0, 128, 80), 0, "top right must be blank");
    // Margins stay white.
    assert_eq!(ink_in(&img, 0, 0, 128, 2), 0);
    // Dark dots.
    let dark = img.rgb.chunks(3).filter(|c| c[0] < 80).count();
    assert!(dark > 100);
}

#[test]
fn render_3d_cloud_shades_by_depth() {
    // Surface of a sphere: a 3D cloud.
    let mut pts = Vec::new();
    let n = 2000;
    for i in 0..n {
        let z = 1.0 - 2.0 * (i as f32 + 0.5) / n as f32;
        let r = (1.0 - z * z).sqrt();
        let phi = i as f32 * 2.399_963;
        pts.push([r * phi.cos() * 0.5, z * 0.5, r * phi.sin() * 0.5]);
    }
    assert!(!is_flat(&pts));
    let img = render_cloud(&pts, 160);
    let centre = ink_in(&img, 70, 70, 90, 90);
    assert!(centre > 60, "centre covered: {centre}");
    for (x, y) in [(0, 0), (150, 0), (0, 150), (150, 150)] {
        assert_eq!(ink_in(&img, x, y, x + 10, y + 10), 0, "corner {x},{y} blank");
    }
    // Near points (drawn last, at the centre) are darker and bluer than far ones would be.
    // Two blobs: one at +z (nearer the viewer after the yaw, drawn on the right), one at -z
    // (farther, on the left). The near one is darker and bluer.
    let mut blobs = Vec::new();
    for i in 0..300 {
        let (u, v) = ((i % 17) as f32 / 17.0 - 0.5, (i / 17) as f32 / 17.0 - 0.5);
        blobs.push([0.1 * u, 0.1 * v, 0.5]);
        blobs.push([0.1 * u, 0.1 * v, -0.5]);
    }
    let img2 = render_cloud(&blobs, 160);
    let mean = |x0: u32, x1: u32| {
        let (mut s, mut n) = ([0f32; 3], 0f32);
        for y in 0..160 {
            for x in x0..x1 {
                let c = img2.get(x, y).unwrap();
                if is_ink(c) {
                    for k in 0..3 {
                        s[k] += c[k] as f32;
                    }
                    n += 1.0;
                }
            }
        }
        assert!(n > 50.0, "blob drawn in columns {x0}..{x1}");
        [s[0] / n, s[1] / n, s[2] / n]
    };
    let (far, near) = (mean(0, 80), mean(80, 160));
    assert!(near[0] + near[1] + 100.0 < far[0] + far[1], "near {near:?} far {far:?}");
    assert!(near[2] > near[0] + 60.0, "near is blue: {near:?}");
    let colours: std::collections::HashSet<[u8; 3]> = img.rgb.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
    assert!(colours.len() > 20, "depth shading gives many shades");
}

#[test]
fn render_handles_empty_and_non_finite() {
    let img = render_cloud(&[], 64);
    assert!(img.rgb.iter().all(|&b| b == 255));
    let img = render_cloud(&[[f32::NAN, 0.0, 0.0], [0.0, 0.0, 0.0], [0.1, 0.2, 0.0]], 64);
    assert!(ink_in(&img, 0, 0, 64, 64) > 0);
}

#[test]
fn png_round_trip_is_atomic() {
    let d = tmp_dir("png");
    let mut img = Image::new(7, 5, WHITE);
    img.put(2, 3, [10, 20, 30]);
    let p = d.join("sub").join("a.png");
    img.save_png(&p).unwrap();
    let (w, h, data) = read_png_raw(&p);
    assert_eq!((w, h), (7, 5));
    assert_eq!(data, img.rgb);
    // Only the picture is left in the folder: no temporary file.
    let names: Vec<_> = std::fs::read_dir(d.join("sub")).unwrap().flatten().collect();
    assert_eq!(names.len(), 1);
    // Overwrite works.
    Image::new(3, 3, BLACK).save_png(&p).unwrap();
    assert_eq!(read_png_raw(&p).0, 3);
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn png_errors_name_the_file() {
    let d = tmp_dir("pngerr");
    let file = d.join("plain");
    std::fs::write(&file, b"x").unwrap();
    let bad = file.join("x.png"); // a folder that is a file
    let e = Image::new(2, 2, WHITE).save_png(&bad).unwrap_err();
    assert!(e.to_string().contains("x.png"), "{e}");
    let e = Image { w: 2, h: 2, rgb: vec![0; 5] }.save_png(&d.join("y.png")).unwrap_err();
    assert!(e.to_string().contains("y.png"), "{e}");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn strips() {
    let a = Image::new(20, 10, BLACK);
    let b = Image::new(30, 16, BLACK);
    let s = side_by_side(&[a.clone(), b.clone()], &[]);
    assert_eq!((s.w, s.h), (20 + 30 + 3 * 4, 16 + 8));
    let l = side_by_side(&[a, b], &["IN", "OUT"]);
    assert!(l.h > s.h);
    assert!(ink_in(&l, 0, 0, l.w, 16) > 10, "labels drawn");
}

/// A glyph-like 2D cloud in the glyph frame: the "L" scaled to span [-0.48, 0.48].
fn glyph_l(scale: f32) -> Vec<[f32; 3]> {
    letter_l().iter().map(|p| [(p[0] / 0.975 - 0.5) * 0.96 * scale, (p[1] / 0.975 - 0.5) * 0.96 * scale, 0.0]).collect()
}

fn pair_cell(name: &str) -> Cell {
    Cell {
        name: name.into(),
        pictures: vec![Picture::Cloud(glyph_l(1.0), CLOUD_INK), Picture::Cloud(glyph_l(0.5), CLOUD_INK)],
    }
}

#[test]
fn grid_sheet_is_a_grid_of_cells() {
    let headers = ["input", "output"];
    let style = SheetStyle { title: "G → R, test set", headers: &headers, per_row: 8, pic: 64, arrow: true };
    let cells: Vec<Cell> = (0..13).map(|i| pair_cell(&format!("face{i}"))).collect();
    let lay = sheet_layout(&style, 13, 2);
    // Two pictures and an arrow gap a cell; 8 cells a row, so 2 rows for 13.
    assert_eq!(lay.cell_w, 2 * 64 + 18);
    assert_eq!(lay.w, 2 * 12 + 8 * lay.cell_w + 7 * 18);
    assert_eq!(lay.cells.len(), 13);
    let rows: std::collections::BTreeSet<u32> = lay.cells.iter().map(|c| c.1).collect();
    assert_eq!(rows.len(), 2, "13 cells at 8 a row make 2 rows");
    assert_eq!(lay.cells[8].0, lay.cells[0].0, "the ninth cell starts the second row");
    assert!(lay.cells[8].1 >= lay.cells[0].1 + 64 + 20);
    let sheet = grid_sheet(&style, &cells);
    assert_eq!((sheet.w, sheet.h), (lay.w, lay.h));
    assert!(sheet.h < 2 * sheet.w / 3, "wide, not one tall column: {}x{}", sheet.w, sheet.h);
    // Title and headers above the first row are drawn.
    assert!(ink_in(&sheet, 0, 0, sheet.w, 30) > 50, "title");
    let (x0, y0) = lay.cells[0];
    assert!(ink_in(&sheet, x0, y0 - 18, x0 + 64, y0 - 1) > 20, "header over the input column");
    // Every cell's two pictures hold ink, the last row's empty slots are blank.
    for &(x, y) in &lay.cells {
        assert!(ink_in(&sheet, x + 2, y + 2, x + 62, y + 62) > 50, "input at {x},{y}");
        let ox = x + 64 + 18;
        assert!(ink_in(&sheet, ox + 2, y + 2, ox + 62, y + 62) > 20, "output at {ox},{y}");
    }
    let (lx, ly) = lay.cells[12];
    assert_eq!(ink_in(&sheet, lx + lay.cell_w + 20, ly, sheet.w - 12, ly + 64), 0, "no cells after the 13th");
    // Deterministic.
    assert_eq!(grid_sheet(&style, &cells), sheet);
    // Fewer cells than a row: one row of just those cells.
    let one = sheet_layout(&style, 3, 2);
    assert_eq!(one.w, 2 * 12 + 3 * one.cell_w + 2 * 18);
}

#[test]
fn names_are_written_under_their_cells() {
    let style = SheetStyle { title: "", headers: &[], per_row: 4, pic: 64, arrow: false };
    let mut cells: Vec<Cell> = (0..4).map(|i| pair_cell(&format!("Face-{i}"))).collect();
    cells[2].name = String::new();
    let lay = sheet_layout(&style, 4, 2);
    let sheet = grid_sheet(&style, &cells);
    for (i, &(x, y)) in lay.cells.iter().enumerate() {
        let ink = ink_in(&sheet, x, y + lay.name_dy, x + lay.cell_w, y + lay.name_dy + 16);
        if i == 2 {
            assert_eq!(ink, 0, "a cell without a name has nothing under it");
        } else {
            assert!(ink > 30, "name of cell {i} drawn: {ink} pixels");
        }
    }
    // A long name is shortened to its cell's width, not drawn over the next cell.
    let long = vec![Cell { name: "W".repeat(80), ..pair_cell("") }, pair_cell("")];
    let sheet = grid_sheet(&style, &long);
    let (x1, y1) = lay.cells[1];
    assert_eq!(ink_in(&sheet, x1 - 4, y1 + lay.name_dy, x1 + lay.cell_w, y1 + lay.name_dy + 16), 0);
}

#[test]
fn a_third_picture_shows_the_ground_truth() {
    // The ground truth as an image: a square in a 256 frame.
    let mut gt = Image::new(256, 256, WHITE);
    gt.fill_rect(64, 64, 192, 192, TRUTH_INK);
    let mut cells = vec![pair_cell("a"), pair_cell("b")];
    cells[0].pictures.push(Picture::Image(gt));
    cells[1].pictures.push(Picture::Missing);
    let headers = ["input", "output", "ground truth"];
    let style = SheetStyle { title: "t", headers: &headers, per_row: 2, pic: 64, arrow: true };
    let lay = sheet_layout(&style, 2, 3);
    assert_eq!(lay.cell_w, 3 * 64 + 18 + 4);
    let sheet = grid_sheet(&style, &cells);
    assert_eq!((sheet.w, sheet.h), (lay.w, lay.h));
    let third = |i: usize| (lay.cells[i].0 + 2 * 64 + 18 + 4, lay.cells[i].1);
    let (tx, ty) = third(0);
    assert_eq!(sheet.get(tx + 32, ty + 32), Some(TRUTH_INK), "square fitted into the third picture");
    assert_eq!(sheet.get(tx + 4, ty + 4), Some(WHITE));
    let (mx, my) = third(1);
    let pale = sheet.get(mx + 32, my + 32).unwrap();
    assert!(pale != WHITE && pale[0] > 230, "a missing truth is a pale box: {pale:?}");
}

#[test]
fn a_cell_draws_its_clouds_in_one_frame() {
    // A glyph-frame input: the glyph frame, so a half-size output stays half size.
    let (full, half) = (glyph_l(1.0), glyph_l(0.5));
    assert_eq!(common_view(&[&full, &half]), View::GLYPH);
    let a = render_cloud_in(&half, 100, &View::GLYPH, CLOUD_INK);
    assert_eq!(ink_in(&a, 0, 0, 100, 20), 0, "half-size L leaves the top of the frame blank");
    assert!(ink_in(&a, 20, 20, 80, 80) > 100);
    // Clouds outside the glyph frame: the square around all of them.
    let big: Vec<[f32; 3]> = full.iter().map(|p| [p[0] * 10.0 + 3.0, p[1] * 10.0, 0.0]).collect();
    let v = common_view(&[&big, &full]);
    assert!(v.half > 5.0 && v.cx > 0.5, "{v:?}");
    // Thin strokes stay thin: the dot radius follows the point spacing.
    let dense: Vec<[f32; 3]> = (0..400).map(|i| [-0.4 + 0.8 * i as f32 / 400.0, 0.0, 0.0]).collect();
    let line = render_cloud_in(&dense, 200, &View::GLYPH, CLOUD_INK);
    let rows = (0..200).filter(|&y| ink_in(&line, 50, y, 150, y + 1) > 0).count();
    assert!(rows <= 4, "a dense line is drawn thin, got {rows} rows");
}

#[test]
fn truth_pictures_come_from_png_then_ply() {
    let d = tmp_dir("truth");
    let mask: Vec<bool> = (0..256).map(|i| (4..12).contains(&(i % 16)) && (4..12).contains(&(i / 16))).collect();
    logan_gpu::io::glyph::write_mask_png(&d.join("a.png"), &mask, 16).unwrap();
    logan_gpu::io::ply::write_ply(&d.join("a.ply"), &letter_l()).unwrap();
    logan_gpu::io::ply::write_ply(&d.join("b.ply"), &letter_l()).unwrap();
    match truth_picture(&d, "a").unwrap() {
        Picture::Image(im) => assert_eq!((im.w, im.get(8, 8), im.get(1, 1)), (16, Some(TRUTH_INK), Some(WHITE))),
        p => panic!("the PNG wins over the PLY: {p:?}"),
    }
    assert!(matches!(truth_picture(&d, "b").unwrap(), Picture::Cloud(c, _) if c.len() == letter_l().len()));
    assert!(matches!(truth_picture(&d, "none").unwrap(), Picture::Missing));
    std::fs::write(d.join("c.png"), b"\x89PNG\r\n\x1a\nnot really").unwrap();
    let e = truth_picture(&d, "c").unwrap_err();
    assert!(e.to_string().contains("c.png"), "{e}");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn text_draws_measures_and_shortens() {
    assert!(font_ok(), "the embedded font parses");
    let mut img = Image::new(200, 24, WHITE);
    let w = img.text(2, 2, "Abc 0.5e-3", 14.0, BLACK);
    assert_eq!(w, text_width("Abc 0.5e-3", 14.0));
    assert!(w > 50 && w < 120, "{w}");
    assert!(ink_in(&img, 0, 0, 200, 24) > 60);
    assert_eq!(ink_in(&img, (w + 4) as u32, 0, 200, 24), 0, "nothing past the measured width");
    assert!(text_width("WWWW", 14.0) > text_width("iiii", 14.0));
    let short = fit_text("a-very-long-font-name-Bold-Italic", 13.0, 80);
    assert!(short.ends_with('…') && text_width(&short, 13.0) <= 80, "{short}");
    assert_eq!(fit_text("ok", 13.0, 80), "ok");
    // Turned text is taller than wide.
    let mut up = Image::new(30, 200, WHITE);
    let h = up.text_up(4, 4, "loss per epoch", 14.0, BLACK);
    assert!(h > 60);
    assert!(ink_in(&up, 0, 4, 30, 4 + h as u32) > 60);
    assert_eq!(ink_in(&up, 0, 8 + h as u32, 30, 200), 0);
}

fn dark_in(img: &Image, r: Rect) -> usize {
    let mut n = 0;
    for y in r[1]..r[3] {
        for x in r[0]..r[2] {
            if img.get(x, y).is_some_and(|c| c[0] < 120 && c[1] < 120 && c[2] < 120) {
                n += 1;
            }
        }
    }
    n
}

fn colour_count(img: &Image, r: Rect, c: [u8; 3]) -> (usize, u32) {
    // (pixels of colour c inside r, rows spanned by them)
    let (mut n, mut lo, mut hi) = (0, u32::MAX, 0);
    for y in r[1]..r[3] {
        for x in r[0]..r[2] {
            if img.get(x, y) == Some(c) {
                n += 1;
                lo = lo.min(y);
                hi = hi.max(y);
            }
        }
    }
    (n, if n > 0 { hi - lo + 1 } else { 0 })
}

#[test]
fn each_quantity_fills_its_own_panel() {
    // The translator loss starts 70 times above the others: in one shared axis they would be
    // flat lines at the bottom.
    let critic: Vec<f32> = (0..100).map(|i| -0.5 - 1.5 * (1.0 - (-(i as f32) / 20.0).exp())).collect();
    let trans: Vec<f32> = (0..100).map(|i| 140.0 * (-(i as f32) / 8.0).exp() + 3.0).collect();
    let wass: Vec<f32> = (0..100).map(|i| 0.5 + (-(i as f32) / 30.0).exp()).collect();
    let chart = Chart {
        title: "translator training",
        x_label: "epoch",
        x_first: 1.0,
        panels: vec![
            Panel { title: "critic loss", y_label: "critic", series: vec![("critic", &critic)] },
            Panel { title: "translator loss", y_label: "translator", series: vec![("translator", &trans)] },
            Panel { title: "Wasserstein estimate", y_label: "W", series: vec![("W", &wass)] },
        ],
    };
    let (img, rects) = draw_chart(&chart);
    assert_eq!(rects.len(), 3);
    for (k, r) in rects.iter().enumerate() {
        assert!(r[3] <= img.h && r[2] <= img.w);
        if k > 0 {
            assert!(r[1] >= rects[k - 1][3], "panels do not overlap");
        }
        let (n, rows) = colour_count(&img, *r, PALETTE[k]);
        assert!(n > 200, "panel {k} drawn in its colour: {n}");
        assert!(rows as f32 > 0.6 * (r[3] - r[1]) as f32, "panel {k}'s curve spans its panel: {rows} rows");
        // The y axis title sits left of the tick labels.
        assert!(ink_in(&img, 0, r[1], 30, r[3]) > 50, "panel {k} has a y axis title");
    }
    // The x axis title under the last panel.
    assert!(ink_in(&img, 0, rects[2][3] + 30, img.w, img.h) > 30);
    let d = tmp_dir("panels");
    plot_chart(&chart, &d.join("c.png")).unwrap();
    assert_eq!(read_png_raw(&d.join("c.png")).0, img.w);
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn charts_of_odd_series_do_not_fail() {
    let constant = [2.5f32; 40];
    let nan = [f32::NAN; 10];
    let mixed = [1e-4f32, 1e-3, f32::NAN, 1.0, 10.0, f32::INFINITY, 100.0];
    let one = [7.0f32];
    let chart = Chart {
        title: "odd",
        x_label: "iteration",
        x_first: 0.0,
        panels: vec![
            Panel { title: "constant", y_label: "c", series: vec![("c", &constant)] },
            Panel { title: "NaN", y_label: "n", series: vec![("n", &nan)] },
            Panel { title: "empty", y_label: "e", series: vec![("e", &[])] },
            Panel { title: "mixed", y_label: "m", series: vec![("m", &mixed)] },
            Panel { title: "one value", y_label: "o", series: vec![("o", &one)] },
            Panel { title: "none", y_label: "", series: vec![] },
        ],
    };
    let (img, rects) = draw_chart(&chart);
    assert_eq!(rects.len(), 6);
    let (n, rows) = colour_count(&img, rects[0], PALETTE[0]);
    assert!(n > 100 && rows <= 3, "a constant series is one flat line: {n} px, {rows} rows");
    let c = rects[0];
    let mid = (c[1] + c[3]) / 2;
    assert!(colour_count(&img, [c[0], mid - 4, c[2], mid + 4], PALETTE[0]).0 > 100, "drawn mid-panel");
    for k in [1, 2, 5] {
        let r = rects[k];
        assert!(dark_in(&img, [r[0] + 5, r[1] + 5, r[2] - 5, r[3] - 5]) > 20, "panel {k} says 'no data'");
    }
    assert!(colour_count(&img, rects[3], PALETTE[3]).0 > 60, "finite values of a mixed series are drawn");
    assert!(colour_count(&img, rects[4], PALETTE[4]).0 > 10, "a one-value series is a dot");
    let (empty, r) = draw_chart(&Chart { title: "", x_label: "", x_first: 1.0, panels: vec![] });
    assert!(r.is_empty() && empty.w > 0 && empty.h > 0);
}

#[test]
fn bar_charts_are_written() {
    let d = tmp_dir("bars");
    let labels = BarLabels { title: "change", x_label: "code dimension", y_label: "mean |T(z) - z|" };
    let v: Vec<f32> = (0..256).map(|i| ((i * 37) % 101) as f32).collect();
    bar_chart(&v, 64, &labels, &d.join("bars.png")).unwrap();
    let (_, _, data) = read_png_raw(&d.join("bars.png"));
    let hi = data.chunks(3).filter(|c| c[0] == PALETTE[1][0] && c[1] == PALETTE[1][1] && c[2] == PALETTE[1][2]).count();
    assert!(hi > 100, "top bars highlighted");
    bar_chart(&[], 3, &labels, &d.join("empty.png")).unwrap();
    bar_chart(&[f32::NAN, 1.0], 1, &labels, &d.join("nan.png")).unwrap();
    std::fs::remove_dir_all(&d).unwrap();
}
