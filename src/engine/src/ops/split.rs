//! Splitting an op's work into pieces whose bindings fit the adapter.
//!
//! One storage binding holds at most `max_storage_buffer_binding_size` bytes (128 MiB on
//! lavapipe) while a tensor may fill a whole buffer (2 GiB there): the paper's grouped
//! features at batch 32 are 512 MiB. An op whose work divides into independent rows
//! (elements, matrix rows, clouds, groups of a max-pool, chunks of a sum) records one
//! dispatch per piece of rows ([`for_each_piece`]), each operand bound to the piece's
//! rows only. The kernels do not change: a piece is the same problem with fewer rows,
//! its buffers bound at offsets. A piece whose offset breaks the device's binding
//! alignment goes through a scratch copy (in, and back out for outputs), so any row
//! count works; piece sizes are chosen so that this is rare.
//!
//! Work that fits is one piece bound to whole buffers, exactly as without splitting.
//! Rows that are independent give bitwise the results of one dispatch; reductions split
//! this way (matrix products over K, sums) add their partial results in a fixed order.

use crate::device::{gpu, Binding, Gpu};
use crate::error::{shape_err, Result};

/// How an operand lies along the split axis.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Layout {
    /// The same whole buffer in every piece (weights, biases, small tables).
    Whole,
    /// `stride` 4-byte values per row from value `base` on, `len` values in all (a
    /// last row may be short).
    Rows { stride: usize, len: usize, base: usize },
}

/// One buffer of a split dispatch and the binding slots it fills.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Operand<'a> {
    pub buffer: &'a wgpu::Buffer,
    pub layout: Layout,
    /// Written by the kernel: a scratch copy goes back after the dispatch.
    pub output: bool,
    pub slots: &'a [u32],
}

impl<'a> Operand<'a> {
    pub fn whole(buffer: &'a wgpu::Buffer, slots: &'a [u32]) -> Operand<'a> {
        Operand { buffer, layout: Layout::Whole, output: false, slots }
    }
    /// An input of `stride` values per row, `len` values in all.
    pub fn rows(buffer: &'a wgpu::Buffer, stride: usize, len: usize, slots: &'a [u32]) -> Operand<'a> {
        Operand { buffer, layout: Layout::Rows { stride, len, base: 0 }, output: false, slots }
    }
    /// An output (or read-and-written operand) of `stride` values per row.
    pub fn rows_out(buffer: &'a wgpu::Buffer, stride: usize, len: usize, slots: &'a [u32]) -> Operand<'a> {
        Operand { output: true, ..Operand::rows(buffer, stride, len, slots) }
    }
    /// The same rows, starting `base` values into the buffer.
    pub fn at(self, base: usize) -> Operand<'a> {
        match self.layout {
            Layout::Rows { stride, len, .. } => Operand { layout: Layout::Rows { stride, len, base }, ..self },
            _ => self,
        }
    }
    fn offset(&self) -> bool {
        matches!(self.layout, Layout::Rows { base, .. } if base > 0)
    }
}

/// Where pieces may be cut: their row counts are multiples of `granule` (but for the
/// last piece), preferably of `prefer` too, and at most `cap`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Cut {
    pub granule: usize,
    pub prefer: usize,
    pub cap: usize,
}

impl Cut {
    /// Any row count.
    pub const ANY: Cut = Cut { granule: 1, prefer: 1, cap: usize::MAX };

    pub fn granule(granule: usize) -> Cut {
        Cut { granule, prefer: granule, ..Cut::ANY }
    }
    pub fn prefer(self, prefer: usize) -> Cut {
        Cut { prefer, ..self }
    }
    pub fn cap(self, cap: usize) -> Cut {
        Cut { cap, ..self }
    }
}

/// One piece: rows `row0 .. row0 + rows`, the `index`-th.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Piece {
    pub index: usize,
    pub row0: usize,
    pub rows: usize,
}

