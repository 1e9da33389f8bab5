//! The paper's image metrics: cloud -> image by neighbourhood hulls, MSE / IOU.

use logan_gpu::data::fonts::{render_glyph, sample_glyph, GlyphMask};
use logan_gpu::metrics::*;
use rand::rngs::StdRng;
use rand::SeedableRng;
use std::path::PathBuf;

/// The bundled test font, else a system DejaVu Sans.
fn test_font() -> Option<PathBuf> {
    let bundled = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../data/test-fonts/DejaVuSans.ttf");
    [bundled, PathBuf::from("/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf")].into_iter().find(|p| p.is_file())
}

#[test]
fn hull_of_a_square_grid() {
    let mut pts = Vec::new();
    for i in 0..5 {
        for j in 0..5 {
            pts.push((10.0 + 2.0 * i as f32, 20.0 + 2.0 * j as f32));
        }
    }
    let hull = convex_hull(&pts);
    assert_eq!(hull.len(), 4, "{hull:?}");
    for c in [(10.0, 20.0), (18.0, 20.0), (18.0, 28.0), (10.0, 28.0)] {
        assert!(hull.contains(&c), "{c:?} in {hull:?}");
    }
    let mut img = vec![false; 40 * 40];
    fill_convex_polygon(&mut img, 40, 40, &hull);
    // Pixel centres (c + 0.5, r + 0.5) inside [10, 18] x [20, 28]: columns 10..=17, rows 20..=27.
    for r in 0..40 {
        for c in 0..40 {
            let want = (10..=17).contains(&c) && (20..=27).contains(&r);
            assert_eq!(img[r * 40 + c], want, "pixel ({c}, {r})");
        }
    }
}

#[test]
fn hull_degenerate_cases() {
    assert!(convex_hull(&[]).is_empty());
    assert_eq!(convex_hull(&[(1.0, 1.0), (1.0, 1.0)]), vec![(1.0, 1.0)]);
    let line = convex_hull(&[(0.0, 0.0), (1.0, 1.0), (2.0, 2.0)]);
    assert_eq!(line.len(), 2);
    let mut img = vec![false; 16];
    fill_convex_polygon(&mut img, 4, 4, &line);
    assert!(img[0] && img[5]);
    // Out-of-frame and non-finite input do not panic.
    fill_convex_polygon(&mut img, 4, 4, &[(-10.0, -10.0), (100.0, -5.0), (50.0, 100.0)]);
    let _ = convex_hull(&[(f32::NAN, 0.0), (1.0, 2.0)]);
}

#[test]
fn mse_iou_identity_and_disjoint() {
    let a: Vec<bool> = (0..256).map(|i| i % 3 == 0).collect();
    assert_eq!(mse_iou(&a, &a), (0.0, 1.0));
    let b: Vec<bool> = a.iter().map(|x| !x).collect();
    assert_eq!(mse_iou(&a, &b), (1.0, 0.0));
    let empty = vec![false; 10];
    assert_eq!(mse_iou(&empty, &empty), (0.0, 1.0));
    let half: Vec<bool> = (0..10).map(|i| i < 5).collect();
    let (mse, iou) = mse_iou(&half, &[true; 10]);
    assert!((mse - 0.5).abs() < 1e-6 && (iou - 0.5).abs() < 1e-6);
}

#[test]
fn cloud_to_image_of_empty_and_single_point() {
    assert!(cloud_to_image(&[], 256, 10.0).iter().all(|&b| !b));
    let img = cloud_to_image(&[[0.0, 0.0, 0.0]], 256, 10.0);
    assert_eq!(img.iter().filter(|&&b| b).count(), 1);
}

/// A synthetic glyph mask: a thick ring plus a bar, fitted like a rendered glyph.
fn synthetic_mask() -> GlyphMask {
    let mut m = GlyphMask::new(256);
    for r in 0..256 {
        for c in 0..256 {
            let (x, y) = (c as f32 + 0.5 - 128.0, r as f32 + 0.5 - 128.0);
            let d = (x * x + y * y).sqrt();
            if (84.0..124.0).contains(&d) || (x.abs() < 20.0 && y.abs() < 124.0) {
                m.ink[r * 256 + c] = true;
            }
        }
    }
    m
}

fn check_round_trip(mask: &GlyphMask, what: &str) {
    let mut rng = StdRng::seed_from_u64(7);
    let cloud = sample_glyph(mask, 2048, &mut rng);
    assert_eq!(cloud.len(), 2048);
    let img = cloud_to_image(&cloud, IMAGE_SIZE, HULL_RADIUS);
    let (mse, iou) = mse_iou(&img, &mask.ink);
    eprintln!("{what}: cloud_to_image vs glyph: MSE {mse:.4} IOU {iou:.4}");
    assert!(iou > 0.8, "{what}: IOU {iou}");
    let img2 = glyph_mask_from_cloud(&cloud, IMAGE_SIZE, HULL_RADIUS);
    let (_, iou2) = mse_iou(&img2, &mask.ink);
    assert!(iou2 > 0.8, "{what}: fixed-frame IOU {iou2}");
}

#[test]
fn cloud_to_image_recovers_a_synthetic_glyph() {
    check_round_trip(&synthetic_mask(), "synthetic");
}

#[test]
fn cloud_to_image_recovers_a_rendered_glyph() {
    let Some(path) = test_font() else {
        eprintln!("SKIPPED: no test font (data/test-fonts/DejaVuSans.ttf) found");
        return;
    };
    let font = ab_glyph::FontVec::try_from_vec(std::fs::read(&path).unwrap()).unwrap();
    for ch in ['G', 'R', 'A'] {
        let mask = render_glyph(&font, ch, 256).unwrap();
        check_round_trip(&mask, &format!("{ch} of {}", path.display()));
    }
}

#[test]
fn hull_radius_scales_with_density() {
    assert_eq!(hull_radius_for_points(2048), 10.0);
    assert_eq!(hull_radius_for_points(512), 20.0);
    assert!(hull_radius_for_points(0).is_finite());
}

#[test]
fn glyph_png_round_trip_and_bad_files() {
    let dir = std::env::temp_dir().join(format!("logan-glyph-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mask = synthetic_mask();
    let p = dir.join("g.png");
    logan_gpu::io::glyph::write_mask_png(&p, &mask.ink, 256).unwrap();
    let (ink, size) = logan_gpu::io::glyph::read_mask_png(&p).unwrap();
    assert_eq!((size, ink), (256, mask.ink.clone()));
    // A mask of the wrong length is refused, and nothing is written.
    let q = dir.join("short.png");
    assert!(logan_gpu::io::glyph::write_mask_png(&q, &mask.ink[..100], 256).is_err());
    assert!(!q.exists());
    // Not a PNG, truncated, not square: one-line errors naming the file.
    std::fs::write(&q, b"not a png").unwrap();
    let bytes = std::fs::read(&p).unwrap();
    let t = dir.join("truncated.png");
    std::fs::write(&t, &bytes[..bytes.len() / 2]).unwrap();
    let r = dir.join("rect.png");
    render_rect(&r);
    for bad in [&q, &t, &r] {
        let e = logan_gpu::io::glyph::read_mask_png(bad).unwrap_err().to_string();
        assert!(e.contains(&bad.display().to_string()) && !e.contains('\n'), "{e}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A 4 x 2 RGB picture (not square).
fn render_rect(path: &std::path::Path) {
    logan_gpu::render::Image::new(4, 2, logan_gpu::render::WHITE).save_png(path).unwrap();
}
