//! Gathering point rows by index (PointNet++ grouping) and its deterministic adjoint.
//! Shader: `shaders/group.wgsl`.
//!
//! - [`gather_points`]`(x [B, N, C], idx u32 [B, L]) -> [B, L, C]`:
//!   `out[b, l] = x[b, idx[b, l]]` (a row of zeros where `idx >= N`). Differentiable in
//!   `x`. `gather_points(xyz, fps_idx)` gives the sampled centroids `new_xyz`; with a
//!   ball-query index `[B, M, k]` (viewed as `[B, M * k]`) it gives the neighbours.
//! - [`scatter_add`]`(g [B, L, C], index) -> [B, N, C]`: `out[b, s] = sum of g[b, l]
//!   over the l with idx[b, l] == s`, the adjoint of the gather. Deterministic: no
//!   float atomics; each source adds its entries in ascending `l` order, using the
//!   inverted index ([`GatherIndex::inverse`]: integer counting, a per-cloud prefix
//!   sum, a fill and a per-source rank sort). Its own adjoint is the gather again, so
//!   gradients of gradients work.
//! - [`group`]`(xyz, feats, centroids, idx [B, M, k]) -> [B * M * k, 3 + C]`: neighbour
//!   coordinates relative to their centroid (not divided by the radius), then the
//!   neighbour's features. The shared MLP is `ops::linear` on these rows, the pooling
//!   `ops::max_mid(rows, B * M, k, C_out)`.
//!
//! - [`group_aligned`]: the same rows in the order `[feats | xyz - centroid | 0]`,
//!   `(C + 3)` rounded up to a multiple of 4 wide, so that the shared MLP's first product
//!   runs on 4-aligned rows with no copy: one kernel writes them (C % 4 == 0), where
//!   [`group`] is five passes and a concatenation. [`aligned_weight`] reorders that
//!   layer's weight rows (`[xyz | feats]`, the paper's order, kept in checkpoints) to match.
//!
//! A [`GatherIndex`] computes its inverse once, lazily (the first backward that needs
//! it), and shares it between every gather and scatter made with it.

use crate::device::check_loop_trips;
use crate::device::{gpu, grid, Kernel};
use crate::error::{shape_err, Result};
use crate::kernel;
use crate::ops::cloud::cloud_dims;
use crate::ops::columns::{concat_cols, slice_cols};
use crate::ops::elementwise::{scale, sub};
use crate::ops::reduce::{expand_mid, sum_mid};
use crate::ops::split::{for_each_piece, Cut, Operand};
use crate::ops::Real;
use crate::tensor::{DType, Tensor};
use std::cell::OnceCell;
use std::rc::Rc;

const GATHER: Kernel = kernel!("group.wgsl", "gather");
const INV_COUNT: Kernel = kernel!("group.wgsl", "inv_count");
const INV_SCAN: Kernel = kernel!("group.wgsl", "inv_scan");
const INV_FILL: Kernel = kernel!("group.wgsl", "inv_fill");
const INV_RANK: Kernel = kernel!("group.wgsl", "inv_rank");
const SCATTER_ADD: Kernel = kernel!("group.wgsl", "scatter_add");
const GROUP_ROWS: Kernel = kernel!("group.wgsl", "group_rows");

/// The inverse of a gather index, per cloud: source `s` of cloud `b` was taken by the
/// entries `entries[b, offsets[b, s] .. offsets[b, s + 1]]` (values `l`, ascending).
pub struct Inverse {
    /// u32 `[B, N + 1]`, cloud-local exclusive prefix sums of the per-source counts.
    pub offsets: Tensor,
    /// u32 `[B, L]`: entry numbers grouped by source, ascending within each source.
    pub entries: Tensor,
}

struct Shared {
    idx: Tensor,
    b: usize,
    n: usize,
    l: usize,
    inv: OnceCell<Inverse>,
}

