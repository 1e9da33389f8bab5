//! The font data builder: rendering, shape check, names, sampling, pairs. No network.

use logan_gpu::data::fonts::*;
use rand::rngs::StdRng;
use rand::SeedableRng;
use std::path::{Path, PathBuf};

fn test_font() -> Option<PathBuf> {
    let bundled = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../data/test-fonts/DejaVuSans.ttf");
    [bundled, PathBuf::from("/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf")].into_iter().find(|p| p.is_file())
}

macro_rules! need_font {
    () => {
        match test_font() {
            Some(p) => p,
            None => {
                eprintln!("SKIPPED: no test font (data/test-fonts/DejaVuSans.ttf) found");
                return;
            }
        }
    };
}

fn tmp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("logan-fonts-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn load(p: &Path) -> ab_glyph::FontVec {
    ab_glyph::FontVec::try_from_vec(std::fs::read(p).unwrap()).unwrap()
}

#[test]
fn shape_check_on_o_and_b() {
    let p = need_font!();
    let font = load(&p);
    let o = render_glyph(&font, 'O', 256).unwrap();
    let b = render_glyph(&font, 'B', 256).unwrap();
    assert_eq!(o.pieces_and_holes(10, 10), (1, 1));
    assert_eq!(b.pieces_and_holes(10, 10), (1, 2));
    check_letter_shape(&o, 1, 1).unwrap();
    check_letter_shape(&b, 1, 2).unwrap();
    assert!(check_letter_shape(&o, 1, 0).is_err());
    for (ch, pieces, holes) in SHAPE_CHECKS {
        let m = render_glyph(&font, ch, 256).unwrap();
        check_letter_shape(&m, pieces, holes).unwrap_or_else(|e| panic!("{ch}: {e}"));
    }
}

#[test]
fn outline_only_letters_fail_the_shape_check() {
    // An O drawn as an outline: two concentric rings = 2 pieces, 2 holes.
    let mut m = GlyphMask::new(128);
    for r in 0..128 {
        for c in 0..128 {
            let (x, y) = (c as f32 - 64.0, r as f32 - 64.0);
            let d = (x * x + y * y).sqrt();
            if (56.0..60.0).contains(&d) || (40.0..44.0).contains(&d) {
                m.ink[r * 128 + c] = true;
            }
        }
    }
    assert_eq!(m.pieces_and_holes(4, 4), (2, 2));
    assert!(check_letter_shape(&m, 1, 1).is_err());
}

#[test]
fn rendering_fits_248_pixels_centred() {
    let p = need_font!();
    let font = load(&p);
    for ch in ['G', 'R', 'I', 'M', 'W'] {
        let m = render_glyph(&font, ch, 256).unwrap();
        let (c0, r0, c1, r1) = m.bbox().unwrap();
        let (w, h) = (c1 - c0 + 1, r1 - r0 + 1);
        assert!((246..=250).contains(&w.max(h)), "{ch}: {w}x{h}");
        let (cx, cy) = ((c0 + c1 + 1) as f32 / 2.0, (r0 + r1 + 1) as f32 / 2.0);
        assert!((cx - 128.0).abs() <= 1.5 && (cy - 128.0).abs() <= 1.5, "{ch}: centre {cx},{cy}");
    }
    assert!(render_glyph(&font, '\u{10FFFF}', 256).is_none());
}

#[test]
fn names_and_style_stats() {
    let p = need_font!();
    let data = std::fs::read(&p).unwrap();
    assert_eq!(face_count(&data), 1);
    let n = face_names(&data, 0);
    assert_eq!(n.postscript.as_deref(), Some("DejaVuSans"));
    assert_eq!(n.family.as_deref(), Some("DejaVu Sans"));
    let (stats, _) = analyse_face(&load(&p)).unwrap();
    assert!(stats.slant_deg.abs() < 1.0, "{stats:?}");
    assert!(stats.stroke > 0.04 && stats.stroke < 0.2, "{stats:?}");
    assert!(stats.width_ratio > 0.5 && stats.width_ratio < 1.2, "{stats:?}");
    // Garbage does not panic.
    assert_eq!(face_names(b"ttcf\0\0", 0), FaceNames::default());
    assert_eq!(face_names(&data[..40], 0), FaceNames::default());
}

#[test]
fn oblique_face_is_slanted() {
    let p = PathBuf::from("/usr/share/fonts/truetype/dejavu/DejaVuSans-Oblique.ttf");
    if !p.is_file() {
        eprintln!("SKIPPED: {} not on this machine", p.display());
        return;
    }
    let (stats, _) = analyse_face(&load(&p)).unwrap();
    assert!(stats.slant_deg > 6.0, "{stats:?}");
}

