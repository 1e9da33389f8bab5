//! PLY reading and writing: formats, and every malformed case an Err naming the file.

use std::path::{Path, PathBuf};

use logan_gpu::io::ply::*;
use rand::SeedableRng;

fn tmpdir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("logan-io-ply-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn put(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

/// The read fails, on one line, naming the file and mentioning `cause`.
fn fails(p: &Path, cause: &str) {
    let e = read_ply(p).expect_err(&format!("{} should fail", p.display()));
    let msg = e.to_string();
    eprintln!("{msg}");
    let name = p.file_name().unwrap().to_string_lossy().into_owned();
    assert!(msg.contains(&name), "'{msg}' does not name {name}");
    assert!(msg.to_lowercase().contains(&cause.to_lowercase()), "'{msg}' does not say '{cause}'");
    assert!(!msg.contains('\n'));
}

fn bin_header(enc: &str, n: u64, props: &str) -> Vec<u8> {
    format!("ply\nformat {enc} 1.0\nelement vertex {n}\n{props}end_header\n").into_bytes()
}

const XYZ_F: &str = "property float x\nproperty float y\nproperty float z\n";

fn le_cloud(pts: &[[f32; 3]]) -> Vec<u8> {
    let mut b = bin_header("binary_little_endian", pts.len() as u64, XYZ_F);
    for p in pts {
        for v in p {
            b.extend_from_slice(&v.to_le_bytes());
        }
    }
    b
}

#[test]
fn binary_round_trip() {
    let d = tmpdir("rt");
    let pts: Vec<[f32; 3]> = (0..1000).map(|i| [i as f32 * 0.001, -(i as f32), 1e-30 * i as f32]).collect();
    let p = d.join("cloud.ply");
    write_ply(&p, &pts).unwrap();
    assert_eq!(read_ply(&p).unwrap(), pts);
    // Overwrite in place; no temp file left behind.
    write_ply(&p, &pts[..10]).unwrap();
    assert_eq!(read_ply(&p).unwrap(), &pts[..10]);
    let names: Vec<String> =
        std::fs::read_dir(&d).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    assert_eq!(names, ["cloud.ply"]);
    let head = std::fs::read(&p).unwrap();
    assert!(head.starts_with(b"ply\nformat binary_little_endian 1.0\n"));
    // ASCII debug writer reads back exactly.
    let a = d.join("cloud_ascii.ply");
    write_ply_ascii(&a, &pts).unwrap();
    assert_eq!(read_ply(&a).unwrap(), pts);
    // Unwritable things are refused.
    assert!(write_ply(&d.join("nan.ply"), &[[f32::NAN, 0.0, 0.0]]).is_err());
    assert!(write_ply(&d.join("empty.ply"), &[]).is_err());
    let e = write_ply(&d.join("no/such/dir/x.ply"), &pts).unwrap_err();
    assert!(e.to_string().contains("x.ply"), "{e}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn ascii_with_extra_properties_and_faces() {
    let d = tmpdir("ascii");
    let text = "ply\r\nformat ascii 1.0\r\ncomment made by hand\r\nobj_info x\r\n\
        element vertex 4\r\nproperty double x\r\nproperty float nx\r\nproperty float y\r\n\
        property float z\r\nproperty uchar red\r\nproperty list uchar int extra\r\n\
        element face 1\r\nproperty list uchar int vertex_indices\r\nproperty uchar flags\r\nend_header\r\n\
        0 0.5 0 0 255 2 7 8\r\n1E-5 1 .5 -2.5e+1 0 0\r\n\
        \r\n1 0 1 0 12 1 3\r\n0 0 1 0 1 0\r\n4 0 1 2 3 9\r\n";
    let p = put(&d, "extra.ply", text.as_bytes());
    let v = read_ply(&p).unwrap();
    assert_eq!(v, vec![[0.0, 0.0, 0.0], [1e-5, 0.5, -25.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]]);
    let (v2, f) = read_ply_mesh(&p).unwrap();
    assert_eq!(v2, v);
    assert_eq!(f, vec![[0, 1, 2], [0, 2, 3]]);
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn big_endian_double_with_faces() {
    let d = tmpdir("be");
    let mut b = b"ply\nformat binary_big_endian 1.0\nelement vertex 3\nproperty double x\nproperty double y\n\
        property double z\nproperty int id\nelement face 1\nproperty list uchar uint vertex_index\nend_header\n"
        .to_vec();
    let pts = [[1.5f64, -2.0, 3.25], [0.0, 0.0, 0.0], [1e3, 2e3, -3e3]];
    for (i, p) in pts.iter().enumerate() {
        for v in p {
            b.extend_from_slice(&v.to_be_bytes());
        }
        b.extend_from_slice(&(i as i32).to_be_bytes());
    }
    b.push(3);
    for i in [2u32, 1, 0] {
        b.extend_from_slice(&i.to_be_bytes());
    }
    let p = put(&d, "be.ply", &b);
    let v = read_ply(&p).unwrap();
    assert_eq!(v, vec![[1.5, -2.0, 3.25], [0.0, 0.0, 0.0], [1e3, 2e3, -3e3]]);
    let (_, f) = read_ply_mesh(&p).unwrap();
    assert_eq!(f, vec![[2, 1, 0]]);
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn malformed_files_are_errors_naming_the_file() {
    let d = tmpdir("bad");
    let good = le_cloud(&[[0.0, 1.0, 2.0], [3.0, 4.0, 5.0], [6.0, 7.0, 8.0]]);

    // Truncated binary data.
    fails(&put(&d, "truncated.ply", &good[..good.len() - 5]), "truncated");
    // The header claims more or fewer vertices than the data holds.
    let hl = good.len() - 36;
    let mut more = bin_header("binary_little_endian", 4, XYZ_F);
    more.extend_from_slice(&good[hl..]);
    fails(&put(&d, "count_high.ply", &more), "claims 4 'vertex'");
    let mut fewer = bin_header("binary_little_endian", 2, XYZ_F);
    fewer.extend_from_slice(&good[hl..]);
    fails(&put(&d, "count_low.ply", &fewer), "after the last element");
    let ascii_low = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 1 1\n2 2 2\n";
    fails(&put(&d, "ascii_count_low.ply", ascii_low.as_bytes()), "after the last element");
    let ascii_high = ascii_low.replace("vertex 2", "vertex 5");
    fails(&put(&d, "ascii_count_high.ply", ascii_high.as_bytes()), "vertex");

    // ASCII: missing columns, too many columns, non-numeric, NaN, infinity.
    let ascii = |rows: &str| format!("ply\nformat ascii 1.0\nelement vertex 2\n{XYZ_F}end_header\n{rows}");
    fails(&put(&d, "missing_col.ply", ascii("0 0 0\n1 1       \n").as_bytes()), "missing value");
    fails(&put(&d, "extra_col.ply", ascii("0 0 0\n1 1 1 1\n").as_bytes()), "more values");
    fails(&put(&d, "word.ply", ascii("0 0 0\n1 abc 1\n").as_bytes()), "not a number");
    fails(&put(&d, "nan_ascii.ply", ascii("0 0 0\n1 nan 1\n").as_bytes()), "vertex 1");
    fails(&put(&d, "inf_ascii.ply", ascii("0 0 0\n1 1 -inf\n").as_bytes()), "non-finite");
    fails(&put(&d, "bigval.ply", ascii("0 0 0\n1e300 1 1\n").as_bytes()), "out of float range");
    // Binary NaN and infinity, reported with the vertex.
    fails(&put(&d, "nan_bin.ply", &le_cloud(&[[0.0; 3], [0.0, f32::NAN, 0.0]])), "vertex 1");
    fails(&put(&d, "inf_bin.ply", &le_cloud(&[[f32::INFINITY, 0.0, 0.0]])), "vertex 0 has a non-finite");

    // No vertices, no vertex element, no y property.
    fails(&put(&d, "zero.ply", &bin_header("binary_little_endian", 0, XYZ_F)), "zero vertices");
    fails(
        &put(&d, "novertex.ply", b"ply\nformat ascii 1.0\nelement point 1\nproperty float x\nend_header\n1\n"),
        "no 'vertex' element",
    );
    fails(
        &put(&d, "noy.ply", &bin_header("binary_little_endian", 1, "property float x\nproperty float z\n")),
        "no 'y' property",
    );

    // A header claiming 4 billion vertices: refused from the header, before any allocation
    // (allocating 48 GB first would abort the test).
    let mut huge = bin_header("binary_little_endian", 4_000_000_000, XYZ_F);
    huge.extend_from_slice(&[0u8; 120]);
    fails(&put(&d, "huge.ply", &huge), "claims 4000000000");
    let huge_ascii = ascii("0 0 0\n").replace("vertex 2", "vertex 4000000000");
    fails(&put(&d, "huge_ascii.ply", huge_ascii.as_bytes()), "claims");
    // A count past u64 (ply-rs itself would panic on it).
    let over = ascii("0 0 0\n").replace("vertex 2", "vertex 99999999999999999999999");
    fails(&put(&d, "overflow.ply", over.as_bytes()), "bad element line");
    // A list length that claims far more than the file holds.
    let mut list = b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uint int vertex_indices\nend_header\n".to_vec();
    list.extend_from_slice(&[0u8; 12]);
    list.extend_from_slice(&u32::MAX.to_le_bytes());
    list.extend_from_slice(&[0u8; 8]);
    fails(&put(&d, "biglist.ply", &list), "truncated");

    // Not PLY at all, empty, binary junk, header without end.
    fails(&put(&d, "text.ply", b"hello world\n"), "not a PLY file");
    fails(&put(&d, "empty.ply", b""), "not a PLY file");
    fails(&put(&d, "junk.ply", &[0xffu8; 4096]), "not a PLY file");
    fails(&put(&d, "noend.ply", b"ply\nformat ascii 1.0\nelement vertex 1\n"), "end_header");
    fails(&put(&d, "noformat.ply", b"ply\nelement vertex 1\nproperty float x\nend_header\n1\n"), "format");
    fails(&put(&d, "badformat.ply", b"ply\nformat ascii 99999999999999999999.0\nend_header\n"), "format");
    fails(
        &put(&d, "badheader.ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float\nend_header\n1\n"),
        "header",
    );
    fails(
        &put(
            &d,
            "dupprop.ply",
            &bin_header("ascii", 1, "property float x\nproperty float x\nproperty float y\nproperty float z\n"),
        ),
        "twice",
    );
    // A directory and a missing file.
    let sub = d.join("folder.ply");
    std::fs::create_dir_all(&sub).unwrap();
    fails(&sub, "directory");
    fails(&d.join("absent.ply"), "no such file");

    // Faces: out of range, and no faces at all when a mesh is wanted.
    let tri = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n\
               element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n";
    let p = put(&d, "face_range.ply", tri.as_bytes());
    assert_eq!(read_ply(&p).unwrap().len(), 3);
    let e = read_ply_mesh(&p).unwrap_err().to_string();
    assert!(e.contains("face_range.ply") && e.contains("face 0"), "{e}");
    let e = read_ply_mesh(&put(&d, "cloud.ply", &good)).unwrap_err().to_string();
    assert!(e.contains("cloud.ply") && e.contains("no faces"), "{e}");
    let _ = std::fs::remove_dir_all(&d);
}

#[cfg(target_os = "linux")]
#[test]
fn non_utf8_file_name() {
    use std::os::unix::ffi::OsStrExt;
    let d = tmpdir("utf8");
    let name = std::ffi::OsStr::from_bytes(b"bad\xff name.ply");
    let p = d.join(name);
    write_ply(&p, &[[1.0, 2.0, 3.0]]).unwrap();
    assert_eq!(read_ply(&p).unwrap(), vec![[1.0, 2.0, 3.0]]);
    std::fs::write(&p, b"ply\nformat ascii 1.0\nend_header\n").unwrap();
    let e = read_ply(&p).unwrap_err().to_string();
    assert!(e.contains("bad\u{fffd} name.ply"), "{e}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn flat_2d() {
    assert!(is_flat_2d(&[[0.0, 0.0, 0.0], [1.0, 2.0, 0.0], [0.5, 0.1, 0.0]]));
    assert!(is_flat_2d(&[[0.0, 0.0, 0.25], [1.0, 2.0, 0.25]]));
    assert!(!is_flat_2d(&[[0.0, 0.0, 0.0], [1.0, 2.0, 0.01]]));
    assert!(!is_flat_2d(&[]));
    assert!(!is_flat_2d(&[[1.0, 1.0, 1.0]]));
}

#[test]
fn resample_sizes() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let pts: Vec<[f32; 3]> = (0..100).map(|i| [i as f32, 0.0, 0.0]).collect();
    // More: a subset without repeats.
    let r = resample(&pts, 40, &mut rng);
    assert_eq!(r.len(), 40);
    let mut xs: Vec<i32> = r.iter().map(|p| p[0] as i32).collect();
    xs.sort();
    xs.dedup();
    assert_eq!(xs.len(), 40);
    // Fewer: every point, then repeats, each point 2 or 3 times (250 = 2 x 100 + 50).
    let r = resample(&pts, 250, &mut rng);
    assert_eq!(r.len(), 250);
    assert_eq!(&r[..100], &pts[..]);
    let mut counts = [0usize; 100];
    r.iter().for_each(|p| counts[p[0] as usize] += 1);
    assert!(counts.iter().all(|&c| c == 2 || c == 3), "{counts:?}");
    assert_eq!(counts.iter().filter(|&&c| c == 3).count(), 50);
    // An exact multiple: each point exactly 4 times (512 stored -> 2,048 asked).
    let r = resample(&pts, 400, &mut rng);
    let mut counts = [0usize; 100];
    r.iter().for_each(|p| counts[p[0] as usize] += 1);
    assert!(counts.iter().all(|&c| c == 4), "{counts:?}");
    // Equal: unchanged.
    assert_eq!(resample(&pts, 100, &mut rng), pts);
    assert!(resample(&[], 10, &mut rng).is_empty());
    assert!(resample(&pts, 0, &mut rng).is_empty());
}
