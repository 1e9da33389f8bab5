//! Meshes: OBJ, PLY, STL; area-uniform sampling; the paper's unit-diagonal normalisation.

use std::fs;
use std::io::BufRead;
use std::path::Path;

use crate::error::{Error, Result};

/// A triangle mesh. Triangles index `vertices`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    pub vertices: Vec<[f32; 3]>,
    pub triangles: Vec<[u32; 3]>,
}

fn ferr(name: impl std::fmt::Display, msg: impl std::fmt::Display) -> Error {
    Error::new(format!("{name}: {msg}"))
}

fn one_line(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// The three finite coordinates that follow a vertex keyword (OBJ `v`, ASCII STL
/// `vertex`); tokens after the third (OBJ's optional `w`) are ignored.
fn vertex_coords<'a>(toks: &mut impl Iterator<Item = &'a str>, name: &str, lineno: usize) -> Result<[f32; 3]> {
    let mut p = [0f32; 3];
    for (k, slot) in p.iter_mut().enumerate() {
        let t = toks.next().ok_or_else(|| ferr(name, format!("line {lineno}: vertex has {k} coordinates, want 3")))?;
        let v: f32 = t.parse().map_err(|_| ferr(name, format!("line {lineno}: '{t}' is not a number")))?;
        if !v.is_finite() {
            return Err(ferr(name, format!("line {lineno}: non-finite vertex coordinate '{t}'")));
        }
        *slot = v;
    }
    Ok(p)
}

/// Reads a mesh, by extension: `.obj`, `.stl` (binary or ASCII), `.ply` (with faces).
pub fn read_mesh(path: &Path) -> Result<Mesh> {
    let meta = fs::metadata(path).map_err(|e| ferr(path.display(), one_line(&e.to_string())))?;
    if meta.is_dir() {
        return Err(ferr(path.display(), "is a directory, not a mesh file"));
    }
    let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
    match ext.as_str() {
        "obj" => {
            let f = fs::File::open(path).map_err(|e| ferr(path.display(), one_line(&e.to_string())))?;
            parse_obj(std::io::BufReader::new(f), &path.display().to_string())
        }
        "stl" => {
            let bytes = fs::read(path).map_err(|e| ferr(path.display(), one_line(&e.to_string())))?;
            parse_stl(&bytes, &path.display().to_string())
        }
        "ply" => {
            let (vertices, triangles) = super::ply::read_ply_mesh(path)?;
            Ok(Mesh { vertices, triangles })
        }
        _ => Err(ferr(path.display(), format!("unsupported mesh format '.{ext}' (want .obj, .stl or .ply)"))),
    }
}

/// Parses Wavefront OBJ geometry from any reader (a file, an entry of a zip archive).
/// `name` is used in error messages.
///
/// Reads `v` and `f` lines; `f` corners may be `v`, `v/vt`, `v//vn` or `v/vt/vn`, with
/// negative (relative) indices; n-gons are fan-triangulated; texture and normal indices
/// are ignored whatever they are; faces with fewer than 3 corners are dropped; all other
/// lines (`vt`, `vn`, `g`, `o`, `usemtl`, `l`, comments, ...) are skipped. A face corner
/// that names no vertex defined before it is an error naming the line.
pub fn parse_obj<R: BufRead>(mut reader: R, name: &str) -> Result<Mesh> {
    let mut mesh = Mesh::default();
    let mut raw = Vec::new();
    let mut lineno = 0usize;
    let mut corners: Vec<u32> = Vec::new();
    let mut pending = String::new();
    loop {
        raw.clear();
        let n = reader
            .read_until(b'\n', &mut raw)
            .map_err(|e| ferr(name, format!("read error after line {lineno}: {}", one_line(&e.to_string()))))?;
        if n == 0 {
            break;
        }
        lineno += 1;
        // Names (materials, groups) may be in any encoding; geometry is ASCII.
        let text = String::from_utf8_lossy(&raw);
        let text = text.trim_end();
        // Line continuation.
        if let Some(head) = text.strip_suffix('\\') {
            pending.push_str(head);
            pending.push(' ');
            continue;
        }
        let full;
        let line: &str = if pending.is_empty() {
            text
        } else {
            pending.push_str(text);
            full = std::mem::take(&mut pending);
            &full
        };
        let mut toks = line.split_whitespace();
        match toks.next() {
            Some("v") => mesh.vertices.push(vertex_coords(&mut toks, name, lineno)?),
            Some("f") | Some("fo") => {
                corners.clear();
                let nv = mesh.vertices.len() as i64;
                for t in toks {
                    let vpart = t.split('/').next().unwrap_or("");
                    let i: i64 =
                        vpart.parse().map_err(|_| ferr(name, format!("line {lineno}: bad face corner '{t}'")))?;
                    let idx = if i > 0 { i - 1 } else { nv + i };
                    if i == 0 || idx < 0 || idx >= nv || idx > u32::MAX as i64 {
                        return Err(ferr(
                            name,
                            format!(
                                "line {lineno}: face refers to vertex {i}, but {nv} vertices are defined before it"
                            ),
                        ));
                    }
                    corners.push(idx as u32);
                }
                for k in 1..corners.len().saturating_sub(1) {
                    mesh.triangles.push([corners[0], corners[k], corners[k + 1]]);
                }
            }
            _ => {}
        }
    }
    if mesh.vertices.is_empty() {
        return Err(ferr(name, "no vertices ('v' lines); not an OBJ mesh?"));
    }
    if mesh.triangles.is_empty() {
        return Err(ferr(name, "no faces ('f' lines with 3 or more corners)"));
    }
    Ok(mesh)
}

