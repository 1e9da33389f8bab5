//! Ground-truth glyph images: the binary letter a font builder rendered, stored as a
//! grayscale PNG (ink black, paper white) beside the cloud sampled from it, in the same
//! 256 x 256 frame (`data::fonts::render_glyph`). `eval` compares outputs with them, as the
//! paper's Table 2 compared with the rendered glyphs.

use crate::error::{Error, Result};
use std::path::{Path, PathBuf};

/// The glyph image beside a cloud: `<dir>/<stem>.png` for `<dir>/<stem>.ply`.
pub fn glyph_path(cloud: &Path) -> PathBuf {
    cloud.with_extension("png")
}

/// Writes a `size` x `size` mask (row-major, top row first) as an 8-bit grayscale PNG,
/// atomically.
pub fn write_mask_png(path: &Path, ink: &[bool], size: usize) -> Result<()> {
    if size == 0 || ink.len() != size * size {
        return Err(Error::new(format!(
            "{}: a {size} x {size} mask needs {} pixels, got {}",
            path.display(),
            size * size,
            ink.len()
        )));
    }
    let px: Vec<u8> = ink.iter().map(|&b| if b { 0 } else { 255 }).collect();
    crate::io::write_png(path, size as u32, size as u32, png::ColorType::Grayscale, &px)
}

/// Reads a glyph PNG as a mask: a pixel is ink when darker than mid-grey (any colour type
/// and depth; alpha, if any, is ignored). Returns the mask and its side; a file that is not
/// a square PNG is an error naming it.
pub fn read_mask_png(path: &Path) -> Result<(Vec<bool>, usize)> {
    let err = |m: String| Error::new(format!("{}: {m}", path.display()));
    let file = std::fs::File::open(path).map_err(|e| err(format!("cannot open: {e}")))?;
    let mut dec = png::Decoder::new(std::io::BufReader::new(file));
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = dec.read_info().map_err(|e| err(format!("not a readable PNG: {e}")))?;
    let (w, h) = (reader.info().width as usize, reader.info().height as usize);
    if w != h || w == 0 || w > 8192 {
        return Err(err(format!("glyph images are square (at most 8192 pixels), this one is {w} x {h}")));
    }
    let mut buf = vec![0u8; reader.output_buffer_size().ok_or_else(|| err("image too large".into()))?];
    let frame = reader.next_frame(&mut buf).map_err(|e| err(format!("truncated or corrupt PNG: {e}")))?;
    let channels = frame.color_type.samples();
    let line = frame.line_size;
    let mut ink = Vec::with_capacity(w * h);
    for r in 0..h {
        for c in 0..w {
            let p = &buf[r * line + c * channels..];
            // Luma of the colour channels (grey: one; RGB: three); alpha is not ink.
            let luma = match channels {
                1 | 2 => p[0] as u32,
                _ => (p[0] as u32 * 299 + p[1] as u32 * 587 + p[2] as u32 * 114) / 1000,
            };
            ink.push(luma < 128);
        }
    }
    Ok((ink, w))
}
