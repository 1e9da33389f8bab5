//! Elementwise ops: unary maps, binary ops with row / column / scalar broadcasting,
//! affine maps, fills and dropout. Shader: `shaders/elementwise.wgsl`.
//!
//! Broadcasting is limited to what the model needs: `y` is the same shape as `x`, one row
//! (`[cols]` over `[rows, cols]`), one column (`[rows]`), or a single value.

use crate::device::{gpu, grid, Kernel};
use crate::error::{arg_err, shape_err, Result};
use crate::kernel;
use crate::ops::reduce::{sum_all, sum_cols, sum_rows};
use crate::ops::split::{for_each_piece, Cut, Operand};
use crate::ops::Real;
use crate::tensor::{DType, Tensor};

const UNARY: Kernel = kernel!("elementwise.wgsl", "unary");
#[doc(hidden)]
pub const BINARY: Kernel = kernel!("elementwise.wgsl", "binary");
const DROPOUT: Kernel = kernel!("elementwise.wgsl", "dropout");
const FILL: Kernel = kernel!("elementwise.wgsl", "fill");

/// Unary op codes, matching the shader's `switch`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Unary {
    Relu = 0,
    Sigmoid = 1,
    Abs = 2,
    Sqrt = 3,
    Square = 4,
    Step = 5,
    Sign = 6,
    Recip = 7,
    SafeRecip = 8,
    Rsqrt = 9,
    Affine = 10,
    Fill = 11,
}

impl Unary {
    /// The CPU reference of each map.
    pub fn cpu(self, v: f32, a: f32, b: f32) -> f32 {
        match self {
            Unary::Relu => v.max(0.0),
            Unary::Sigmoid => 1.0 / (1.0 + (-v).exp()),
            Unary::Abs => v.abs(),
            Unary::Sqrt => v.max(0.0).sqrt(),
            Unary::Square => v * v,
            Unary::Step => (v > 0.0) as u8 as f32,
            Unary::Sign => {
                if v > 0.0 {
                    1.0
                } else if v < 0.0 {
                    -1.0
                } else {
                    0.0
                }
            }
            Unary::Recip => 1.0 / v,
            Unary::SafeRecip => {
                if v != 0.0 {
                    1.0 / v
                } else {
                    0.0
                }
            }
            Unary::Rsqrt => 1.0 / v.sqrt(),
            Unary::Affine => a * v + b,
            Unary::Fill => a,
        }
    }
}

/// Binary op codes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Binary {
    Add = 0,
    Sub = 1,
    Mul = 2,
    Div = 3,
    /// x where y > 0, else 0 (as x * step(y)): a ReLU's backward in one pass.
    Mask = 4,
}

/// How the second operand broadcasts over the first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bcast {
    Same = 0,
    Row = 1,
    Col = 2,
    Scalar = 3,
}

impl Binary {
    /// The CPU reference of each op.
    pub fn cpu<T: Real>(self, a: T, b: T) -> T {
        match self {
            Binary::Add => a + b,
            Binary::Sub => a - b,
            Binary::Mul => a * b,
            Binary::Div => a / b,
            Binary::Mask => a * if b > T::ZERO { T::from_f64(1.0) } else { T::ZERO },
        }
    }
}

/// CPU reference of [`binary_raw`]: `x [rows, cols]` op `y` broadcast as `bc`.
pub fn binary_cpu<T: Real>(x: &[T], y: &[T], rows: usize, cols: usize, op: Binary, bc: Bcast) -> Vec<T> {
    (0..rows * cols)
        .map(|i| {
            let j = match bc {
                Bcast::Same => i,
                Bcast::Row => i % cols,
                Bcast::Col => i / cols,
                Bcast::Scalar => 0,
            };
            op.cpu(x[i], y[j])
        })
        .collect()
}

fn params(n: usize, cols: usize, a: f32, b: f32) -> [u32; 6] {
    [n as u32, cols as u32, a.to_bits(), b.to_bits(), 0, 0]
}

