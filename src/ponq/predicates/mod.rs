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
    orient_diffs(a - d, b - d, c - d, [a, b, c, d])
}

/// [`orient`] from the differences a − d, b − d, c − d already at hand (the Delaunay
/// walk tests the four faces of a tet against one point and shares them); `pts` are
/// a, b, c, d themselves, for the exact stages.
#[inline]
pub(crate) fn orient_diffs(ad: DVec3, bd: DVec3, cd: DVec3, pts: [DVec3; 4]) -> f64 {
    let [a, b, c, d] = pts;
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
    orient_exact(a, b, c, d)
}

/// The exact stages of [`orient`], out of line so that the filter inlines small.
#[cold]
#[inline(never)]
fn orient_exact(a: DVec3, b: DVec3, c: DVec3, d: DVec3) -> f64 {
    if short_differences(&[a, b, c], d) {
        if let Some(det) = exact_orient_det(a, b, c, d) {
            return -det;
        }
    }
    -robust::orient3d(c3(a), c3(b), c3(c), c3(d))
}

/// Positive when e lies strictly inside the sphere through a, b, c, d, for a positively
/// oriented (orient(a, b, c, d) > 0) tetrahedron; zero when cospherical. Exact: an
/// inline float filter like [`orient`]'s (with a cheaper bound), then exact stages.
#[inline(always)]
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
    // Shewchuk's bound is INSPHERE_BOUND times the permanent (the determinant's
    // expansion with every product replaced by its absolute value), computed from the
    // float differences. Instead of that permanent (~45 more operations) a cheap upper
    // bound of it: with L the largest of the four lifts (squared lengths), every
    // coordinate is at most √L in magnitude, so each 2×2 pair term
    // |x.x·y.y| + |y.x·x.y| ≤ |x|·|y| ≤ L (Cauchy–Schwarz), each z factor ≤ √L and each
    // lift ≤ L: each of the 4 groups of 3 terms is at most 3·L·√L·L, the permanent at
    // most 12·L^2.5. The factor 13 covers the roundings of L, √L and the products (a
    // relative 1e-15 each). Looser, but for non-degenerate input |det| is still far
    // above it (the exact stages run about as rarely as before). L below 1e-100 could
    // make the products underflow: those go to the exact path.
    let lmax = alift.max(blift).max(clift.max(dlift));
    let bound = INSPHERE_BOUND * 13.0 * (lmax * lmax) * lmax.sqrt();
    if det.abs() > bound && lmax > 1e-100 {
        return -det;
    }
    in_sphere_exact(a, b, c, d, e, det, lmax)
}

/// The exact stages of [`in_sphere`], out of line so that the filter inlines small;
/// `det` and `lmax` are the filter's determinant and largest lift.
#[cold]
#[inline(never)]
fn in_sphere_exact(a: DVec3, b: DVec3, c: DVec3, d: DVec3, e: DVec3, det: f64, lmax: f64) -> f64 {
    // Integer coordinates below 2^52 (voxel grids; cospherical, so they come here
    // often): the differences are exact integers, and so is every product and sum of
    // the evaluation, none above the permanent ≤ 12·L^2.5 (see `in_sphere`). Below
    // 2^53 each is representable, so the float determinant is the exact one.
    // (through i64: `trunc` is a libm call on baseline x86-64)
    let int1 = |x: f64| x.abs() < (1u64 << 52) as f64 && (x as i64) as f64 == x;
    let int = |p: DVec3| int1(p.x) && int1(p.y) && int1(p.z);
    if int(a)
        && int(b)
        && int(c)
        && int(d)
        && int(e)
        && 13.0 * (lmax * lmax) * lmax.sqrt() < (1u64 << 53) as f64
    {
        return -det;
    }
    // the tracked evaluation can only be exact when the differences have few bits (its
    // products are of three to five of them); surface points with full mantissas on
    // axis-aligned planes (a table top) come here often and would fail it every time
    if short_differences(&[a, b, c, d], e) {
        if let Some(det) = exact_insphere_det(a, b, c, d, e) {
            return -det;
        }
    }
    -robust::insphere(c3(a), c3(b), c3(c), c3(d), c3(e))
}

/// Do all coordinate differences p − q have at most 17 significant bits? A product of
/// three such numbers fits a double's 53, so the tracked evaluation may be exact; with
/// longer ones it almost never is, and trying costs more than `robust` itself. Only a
/// shortcut: either way the sign returned is exact.
#[inline]
fn short_differences(ps: &[DVec3], q: DVec3) -> bool {
    // 52 − 17 + 1 low mantissa bits must be zero (zero itself passes)
    const LOW: u64 = (1u64 << 36) - 1;
    ps.iter().all(|&p| {
        let d = p - q;
        [d.x, d.y, d.z].iter().all(|x| x.to_bits() & LOW == 0)
    })
}

/// Floating-point arithmetic that records whether every operation was exact, through
/// error-free transformations: Knuth's TwoSum recovers a sum's rounding error, Dekker's
/// TwoProduct a product's. When all were exact the float result *is* the exact value.
/// Points with few significant bits (grids: cospherical corners whose determinants are
/// exactly zero) are then decided at about twice the cost of the float filter, instead
/// of by `robust`'s exact expansion stage.
struct Tracked {
    exact: std::cell::Cell<bool>,
}

