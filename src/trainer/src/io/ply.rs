//! PLY point clouds.
//!
//! Reading: ASCII, binary little and big endian; vertex `x`, `y`, `z` of any scalar type
//! (float and double in practice); other vertex properties and other elements are read
//! past and ignored. The header is parsed by `ply-rs`, after a check of our own that keeps
//! its grammar from panicking on absurd numbers and that compares the element counts the
//! header claims with the size of the file before anything is allocated. Binary elements
//! are decoded by `ply-rs` into a small element type that keeps only what we need; ASCII
//! data is tokenised here, because `ply-rs`'s ASCII grammar rejects `1E-5`, `.5`, `nan`
//! and `inf` instead of letting us say what is wrong.
//!
//! Writing: binary little endian, `float x, y, z`, atomically (temp file, fsync, rename).

use std::collections::HashSet;
use std::fs;
use std::io::Cursor;
use std::path::Path;

use ply_rs::parser::Parser;
use ply_rs::ply::{ElementDef, Encoding, Property, PropertyAccess, PropertyType, ScalarType};

use crate::error::{Error, Result};
use crate::io::write_atomic;

/// The longest header we accept (comments included).
const MAX_HEADER_BYTES: usize = 1 << 20;

/// An error that names the file.
fn ferr(path: &Path, msg: impl std::fmt::Display) -> Error {
    Error::new(format!("{}: {msg}", path.display()))
}