/// Parses STL, binary or ASCII. Binary is recognised by its size (84 + 50 x count bytes),
/// which also catches binary files whose header starts with "solid".
pub fn parse_stl(bytes: &[u8], name: &str) -> Result<Mesh> {
    if bytes.len() >= 84 {
        let count = u32::from_le_bytes([bytes[80], bytes[81], bytes[82], bytes[83]]) as u64;
        if 84 + 50 * count == bytes.len() as u64 {
            return parse_stl_binary(bytes, count as usize, name);
        }
    }
    let head = &bytes[..bytes.len().min(512)];
    let starts_solid = head.trim_ascii_start().starts_with(b"solid");
    if starts_solid {
        return parse_stl_ascii(bytes, name);
    }
    if bytes.len() >= 84 {
        let count = u32::from_le_bytes([bytes[80], bytes[81], bytes[82], bytes[83]]) as u64;
        return Err(ferr(
            name,
            format!(
                "not an STL file: binary header claims {count} triangles ({} bytes) but the file has {} bytes",
                84 + 50 * count,
                bytes.len()
            ),
        ));
    }
    Err(ferr(name, format!("not an STL file ({} bytes, no 'solid')", bytes.len())))
}

fn parse_stl_binary(bytes: &[u8], count: usize, name: &str) -> Result<Mesh> {
    if count == 0 {
        return Err(ferr(name, "binary STL with zero triangles"));
    }
    let mut mesh = Mesh { vertices: Vec::with_capacity(count * 3), triangles: Vec::with_capacity(count) };
    for t in 0..count {
        let rec = &bytes[84 + 50 * t..84 + 50 * t + 50];
        for c in 0..3 {
            let mut p = [0f32; 3];
            for (k, slot) in p.iter_mut().enumerate() {
                let o = 12 + c * 12 + k * 4;
                *slot = f32::from_le_bytes([rec[o], rec[o + 1], rec[o + 2], rec[o + 3]]);
            }
            if !p.iter().all(|v| v.is_finite()) {
                return Err(ferr(name, format!("triangle {t} has a non-finite vertex {p:?}")));
            }
            mesh.vertices.push(p);
        }
        let b = (3 * t) as u32;
        mesh.triangles.push([b, b + 1, b + 2]);
    }
    Ok(mesh)
}

fn parse_stl_ascii(bytes: &[u8], name: &str) -> Result<Mesh> {
    let text = String::from_utf8_lossy(bytes);
    let mut mesh = Mesh::default();
    let mut loop_start: Option<usize> = None;
    for (li, line) in text.lines().enumerate() {
        let lineno = li + 1;
        let mut toks = line.split_whitespace();
        match toks.next() {
            Some("outer") => loop_start = Some(mesh.vertices.len()),
            Some("vertex") => {
                if loop_start.is_none() {
                    return Err(ferr(name, format!("line {lineno}: 'vertex' outside 'outer loop'")));
                }
                mesh.vertices.push(vertex_coords(&mut toks, name, lineno)?);
            }
            Some("endloop") => {
                let s = loop_start
                    .take()
                    .ok_or_else(|| ferr(name, format!("line {lineno}: 'endloop' without 'outer loop'")))?;
                let e = mesh.vertices.len();
                for k in s + 1..e.saturating_sub(1) {
                    mesh.triangles.push([s as u32, k as u32, k as u32 + 1]);
                }
            }
            _ => {}
        }
    }
    if loop_start.is_some() {
        return Err(ferr(name, "truncated ASCII STL: a loop has no 'endloop'"));
    }
    if mesh.triangles.is_empty() {
        return Err(ferr(name, "ASCII STL with no triangles"));
    }
    Ok(mesh)
}

