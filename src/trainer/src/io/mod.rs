//! Reading and writing point clouds and meshes.

pub mod glyph;
pub mod mesh;
pub mod ply;