/// Collapses the multi-line messages of `ply-rs` and `std::io` into one line.
fn one_line(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// Reads the vertex positions of a PLY file.
pub fn read_ply(path: &Path) -> Result<Vec<[f32; 3]>> {
    Ok(read_impl(path, false)?.0)
}

/// Reads vertex positions and faces of a PLY file; faces (`vertex_indices` or
/// `vertex_index` lists) are triangulated as fans. Faces with fewer than 3 corners are
/// dropped. A file without a face element is an error.
#[allow(clippy::type_complexity)]
pub fn read_ply_mesh(path: &Path) -> Result<(Vec<[f32; 3]>, Vec<[u32; 3]>)> {
    let (v, f) = read_impl(path, true)?;
    if f.is_empty() {
        return Err(ferr(path, "no faces (a point cloud, not a mesh)"));
    }
    Ok((v, f))
}

/// The element type `ply-rs` decodes binary elements into: only coordinates and a face
/// index list are kept.
#[derive(Default)]
struct Elem {
    xyz: [f64; 3],
    list: Option<Vec<f64>>,
}

fn scalar_f64(p: &Property) -> Option<f64> {
    Some(match *p {
        Property::Char(v) => v as f64,
        Property::UChar(v) => v as f64,
        Property::Short(v) => v as f64,
        Property::UShort(v) => v as f64,
        Property::Int(v) => v as f64,
        Property::UInt(v) => v as f64,
        Property::Float(v) => v as f64,
        Property::Double(v) => v,
        _ => return None,
    })
}

fn list_f64(p: Property) -> Option<Vec<f64>> {
    Some(match p {
        Property::ListChar(v) => v.into_iter().map(|x| x as f64).collect(),
        Property::ListUChar(v) => v.into_iter().map(|x| x as f64).collect(),
        Property::ListShort(v) => v.into_iter().map(|x| x as f64).collect(),
        Property::ListUShort(v) => v.into_iter().map(|x| x as f64).collect(),
        Property::ListInt(v) => v.into_iter().map(|x| x as f64).collect(),
        Property::ListUInt(v) => v.into_iter().map(|x| x as f64).collect(),
        Property::ListFloat(v) => v.into_iter().map(|x| x as f64).collect(),
        Property::ListDouble(v) => v,
        _ => return None,
    })
}

impl PropertyAccess for Elem {
    fn new() -> Self {
        Elem::default()
    }
    fn set_property(&mut self, name: String, p: Property) {
        match name.as_str() {
            "x" => self.xyz[0] = scalar_f64(&p).unwrap_or(f64::NAN),
            "y" => self.xyz[1] = scalar_f64(&p).unwrap_or(f64::NAN),
            "z" => self.xyz[2] = scalar_f64(&p).unwrap_or(f64::NAN),
            "vertex_indices" | "vertex_index" => self.list = list_f64(p),
            _ => {}
        }
    }
}

/// Splits the file into header text and payload offset, after checks that keep `ply-rs`
/// from panicking (its grammar unwraps `u64` parses) or misreading (duplicate names).
fn split_header<'a>(path: &Path, bytes: &'a [u8]) -> Result<(&'a str, usize)> {
    if !(bytes.starts_with(b"ply\n") || bytes.starts_with(b"ply\r")) {
        return Err(ferr(path, "not a PLY file (does not start with 'ply')"));
    }
    let mut pos = 0;
    let mut end = None;
    while pos < bytes.len() && pos < MAX_HEADER_BYTES {
        let nl = match bytes[pos..].iter().position(|&b| b == b'\n') {
            Some(i) => pos + i + 1,
            None => bytes.len(),
        };
        let line = &bytes[pos..nl];
        let trimmed = line.trim_ascii();
        pos = nl;
        if trimmed == b"end_header" {
            end = Some(nl);
            break;
        }
    }
    let end = match end {
        Some(e) => e,
        None if pos >= MAX_HEADER_BYTES => {
            return Err(ferr(path, "no 'end_header' in the first 1 MiB (not a PLY file?)"))
        }
        None => return Err(ferr(path, "truncated header: no 'end_header' line")),
    };
    let header = std::str::from_utf8(&bytes[..end])
        .map_err(|_| ferr(path, "the header is not text (bad bytes before 'end_header')"))?;

    let mut elements = HashSet::new();
    let mut props: HashSet<String> = HashSet::new();
    let mut have_format = false;
    for (i, line) in header.lines().enumerate() {
        let toks: Vec<&str> = line.split_whitespace().collect();
        let lineno = i + 1;
        match toks.first().copied() {
            Some("format") => {
                have_format = true;
                let ok = toks.len() == 3 && {
                    let mut parts = toks[2].split('.');
                    let a = parts.next().map(|s| s.parse::<u16>().is_ok());
                    let b = parts.next().map(|s| s.parse::<u8>().is_ok());
                    a == Some(true) && b == Some(true) && parts.next().is_none()
                };
                if !ok {
                    return Err(ferr(path, format!("header line {lineno}: bad format line '{line}'")));
                }
            }
            Some("element") => {
                if toks.len() != 3 || toks[2].parse::<u64>().is_err() {
                    return Err(ferr(
                        path,
                        format!("header line {lineno}: bad element line '{line}' (want 'element NAME COUNT')"),
                    ));
                }
                if !elements.insert(toks[1].to_string()) {
                    return Err(ferr(path, format!("header line {lineno}: element '{}' declared twice", toks[1])));
                }
                props.clear();
            }
            Some("property") => {
                if let Some(name) = toks.last() {
                    if toks.len() >= 3 && !props.insert(name.to_string()) {
                        return Err(ferr(
                            path,
                            format!("header line {lineno}: property '{name}' declared twice in one element"),
                        ));
                    }
                }
            }
            _ => {}
        }
    }
    if !have_format {
        return Err(ferr(path, "the header has no 'format' line"));
    }
    Ok((header, end))
}

fn scalar_size(t: &ScalarType) -> u128 {
    match t {
        ScalarType::Char | ScalarType::UChar => 1,
        ScalarType::Short | ScalarType::UShort => 2,
        ScalarType::Int | ScalarType::UInt | ScalarType::Float => 4,
        ScalarType::Double => 8,
    }
}

/// The fewest payload bytes one element can take.
fn min_element_bytes(def: &ElementDef, enc: &Encoding) -> u128 {
    def.properties
        .values()
        .map(|p| match (enc, &p.data_type) {
            // A value and a separator (space or newline).
            (Encoding::Ascii, _) => 2,
            (_, PropertyType::Scalar(t)) => scalar_size(t),
            (_, PropertyType::List(idx, _)) => scalar_size(idx),
        })
        .sum()
}

