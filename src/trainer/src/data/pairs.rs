//! The domain-pair layout of the authors' release:
//! `<root>/<A>-<B>/<A>_train/*.ply`, `<A>_test/`, `<B>_train/`, `<B>_test/`.

use std::collections::BTreeMap;
use std::fmt;
use std::fs;
use std::io::Read;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::io::ply::{read_ply, resample};

/// Which of the two domains.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Domain {
    A,
    B,
}

/// Which split.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Split {
    Train,
    Test,
}

impl fmt::Display for Split {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Split::Train => "train",
            Split::Test => "test",
        })
    }
}

/// One pair folder. `root` is the pair folder itself (`.../<A>-<B>`), not its parent.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PairLayout {
    pub root: PathBuf,
    pub a: String,
    pub b: String,
}

const SPLITS: [Split; 2] = [Split::Train, Split::Test];

fn subdirs(root: &Path, a: &str, b: &str) -> Vec<PathBuf> {
    let mut v = Vec::new();
    for d in [a, b] {
        for s in SPLITS {
            v.push(root.join(format!("{d}_{s}")));
        }
    }
    v
}

impl PairLayout {
    /// Opens a pair folder named `A-B`. Domain names may contain `-`, and the name may
    /// carry a trailing `-tag` (e.g. `chair-table-dense`): every split at a `-` is tried
    /// and the first whose four folders exist wins. Otherwise the error lists what is
    /// missing for the plain split at the first `-`.
    pub fn open(dir: &Path) -> Result<PairLayout> {
        if !dir.is_dir() {
            return Err(Error::new(format!("{}: not a folder", dir.display())));
        }
        let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let parts: Vec<&str> = name.split('-').collect();
        if parts.len() < 2 || parts.iter().any(|p| p.is_empty()) {
            return Err(Error::new(format!(
                "{}: a pair folder is named <A>-<B> (e.g. chair-table), not '{name}'",
                dir.display()
            )));
        }
        // (a, b) candidates: full-name splits first, then ones leaving a trailing tag.
        let mut cands = Vec::new();
        for end in (2..=parts.len()).rev() {
            for mid in 1..end {
                cands.push((parts[..mid].join("-"), parts[mid..end].join("-")));
            }
        }
        for (a, b) in &cands {
            if subdirs(dir, a, b).iter().all(|d| d.is_dir()) {
                return Ok(PairLayout { root: dir.to_path_buf(), a: a.clone(), b: b.clone() });
            }
        }
        let (a, b) = (parts[0].to_string(), parts[1..].join("-"));
        let missing: Vec<String> = subdirs(dir, &a, &b)
            .iter()
            .filter(|d| !d.is_dir())
            .map(|d| d.file_name().unwrap_or_default().to_string_lossy().into_owned())
            .collect();
        Err(Error::new(format!(
            "{}: not a pair folder: missing {} (want {a}_train, {a}_test, {b}_train, {b}_test)",
            dir.display(),
            missing.join(", ")
        )))
    }

    /// Makes `<parent>/<a>-<b>/` and its four folders (existing ones are kept).
    pub fn create(parent: &Path, a: &str, b: &str) -> Result<PairLayout> {
        for n in [a, b] {
            if n.is_empty() || n.contains(['/', '\\']) || n == "." || n == ".." {
                return Err(Error::new(format!("bad domain name '{n}'")));
            }
        }
        let root = parent.join(format!("{a}-{b}"));
        for d in subdirs(&root, a, b) {
            fs::create_dir_all(&d).map_err(|e| Error::new(format!("{}: cannot create folder: {e}", d.display())))?;
        }
        Ok(PairLayout { root, a: a.to_string(), b: b.to_string() })
    }

    /// The domain's name.
    pub fn name(&self, domain: Domain) -> &str {
        match domain {
            Domain::A => &self.a,
            Domain::B => &self.b,
        }
    }

    /// The folder of one domain and split, e.g. `<root>/chair_train`.
    pub fn dir(&self, domain: Domain, split: Split) -> PathBuf {
        self.root.join(format!("{}_{split}", self.name(domain)))
    }

    /// The `*.ply` files of one domain and split ([`crate::io::ply_files`]).
    pub fn files(&self, domain: Domain, split: Split) -> Result<Vec<PathBuf>> {
        crate::io::ply_files(&self.dir(domain, split))
    }
}