impl Tracked {
    #[inline]
    fn add(&self, a: f64, b: f64) -> f64 {
        let s = a + b;
        let bv = s - a;
        let err = (a - (s - bv)) + (b - bv);
        self.exact
            .set(self.exact.get() && err == 0.0 && s.is_finite());
        s
    }
    #[inline]
    fn sub(&self, a: f64, b: f64) -> f64 {
        self.add(a, -b)
    }
    #[inline]
    fn mul(&self, a: f64, b: f64) -> f64 {
        let p = a * b;
        // below ~1e-290 the residual itself could underflow and hide an inexact product
        let safe = p.abs() > 1e-290 || a == 0.0 || b == 0.0;
        // Dekker's exact product error (Veltkamp split) rather than `mul_add`, which on
        // the baseline x86-64 target is a libm call (7 % of the grid's build). An
        // overflowing split gives NaN, read as inexact.
        let split = |x: f64| {
            let c = 134_217_729.0 * x; // 2^27 + 1
            let hi = c - (c - x);
            (hi, x - hi)
        };
        let (ah, al) = split(a);
        let (bh, bl) = split(b);
        let err = al * bl - (((p - ah * bh) - al * bh) - ah * bl);
        self.exact.set(self.exact.get() && safe && err == 0.0);
        p
    }
}

/// robust's orient3d determinant, when the float evaluation is exact.
fn exact_orient_det(a: DVec3, b: DVec3, c: DVec3, d: DVec3) -> Option<f64> {
    let t = Tracked {
        exact: std::cell::Cell::new(true),
    };
    let ad = [t.sub(a.x, d.x), t.sub(a.y, d.y), t.sub(a.z, d.z)];
    let bd = [t.sub(b.x, d.x), t.sub(b.y, d.y), t.sub(b.z, d.z)];
    let cd = [t.sub(c.x, d.x), t.sub(c.y, d.y), t.sub(c.z, d.z)];
    let m_bc = t.sub(t.mul(bd[0], cd[1]), t.mul(cd[0], bd[1]));
    let m_ca = t.sub(t.mul(cd[0], ad[1]), t.mul(ad[0], cd[1]));
    let m_ab = t.sub(t.mul(ad[0], bd[1]), t.mul(bd[0], ad[1]));
    let det = t.add(
        t.add(t.mul(ad[2], m_bc), t.mul(bd[2], m_ca)),
        t.mul(cd[2], m_ab),
    );
    t.exact.get().then_some(det)
}

/// robust's insphere determinant, when the float evaluation is exact.
fn exact_insphere_det(a: DVec3, b: DVec3, c: DVec3, d: DVec3, e: DVec3) -> Option<f64> {
    let t = Tracked {
        exact: std::cell::Cell::new(true),
    };
    let diff = |p: DVec3| [t.sub(p.x, e.x), t.sub(p.y, e.y), t.sub(p.z, e.z)];
    let (ae, be, ce, de) = (diff(a), diff(b), diff(c), diff(d));
    let minor = |p: [f64; 3], q: [f64; 3]| t.sub(t.mul(p[0], q[1]), t.mul(q[0], p[1]));
    let ab = minor(ae, be);
    let bc = minor(be, ce);
    let cd = minor(ce, de);
    let da = minor(de, ae);
    let ac = minor(ae, ce);
    let bd = minor(be, de);
    let abc = t.add(t.sub(t.mul(ae[2], bc), t.mul(be[2], ac)), t.mul(ce[2], ab));
    let bcd = t.add(t.sub(t.mul(be[2], cd), t.mul(ce[2], bd)), t.mul(de[2], bc));
    let cda = t.add(t.add(t.mul(ce[2], da), t.mul(de[2], ac)), t.mul(ae[2], cd));
    let dab = t.add(t.add(t.mul(de[2], ab), t.mul(ae[2], bd)), t.mul(be[2], da));
    let lift = |p: [f64; 3]| {
        let xy = t.add(t.mul(p[0], p[0]), t.mul(p[1], p[1]));
        t.add(xy, t.mul(p[2], p[2]))
    };
    let (al, bl, cl, dl) = (lift(ae), lift(be), lift(ce), lift(de));
    let det = t.add(
        t.sub(t.mul(dl, abc), t.mul(cl, dab)),
        t.sub(t.mul(bl, cda), t.mul(al, bcd)),
    );
    t.exact.get().then_some(det)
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
    use crate::geometry::Rng;

    #[test]
    fn filtered_and_tracked_signs_match_robust() {
        let mut rng = Rng::new(5);
        let mut zeros = 0;
        for round in 0..20_000 {
            // small-integer lattices (many exact zeros, all decided by the tracked stage),
            // fractional lattices (inexact differences) and near-degenerate float points
            let mut pt = || match round % 3 {
                0 => DVec3::new(
                    rng.below(4) as f64,
                    rng.below(4) as f64,
                    rng.below(4) as f64,
                ),
                1 => {
                    DVec3::new(
                        rng.below(4) as f64,
                        rng.below(4) as f64,
                        rng.below(4) as f64,
                    ) * 0.1
                }
                _ => DVec3::new(rng.f64(), rng.f64(), 0.5 + 1e-15 * rng.f64()),
            };
            let (a, b, c, d, e) = (pt(), pt(), pt(), pt(), pt());
            let want_o = -robust::orient3d(c3(a), c3(b), c3(c), c3(d));
            let sign = |x: f64| (x > 0.0) as i32 - (x < 0.0) as i32;
            assert_eq!(sign(orient(a, b, c, d)), sign(want_o), "{a} {b} {c} {d}");
            let want_s = -robust::insphere(c3(a), c3(b), c3(c), c3(d), c3(e));
            let got_s = in_sphere(a, b, c, d, e);
            assert_eq!(sign(got_s), sign(want_s), "{a} {b} {c} {d} {e}");
            if round % 3 == 0 {
                assert!(exact_insphere_det(a, b, c, d, e).is_some());
                assert!(exact_orient_det(a, b, c, d).is_some());
                zeros += (want_s == 0.0) as usize;
            }
        }
        assert!(
            zeros > 100,
            "the lattice cases must exercise exact zeros ({zeros})"
        );
    }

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