/// A gather index `idx u32 [B, L]` (any shape `[B, ...]`, flattened after B) into
/// clouds of `n` points, with its lazily computed [`Inverse`]. Cheap to clone.
#[derive(Clone)]
pub struct GatherIndex(Rc<Shared>);

impl GatherIndex {
    pub fn new(idx: &Tensor, n: usize) -> Result<GatherIndex> {
        if idx.dtype() != DType::U32 || idx.dims() < 1 {
            return shape_err("gather index", format!("expects u32 [B, ...], got {:?} {:?}", idx.dtype(), idx.shape()));
        }
        let b = idx.dim(0);
        let l = idx.numel().checked_div(b).unwrap_or(0);
        Ok(GatherIndex(Rc::new(Shared { idx: idx.clone(), b, n, l, inv: OnceCell::new() })))
    }
    pub fn idx(&self) -> &Tensor {
        &self.0.idx
    }
    /// Clouds.
    pub fn batch(&self) -> usize {
        self.0.b
    }
    /// Source points per cloud.
    pub fn sources(&self) -> usize {
        self.0.n
    }
    /// Entries per cloud.
    pub fn entries(&self) -> usize {
        self.0.l
    }

    fn params(&self, c: usize) -> [u32; 4] {
        [self.0.b as u32, self.0.n as u32, c as u32, self.0.l as u32]
    }

    /// The inverted index, computed on first use (five small dispatches).
    pub fn inverse(&self) -> Result<&Inverse> {
        if let Some(inv) = self.0.inv.get() {
            return Ok(inv);
        }
        let (b, n, l) = (self.0.b, self.0.n, self.0.l);
        // inv_rank and scatter_add loop over one source's entries (at most L of them).
        check_loop_trips("gather index inverse", l as u64)?;
        check_loop_trips("gather index inverse", (2 * n.div_ceil(256) + 256) as u64)?;
        let g = gpu()?;
        let counts = Tensor::empty(&[b, n], DType::U32, "inv_counts")?;
        let offsets = Tensor::empty(&[b, n + 1], DType::U32, "inv_offsets")?;
        let unsorted = Tensor::empty(&[b, l], DType::U32, "inv_unsorted")?;
        let entries = Tensor::empty(&[b, l], DType::U32, "inv_entries")?;
        let p = self.params(0);
        let idx = self.0.idx.buffer();
        g.clear(counts.buffer());
        g.dispatch(&INV_COUNT, &[], &p, &[(2, idx), (4, counts.buffer())], grid((b * l) as u64, 256))?;
        g.dispatch(&INV_SCAN, &[], &p, &[(4, counts.buffer()), (5, offsets.buffer())], [b as u32, 1, 1])?;
        g.dispatch(
            &INV_FILL,
            &[],
            &p,
            &[(2, idx), (4, counts.buffer()), (5, offsets.buffer()), (6, unsorted.buffer())],
            grid((b * l) as u64, 256),
        )?;
        g.dispatch(
            &INV_RANK,
            &[],
            &p,
            &[(2, idx), (5, offsets.buffer()), (6, unsorted.buffer()), (7, entries.buffer())],
            grid((b * l) as u64, 256),
        )?;
        let _ = self.0.inv.set(Inverse { offsets, entries });
        Ok(self.0.inv.get().expect("just set"))
    }
}

/// Records `kernel` in pieces of whole clouds of `index` (every operand split by
/// cloud), `per_cloud` invocations a cloud, `c` columns.
fn record_clouds(
    op: &str,
    kernel: &Kernel,
    index: &GatherIndex,
    c: usize,
    per_cloud: usize,
    operands: &[Operand],
) -> Result<()> {
    let g = gpu()?;
    // The V4 form (see group.wgsl) makes 4 columns an invocation.
    let v4 = c.is_multiple_of(4);
    let lanes = if v4 { per_cloud / 4 } else { per_cloud };
    let [_, n, c, l] = index.params(c);
    for_each_piece(op, index.batch(), Cut::ANY, operands, |p, binds| {
        g.dispatch_bound(
            kernel,
            &[("V4", v4 as u32 as f64)],
            &[p.rows as u32, n, c, l],
            binds,
            grid((p.rows * lanes) as u64, 256),
        )
    })
}

