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
