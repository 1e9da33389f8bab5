//! Matrix products and the fully connected layer. Shaders: `shaders/matmul.wgsl` (any
//! shape, any adapter) and `shaders/matmul_sg.wgsl` (aligned shapes on CPU adapters with
//! 8-wide subgroups, i.e. llvmpipe: about 2.5x faster there, see [`Plan`]).
//!
//! `matmul(a, b, ta, tb)` = op(a) op(b) with op = transpose where asked;
//! `linear(x, w, b, relu)` = relu?(x w + b) for x `[rows, in]`, w `[in, out]`, b `[out]`.

use crate::device::{gpu, Binding, Gpu, Kernel, UNIFORM_CHUNK_BYTES, UNIFORM_STAGING_BYTES};
use crate::error::{shape_err, Result};
use crate::kernel;
use crate::ops::columns::copy_cols;
use crate::ops::elementwise::{binary_raw, relu_backward, unary_raw, Bcast, Binary, Unary};
use crate::ops::reduce::sum_rows;
use crate::ops::split::{for_each_piece, piece_rows, Cut, Operand};
use crate::ops::Real;
use crate::tensor::{DType, Tensor};

const MATMUL: Kernel = kernel!("matmul.wgsl", "matmul");
const MATMUL_SG: Kernel = kernel!(
    "matmul_sg.wgsl" + "part_share8_subgroup.wgsl" + "part_uniform_chunks.wgsl" + "part_fma8.wgsl",
    "matmul_sg"
);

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
    /// subgroup broadcasts; with `uniform_b`, B is first copied to the uniform staging
    /// buffer (at most 256 KiB, bound as 64 KiB chunks).
    Subgroup { rows: u32, tq: u32, uniform_b: bool },
}

/// Whether `matmul_sg.wgsl` can run this product on this device: it needs 8-wide
/// subgroups (one workgroup is one subgroup), the uniform staging buffer, and aligned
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
pub fn plan_for(g: &Gpu, m: usize, n: usize, k: usize, ta: bool, tb: bool) -> Plan {
    let cpu = g.info.device_type == wgpu::DeviceType::Cpu;
    if cpu && n >= 32 && subgroup_kernel_fits(g, m, n, k, ta) {
        let tq = if n >= 64 { 2 } else { 1 };
        let uniform_b = uniform_chunks(n, k, tb, tq).is_some();
        // 32-row blocks halve the loads of B per FMA. From storage that pays for long K
        // (dW = x^T g: +20%); from uniforms it took the translator's 128 x 256 x 256
        // products (forward, dx, dW) from about 4.2 to 3.7 ms, and was even or better
        // at 512 to 16,384 rows.
        let rows = if m > 16 && (uniform_b || k >= 512) { 32 } else { 16 };
        return Plan::Subgroup { rows, tq, uniform_b };
    }
    Plan::Tiled(tile_for(g.info.device_type, m, n))
}

/// The 64 KiB chunks of the uniform staging buffer that op(B) (`k x n`) fills in
/// `matmul_sg.wgsl`, where it fits there and its chunks split as the kernel's loops need:
/// whole rows of B and a multiple of 4 of them per chunk ([K, N]), or whole columns and a
/// multiple of a workgroup's `32 tq` columns per chunk (TB, [N, K]).
#[doc(hidden)]
pub fn uniform_chunks(n: usize, k: usize, tb: bool, tq: u32) -> Option<u32> {
    let bytes = (k * n * 4) as u64;
    let chunk_vec4s = (UNIFORM_CHUNK_BYTES / 16) as usize;
    let (line, per) = if tb { (k / 4, 32 * tq as usize) } else { (n / 4, 4) };
    let chunks = bytes.div_ceil(UNIFORM_CHUNK_BYTES);
    let splits = chunks == 1 || (chunk_vec4s.is_multiple_of(line) && (chunk_vec4s / line).is_multiple_of(per));
    (bytes <= UNIFORM_STAGING_BYTES && splits).then_some(chunks as u32)
}

fn matmul_raw(a: &Tensor, b: &Tensor, bias: Option<&Tensor>, ta: bool, tb: bool, relu: bool) -> Result<Tensor> {
    matmul_planned(a, b, bias, ta, tb, relu, None)
}