fn gcd(a: usize, b: usize) -> usize {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

fn lcm(a: usize, b: usize) -> usize {
    a / gcd(a, b) * b
}

/// Rows per piece for `rows` rows: as many as every operand's binding and `cut.cap`
/// allow, a multiple of `cut.granule` (but for the last piece) and, where the binding
/// leaves room, of `cut.prefer` and of the row count that keeps offsets aligned.
pub(crate) fn piece_rows(op: &str, g: &Gpu, rows: usize, cut: Cut, operands: &[Operand]) -> Result<usize> {
    let limit = g.split_binding() as usize;
    let align_values = (g.binding_alignment() / 4).max(1) as usize;
    let granule = cut.granule.max(1);
    let mut fit = cut.cap.max(1);
    let mut aligned = 1;
    let mut widest = 0;
    for o in operands {
        match o.layout {
            Layout::Rows { stride, base, .. } if stride > 0 => {
                fit = fit.min(limit / (stride * 4));
                // Offsets base + r * stride are aligned for r a multiple of this (only
                // if base is).
                if base.is_multiple_of(align_values) {
                    aligned = lcm(aligned, align_values / gcd(align_values, stride));
                }
                widest = widest.max(stride * 4);
            }
            _ => {}
        }
    }
    if fit >= rows {
        return Ok(rows.max(1));
    }
    let candidates = [lcm(lcm(granule, cut.prefer.max(1)), aligned), lcm(granule, aligned), granule];
    match candidates.into_iter().find(|&c| fit >= c) {
        Some(c) => Ok(fit / c * c),
        None => shape_err(
            op,
            format!(
                "cannot split: {granule} row(s) of {widest} bytes pass the {limit}-byte storage binding (or {} rows per dispatch)",
                cut.cap
            ),
        ),
    }
}

/// Records `dispatch` once per piece of `rows` rows (see [`piece_rows`]), handing it the
/// piece and each operand's binding for it. One piece binds whole buffers.
pub(crate) fn for_each_piece(
    op: &str,
    rows: usize,
    cut: Cut,
    operands: &[Operand],
    mut dispatch: impl FnMut(Piece, &[(u32, Binding)]) -> Result<()>,
) -> Result<()> {
    let g = gpu()?;
    let per = piece_rows(op, g, rows, cut, operands)?;
    if per >= rows && !operands.iter().any(Operand::offset) {
        let binds: Vec<(u32, Binding)> =
            operands.iter().flat_map(|o| o.slots.iter().map(|&s| (s, Binding::whole(o.buffer)))).collect();
        return dispatch(Piece { index: 0, row0: 0, rows }, &binds);
    }
    for (index, row0) in (0..rows.max(1)).step_by(per).enumerate() {
        let piece = Piece { index, row0, rows: per.min(rows - row0) };
        // Each Rows operand at its rows' offset where that is aligned, else through a
        // scratch copy. A binding of at least 16 bytes suits every view (vec4 arrays too).
        let mut places: Vec<Option<(u64, u64)>> = Vec::with_capacity(operands.len());
        let mut scratch: Vec<Option<wgpu::Buffer>> = Vec::with_capacity(operands.len());
        for o in operands {
            let (start, bytes) = match o.layout {
                Layout::Whole => {
                    places.push(None);
                    scratch.push(None);
                    continue;
                }
                Layout::Rows { stride, len, base } => {
                    let start = (row0 * stride).min(len);
                    let end = ((row0 + piece.rows) * stride).min(len);
                    ((base + start) as u64 * 4, (end - start) as u64 * 4)
                }
            };
            places.push(Some((start, bytes)));
            let size = bytes.max(16);
            if start.is_multiple_of(g.binding_alignment()) && start + size <= o.buffer.size() {
                scratch.push(None);
            } else {
                let tmp = g.alloc(size, "split scratch", false)?;
                if bytes > 0 {
                    g.copy_at(o.buffer, start, &tmp, 0, bytes);
                }
                scratch.push(Some(tmp));
            }
        }
        let mut binds = Vec::new();
        for ((o, place), tmp) in operands.iter().zip(&places).zip(&scratch) {
            let b = match (place, tmp) {
                (None, _) => Binding::whole(o.buffer),
                (Some((_, bytes)), Some(tmp)) => Binding { buffer: tmp, offset: 0, size: Some((*bytes).max(16)) },
                (Some((start, bytes)), None) => {
                    Binding { buffer: o.buffer, offset: *start, size: Some((*bytes).max(16)) }
                }
            };
            binds.extend(o.slots.iter().map(|&s| (s, b)));
        }
        let result = dispatch(piece, &binds);
        for ((o, place), tmp) in operands.iter().zip(&places).zip(scratch) {
            let Some(tmp) = tmp else { continue };
            if let (true, Some((start, bytes))) = (o.output, place) {
                if *bytes > 0 {
                    g.copy_at(&tmp, 0, o.buffer, *start, *bytes);
                }
            }
            g.release(tmp, false);
        }
        result?;
    }
    Ok(())
}
