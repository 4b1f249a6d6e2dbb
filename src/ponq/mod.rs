//! PoNQ: QEM utilities, ground-truth fit, 3D Delaunay, max-flow, watertight extraction,
//! manifold repair, mesh checks. CPU only; depends only on `geometry`.
use glam::DVec3;

pub mod check;
pub mod diagnose;
pub mod extract;
pub mod fit;
pub mod io;
pub mod manifold;
pub mod maxflow;
pub mod metrics;
pub mod predicates;
pub mod qem;
pub mod snap;
pub mod tet_graph;

/// A PoNQ on a grid of `grid_n`^3 cells over [-1, 1]^3 (see `geometry::grid` for the cell
/// convention): exactly `k` points per active cell, stored cell-major, so point `c * k + j`
/// is the j-th point of the active cell `cells[c]`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Ponq {
    pub grid_n: usize,
    pub k: usize,
    /// Flat indices ([x][y][z], z fastest) of the active cells, ascending.
    pub cells: Vec<u32>,
    /// QEM-optimal positions v̂, `cells.len() * k` of them.
    pub points: Vec<DVec3>,
    /// Unit normals (zero where the samples' normals cancelled out).
    pub normals: Vec<DVec3>,
    /// The 3x3 block A of each point's quadric, symmetric, stored as
    /// [a_xx, a_xy, a_xz, a_yy, a_yz, a_zz].
    pub quadric_a: Vec<[f64; 6]>,
}

impl Ponq {
    pub fn num_points(&self) -> usize {
        self.points.len()
    }
}
