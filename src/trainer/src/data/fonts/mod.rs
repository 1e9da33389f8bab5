//! The font data set builder (`logan-gpu data fonts`): Debian font packages -> faces ->
//! rendered capital letters -> point clouds in the release's pair layout.
//!
//! Steps, each usable alone:
//! 1. [`fetch_debian_fonts`]: `apt-get download` each package of a list, extract only the
//!    font files (.ttf/.otf/.ttc/.otc) into `<work_dir>/fonts/<package>/`.
//! 2. [`scan_faces`]: load every face with `ab_glyph` (collections by index), read its names
//!    from the raw 'name' table, drop duplicates (same PostScript name, or identical 64x64
//!    letters), keep faces whose A-Z all have outlines and whose letters pass a shape check
//!    (connected ink pieces and holes of O B D I L T P Q), and measure style statistics. Broken
//!    or slow faces are skipped with a warning: every face runs in its own thread, under
//!    `catch_unwind`, with a time budget.
//! 3. [`render_glyph`]: a letter as in the paper, 256 x 256, longest bounding-box edge =
//!    248 px, centred; [`sample_glyph`]: points uniform over its inked pixels.
//! 4. [`build_pair`]: a content pair (letter A vs letter B from the same fonts, with ground
//!    truth) or a style pair (thin/thick, regular/italic, wide/narrow), split into train and
//!    test by design group (font family, joined with look-alike faces of other families),
//!    deterministic from a seed.
//!
//! Coordinates: a pixel (col, row) of a `size` mask covers x in [col, col+1)/size - 0.5,
//! y in 0.5 - [row, row+1)/size (y up), z = 0.

mod command;
mod debian;
mod glyph;
mod pairs;
mod scan;
mod sfnt;

pub use command::*;
pub use debian::*;
pub use glyph::*;
pub use pairs::*;
pub use scan::*;
pub use sfnt::*;

/// Image size of a rendered letter (the paper's 256).
pub const GLYPH_SIZE: usize = 256;
/// Longest bounding-box edge of a rendered letter at 256 px (the paper's 248).
pub const GLYPH_EXTENT: f32 = 248.0;
/// Letters whose connected ink pieces and holes are checked: (letter, pieces, holes).
/// P and Q also catch Symbol-encoded fonts that put Greek letters on A-Z (P -> Pi,
/// Q -> Theta). At most one of these may fail.
pub const SHAPE_CHECKS: [(char, usize, usize); 8] =
    [('O', 1, 1), ('B', 1, 2), ('D', 1, 1), ('I', 1, 0), ('L', 1, 0), ('T', 1, 0), ('P', 1, 1), ('Q', 1, 1)];
/// Faces whose family or PostScript name contains one of these (any case) are not letters.
pub const NON_TEXT_NAMES: [&str; 6] = ["symbol", "dingbat", "wingding", "webding", "ornament", "emoji"];
/// Letters the style statistics (stroke width) and look-alike grouping are measured on.
pub const STAT_LETTERS: &str = "BDEHILNOT";

fn warn(msg: impl AsRef<str>) {
    eprintln!("[fonts] warning: {}", msg.as_ref());
}

fn info(msg: impl AsRef<str>) {
    eprintln!("[fonts] {}", msg.as_ref());
}
