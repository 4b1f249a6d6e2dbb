//! Property tests of the 3D Delaunay: empty spheres, adjacency, orientation, coverage of
//! the convex hull, on random, grid-aligned (cospherical), duplicated and coplanar input.
use glam::DVec3;
use qemesh::geometry::Rng;
use qemesh::ponq::predicates::delaunay::{Delaunay, FACES_OUT, NONE};
use qemesh::ponq::predicates::{in_sphere, orient};

fn check_delaunay(points: &[DVec3], check_empty_sphere: bool) -> Delaunay {
    let d = Delaunay::build(points, 7);
    assert_eq!(d.tets.len(), d.neighbors.len());
    assert!(!d.tets.is_empty());
    // every tet positive
    for t in 0..d.tets.len() {
        let [a, b, c, e] = d.tet_points(t);
        assert!(orient(a, b, c, e) > 0.0, "tet {t} not positively oriented");
    }
    // adjacency symmetric, shared faces match
    let mut hull_faces = Vec::new();
    for (t, nb) in d.neighbors.iter().enumerate() {
        for i in 0..4 {
            let f = FACES_OUT[i].map(|k| d.tets[t][k]);
            if nb[i] == NONE {
                hull_faces.push(f);
                continue;
            }
            let n = nb[i] as usize;
            let back: Vec<usize> = (0..4).filter(|&k| d.neighbors[n][k] == t as u32).collect();
            assert_eq!(
                back.len(),
                1,
                "tet {t} face {i}: neighbour {n} does not point back once"
            );
            let mut g = FACES_OUT[back[0]].map(|k| d.tets[n][k]);
            let mut f2 = f;
            f2.sort_unstable();
            g.sort_unstable();
            assert_eq!(f2, g, "tet {t} face {i}: the neighbour's face differs");
            assert!(!d.tets[n].contains(&d.tets[t][i]));
        }
    }
    // every distinct point is a vertex; duplicates map to an equal point
    let mut used = vec![false; points.len()];
    for t in &d.tets {
        for &v in t {
            used[v as usize] = true;
        }
    }
    for (i, &r) in d.representative.iter().enumerate() {
        assert_eq!(points[i], points[r as usize]);
        assert!(used[r as usize], "point {i} (rep {r}) is in no tet");
    }
    // the hull: every point on the inner side of every hull face (convex) and the tets'
    // volume equals the volume the hull faces enclose, so the tets cover the hull
    for f in &hull_faces {
        let (a, b, c) = (
            points[f[0] as usize],
            points[f[1] as usize],
            points[f[2] as usize],
        );
        for &p in points {
            assert!(orient(a, b, c, p) <= 0.0, "hull not convex");
        }
    }
    let o = points[0];
    let hull_vol: f64 = hull_faces
        .iter()
        .map(|f| {
            let (a, b, c) = (
                points[f[0] as usize],
                points[f[1] as usize],
                points[f[2] as usize],
            );
            (a - o).dot((b - o).cross(c - o)) / 6.0
        })
        .sum();
    let tet_vol: f64 = (0..d.tets.len())
        .map(|t| {
            let [a, b, c, e] = d.tet_points(t);
            (b - a).cross(c - a).dot(e - a) / 6.0
        })
        .sum();
    assert!(
        (hull_vol - tet_vol).abs() <= 1e-9 * hull_vol.abs().max(1e-12),
        "{hull_vol} vs {tet_vol}"
    );
    if check_empty_sphere {
        for t in 0..d.tets.len() {
            let [a, b, c, e] = d.tet_points(t);
            for (i, &p) in points.iter().enumerate() {
                assert!(
                    in_sphere(a, b, c, e, p) <= 0.0,
                    "point {i} strictly inside tet {t}'s circumsphere"
                );
            }
        }
    }
    d
}

#[test]
fn random_points() {
    for seed in 0..5 {
        let mut rng = Rng::new(seed);
        let pts: Vec<DVec3> = (0..300)
            .map(|_| DVec3::new(rng.f64(), rng.f64(), rng.f64()) * 2.0 - 1.0)
            .collect();
        check_delaunay(&pts, true);
    }
}

#[test]
fn grid_aligned_cospherical_points() {
    let mut pts = Vec::new();
    for i in 0..6 {
        for j in 0..6 {
            for k in 0..6 {
                pts.push(DVec3::new(i as f64, j as f64, k as f64) * 0.25 - 0.5);
            }
        }
    }
    let d = check_delaunay(&pts, true);
    // 125 unit cubes, each split into at least 5 tets
    assert!(d.tets.len() >= 5 * 125);
}

#[test]
fn duplicates_and_grid_with_random_points() {
    let mut rng = Rng::new(11);
    let mut pts = Vec::new();
    for i in 0..4 {
        for j in 0..4 {
            for k in 0..4 {
                pts.push(DVec3::new(i as f64, j as f64, k as f64));
            }
        }
    }
    for _ in 0..100 {
        pts.push(DVec3::new(
            rng.below(4) as f64,
            rng.below(4) as f64,
            rng.below(4) as f64,
        ));
        pts.push(DVec3::new(
            rng.range(0.0, 3.0),
            rng.range(0.0, 3.0),
            (rng.below(7) as f64) * 0.5,
        ));
    }
    let d = check_delaunay(&pts, true);
    let distinct: std::collections::HashSet<_> =
        pts.iter().map(|p| p.to_array().map(f64::to_bits)).collect();
    let reps: std::collections::HashSet<_> = d.representative.iter().collect();
    assert_eq!(distinct.len(), reps.len());
}

#[test]
fn coplanar_sets() {
    // points on two planes and a line: many coplanar / collinear quadruples
    let mut rng = Rng::new(5);
    let mut pts = Vec::new();
    for _ in 0..150 {
        pts.push(DVec3::new(rng.range(-1.0, 1.0), rng.range(-1.0, 1.0), 0.0));
    }
    for _ in 0..100 {
        let x = rng.range(-1.0, 1.0);
        pts.push(DVec3::new(x, 0.5, rng.range(-1.0, 1.0)));
        pts.push(DVec3::new(x, x, x));
    }
    check_delaunay(&pts, true);
    // all points in one plane: no tet, no panic
    let flat: Vec<DVec3> = (0..50)
        .map(|_| DVec3::new(rng.f64(), rng.f64(), 1.0))
        .collect();
    assert!(Delaunay::build(&flat, 1).tets.is_empty());
    assert!(Delaunay::build(&[], 1).tets.is_empty());
}

#[test]
fn larger_random_set_structure() {
    let mut rng = Rng::new(99);
    let pts: Vec<DVec3> = (0..20000)
        .map(|_| DVec3::new(rng.normal(), rng.normal(), rng.normal()))
        .collect();
    let d = check_delaunay(&pts[..], false);
    // Euler: about 6.7 tets per point for uniform random points
    let ratio = d.tets.len() as f64 / pts.len() as f64;
    assert!(ratio > 5.0 && ratio < 8.0, "{ratio}");
}