fn check_f32(op: &str, t: &Tensor) -> Result<()> {
    if t.dtype() != DType::F32 {
        return shape_err(op, "expects an f32 tensor");
    }
    Ok(())
}

/// Runs a unary map without recording it.
pub fn unary_raw(x: &Tensor, op: Unary, a: f32, b: f32) -> Result<Tensor> {
    check_f32("unary", x)?;
    let out = Tensor::empty(x.shape(), DType::F32, "unary")?;
    let n = x.numel();
    let v4 = n.is_multiple_of(4);
    let g = gpu()?;
    let operands = [Operand::rows(x.buffer(), 1, n, &[1, 4]), Operand::rows_out(out.buffer(), 1, n, &[3, 6])];
    for_each_piece("unary", n, Cut::granule(if v4 { 4 } else { 1 }).prefer(256), &operands, |p, binds| {
        g.dispatch_bound(
            &UNARY,
            &[("UNARY", op as u32 as f64), ("V4", v4 as u32 as f64)],
            &params(p.rows, 1, a, b),
            binds,
            grid(if v4 { p.rows / 4 } else { p.rows } as u64, 256),
        )
    })?;
    Ok(out)
}

/// A tensor filled with one value.
pub fn full(shape: &[usize], value: f32) -> Result<Tensor> {
    let out = Tensor::empty(shape, DType::F32, "full")?;
    let n: usize = shape.iter().product();
    let g = gpu()?;
    for_each_piece("full", n, Cut::ANY.prefer(256), &[Operand::rows_out(out.buffer(), 1, n, &[3])], |p, binds| {
        g.dispatch_bound(&FILL, &[], &params(p.rows, 1, value, 0.0), binds, grid(p.rows as u64, 256))
    })?;
    Ok(out)
}

pub fn relu(x: &Tensor) -> Result<Tensor> {
    let out = unary_raw(x, Unary::Relu, 0.0, 0.0)?;
    let xs = x.clone();
    Ok(out.record("relu", vec![x.clone()], Box::new(move |_, g| Ok(vec![Some(relu_backward(g, &xs)?)]))))
}

/// `g` where `y > 0`, else 0: the gradient through a ReLU whose input (or output) is `y`,
/// the same shape as `g`. One kernel, `g * step(y)` bit for bit; differentiable in `g`
/// (the mask is constant almost everywhere), so it also serves gradients of gradients.
pub fn relu_mask(g: &Tensor, y: &Tensor) -> Result<Tensor> {
    if g.shape() != y.shape() {
        return shape_err("relu_mask", format!("gradient {:?} for a mask of {:?}", g.shape(), y.shape()));
    }
    binary_op(g, y, Binary::Mask, Bcast::Same, "relu_mask")
}

/// The ReLU backward of the current path: [`relu_mask`] (one pass), or on the unfused
/// path the two ops it replaced (`g * step(y)`), kept for the fused/unfused comparison.
pub fn relu_backward(g: &Tensor, y: &Tensor) -> Result<Tensor> {
    if crate::device::fused() {
        relu_mask(g, y)
    } else {
        mul(g, &unary_raw(y, Unary::Step, 0.0, 0.0)?)
    }
}

pub fn sigmoid(x: &Tensor) -> Result<Tensor> {
    let out = unary_raw(x, Unary::Sigmoid, 0.0, 0.0)?;
    Ok(out.record(
        "sigmoid",
        vec![x.clone()],
        Box::new(|y, g| {
            let ds = mul(y, &affine(y, -1.0, 1.0)?)?;
            Ok(vec![Some(mul(g, &ds)?)])
        }),
    ))
}

