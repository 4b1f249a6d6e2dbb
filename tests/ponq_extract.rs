//! Extraction on analytic shapes: every output must be closed, manifold, free of
//! self-intersections and outward, and close to the input.
use glam::DVec3;
use qemesh::geometry::normalize::normalize_mesh;
use qemesh::geometry::primitives::{cuboid, ellipsoid};
use qemesh::geometry::sample::sample_surface;
use qemesh::geometry::{Mesh, Rng};
use qemesh::ponq::check::check_mesh;
use qemesh::ponq::extract::{extract, extract_lite, ExtractOptions};
use qemesh::ponq::fit::{fit_ground_truth, FitOptions};
use qemesh::ponq::metrics::{surface_metrics, MetricOptions};

fn torus(r_major: f64, r_minor: f64, nu: usize, nv: usize) -> Mesh {
    let mut p = Vec::new();
    let mut t = Vec::new();
    for i in 0..nu {
        let u = std::f64::consts::TAU * i as f64 / nu as f64;
        for j in 0..nv {
            let v = std::f64::consts::TAU * j as f64 / nv as f64;
            p.push(DVec3::new(
                (r_major + r_minor * v.cos()) * u.cos(),
                (r_major + r_minor * v.cos()) * u.sin(),
                r_minor * v.sin(),
            ));
        }
    }
    let id = |i: usize, j: usize| ((i % nu) * nv + j % nv) as u32;
    for i in 0..nu {
        for j in 0..nv {
            t.push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
            t.push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
        }
    }
    Mesh::new(p, t)
}

/// Remesh a shape (already in the [-1, 1] frame) and check the guarantees; returns the
/// output mesh, the Chamfer distance of the output and that of the PoNQ points.
fn remesh_and_check(name: &str, mesh: &Mesh, n: usize, lite: bool) -> (Mesh, f64, f64) {
    let mut rng = Rng::new(17);
    let samples = sample_surface(mesh, 100_000 * n * n / 1024, &mut rng);
    let ponq = fit_ground_truth(&samples, n, 4, &FitOptions::default(), &mut rng);
    let (out, stats) = if lite {
        extract_lite(&ponq, &ExtractOptions::default())
    } else {
        extract(&ponq, &ExtractOptions::default())
    };
    let c = check_mesh(&out);
    assert!(c.faces > 0, "{name} at {n}: empty output");
    assert!(
        c.is_valid_solid(),
        "{name} at {n} (lite {lite}): {c:?}\n{stats:?}"
    );
    let m = surface_metrics(mesh, &out, &MetricOptions::default(), 3);
    // the sampling floor: the input against an independent sampling of itself
    let floor = surface_metrics(mesh, mesh, &MetricOptions::default(), 4).chamfer;
    let own = qemesh::ponq::metrics::points_chamfer(
        &ponq.points,
        &sample_surface(mesh, 20_000, &mut Rng::new(3)),
    );
    println!("{name} n={n} lite={lite}: faces {} CD {:.3e} (PoNQ points {own:.3e}) NC {:.3} F {:.3} P {:.3} R {:.3} ({:.0} ms) floor {floor:.3e} {stats:?}", c.faces, m.chamfer, m.normal_consistency, m.f_score, m.precision, m.recall, stats.ms_total());
    (out, m.chamfer, floor)
}

fn sphere() -> Mesh {
    ellipsoid(DVec3::ZERO, DVec3::splat(0.8), 48, 96)
}

#[test]
fn sphere_and_its_genus() {
    for n in [16, 32] {
        let (out, cd, floor) = remesh_and_check("sphere", &sphere(), n, false);
        let c = check_mesh(&out);
        assert_eq!(c.components, 1);
        assert_eq!(c.per_component[0].genus, Some(0));
        assert!(
            cd < floor + 2e-4 * (32.0 / n as f64).powi(2),
            "{cd} (floor {floor})"
        );
        // volume within a few % of the sphere's
        let v = 4.0 / 3.0 * std::f64::consts::PI * 0.8f64.powi(3);
        assert!(
            (c.signed_volume - v).abs() < 0.05 * v,
            "{} vs {v}",
            c.signed_volume
        );
    }
    remesh_and_check("sphere", &sphere(), 32, true);
}

