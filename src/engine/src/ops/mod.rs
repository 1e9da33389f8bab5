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
    abs, add, add_row, affine, div, dropout, full, mul, mul_col, mul_row, relu, rsqrt, scale, sigmoid, sqrt, square,
    sub, sub_col, sub_row,
};
pub use loss::{l1_loss, lerp_rows, mse_loss, norm_penalty, row_norm};
pub use matmul::{linear, matmul};
pub use reduce::{expand_mid, max_mid, mean_all, mean_rows, repeat_rows, sum_all, sum_cols, sum_mid, sum_rows};
pub mod ball_query;
pub mod chamfer;
pub mod cloud;
pub mod fps;
pub mod group;
