//! Reading and writing point clouds and meshes; the file helpers every writer and reader
//! shares (atomic writes, folder listings).

pub mod glyph;
pub mod mesh;
pub mod ply;

use crate::error::{Error, Result};
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

/// The temp name used for atomic writes: `.name.tmp-<pid>` beside `path`.
fn temp_path(path: &Path) -> Result<PathBuf> {
    let name = path
        .file_name()
        .ok_or_else(|| Error::new(format!("{}: not a file name", path.display())))?
        .to_string_lossy()
        .into_owned();
    let tmp = format!(".{name}.tmp-{}", std::process::id());
    Ok(match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.join(tmp),
        _ => PathBuf::from(tmp),
    })
}

/// Encodes an 8-bit PNG (`data` row-major, top row first, in `color`'s layout) and writes
/// it with [`write_atomic`]: the one PNG writer of pictures and glyph images.
pub fn write_png(path: &Path, w: u32, h: u32, color: png::ColorType, data: &[u8]) -> Result<()> {
    let png_err = |e: png::EncodingError| Error::new(format!("{}: {e}", path.display()));
    let mut bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut bytes, w, h);
        enc.set_color(color);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header().map_err(png_err)?;
        writer.write_image_data(data).map_err(png_err)?;
        writer.finish().map_err(png_err)?;
    }
    write_atomic(path, &bytes)
}

/// Writes `bytes` to `path` atomically: a temp file in the same folder, fsync, rename.
/// A reader sees the old file or the whole new one, never a part. The folder must exist.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    if path.is_dir() {
        return Err(Error::new(format!("{}: is a directory", path.display())));
    }
    let tmp = temp_path(path)?;
    let res = (|| -> std::io::Result<()> {
        let mut f = fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        fs::rename(&tmp, path)?;
        // Best effort: make the rename itself durable.
        if let Some(dir) = path.parent() {
            let dir = if dir.as_os_str().is_empty() { Path::new(".") } else { dir };
            if let Ok(d) = fs::File::open(dir) {
                let _ = d.sync_all();
            }
        }
        Ok(())
    })();
    if let Err(e) = res {
        let _ = fs::remove_file(&tmp);
        let msg = e.to_string().split_whitespace().collect::<Vec<_>>().join(" ");
        return Err(Error::new(format!("{}: cannot write: {msg}", path.display())));
    }
    Ok(())
}

/// The `.ply` files of a folder (any case of the extension), sorted by name; hidden files
/// and subfolders are skipped. An unreadable folder or one without any is an error naming it.
pub fn ply_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let listing_err = |e: std::io::Error| Error::new(format!("{}: cannot list folder: {e}", dir.display()));
    let mut out = Vec::new();
    for ent in fs::read_dir(dir).map_err(listing_err)? {
        let ent = ent.map_err(listing_err)?;
        let p = ent.path();
        let hidden = ent.file_name().to_string_lossy().starts_with('.');
        let is_ply = p.extension().is_some_and(|e| e.eq_ignore_ascii_case("ply"));
        if !hidden && is_ply && p.is_file() {
            out.push(p);
        }
    }
    if out.is_empty() {
        return Err(Error::new(format!("{}: no .ply files in this folder", dir.display())));
    }
    out.sort();
    Ok(out)
}

/// The shapes named on a command line: each file as given, each folder as its
/// [`ply_files`], in order. A path that does not exist is an error naming it.
pub fn ply_inputs(inputs: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for i in inputs {
        if i.is_dir() {
            files.extend(ply_files(i)?);
        } else if i.exists() {
            files.push(i.clone());
        } else {
            return Err(Error::new(format!("{}: no such file or folder", i.display())));
        }
    }
    Ok(files)
}