fn rows_dims(op: &str, x: &Tensor, b: usize, rows: usize) -> Result<usize> {
    if x.dims() != 3 || x.dim(0) != b || x.dim(1) != rows || x.dtype() != DType::F32 {
        return shape_err(op, format!("expects f32 [{b}, {rows}, C], got {:?} {:?}", x.dtype(), x.shape()));
    }
    Ok(x.dim(2))
}

/// `out[b, l] = x[b, idx[b, l]]` for `x [B, N, C]`, `idx u32 [B, L]` (or `[B, ...]`):
/// `[B, L, C]`. Differentiable in `x`.
pub fn gather_points(x: &Tensor, idx: &Tensor) -> Result<Tensor> {
    if x.dims() != 3 {
        return shape_err("gather_points", format!("expects x [B, N, C], got {:?}", x.shape()));
    }
    gather_points_with(x, &GatherIndex::new(idx, x.dim(1))?)
}

/// [`gather_points`] with a shared index (its inverse is computed once for all users).
pub fn gather_points_with(x: &Tensor, index: &GatherIndex) -> Result<Tensor> {
    let (b, n, l) = (index.batch(), index.sources(), index.entries());
    let c = rows_dims("gather_points", x, b, n)?;
    let out = Tensor::empty(&[b, l, c], DType::F32, "gather_points")?;
    // Pieces of whole clouds: indices are cloud-local.
    let operands = [
        Operand::rows(x.buffer(), n * c, b * n * c, &[1, 8]),
        Operand::rows(index.idx().buffer(), l, b * l, &[2]),
        Operand::rows_out(out.buffer(), l * c, b * l * c, &[3, 9]),
    ];
    record_clouds("gather_points", &GATHER, index, c, l * c, &operands)?;
    let index = index.clone();
    Ok(out.record("gather_points", vec![x.clone()], Box::new(move |_, g| Ok(vec![Some(scatter_add(g, &index)?)]))))
}

/// The adjoint of the gather: `g [B, L, C]` summed into `[B, N, C]` per source, in
/// ascending entry order (bitwise reproducible). Differentiable in `g`.
pub fn scatter_add(g: &Tensor, index: &GatherIndex) -> Result<Tensor> {
    let (b, n, l) = (index.batch(), index.sources(), index.entries());
    let c = rows_dims("scatter_add", g, b, l)?;
    let inv = index.inverse()?;
    let out = Tensor::empty(&[b, n, c], DType::F32, "scatter_add")?;
    // Pieces of whole clouds: the inverse is cloud-local.
    let operands = [
        Operand::rows(g.buffer(), l * c, b * l * c, &[1, 8]),
        Operand::rows_out(out.buffer(), n * c, b * n * c, &[3, 9]),
        Operand::rows(inv.offsets.buffer(), n + 1, b * (n + 1), &[5]),
        Operand::rows(inv.entries.buffer(), l, b * l, &[7]),
    ];
    record_clouds("scatter_add", &SCATTER_ADD, index, c, n * c, &operands)?;
    let index = index.clone();
    Ok(out.record(
        "scatter_add",
        vec![g.clone()],
        Box::new(move |_, gg| Ok(vec![Some(gather_points_with(gg, &index)?)])),
    ))
}

