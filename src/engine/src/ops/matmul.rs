//! Matrix products and the fully connected layer. Shader: `shaders/matmul.wgsl`.
//!
//! `matmul(a, b, ta, tb)` = op(a) op(b) with op = transpose where asked;
//! `linear(x, w, b, relu)` = relu?(x w + b) for x `[rows, in]`, w `[in, out]`, b `[out]`.

use crate::device::{gpu, Kernel};
use crate::error::{shape_err, Result};
use crate::kernel;
use crate::ops::elementwise::{mul, unary_raw, Unary};
use crate::ops::reduce::sum_rows;
use crate::tensor::{DType, Tensor};

const MATMUL: Kernel = kernel!("matmul.wgsl", "matmul");

fn dims(op: &str, a: &Tensor, b: &Tensor, ta: bool, tb: bool) -> Result<(usize, usize, usize)> {
    if a.dims() != 2 || b.dims() != 2 || a.dtype() != DType::F32 || b.dtype() != DType::F32 {
        return shape_err(op, format!("expects f32 matrices, got {:?} and {:?}", a.shape(), b.shape()));
    }
    let (m, k) = if ta { (a.dim(1), a.dim(0)) } else { (a.dim(0), a.dim(1)) };
    let (k2, n) = if tb { (b.dim(1), b.dim(0)) } else { (b.dim(0), b.dim(1)) };
    if k != k2 {
        return shape_err(
            op,
            format!(
                "inner sizes differ: {:?}{} x {:?}{}",
                a.shape(),
                if ta { "^T" } else { "" },
                b.shape(),
                if tb { "^T" } else { "" }
            ),
        );
    }
    Ok((m, n, k))
}

/// How the kernel tiles C: each invocation owns `tm` rows x `4 tq` columns, `wg`
/// invocations a workgroup, side by side along the columns (or the rows). The ops pick it
/// themselves ([`tile_for`]); public for tests and benchmarks ([`matmul_tiled`]).
#[doc(hidden)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tile {
    /// Rows per invocation: 4, 8, 12 or 16.
    pub tm: u32,
    /// vec4 column groups per invocation: 1 or 2.
    pub tq: u32,
    /// Invocations per workgroup.
    pub wg: u32,
    pub lanes_on_rows: bool,
}

/// The tile for an `m x n` output on this kind of adapter.
///
/// CPU adapters (llvmpipe): storage loads are emulated lane by lane, so the block per
/// invocation is as large as registers allow (16 x 8; measured best among 4..24 x 4..16)
/// and the workgroup is one 8-wide SIMD group. Narrow outputs put the lanes on the rows
/// so they are not idle. GPUs: 4 x 4 per invocation, 64 invocations, the classic shape
/// (not tuned here).
#[doc(hidden)]
pub fn tile_for(device_type: wgpu::DeviceType, m: usize, n: usize) -> Tile {
    let tq = if n > 4 { 2 } else { 1 };
    if device_type == wgpu::DeviceType::Cpu {
        let wg = 8;
        let lanes_on_rows = n <= 16 && m > n;
        let tm = if lanes_on_rows { 16 } else { m.div_ceil(4).clamp(1, 4) as u32 * 4 };
        Tile { tm, tq, wg, lanes_on_rows }
    } else {
        Tile { tm: 4, tq: 1, wg: 64, lanes_on_rows: n < 64 && m > n }
    }
}

fn matmul_raw(a: &Tensor, b: &Tensor, bias: Option<&Tensor>, ta: bool, tb: bool, relu: bool) -> Result<Tensor> {
    matmul_tiled(a, b, bias, ta, tb, relu, None)
}

