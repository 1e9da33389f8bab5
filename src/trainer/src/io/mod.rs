//! Reading and writing point clouds and meshes.

pub mod mesh;
pub mod ply;
