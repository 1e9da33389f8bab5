//! `logan-gpu data fonts`: the steps in order.

use super::{
    build_pair_sides, classify, fetch_debian_fonts, info, read_package_list, scan_faces_with, select_faces, PairKind,
    PairOptions, Report, ScanOptions,
};
use crate::error::{Error, Result};
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Arguments of `logan-gpu data fonts`.
#[derive(Clone, Debug)]
pub struct FontsArgs {
    /// Debian package list (one name a line); `None` = scan `font_dirs` only.
    pub list: Option<PathBuf>,
    /// Extra font folders or files to scan (e.g. /usr/share/fonts).
    pub font_dirs: Vec<PathBuf>,
    /// Where .deb files and extracted fonts go (kept between runs).
    pub work_dir: PathBuf,
    /// "G-R", "Thin-Thick", "Regular-Italic" or "Wide-Narrow".
    pub pair: String,
    /// Letters for style pairs ("" = A-Z).
    pub letters: String,
    /// Points per shape.
    pub points: usize,
    /// At most this many faces, spread over split groups (style pairs: a side); `None` = all.
    pub max_fonts: Option<usize>,
    /// Output root; the pair goes to `<out>/<A>-<B>`.
    pub out: PathBuf,
    pub test_fraction: f32,
    pub seed: u64,
    /// Time budget per face while scanning, seconds.
    pub face_timeout_s: f32,
}

impl Default for FontsArgs {
    fn default() -> Self {
        FontsArgs {
            list: None,
            font_dirs: Vec::new(),
            work_dir: std::env::temp_dir().join("logan-fonts"),
            pair: "G-R".into(),
            letters: String::new(),
            points: 2048,
            max_fonts: None,
            out: PathBuf::from("data"),
            test_fraction: 1.0 / 6.0,
            seed: 0,
            face_timeout_s: 10.0,
        }
    }
}

/// `logan-gpu data fonts`: fetch (when `list` is given), scan, select, build; progress on
/// stderr; returns the build report (also printed).
pub fn run_fonts_command(args: &FontsArgs) -> Result<Report> {
    let t0 = Instant::now();
    let kind = PairKind::parse(&args.pair, &args.letters)?;
    if !(0.0..1.0).contains(&args.test_fraction) {
        return Err(Error::new(format!("test fraction {}: must be in [0, 1)", args.test_fraction)));
    }
    let mut dirs = args.font_dirs.clone();
    if let Some(list) = &args.list {
        info(format!("fetching the packages of {} into {}", list.display(), args.work_dir.display()));
        let files = fetch_debian_fonts(list, &args.work_dir)?;
        info(format!("{} font files ({:.0} s)", files.len(), t0.elapsed().as_secs_f64()));
        let pkgs = read_package_list(list)?;
        dirs.extend(pkgs.iter().map(|p| args.work_dir.join("fonts").join(p)).filter(|d| d.is_dir()));
    }
    if dirs.is_empty() {
        return Err(Error::new("data fonts: nothing to scan: give a package list or font folders"));
    }
    let opts =
        ScanOptions { face_timeout: Duration::from_secs_f32(args.face_timeout_s.max(0.1)), ..ScanOptions::default() };
    let (faces, _) = scan_faces_with(&dirs, &opts);
    if faces.is_empty() {
        return Err(Error::new("data fonts: no usable faces found"));
    }
    // Content pairs: at most max_fonts faces. Style pairs: at most max_fonts a side, chosen
    // after classifying all faces (so the split statistics come from the whole collection).
    let (mut a, mut b) = classify(&faces, &kind);
    if let Some(m) = args.max_fonts {
        let (na, nb) = (a.len(), b.len());
        a = select_faces(&a, m, args.seed);
        b = select_faces(&b, m, args.seed ^ 1);
        if let PairKind::Content(..) = kind {
            info(format!("selected {} of {na} faces", a.len()));
        } else {
            info(format!("selected {} of {na} / {} of {nb} faces", a.len(), b.len()));
        }
    }
    let opts =
        PairOptions { out_root: &args.out, points: args.points, test_fraction: args.test_fraction, seed: args.seed };
    let rep = build_pair_sides(&a, &b, &kind, &opts)?;
    info(format!("built {rep} (total {:.0} s)", t0.elapsed().as_secs_f64()));
    Ok(rep)
}