fn check_coord(path: &Path, i: usize, xyz: [f64; 3]) -> Result<[f32; 3]> {
    let p = [xyz[0] as f32, xyz[1] as f32, xyz[2] as f32];
    for k in 0..3 {
        if !p[k].is_finite() {
            let name = ["x", "y", "z"][k];
            let what =
                if xyz[k].is_finite() { format!("{:e}, out of float range", xyz[k]) } else { format!("{}", xyz[k]) };
            return Err(ferr(path, format!("vertex {i} has a non-finite coordinate ({name} = {what})")));
        }
    }
    Ok(p)
}

fn push_face(path: &Path, fi: usize, list: &[f64], nverts: usize, out: &mut Vec<[u32; 3]>) -> Result<()> {
    let mut idx = Vec::with_capacity(list.len());
    for &v in list {
        if !(v >= 0.0 && v.fract() == 0.0 && v < nverts as f64) {
            return Err(ferr(path, format!("face {fi} refers to vertex {v}, but there are {nverts} vertices")));
        }
        idx.push(v as u32);
    }
    for k in 1..idx.len().saturating_sub(1) {
        out.push([idx[0], idx[k], idx[k + 1]]);
    }
    Ok(())
}

#[allow(clippy::type_complexity)]
fn read_impl(path: &Path, want_faces: bool) -> Result<(Vec<[f32; 3]>, Vec<[u32; 3]>)> {
    let meta = fs::metadata(path).map_err(|e| ferr(path, one_line(&e.to_string())))?;
    if meta.is_dir() {
        return Err(ferr(path, "is a directory, not a PLY file"));
    }
    let bytes = fs::read(path).map_err(|e| ferr(path, one_line(&e.to_string())))?;
    let (header_text, data_start) = split_header(path, &bytes)?;
    let parser = Parser::<Elem>::new();
    let header = parser.read_header(&mut Cursor::new(header_text.as_bytes())).map_err(|e| {
        ferr(
            path,
            // ply-rs appends its parser's debug dump: the line and text are enough.
            format!("bad PLY header: {}", one_line(&e.to_string()).split(" Error: ParseError").next().unwrap_or("")),
        )
    })?;

    let vdef = header.elements.get("vertex").ok_or_else(|| ferr(path, "no 'vertex' element in the header"))?;
    if vdef.count == 0 {
        return Err(ferr(path, "zero vertices"));
    }
    for axis in ["x", "y", "z"] {
        match vdef.properties.get(axis) {
            None => return Err(ferr(path, format!("the vertex element has no '{axis}' property"))),
            Some(p) if matches!(p.data_type, PropertyType::List(..)) => {
                return Err(ferr(path, format!("vertex property '{axis}' is a list, not a number")))
            }
            Some(_) => {}
        }
    }

    // Claimed sizes against the real size, before any allocation follows a count.
    let data_len = (bytes.len() - data_start) as u128;
    let mut need: u128 = 0;
    for (name, def) in &header.elements {
        let per = min_element_bytes(def, &header.encoding);
        need = need.saturating_add(per.saturating_mul(def.count as u128));
        if need > data_len + 1 {
            return Err(ferr(
                path,
                format!(
                    "the header claims {} '{name}' elements (at least {need} bytes of data with those before), \
                     but the file has only {data_len} bytes after the header (truncated, or a wrong count)",
                    def.count
                ),
            ));
        }
    }

    let nverts = vdef.count;
    let mut verts: Vec<[f32; 3]> = Vec::with_capacity(nverts);
    let mut faces: Vec<[u32; 3]> = Vec::new();
    let face_name = "face";
    let face_list_prop = header.elements.get(face_name).and_then(|d| {
        ["vertex_indices", "vertex_index"]
            .into_iter()
            .find(|k| matches!(d.properties.get(*k).map(|p| &p.data_type), Some(PropertyType::List(..))))
    });
    if want_faces {
        if let Some(d) = header.elements.get(face_name) {
            if face_list_prop.is_none() {
                return Err(ferr(path, "the face element has no 'vertex_indices' list"));
            }
            faces.reserve(d.count.min(nverts.saturating_mul(4)));
        }
    }

    match header.encoding {
        Encoding::Ascii => {
            let payload = &bytes[data_start..];
            let header_lines = header_text.lines().count();
            let mut lines = payload.split(|&b| b == b'\n').enumerate();
            for (ename, def) in &header.elements {
                let is_vertex = ename == "vertex";
                let is_face = want_faces && ename == face_name;
                for i in 0..def.count {
                    // Blank lines are tolerated.
                    let (li, line) = loop {
                        match lines.next() {
                            Some((_, l)) if l.trim_ascii().is_empty() => continue,
                            Some((li, l)) => break (li, l),
                            None => {
                                return Err(ferr(
                                    path,
                                    format!(
                                        "truncated: the file ends at {ename} {i} of {} the header declares",
                                        def.count
                                    ),
                                ))
                            }
                        }
                    };
                    let lineno = header_lines + li + 1;
                    let line = std::str::from_utf8(line).map_err(|_| ferr(path, format!("line {lineno}: not text")))?;
                    let mut toks = line.split_whitespace();
                    let mut xyz = [0f64; 3];
                    let mut list: Option<Vec<f64>> = None;
                    let mut col = 0usize;
                    for (pname, pdef) in &def.properties {
                        let mut next = |what: &str| -> Result<f64> {
                            col += 1;
                            let t = toks.next().ok_or_else(|| {
                                ferr(path, format!("line {lineno} ({ename} {i}): missing value {col} ({what})"))
                            })?;
                            t.parse::<f64>().map_err(|_| {
                                ferr(path, format!("line {lineno} ({ename} {i}): '{t}' is not a number ({what})"))
                            })
                        };
                        match &pdef.data_type {
                            PropertyType::Scalar(_) => {
                                let v = next(pname)?;
                                if is_vertex {
                                    match pname.as_str() {
                                        "x" => xyz[0] = v,
                                        "y" => xyz[1] = v,
                                        "z" => xyz[2] = v,
                                        _ => {}
                                    }
                                }
                            }
                            PropertyType::List(..) => {
                                let c = next(&format!("{pname} count"))?;
                                if !(c >= 0.0 && c.fract() == 0.0) {
                                    return Err(ferr(
                                        path,
                                        format!("line {lineno} ({ename} {i}): bad list length {c}"),
                                    ));
                                }
                                let keep = is_face && Some(pname.as_str()) == face_list_prop;
                                let mut vals = Vec::new();
                                // The count is bounded by the tokens on the line.
                                for _ in 0..(c as u64) {
                                    let v = next(pname)?;
                                    if keep {
                                        vals.push(v);
                                    }
                                }
                                if keep {
                                    list = Some(vals);
                                }
                            }
                        }
                    }
                    if let Some(extra) = toks.next() {
                        return Err(ferr(
                            path,
                            format!(
                                "line {lineno} ({ename} {i}): more values than the header's {} properties ('{extra}')",
                                def.properties.len()
                            ),
                        ));
                    }
                    if is_vertex {
                        verts.push(check_coord(path, i, xyz)?);
                    } else if is_face {
                        if let Some(l) = list {
                            push_face(path, i, &l, nverts, &mut faces)?;
                        }
                    }
                }
            }
            for (li, l) in lines {
                if !l.trim_ascii().is_empty() {
                    return Err(ferr(
                        path,
                        format!(
                            "line {}: data after the last element (an element count in the header is wrong?)",
                            header_lines + li + 1
                        ),
                    ));
                }
            }
        }
        Encoding::BinaryLittleEndian | Encoding::BinaryBigEndian => {
            let big = matches!(header.encoding, Encoding::BinaryBigEndian);
            let mut cur = Cursor::new(&bytes[data_start..]);
            for (ename, def) in &header.elements {
                let is_vertex = ename == "vertex";
                let is_face = want_faces && ename == face_name;
                for i in 0..def.count {
                    let r = if big {
                        parser.read_big_endian_element(&mut cur, def)
                    } else {
                        parser.read_little_endian_element(&mut cur, def)
                    };
                    let e = match r {
                        Ok(e) => e,
                        Err(e) => {
                            let cause = if e.kind() == std::io::ErrorKind::UnexpectedEof
                                || cur.position() as u128 >= data_len
                            {
                                "the file ends early (truncated)".to_string()
                            } else {
                                one_line(&e.to_string())
                            };
                            return Err(ferr(path, format!("{ename} {i} of {}: {cause}", def.count)));
                        }
                    };
                    if is_vertex {
                        verts.push(check_coord(path, i, e.xyz)?);
                    } else if is_face {
                        if let Some(l) = e.list {
                            push_face(path, i, &l, nverts, &mut faces)?;
                        }
                    }
                }
            }
            let rest = &bytes[data_start + cur.position() as usize..];
            if !rest.iter().all(|b| b.is_ascii_whitespace()) || rest.len() > 2 {
                return Err(ferr(
                    path,
                    format!(
                        "{} bytes of data after the last element (an element count in the header is wrong?)",
                        rest.len()
                    ),
                ));
            }
        }
    }
    Ok((verts, faces))
}