/// `(B, N, M, k)` of a grouping's `xyz [B, N, 3]`, `centroids [B, M, 3]`, `idx u32 [B, M, k]`.
fn group_dims(xyz: &Tensor, centroids: &Tensor, idx: &Tensor) -> Result<(usize, usize, usize, usize)> {
    let (b, n) = cloud_dims("group", xyz)?;
    let (b2, m) = cloud_dims("group", centroids)?;
    if b2 != b || idx.dims() != 3 || idx.dim(0) != b || idx.dim(1) != m || idx.dtype() != DType::U32 {
        return shape_err(
            "group",
            format!(
                "xyz {:?}, centroids {:?}, idx {:?} {:?}: expects idx u32 [B, M, k]",
                xyz.shape(),
                centroids.shape(),
                idx.dtype(),
                idx.shape()
            ),
        );
    }
    Ok((b, n, m, idx.dim(2)))
}

/// PointNet++ grouping: `[B * M * k, 3 + C]` rows, row `(b, m, j)` =
/// `[xyz[b, i] - centroids[b, m], feats[b, i]]` with `i = idx[b, m, j]`
/// (`xyz [B, N, 3]`, `feats [B, N, C]` or none, `centroids [B, M, 3]`, `idx u32 [B, M, k]`).
/// Differentiable in `xyz`, `feats` and `centroids`.
pub fn group(xyz: &Tensor, feats: Option<&Tensor>, centroids: &Tensor, idx: &Tensor) -> Result<Tensor> {
    let (b, n, m, k) = group_dims(xyz, centroids, idx)?;
    let rows = b * m * k;
    let index = GatherIndex::new(&idx.reshape(&[b, m * k])?, n)?;
    let nb = gather_points_with(xyz, &index)?.reshape(&[rows, 3])?;
    let cen = expand_mid(&centroids.reshape(&[b * m, 3])?, b * m, k, 3)?.reshape(&[rows, 3])?;
    let rel = sub(&nb, &cen)?;
    match feats {
        None => Ok(rel),
        Some(f) => {
            let c = rows_dims("group", f, b, n)?;
            let gf = gather_points_with(f, &index)?.reshape(&[rows, c])?;
            concat_cols(&[&rel, &gf])
        }
    }
}

/// Width of [`group_aligned`]'s rows for `c` feature columns.
pub fn aligned_width(c: usize) -> usize {
    (c + 3).next_multiple_of(4)
}

