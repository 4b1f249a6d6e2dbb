//! Generalized winding number (Jacobson et al. 2013) with the hierarchical far-field
//! approximation of Barill et al. 2018 ("fast winding numbers"): a BVH node far enough from
//! the query (distance to its centroid > beta x its radius) contributes its dipole term
//! n_A . (c - q) / (4 pi |c - q|^3), with n_A the node's area-weighted normal sum and c its
//! area-weighted centroid, plus the second-order (quadrupole) term of the same Taylor
//! expansion; near nodes recurse down to exact triangle solid angles.
//!
//! For a closed outward mesh w = 1 inside and 0 outside; overlapping closed parts add up
//! (w >= 1 in an overlap), and small holes move w only slightly near the hole, so
//! "inside" = w > 0.5 is the sign used for the SDF.
use super::bvh::Bvh;
use glam::DVec3;

/// Default accuracy parameter (Barill et al. use 2).
pub const DEFAULT_BETA: f64 = 2.0;

const INV_4PI: f64 = 1.0 / (4.0 * std::f64::consts::PI);

/// Signed solid angle of triangle (a, b, c) seen from q, divided by 4 pi (Van Oosterom and
/// Strackee 1983). Positive when q sees the triangle's back (q on the inner side).
pub fn triangle_winding(q: DVec3, a: DVec3, b: DVec3, c: DVec3) -> f64 {
    let (det, denom) = solid_angle_terms(q, a, b, c);
    2.0 * det.atan2(denom) * INV_4PI
}

/// [`triangle_winding`] through [`fast_atan2`] (within 2e-8 rad / 2π): the near field of
/// [`winding_fast`], which only has to be decided against 0.5.
fn triangle_winding_approx(q: DVec3, a: DVec3, b: DVec3, c: DVec3) -> f64 {
    let (det, denom) = solid_angle_terms(q, a, b, c);
    2.0 * fast_atan2(det, denom) * INV_4PI
}

/// Van Oosterom–Strackee: tan(Ω/2) = det / denom.
#[inline]
fn solid_angle_terms(q: DVec3, a: DVec3, b: DVec3, c: DVec3) -> (f64, f64) {
    let (a, b, c) = (a - q, b - q, c - q);
    let (la, lb, lc) = (a.length(), b.length(), c.length());
    let det = a.dot(b.cross(c));
    let denom = la * lb * lc + a.dot(b) * lc + b.dot(c) * la + c.dot(a) * lb;
    (det, denom)
}

/// atan2(y, x) within 2e-8 rad (Abramowitz & Stegun 4.4.49 on the octant-reduced ratio),
/// with libm's signs at zeros and infinities of the ratio. The exact near-field solid
/// angles are most of a winding query, and libm's atan2 was about half of those; the
/// winding number only needs to be decided against 0.5.
pub fn fast_atan2(y: f64, x: f64) -> f64 {
    use std::f64::consts::{FRAC_PI_2, PI};
    let (ax, ay) = (x.abs(), y.abs());
    let (lo, hi) = if ay > ax { (ax, ay) } else { (ay, ax) };
    // 0/0 (both zero) reduces to angle 0 before the quadrant fix-ups, as in libm
    let t = if hi == 0.0 { 0.0 } else { lo / hi };
    let t2 = t * t;
    let mut r = t
        * (1.0
            + t2 * (-0.333_331_452_8
                + t2 * (0.199_935_508_5
                    + t2 * (-0.142_088_994_4
                        + t2 * (0.106_562_639_3
                            + t2 * (-0.075_289_640_0
                                + t2 * (0.042_909_613_8
                                    + t2 * (-0.016_165_736_7 + t2 * 0.002_866_225_7))))))));
    if ay > ax {
        r = FRAC_PI_2 - r;
    }
    if x.is_sign_negative() {
        r = PI - r;
    }
    if y.is_sign_negative() {
        -r
    } else {
        r
    }
}

/// Exact winding number: the sum over every triangle (O(faces); for tests and references).
pub fn winding_exact(tris: &[[DVec3; 3]], q: DVec3) -> f64 {
    tris.iter()
        .map(|&[a, b, c]| triangle_winding(q, a, b, c))
        .sum()
}

