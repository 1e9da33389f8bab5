//! Issue #8, part 1: a corpus of bad inputs, each given to every command that reads it
//! (the real binary). Each must exit non-zero with one stderr line that names the file and
//! the cause, never panic, and write nothing (no output file or folder, run dir unchanged).

mod common;
use common::make_ring_bar_pair;
use logan_gpu::config::{AeConfig, AeTrainConfig, TranslatorConfig};
use logan_gpu::{stage_ae, stage_encode, stage_gan};
use std::collections::BTreeMap;
use std::ffi::OsString;
use std::os::unix::ffi::OsStringExt;
use std::path::{Path, PathBuf};
use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_logan-gpu");
const POINTS: usize = 64;

fn tiny_model(points: usize) -> AeConfig {
    common::reliability_model(points)
}

fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        let to = dst.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to);
        } else {
            std::fs::copy(e.path(), &to).unwrap();
        }
    }
}

/// Every file under `dir` with its bytes: to check a run dir is unchanged.
fn snapshot(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(p.clone(), std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

fn header(format: &str, count: &str, props: &str) -> String {
    format!("ply\nformat {format} 1.0\nelement vertex {count}\n{props}end_header\n")
}

const XYZ: &str = "property float x\nproperty float y\nproperty float z\n";

fn binary_cloud(count_in_header: usize, actual: usize, bad: Option<f32>) -> Vec<u8> {
    let mut b = header("binary_little_endian", &count_in_header.to_string(), XYZ).into_bytes();
    for i in 0..actual {
        for k in 0..3 {
            let v = if i == actual / 2 && k == 1 { bad.unwrap_or(0.1) } else { 0.01 * (i + k) as f32 };
            b.extend_from_slice(&v.to_le_bytes());
        }
    }
    b
}

fn ascii_cloud(lines: &[&str]) -> Vec<u8> {
    let mut s = header("ascii", &lines.len().to_string(), XYZ);
    for l in lines {
        s.push_str(l);
        s.push('\n');
    }
    s.into_bytes()
}

enum Content {
    File(Vec<u8>),
    /// A folder where a file is expected (empty).
    Dir,
    /// The file, made unreadable (chmod 000).
    Unreadable(Vec<u8>),
}

struct Case {
    name: &'static str,
    /// The bad file's name inside the `ring_train` folder; `None`: the folder itself is
    /// emptied (an empty domain folder).
    file: Option<OsString>,
    content: Content,
    /// Any of these in the message is the cause.
    causes: &'static [&'static str],
}

fn corpus() -> Vec<Case> {
    let ok = ["0.1 0.2 0.3", "0.2 0.3 0.4", "0.3 0.4 0.5", "0.4 0.5 0.6"];
    let mut truncated = binary_cloud(64, 64, None);
    truncated.truncate(truncated.len() - 100);
    let name = |s: &str| Some(OsString::from(s));
    vec![
        Case {
            name: "truncated binary",
            file: name("truncated.ply"),
            content: Content::File(truncated.clone()),
            causes: &["truncated"],
        },
        Case {
            name: "wrong vertex count (more data than declared)",
            file: name("count_low.ply"),
            content: Content::File(binary_cloud(60, 64, None)),
            causes: &["after the last element"],
        },
        Case {
            name: "wrong vertex count (less data than declared)",
            file: name("count_high.ply"),
            content: Content::File(binary_cloud(70, 64, None)),
            causes: &["truncated", "wrong count"],
        },
        Case {
            name: "ASCII missing a column",
            file: name("missing_col.ply"),
            content: Content::File(ascii_cloud(&[ok[0], ok[1], "0.3 0.4", ok[3]])),
            causes: &["missing value"],
        },
        Case {
            name: "ASCII non-numeric",
            file: name("non_numeric.ply"),
            content: Content::File(ascii_cloud(&[ok[0], "0.2 abc 0.4", ok[2], ok[3]])),
            causes: &["not a number"],
        },
        Case {
            name: "ASCII NaN",
            file: name("nan.ply"),
            content: Content::File(ascii_cloud(&[ok[0], ok[1], "0.3 nan 0.5", ok[3]])),
            causes: &["non-finite"],
        },
        Case {
            name: "binary infinity",
            file: name("inf.ply"),
            content: Content::File(binary_cloud(64, 64, Some(f32::INFINITY))),
            causes: &["non-finite"],
        },
        Case {
            name: "zero vertices",
            file: name("zero.ply"),
            content: Content::File(header("binary_little_endian", "0", XYZ).into_bytes()),
            causes: &["zero vertices"],
        },
        Case {
            name: "header claiming billions of vertices",
            file: name("billions.ply"),
            content: Content::File({
                let mut b = header("binary_little_endian", "4000000000", XYZ).into_bytes();
                b.extend_from_slice(&[0u8; 120]);
                b
            }),
            causes: &["claims 4000000000"],
        },
        Case {
            name: "not a PLY file",
            file: name("text.ply"),
            content: Content::File(b"hello, this is not a point cloud\n".to_vec()),
            causes: &["not a PLY file"],
        },
        Case {
            name: "non-UTF-8 file name (truncated content)",
            file: Some(OsString::from_vec(b"bad\xff\xfename.ply".to_vec())),
            content: Content::File(truncated.clone()),
            causes: &["truncated"],
        },
        Case {
            name: "a directory where a file is expected",
            file: name("folder.ply"),
            content: Content::Dir,
            causes: &["directory", "no .ply files"],
        },
        Case {
            name: "an empty domain folder",
            file: None,
            content: Content::Dir,
            causes: &["directory", "no .ply files"],
        },
        Case {
            name: "an unreadable file",
            file: name("unreadable.ply"),
            content: Content::Unreadable(binary_cloud(64, 64, None)),
            causes: &["ermission denied"],
        },
    ]
}

struct Outcome {
    rc: Option<i32>,
    stderr: String,
}

fn run(args: &[&std::ffi::OsStr]) -> Outcome {
    let out = Command::new(BIN).args(args).output().unwrap();
    Outcome { rc: out.status.code(), stderr: String::from_utf8_lossy(&out.stderr).into_owned() }
}

/// `sample` of 32 points from `mesh` into `out`: the same command line for the positive
/// control and for each bad input.
fn sample_args(mesh: &Path, out: &Path) -> Vec<OsString> {
    vec!["sample".into(), mesh.into(), "--points".into(), "32".into(), "--out".into(), out.into()]
}

/// `translate` of one shape to `bar` with `run`'s translator, into `out`.
fn translate_args(run: &Path, shape: &Path, out: &Path) -> Vec<OsString> {
    vec![
        "translate".into(),
        "--run".into(),
        run.into(),
        "--to".into(),
        "bar".into(),
        shape.into(),
        "--out".into(),
        out.into(),
    ]
}

#[test]
fn every_command_refuses_every_bad_input() {
    let tmp = std::env::temp_dir().join(format!("logan-rel-inputs-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).unwrap();
    let good_data = make_ring_bar_pair(&tmp.join("good"), 8, POINTS);

    // A tiny trained run (autoencoder, codes, translator) for encode and translate.
    let run_dir = tmp.join("run");
    let train = AeTrainConfig { epochs: 1, batch: 8, seed: 1, checkpoint_every: 1, ..AeTrainConfig::default() };
    let opts = stage_ae::AeOptions::new(good_data.clone(), run_dir.clone(), tiny_model(POINTS), train.clone());
    stage_ae::train_ae(&opts).unwrap();
    stage_encode::encode(&run_dir, &good_data, false, &stage_ae::emd_params(&train)).unwrap();
    let cfg = TranslatorConfig {
        translator_hidden: vec![16; 2],
        critic_hidden: vec![16; 2],
        epochs: 1,
        batch: 8,
        seed: 2,
        checkpoint_every: 1,
        ..TranslatorConfig::default()
    };
    stage_gan::train_translator(&run_dir, &stage_gan::GanOptions { cfg, resume: false, force: false }).unwrap();

    // Positive controls: the same commands succeed on good inputs, so a refusal below is
    // the bad input's doing.
    let good = good_data.join("ring_train").join("s000.ply");
    let good2 = good_data.join("ring_train").join("s001.ply");
    let mesh = tmp.join("tetra.ply");
    std::fs::write(
        &mesh,
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n\
         element face 4\nproperty list uchar int vertex_indices\nend_header\n\
         0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 1 3\n3 0 2 3\n3 1 2 3\n",
    )
    .unwrap();
    let o = |s: &Path| s.as_os_str().to_owned();
    let controls: Vec<(&str, Vec<OsString>, Option<PathBuf>)> = vec![
        ("emd", vec!["emd".into(), o(&good), o(&good2)], None),
        ("chamfer", vec!["chamfer".into(), o(&good), o(&good2)], None),
        ("sample", sample_args(&mesh, &tmp.join("s.ply")), Some(tmp.join("s.ply"))),
        (
            "translate",
            translate_args(&run_dir, &good, &tmp.join("tr_good")),
            Some(tmp.join("tr_good").join("s000.ply")),
        ),
    ];
    for (what, args, written) in &controls {
        let args: Vec<&std::ffi::OsStr> = args.iter().map(|a| a.as_os_str()).collect();
        let r = run(&args);
        assert_eq!(r.rc, Some(0), "control `{what}` on good input failed: {}", r.stderr);
        if let Some(w) = written {
            assert!(w.exists(), "control `{what}` wrote no {}", w.display());
        }
    }

    let mut checked = 0;
    let mut skipped = Vec::new();
    for (ci, case) in corpus().into_iter().enumerate() {
        // Each case gets its own copy of the data with the bad file among the good ones.
        let data = tmp.join(format!("case{ci}")).join("ring-bar");
        copy_dir(&good_data, &data);
        let ring_train = data.join("ring_train");
        let bad = match &case.file {
            Some(f) => ring_train.join(f),
            None => {
                std::fs::remove_dir_all(&ring_train).unwrap();
                std::fs::create_dir_all(&ring_train).unwrap();
                ring_train.clone()
            }
        };
        match &case.content {
            Content::File(b) => std::fs::write(&bad, b).unwrap(),
            Content::Dir => std::fs::create_dir_all(&bad).unwrap(),
            Content::Unreadable(b) => {
                use std::os::unix::fs::PermissionsExt;
                std::fs::write(&bad, b).unwrap();
                std::fs::set_permissions(&bad, std::fs::Permissions::from_mode(0o000)).unwrap();
                if std::fs::File::open(&bad).is_ok() {
                    println!(
                        "note: skipping case '{}': chmod 000 does not stop this user (root?) from reading",
                        case.name
                    );
                    skipped.push(case.name);
                    continue;
                }
            }
        }
        let name = bad.file_name().unwrap().to_string_lossy().into_owned();
        let out_dir = tmp.join(format!("case{ci}_out"));
        let out_file = tmp.join(format!("case{ci}_sample.ply"));
        let ae_out = tmp.join(format!("case{ci}_ae"));
        // (command, args, output that must stay absent, whether the command reads this input)
        let mut commands: Vec<(&str, Vec<OsString>, Option<PathBuf>)> = Vec::new();
        let in_domain = !matches!(case.content, Content::Dir) || case.file.is_none();
        if in_domain {
            // Commands that read a whole domain folder (a subfolder named *.ply is not a
            // shape there and is not read, so the directory case does not apply).
            commands.push((
                "train-ae",
                vec![
                    "train-ae".into(),
                    "--data".into(),
                    o(&data),
                    "--out".into(),
                    o(&ae_out),
                    "--preset".into(),
                    "small".into(),
                    "--points".into(),
                    POINTS.to_string().into(),
                    "--epochs".into(),
                    "1".into(),
                ],
                Some(ae_out.clone()),
            ));
            commands.push((
                "encode",
                vec!["encode".into(), "--run".into(), o(&run_dir), "--data".into(), o(&data)],
                None,
            ));
        }
        commands.push(("emd", vec!["emd".into(), o(&bad), o(&good)], None));
        commands.push(("emd (second argument)", vec!["emd".into(), o(&good), o(&bad)], None));
        commands.push(("chamfer", vec!["chamfer".into(), o(&bad), o(&good)], None));
        commands.push(("sample", sample_args(&bad, &out_file), Some(out_file.clone())));
        commands.push(("translate", translate_args(&run_dir, &bad, &out_dir), Some(out_dir.clone())));
        for (what, args, absent) in &commands {
            let before = snapshot(&run_dir);
            let args: Vec<&std::ffi::OsStr> = args.iter().map(|a| a.as_os_str()).collect();
            let r = run(&args);
            let ctx = format!("case '{}', command `{what}`: stderr {:?}", case.name, r.stderr);
            assert!(r.rc.is_some_and(|c| c != 0), "{ctx}: exit {:?}, want non-zero", r.rc);
            assert!(!r.stderr.contains("panicked"), "{ctx}: panicked");
            let lines: Vec<&str> = r.stderr.lines().filter(|l| !l.trim().is_empty()).collect();
            assert_eq!(lines.len(), 1, "{ctx}: want exactly one stderr line");
            let line = lines[0];
            assert!(line.starts_with("error: "), "{ctx}: not an error line");
            assert!(line.contains(&name), "{ctx}: does not name '{name}'");
            assert!(case.causes.iter().any(|c| line.contains(c)), "{ctx}: does not say the cause ({:?})", case.causes);
            if let Some(a) = absent {
                assert!(!a.exists(), "{ctx}: left output {}", a.display());
            }
            assert!(snapshot(&run_dir) == before, "{ctx}: changed the run directory");
            checked += 1;
        }
        if let Content::Unreadable(_) = case.content {
            use std::os::unix::fs::PermissionsExt;
            let _ = std::fs::set_permissions(&bad, std::fs::Permissions::from_mode(0o644));
        }
    }
    println!("bad-input corpus: {checked} (case, command) pairs refused cleanly; skipped cases: {skipped:?}");
    assert!(checked >= 70, "only {checked} checks ran");
    let _ = std::fs::remove_dir_all(&tmp);
}