pub fn abs(x: &Tensor) -> Result<Tensor> {
    let out = unary_raw(x, Unary::Abs, 0.0, 0.0)?;
    let xs = x.clone();
    Ok(out.record(
        "abs",
        vec![x.clone()],
        Box::new(move |_, g| Ok(vec![Some(mul(g, &unary_raw(&xs, Unary::Sign, 0.0, 0.0)?)?)])),
    ))
}

pub fn square(x: &Tensor) -> Result<Tensor> {
    let out = unary_raw(x, Unary::Square, 0.0, 0.0)?;
    let xs = x.clone();
    Ok(out.record("square", vec![x.clone()], Box::new(move |_, g| Ok(vec![Some(scale(&mul(g, &xs)?, 2.0)?)]))))
}

/// Square root; its gradient 1 / (2 sqrt x) is taken as 0 where x = 0.
pub fn sqrt(x: &Tensor) -> Result<Tensor> {
    let out = unary_raw(x, Unary::Sqrt, 0.0, 0.0)?;
    Ok(out.record("sqrt", vec![x.clone()], Box::new(|y, g| Ok(vec![Some(scale(&mul(g, &safe_recip(y)?)?, 0.5)?)]))))
}

/// 1 / x, taken as 0 where x = 0; differentiable (-1 / x^2, 0 at 0), so gradient rules
/// built on it can be differentiated again.
pub fn safe_recip(x: &Tensor) -> Result<Tensor> {
    let out = unary_raw(x, Unary::SafeRecip, 0.0, 0.0)?;
    Ok(out.record("safe_recip", vec![x.clone()], Box::new(|r, g| Ok(vec![Some(scale(&mul(g, &mul(r, r)?)?, -1.0)?)]))))
}

/// 1 / sqrt(x).
pub fn rsqrt(x: &Tensor) -> Result<Tensor> {
    let out = unary_raw(x, Unary::Rsqrt, 0.0, 0.0)?;
    Ok(out.record(
        "rsqrt",
        vec![x.clone()],
        Box::new(|y, g| {
            // d/dx x^-1/2 = -1/2 x^-3/2 = -1/2 y^3
            let y3 = mul(&mul(y, y)?, y)?;
            Ok(vec![Some(scale(&mul(g, &y3)?, -0.5)?)])
        }),
    ))
}

/// a * x + b.
pub fn affine(x: &Tensor, a: f32, b: f32) -> Result<Tensor> {
    let out = unary_raw(x, Unary::Affine, a, b)?;
    Ok(out.record("affine", vec![x.clone()], Box::new(move |_, g| Ok(vec![Some(scale(g, a)?)]))))
}

pub fn scale(x: &Tensor, s: f32) -> Result<Tensor> {
    affine(x, s, 0.0)
}

fn check_bcast(op: &str, x: &Tensor, y: &Tensor, bc: Bcast) -> Result<usize> {
    let cols = if x.dims() >= 2 { *x.shape().last().unwrap() } else { 1 };
    let ok = match bc {
        Bcast::Same => x.shape() == y.shape(),
        Bcast::Scalar => y.numel() == 1,
        Bcast::Row => x.dims() == 2 && y.numel() == x.dim(1),
        Bcast::Col => x.dims() == 2 && y.numel() == x.dim(0),
    };
    if !ok || x.dtype() != DType::F32 || y.dtype() != DType::F32 {
        return shape_err(op, format!("cannot combine {:?} with {:?} ({bc:?})", x.shape(), y.shape()));
    }
    Ok(cols.max(1))
}

