//! Meshes: OBJ quirks, STL, PLY via read_mesh, surface sampling, normalisation.

use std::io::Cursor;
use std::path::{Path, PathBuf};

use logan_gpu::io::mesh::*;
use rand::SeedableRng;

fn tmpdir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("logan-io-mesh-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn put(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

fn obj(text: &str) -> logan_gpu::Result<Mesh> {
    parse_obj(Cursor::new(text.as_bytes().to_vec()), "test.obj")
}

#[test]
fn obj_quirks() {
    // n-gon fan, v/vt/vn, v//vn, v/vt, negative indices, a bad vt index, no normals,
    // CRLF, comments, groups, materials, lines, a continuation, a 2-corner face.
    let m = obj("# comment\r\nmtllib x.mtl\r\no thing\r\ng part\r\nusemtl wood\r\n\
                 v 0 0 0\r\nv 1 0 0\r\nv 1 1 0\r\nv 0.5 1.5 0\r\nv 0 1 0 1.0\r\n\
                 vt 0 0\r\nvn 0 0 1\r\ns off\r\n\
                 f 1/1/1 2/1/1 3/1/1 4/1/1 5/1/1\r\n\
                 f 1//1 2//1 3//1\r\n\
                 f -5/1 -4/1 -3/1\r\n\
                 f 1/99/42 2/0/0 3\r\n\
                 l 1 2\r\nf 1 2\r\n\
                 f 3 \\\r\n  4 5\r\n")
    .unwrap();
    assert_eq!(m.vertices.len(), 5);
    assert_eq!(m.vertices[3], [0.5, 1.5, 0.0]);
    assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 1, 2], [0, 1, 2], [0, 1, 2], [2, 3, 4]]);
    // Negative indices are relative to the vertices defined so far.
    let m = obj("v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\nv 5 5 5\nf -4 -3 -1\n").unwrap();
    assert_eq!(m.triangles, vec![[0, 1, 2], [0, 1, 3]]);
    // Non-UTF-8 names do not matter.
    let mut bytes = b"usemtl caf\xe9\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n".to_vec();
    bytes.extend_from_slice(b"# \xff\xfe\n");
    assert_eq!(parse_obj(Cursor::new(bytes), "x.obj").unwrap().triangles.len(), 1);
}

#[test]
fn obj_errors_name_file_and_line() {
    let cases = [
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", "line 4"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 0\n", "line 4"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf -4 2 3\n", "line 4"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 x\n", "line 4"),
        ("v 0 0 0\nv 1 zero 0\n", "line 2"),
        ("v 0 0\n", "line 1"),
        ("v 0 0 nan\n", "non-finite"),
        ("v 0 0 0\nv 1 0 0\n", "no faces"),
        ("# nothing\n", "no vertices"),
        ("", "no vertices"),
    ];
    for (text, want) in cases {
        let e = obj(text).expect_err(text).to_string();
        assert!(e.contains("test.obj") && e.contains(want), "{text:?}: {e}");
    }
}