#[test]
fn cube_keeps_sharp_corners() {
    let (out, cd, floor) = remesh_and_check(
        "cube",
        &cuboid(DVec3::new(0.03, -0.02, 0.01), DVec3::splat(0.7)),
        32,
        false,
    );
    // flat faces are reproduced exactly: only the sampling floor remains
    assert!(cd < 1.3 * floor, "{cd} (floor {floor})");
    // the QEM vertices reach the true corner
    let corner = DVec3::new(0.73, 0.68, 0.71);
    let best = out
        .positions
        .iter()
        .map(|p| p.distance(corner))
        .fold(f64::INFINITY, f64::min);
    assert!(best < 0.02, "{best}");
}

#[test]
fn torus_has_genus_one() {
    let (out, _, _) = remesh_and_check("torus", &torus(0.6, 0.25, 96, 48), 32, false);
    let c = check_mesh(&out);
    assert_eq!(c.components, 1, "{c:?}");
    assert_eq!(c.per_component[0].genus, Some(1));
}

#[test]
fn two_touching_boxes_and_back_to_back_normals() {
    // two boxes sharing the face plane x = 0: samples there have opposite normals
    let mut m = cuboid(DVec3::new(-0.4, 0.0, 0.0), DVec3::new(0.4, 0.3, 0.3));
    m.append(&cuboid(
        DVec3::new(0.4, 0.05, 0.0),
        DVec3::new(0.4, 0.3, 0.35),
    ));
    normalize_mesh(&mut m, 0.9);
    for n in [32, 64] {
        remesh_and_check("touching boxes", &m, n, false);
    }
}

#[test]
fn thin_plate() {
    // a plate thinner than a cell at 32³ (h = 0.0625)
    let m = cuboid(DVec3::ZERO, DVec3::new(0.8, 0.6, 0.02));
    remesh_and_check("thin plate", &m, 32, false);
}

#[test]
fn one_cell_gap() {
    // two boxes separated by exactly one cell at 32³
    let h = 2.0 / 32.0;
    let mut m = cuboid(
        DVec3::new(-0.4 - h / 2.0, 0.0, 0.0),
        DVec3::new(0.4, 0.4, 0.4),
    );
    m.append(&cuboid(
        DVec3::new(0.4 + h / 2.0, 0.0, 0.0),
        DVec3::new(0.4, 0.4, 0.4),
    ));
    let (out, _, _) = remesh_and_check("one-cell gap", &m, 32, false);
    assert_eq!(check_mesh(&out).components, 2, "the gap must stay open");
}

#[test]
fn options_inside_only_seeding_and_no_repair_still_closed() {
    let m = torus(0.6, 0.25, 64, 32);
    let mut rng = Rng::new(3);
    let s = sample_surface(&m, 50_000, &mut rng);
    let ponq = fit_ground_truth(&s, 32, 4, &FitOptions::default(), &mut rng);
    for opts in [
        ExtractOptions {
            seed_outside: false,
            ..Default::default()
        },
        ExtractOptions {
            repair_manifold: false,
            ..Default::default()
        },
    ] {
        let (out, _) = extract(&ponq, &opts);
        let c = check_mesh(&out);
        // without repair the output may be non-manifold, but it is always closed,
        // outward and self-intersection free (a union of tets)
        assert!(
            c.closed && !c.self_intersecting && c.outward,
            "{opts:?}: {c:?}"
        );
        if opts.repair_manifold {
            assert!(c.vertex_manifold);
        }
    }
}

#[test]
fn non_finite_and_empty_inputs_do_not_panic() {
    use qemesh::ponq::extract::{extract_input, ExtractInput};
    use qemesh::ponq::qem::Quadric4;
    let empty = ExtractInput {
        points: vec![],
        normals: vec![],
        quadrics: vec![],
        grid_scale: 32.0,
    };
    let (m, _) = extract_input(&empty, &ExtractOptions::default());
    assert!(m.triangles.is_empty());
    // a sphere's PoNQ with a few NaN points mixed in still gives a valid solid
    let mut rng = Rng::new(8);
    let s = sample_surface(&sphere(), 50_000, &mut rng);
    let ponq = fit_ground_truth(&s, 16, 2, &FitOptions::default(), &mut rng);
    let mut input = qemesh::ponq::extract::ExtractInput::from_ponq(&ponq);
    input.points[3] = DVec3::NAN;
    input.normals[5] = DVec3::NAN;
    input.quadrics[7] = Quadric4 {
        a: [f64::NAN; 6],
        b: DVec3::ZERO,
        c: 0.0,
    };
    let (m, _) = extract_input(&input, &ExtractOptions::default());
    assert!(check_mesh(&m).is_valid_solid());
}