#[test]
fn sampling_stays_on_ink() {
    let p = need_font!();
    let m = render_glyph(&load(&p), 'R', 256).unwrap();
    let mut rng = StdRng::seed_from_u64(1);
    let pts = sample_glyph(&m, 2048, &mut rng);
    assert_eq!(pts.len(), 2048);
    for q in &pts {
        assert_eq!(q[2], 0.0);
        assert!(q[0] >= -0.5 && q[0] < 0.5 && q[1] > -0.5 && q[1] <= 0.5);
        let c = ((q[0] + 0.5) * 256.0).floor() as usize;
        let r = ((0.5 - q[1]) * 256.0).floor() as usize;
        assert!(m.ink[r.min(255) * 256 + c.min(255)], "point {q:?} off the ink");
    }
    // Deterministic from the RNG; an empty mask gives nothing; more points than pixels works.
    let again = sample_glyph(&m, 2048, &mut StdRng::seed_from_u64(1));
    assert_eq!(pts, again);
    assert!(sample_glyph(&GlyphMask::new(8), 10, &mut rng).is_empty());
    let mut tiny = GlyphMask::new(8);
    tiny.ink[9] = true;
    assert_eq!(sample_glyph(&tiny, 5, &mut rng).len(), 5);
}

#[test]
fn pair_kinds_parse() {
    assert_eq!(PairKind::parse("G-R", "").unwrap(), PairKind::Content('G', 'R'));
    assert_eq!(PairKind::parse("thin-thick", "AB").unwrap(), PairKind::ThinThick(vec!['A', 'B']));
    match PairKind::parse("Regular-Italic", "").unwrap() {
        PairKind::RegularItalic(l) => assert_eq!(l.len(), 26),
        k => panic!("{k:?}"),
    }
    assert!(PairKind::parse("G-G", "").is_err());
    assert!(PairKind::parse("G", "").is_err());
    assert!(PairKind::parse("g-r", "").is_err());
    assert!(PairKind::parse("Wide-Narrow", "a").is_err());
}

#[test]
fn broken_fonts_are_skipped_not_fatal() {
    let p = need_font!();
    let d = tmp_dir("broken");
    std::fs::write(d.join("garbage.ttf"), vec![7u8; 5000]).unwrap();
    let data = std::fs::read(&p).unwrap();
    std::fs::write(d.join("truncated.ttf"), &data[..data.len() / 3]).unwrap();
    let mut header_only = data[..2000].to_vec();
    header_only.resize(data.len(), 0);
    std::fs::write(d.join("zeroed.ttf"), &header_only).unwrap();
    std::fs::write(d.join("empty.otf"), b"").unwrap();
    std::fs::write(d.join("collection.ttc"), b"ttcf\0\x01\0\0\0\0\0\x02\0\0\0\x10\0\0\0\x20").unwrap();
    std::fs::copy(&p, d.join("good.ttf")).unwrap();
    let opts = ScanOptions { progress: false, ..ScanOptions::default() };
    let (faces, rep) = scan_faces_with(&[d.clone(), d.join("missing")], &opts);
    assert_eq!(faces.len(), 1, "{rep:?}");
    assert_eq!(faces[0].postscript, "DejaVuSans");
    assert!(rep.rejects.len() >= 4, "{rep:?}");
    std::fs::remove_dir_all(&d).unwrap();
}

/// Reads our binary PLY: the header's vertex count and the floats.
fn read_points(p: &Path) -> Vec<[f32; 3]> {
    let b = std::fs::read(p).unwrap();
    let end = b.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
    let head = String::from_utf8_lossy(&b[..end]);
    assert!(head.starts_with("ply\nformat binary_little_endian 1.0\n"), "{head}");
    let n: usize = head.lines().find_map(|l| l.strip_prefix("element vertex ")).unwrap().trim().parse().unwrap();
    let body = &b[end..];
    assert_eq!(body.len(), n * 12);
    body.chunks(12)
        .map(|c| {
            let f = |i: usize| f32::from_le_bytes([c[i], c[i + 1], c[i + 2], c[i + 3]]);
            [f(0), f(4), f(8)]
        })
        .collect()
}

