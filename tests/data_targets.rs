//! The axis convention of every stored grid tensor and the ground-truth PoNQ targets.
use glam::DVec3;
use qemesh::data::dataset::ShapeRecord;
use qemesh::data::prepare::{prepare_mesh, PrepareOptions};
use qemesh::data::targets::TargetOptions;
use qemesh::geometry::primitives::cuboid;
use qemesh::geometry::Mesh;
use qemesh::ponq::qem::sym3_eigen;

fn small_opts(n: usize, k: usize, samples: usize) -> PrepareOptions {
    PrepareOptions {
        resolution: n,
        samples: Some(samples),
        targets: TargetOptions {
            k,
            occupancy_points: 2000,
            ..Default::default()
        },
        truncation_cells: 1000.0, // effectively untruncated, to compare with the analytic SDF
        ..Default::default()
    }
}

/// An L-shaped union of two overlapping boxes whose bounding box is already the
/// normalized frame (centred, longest side 1.8), so normalization is the identity and
/// the grid can be checked against analytic coordinates. Mirroring any axis or swapping
/// any two axes changes the shape.
fn l_shape() -> (Mesh, impl Fn(DVec3) -> bool) {
    let a = (
        DVec3::new(-0.9, -0.45, -0.225),
        DVec3::new(0.9, -0.1, 0.225),
    );
    let b = (DVec3::new(0.4, -0.45, -0.225), DVec3::new(0.9, 0.45, 0.0));
    let mut m = cuboid((a.0 + a.1) * 0.5, (a.1 - a.0) * 0.5);
    m.append(&cuboid((b.0 + b.1) * 0.5, (b.1 - b.0) * 0.5));
    let inside = move |p: DVec3| {
        let within = |(lo, hi): (DVec3, DVec3)| p.cmpgt(lo).all() && p.cmplt(hi).all();
        within(a) || within(b)
    };
    (m, inside)
}

#[test]
fn grid_tensors_are_x_major_z_fastest_against_an_asymmetric_shape() {
    let (mesh, inside) = l_shape();
    let n = 16;
    let (rec, _) = prepare_mesh(mesh, "l", "l-shape", None, &small_opts(n, 1, 20_000)).unwrap();
    // normalization is the identity for this shape
    assert!((rec.meta.normalization.scale - 1.0).abs() < 1e-12);
    assert!(rec
        .meta
        .normalization
        .center
        .iter()
        .all(|c| c.abs() < 1e-12));
    let rec = ShapeRecord::from_bytes(&rec.to_bytes().unwrap()).unwrap(); // through the file format
    let h = 2.0 / n as f64;
    let m = n + 1;
    let mut checked = 0;
    for i in 0..m {
        for j in 0..m {
            for k in 0..m {
                let p = DVec3::new(
                    -1.0 + i as f64 * h,
                    -1.0 + j as f64 * h,
                    -1.0 + k as f64 * h,
                );
                let sdf = rec.sdf[(i * m + j) * m + k];
                // skip corners on a face plane of the boxes
                if sdf.abs() < 1e-6 {
                    continue;
                }
                assert_eq!(
                    sdf < 0.0,
                    inside(p),
                    "corner ({i},{j},{k}) at {p} has sdf {sdf}"
                );
                checked += 1;
            }
        }
    }
    assert!(checked > m * m * m / 2);
    // a corner in box B only (x = 0.625, y = 0.25, z = -0.125) is inside; its mirror in z is not
    let at = |x: f64, y: f64, z: f64| {
        let idx = |c: f64| ((c + 1.0) / h).round() as usize;
        rec.sdf[(idx(x) * m + idx(y)) * m + idx(z)]
    };
    assert!(
        at(0.625, 0.25, -0.125) < 0.0
            && at(0.625, 0.25, 0.125) > 0.0
            && at(-0.625, 0.25, -0.125) > 0.0
    );
    // the distance is right too: (-0.5, -0.25, 0) is 0.15 below the top face of A
    let d = at(-0.5, -0.25, 0.0);
    assert!((d - -0.15).abs() < 1e-6, "{d}");
    // every sample sits in the cell its bucket says, with the [x][y][z] flat index
    for (c, w) in rec.cell_offsets.windows(2).enumerate() {
        for s in &rec.sample_points[w[0] as usize..w[1] as usize] {
            let f = |x: f32| (((x as f64 + 1.0) / h).floor() as usize).min(n - 1);
            assert_eq!(rec.cells[c] as usize, (f(s[0]) * n + f(s[1])) * n + f(s[2]));
        }
    }
    // the occupancy mask is the set of bucket cells, and the labels read it
    assert_eq!(
        rec.occupancy.iter().filter(|&&o| o == 1).count(),
        rec.cells.len()
    );
    for (p, &t) in rec.occ_points.iter().zip(&rec.occ_targets) {
        let f = |x: f32| (((x as f64 + 1.0) / h).floor().max(0.0) as usize).min(n - 1);
        assert_eq!(rec.occupancy[(f(p[0]) * n + f(p[1])) * n + f(p[2])], t);
    }
}