#[test]
fn read_mesh_dispatch() {
    let d = tmpdir("dispatch");
    let o = put(&d, "tri.OBJ", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n");
    assert_eq!(read_mesh(&o).unwrap().triangles, vec![[0, 1, 2]]);
    let p = put(
        &d,
        "quad.ply",
        b"ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n\
          element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n",
    );
    assert_eq!(read_mesh(&p).unwrap().triangles.len(), 2);
    for (name, want) in [("x.off", "unsupported"), ("absent.obj", "absent.obj")] {
        let path = if name == "absent.obj" { d.join(name) } else { put(&d, name, b"OFF\n") };
        let e = read_mesh(&path).unwrap_err().to_string();
        assert!(e.contains(name) && e.contains(want), "{e}");
    }
    let sub = d.join("folder.obj");
    std::fs::create_dir_all(&sub).unwrap();
    let e = read_mesh(&sub).unwrap_err().to_string();
    assert!(e.contains("folder.obj") && e.contains("directory"), "{e}");
    let bad = put(&d, "bad.obj", b"v 0 0 0\nf 1 2 3\n");
    let e = read_mesh(&bad).unwrap_err().to_string();
    assert!(e.contains("bad.obj") && e.contains("line 2"), "{e}");
    let _ = std::fs::remove_dir_all(&d);
}

fn stl_binary(tris: &[[[f32; 3]; 3]], header: &[u8]) -> Vec<u8> {
    let mut b = vec![0u8; 80];
    b[..header.len()].copy_from_slice(header);
    b.extend_from_slice(&(tris.len() as u32).to_le_bytes());
    for t in tris {
        b.extend_from_slice(&[0u8; 12]);
        for v in t {
            for c in v {
                b.extend_from_slice(&c.to_le_bytes());
            }
        }
        b.extend_from_slice(&[0u8; 2]);
    }
    b
}

#[test]
fn stl_ascii_and_binary() {
    let d = tmpdir("stl");
    let ascii = "solid test\n facet normal 0 0 1\n  outer loop\n   vertex 0 0 0\n   vertex 1 0 0\n   vertex 0 1 0\n  endloop\n endfacet\n\
                 facet normal 0 0 1\n outer loop\n vertex 1 0 0\n vertex 1 1 0\n vertex 0 1 0\n endloop\n endfacet\nendsolid test\n";
    let m = read_mesh(&put(&d, "a.stl", ascii.as_bytes())).unwrap();
    assert_eq!(m.triangles.len(), 2);
    assert_eq!(m.vertices[4], [1.0, 1.0, 0.0]);
    let tris = [[[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 2.0, 0.0]]];
    // A binary header that starts with "solid" is still binary (size decides).
    for (name, head) in [("b.stl", &b"binary"[..]), ("solid.stl", &b"solid but binary"[..])] {
        let m = read_mesh(&put(&d, name, &stl_binary(&tris, head))).unwrap();
        assert_eq!(m.vertices, vec![[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 2.0, 0.0]]);
        assert_eq!(m.triangles, vec![[0, 1, 2]]);
    }
    let mut trunc = stl_binary(&tris, b"binary");
    trunc.truncate(trunc.len() - 3);
    let nan = stl_binary(&[[[f32::NAN, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]], b"x");
    for (name, bytes, want) in [
        ("trunc.stl", trunc, "claims 1 triangles"),
        ("tiny.stl", b"abc".to_vec(), "not an STL"),
        ("nan.stl", nan, "non-finite"),
        ("open.stl", b"solid x\nfacet\nouter loop\nvertex 0 0 0\n".to_vec(), "endloop"),
        ("word.stl", b"solid x\nouter loop\nvertex 0 a 0\n".to_vec(), "line 3"),
        ("none.stl", b"solid x\nendsolid x\n".to_vec(), "no triangles"),
    ] {
        let e = read_mesh(&put(&d, name, &bytes)).unwrap_err().to_string();
        assert!(e.contains(name) && e.contains(want), "{e}");
    }
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn sample_unit_square_uniform() {
    // A unit square as one large and three small triangles (a fan from a corner of
    // unequal pieces): uniform density must not depend on how it is cut.
    let m = Mesh {
        vertices: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.1, 0.0]],
        triangles: vec![[0, 1, 4], [0, 4, 2], [0, 2, 3]],
    };
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    let n = 40_000;
    let pts = sample_surface(&m, n, &mut rng).unwrap();
    assert_eq!(pts.len(), n);
    let mut grid = [[0usize; 4]; 4];
    for p in &pts {
        assert!(p[2] == 0.0 && (0.0..=1.0).contains(&p[0]) && (0.0..=1.0).contains(&p[1]), "{p:?}");
        grid[(p[0] * 4.0).min(3.0) as usize][(p[1] * 4.0).min(3.0) as usize] += 1;
    }
    let want = n as f64 / 16.0;
    for row in grid {
        for c in row {
            assert!((c as f64 - want).abs() < 0.1 * want, "{grid:?}");
        }
    }
    // Degenerate triangles are never chosen, zero area overall is an error, bad indices too.
    let flat = Mesh { vertices: vec![[0.0; 3], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], triangles: vec![[0, 1, 2]] };
    assert!(sample_surface(&flat, 10, &mut rng).unwrap_err().to_string().contains("zero surface area"));
    let empty = Mesh::default();
    assert!(sample_surface(&empty, 10, &mut rng).is_err());
    let bad = Mesh { vertices: vec![[0.0; 3]], triangles: vec![[0, 1, 2]] };
    assert!(sample_surface(&bad, 10, &mut rng).is_err());
    let mut with_flat = m.clone();
    with_flat.vertices.push([5.0, 5.0, 5.0]);
    with_flat.triangles.push([5, 5, 5]);
    let pts = sample_surface(&with_flat, 1000, &mut rng).unwrap();
    assert!(pts.iter().all(|p| p[0] <= 1.0));
}

#[test]
fn normalise_and_rotate() {
    let mut pts = vec![[1.0, 2.0, 3.0], [3.0, 6.0, 7.0], [2.0, 3.0, 4.0]];
    normalize_unit_diagonal(&mut pts);
    let (lo, hi) = bounding_box(&pts).unwrap();
    let diag: f32 = (0..3).map(|k| (hi[k] - lo[k]).powi(2)).sum::<f32>().sqrt();
    assert!((diag - 1.0).abs() < 1e-6);
    for k in 0..3 {
        assert!((lo[k] + hi[k]).abs() < 1e-6);
    }
    let mut one = vec![[5.0, 5.0, 5.0]];
    normalize_unit_diagonal(&mut one);
    assert_eq!(one, vec![[0.0, 0.0, 0.0]]);
    normalize_unit_diagonal(&mut []);

    // 90 degrees about z: x -> y.
    let mut m = Mesh { vertices: vec![[1.0, 0.0, 0.0], [0.0, 2.0, 3.0]], triangles: vec![] };
    apply_rotation(&mut m, [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]);
    assert_eq!(m.vertices, vec![[0.0, 1.0, 0.0], [-2.0, 0.0, 3.0]]);

    // compact drops unused vertices and bad triangles.
    let mut m = Mesh {
        vertices: vec![[9.0; 3], [0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
        triangles: vec![[1, 2, 3], [1, 2, 7]],
    };
    compact(&mut m);
    assert_eq!(m.vertices.len(), 3);
    assert_eq!(m.triangles, vec![[0, 1, 2]]);
}
