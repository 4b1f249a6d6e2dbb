//! spade (2D, exact predicates) as an independent oracle for the 3D Delaunay.
//!
//! Points on the plane z = 0 plus one apex off the plane: every tet must use the apex
//! (four plane points would make a flat tet), and the sphere through a plane triangle
//! and the apex cuts the plane exactly in the triangle's circumcircle, so a cone tet is
//! Delaunay iff its base is a 2D Delaunay triangle. The 3D triangulation's bases must
//! therefore be spade's triangulation of the plane points.
use glam::DVec3;
use qemesh::geometry::Rng;
use qemesh::ponq::predicates::delaunay::Delaunay;
use spade::{DelaunayTriangulation, Point2, Triangulation};
use std::collections::{BTreeSet, HashMap};

/// Sorted vertex triples of the cone's bases (apex removed), as plane-point indices.
fn cone_bases(plane: &[[f64; 2]], apex: DVec3) -> BTreeSet<[u32; 3]> {
    let mut pts: Vec<DVec3> = plane.iter().map(|p| DVec3::new(p[0], p[1], 0.0)).collect();
    let apex_id = pts.len() as u32;
    pts.push(apex);
    let d = Delaunay::build(&pts, 3);
    let mut bases = BTreeSet::new();
    for t in &d.tets {
        assert!(t.contains(&apex_id), "tet {t:?} has four coplanar vertices");
        let mut base: Vec<u32> = t.iter().copied().filter(|&v| v != apex_id).collect();
        base.sort_unstable();
        assert!(
            bases.insert([base[0], base[1], base[2]]),
            "base {base:?} twice"
        );
    }
    bases
}

/// spade's triangles of the same points, as sorted index triples.
fn spade_triangles(plane: &[[f64; 2]]) -> BTreeSet<[u32; 3]> {
    let mut dt: DelaunayTriangulation<Point2<f64>> = DelaunayTriangulation::new();
    let mut index = HashMap::new();
    for (i, p) in plane.iter().enumerate() {
        dt.insert(Point2::new(p[0], p[1])).expect("finite point");
        index.insert((p[0].to_bits(), p[1].to_bits()), i as u32);
    }
    dt.inner_faces()
        .map(|f| {
            let mut tri = f
                .positions()
                .map(|q| index[&(q.x.to_bits(), q.y.to_bits())]);
            tri.sort_unstable();
            tri
        })
        .collect()
}

/// Exact: is q strictly inside the circumcircle of triangle abc (any orientation)?
fn strictly_in_circle(a: [f64; 2], b: [f64; 2], c: [f64; 2], q: [f64; 2]) -> bool {
    use robust::{incircle, orient2d, Coord};
    let p = |v: [f64; 2]| Coord { x: v[0], y: v[1] };
    let o = orient2d(p(a), p(b), p(c));
    incircle(p(a), p(b), p(c), p(q)) * o.signum() > 0.0
}

#[test]
fn cone_over_random_plane_points_matches_spade() {
    for (seed, n) in [(1u64, 7usize), (2, 60), (3, 401)] {
        let mut rng = Rng::new(seed);
        let plane: Vec<[f64; 2]> = (0..n).map(|_| [rng.f64(), rng.f64()]).collect();
        // above and below the plane, near and far: the bases must not depend on it
        for apex in [
            DVec3::new(0.4, 0.6, 0.3),
            DVec3::new(0.5, 0.5, -5.0),
            DVec3::new(3.0, -2.0, 0.01),
        ] {
            let ours = cone_bases(&plane, apex);
            let spade = spade_triangles(&plane);
            assert_eq!(
                ours.len(),
                spade.len(),
                "n {n}, apex {apex}: triangle counts"
            );
            let missing: Vec<_> = spade.difference(&ours).take(5).collect();
            assert!(
                missing.is_empty(),
                "n {n}, apex {apex}: spade triangles missing from the cone: {missing:?}"
            );
        }
    }
}

#[test]
fn cone_over_cocircular_lattice_is_a_delaunay_triangulation() {
    // a 13 x 11 lattice (every unit square cocircular) with a few jittered points: the
    // 2D Delaunay is not unique, so compare the count with spade's and check that every
    // base's circumcircle is empty of all points (exactly)
    let mut rng = Rng::new(9);
    let mut plane: Vec<[f64; 2]> = Vec::new();
    for i in 0..13 {
        for j in 0..11 {
            plane.push([i as f64 * 0.125, j as f64 * 0.125]);
        }
    }
    for _ in 0..10 {
        plane.push([rng.f64() * 1.5, rng.f64() * 1.25]);
    }
    let ours = cone_bases(&plane, DVec3::new(0.7, 0.6, 0.9));
    let spade = spade_triangles(&plane);
    assert_eq!(ours.len(), spade.len(), "triangle counts");
    for tri in &ours {
        let [a, b, c] = tri.map(|v| plane[v as usize]);
        for (k, &q) in plane.iter().enumerate() {
            assert!(
                !strictly_in_circle(a, b, c, q),
                "point {k} lies inside the circumcircle of base {tri:?}"
            );
        }
    }
}