/// Reads clouds and resamples each to `n` points (one warning on stderr per distinct
/// size). Each cloud's resampling is seeded by one draw of `rng` (taken once per call)
/// and the cloud's own coordinates, so a shape gets the same points whichever files
/// are loaded with it (`translate` of one file and of its folder agree). A file that cannot be read is an error naming it, or with `skip_bad` a warning
/// and a count. Returns the clouds, the files they came from, and how many were skipped.
/// No readable file at all is an error.
/// A generator seeded by `base` and the bits of a cloud's coordinates (FNV-1a).
fn cloud_rng(base: u64, pts: &[[f32; 3]]) -> rand::rngs::StdRng {
    let mut h = 0xcbf2_9ce4_8422_2325u64 ^ base;
    for v in pts.iter().flatten() {
        h = (h ^ v.to_bits() as u64).wrapping_mul(0x0000_0100_0000_01b3);
    }
    rand::SeedableRng::seed_from_u64(h)
}

#[allow(clippy::type_complexity)]
pub fn load_clouds(
    files: &[PathBuf],
    n: usize,
    skip_bad: bool,
    rng: &mut impl rand::Rng,
) -> Result<(Vec<Vec<[f32; 3]>>, Vec<PathBuf>, usize)> {
    if n == 0 {
        return Err(Error::new("load_clouds: zero points per cloud asked for"));
    }
    let mut clouds = Vec::with_capacity(files.len());
    let mut used = Vec::with_capacity(files.len());
    let mut skipped = 0usize;
    let mut resized: BTreeMap<usize, usize> = BTreeMap::new();
    let base: u64 = rng.random();
    for f in files {
        match read_ply(f) {
            Ok(pts) => {
                let pts = if pts.len() != n {
                    *resized.entry(pts.len()).or_default() += 1;
                    resample(&pts, n, &mut cloud_rng(base, &pts))
                } else {
                    pts
                };
                clouds.push(pts);
                used.push(f.clone());
            }
            Err(e) if skip_bad => {
                eprintln!("warning: skipping {e}");
                skipped += 1;
            }
            Err(e) => return Err(e),
        }
    }
    for (size, count) in resized {
        let files = if count == 1 { "file" } else { "files" };
        let how = match (size < n, n.is_multiple_of(size.max(1))) {
            (true, true) => format!(" (each point {} times: {size} distinct points a shape)", n / size),
            (true, false) => {
                format!(" (each point {} or {} times: {size} distinct points a shape)", n / size, n / size + 1)
            }
            (false, _) => String::new(),
        };
        eprintln!("warning: {count} {files} had {size} points, resampled to {n}{how}");
    }
    if clouds.is_empty() && !files.is_empty() {
        return Err(Error::new(format!(
            "none of the {} files could be read (first: {})",
            files.len(),
            files[0].display()
        )));
    }
    Ok((clouds, used, skipped))
}

const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
const FNV_PRIME: u64 = 0x0000_0100_0000_01b3;

fn fnv(mut h: u64, bytes: &[u8]) -> u64 {
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(FNV_PRIME);
    }
    h
}

/// FNV-1a 64 of a string (used for deterministic splits and seeds).
pub fn fnv1a(bytes: &[u8]) -> u64 {
    fnv(FNV_OFFSET, bytes)
}

/// A fingerprint of a data set for checkpoints: FNV-1a over, for each file in order, its
/// file name (not the folder, so moving the data keeps the hash), its length and its bytes.
pub fn data_hash(files: &[PathBuf]) -> Result<u64> {
    let mut h = FNV_OFFSET;
    let mut buf = vec![0u8; 1 << 16];
    for f in files {
        let name = f.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        h = fnv(h, name.as_bytes());
        h = fnv(h, &[0]);
        let mut file = fs::File::open(f).map_err(|e| Error::new(format!("{}: {e}", f.display())))?;
        let len = file.metadata().map(|m| m.len()).unwrap_or(0);
        h = fnv(h, &len.to_le_bytes());
        loop {
            let k = file.read(&mut buf).map_err(|e| Error::new(format!("{}: {e}", f.display())))?;
            if k == 0 {
                break;
            }
            h = fnv(h, &buf[..k]);
        }
    }
    Ok(h)
}