fn check_writable(path: &Path, points: &[[f32; 3]]) -> Result<()> {
    if points.is_empty() {
        return Err(ferr(path, "refusing to write a cloud with zero points"));
    }
    if let Some(i) = points.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        return Err(ferr(path, format!("refusing to write point {i}: non-finite coordinate {:?}", points[i])));
    }
    Ok(())
}

/// Writes a point cloud as binary little endian PLY (`float x, y, z`), atomically.
/// Empty clouds and non-finite coordinates are refused (we could not read them back).
pub fn write_ply(path: &Path, points: &[[f32; 3]]) -> Result<()> {
    check_writable(path, points)?;
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment logan-gpu\nelement vertex {}\n\
         property float x\nproperty float y\nproperty float z\nend_header\n",
        points.len()
    );
    let mut buf = Vec::with_capacity(header.len() + points.len() * 12);
    buf.extend_from_slice(header.as_bytes());
    for p in points {
        for v in p {
            buf.extend_from_slice(&v.to_le_bytes());
        }
    }
    write_atomic(path, &buf)
}

/// Writes a point cloud as ASCII PLY, atomically: for small debug outputs.
pub fn write_ply_ascii(path: &Path, points: &[[f32; 3]]) -> Result<()> {
    check_writable(path, points)?;
    let mut s = format!(
        "ply\nformat ascii 1.0\ncomment logan-gpu\nelement vertex {}\n\
         property float x\nproperty float y\nproperty float z\nend_header\n",
        points.len()
    );
    for p in points {
        // `{:?}` prints the shortest string that reads back to the same f32.
        s.push_str(&format!("{:?} {:?} {:?}\n", p[0], p[1], p[2]));
    }
    write_atomic(path, s.as_bytes())
}