/// [`group`]'s rows in the aligned order: row `(b, m, j)` = `[feats[b, i] (C) | xyz[b, i] -
/// centroids[b, m] (3) | zeros]`, [`aligned_width`]`(C)` wide (`C = 0` without features).
/// With C % 4 == 0 one kernel writes them a vec4 at a time (shaders/group.wgsl,
/// group_rows); otherwise they are assembled from [`group`]'s parts. Same values as
/// [`group`], bit for bit. Differentiable in `xyz`, `feats` and `centroids`; its rule
/// computes only the gradients asked for (the encoder's coordinates need none).
pub fn group_aligned(xyz: &Tensor, feats: Option<&Tensor>, centroids: &Tensor, idx: &Tensor) -> Result<Tensor> {
    let (b, n, m, k) = group_dims(xyz, centroids, idx)?;
    let rows = b * m * k;
    let c = match feats {
        Some(f) => rows_dims("group", f, b, n)?,
        None => 0,
    };
    let width = aligned_width(c);
    let index = GatherIndex::new(&idx.reshape(&[b, m * k])?, n)?;
    let out = if !c.is_multiple_of(4) {
        // Assembled from the parts of `group` (and a zero block), for odd widths.
        crate::tensor::no_grad(|| -> Result<Tensor> {
            let plain = group(xyz, feats, centroids, idx)?;
            let zeros = Tensor::zeros(&[rows, width - c - 3])?;
            let (f, r) = (slice_cols(&plain, 3, c)?, slice_cols(&plain, 0, 3)?);
            concat_cols(&[&f, &r, &zeros][..if width > c + 3 { 3 } else { 2 }])
        })?
    } else {
        let out = Tensor::empty(&[rows, width], DType::F32, "group")?;
        if rows > 0 {
            // No features: a small zero buffer stands in for them (the kernel never reads it).
            let none = Tensor::zeros(&[4])?;
            let f = feats.unwrap_or(&none);
            let per = if feats.is_some() { n * c } else { 0 };
            let total = if feats.is_some() { b * n * c } else { 4 };
            let operands = [
                Operand::rows(f.buffer(), per, total, &[8]),
                Operand::rows(index.idx().buffer(), m * k, b * m * k, &[2]),
                Operand::rows_out(out.buffer(), m * k * width, rows * width, &[9]),
                Operand::rows(xyz.buffer(), n * 3, b * n * 3, &[10]),
                Operand::rows(centroids.buffer(), m * 3, b * m * 3, &[11]),
            ];
            let g = gpu()?;
            for_each_piece("group", b, Cut::ANY, &operands, |p, binds| {
                g.dispatch_bound(
                    &GROUP_ROWS,
                    &[],
                    &[p.rows as u32, n as u32, c as u32, (m * k) as u32, k as u32],
                    binds,
                    grid((p.rows * m * k * width / 4) as u64, 256),
                )
            })?;
        }
        out
    };
    let mut inputs = vec![xyz.clone(), centroids.clone()];
    inputs.extend(feats.cloned());
    Ok(out.record_needs(
        "group",
        inputs,
        Box::new(move |_, g, needs| {
            let (need_xyz, need_cen) = (needs[0], needs[1]);
            let rel = if need_xyz || need_cen { Some(slice_cols(g, c, 3)?) } else { None };
            let d_xyz = match (&rel, need_xyz) {
                (Some(r), true) => Some(scatter_add(&r.reshape(&[b, m * k, 3])?, &index)?),
                _ => None,
            };
            let d_cen = match (&rel, need_cen) {
                (Some(r), true) => Some(scale(&sum_mid(r, b * m, k, 3)?, -1.0)?.reshape(&[b, m, 3])?),
                _ => None,
            };
            let mut out = vec![d_xyz, d_cen];
            if needs.len() > 2 {
                out.push(
                    needs[2]
                        .then(|| scatter_add(&slice_cols(g, 0, c)?.reshape(&[b, m * k, c])?, &index))
                        .transpose()?,
                );
            }
            Ok(out)
        }),
    ))
}

/// The weight of a shared MLP's first layer (`[3 + C, out]`: rows for xyz, then for the
/// features, the order of [`group`]) in the row order of [`group_aligned`]: `[w[3..] | w[..3]
/// | zero rows]`, [`aligned_width`]`(C)` rows. Differentiable (its adjoint puts the rows
/// back and drops the zeros).
pub fn aligned_weight(w: &Tensor) -> Result<Tensor> {
    if w.dims() != 2 || w.dim(0) < 3 || w.dtype() != DType::F32 {
        return shape_err("aligned_weight", format!("expects f32 [3 + C, out], got {:?}", w.shape()));
    }
    let (c, o) = (w.dim(0) - 3, w.dim(1));
    let out = Tensor::zeros(&[aligned_width(c), o])?;
    move_rows(w, &out, &[(3, 0, c), (0, c, 3)])?;
    Ok(out.record("aligned_weight", vec![w.clone()], Box::new(move |_, g| Ok(vec![Some(unaligned_weight(g, c)?)]))))
}

/// The adjoint of [`aligned_weight`]: `[3 + C, out]` from its rows.
fn unaligned_weight(g: &Tensor, c: usize) -> Result<Tensor> {
    let o = g.dim(1);
    let out = Tensor::empty(&[3 + c, o], DType::F32, "aligned_weight")?;
    move_rows(g, &out, &[(c, 0, 3), (0, 3, c)])?;
    Ok(out.record("aligned_weight", vec![g.clone()], Box::new(move |_, gg| Ok(vec![Some(aligned_weight(gg)?)]))))
}

