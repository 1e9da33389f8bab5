//! Every op of the engine: forward dispatch, backward rule and CPU reference, one file
//! per kernel family beside its shader in `shaders/`.

pub mod bn_layer;
pub mod chains;
pub mod columns;
pub mod elementwise;
pub mod emd;
pub mod loss;
pub mod matmul;
pub mod reduce;
pub(crate) mod split;

pub use columns::{concat_cols, pad_cols, slice_cols};
pub use elementwise::{
    abs, add, add_row, affine, div, dropout, full, mul, mul_col, mul_row, relu, relu_mask, rsqrt, scale, sigmoid, sqrt,
    square, sub, sub_col, sub_row,
};
pub use loss::{l1_loss, lerp_rows, mse_loss, norm_penalty, row_norm};
pub use matmul::{linear, matmul};
pub use reduce::{expand_mid, max_mid, mean_all, mean_rows, repeat_rows, sum_all, sum_cols, sum_mid, sum_rows};
pub mod ball_query;
pub mod chamfer;
pub mod cloud;
pub mod fps;
pub mod group;

/// The element types of the CPU references: f32 where a test compares with the kernels
/// (bitwise where the reference rounds as they do), f64 where it differences them.
pub trait Real:
    Copy
    + PartialOrd
    + std::fmt::Debug
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Div<Output = Self>
    + std::ops::AddAssign
{
    const ZERO: Self;
    fn from_f64(v: f64) -> Self;
    fn to_f64(self) -> f64;
}

impl Real for f32 {
    const ZERO: f32 = 0.0;
    fn from_f64(v: f64) -> f32 {
        v as f32
    }
    fn to_f64(self) -> f64 {
        self as f64
    }
}

impl Real for f64 {
    const ZERO: f64 = 0.0;
    fn from_f64(v: f64) -> f64 {
        v
    }
    fn to_f64(self) -> f64 {
        self
    }
}
