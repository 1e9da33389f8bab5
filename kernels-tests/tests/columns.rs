//! Column ops (`ops::columns`, shaders/columns.wgsl): slice, pad and concatenate columns,
//! exact copies checked against the CPU, then finite-difference gradient checks.

use kernels_tests::*;
use logan_engine::ops;

#[test]
fn slice_pad_concat_cols_match_cpu() {
    let _g = shared();
    for (si, &(r, c)) in [(1, 1), (3, 7), (257, 3), (2, 300), (0, 4)].iter().enumerate() {
        let x = randn(r * c, 800 + si as u64);
        let xt = tensor(&x, &[r, c]);
        // Tolerance: exact (copies).
        for (start, len) in [(0, c), (0, c / 2), (c / 3, c - c / 3), (c, 0)] {
            let s = ops::slice_cols(&xt, start, len).unwrap();
            assert_eq!(s.shape(), &[r, len]);
            let want: Vec<f32> = (0..r).flat_map(|i| x[i * c + start..i * c + start + len].to_vec()).collect();
            assert_eq!(values(&s), want, "slice_cols [{r},{c}] {start}+{len}");
        }
        for (start, total) in [(0, c), (2, c + 5), (1, c + 1)] {
            let p = ops::pad_cols(&xt, start, total).unwrap();
            assert_eq!(p.shape(), &[r, total]);
            let mut want = vec![0f32; r * total];
            for i in 0..r {
                want[i * total + start..i * total + start + c].copy_from_slice(&x[i * c..(i + 1) * c]);
            }
            assert_eq!(values(&p), want, "pad_cols [{r},{c}] at {start} of {total}");
        }
        let y = randn(r * 2, 900 + si as u64);
        let z = randn(r * 5, 950 + si as u64);
        let e: Vec<f32> = Vec::new();
        let cat = ops::concat_cols(&[&xt, &tensor(&y, &[r, 2]), &tensor(&e, &[r, 0]), &tensor(&z, &[r, 5])]).unwrap();
        assert_eq!(cat.shape(), &[r, c + 7]);
        let want: Vec<f32> = (0..r)
            .flat_map(|i| {
                let mut row = x[i * c..(i + 1) * c].to_vec();
                row.extend_from_slice(&y[i * 2..(i + 1) * 2]);
                row.extend_from_slice(&z[i * 5..(i + 1) * 5]);
                row
            })
            .collect();
        assert_eq!(values(&cat), want, "concat_cols [{r},{c}]");
    }
}

// ---------------------------------------------------------------------------------
// Gradients: GPU autodiff against central differences (h = 1e-4) of the f64 CPU
// reference, the output contracted with random weights. Unless stated otherwise the
// tolerance is abs 1e-4 + rel 1e-3 (f32 GPU arithmetic against an f64 reference whose
// truncation error is O(h^2) ~ 1e-8). Ops with kinks (relu, abs, max) get inputs at
// least 0.05 away from them, so no difference straddles one.

const ABS: f64 = 1e-4;
const REL: f64 = 1e-3;

#[test]
fn grad_slice_pad_concat_cols() {
    let (r, c) = (3, 5);
    check_gradient(
        "slice_cols",
        &[vec![r, c]],
        120,
        &|p| ops::slice_cols(&p[0], 1, 3),
        &|x| (0..r).flat_map(|i| x[0][i * c + 1..i * c + 4].to_vec()).collect(),
        ABS,
        REL,
    );
    check_gradient(
        "pad_cols",
        &[vec![r, c]],
        121,
        &|p| ops::pad_cols(&p[0], 2, c + 4),
        &|x| {
            (0..r)
                .flat_map(|i| {
                    let mut row = vec![0.0; c + 4];
                    row[2..2 + c].copy_from_slice(&x[0][i * c..(i + 1) * c]);
                    row
                })
                .collect()
        },
        ABS,
        REL,
    );
    check_gradient(
        "concat_cols",
        &[vec![r, 2], vec![r, 1], vec![r, 3]],
        122,
        &|p| ops::concat_cols(&[&p[0], &p[1], &p[2]]),
        &|x| {
            (0..r)
                .flat_map(|i| {
                    let mut row = x[0][i * 2..i * 2 + 2].to_vec();
                    row.push(x[1][i]);
                    row.extend_from_slice(&x[2][i * 3..i * 3 + 3]);
                    row
                })
                .collect()
        },
        ABS,
        REL,
    );
    // One input used twice in a concat: the gradients add.
    check_gradient(
        "concat_cols [x | x]",
        &[vec![r, 2]],
        123,
        &|p| ops::concat_cols(&[&p[0], &p[0]]),
        &|x| (0..r).flat_map(|i| [&x[0][i * 2..i * 2 + 2], &x[0][i * 2..i * 2 + 2]].concat()).collect(),
        ABS,
        REL,
    );
}