fn binary_with(x: &Tensor, y: &Tensor, op: Binary, bc: Bcast, cols: usize) -> Result<Tensor> {
    let out = Tensor::empty(x.shape(), DType::F32, "binary")?;
    let n = x.numel();
    // vec4 views where 4 consecutive outputs read 4 consecutive x (and y, or one y).
    let v4 = n.is_multiple_of(4) && (matches!(bc, Bcast::Same | Bcast::Scalar) || cols.is_multiple_of(4));
    // Pieces are runs of elements, or of whole rows where y broadcasts along them.
    let (rows, stride, y_op) = match bc {
        Bcast::Same => (n, 1, Operand::rows(y.buffer(), 1, n, &[2, 5])),
        Bcast::Scalar => (n, 1, Operand::whole(y.buffer(), &[2, 5])),
        Bcast::Row => (n / cols, cols, Operand::whole(y.buffer(), &[2, 5])),
        Bcast::Col => (n / cols, cols, Operand::rows(y.buffer(), 1, n / cols, &[2, 5])),
    };
    // vec4 pieces of a flat run hold whole vec4s; rows of a broadcast always do.
    let cut = if stride == 1 { Cut::granule(if v4 { 4 } else { 1 }).prefer(256) } else { Cut::ANY };
    let operands =
        [Operand::rows(x.buffer(), stride, n, &[1, 4]), y_op, Operand::rows_out(out.buffer(), stride, n, &[3, 6])];
    let g = gpu()?;
    for_each_piece("binary", rows, cut, &operands, |p, binds| {
        let n = (p.rows * stride).min(n - p.row0 * stride);
        g.dispatch_bound(
            &BINARY,
            &[("BINARY", op as u32 as f64), ("BROADCAST", bc as u32 as f64), ("V4", v4 as u32 as f64)],
            &params(n, cols, 0.0, 0.0),
            binds,
            grid(if v4 { n / 4 } else { n } as u64, 256),
        )
    })?;
    Ok(out)
}

/// Reduces a gradient of x's shape to y's shape under the broadcast `bc`.
fn unbroadcast(g: &Tensor, bc: Bcast, y_shape: &[usize]) -> Result<Tensor> {
    // y may be [cols] or [1, cols] (a row), [rows] or [rows, 1] (a column).
    let n: usize = y_shape.iter().product();
    match bc {
        Bcast::Same => Ok(g.clone()),
        Bcast::Row => sum_rows(&g.reshape(&[g.numel() / n.max(1), n])?)?.reshape(y_shape),
        Bcast::Col => sum_cols(&g.reshape(&[n, g.numel() / n.max(1)])?)?.reshape(y_shape),
        Bcast::Scalar => sum_all(g)?.reshape(y_shape),
    }
}

fn binary_op(x: &Tensor, y: &Tensor, op: Binary, bc: Bcast, name: &'static str) -> Result<Tensor> {
    let cols = check_bcast(name, x, y, bc)?;
    let out = binary_with(x, y, op, bc, cols)?;
    let (xs, ys) = (x.clone(), y.clone());
    let y_shape = y.shape().to_vec();
    Ok(out.record_needs(
        name,
        vec![x.clone(), y.clone()],
        Box::new(move |_, g, needs| {
            let (gx, gy) = match op {
                Binary::Add => (Some(g.clone()), needs[1].then(|| unbroadcast(g, bc, &y_shape)).transpose()?),
                Binary::Sub => {
                    (Some(g.clone()), needs[1].then(|| scale(&unbroadcast(g, bc, &y_shape)?, -1.0)).transpose()?)
                }
                Binary::Mul => (
                    needs[0].then(|| binary_op(g, &ys, Binary::Mul, bc, "mul")).transpose()?,
                    needs[1].then(|| unbroadcast(&mul(g, &xs)?, bc, &y_shape)).transpose()?,
                ),
                Binary::Div => {
                    // d(x/y)/dx = 1/y; d(x/y)/dy = -x/y^2
                    let gx = binary_op(g, &ys, Binary::Div, bc, "div")?;
                    let gy = needs[1]
                        .then(|| {
                            unbroadcast(
                                &scale(&mul(&gx, &binary_op(&xs, &ys, Binary::Div, bc, "div")?)?, -1.0)?,
                                bc,
                                &y_shape,
                            )
                        })
                        .transpose()?;
                    (needs[0].then_some(gx), gy)
                }
                // The mask is constant (almost everywhere): no gradient in y.
                Binary::Mask => (needs[0].then(|| binary_op(g, &ys, Binary::Mask, bc, "relu_mask")).transpose()?, None),
            };
            Ok(vec![gx, gy])
        }),
    ))
}