#[test]
fn content_pair_layout_and_ground_truth() {
    let p = need_font!();
    let d = tmp_dir("pair");
    let opts = ScanOptions { progress: false, ..ScanOptions::default() };
    let (faces, _) = scan_faces_with(std::slice::from_ref(&p), &opts);
    assert_eq!(faces.len(), 1);
    let kind = PairKind::Content('G', 'R');
    // Everything in test (fraction 0.99 of one face rounds to one).
    let rep =
        build_pair(&faces, &kind, &PairOptions { out_root: &d, points: 64, test_fraction: 0.99, seed: 3 }).unwrap();
    let pair = d.join("G-R");
    assert_eq!(rep.pair_dir, pair);
    for sub in ["G_train", "G_test", "R_train", "R_test", "gt_G_test", "gt_R_test"] {
        assert!(pair.join(sub).is_dir(), "{sub}");
    }
    let g = read_points(&pair.join("G_test/DejaVuSans.ply"));
    let gt_r = read_points(&pair.join("gt_R_test/DejaVuSans.ply"));
    let r = read_points(&pair.join("R_test/DejaVuSans.ply"));
    assert_eq!((g.len(), r.len()), (64, 64));
    assert_eq!(gt_r, r, "ground truth of G's test shape = the same font's R");
    assert_eq!(read_points(&pair.join("gt_G_test/DejaVuSans.ply")), g);
    assert!(pair.join("manifest.tsv").is_file());
    // Each cloud has its glyph image beside it, in the same frame: the rendered letter.
    let font = load(&p);
    for (sub, letter) in [("G_test", 'G'), ("R_test", 'R'), ("gt_R_test", 'R'), ("gt_G_test", 'G')] {
        let (ink, size) = logan_gpu::io::glyph::read_mask_png(&pair.join(sub).join("DejaVuSans.png")).unwrap();
        assert_eq!(size, 256, "{sub}");
        assert_eq!(ink, render_glyph(&font, letter, 256).unwrap().ink, "{sub}: glyph image is the rendered {letter}");
    }
    // Every sampled point lies on an inked pixel of its glyph image (same frame).
    let (ink, _) = logan_gpu::io::glyph::read_mask_png(&pair.join("G_test/DejaVuSans.png")).unwrap();
    for q in &g {
        let (c, r) = (((q[0] + 0.5) * 256.0) as usize, ((0.5 - q[1]) * 256.0) as usize);
        assert!(ink[r.min(255) * 256 + c.min(255)], "point {q:?} off the glyph image");
    }
    // Deterministic and rebuildable in place; all in train with fraction 0.
    let rep2 =
        build_pair(&faces, &kind, &PairOptions { out_root: &d, points: 64, test_fraction: 0.0, seed: 3 }).unwrap();
    assert_eq!(read_points(&pair.join("G_train/DejaVuSans.ply")), g, "same seed, same samples");
    assert!(!pair.join("G_test/DejaVuSans.ply").exists(), "old build replaced");
    assert!(rep2.counts.contains(&("G_train".to_string(), 1)));
    // Nothing but the pair folder is left behind.
    let names: Vec<_> = std::fs::read_dir(&d).unwrap().flatten().map(|e| e.file_name()).collect();
    assert_eq!(names.len(), 1, "{names:?}");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn style_pair_needs_both_sides() {
    let p = need_font!();
    let (faces, _) = scan_faces_with(&[p], &ScanOptions { progress: false, ..ScanOptions::default() });
    let d = tmp_dir("style");
    let e = build_pair(
        &faces,
        &PairKind::RegularItalic(vec!['A']),
        &PairOptions { out_root: &d, points: 16, test_fraction: 0.2, seed: 0 },
    )
    .unwrap_err();
    assert!(e.to_string().contains("Regular-Italic"), "{e}");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn command_argument_errors() {
    let a = FontsArgs::default();
    let e = run_fonts_command(&a).unwrap_err();
    assert!(e.to_string().contains("nothing to scan"), "{e}");
    let d = tmp_dir("list");
    let list = d.join("list.txt");
    std::fs::write(&list, "fonts-ok\n# comment\n\nbad name!\n").unwrap();
    let e = read_package_list(&list).unwrap_err();
    assert!(e.to_string().contains("list.txt:4"), "{e}");
    let e = read_package_list(&d.join("none.txt")).unwrap_err();
    assert!(e.to_string().contains("none.txt"), "{e}");
    let bad = FontsArgs { pair: "X".into(), ..FontsArgs::default() };
    assert!(run_fonts_command(&bad).is_err());
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn slow_faces_are_skipped_by_the_time_budget() {
    let p = need_font!();
    // Checking a face takes milliseconds (load + 9 renders); a 1 us budget cannot be met.
    let opts =
        ScanOptions { face_timeout: std::time::Duration::from_micros(1), progress: false, ..ScanOptions::default() };
    let (faces, rep) = scan_faces_with(std::slice::from_ref(&p), &opts);
    assert!(faces.is_empty(), "{rep:?}");
    assert_eq!(rep.rejected.get("timeout"), Some(&1), "{rep:?}");
}
