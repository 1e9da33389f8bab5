//! Matrix products and the fully connected layer. Shaders: `shaders/matmul.wgsl` (any
//! shape, any adapter) and `shaders/matmul_sg.wgsl` (aligned shapes on CPU adapters with
//! 8-wide subgroups, i.e. llvmpipe: about 2.5x faster there, see [`Plan`]).
//!
//! `matmul(a, b, ta, tb)` = op(a) op(b) with op = transpose where asked;
//! `linear(x, w, b, relu)` = relu?(x w + b) for x `[rows, in]`, w `[in, out]`, b `[out]`.

use crate::device::{gpu, Gpu, Kernel, UNIFORM_STAGING_BYTES};
use crate::error::{shape_err, Result};
use crate::kernel;
use crate::ops::elementwise::{mul, unary_raw, Unary};
use crate::ops::reduce::sum_rows;
use crate::tensor::{DType, Tensor};

const MATMUL: Kernel = kernel!("matmul.wgsl", "matmul");
const MATMUL_SG: Kernel = kernel!("matmul_sg.wgsl" + "part_share8_subgroup.wgsl", "matmul_sg");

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
/// themselves ([`tile_for`]); public for tests and benchmarks ([`matmul_planned`] with [`Plan::Tiled`]).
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

/// Which kernel computes a product, and how.
#[doc(hidden)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Plan {
    /// `matmul.wgsl` with this tile.
    Tiled(Tile),
    /// `matmul_sg.wgsl`: `rows` (16 or 32) x `4 tq` columns a lane, A shared through
    /// subgroup broadcasts; with `uniform_b`, op(B) is first copied to the 64 KiB uniform
    /// buffer.
    Subgroup { rows: u32, tq: u32, uniform_b: bool },
}

/// Whether `matmul_sg.wgsl` can run this product on this device: it needs 8-wide
/// subgroups (one workgroup is one subgroup), the 64 KiB uniform buffer, and aligned
/// vec4 loads and stores (K % 4, N % 4 and, with A transposed, M % 4 all zero).
#[doc(hidden)]
pub fn subgroup_kernel_fits(g: &Gpu, m: usize, n: usize, k: usize, ta: bool) -> bool {
    g.features.contains(wgpu::Features::SUBGROUP)
        && g.info.subgroup_min_size == 8
        && g.info.subgroup_max_size == 8
        && g.uniform_staging().is_some()
        && k > 0
        && k.is_multiple_of(4)
        && n.is_multiple_of(4)
        && (!ta || m.is_multiple_of(4))
}

/// The plan for an `m x n x k` product on this device.
///
/// On llvmpipe a storage load is a loop over the 8 lanes, and loads, not FMAs, bound the
/// tiled kernel (about 15% of the FMA peak). `matmul_sg.wgsl` loads each value of A once
/// per subgroup and broadcasts it, and reads B from a uniform buffer where it fits:
/// about 38% of the peak at 65536x128x128 against 15% (benches/, `--only dense`). It is
/// used for outputs at least 32 wide; narrower ones keep the tiled kernel with lanes on
/// rows.
#[doc(hidden)]
pub fn plan_for(g: &Gpu, m: usize, n: usize, k: usize, ta: bool) -> Plan {
    let cpu = g.info.device_type == wgpu::DeviceType::Cpu;
    if cpu && n >= 32 && subgroup_kernel_fits(g, m, n, k, ta) {
        let uniform_b = (k * n * 4) as u64 <= UNIFORM_STAGING_BYTES;
        // 32-row blocks halve the storage loads of B per FMA, which pays for long K
        // (dW = x^T g: +20%) but not where B is a cheap uniform (-5%).
        let rows = if !uniform_b && k >= 512 && m > 16 { 32 } else { 16 };
        return Plan::Subgroup { rows, tq: if n >= 64 { 2 } else { 1 }, uniform_b };
    }
    Plan::Tiled(tile_for(g.info.device_type, m, n))
}

fn matmul_raw(a: &Tensor, b: &Tensor, bias: Option<&Tensor>, ta: bool, tb: bool, relu: bool) -> Result<Tensor> {
    matmul_planned(a, b, bias, ta, tb, relu, None)
}