fn rank(a: &[f32; 6]) -> usize {
    let a64 = a.map(|x| x as f64);
    let (mut ev, _) = sym3_eigen(&a64);
    ev.sort_by(|x, y| y.total_cmp(x));
    ev.iter().filter(|&&e| e > 1e-4 * ev[0].max(1e-30)).count()
}

#[test]
fn cube_ponq_puts_vstar_on_faces_edges_and_corners_with_the_right_rank() {
    // cube [-0.9, 0.9]^3 (already normalized), 8^3 cells of 0.25: the cube's faces lie
    // inside the outer cells, [0.75, 1]
    let cube = cuboid(DVec3::ZERO, DVec3::splat(0.9));
    let n = 8;
    let (rec, _) = prepare_mesh(cube, "cube", "cube", None, &small_opts(n, 1, 60_000)).unwrap();
    let p = rec.ponq();
    assert_eq!(p.k, 1);
    let (mut faces, mut edges, mut corners) = (0, 0, 0);
    for (c, &cell) in p.cells.iter().enumerate() {
        let (i, j, k) = (
            (cell as usize) / (n * n),
            (cell as usize / n) % n,
            cell as usize % n,
        );
        let on_border = [i, j, k].iter().filter(|&&x| x == 0 || x == n - 1).count();
        let v = p.points[c];
        let r = rank(&rec.ponq_quadric_a[c]);
        let at_face = |x: f64| (x.abs() - 0.9).abs() < 1e-4;
        let faces_touched = [v.x, v.y, v.z].iter().filter(|&&x| at_face(x)).count();
        assert!(
            on_border >= 1,
            "active cell ({i},{j},{k}) is not on the cube's surface"
        );
        assert_eq!(r, on_border, "cell ({i},{j},{k}): A has rank {r}");
        assert_eq!(
            faces_touched, on_border,
            "cell ({i},{j},{k}): v* = {v} is not on its {on_border} face planes"
        );
        match on_border {
            1 => {
                faces += 1;
                // the normal is the face's axis
                let nrm = p.normals[c];
                assert!((nrm.abs().max_element() - 1.0).abs() < 1e-5, "{nrm}");
            }
            2 => edges += 1,
            _ => corners += 1,
        }
    }
    assert_eq!(corners, 8);
    assert_eq!(edges, 12 * (n - 2));
    assert_eq!(faces, 6 * (n - 2) * (n - 2));
}

/// Samples (and so active cells and PoNQ points) of faces buried inside another part are
/// dropped by default: with the L-shape's two overlapping boxes, no stored sample lies
/// strictly inside the union; with the filter off, the buried faces' samples are there.
#[test]
fn buried_part_faces_give_no_targets_inside_the_solid() {
    let (mesh, inside) = l_shape();
    let strictly_inside = |p: &[f32; 3]| {
        let p = DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        [DVec3::X, DVec3::Y, DVec3::Z]
            .iter()
            .all(|&e| inside(p + e * 1e-4) && inside(p - e * 1e-4))
    };
    let opts = small_opts(16, 2, 20_000);
    let (filtered, _) = prepare_mesh(mesh.clone(), "l", "l", None, &opts).unwrap();
    assert!(filtered.meta.counts.inner_samples_removed > 1000);
    assert_eq!(
        filtered
            .sample_points
            .iter()
            .filter(|p| strictly_inside(p))
            .count(),
        0
    );
    let raw = PrepareOptions {
        outer_surface_only: false,
        ..opts
    };
    let (unfiltered, _) = prepare_mesh(mesh, "l", "l", None, &raw).unwrap();
    let buried = unfiltered
        .sample_points
        .iter()
        .filter(|p| strictly_inside(p))
        .count();
    assert!(buried > 1000, "{buried}");
    assert!(unfiltered.cells.len() > filtered.cells.len());
}