fn tri_area(a: [f32; 3], b: [f32; 3], c: [f32; 3]) -> f64 {
    let u = [(b[0] - a[0]) as f64, (b[1] - a[1]) as f64, (b[2] - a[2]) as f64];
    let v = [(c[0] - a[0]) as f64, (c[1] - a[1]) as f64, (c[2] - a[2]) as f64];
    let x = u[1] * v[2] - u[2] * v[1];
    let y = u[2] * v[0] - u[0] * v[2];
    let z = u[0] * v[1] - u[1] * v[0];
    0.5 * (x * x + y * y + z * z).sqrt()
}

/// Samples `n` points uniformly over the surface: triangles chosen by area (a cumulative
/// table and binary search), points uniform inside (barycentric with the sqrt trick).
/// Errors when a triangle indexes past the vertices or the total area is zero.
pub fn sample_surface(mesh: &Mesh, n: usize, rng: &mut impl rand::Rng) -> Result<Vec<[f32; 3]>> {
    let nv = mesh.vertices.len();
    let mut cum = Vec::with_capacity(mesh.triangles.len());
    let mut total = 0f64;
    for (t, tri) in mesh.triangles.iter().enumerate() {
        if tri.iter().any(|&i| i as usize >= nv) {
            return Err(Error::new(format!(
                "mesh triangle {t} refers to vertex {:?}, but the mesh has {nv} vertices",
                tri
            )));
        }
        let a =
            tri_area(mesh.vertices[tri[0] as usize], mesh.vertices[tri[1] as usize], mesh.vertices[tri[2] as usize]);
        if a.is_finite() {
            total += a;
        }
        cum.push(total);
    }
    if !(total > 0.0 && total.is_finite()) {
        return Err(Error::new(format!(
            "mesh has zero surface area ({} triangles), cannot sample it",
            mesh.triangles.len()
        )));
    }
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let u = rng.random::<f64>() * total;
        // First triangle whose cumulative area exceeds u; zero-area ones are never chosen.
        let t = cum.partition_point(|&c| c <= u).min(cum.len() - 1);
        let tri = mesh.triangles[t];
        let a = mesh.vertices[tri[0] as usize];
        let b = mesh.vertices[tri[1] as usize];
        let c = mesh.vertices[tri[2] as usize];
        let s = rng.random::<f64>().sqrt();
        let r = rng.random::<f64>();
        let (wa, wb, wc) = (1.0 - s, s * (1.0 - r), s * r);
        let mut p = [0f32; 3];
        for k in 0..3 {
            p[k] = (wa * a[k] as f64 + wb * b[k] as f64 + wc * c[k] as f64) as f32;
        }
        out.push(p);
    }
    Ok(out)
}

/// Axis-aligned bounding box (min, max); `None` for no points.
pub fn bounding_box(points: &[[f32; 3]]) -> Option<([f32; 3], [f32; 3])> {
    let first = *points.first()?;
    let (mut lo, mut hi) = (first, first);
    for p in points {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    Some((lo, hi))
}

/// The paper's normalisation: centre the bounding box at the origin and scale so its
/// diagonal has length 1. A single point (zero diagonal) is only centred.
pub fn normalize_unit_diagonal(points: &mut [[f32; 3]]) {
    let Some((lo, hi)) = bounding_box(points) else {
        return;
    };
    let c: Vec<f64> = (0..3).map(|k| (lo[k] as f64 + hi[k] as f64) / 2.0).collect();
    let d = (0..3).map(|k| (hi[k] as f64 - lo[k] as f64).powi(2)).sum::<f64>().sqrt();
    let s = if d > 0.0 && d.is_finite() { 1.0 / d } else { 1.0 };
    for p in points.iter_mut() {
        for k in 0..3 {
            p[k] = ((p[k] as f64 - c[k]) * s) as f32;
        }
    }
}

/// Multiplies every vertex by `m` (row-major: v' = m v).
pub fn apply_rotation(mesh: &mut Mesh, m: [[f32; 3]; 3]) {
    for v in mesh.vertices.iter_mut() {
        let p = *v;
        for (r, row) in m.iter().enumerate() {
            v[r] = row[0] * p[0] + row[1] * p[1] + row[2] * p[2];
        }
    }
}

/// Drops the vertices no triangle uses (so bounding boxes describe the surface only).
/// Triangles that index past the vertices are dropped too.
pub fn compact(mesh: &mut Mesh) {
    let nv = mesh.vertices.len();
    mesh.triangles.retain(|t| t.iter().all(|&i| (i as usize) < nv));
    let mut map = vec![u32::MAX; mesh.vertices.len()];
    let mut verts = Vec::new();
    for tri in mesh.triangles.iter_mut() {
        for i in tri.iter_mut() {
            let slot = &mut map[*i as usize];
            if *slot == u32::MAX {
                *slot = verts.len() as u32;
                verts.push(mesh.vertices[*i as usize]);
            }
            *i = *slot;
        }
    }
    mesh.vertices = verts;
}
