//! Meshes: OBJ, PLY, STL; area-uniform sampling.
