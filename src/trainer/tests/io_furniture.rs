//! Furniture catalog parsing and the pair builder on a small synthetic catalog (no network).
//! The real build is the ignored test at the end.

use std::io::Write;
use std::path::{Path, PathBuf};

use logan_gpu::data::furniture::*;
use logan_gpu::data::pairs::{Domain, PairLayout, Split};
use logan_gpu::io::ply::read_ply;

fn tmpdir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("logan-io-furn-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

const SAMPLE: &str = "# PluginFurnitureCatalog.properties\n\
id=SweetHome3D#Test\n\
name=Test catalog\n\
license=CC-BY \\u00a9 someone\n\
\n\
id#1=Test#chair1\n\
name#1=Oak chair\n\
category#1=Living room\n\
model#1=/test/chair1/chair1.obj\n\
width#1=40\n\
depth#1=40\n\
height#1=90\n\
modelRotation#1=1 0 0 0 0 1 0 -1 0\n\
\n\
id#2 = Test#table1\n\
name#2 : Round table\n\
model#2=/test/table1.obj\n\
\n\
id#3=Test#lamp\n\
name#3=Desk lamp\n\
model#3=/test/lamp.obj\n\
\n\
id#4=Test#broken\n\
name#4=Bad chair\n\
model#4=/test/bad.obj\n\
modelRotation#4=1 0 0\n\
\n\
id#5=Test#nomodel\n\
name#5=Sofa \\\n    with continuation\n\
\n\
id#6=Test#euro\n\
name#6=Bill 10\\u20ac\n\
model#6=/test/bill.obj\n";

#[test]
fn properties_parsing() {
    let p = parse_properties(SAMPLE);
    assert_eq!(p["id"], "SweetHome3D#Test");
    assert_eq!(p["license"], "CC-BY \u{a9} someone");
    assert_eq!(p["id#2"], "Test#table1");
    assert_eq!(p["name#2"], "Round table");
    assert_eq!(p["name#5"], "Sofa with continuation");
    assert_eq!(p["name#6"], "Bill 10\u{20ac}");
    assert!(!p.keys().any(|k| k.starts_with('#')));
    // ISO-8859-1 bytes (what the real catalogs hold: a (c) sign as 0xA9).
    let latin1 = b"license=GPL \xa9 eTeks\n";
    let p = parse_properties(&decode_properties_bytes(latin1));
    assert_eq!(p["license"], "GPL \u{a9} eTeks");
}

#[test]
fn catalog_entries_and_rotation() {
    let p = parse_properties(SAMPLE);
    let (entries, skipped) = catalog_entries(&p, "test.sh3f");
    let ids: Vec<&str> = entries.iter().map(|e| e.id.as_str()).collect();
    assert_eq!(ids, ["Test#chair1", "Test#table1", "Test#lamp", "Test#euro"]);
    let chair = &entries[0];
    assert_eq!(chair.model, "/test/chair1/chair1.obj");
    assert_eq!(chair.category, "Living room");
    assert_eq!(chair.model_rotation, Some([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]));
    assert_eq!(chair.size, Some([40.0, 90.0, 40.0]));
    assert_eq!(entries[1].model_rotation, None);
    assert_eq!(entries[1].size, None);
    let sk: Vec<&str> = skipped.iter().map(|s| s.id.as_str()).collect();
    assert_eq!(sk, ["Test#broken", "Test#nomodel"]);
    assert!(skipped[0].reason.contains("modelRotation"), "{}", skipped[0].reason);
    assert!(parse_rotation("1 0 0 0 1 0 0 0 x").is_err());
    assert!(parse_rotation("1 0 0 0 1 0 0 0 NaN").is_err());
}

#[test]
fn classification() {
    use FurnitureClass::*;
    let cases = [
        ("Chair", Some(Chair)),
        ("Armchair", Some(Chair)),
        ("Bar stool", Some(Chair)),
        ("Chair with cushion", Some(Chair)),
        ("Baby high chair", None),
        ("Wheelchair", None),
        ("Table", Some(Table)),
        ("Coffee table", Some(Table)),
        ("Wooden desk", Some(Table)),
        ("Desk lamp", None),
        ("Bedside table", None),
        ("Table tennis", None),
        ("Pool table", None),
        ("Sofa 3 seats", Some(Sofa)),
        ("Futon couch", Some(Sofa)),
        ("Opened convertible sofa BZ", None),
        ("Bed 140x190", Some(Bed)),
        ("Bunk bed", Some(Bed)),
        ("Captain's bed", Some(Bed)),
        ("Crib", Some(Bed)),
        ("Sofa bed", None),
        ("Table and chairs", None),
        ("Bedroom lamp", None),
        ("Dog house", None),
    ];
    for (name, want) in cases {
        assert_eq!(classify(name), want, "{name}");
    }
}

#[test]
fn deterministic_split() {
    let ids: Vec<String> = (0..50).map(|i| format!("Cat#m{i}")).collect();
    let refs: Vec<&str> = ids.iter().map(|s| s.as_str()).collect();
    let a = split_test(&refs, 0.2);
    assert_eq!(a.iter().filter(|&&t| t).count(), 10);
    // Order of the input does not matter.
    let mut rev = refs.clone();
    rev.reverse();
    let b = split_test(&rev, 0.2);
    for (i, id) in refs.iter().enumerate() {
        let j = rev.iter().position(|r| r == id).unwrap();
        assert_eq!(a[i], b[j]);
    }
    assert_eq!(split_test(&refs[..2], 0.01).iter().filter(|&&t| t).count(), 1);
    assert_eq!(split_test(&refs[..1], 0.5), vec![false]);
    assert!(split_test(&refs, 0.0).iter().all(|&t| !t));
    assert_eq!(file_stem("Scopia#bed 1/x"), "Scopia_bed_1_x");
}

fn cube_obj(w: f32, h: f32, d: f32) -> String {
    let mut s = String::from("# box\nmtllib box.mtl\no box\n");
    for &x in &[0.0, w] {
        for &y in &[0.0, h] {
            for &z in &[0.0, d] {
                s.push_str(&format!("v {x} {y} {z}\n"));
            }
        }
    }
    s.push_str("vt 0 0\nvn 0 0 1\nusemtl wood\n");
    // Vertex index = 1 + 4x + 2y + z.
    for f in ["1 2 4 3", "5 7 8 6", "1 5 6 2", "3 4 8 7", "1 3 7 5", "2 6 8 4"] {
        let corners: Vec<String> = f.split(' ').map(|v| format!("{v}/1/1")).collect();
        s.push_str(&format!("f {}\n", corners.join(" ")));
    }
    s
}

fn write_sh3f(path: &Path, props: &str, files: &[(&str, Vec<u8>)]) {
    let f = std::fs::File::create(path).unwrap();
    let mut z = zip::ZipWriter::new(f);
    let opts = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Deflated);
    z.start_file("PluginFurnitureCatalog.properties", opts).unwrap();
    z.write_all(props.as_bytes()).unwrap();
    z.start_file("PluginFurnitureCatalog_fr.properties", opts).unwrap();
    z.write_all(b"name#1=Chaise\n").unwrap();
    for (name, bytes) in files {
        z.start_file(*name, opts).unwrap();
        z.write_all(bytes).unwrap();
    }
    z.finish().unwrap();
}