/// Loop trips a split-able reduction may make per invocation: llvmpipe's limit
/// ([`crate::device::loop_trip_limit`]) or a lower test override
/// ([`crate::device::with_split_limits`]); `usize::MAX` where there is none.
fn split_loop_trips() -> Result<usize> {
    let dev = crate::device::loop_trip_limit()?.map_or(usize::MAX, |l| l as usize);
    Ok(crate::device::split_limits_override().map_or(dev, |o| dev.min(o.loop_trips.max(2) as usize)))
}

/// How a product is split over dispatches (chosen by [`matmul_planned`] from the
/// device's binding and loop limits).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Split {
    /// Blocks of rows of C and of A (A not transposed; one block where all fits):
    /// independent, so bitwise the one-dispatch result.
    Rows,
    /// Blocks of rows of C with A transposed: each from a copy of A's columns.
    TransposedRows,
    /// Ranges of K with A transposed and B not (both ranges are contiguous rows, bound in
    /// place), each giving a partial product; the partials are added in order.
    K,
    /// Ranges of K in the other cases, each from copies of A's and B's ranges.
    KByCopies,
}

/// relu?(op(a) op(b) + bias) with a given plan (`None`: the one [`plan_for`] picks), not
/// recorded on the tape. For tests and benchmarks.
///
/// Products whose operands pass the device's storage-binding limit, or whose K passes
/// llvmpipe's loop limit, are split ([`Split`]): by blocks of rows of C, and over ranges
/// of K (the weight gradient x^T g of a layer over many rows). A given plan is used
/// where one dispatch does the whole product or its rows; pieces made of copies take
/// the plan [`plan_for`] picks for them.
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
                || (uniform_b && uniform_chunks(n, k, tb, tq).is_none())
        }
        None => false,
    };
    if refused {
        return shape_err("matmul", format!("{plan:?} does not fit {m}x{n}x{k} (ta={ta}) on this device"));
    }
    if let Some(bias) = bias {
        if bias.numel() != n {
            return shape_err("linear", format!("bias of {} values for {n} outputs", bias.numel()));
        }
    }
    if m == 0 || n == 0 {
        return Tensor::empty(&[m, n], DType::F32, "matmul");
    }
    let g = gpu()?;
    if plan.is_none() && pads_to_subgroup(g, m, n, k, ta) {
        return padded(a, b, bias, p_dims(m, n, k, ta, tb), relu);
    }
    // Each invocation loops over K in steps of 4 (the k tail is straight code); llvmpipe
    // silently cuts a loop short past its limit, so longer K is split into ranges.
    let trips = split_loop_trips()?;
    let long_k = k / 4 >= trips;
    let cap = trips.saturating_sub(1).saturating_mul(4);
    let limit = g.split_binding() as usize;
    let fits = |values: usize| values * 4 <= limit;
    let split = if ta && !fits(m * n) {
        Split::TransposedRows
    } else if ta && (long_k || !fits(k * m) || !fits(k * n)) {
        if tb {
            Split::KByCopies
        } else {
            Split::K
        }
    } else if !ta && (long_k || !fits(k * n)) {
        Split::KByCopies
    } else {
        Split::Rows
    };
    let p = Product { m, n, k, ta, tb, relu, bias: bias.is_some() };
    let summed = match split {
        Split::Rows => {
            let out = Tensor::empty(&[m, n], DType::F32, "matmul")?;
            record_rows(g, a, b, bias, &out, p, plan.unwrap_or_else(|| plan_for(g, m, n, k, ta, tb)))?;
            return Ok(out);
        }
        Split::TransposedRows => return transposed_rows(g, a, b, bias, p),
        Split::K => record_split_k(g, a, b, p, plan, cap)?,
        Split::KByCopies => split_k_by_copies(g, a, b, p, cap)?,
    };
    // A split K adds the bias and applies the ReLU after the sum.
    let with_bias = match bias {
        Some(bias) => binary_raw(&summed, bias, Binary::Add, Bcast::Row)?,
        None => summed,
    };
    if relu {
        unary_raw(&with_bias, Unary::Relu, 0.0, 0.0)
    } else {
        Ok(with_bias)
    }
}

