//! Exact geometric predicates (Shewchuk's adaptive arithmetic via the `robust` crate) in
//! this crate's sign convention, and the 3D Delaunay tetrahedralization built on them.
pub mod delaunay;

use glam::DVec3;
use robust::Coord3D;

#[inline]
fn c3(p: DVec3) -> Coord3D<f64> {
    Coord3D {
        x: p.x,
        y: p.y,
        z: p.z,
    }
}

/// Exact sign of det[b − a, c − a, d − a]: positive when d lies on the side the
/// right-hand normal (b − a) × (c − a) points to (the opposite of `robust`'s convention).
#[inline]
pub fn orient(a: DVec3, b: DVec3, c: DVec3, d: DVec3) -> f64 {
    -robust::orient3d(c3(a), c3(b), c3(c), c3(d))
}

/// Positive when e lies strictly inside the sphere through a, b, c, d, for a positively
/// oriented (orient(a, b, c, d) > 0) tetrahedron; zero when cospherical. Exact.
#[inline]
pub fn in_sphere(a: DVec3, b: DVec3, c: DVec3, d: DVec3, e: DVec3) -> f64 {
    -robust::insphere(c3(a), c3(b), c3(c), c3(d), c3(e))
}

/// Exact: are the three points collinear (all three coordinate projections degenerate)?
pub fn collinear(a: DVec3, b: DVec3, c: DVec3) -> bool {
    use robust::{orient2d, Coord};
    let p = |x: f64, y: f64| Coord { x, y };
    orient2d(p(a.x, a.y), p(b.x, b.y), p(c.x, c.y)) == 0.0
        && orient2d(p(a.y, a.z), p(b.y, b.z), p(c.y, c.z)) == 0.0
        && orient2d(p(a.x, a.z), p(b.x, b.z), p(c.x, c.z)) == 0.0
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn sign_conventions() {
        assert!(orient(DVec3::ZERO, DVec3::X, DVec3::Y, DVec3::Z) > 0.0);
        assert!(orient(DVec3::ZERO, DVec3::Y, DVec3::X, DVec3::Z) < 0.0);
        let (a, b, c, d) = (DVec3::ZERO, DVec3::X, DVec3::Y, DVec3::Z);
        assert!(in_sphere(a, b, c, d, DVec3::splat(0.2)) > 0.0);
        assert!(in_sphere(a, b, c, d, DVec3::splat(2.0)) < 0.0);
        assert_eq!(in_sphere(a, b, c, d, DVec3::ONE), 0.0);
        assert!(collinear(DVec3::ZERO, DVec3::ONE, DVec3::splat(3.0)));
        assert!(!collinear(
            DVec3::ZERO,
            DVec3::ONE,
            DVec3::new(3.0, 3.0, 3.000001)
        ));
    }
}