/// Two boxes stacked along z with a slit of `gap` between them (in the [-1, 1] frame): the
/// lower box's top at z = 0, the upper box's bottom at z = gap, the upper footprint
/// smaller, so both facing walls have a covered middle.
fn stacked_boxes(gap: f64) -> Mesh {
    let mut m = cuboid(DVec3::new(0.0, 0.0, -0.3), DVec3::new(0.6, 0.5, 0.3));
    m.append(&cuboid(
        DVec3::new(0.1, 0.0, gap + 0.25),
        DVec3::new(0.4, 0.3, 0.25),
    ));
    m
}

/// Samples on a facing wall of the slit, above or below the upper box's footprint.
fn on_covered_wall(p: DVec3, gap: f64) -> bool {
    let covered = (p.x - 0.1).abs() < 0.4 - 1e-3 && p.y.abs() < 0.3 - 1e-3;
    covered && (p.z.abs() < 1e-9 || (p.z - gap).abs() < 1e-9)
}

#[test]
fn outer_surface_filter_closes_slits_below_the_contact_gap() {
    use qemesh::data::ground_truth::{outer_surface_samples, CONTACT_GAP};
    for (gap, closed) in [(3e-4, true), (0.5 * CONTACT_GAP, true), (0.05, false)] {
        let m = stacked_boxes(gap);
        let s = sample_surface(&m, 40_000, &mut Rng::new(9));
        let walls = s
            .points
            .iter()
            .filter(|p| on_covered_wall(**p, gap))
            .count();
        assert!(walls > 1000, "gap {gap}: only {walls} wall samples");
        let kept = outer_surface_samples(&m, s.clone());
        let kept_walls = kept
            .points
            .iter()
            .filter(|p| on_covered_wall(**p, gap))
            .count();
        if closed {
            assert_eq!(kept_walls, 0, "gap {gap}: slit walls kept");
        } else {
            assert_eq!(kept_walls, walls, "gap {gap}: open gap walls dropped");
        }
        // the exposed faces stay: everything but the walls (and, when closed, the strip
        // of the lower top face right next to the upper box) is kept
        let others = s.points.len() - walls;
        let kept_others = kept.points.len() - kept_walls;
        assert!(
            kept_others as f64 >= 0.99 * others as f64,
            "gap {gap}: {kept_others} of {others} exposed samples kept"
        );
    }
}

#[test]
fn slit_between_parts_is_remeshed_as_contact() {
    use qemesh::data::remesh::{remesh_normalized, RemeshOptions};
    use qemesh::ponq::metrics::{metrics_against, points_chamfer};
    // the failure seen on ShapeNet-like unions: walls 3e-4 apart, far below a cell
    let m = stacked_boxes(3e-4);
    for n in [32, 64] {
        let r = remesh_normalized(
            &m,
            &RemeshOptions {
                grid_n: n,
                ..Default::default()
            },
        );
        let c = check_mesh(&r.mesh);
        assert!(c.faces > 0 && c.is_valid_solid(), "n={n}: {c:?}");
        assert_eq!(c.components, 1, "n={n}: the slit must read as contact");
        let refs = r.reference(100_000);
        let met = metrics_against(&refs, &r.mesh, &MetricOptions::default(), 5);
        let own = points_chamfer(&r.ponq.points, &refs);
        println!(
            "slit n={n}: CD {:.3e} (PoNQ points {own:.3e}) F {:.3} R {:.3}",
            met.chamfer, met.f_score, met.recall
        );
        assert!(
            met.chamfer <= 2.0 * own && met.recall > 0.99,
            "n={n}: CD {:.3e} vs PoNQ points {own:.3e}, recall {:.3}",
            met.chamfer,
            met.recall
        );
    }
}

