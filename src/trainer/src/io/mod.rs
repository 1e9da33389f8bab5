//! Reading and writing point clouds and meshes.

pub mod ply;
pub mod mesh;