/// Whether an `m x n x k` product that the subgroup kernel refuses only for its sizes
/// (not multiples of 4) is better made by it on zero-padded copies (llvmpipe): the first
/// layers of the set-abstraction levels take 3 + C channels (3, 67, 131), and there the
/// tiled kernel ran at 1.5-4.7 GFLOP/s (the products and gradients of the small preset's
/// step: 326 ms, a quarter of it) where the padded copies cost a memory pass each.
#[doc(hidden)]
pub fn pads_to_subgroup(g: &Gpu, m: usize, n: usize, k: usize, ta: bool) -> bool {
    let up = |x: usize| x.next_multiple_of(4);
    // Only where the padded operands fit one binding each: products split into blocks
    // of rows would pad each block again.
    let fits = |values: usize| (values * 4) as u64 <= g.split_binding();
    // Not for K = 1 (dx of a layer with one output, the critics' last): an outer product
    // has one FMA an output for the padding to speed up, and the tiled kernel makes it in
    // one dispatch where the padded one takes three (two copies), about 50 us each on a
    // 2-core lavapipe.
    g.info.device_type == wgpu::DeviceType::Cpu
        && k > 1
        && !subgroup_kernel_fits(g, m, n, k, ta)
        && up(n) >= 32
        && subgroup_kernel_fits(g, up(m), up(n), up(k), ta)
        && fits(up(m) * up(n))
        && fits(up(m) * up(k))
        && fits(up(k) * up(n))
}

fn p_dims(m: usize, n: usize, k: usize, ta: bool, tb: bool) -> Product {
    Product { m, n, k, ta, tb, relu: false, bias: false }
}

/// `rows x cols` stored matrix `x` in the top-left corner of a `rows4 x cols4` zero one.
fn zero_padded(x: &Tensor, rows4: usize, cols4: usize) -> Result<Tensor> {
    let (rows, cols) = (x.dim(0), x.dim(1));
    if (rows, cols) == (rows4, cols4) {
        return Ok(x.clone());
    }
    let out = Tensor::zeros(&[rows4, cols4])?;
    copy_cols(x, &out, 0, 0, cols)?;
    Ok(out)
}

/// relu?(op(A) op(B) + bias) on copies padded with zeros to multiples of 4 (see
/// [`pads_to_subgroup`]): the zero terms add nothing, the padded rows and columns of C are
/// dropped.
fn padded(a: &Tensor, b: &Tensor, bias: Option<&Tensor>, p: Product, relu: bool) -> Result<Tensor> {
    let Product { m, n, k, ta, tb, .. } = p;
    let (m4, n4, k4) = (m.next_multiple_of(4), n.next_multiple_of(4), k.next_multiple_of(4));
    let g = gpu()?;
    let a4 = if ta { zero_padded(a, k4, m4)? } else { zero_padded(a, m, k4)? };
    let b4 = if tb { zero_padded(b, n4, k4)? } else { zero_padded(b, k4, n4)? };
    let bias4 = match bias {
        Some(bias) if n4 != n => {
            let t = Tensor::zeros(&[n4])?;
            g.copy_at(bias.buffer(), 0, t.buffer(), 0, (n * 4) as u64);
            Some(t)
        }
        other => other.cloned(),
    };
    // Rows of C are padded only with A transposed (the kernel needs M % 4 there).
    let rows = if ta { m4 } else { m };
    let c4 = matmul_planned(&a4, &b4, bias4.as_ref(), ta, tb, relu, None)?;
    let c = if n4 == n {
        c4
    } else {
        let c = Tensor::empty(&[rows, n], DType::F32, "matmul")?;
        copy_cols(&c4, &c, 0, 0, n)?;
        c
    };
    if rows == m {
        return Ok(c);
    }
    let out = Tensor::empty(&[m, n], DType::F32, "matmul")?;
    g.copy_at(c.buffer(), 0, out.buffer(), 0, (m * n * 4) as u64);
    Ok(out)
}

