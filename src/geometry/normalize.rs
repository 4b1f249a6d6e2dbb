//! Normalization into the [-1, 1]^3 frame: bounding-box centre to the origin, longest
//! side to 2 * margin (default margin 0.9, so shapes never touch the border).
use super::Mesh;
use glam::DVec3;
use serde::{Deserialize, Serialize};

pub const DEFAULT_MARGIN: f64 = 0.9;

/// x_normalized = (x_original - center) * scale.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalization {
    pub center: [f64; 3],
    pub scale: f64,
}

impl Normalization {
    pub fn identity() -> Self {
        Normalization {
            center: [0.0; 3],
            scale: 1.0,
        }
    }

    /// The normalization that maps the mesh's bounding box into [-margin, margin]^3.
    /// A mesh with zero extent gets scale 1 (it is still centred).
    pub fn fit(mesh: &Mesh, margin: f64) -> Self {
        let (lo, hi) = mesh.bounds().unwrap_or((DVec3::ZERO, DVec3::ZERO));
        let center = (lo + hi) * 0.5;
        let extent = (hi - lo).max_element();
        let scale = if extent > 0.0 && extent.is_finite() {
            2.0 * margin / extent
        } else {
            1.0
        };
        Normalization {
            center: center.to_array(),
            scale,
        }
    }

    pub fn apply(&self, p: DVec3) -> DVec3 {
        (p - DVec3::from_array(self.center)) * self.scale
    }

    pub fn invert(&self, p: DVec3) -> DVec3 {
        p / self.scale + DVec3::from_array(self.center)
    }

    pub fn apply_mesh(&self, mesh: &mut Mesh) {
        mesh.map_positions(|p| self.apply(p));
    }

    pub fn invert_mesh(&self, mesh: &mut Mesh) {
        mesh.map_positions(|p| self.invert(p));
    }
}

/// Normalize a mesh in place and return the normalization used.
pub fn normalize_mesh(mesh: &mut Mesh, margin: f64) -> Normalization {
    let n = Normalization::fit(mesh, margin);
    n.apply_mesh(mesh);
    n
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn longest_side_maps_to_two_margin_and_inverts() {
        let mut m = Mesh::new(
            vec![
                DVec3::new(1.0, 2.0, 3.0),
                DVec3::new(5.0, 3.0, 4.0),
                DVec3::new(2.0, 2.5, 3.5),
            ],
            vec![[0, 1, 2]],
        );
        let orig = m.clone();
        let n = normalize_mesh(&mut m, 0.9);
        let (lo, hi) = m.bounds().unwrap();
        assert!((hi.x - 0.9).abs() < 1e-12 && (lo.x + 0.9).abs() < 1e-12);
        assert!((hi.y + lo.y).abs() < 1e-12);
        n.invert_mesh(&mut m);
        for (a, b) in m.positions.iter().zip(&orig.positions) {
            assert!((*a - *b).length() < 1e-12);
        }
    }
}
