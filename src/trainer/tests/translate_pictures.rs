//! The pictures `translate --test-set` and `reconstruct` write, on a tiny trained run: the
//! contact sheet is a grid (input -> output, and the ground truth where the pair has it),
//! every shape has its own picture, and the reconstruction grid holds one cell per input.

mod common;
use common::{make_ring_bar_pair, tiny_model};
use logan_gpu::config::{AeTrainConfig, TranslatorConfig};
use logan_gpu::data::pairs::{Domain, PairLayout, Split};
use logan_gpu::render::{sheet_layout, Image, SheetStyle, TRUTH_INK};
use logan_gpu::{stage_ae, stage_encode, stage_gan, stage_translate};

fn truth_pixels(img: &Image) -> usize {
    img.rgb.chunks(3).filter(|c| c == &TRUTH_INK).count()
}

/// An 8-bit RGB PNG as written by `Image::save_png`.
fn read_png(path: &std::path::Path) -> Result<Image, png::DecodingError> {
    let mut r = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path)?)).read_info()?;
    let mut rgb = vec![0; r.output_buffer_size().unwrap_or(0)];
    let info = r.next_frame(&mut rgb)?;
    rgb.truncate(info.buffer_size());
    Ok(Image { w: info.width, h: info.height, rgb })
}

#[test]
fn test_set_sheets_are_grids_with_ground_truth() {
    let tmp = std::env::temp_dir().join(format!("logan-pictures-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let n = 64;
    let data = make_ring_bar_pair(&tmp, 8, n);
    let layout = PairLayout::open(&data).unwrap();
    // Ground truth for ring -> bar only: one shape as a cloud, one as a glyph-style image.
    let gt = data.join("gt_bar_test");
    std::fs::create_dir_all(&gt).unwrap();
    let bar = logan_gpu::io::ply::read_ply(&layout.dir(Domain::B, Split::Test).join("s000.ply")).unwrap();
    logan_gpu::io::ply::write_ply(&gt.join("s000.ply"), &bar).unwrap();
    let mask: Vec<bool> =
        (0..256 * 256).map(|i| (120..136).contains(&(i % 256)) && (20..236).contains(&(i / 256))).collect();
    logan_gpu::io::glyph::write_mask_png(&gt.join("s001.png"), &mask, 256).unwrap();

    let run = tmp.join("run");
    let train =
        AeTrainConfig { epochs: 1, batch: 8, lr: 2e-3, seed: 5, checkpoint_every: 1, ..AeTrainConfig::default() };
    let opts = stage_ae::AeOptions::new(data.clone(), run.clone(), tiny_model(n), train.clone());
    stage_ae::train_ae(&opts).unwrap();
    let emd = stage_ae::emd_params(&train);
    stage_encode::encode(&run, &data, false, &emd).unwrap();
    let cfg = TranslatorConfig { epochs: 1, batch: 8, seed: 2, checkpoint_every: 1, ..TranslatorConfig::default() };
    stage_gan::train_translator(&run, &stage_gan::GanOptions { cfg, resume: false, force: false }).unwrap();
    let ae_chart = read_png(&run.join("ae_loss.png")).unwrap();
    let gan_chart = read_png(&run.join("gan_loss.png")).unwrap();
    assert!(gan_chart.h > ae_chart.h, "three panels for the translator, one for the autoencoder");

    let out = tmp.join("translations");
    stage_translate::translate_test_set(&run, &out, false, &emd, false).unwrap();
    let sheet_of = |k: usize, per_row: usize, title: &str| {
        let headers = ["input", "output", "ground truth"];
        let style = SheetStyle { title, headers: &headers[..k], per_row, pic: 96, arrow: true };
        sheet_layout(&style, 2, k)
    };
    // ring -> bar has ground truth: three pictures a cell, the truth in its colour.
    let with = read_png(&out.join("ring-to-bar").join("contact_sheet.png")).unwrap();
    let lay = sheet_of(3, 6, "t");
    assert_eq!((with.w, with.h), (lay.w, lay.h));
    assert!(truth_pixels(&with) > 500, "ground truth drawn: {}", truth_pixels(&with));
    // bar -> ring has none: pairs, nothing in the truth colour.
    let without = read_png(&out.join("bar-to-ring").join("contact_sheet.png")).unwrap();
    let lay = sheet_of(2, 8, "t");
    assert_eq!((without.w, without.h), (lay.w, lay.h));
    assert_eq!(truth_pixels(&without), 0);
    for dir in ["ring-to-bar", "bar-to-ring"] {
        for s in ["s000", "s001"] {
            let one = read_png(&out.join(dir).join(format!("{s}.png"))).unwrap();
            assert!(one.w > 2 * 256 && one.h > 256, "{dir}/{s}.png is the cell at 256 pixels");
        }
        assert!(out.join(dir).join("latent_change.png").is_file());
    }
    // A ground-truth file that is not a picture: an error naming it, before anything is written.
    std::fs::write(gt.join("s001.png"), b"not a png").unwrap();
    let out2 = tmp.join("translations2");
    let e = stage_translate::translate_test_set(&run, &out2, false, &emd, false).unwrap_err().to_string();
    assert!(e.contains("s001.png") && !e.contains('\n'), "{e}");
    assert!(!out2.join("ring-to-bar").exists());

    // reconstruct: one cell of six pictures per input, two cells a row.
    let files: Vec<_> = (0..3).map(|i| layout.dir(Domain::A, Split::Train).join(format!("s{i:03}.ply"))).collect();
    let rec = tmp.join("rec");
    stage_encode::reconstruct(&run, &files, &rec).unwrap();
    let grid = read_png(&rec.join("reconstruction.png")).unwrap();
    let headers = ["input", "from z1", "from z2", "from z3", "from z4", "from z"];
    let lay = sheet_layout(&SheetStyle { title: "t", headers: &headers, per_row: 2, pic: 128, arrow: true }, 3, 6);
    assert_eq!((grid.w, grid.h), (lay.w, lay.h));
    let _ = std::fs::remove_dir_all(&tmp);
}