/// relu?(op(a) op(b) + bias) with a given plan (`None`: the one [`plan_for`] picks), not
/// recorded on the tape. For tests and benchmarks.
#[doc(hidden)]
pub fn matmul_planned(
    a: &Tensor,
    b: &Tensor,
    bias: Option<&Tensor>,
    ta: bool,
    tb: bool,
    relu: bool,
    plan: Option<Plan>,
) -> Result<Tensor> {
    let (m, n, k) = dims("matmul", a, b, ta, tb)?;
    let refused = match plan {
        Some(Plan::Tiled(t)) => ![4, 8, 12, 16].contains(&t.tm) || ![1, 2].contains(&t.tq) || t.wg == 0,
        Some(Plan::Subgroup { rows, tq, uniform_b }) => {
            !subgroup_kernel_fits(gpu()?, m, n, k, ta)
                || ![16, 32].contains(&rows)
                || ![1, 2].contains(&tq)
                || (uniform_b && (k * n * 4) as u64 > UNIFORM_STAGING_BYTES)
        }
        None => false,
    };
    if refused {
        return shape_err("matmul", format!("{plan:?} does not fit {m}x{n}x{k} (ta={ta}) on this device"));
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
    let p = Product { a, b, bias, out: &out, m, n, k, ta, tb, relu };
    match plan.unwrap_or_else(|| plan_for(g, m, n, k, ta)) {
        Plan::Tiled(t) => dispatch_tiled(g, &p, t)?,
        Plan::Subgroup { rows, tq, uniform_b } => dispatch_sg(g, &p, rows, tq, uniform_b)?,
    }
    Ok(out)
}

/// Row blocks past 65,535 spill into z (the shaders read wid.y + wid.z * nwg.y).
fn row_grid(blocks: u64) -> (u32, u32) {
    if blocks > 65535 {
        let z = blocks.div_ceil(65535);
        (blocks.div_ceil(z) as u32, z as u32)
    } else {
        (blocks as u32, 1)
    }
}

/// One product to record: out [m, n] = relu?(op(a) op(b) + bias), inner size k.
#[derive(Clone, Copy)]
struct Product<'t> {
    a: &'t Tensor,
    b: &'t Tensor,
    bias: Option<&'t Tensor>,
    out: &'t Tensor,
    m: usize,
    n: usize,
    k: usize,
    ta: bool,
    tb: bool,
    relu: bool,
}

fn dispatch_sg(g: &Gpu, p: &Product, rows: u32, tq: u32, uniform_b: bool) -> Result<()> {
    let Product { a, b, bias, out, m, n, k, ta, tb, relu } = *p;
    let staging = g.uniform_staging().expect("checked by subgroup_kernel_fits");
    let copy = uniform_b.then(|| (b.buffer(), staging, (k * n * 4) as u64));
    let gx = (n / 4).div_ceil(8 * tq as usize) as u32;
    let (gy, gz) = row_grid(m.div_ceil(rows as usize) as u64);
    g.dispatch_after_copy(
        &MATMUL_SG,
        &[
            ("TA", ta as u32 as f64),
            ("TB", tb as u32 as f64),
            ("BIAS", bias.is_some() as u32 as f64),
            ("RELU", relu as u32 as f64),
            ("TQ", tq as f64),
            ("RB", (rows / 8) as f64),
            ("UBO", uniform_b as u32 as f64),
        ],
        &[m as u32, n as u32, k as u32],
        &[
            (3, bias.map(|t| t.buffer()).unwrap_or(a.buffer())),
            (5, a.buffer()),
            (6, b.buffer()),
            (7, out.buffer()),
            (8, staging),
        ],
        [gx, gy, gz],
        copy,
    )
}

fn dispatch_tiled(g: &Gpu, p: &Product, t: Tile) -> Result<()> {
    let Product { a, b, bias, out, m, n, k, ta, tb, relu } = *p;
    // vec4 views where the 4 values they read are consecutive and aligned.
    let va = if ta { m % 4 == 0 } else { k % 4 == 0 };
    let vb = if tb { k % 4 == 0 } else { n % 4 == 0 };
    let vc = n % 4 == 0;
    let (rows_per_group, cols_per_group) =
        if t.lanes_on_rows { (t.tm * t.wg, 4 * t.tq) } else { (t.tm, 4 * t.tq * t.wg) };
    let gx = n.div_ceil(cols_per_group as usize) as u32;
    let (gy, gz) = row_grid(m.div_ceil(rows_per_group as usize) as u64);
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
        [gx, gy, gz],
    )
}

/// op(a) op(b), differentiable in both.
pub fn matmul(a: &Tensor, b: &Tensor, ta: bool, tb: bool) -> Result<Tensor> {
    let out = matmul_raw(a, b, None, ta, tb, false)?;
    let (a_, b_) = (a.clone(), b.clone());
    Ok(out.record_needs(
        "matmul",
        vec![a.clone(), b.clone()],
        Box::new(move |_, g, needs| {
            // C = A B: dA = G B^T, dB = A^T G; with transposes the roles swap.
            let ga = if !needs[0] {
                None
            } else if ta {
                Some(matmul(&b_, g, tb, true)?)
            } else {
                Some(matmul(g, &b_, false, !tb)?)
            };
            let gb = if !needs[1] {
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
    Ok(out.record_needs(
        "linear",
        vec![x.clone(), w.clone(), b.clone()],
        Box::new(move |y, g, needs| {
            // Through the ReLU the gradient passes where the output is positive; the mask
            // is constant, so this rule is itself differentiable in g, x and w.
            let g = if relu { mul(g, &unary_raw(y, Unary::Step, 0.0, 0.0)?)? } else { g.clone() };
            let gx = needs[0].then(|| matmul(&g, &w_, false, true)).transpose()?;
            let gw = needs[1].then(|| matmul(&x_, &g, true, false)).transpose()?;
            let gb = needs[2].then(|| sum_rows(&g)).transpose()?;
            Ok(vec![gx, gw, gb])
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