#[test]
fn outer_surface_filter_drops_faces_buried_under_a_thin_part() {
    use qemesh::data::ground_truth::{outer_surface_samples, CONTACT_GAP};
    // a plate thinner than the contact gap sunk halfway into a box's top face (z = 0):
    // the covered part of the top face is buried even though the solid ends within the gap
    let t = 0.25 * CONTACT_GAP;
    let mut m = cuboid(DVec3::new(0.0, 0.0, -0.3), DVec3::new(0.6, 0.5, 0.3));
    m.append(&cuboid(
        DVec3::new(0.1, 0.0, 0.0),
        DVec3::new(0.3, 0.3, 0.5 * t),
    ));
    let s = sample_surface(&m, 40_000, &mut Rng::new(4));
    let under = |p: &DVec3| p.z.abs() < 1e-12 && (p.x - 0.1).abs() < 0.3 && p.y.abs() < 0.3;
    let buried = s.points.iter().filter(|p| under(p)).count();
    assert!(buried > 1000, "only {buried} samples under the plate");
    let kept = outer_surface_samples(&m, s);
    let left = kept.points.iter().filter(|p| under(p)).count();
    assert_eq!(left, 0, "{left} of {buried} buried samples kept");
}

#[test]
fn plate_far_thinner_than_a_cell_keeps_both_sides() {
    use qemesh::data::remesh::{remesh_normalized, RemeshOptions};
    use qemesh::ponq::metrics::{metrics_against, points_chamfer};
    // 0.01 thick (a sixth of a cell at 32³), inside one layer of cells (z in [0, h)),
    // slightly tilted so it also crosses cell layers elsewhere
    let mut m = cuboid(DVec3::ZERO, DVec3::new(0.7, 0.5, 0.005));
    m.map_positions(|p| DVec3::new(p.x, p.y, p.z + 0.03 + 0.02 * p.x));
    let r = remesh_normalized(
        &m,
        &RemeshOptions {
            grid_n: 32,
            ..Default::default()
        },
    );
    let c = check_mesh(&r.mesh);
    assert!(c.faces > 0 && c.is_valid_solid(), "{c:?}");
    let refs = r.reference(100_000);
    let met = metrics_against(&refs, &r.mesh, &MetricOptions::default(), 5);
    let own = points_chamfer(&r.ponq.points, &refs);
    println!(
        "thin plate: CD {:.3e} (PoNQ points {own:.3e}) F {:.3} R {:.3} comps {}",
        met.chamfer, met.f_score, met.recall, c.components
    );
    assert!(
        met.chamfer <= 2.0 * own && met.recall > 0.99,
        "CD {:.3e} vs PoNQ points {own:.3e}, recall {:.3}",
        met.chamfer,
        met.recall
    );
}

#[test]
fn outer_surface_filter_agrees_with_exact_winding_numbers() {
    use qemesh::data::ground_truth::{outer_surface_samples, CONTACT_GAP};
    use qemesh::data::synth::{generate, Category};
    use qemesh::geometry::winding::winding_exact;
    // synthetic shapes are overlapping parts in one mesh with large faces, where a coarse
    // far field misjudges buried samples (table 44: errors up to 0.74)
    for (cat, seed) in [(Category::Table, 44), (Category::Chair, 7)] {
        let mut m = generate(cat, seed);
        normalize_mesh(&mut m, 0.9);
        let tris: Vec<[DVec3; 3]> = (0..m.num_triangles()).map(|t| m.triangle(t)).collect();
        let mut s = sample_surface(&m, 8_000, &mut Rng::new(2));
        // tag each sample by its index in the face field to find the kept ones
        s.faces = (0..s.points.len() as u32).collect();
        let kept = outer_surface_samples(&m, s.clone());
        let mut is_kept = vec![false; s.points.len()];
        for &i in &kept.faces {
            is_kept[i as usize] = true;
        }
        let mut wrong = 0;
        for i in 0..s.points.len() {
            let (p, n) = (s.points[i], s.normals[i]);
            let outside = [1e-4, CONTACT_GAP]
                .iter()
                .all(|&d| winding_exact(&tris, p + n * d) < 0.5);
            wrong += (outside != is_kept[i]) as usize;
        }
        assert_eq!(wrong, 0, "{} {seed}: {wrong} samples misjudged", cat.name());
    }
}