/// True when the cloud is 2D: its z range is below 1e-6 of its xy extent (the diagonal
/// of the xy bounding box). False for an empty cloud or one with no xy extent.
pub fn is_flat_2d(points: &[[f32; 3]]) -> bool {
    if points.is_empty() {
        return false;
    }
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k] as f64);
            hi[k] = hi[k].max(p[k] as f64);
        }
    }
    let xy = ((hi[0] - lo[0]).powi(2) + (hi[1] - lo[1]).powi(2)).sqrt();
    let z = hi[2] - lo[2];
    xy > 0.0 && z.is_finite() && z <= 1e-6 * xy
}

/// Resamples to exactly `n` points: a random subset without replacement (in random order)
/// when there are more; when there are fewer, all points as many whole times as fit, then
/// a random subset without replacement of them for the rest, so every point appears
/// `n / len` or `n / len + 1` times (the cloud's density is kept: 512 points become
/// 2,048 as each point four times); the points unchanged when there are exactly `n`.
/// An empty input gives an empty output.
pub fn resample(points: &[[f32; 3]], n: usize, rng: &mut impl rand::Rng) -> Vec<[f32; 3]> {
    use std::cmp::Ordering;
    if points.is_empty() {
        return Vec::new();
    }
    match points.len().cmp(&n) {
        Ordering::Equal => points.to_vec(),
        Ordering::Greater => rand::seq::index::sample(rng, points.len(), n).into_iter().map(|i| points[i]).collect(),
        Ordering::Less => {
            let mut out = Vec::with_capacity(n);
            for _ in 0..n / points.len() {
                out.extend_from_slice(points);
            }
            let rest = n % points.len();
            out.extend(rand::seq::index::sample(rng, points.len(), rest).into_iter().map(|i| points[i]));
            out
        }
    }
}
