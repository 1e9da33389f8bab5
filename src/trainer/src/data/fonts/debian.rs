//! Step 1: `apt-get download` each package of a list and extract only its font files.

use super::{info, warn};
use crate::error::{Context, Error, Result};
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

pub(super) fn is_font_file(p: &Path) -> bool {
    matches!(
        p.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase()).as_deref(),
        Some("ttf" | "otf" | "ttc" | "otc")
    )
}

/// Reads a package list: one name a line; blank lines and `#` comments are skipped.
pub fn read_package_list(list: &Path) -> Result<Vec<String>> {
    let text = fs::read_to_string(list).ctx(list.display())?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let l = line.split('#').next().unwrap_or("").trim();
        if l.is_empty() {
            continue;
        }
        if !l.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '+' | '.' | ':' | '=')) {
            return Err(Error::new(format!("{}:{}: not a Debian package name: {l:?}", list.display(), i + 1)));
        }
        out.push(l.to_string());
    }
    Ok(out)
}

/// Downloads each package of `list` with `apt-get download` into `<work_dir>/debs` (a
/// package whose .deb is already there is not downloaded again; a missing package is
/// skipped with a warning) and extracts only its font files (.ttf, .otf, .ttc, .otc, any
/// case) into `<work_dir>/fonts/<package>/`. Returns every font file found there, sorted.
/// Needs `apt-get` (after `apt-get update`), `dpkg-deb` and `tar`.
pub fn fetch_debian_fonts(list: &Path, work_dir: &Path) -> Result<Vec<PathBuf>> {
    let pkgs = read_package_list(list)?;
    let debs = work_dir.join("debs");
    let fonts = work_dir.join("fonts");
    fs::create_dir_all(&debs).ctx(debs.display())?;
    fs::create_dir_all(&fonts).ctx(fonts.display())?;
    let t0 = Instant::now();
    let mut failed = 0usize;
    for (k, pkg) in pkgs.iter().enumerate() {
        let dest = fonts.join(pkg);
        if dest.join(".extracted").exists() {
            continue;
        }
        let deb = match find_deb(&debs, pkg)? {
            Some(d) => d,
            None => {
                let out = Command::new("apt-get")
                    .arg("download")
                    .arg(pkg)
                    .current_dir(&debs)
                    .stdin(Stdio::null())
                    .output()
                    .ctx("apt-get download: cannot run apt-get")?;
                if !out.status.success() {
                    let msg = String::from_utf8_lossy(&out.stderr);
                    let last = msg.lines().rev().find(|l| l.starts_with("E:")).unwrap_or("failed");
                    warn(format!("package {pkg} skipped: apt-get download: {last}"));
                    failed += 1;
                    continue;
                }
                match find_deb(&debs, pkg)? {
                    Some(d) => d,
                    None => {
                        warn(format!("package {pkg} skipped: no .deb after apt-get download"));
                        failed += 1;
                        continue;
                    }
                }
            }
        };
        if let Err(e) = extract_fonts(&deb, &dest) {
            warn(format!("package {pkg} skipped: {e}"));
            failed += 1;
            continue;
        }
        if (k + 1) % 10 == 0 || k + 1 == pkgs.len() {
            info(format!("fetched {}/{} packages ({:.0} s)", k + 1, pkgs.len(), t0.elapsed().as_secs_f64()));
        }
    }
    if failed > 0 {
        warn(format!("{failed} of {} packages skipped", pkgs.len()));
    }
    let mut files = Vec::new();
    for pkg in &pkgs {
        collect_font_files(&fonts.join(pkg), &mut files);
    }
    files.sort();
    Ok(files)
}

fn find_deb(debs: &Path, pkg: &str) -> Result<Option<PathBuf>> {
    let prefix = format!("{pkg}_");
    let mut found = None;
    for e in fs::read_dir(debs).ctx(debs.display())? {
        let e = e.ctx(debs.display())?;
        let name = e.file_name().to_string_lossy().to_string();
        if name.starts_with(&prefix) && name.ends_with(".deb") {
            found = Some(e.path());
        }
    }
    Ok(found)
}

/// Extracts the font files of one .deb into `dest` (via a temporary folder, then a rename).
fn extract_fonts(deb: &Path, dest: &Path) -> Result<()> {
    let tmp = dest.with_extension("partial");
    let _ = fs::remove_dir_all(&tmp);
    fs::create_dir_all(&tmp).ctx(tmp.display())?;
    let mut dpkg = Command::new("dpkg-deb")
        .arg("--fsys-tarfile")
        .arg(deb)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .ctx(format!("{}: cannot run dpkg-deb", deb.display()))?;
    let pipe = dpkg.stdout.take().ok_or_else(|| Error::new(format!("{}: no dpkg-deb output", deb.display())))?;
    let tar = Command::new("tar")
        .arg("-x")
        .arg("-C")
        .arg(&tmp)
        .arg("--wildcards")
        .arg("--no-anchored")
        .args(["*.ttf", "*.otf", "*.TTF", "*.OTF", "*.ttc", "*.TTC", "*.otc", "*.OTC"])
        .stdin(Stdio::from(pipe))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .output()
        .ctx(format!("{}: cannot run tar", deb.display()))?;
    let st = dpkg.wait().ctx(format!("{}: dpkg-deb", deb.display()))?;
    if !st.success() {
        return Err(Error::new(format!("{}: dpkg-deb --fsys-tarfile failed ({st})", deb.display())));
    }
    let mut n = Vec::new();
    collect_font_files(&tmp, &mut n);
    if !tar.status.success() && n.is_empty() {
        let msg = String::from_utf8_lossy(&tar.stderr);
        if !msg.contains("Not found in archive") {
            return Err(Error::new(format!("{}: tar failed: {}", deb.display(), msg.lines().next().unwrap_or(""))));
        }
    }
    if n.is_empty() {
        warn(format!("{}: no font files", deb.display()));
    }
    fs::write(tmp.join(".extracted"), format!("{}\n", n.len())).ctx(tmp.display())?;
    let _ = fs::remove_dir_all(dest);
    fs::rename(&tmp, dest).ctx(dest.display())?;
    Ok(())
}

/// Font files under `dir`, recursively; symbolic links are not followed (a link inside an
/// extracted package may point at the host's fonts).
pub(super) fn collect_font_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(rd) = fs::read_dir(dir) else { return };
    let mut entries: Vec<_> = rd.flatten().collect();
    entries.sort_by_key(|e| e.file_name());
    for e in entries {
        let Ok(ft) = e.file_type() else { continue };
        let p = e.path();
        if ft.is_dir() {
            collect_font_files(&p, out);
        } else if ft.is_file() && is_font_file(&p) {
            out.push(p);
        }
    }
}
