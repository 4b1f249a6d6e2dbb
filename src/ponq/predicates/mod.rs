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

// Shewchuk's a-priori error bounds of the plain floating-point evaluation (stage A of his
// adaptive predicates, "Adaptive Precision Floating-Point Arithmetic and Fast Robust
// Geometric Predicates", 1997), ε = 2^-53.
const HALF_EPS: f64 = f64::EPSILON * 0.5;
const ORIENT_BOUND: f64 = (7.0 + 56.0 * HALF_EPS) * HALF_EPS;
const INSPHERE_BOUND: f64 = (16.0 + 224.0 * HALF_EPS) * HALF_EPS;

/// Exact sign of det[b − a, c − a, d − a]: positive when d lies on the side the
/// right-hand normal (b − a) × (c − a) points to (the opposite of `robust`'s convention).
///
/// The float determinant decides when it clears its proven error bound (nearly always);
/// only the rest goes to `robust`'s adaptive/exact stages. The inline filter saves the
/// call and the `Coord3D` conversion on the hot path of the Delaunay.
#[inline]
pub fn orient(a: DVec3, b: DVec3, c: DVec3, d: DVec3) -> f64 {
    let (ad, bd, cd) = (a - d, b - d, c - d);
    let bdx_cdy = bd.x * cd.y;
    let cdx_bdy = cd.x * bd.y;
    let cdx_ady = cd.x * ad.y;
    let adx_cdy = ad.x * cd.y;
    let adx_bdy = ad.x * bd.y;
    let bdx_ady = bd.x * ad.y;
    // robust's orient3d sign (positive when d is below abc), negated below
    let det = ad.z * (bdx_cdy - cdx_bdy) + bd.z * (cdx_ady - adx_cdy) + cd.z * (adx_bdy - bdx_ady);
    let permanent = (bdx_cdy.abs() + cdx_bdy.abs()) * ad.z.abs()
        + (cdx_ady.abs() + adx_cdy.abs()) * bd.z.abs()
        + (adx_bdy.abs() + bdx_ady.abs()) * cd.z.abs();
    let bound = ORIENT_BOUND * permanent;
    if det > bound || -det > bound {
        return -det;
    }
    if permanent == 0.0 {
        // every product is zero (e.g. four points on one axis-aligned plane): exactly 0
        return 0.0;
    }
    -robust::orient3d(c3(a), c3(b), c3(c), c3(d))
}

/// Positive when e lies strictly inside the sphere through a, b, c, d, for a positively
/// oriented (orient(a, b, c, d) > 0) tetrahedron; zero when cospherical. Exact, with
/// the same inline float filter as [`orient`].
#[inline]
pub fn in_sphere(a: DVec3, b: DVec3, c: DVec3, d: DVec3, e: DVec3) -> f64 {
    let (ae, be, ce, de) = (a - e, b - e, c - e, d - e);
    let aex_bey = ae.x * be.y;
    let bex_aey = be.x * ae.y;
    let bex_cey = be.x * ce.y;
    let cex_bey = ce.x * be.y;
    let cex_dey = ce.x * de.y;
    let dex_cey = de.x * ce.y;
    let dex_aey = de.x * ae.y;
    let aex_dey = ae.x * de.y;
    let aex_cey = ae.x * ce.y;
    let cex_aey = ce.x * ae.y;
    let bex_dey = be.x * de.y;
    let dex_bey = de.x * be.y;
    let ab = aex_bey - bex_aey;
    let bc = bex_cey - cex_bey;
    let cd = cex_dey - dex_cey;
    let da = dex_aey - aex_dey;
    let ac = aex_cey - cex_aey;
    let bd = bex_dey - dex_bey;
    let abc = ae.z * bc - be.z * ac + ce.z * ab;
    let bcd = be.z * cd - ce.z * bd + de.z * bc;
    let cda = ce.z * da + de.z * ac + ae.z * cd;
    let dab = de.z * ab + ae.z * bd + be.z * da;
    let alift = ae.length_squared();
    let blift = be.length_squared();
    let clift = ce.length_squared();
    let dlift = de.length_squared();
    let det = (dlift * abc - clift * dab) + (blift * cda - alift * bcd);
    let (az, bz, cz, dz) = (ae.z.abs(), be.z.abs(), ce.z.abs(), de.z.abs());
    let p_ab = aex_bey.abs() + bex_aey.abs();
    let p_bc = bex_cey.abs() + cex_bey.abs();
    let p_cd = cex_dey.abs() + dex_cey.abs();
    let p_da = dex_aey.abs() + aex_dey.abs();
    let p_ac = aex_cey.abs() + cex_aey.abs();
    let p_bd = bex_dey.abs() + dex_bey.abs();
    let permanent = (p_cd * bz + p_bd * cz + p_bc * dz) * alift
        + (p_da * cz + p_ac * dz + p_cd * az) * blift
        + (p_ab * dz + p_bd * az + p_da * bz) * clift
        + (p_bc * az + p_ac * bz + p_ab * cz) * dlift;
    let bound = INSPHERE_BOUND * permanent;
    if det > bound || -det > bound {
        return -det;
    }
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
