//! Issue #8, part 6: the PLY reader on random bytes and on random mutations of valid
//! files (ASCII, binary little and big endian, with and without faces) never panics and
//! only answers Ok or Err. 3,000 seeded inputs (the same ones every run; about 0.5 s).

use logan_gpu::io::ply::{read_ply, read_ply_mesh};
use rand::{Rng, SeedableRng};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::Instant;

const INPUTS: usize = 3000;

fn seeds() -> Vec<Vec<u8>> {
    let mut out = Vec::new();
    // Binary little endian cloud.
    let mut b = b"ply\nformat binary_little_endian 1.0\nelement vertex 16\nproperty float x\nproperty float y\nproperty float z\nend_header\n".to_vec();
    for i in 0..48 {
        b.extend_from_slice(&(i as f32 * 0.01).to_le_bytes());
    }
    out.push(b);
    // Binary big endian: doubles, an extra property, faces.
    let mut b = b"ply\nformat binary_big_endian 1.0\ncomment fuzz seed\nelement vertex 4\nproperty double x\nproperty double y\nproperty double z\nproperty uchar red\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n".to_vec();
    for i in 0..4 {
        for k in 0..3 {
            b.extend_from_slice(&((i * 3 + k) as f64 * 0.1).to_be_bytes());
        }
        b.push(200);
    }
    for f in [[0i32, 1, 2], [1, 2, 3]] {
        b.push(3);
        for v in f {
            b.extend_from_slice(&v.to_be_bytes());
        }
    }
    out.push(b);
    // Binary little endian mesh with a uint list count and an extra element.
    let mut b = b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uint uint vertex_indices\nelement edge 1\nproperty int vertex1\nproperty int vertex2\nend_header\n".to_vec();
    for i in 0..9 {
        b.extend_from_slice(&(i as f32).to_le_bytes());
    }
    for v in [3u32, 0, 1, 2] {
        b.extend_from_slice(&v.to_le_bytes());
    }
    for v in [0i32, 1] {
        b.extend_from_slice(&v.to_le_bytes());
    }
    out.push(b);
    // ASCII cloud and ASCII mesh.
    out.push(
        b"ply\nformat ascii 1.0\ncomment c\nelement vertex 5\nproperty float x\nproperty float y\nproperty float z\nend_header\n\
          0 0 0\n1E-5 .5 -2\n0.25 0.5 0.75\n1 1 1\n-1 -1 -1\n"
            .to_vec(),
    );
    out.push(
        b"ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n\
          element face 2\nproperty list uchar int vertex_indices\nend_header\n\
          0 0 0\n1 0 0\n0 1 0\n0 0 1\n4 0 1 2 3\n3 0 1 3\n"
            .to_vec(),
    );
    out
}

/// Replaces one run of digits in the header with an extreme number.
fn mutate_number(b: &mut Vec<u8>, rng: &mut impl Rng) {
    let end = b.windows(10).position(|w| w == b"end_header").unwrap_or(b.len().min(200));
    let digits: Vec<usize> = (0..end).filter(|&i| b[i].is_ascii_digit()).collect();
    if digits.is_empty() {
        return;
    }
    let mut i = digits[rng.random_range(0..digits.len())];
    let mut j = i;
    while i > 0 && b[i - 1].is_ascii_digit() {
        i -= 1;
    }
    while j < b.len() && b[j].is_ascii_digit() {
        j += 1;
    }
    let choices =
        ["0", "1", "4294967295", "4294967296", "18446744073709551615", "99999999999999999999999", "-1", "2", "65536"];
    let n = choices[rng.random_range(0..choices.len())];
    b.splice(i..j, n.bytes());
}