/// Same-shape (or scalar `y`) elementwise ops.
pub fn add(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    binary_op(x, y, Binary::Add, same_or_scalar(x, y), "add")
}
pub fn sub(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    binary_op(x, y, Binary::Sub, same_or_scalar(x, y), "sub")
}
pub fn mul(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    binary_op(x, y, Binary::Mul, same_or_scalar(x, y), "mul")
}
pub fn div(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    binary_op(x, y, Binary::Div, same_or_scalar(x, y), "div")
}

fn same_or_scalar(x: &Tensor, y: &Tensor) -> Bcast {
    if y.numel() == 1 && x.numel() != 1 {
        Bcast::Scalar
    } else {
        Bcast::Same
    }
}

/// `x [rows, cols] op row [cols]`, the row repeated down every row.
pub fn add_row(x: &Tensor, row: &Tensor) -> Result<Tensor> {
    binary_op(x, row, Binary::Add, Bcast::Row, "add_row")
}
pub fn sub_row(x: &Tensor, row: &Tensor) -> Result<Tensor> {
    binary_op(x, row, Binary::Sub, Bcast::Row, "sub_row")
}
pub fn mul_row(x: &Tensor, row: &Tensor) -> Result<Tensor> {
    binary_op(x, row, Binary::Mul, Bcast::Row, "mul_row")
}
/// `x [rows, cols] op col [rows]`, each row's value repeated along the row.
pub fn mul_col(x: &Tensor, col: &Tensor) -> Result<Tensor> {
    binary_op(x, col, Binary::Mul, Bcast::Col, "mul_col")
}
pub fn sub_col(x: &Tensor, col: &Tensor) -> Result<Tensor> {
    binary_op(x, col, Binary::Sub, Bcast::Col, "sub_col")
}

/// Runs a binary op without recording it.
pub fn binary_raw(x: &Tensor, y: &Tensor, op: Binary, bc: Bcast) -> Result<Tensor> {
    let cols = check_bcast("binary", x, y, bc)?;
    binary_with(x, y, op, bc, cols)
}

/// The CPU reference of the dropout mask: keep (scaled by 1/(1-p)) where this is true.
pub fn dropout_keep_cpu(seed: u32, i: u32, p: f32) -> bool {
    fn hash(v: u32) -> u32 {
        let s = v.wrapping_mul(747796405).wrapping_add(2891336453);
        let w = ((s >> ((s >> 28).wrapping_add(4))) ^ s).wrapping_mul(277803737);
        (w >> 22) ^ w
    }
    let u = (hash(i ^ hash(seed)) >> 8) as f32 / 16777216.0;
    u >= p
}

/// Inverted dropout with a mask that is a pure function of (seed, element index).
pub fn dropout(x: &Tensor, p: f32, seed: u32) -> Result<Tensor> {
    if !(0.0..1.0).contains(&p) {
        return arg_err("dropout", format!("probability {p} not in [0, 1)"));
    }
    let out = dropout_raw(x, p, seed)?;
    Ok(out.record("dropout", vec![x.clone()], Box::new(move |_, g| Ok(vec![Some(dropout(g, p, seed)?)]))))
}

fn dropout_raw(x: &Tensor, p: f32, seed: u32) -> Result<Tensor> {
    check_f32("dropout", x)?;
    let out = Tensor::empty(x.shape(), DType::F32, "dropout")?;
    gpu()?.dispatch(
        &DROPOUT,
        &[],
        &[x.numel() as u32, 1, 0, 0, seed, p.to_bits()],
        &[(1, x.buffer()), (3, out.buffer())],
        grid(x.numel() as u64, 256),
    )?;
    Ok(out)
}
