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

fn read_png(path: &Path) -> (u32, u32, Vec<u8>) {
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
    let (w, h, data) = read_png(&p);
    assert_eq!((w, h), (7, 5));
    assert_eq!(data, img.rgb);
    // Only the picture is left in the folder: no temporary file.
    let names: Vec<_> = std::fs::read_dir(d.join("sub")).unwrap().flatten().collect();
    assert_eq!(names.len(), 1);
    // Overwrite works.
    Image::new(3, 3, BLACK).save_png(&p).unwrap();
    assert_eq!(read_png(&p).0, 3);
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
fn strips_and_sheets() {
    let a = Image::new(20, 10, BLACK);
    let b = Image::new(30, 16, BLACK);
    let s = side_by_side(&[a.clone(), b.clone()], &[]);
    assert_eq!((s.w, s.h), (20 + 30 + 3 * 4, 16 + 8));
    let l = side_by_side(&[a.clone(), b.clone()], &["IN", "OUT"]);
    assert!(l.h > s.h);
    assert!(ink_in(&l, 0, 0, l.w, 16) > 10, "labels drawn");
    let sheet = contact_sheet(&[vec![a.clone(), b.clone()], vec![a.clone()]], 32);
    assert_eq!((sheet.w, sheet.h), (2 * 32 + 3 * 2, 2 * 32 + 3 * 2));
    let sheet = contact_sheet_labeled(&[vec![a, b]], 32, &["G"], &["A", "B"]);
    assert!(sheet.w > 70 && sheet.h > 36);
}

#[test]
fn text_draws_digits_and_letters() {
    let mut img = Image::new(100, 12, WHITE);
    let w = img.text(1, 1, "A0-z.", 1, BLACK);
    assert_eq!(w, 30);
    assert!(ink_in(&img, 0, 0, 100, 12) > 20);
}

#[test]
fn charts_are_written() {
    let d = tmp_dir("charts");
    let a: Vec<f32> = (0..200).map(|i| 1.0 / (1.0 + i as f32)).collect();
    let b: Vec<f32> = (0..150).map(|i| 0.5 + 0.1 * (i as f32 * 0.1).sin()).collect();
    let p = d.join("loss.png");
    plot_curves(&[("train", &a), ("test", &b)], "AE loss", &p).unwrap();
    let (w, h, data) = read_png(&p);
    assert!(w > 300 && h > 200);
    let coloured =
        data.chunks(3).filter(|c| c[0] == PALETTE[0][0] && c[1] == PALETTE[0][1] && c[2] == PALETTE[0][2]).count();
    assert!(coloured > 100, "first series drawn in its colour");
    // Log axis, NaNs and empty series do not fail.
    let c = [1e-4f32, f32::NAN, 1.0, 10.0];
    plot_curves(&[("c", &c), ("empty", &[])], "x", &d.join("log.png")).unwrap();
    plot_curves(&[], "nothing", &d.join("none.png")).unwrap();
    let v: Vec<f32> = (0..256).map(|i| ((i * 37) % 101) as f32).collect();
    bar_chart(&v, 64, &d.join("bars.png")).unwrap();
    let (_, _, data) = read_png(&d.join("bars.png"));
    let hi = data.chunks(3).filter(|c| c[0] == PALETTE[1][0] && c[1] == PALETTE[1][1] && c[2] == PALETTE[1][2]).count();
    assert!(hi > 100, "top bars highlighted");
    bar_chart(&[], 3, &d.join("empty.png")).unwrap();
    std::fs::remove_dir_all(&d).unwrap();
}
