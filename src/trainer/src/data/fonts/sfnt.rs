//! Raw sfnt tables: faces of a collection, the 'name' table.

use std::collections::HashMap;

fn be16(d: &[u8], o: usize) -> Option<u16> {
    Some(u16::from_be_bytes([*d.get(o)?, *d.get(o + 1)?]))
}

fn be32(d: &[u8], o: usize) -> Option<u32> {
    Some(u32::from_be_bytes([*d.get(o)?, *d.get(o + 1)?, *d.get(o + 2)?, *d.get(o + 3)?]))
}

/// Number of faces in a font file: the 'ttcf' header's count for collections, else 1.
pub fn face_count(data: &[u8]) -> u32 {
    if data.get(0..4) == Some(b"ttcf") {
        be32(data, 8).unwrap_or(0).min(1024)
    } else {
        1
    }
}

fn table<'a>(data: &'a [u8], index: u32, tag: &[u8; 4]) -> Option<&'a [u8]> {
    let off = if data.get(0..4) == Some(b"ttcf") { be32(data, 12 + 4 * index as usize)? as usize } else { 0 };
    let n = be16(data, off + 4)? as usize;
    for i in 0..n {
        let r = off + 12 + 16 * i;
        if data.get(r..r + 4)? == tag {
            let o = be32(data, r + 8)? as usize;
            let l = be32(data, r + 12)? as usize;
            return data.get(o..o.checked_add(l)?);
        }
    }
    None
}

/// Names of a face read from the 'name' table.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FaceNames {
    /// Name id 6.
    pub postscript: Option<String>,
    /// Name id 16 (typographic family) if present, else id 1.
    pub family: Option<String>,
    /// Name id 17 if present, else id 2.
    pub subfamily: Option<String>,
}

/// Reads names 1, 2, 6, 16, 17 from the raw 'name' table of face `index` (Windows Unicode
/// English preferred, then any Windows or Unicode record, then Macintosh Roman).
pub fn face_names(data: &[u8], index: u32) -> FaceNames {
    let mut best: HashMap<u16, (u8, String)> = HashMap::new();
    if let Some(t) = table(data, index, b"name") {
        let count = be16(t, 2).unwrap_or(0) as usize;
        let so = be16(t, 4).unwrap_or(0) as usize;
        for i in 0..count {
            let r = 6 + 12 * i;
            let (Some(pid), Some(eid), Some(lid), Some(nid), Some(len), Some(off)) =
                (be16(t, r), be16(t, r + 2), be16(t, r + 4), be16(t, r + 6), be16(t, r + 8), be16(t, r + 10))
            else {
                break;
            };
            if !matches!(nid, 1 | 2 | 6 | 16 | 17) {
                continue;
            }
            let start = so + off as usize;
            let Some(bytes) = t.get(start..start + len as usize) else {
                continue;
            };
            let (rank, text) = match (pid, eid) {
                (3, 0 | 1 | 10) | (0, _) => {
                    let u: Vec<u16> = bytes.chunks_exact(2).map(|c| u16::from_be_bytes([c[0], c[1]])).collect();
                    let rank = if pid == 3 && lid == 0x409 {
                        3
                    } else if pid == 3 {
                        2
                    } else {
                        1
                    };
                    (rank, String::from_utf16_lossy(&u))
                }
                (1, 0) => (0, bytes.iter().map(|&b| b as char).collect()),
                _ => continue,
            };
            let text: String = text.chars().filter(|c| !c.is_control()).collect();
            let text = text.trim().to_string();
            if !text.chars().any(|c| c.is_alphanumeric()) {
                continue;
            }
            if best.get(&nid).is_none_or(|(r0, _)| rank > *r0) {
                best.insert(nid, (rank, text));
            }
        }
    }
    let get = |id: u16| best.get(&id).map(|v| v.1.clone());
    FaceNames { postscript: get(6), family: get(16).or_else(|| get(1)), subfamily: get(17).or_else(|| get(2)) }
}