fn mutate(seed: &[u8], rng: &mut impl Rng) -> Vec<u8> {
    let mut b = seed.to_vec();
    for _ in 0..rng.random_range(1..4) {
        if b.is_empty() {
            break;
        }
        let len = b.len();
        match rng.random_range(0..8) {
            0 => {
                let i = rng.random_range(0..len);
                b[i] ^= 1 << rng.random_range(0..8);
            }
            1 => b.truncate(rng.random_range(0..len)),
            2 => {
                let i = rng.random_range(0..len);
                let n = rng.random_range(1..16).min(len - i);
                b.drain(i..i + n);
            }
            3 => {
                let i = rng.random_range(0..=len);
                let junk: Vec<u8> = (0..rng.random_range(1..16)).map(|_| rng.random()).collect();
                b.splice(i..i, junk);
            }
            4 => mutate_number(&mut b, rng),
            5 => {
                // Duplicate a chunk (extra elements, repeated header lines).
                let i = rng.random_range(0..len);
                let n = rng.random_range(1..64).min(len - i);
                let chunk = b[i..i + n].to_vec();
                let at = rng.random_range(0..=b.len());
                b.splice(at..at, chunk);
            }
            6 => {
                let i = rng.random_range(0..len);
                b[i] = [b'\n', b' ', 0, 0xff, b'-', b'e', b'.'][rng.random_range(0..7)];
            }
            _ => {
                // Swap a keyword.
                let words: [&[u8]; 8] =
                    [b"float", b"double", b"uchar", b"list", b"ascii", b"vertex", b"face", b"binary_big_endian"];
                let text = String::from_utf8_lossy(&b).into_owned();
                let from = words[rng.random_range(0..words.len())];
                let to = words[rng.random_range(0..words.len())];
                if let Some(p) = text.find(std::str::from_utf8(from).unwrap()) {
                    if text.is_char_boundary(p) && p + from.len() <= b.len() {
                        b.splice(p..p + from.len(), to.iter().copied());
                    }
                }
            }
        }
    }
    b
}

#[test]
fn ply_reader_never_panics_on_random_or_mutated_input() {
    let tmp = std::env::temp_dir().join(format!("logan-rel-fuzz-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).unwrap();
    let file = tmp.join("fuzz.ply");
    let seeds = seeds();
    for s in &seeds {
        std::fs::write(&file, s).unwrap();
        read_ply(&file).unwrap_or_else(|e| panic!("seed file refused: {e}"));
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(0xf022);
    let t0 = Instant::now();
    let (mut tried, mut ok, mut err) = (0usize, 0usize, 0usize);
    while tried < INPUTS {
        let input: Vec<u8> = match tried % 10 {
            // Pure random bytes.
            0 => (0..rng.random_range(0..512)).map(|_| rng.random()).collect(),
            // A plausible header start, then random bytes.
            1 => {
                let mut b = b"ply\nformat binary_little_endian 1.0\n".to_vec();
                b.extend((0..rng.random_range(0..256)).map(|_| rng.random::<u8>()));
                b
            }
            _ => mutate(&seeds[rng.random_range(0..seeds.len())], &mut rng),
        };
        std::fs::write(&file, &input).unwrap();
        let r = catch_unwind(AssertUnwindSafe(|| (read_ply(&file).is_ok(), read_ply_mesh(&file).is_ok())));
        match r {
            Ok((a, _)) => {
                if a {
                    ok += 1
                } else {
                    err += 1
                }
            }
            Err(_) => {
                let keep = tmp.with_extension("panic.ply");
                std::fs::write(&keep, &input).unwrap();
                panic!("the PLY reader panicked on input {tried} (kept as {})", keep.display());
            }
        }
        if let Err(e) = read_ply(&file) {
            assert!(!e.to_string().contains('\n'), "multi-line error: {e}");
            assert!(e.to_string().contains("fuzz.ply"), "error does not name the file: {e}");
        }
        tried += 1;
    }
    println!(
        "PLY fuzz: {tried} inputs tried in {:.1} s ({ok} read, {err} refused), no panic",
        t0.elapsed().as_secs_f64()
    );
    assert!(ok > 0 && err > 0, "the inputs should include both readable and refused files");
    let _ = std::fs::remove_dir_all(&tmp);
}