/// C = op(A) op(B) with A transposed ([K, M]) in blocks of rows of C too large for one
/// binding: each block's A columns copied out, its product made (and split) on its own.
fn transposed_rows(g: &Gpu, a: &Tensor, b: &Tensor, bias: Option<&Tensor>, p: Product) -> Result<Tensor> {
    let Product { m, n, k, tb, relu, .. } = p;
    let out = Tensor::empty(&[m, n], DType::F32, "matmul")?;
    let rows = piece_rows("matmul", g, m, Cut::ANY.prefer(32), &[Operand::rows(out.buffer(), n, m * n, &[])])?;
    for i0 in (0..m).step_by(rows) {
        let r = rows.min(m - i0);
        let cols = Tensor::empty(&[k, r], DType::F32, "matmul A columns")?;
        copy_cols(a, &cols, i0, 0, r)?;
        let block = matmul_planned(&cols, b, bias, true, tb, relu, None)?;
        g.copy_at(block.buffer(), 0, out.buffer(), (i0 * n * 4) as u64, (r * n * 4) as u64);
    }
    Ok(out)
}

/// The partial products over K ranges where A's or B's ranges are not contiguous
/// (columns of A not transposed, of B transposed): each range copied out first. The
/// partials are added in order.
fn split_k_by_copies(g: &Gpu, a: &Tensor, b: &Tensor, p: Product, cap: usize) -> Result<Tensor> {
    let Product { m, n, k, ta, tb, .. } = p;
    // Each range's copy of B ([kr, n] or [n, kr]) fits one binding, and so does A's with
    // A transposed ([kr, m]); A's rows ([m, kr]) split further in the range's product.
    let per = (g.split_binding() as usize / 4 / n.max(if ta { m } else { 1 })).min(cap) / 4 * 4;
    if per == 0 {
        return shape_err("matmul", format!("cannot split {m}x{n}x{k} over K: a row passes the storage binding"));
    }
    // Rows k0 .. k0 + kr of a [K, C] operand (contiguous), or its columns of a [C, K] one.
    let range = |t: &Tensor, transposed_k: bool, k0: usize, kr: usize| -> Result<Tensor> {
        let c = t.numel() / k;
        if transposed_k {
            let out = Tensor::empty(&[c, kr], DType::F32, "matmul K range")?;
            copy_cols(t, &out, k0, 0, kr)?;
            Ok(out)
        } else {
            let out = Tensor::empty(&[kr, c], DType::F32, "matmul K range")?;
            g.copy_at(t.buffer(), (k0 * c * 4) as u64, out.buffer(), 0, (kr * c * 4) as u64);
            Ok(out)
        }
    };
    let mut sum: Option<Tensor> = None;
    for k0 in (0..k).step_by(per) {
        let kr = per.min(k - k0);
        let part = matmul_planned(&range(a, !ta, k0, kr)?, &range(b, tb, k0, kr)?, None, ta, tb, false, None)?;
        sum = Some(match sum {
            Some(s) => binary_raw(&s, &part, Binary::Add, Bcast::Same)?,
            None => part,
        });
    }
    Ok(sum.expect("K > 0 gives one range"))
}

/// The shape and options of one product: out [m, n] = relu?(op(a) op(b) + bias).
#[derive(Clone, Copy)]
struct Product {
    m: usize,
    n: usize,
    k: usize,
    ta: bool,
    tb: bool,
    relu: bool,
    bias: bool,
}