/// Issue 10: a fresh-weight diffusion sample (tiny VAE + unet_tiny, seed 11, sample 3)
/// came out with 2 non-manifold vertices. Its decoded PoNQ, reduced to the 18 points that
/// still show it (tests/data/ponq_repair_stuck.safetensors, float64): the cost-driven
/// repair flips every run or component around one vertex once and is then left with no
/// allowed flip there, which used to end the repair with the vertex still pinched.
#[test]
fn manifold_repair_that_runs_out_of_flips_still_ends_manifold() {
    use qemesh::ponq::extract::extract_input;
    use qemesh::ponq::io::read_ponq_tensors;
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/ponq_repair_stuck.safetensors");
    let input = read_ponq_tensors(&path, None).unwrap();
    assert_eq!(input.points.len(), 18);
    let (m, stats) = extract_input(&input, &ExtractOptions::default());
    let c = check_mesh(&m);
    assert!(
        c.is_valid_solid() && c.faces > 0,
        "{c:?} {:?}",
        stats.repair
    );
    // the fixture is the stuck case: the last resort had to empty tets (if a smarter
    // cost-driven repair no longer gets stuck here, this fixture no longer tests it)
    assert!(stats.repair.fallback_removals > 0, "{:?}", stats.repair);
}

/// `remesh` writes consistently outward-wound solids by construction (each face is a face
/// of an inside tet, wound away from it; the repair and the float32 snap keep every face's
/// winding), so `geometry::orient::orient_consistently` would change nothing: checked on
/// the written (snapped) meshes of unions of parts and a genus-one shape, per component.
#[test]
fn remesh_outputs_are_wound_outward_by_construction() {
    use qemesh::data::remesh::{remesh_normalized, RemeshOptions};
    use qemesh::data::synth::{generate, Category};
    use qemesh::geometry::orient::orient_consistently;
    use qemesh::ponq::snap::snap_to_f32;
    let mut shapes: Vec<(String, Mesh)> = Category::ALL
        .into_iter()
        .map(|c| (c.to_string(), generate(c, 1)))
        .collect();
    shapes.push(("torus".into(), torus(0.6, 0.25, 40, 20)));
    shapes.push(("stacked boxes".into(), stacked_boxes(3e-4)));
    for (name, mut m) in shapes {
        normalize_mesh(&mut m, 0.9);
        let opts = RemeshOptions {
            grid_n: 32,
            samples: Some(60_000),
            ..Default::default()
        };
        let written = snap_to_f32(&remesh_normalized(&m, &opts).mesh)
            .unwrap()
            .mesh;
        let c = check_mesh(&written);
        assert!(
            c.is_valid_solid() && c.misoriented_edges == 0,
            "{name}: {c:?}"
        );
        // every component encloses positive volume (no component is wound inward)
        let mut parent: Vec<usize> = (0..written.positions.len()).collect();
        fn root(p: &mut [usize], mut v: usize) -> usize {
            while p[v] != v {
                p[v] = p[p[v]];
                v = p[v];
            }
            v
        }
        for t in &written.triangles {
            for &v in &t[1..] {
                let (a, b) = (
                    root(&mut parent, t[0] as usize),
                    root(&mut parent, v as usize),
                );
                parent[a] = b;
            }
        }
        let mut volume = std::collections::HashMap::<usize, f64>::new();
        for t in &written.triangles {
            let [a, b, c] = t.map(|v| written.positions[v as usize]);
            *volume.entry(root(&mut parent, t[0] as usize)).or_default() += a.dot(b.cross(c)) / 6.0;
        }
        assert_eq!(volume.len(), c.components, "{name}");
        assert!(volume.values().all(|&v| v > 0.0), "{name}: {volume:?}");
        let mut oriented = written.clone();
        let report = orient_consistently(&mut oriented);
        assert_eq!(
            (report.faces_flipped, report.duplicates_removed),
            (0, 0),
            "{name}: orient_consistently would change the output"
        );
        assert_eq!(oriented.triangles, written.triangles, "{name}");
    }
}