/// Hierarchical winding number at `q` over the BVH's triangles.
pub fn winding_fast(bvh: &Bvh, q: DVec3, beta: f64) -> f64 {
    if bvh.nodes.is_empty() {
        return 0.0;
    }
    let mut w = 0.0;
    let mut stack: Vec<usize> = Vec::with_capacity(64);
    stack.push(0);
    while let Some(ni) = stack.pop() {
        let node = &bvh.nodes[ni];
        let r = node.centroid - q;
        let d2 = r.length_squared();
        if d2 > (beta * node.radius).powi(2) {
            // dipole term grad G(r) . a1 plus the quadrupole term H(r) : M, with
            // G(r) = -1 / (4 pi |r|), H = (I / |r|^3 - 3 r r^T / |r|^5) / (4 pi)
            let inv_d3 = 1.0 / (d2 * d2.sqrt());
            let m = &node.second_moment;
            let trace = m.x_axis.x + m.y_axis.y + m.z_axis.z;
            let rmr = r.dot(*m * r);
            w += (node.area_normal.dot(r) * inv_d3 + trace * inv_d3 - 3.0 * rmr * inv_d3 / d2)
                * INV_4PI;
        } else if node.is_leaf() {
            for &[a, b, c] in &bvh.tris[node.start..node.end] {
                w += triangle_winding_approx(q, a, b, c);
            }
        } else {
            stack.push(node.left);
            stack.push(node.right);
        }
    }
    w
}

#[cfg(test)]
mod fast_atan2_tests {
    use super::fast_atan2;
    use crate::geometry::Rng;

    #[test]
    fn matches_libm_everywhere() {
        let mut rng = Rng::new(4);
        let mut worst = 0.0f64;
        for i in 0..200_000 {
            // random directions, and ratios spread over many orders of magnitude
            let scale = 10f64.powi((i % 13) as i32 - 6);
            let (y, x) = (rng.normal() * scale, rng.normal());
            worst = worst.max((fast_atan2(y, x) - y.atan2(x)).abs());
        }
        assert!(worst < 2e-8, "max error {worst}");
        for (y, x) in [
            (0.0, 0.0),
            (-0.0, 0.0),
            (0.0, -0.0),
            (-0.0, -0.0),
            (0.0, -1.0),
            (-0.0, -1.0),
            (1.0, 0.0),
            (-1.0, -0.0),
            (f64::INFINITY, 1.0),
            (1.0, f64::NEG_INFINITY),
        ] {
            assert_eq!(fast_atan2(y, x), y.atan2(x), "atan2({y}, {x})");
        }
        assert!(fast_atan2(f64::NAN, 1.0).is_nan());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::primitives::{cuboid, ellipsoid};
    use crate::geometry::Rng;

    #[test]
    fn fast_matches_exact_and_counts_overlaps() {
        let mut mesh = ellipsoid(DVec3::ZERO, DVec3::new(0.8, 0.5, 0.6), 24, 32);
        mesh.append(&cuboid(
            DVec3::new(0.5, 0.0, 0.0),
            DVec3::new(0.4, 0.2, 0.2),
        ));
        let bvh = Bvh::new(&mesh);
        let mut rng = Rng::new(9);
        let (mut worst, mut sum, mut worst_b3): (f64, f64, f64) = (0.0, 0.0, 0.0);
        for _ in 0..2000 {
            let q = DVec3::new(
                rng.range(-1.2, 1.2),
                rng.range(-1.2, 1.2),
                rng.range(-1.2, 1.2),
            );
            let exact = winding_exact(&bvh.tris, q);
            let err = (winding_fast(&bvh, q, DEFAULT_BETA) - exact).abs();
            worst = worst.max(err);
            sum += err;
            worst_b3 = worst_b3.max((winding_fast(&bvh, q, 3.0) - exact).abs());
        }
        eprintln!("fast winding error: mean {:.2e}, worst {worst:.2e} (beta 2), worst {worst_b3:.2e} (beta 3)", sum / 2000.0);
        assert!(
            sum / 2000.0 < 5e-3 && worst < 0.1 && worst_b3 < worst.max(1e-3),
            "{worst} {worst_b3}"
        );
        // inside both parts: 2; inside the ellipsoid only: 1; outside: 0
        assert!((winding_exact(&bvh.tris, DVec3::new(0.5, 0.0, 0.0)) - 2.0).abs() < 1e-9);
        assert!((winding_exact(&bvh.tris, DVec3::new(-0.5, 0.0, 0.0)) - 1.0).abs() < 1e-9);
        assert!(winding_exact(&bvh.tris, DVec3::new(0.0, 0.9, 0.0)).abs() < 1e-9);
    }
}