impl Product {
    /// The override constants both kernels (matmul.wgsl, matmul_sg.wgsl) take for the
    /// product's options, followed by each kernel's own tuning constants `extra`.
    fn constants(&self, extra: &[(&'static str, f64)]) -> Vec<(&'static str, f64)> {
        let flag = |b: bool| b as u32 as f64;
        let mut c =
            vec![("TA", flag(self.ta)), ("TB", flag(self.tb)), ("BIAS", flag(self.bias)), ("RELU", flag(self.relu))];
        c.extend_from_slice(extra);
        c
    }
}

/// The binding slots of each operand, per kernel (matmul.wgsl also reads vec4 views).
struct Slots {
    a: &'static [u32],
    b: &'static [u32],
    bias: &'static [u32],
    out: &'static [u32],
}

fn slots(plan: Plan) -> Slots {
    match plan {
        Plan::Tiled(_) => Slots { a: &[1, 5], b: &[2, 6], bias: &[3], out: &[4, 7] },
        Plan::Subgroup { .. } => Slots { a: &[5], b: &[6], bias: &[3], out: &[7] },
    }
}

/// The product in blocks of rows of A and C (one block where everything fits; with A
/// transposed always one, as [`Split::Rows`] is chosen only then).
fn record_rows(
    g: &Gpu,
    a: &Tensor,
    b: &Tensor,
    bias: Option<&Tensor>,
    out: &Tensor,
    p: Product,
    plan: Plan,
) -> Result<()> {
    let s = slots(plan);
    // Without a bias, binding 3 still needs a buffer: A's rows serve.
    let a_slots: Vec<u32> = s.a.iter().copied().chain(bias.is_none().then_some(3)).collect();
    let mut operands = vec![
        Operand::rows(a.buffer(), p.k, p.m * p.k, &a_slots),
        Operand::whole(b.buffer(), s.b),
        Operand::rows_out(out.buffer(), p.n, p.m * p.n, s.out),
    ];
    if let Some(bias) = bias {
        operands.push(Operand::whole(bias.buffer(), s.bias));
    }
    // Pieces of 32 rows keep every block where the one-dispatch grid has it (each
    // element is computed the same way wherever it is).
    for_each_piece("matmul", p.m, Cut::ANY.prefer(32), &operands, |piece, binds| {
        dispatch(g, binds, Product { m: piece.rows, ..p }, plan)
    })
}

/// op(A) B over K ranges of at most `cap` (A stored [K, M], B [K, N]): one partial
/// product per range, then the partials added in order (elementwise, so that adding
/// splits too).
fn record_split_k(g: &Gpu, a: &Tensor, b: &Tensor, p: Product, plan: Option<Plan>, cap: usize) -> Result<Tensor> {
    let Product { m, n, k, .. } = p;
    let plan_of = |kr: usize| plan.unwrap_or_else(|| plan_for(g, m, n, kr, true, p.tb));
    // Every range has the same kind of plan (K % 4 is that of every range), so one set
    // of slots; binding 3 (bias) is unused here but must be bound: A's range serves.
    let s = slots(plan_of(k));
    let a_slots: Vec<u32> = s.a.iter().copied().chain(std::iter::once(3)).collect();
    let operands = [Operand::rows(a.buffer(), m, k * m, &a_slots), Operand::rows(b.buffer(), n, k * n, s.b)];
    // K ranges of multiples of 4 keep the vec4 paths (and matmul_sg's K % 4 == 0).
    let cut = Cut::granule(4).cap(cap);
    let ranges = k.div_ceil(piece_rows("matmul", g, k, cut, &operands)?);
    let parts: Vec<Tensor> =
        (0..ranges).map(|_| Tensor::empty(&[m, n], DType::F32, "matmul partial")).collect::<Result<_>>()?;
    for_each_piece("matmul", k, cut, &operands, |piece, binds| {
        let mut binds = binds.to_vec();
        binds.extend(s.out.iter().map(|&slot| (slot, Binding::whole(parts[piece.index].buffer()))));
        dispatch(g, &binds, Product { k: piece.rows, relu: false, bias: false, ..p }, plan_of(piece.rows))
    })?;
    let mut sum = parts[0].clone();
    for part in &parts[1..] {
        sum = binary_raw(&sum, part, Binary::Add, Bcast::Same)?;
    }
    Ok(sum)
}

/// Records one product on the given bindings.
fn dispatch(g: &Gpu, binds: &[(u32, Binding)], p: Product, plan: Plan) -> Result<()> {
    match plan {
        Plan::Tiled(t) => dispatch_tiled(g, binds, p, t),
        Plan::Subgroup { rows, tq, uniform_b } => dispatch_sg(g, binds, p, rows, tq, uniform_b),
    }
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

fn dispatch_sg(g: &Gpu, binds: &[(u32, Binding)], p: Product, rows: u32, tq: u32, uniform_b: bool) -> Result<()> {
    let Product { m, n, k, .. } = p;
    let staging = g.uniform_staging().expect("checked by subgroup_kernel_fits");
    let b = binds.iter().find(|(s, _)| *s == 6).map(|(_, b)| *b).expect("B is bound at 6");
    // UB only matters with UBO: storage products keep UB = 1, so they share one pipeline.
    let chunks = uniform_chunks(n, k, p.tb, tq).filter(|_| uniform_b).unwrap_or(1);
    let copy = uniform_b.then_some((b, staging, (k * n * 4) as u64));
    let gx = (n / 4).div_ceil(8 * tq as usize) as u32;
    let (gy, gz) = row_grid(m.div_ceil(rows as usize) as u64);
    let mut all = binds.to_vec();
    all.extend(g.uniform_chunk_bindings(staging));
    g.dispatch_after_copy(
        &MATMUL_SG,
        &p.constants(&[
            ("TQ", tq as f64),
            ("RB", (rows / 8) as f64),
            ("UBO", uniform_b as u32 as f64),
            ("UB", chunks as f64),
        ]),
        &[m as u32, n as u32, k as u32],
        &all,
        [gx, gy, gz],
        copy,
    )
}

fn dispatch_tiled(g: &Gpu, binds: &[(u32, Binding)], p: Product, t: Tile) -> Result<()> {
    let Product { m, n, k, ta, tb, .. } = p;
    // vec4 views where the 4 values they read are consecutive and aligned.
    let va = if ta { m % 4 == 0 } else { k % 4 == 0 };
    let vb = if tb { k % 4 == 0 } else { n % 4 == 0 };
    let vc = n % 4 == 0;
    let (rows_per_group, cols_per_group) =
        if t.lanes_on_rows { (t.tm * t.wg, 4 * t.tq) } else { (t.tm, 4 * t.tq * t.wg) };
    let gx = n.div_ceil(cols_per_group as usize) as u32;
    let (gy, gz) = row_grid(m.div_ceil(rows_per_group as usize) as u64);
    g.dispatch_bound(
        &MATMUL,
        &p.constants(&[
            ("VA", va as u32 as f64),
            ("VB", vb as u32 as f64),
            ("VC", vc as u32 as f64),
            ("TM", t.tm as f64),
            ("TQ", t.tq as f64),
            ("WG", t.wg as f64),
            ("LANES_ON_ROWS", t.lanes_on_rows as u32 as f64),
        ]),
        &[m as u32, n as u32, k as u32],
        binds,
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
            let g = if relu { relu_backward(g, y)? } else { g.clone() };
            let gx = needs[0].then(|| matmul(&g, &w_, false, true)).transpose()?;
            let gw = needs[1].then(|| matmul(&x_, &g, true, false)).transpose()?;
            let gb = needs[2].then(|| sum_rows(&g)).transpose()?;
            Ok(vec![gx, gw, gb])
        }),
    ))
}

/// CPU reference of op(a) op(b) (+bias, relu) in f64 accumulation, rounded to `T` before
/// the bias is added.
#[allow(clippy::too_many_arguments)]
pub fn matmul_cpu<T: Real>(
    a: &[T],
    b: &[T],
    bias: Option<&[T]>,
    m: usize,
    n: usize,
    k: usize,
    ta: bool,
    tb: bool,
    relu: bool,
) -> Vec<T> {
    let mut c = vec![T::ZERO; m * n];
    for i in 0..m {
        for j in 0..n {
            let mut s = 0f64;
            for kk in 0..k {
                let av = if ta { a[kk * m + i] } else { a[i * k + kk] };
                let bv = if tb { b[j * k + kk] } else { b[kk * n + j] };
                s += av.to_f64() * bv.to_f64();
            }
            let mut v = T::from_f64(s) + bias.map_or(T::ZERO, |bb| bb[j]);
            // max(v, 0), NaN to 0 as f32::max does.
            if relu && v.partial_cmp(&T::ZERO) != Some(std::cmp::Ordering::Greater) {
                v = T::ZERO;
            }
            c[i * n + j] = v;
        }
    }
    c
}
