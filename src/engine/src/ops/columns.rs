//! Slice, zero-pad and concatenate along the feature (last) axis of `[rows, cols]`
//! matrices. Shader: `shaders/columns.wgsl`. Each is the adjoint of another:
//! the gradient of a slice is a pad, of a pad a slice, of a concat the slices.

use crate::device::{gpu, grid, Kernel};
use crate::error::{shape_err, Result};
use crate::kernel;
use crate::ops::reduce::dims2;
use crate::ops::split::{for_each_piece, Cut, Operand};
use crate::tensor::{DType, Tensor};

const COPY_COLS: Kernel = kernel!("columns.wgsl", "copy_cols");

/// Copies `len` columns of `src` from `src_off` into `dst` at `dst_off` (same rows).
pub(crate) fn copy_cols(src: &Tensor, dst: &Tensor, src_off: usize, dst_off: usize, len: usize) -> Result<()> {
    let (rows, sc) = (src.dim(0), src.dim(1));
    let dc = dst.dim(1);
    let g = gpu()?;
    // dst is read and written: its other columns stay as they are.
    let operands =
        [Operand::rows(src.buffer(), sc, rows * sc, &[1, 3]), Operand::rows_out(dst.buffer(), dc, rows * dc, &[2, 4])];
    // 4 columns an invocation where every width and offset allows (columns.wgsl).
    let v4 = [sc, dc, src_off, dst_off, len].iter().all(|x| x.is_multiple_of(4));
    for_each_piece("copy_cols", rows, Cut::ANY, &operands, |p, binds| {
        g.dispatch_bound(
            &COPY_COLS,
            &[("V4", v4 as u32 as f64)],
            &[p.rows as u32, sc as u32, dc as u32, src_off as u32, dst_off as u32, len as u32],
            binds,
            grid((p.rows * if v4 { len / 4 } else { len }) as u64, 256),
        )
    })
}

/// Columns `start .. start + len` of `x`.
pub fn slice_cols(x: &Tensor, start: usize, len: usize) -> Result<Tensor> {
    let (r, c) = dims2("slice_cols", x)?;
    if start + len > c || x.dtype() != DType::F32 {
        return shape_err("slice_cols", format!("columns {start}..{} of {:?}", start + len, x.shape()));
    }
    let out = Tensor::empty(&[r, len], DType::F32, "slice_cols")?;
    copy_cols(x, &out, start, 0, len)?;
    Ok(out.record("slice_cols", vec![x.clone()], Box::new(move |_, g| Ok(vec![Some(pad_cols(g, start, c)?)]))))
}

/// `x` placed at columns `start ..` of a zero matrix `total` columns wide.
pub fn pad_cols(x: &Tensor, start: usize, total: usize) -> Result<Tensor> {
    let (r, c) = dims2("pad_cols", x)?;
    if start + c > total || x.dtype() != DType::F32 {
        return shape_err("pad_cols", format!("{:?} at column {start} of {total}", x.shape()));
    }
    let out = Tensor::zeros(&[r, total])?;
    copy_cols(x, &out, 0, start, c)?;
    Ok(out.record("pad_cols", vec![x.clone()], Box::new(move |_, g| Ok(vec![Some(slice_cols(g, start, c)?)]))))
}

/// `[x0 | x1 | ...]` along columns.
pub fn concat_cols(xs: &[&Tensor]) -> Result<Tensor> {
    if xs.is_empty() {
        return shape_err("concat_cols", "nothing to concatenate");
    }
    let rows = xs[0].dims().eq(&2).then(|| xs[0].dim(0));
    let mut widths = Vec::new();
    for x in xs {
        let (r, c) = dims2("concat_cols", x)?;
        if Some(r) != rows || x.dtype() != DType::F32 {
            return shape_err(
                "concat_cols",
                format!("row counts differ: {:?}", xs.iter().map(|t| t.shape().to_vec()).collect::<Vec<_>>()),
            );
        }
        widths.push(c);
    }
    let total: usize = widths.iter().sum();
    let out = Tensor::empty(&[rows.unwrap_or(0), total], DType::F32, "concat_cols")?;
    let mut off = 0;
    for (x, w) in xs.iter().zip(&widths) {
        copy_cols(x, &out, 0, off, *w)?;
        off += w;
    }
    let inputs: Vec<Tensor> = xs.iter().map(|t| (*t).clone()).collect();
    Ok(out.record_needs(
        "concat_cols",
        inputs,
        Box::new(move |_, g, needs| {
            let mut off = 0;
            let mut gs = Vec::new();
            for (w, need) in widths.iter().zip(needs) {
                gs.push(need.then(|| slice_cols(g, off, *w)).transpose()?);
                off += w;
            }
            Ok(gs)
        }),
    ))
}
