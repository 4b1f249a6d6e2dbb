//! CPU geometry: meshes and their I/O, sampling, normalization, BVH, signed distance and
//! winding numbers, grids. Needs no GPU and depends on no other qemesh layer.
//!
//! Conventions used everywhere (stated once here):
//! - Shapes are normalized to [-1, 1]^3 (see [`normalize`]).
//! - A grid of resolution N has cells of side h = 2/N; cell (i, j, k) spans
//!   [-1 + i h, -1 + (i + 1) h] on x (i), y (j), z (k). See [`grid::Grid`].
//! - Every grid tensor is stored in [x][y][z] order with z fastest:
//!   flat index = (i * ny + j) * nz + k.
pub mod bvh;
pub mod cut;
pub mod export;
pub mod grid;
pub mod io;
pub mod kdtree;
pub mod mesh;
pub mod normalize;
pub mod npy;
pub mod orient;
pub mod primitives;
pub mod rng;
pub mod sample;
pub mod sdf;
pub mod union_find;
pub mod winding;

pub use grid::Grid;
pub use mesh::Mesh;
pub use rng::Rng;
