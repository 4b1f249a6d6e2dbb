//! The voxel grid over [-1, 1]^3 and its index convention.
//!
//! Cell (i, j, k) spans [-1 + i h, -1 + (i + 1) h] along x, y, z with h = 2 / N.
//! Corners are indexed 0..=N per axis, corner (i, j, k) at (-1 + i h, -1 + j h, -1 + k h).
//! Flat index order is [x][y][z], z fastest, for cells and for corners alike.
use glam::DVec3;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Grid {
    /// Cells per axis.
    pub n: usize,
}

impl Grid {
    pub fn new(n: usize) -> Self {
        assert!(n > 0, "grid resolution must be positive");
        Grid { n }
    }
    /// Cell side.
    pub fn h(&self) -> f64 {
        2.0 / self.n as f64
    }
    pub fn num_cells(&self) -> usize {
        self.n * self.n * self.n
    }
    pub fn num_corners(&self) -> usize {
        (self.n + 1).pow(3)
    }
    pub fn cell_index(&self, i: usize, j: usize, k: usize) -> usize {
        (i * self.n + j) * self.n + k
    }
    pub fn cell_coords(&self, idx: usize) -> [usize; 3] {
        let n = self.n;
        [idx / (n * n), (idx / n) % n, idx % n]
    }
    pub fn corner_index(&self, i: usize, j: usize, k: usize) -> usize {
        let m = self.n + 1;
        (i * m + j) * m + k
    }
    pub fn corner_pos(&self, i: usize, j: usize, k: usize) -> DVec3 {
        let h = self.h();
        DVec3::new(
            -1.0 + i as f64 * h,
            -1.0 + j as f64 * h,
            -1.0 + k as f64 * h,
        )
    }
    pub fn cell_center(&self, i: usize, j: usize, k: usize) -> DVec3 {
        let h = self.h();
        DVec3::new(
            -1.0 + (i as f64 + 0.5) * h,
            -1.0 + (j as f64 + 0.5) * h,
            -1.0 + (k as f64 + 0.5) * h,
        )
    }
    /// The cell containing `p`, clamped to the grid (points on the far border belong to the
    /// last cell). Returns None for non-finite points.
    pub fn cell_of(&self, p: DVec3) -> Option<[usize; 3]> {
        if !p.is_finite() {
            return None;
        }
        let f = |x: f64| (((x + 1.0) / self.h()).floor().max(0.0) as usize).min(self.n - 1);
        Some([f(p.x), f(p.y), f(p.z)])
    }
    pub fn cell_of_flat(&self, p: DVec3) -> Option<usize> {
        self.cell_of(p).map(|[i, j, k]| self.cell_index(i, j, k))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn index_convention_is_x_major_z_fastest() {
        let g = Grid::new(4);
        assert_eq!(g.cell_index(0, 0, 1), 1);
        assert_eq!(g.cell_index(0, 1, 0), 4);
        assert_eq!(g.cell_index(1, 0, 0), 16);
        assert_eq!(g.cell_coords(g.cell_index(3, 1, 2)), [3, 1, 2]);
        // x = -0.9 is in the first cell along x, z = 0.9 in the last along z
        assert_eq!(g.cell_of(DVec3::new(-0.9, 0.1, 0.9)), Some([0, 2, 3]));
        assert_eq!(g.cell_of(DVec3::splat(1.0)), Some([3, 3, 3]));
        assert_eq!(g.corner_pos(4, 0, 2), DVec3::new(1.0, -1.0, 0.0));
        assert_eq!(g.cell_center(0, 0, 0), DVec3::splat(-0.75));
    }
}