/// relu?(op(a) op(b) + bias) with a given tile (`None`: the one [`tile_for`] picks), not
/// recorded on the tape. For tests and benchmarks of the kernel's tilings.
#[doc(hidden)]
pub fn matmul_tiled(
    a: &Tensor,
    b: &Tensor,
    bias: Option<&Tensor>,
    ta: bool,
    tb: bool,
    relu: bool,
    tile: Option<Tile>,
) -> Result<Tensor> {
    let (m, n, k) = dims("matmul", a, b, ta, tb)?;
    if let Some(t) = tile {
        if ![4, 8, 12, 16].contains(&t.tm) || ![1, 2].contains(&t.tq) || t.wg == 0 {
            return shape_err("matmul", format!("unsupported tile {t:?}"));
        }
    }
    // Each invocation loops over K in steps of 4 (the k tail is straight code); llvmpipe
    // would silently cut a loop this long short.
    crate::ops::fps::check_loop_trips("matmul", (k / 4) as u64)?;
    if let Some(bias) = bias {
        if bias.numel() != n {
            return shape_err("linear", format!("bias of {} values for {n} outputs", bias.numel()));
        }
    }
    let out = Tensor::empty(&[m, n], DType::F32, "matmul")?;
    if m == 0 || n == 0 {
        return Ok(out);
    }
    let g = gpu()?;
    let t = tile.unwrap_or_else(|| tile_for(g.info.device_type, m, n));
    // vec4 views where the 4 values they read are consecutive and aligned.
    let va = if ta { m % 4 == 0 } else { k % 4 == 0 };
    let vb = if tb { k % 4 == 0 } else { n % 4 == 0 };
    let vc = n % 4 == 0;
    let (rows_per_group, cols_per_group) =
        if t.lanes_on_rows { (t.tm * t.wg, 4 * t.tq) } else { (t.tm, 4 * t.tq * t.wg) };
    let gx = n.div_ceil(cols_per_group as usize) as u64;
    let gy = m.div_ceil(rows_per_group as usize) as u64;
    // Row blocks past 65,535 spill into z (the shader reads wid.y + wid.z * nwg.y).
    let (gy, gz) = if gy > 65535 {
        let z = gy.div_ceil(65535);
        (gy.div_ceil(z), z)
    } else {
        (gy, 1)
    };
    let b_or_dummy = bias.map(|t| t.buffer()).unwrap_or(a.buffer());
    g.dispatch(
        &MATMUL,
        &[
            ("TA", ta as u32 as f64),
            ("TB", tb as u32 as f64),
            ("VA", va as u32 as f64),
            ("VB", vb as u32 as f64),
            ("VC", vc as u32 as f64),
            ("BIAS", bias.is_some() as u32 as f64),
            ("RELU", relu as u32 as f64),
            ("TM", t.tm as f64),
            ("TQ", t.tq as f64),
            ("WG", t.wg as f64),
            ("LANES_ON_ROWS", t.lanes_on_rows as u32 as f64),
        ],
        &[m as u32, n as u32, k as u32],
        &[
            (1, a.buffer()),
            (2, b.buffer()),
            (3, b_or_dummy),
            (4, out.buffer()),
            (5, a.buffer()),
            (6, b.buffer()),
            (7, out.buffer()),
        ],
        [gx as u32, gy as u32, gz as u32],
    )?;
    Ok(out)
}

/// op(a) op(b), differentiable in both.
pub fn matmul(a: &Tensor, b: &Tensor, ta: bool, tb: bool) -> Result<Tensor> {
    let out = matmul_raw(a, b, None, ta, tb, false)?;
    let (a_, b_) = (a.clone(), b.clone());
    Ok(out.record(
        "matmul",
        vec![a.clone(), b.clone()],
        Box::new(move |_, g| {
            // C = A B: dA = G B^T, dB = A^T G; with transposes the roles swap.
            let ga = if !a_.requires_grad() {
                None
            } else if ta {
                Some(matmul(&b_, g, tb, true)?)
            } else {
                Some(matmul(g, &b_, false, !tb)?)
            };
            let gb = if !b_.requires_grad() {
                None
            } else if tb {
                Some(matmul(g, &a_, true, ta)?)
            } else {
                Some(matmul(&a_, g, !ta, false)?)
            };
            Ok(vec![ga, gb])
        }),
    ))
}

/// The fully connected layer relu?(x w + b), one kernel forward.
pub fn linear(x: &Tensor, w: &Tensor, b: &Tensor, relu: bool) -> Result<Tensor> {
    let out = matmul_raw(x, w, Some(b), false, false, relu)?;
    let (x_, w_) = (x.clone(), w.clone());
    Ok(out.record(
        "linear",
        vec![x.clone(), w.clone(), b.clone()],
        Box::new(move |y, g| {
            // Through the ReLU the gradient passes where the output is positive; the mask
            // is constant, so this rule is itself differentiable in g, x and w.
            let g = if relu { mul(g, &unary_raw(y, Unary::Step, 0.0, 0.0)?)? } else { g.clone() };
            let gx = if x_.requires_grad() { Some(matmul(&g, &w_, false, true)?) } else { None };
            let gw = matmul(&x_, &g, true, false)?;
            let gb = sum_rows(&g)?;
            Ok(vec![gx, Some(gw), Some(gb)])
        }),
    ))
}

/// CPU reference of op(a) op(b) (+bias, relu) in f64 accumulation.
#[allow(clippy::too_many_arguments)]
pub fn matmul_cpu(
    a: &[f32],
    b: &[f32],
    bias: Option<&[f32]>,
    m: usize,
    n: usize,
    k: usize,
    ta: bool,
    tb: bool,
    relu: bool,
) -> Vec<f32> {
    let mut c = vec![0f32; m * n];
    for i in 0..m {
        for j in 0..n {
            let mut s = 0f64;
            for kk in 0..k {
                let av = if ta { a[kk * m + i] } else { a[i * k + kk] };
                let bv = if tb { b[j * k + kk] } else { b[kk * n + j] };
                s += av as f64 * bv as f64;
            }
            let mut v = s as f32 + bias.map_or(0.0, |bb| bb[j]);
            if relu {
                v = v.max(0.0);
            }
            c[i * n + j] = v;
        }
    }
    c
}