/// Copies blocks of whole rows `(from, to, count)` of `src` into `dst` (same width): each
/// block is contiguous, one buffer copy.
fn move_rows(src: &Tensor, dst: &Tensor, blocks: &[(usize, usize, usize)]) -> Result<()> {
    let g = gpu()?;
    let row = src.dim(1) as u64 * 4;
    for &(from, to, count) in blocks {
        g.copy_at(
            src.storage_buffer(),
            src.byte_offset() + from as u64 * row,
            dst.storage_buffer(),
            dst.byte_offset() + to as u64 * row,
            count as u64 * row,
        );
    }
    Ok(())
}

/// CPU reference of [`group_aligned`]: `[b * m * k, aligned_width(c)]`.
#[allow(clippy::too_many_arguments)]
pub fn group_aligned_cpu<T: Real>(
    xyz: &[T],
    feats: Option<&[T]>,
    centroids: &[T],
    idx: &[u32],
    b: usize,
    n: usize,
    m: usize,
    k: usize,
    c: usize,
) -> Vec<T> {
    let plain = group_cpu(xyz, feats, centroids, idx, b, n, m, k, c);
    let width = aligned_width(c);
    let mut out = vec![T::ZERO; b * m * k * width];
    for (r, row) in plain.chunks_exact(3 + c).enumerate() {
        out[r * width..r * width + c].copy_from_slice(&row[3..]);
        out[r * width + c..r * width + c + 3].copy_from_slice(&row[..3]);
    }
    out
}

/// CPU reference of [`gather_points`] (`x [b, n, c]`, `idx [b, l]`): `[b, l, c]`.
pub fn gather_points_cpu<T: Real>(x: &[T], idx: &[u32], b: usize, n: usize, c: usize, l: usize) -> Vec<T> {
    let mut out = vec![T::ZERO; b * l * c];
    for bb in 0..b {
        for e in 0..l {
            let s = idx[bb * l + e] as usize;
            if s < n {
                out[(bb * l + e) * c..(bb * l + e + 1) * c].copy_from_slice(&x[(bb * n + s) * c..(bb * n + s + 1) * c]);
            }
        }
    }
    out
}

/// CPU reference of [`scatter_add`] (`g [b, l, c]`, `idx [b, l]`): `[b, n, c]`, each
/// source summed in ascending entry order, as the GPU does (in f32: bitwise equal).
pub fn scatter_add_cpu<T: Real>(g: &[T], idx: &[u32], b: usize, n: usize, c: usize, l: usize) -> Vec<T> {
    let mut out = vec![T::ZERO; b * n * c];
    for bb in 0..b {
        for e in 0..l {
            let s = idx[bb * l + e] as usize;
            if s < n {
                for ch in 0..c {
                    out[(bb * n + s) * c + ch] += g[(bb * l + e) * c + ch];
                }
            }
        }
    }
    out
}

/// CPU reference of [`group`]: `[b * m * k, 3 + c]` (`c = 0` without features).
#[allow(clippy::too_many_arguments)]
pub fn group_cpu<T: Real>(
    xyz: &[T],
    feats: Option<&[T]>,
    centroids: &[T],
    idx: &[u32],
    b: usize,
    n: usize,
    m: usize,
    k: usize,
    c: usize,
) -> Vec<T> {
    let w = 3 + c;
    let mut out = vec![T::ZERO; b * m * k * w];
    for bb in 0..b {
        for cm in 0..m {
            for j in 0..k {
                let r = (bb * m + cm) * k + j;
                let s = idx[r] as usize;
                let row = &mut out[r * w..(r + 1) * w];
                for d in 0..3 {
                    let v = if s < n { xyz[(bb * n + s) * 3 + d] } else { T::ZERO };
                    row[d] = v - centroids[(bb * m + cm) * 3 + d];
                }
                if let (Some(f), true) = (feats, s < n) {
                    row[3..].copy_from_slice(&f[(bb * n + s) * c..(bb * n + s + 1) * c]);
                }
            }
        }
    }
    out
}