#[test]
fn build_from_synthetic_catalog() {
    let dir = tmpdir("build");
    let ext = dir.join("extracted/usr/share/sweethome3d/furniture");
    std::fs::create_dir_all(&ext).unwrap();
    let mut props = String::from("id=Test\n");
    let mut files = Vec::new();
    let names = ["Chair", "Armchair", "Table", "Desk", "Sofa", "Bed", "Lamp"];
    for (i, name) in names.iter().enumerate() {
        let n = i + 1;
        props.push_str(&format!(
            "id#{n}=Test#m{n}\nname#{n}={name}\ncategory#{n}=Living room\nmodel#{n}=/test/m{n}.obj\n"
        ));
        files.push((format!("test/m{n}.obj"), cube_obj(1.0 + i as f32, 2.0, 3.0).into_bytes()));
    }
    // A duplicate model, an unreadable model, a missing model, an unsupported format.
    props.push_str("id#8=Test#dup\nname#8=Chair\nmodel#8=/test/m1.obj\n");
    props.push_str("id#9=Test#bad\nname#9=Stool\nmodel#9=/test/bad.obj\n");
    files.push(("test/bad.obj".to_string(), b"v 0 0 0\nf 1 2 3\n".to_vec()));
    props.push_str("id#10=Test#missing\nname#10=Bed\nmodel#10=/test/none.obj\n");
    props.push_str("id#11=Test#3ds\nname#11=Table\nmodel#11=/test/t.3ds\n");
    files.push(("test/t.3ds".to_string(), vec![0u8; 10]));
    // Width x height x depth scaling and a rotation about x (z up -> y up).
    props.push_str(
        "id#12=Test#rot\nname#12=Bar stool\nmodel#12=/test/m12.obj\nmodelRotation#12=1 0 0 0 0 1 0 -1 0\n\
         width#12=10\nheight#12=10\ndepth#12=10\n",
    );
    files.push(("test/m12.obj".to_string(), cube_obj(1.0, 2.0, 3.0).into_bytes()));
    let refs: Vec<(&str, Vec<u8>)> = files.iter().map(|(n, b)| (n.as_str(), b.clone())).collect();
    write_sh3f(&ext.join("Test.sh3f"), &props, &refs);
    // An archive that is not a zip is passed over.
    std::fs::write(ext.join("junk.jar"), b"not a zip").unwrap();

    let out = dir.join("out");
    let r = build_furniture_from(&dir.join("extracted"), &out, 64, Some(256), 0.5, 7).unwrap();
    assert_eq!(r.catalogs.len(), 1, "{:?}", r.catalogs);
    assert_eq!(r.entries, 12);
    assert_eq!(r.written[&FurnitureClass::Chair].iter().sum::<usize>(), 3);
    assert_eq!(r.written[&FurnitureClass::Table].iter().sum::<usize>(), 2);
    assert_eq!(r.written[&FurnitureClass::Sofa], [1, 0]);
    assert_eq!(r.written[&FurnitureClass::Bed], [1, 0]);
    let sk: Vec<&str> = r.skipped.iter().map(|s| s.id.as_str()).collect();
    assert_eq!(sk, ["Test#dup", "Test#bad", "Test#missing", "Test#3ds"], "{:?}", r.skipped);
    assert!(r.skipped[1].reason.contains("bad.obj"), "{}", r.skipped[1].reason);
    assert!(r.skipped[3].reason.contains("unsupported"), "{}", r.skipped[3].reason);

    let ct = PairLayout::open(&out.join("chair-table")).unwrap();
    assert_eq!((ct.a.as_str(), ct.b.as_str()), ("chair", "table"));
    let chairs: Vec<PathBuf> =
        [Split::Train, Split::Test].iter().flat_map(|&s| ct.files(Domain::A, s).unwrap()).collect();
    assert_eq!(chairs.len(), 3);
    for f in &chairs {
        let p = read_ply(f).unwrap();
        assert_eq!(p.len(), 64);
        let (lo, hi) = logan_gpu::io::mesh::bounding_box(&p).unwrap();
        let d: f32 = (0..3).map(|k| (hi[k] - lo[k]).powi(2)).sum::<f32>().sqrt();
        assert!(d <= 1.0 + 1e-4 && d > 0.8, "{d}");
        for k in 0..3 {
            assert!(lo[k] >= -0.5 - 1e-4 && hi[k] <= 0.5 + 1e-4);
        }
    }
    // The rotated, rescaled stool is a cube: equal extents.
    let stool = chairs.iter().find(|f| f.to_string_lossy().contains("Test_rot")).unwrap();
    let p = read_ply(stool).unwrap();
    let (lo, hi) = logan_gpu::io::mesh::bounding_box(&p).unwrap();
    for k in 0..3 {
        let e = hi[k] - lo[k];
        assert!((e - 1.0 / 3f32.sqrt()).abs() < 0.05, "extent {k} = {e}");
    }
    let dense = PairLayout::open(&out.join("chair-table-dense")).unwrap();
    assert_eq!((dense.a.as_str(), dense.b.as_str()), ("chair", "table"));
    let df = dense.files(Domain::A, Split::Train).unwrap();
    assert_eq!(read_ply(&df[0]).unwrap().len(), 256);
    assert!(PairLayout::open(&out.join("sofa-bed")).is_ok());
    let tsv = std::fs::read_to_string(out.join("furniture-sources.tsv")).unwrap();
    assert_eq!(tsv.lines().count(), 1 + 7);

    // Deterministic: a second build writes the same bytes.
    let before = std::fs::read(stool).unwrap();
    build_furniture_from(&dir.join("extracted"), &out, 64, Some(256), 0.5, 7).unwrap();
    assert_eq!(std::fs::read(stool).unwrap(), before);

    // Nothing to read is an error naming the folder.
    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let e = build_furniture_from(&empty, &out, 64, None, 0.2, 1).unwrap_err();
    assert!(e.to_string().contains("empty"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The real build: downloads the Debian packages. Run with
/// `LOGAN_FURNITURE_OUT=data LOGAN_FURNITURE_WORK=/tmp/furn cargo test -p logan-gpu --release --test io_furniture -- --ignored --nocapture`.
#[test]
#[ignore]
fn build_real_furniture() {
    let out = PathBuf::from(std::env::var("LOGAN_FURNITURE_OUT").unwrap_or_else(|_| "/tmp/logan-furniture".into()));
    let work = PathBuf::from(std::env::var("LOGAN_FURNITURE_WORK").unwrap_or_else(|_| "/tmp/furn".into()));
    let points = std::env::var("LOGAN_FURNITURE_POINTS").ok().and_then(|s| s.parse().ok()).unwrap_or(2048);
    let dense = std::env::var("LOGAN_FURNITURE_DENSE").ok().and_then(|s| s.parse().ok());
    let frac = std::env::var("LOGAN_FURNITURE_TEST_FRACTION").ok().and_then(|s| s.parse().ok()).unwrap_or(0.2);
    let r = build_furniture(&out, &work, points, dense, frac, 1).unwrap();
    println!("{r}");
    for s in &r.skipped {
        println!("skipped {}: {}", s.id, s.reason);
    }
}
