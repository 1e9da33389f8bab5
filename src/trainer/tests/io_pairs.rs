//! The domain-pair layout, cloud loading and the data hash.

use std::path::PathBuf;

use logan_gpu::data::pairs::*;
use logan_gpu::io::ply::write_ply;
use rand::SeedableRng;

fn tmpdir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("logan-io-pairs-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn cloud(n: usize, v: f32) -> Vec<[f32; 3]> {
    (0..n).map(|i| [v, i as f32, 0.5]).collect()
}

#[test]
fn layout_create_open_files() {
    let d = tmpdir("layout");
    let l = PairLayout::create(&d, "chair", "table").unwrap();
    assert_eq!(l.root, d.join("chair-table"));
    assert_eq!(l.dir(Domain::B, Split::Test), d.join("chair-table/table_test"));
    for name in ["b.ply", "a.ply", "c.PLY", ".hidden.ply", "notes.txt"] {
        std::fs::write(l.dir(Domain::A, Split::Train).join(name), b"x").unwrap();
    }
    let o = PairLayout::open(&l.root).unwrap();
    assert_eq!(o, l);
    let names: Vec<String> = o
        .files(Domain::A, Split::Train)
        .unwrap()
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["a.ply", "b.ply", "c.PLY"]);
    let e = o.files(Domain::B, Split::Train).unwrap_err().to_string();
    assert!(e.contains("table_train") && e.contains("no .ply"), "{e}");

    // Names with dashes, and a trailing tag.
    let l2 = PairLayout::create(&d, "thin-stroke", "thick").unwrap();
    let o2 = PairLayout::open(&l2.root).unwrap();
    assert_eq!((o2.a.as_str(), o2.b.as_str()), ("thin-stroke", "thick"));
    let tagged = d.join("chair-table-dense");
    for s in ["chair_train", "chair_test", "table_train", "table_test"] {
        std::fs::create_dir_all(tagged.join(s)).unwrap();
    }
    let o3 = PairLayout::open(&tagged).unwrap();
    assert_eq!((o3.a.as_str(), o3.b.as_str()), ("chair", "table"));

    // Missing folders are named.
    std::fs::remove_dir_all(l.dir(Domain::B, Split::Test)).unwrap();
    let e = PairLayout::open(&l.root).unwrap_err().to_string();
    assert!(e.contains("missing table_test") && e.contains("chair-table"), "{e}");
    let e = PairLayout::open(&d).unwrap_err().to_string();
    assert!(e.contains("<A>-<B>") || e.contains("missing"), "{e}");
    let e = PairLayout::open(&d.join("nope-nope")).unwrap_err().to_string();
    assert!(e.contains("nope-nope") && e.contains("not a folder"), "{e}");
    assert!(PairLayout::create(&d, "a/b", "c").is_err());
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn load_clouds_resample_and_skip() {
    let d = tmpdir("load");
    let mut files = Vec::new();
    for (i, n) in [2048usize, 1000, 1000, 3000].iter().enumerate() {
        let p = d.join(format!("s{i}.ply"));
        write_ply(&p, &cloud(*n, i as f32)).unwrap();
        files.push(p);
    }
    let bad = d.join("s9_bad.ply");
    std::fs::write(&bad, b"ply\nformat ascii 1.0\nend_header\n").unwrap();
    files.push(bad.clone());
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    let e = load_clouds(&files, 2048, false, &mut rng).unwrap_err().to_string();
    assert!(e.contains("s9_bad.ply"), "{e}");
    let (clouds, used, skipped) = load_clouds(&files, 2048, true, &mut rng).unwrap();
    assert_eq!(skipped, 1);
    assert_eq!(used, files[..4]);
    assert!(clouds.iter().all(|c| c.len() == 2048));
    assert_eq!(clouds[0], cloud(2048, 0.0));
    assert!(clouds[3].iter().all(|p| p[0] == 3.0));
    assert!(load_clouds(&[bad], 2048, true, &mut rng).is_err());
    assert!(load_clouds(&files, 0, true, &mut rng).is_err());
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn data_hash_tracks_names_and_bytes() {
    let d = tmpdir("hash");
    let a = d.join("a.ply");
    let b = d.join("b.ply");
    write_ply(&a, &cloud(10, 1.0)).unwrap();
    write_ply(&b, &cloud(10, 2.0)).unwrap();
    let h = data_hash(&[a.clone(), b.clone()]).unwrap();
    assert_eq!(h, data_hash(&[a.clone(), b.clone()]).unwrap());
    assert_ne!(h, data_hash(&[b.clone(), a.clone()]).unwrap());
    // Same bytes elsewhere under the same names: same hash.
    let d2 = d.join("moved");
    std::fs::create_dir_all(&d2).unwrap();
    std::fs::copy(&a, d2.join("a.ply")).unwrap();
    std::fs::copy(&b, d2.join("b.ply")).unwrap();
    assert_eq!(h, data_hash(&[d2.join("a.ply"), d2.join("b.ply")]).unwrap());
    // A renamed file or a changed byte changes it.
    std::fs::rename(d2.join("b.ply"), d2.join("c.ply")).unwrap();
    assert_ne!(h, data_hash(&[d2.join("a.ply"), d2.join("c.ply")]).unwrap());
    write_ply(&b, &cloud(10, 2.5)).unwrap();
    assert_ne!(h, data_hash(&[a.clone(), b.clone()]).unwrap());
    let e = data_hash(&[d.join("gone.ply")]).unwrap_err().to_string();
    assert!(e.contains("gone.ply"), "{e}");
    assert_eq!(fnv1a(b""), 0xcbf2_9ce4_8422_2325);
    assert_eq!(fnv1a(b"a"), 0xaf63_dc4c_8601_ec8c);
    let _ = std::fs::remove_dir_all(&d);
}

/// `translate` and `reconstruct` list an input folder as a domain folder is listed.
#[test]
fn input_folders_list_like_domain_folders() {
    let d = tmpdir("inputs");
    let dir = d.join("shapes");
    std::fs::create_dir_all(dir.join("sub.ply")).unwrap();
    for name in ["b.ply", "a.ply", "c.PLY", ".hidden.ply", "notes.txt"] {
        std::fs::write(dir.join(name), b"x").unwrap();
    }
    let single = d.join("z.Ply");
    std::fs::write(&single, b"x").unwrap();
    let got = logan_gpu::io::ply_inputs(&[dir.clone(), single.clone()]).unwrap();
    assert_eq!(got, [dir.join("a.ply"), dir.join("b.ply"), dir.join("c.PLY"), single]);
    let e = logan_gpu::io::ply_inputs(&[d.join("missing")]).unwrap_err().to_string();
    assert!(e.contains("missing") && e.contains("no such file"), "{e}");
    let empty = d.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let e = logan_gpu::io::ply_inputs(&[empty]).unwrap_err().to_string();
    assert!(e.contains("empty") && e.contains("no .ply files"), "{e}");
    let _ = std::fs::remove_dir_all(&d);
}
