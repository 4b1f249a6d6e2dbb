//! The SDF sign against an exact inside test on the shared real meshes (unions of closed
//! convex parts): inside = inside any part; inside a convex part = on the inner side of all
//! of its face planes; the one non-convex closed part (torus.obj) uses ray parity.
use glam::DVec3;
use qemesh::geometry::bvh::Bvh;
use qemesh::geometry::io::load_obj_parts;
use qemesh::geometry::normalize::{Normalization, DEFAULT_MARGIN};
use qemesh::geometry::sdf::{signed_distance_grid, SdfOptions};
use qemesh::geometry::{Grid, Mesh};
use std::path::PathBuf;

/// env QEMESH_SHARED_DATA, else <crate>/../shared/data/meshes, else /work/shared/data/meshes.
fn shared_meshes() -> Option<PathBuf> {
    let candidates = [
        std::env::var_os("QEMESH_SHARED_DATA").map(PathBuf::from),
        Some(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data/meshes")),
        Some(PathBuf::from("/work/shared/data/meshes")),
    ];
    let found = candidates.into_iter().flatten().find(|p| p.is_dir());
    if found.is_none() {
        println!("SKIPPED: shared meshes not found (set QEMESH_SHARED_DATA or place ../shared/data/meshes)");
    }
    found
}

/// Split a part further into connected components (a group may hold several pieces).
fn components(mesh: &Mesh) -> Vec<Mesh> {
    let n = mesh.positions.len();
    let mut parent: Vec<usize> = (0..n).collect();
    fn find(p: &mut [usize], mut x: usize) -> usize {
        while p[x] != x {
            p[x] = p[p[x]];
            x = p[x];
        }
        x
    }
    for t in &mesh.triangles {
        for e in 0..3 {
            let (a, b) = (
                find(&mut parent, t[e] as usize),
                find(&mut parent, t[(e + 1) % 3] as usize),
            );
            parent[a] = b;
        }
    }
    let mut by_root: std::collections::BTreeMap<usize, Mesh> = Default::default();
    for t in &mesh.triangles {
        let r = find(&mut parent, t[0] as usize);
        let part = by_root
            .entry(r)
            .or_insert_with(|| Mesh::new(mesh.positions.clone(), vec![]));
        part.triangles.push(*t);
    }
    by_root.into_values().collect()
}

/// Face planes (unit normal, offset) of a convex closed part, oriented outward.
fn planes(part: &Mesh) -> Vec<(DVec3, f64)> {
    let flip = if part.signed_volume() < 0.0 {
        -1.0
    } else {
        1.0
    };
    (0..part.num_triangles())
        .filter_map(|t| {
            let n = part.face_cross(t) * flip;
            let len = n.length();
            (len > 0.0).then(|| {
                let n = n / len;
                (n, n.dot(part.triangle(t)[0]))
            })
        })
        .collect()
}

/// An exact-enough inside test of one closed part: the face planes for a convex part;
/// ray parity (one closed shell) for a non-convex one such as the torus.
enum Part {
    Convex(Vec<(DVec3, f64)>),
    Shell(Vec<[DVec3; 3]>),
}

impl Part {
    fn new(part: &Mesh) -> Part {
        let pl = planes(part);
        let scale = part.bounds().map_or(1.0, |(lo, hi)| (hi - lo).length());
        let used: Vec<DVec3> = part
            .triangles
            .iter()
            .flatten()
            .map(|&v| part.positions[v as usize])
            .collect();
        let convex = pl
            .iter()
            .all(|(n, d)| used.iter().all(|v| n.dot(*v) - d < 1e-6 * scale));
        if convex {
            Part::Convex(pl)
        } else {
            Part::Shell(
                (0..part.num_triangles())
                    .map(|t| part.triangle(t))
                    .collect(),
            )
        }
    }
    /// Positive outside, negative inside; |value| < 1e-9 means on the boundary (convex) .
    fn depth(&self, p: DVec3) -> f64 {
        match self {
            Part::Convex(pl) => pl
                .iter()
                .map(|(nn, d)| nn.dot(p) - d)
                .fold(f64::NEG_INFINITY, f64::max),
            Part::Shell(tris) => {
                // a direction no grid-aligned face or edge is parallel to
                let dir = DVec3::new(0.5773, 0.6181, 0.5331).normalize();
                let crossings = tris.iter().filter(|t| ray_hits(p, dir, t)).count();
                if crossings % 2 == 1 {
                    -1.0
                } else {
                    1.0
                }
            }
        }
    }
}

/// Möller-Trumbore ray / triangle test (t > 0).
fn ray_hits(o: DVec3, d: DVec3, [a, b, c]: &[DVec3; 3]) -> bool {
    let (e1, e2) = (*b - *a, *c - *a);
    let p = d.cross(e2);
    let det = e1.dot(p);
    if det.abs() < 1e-14 {
        return false;
    }
    let s = o - *a;
    let u = s.dot(p) / det;
    if !(0.0..=1.0).contains(&u) {
        return false;
    }
    let q = s.cross(e1);
    let v = d.dot(q) / det;
    if v < 0.0 || u + v > 1.0 {
        return false;
    }
    e2.dot(q) / det > 0.0
}

/// (disagreeing corners, compared corners) at resolution n for one mesh file.
fn sign_disagreement(path: &std::path::Path, n: usize) -> (usize, usize) {
    let parts_raw = load_obj_parts(path).unwrap();
    let mut whole = Mesh::default();
    for p in &parts_raw {
        whole.append(p);
    }
    let norm = Normalization::fit(&whole, DEFAULT_MARGIN);
    norm.apply_mesh(&mut whole);
    let parts: Vec<Part> = parts_raw
        .iter()
        .flat_map(components)
        .map(|mut p| {
            norm.apply_mesh(&mut p);
            Part::new(&p)
        })
        .collect();
    let grid = Grid::new(n);
    let bvh = Bvh::new(&whole);
    let (sdf, _) = signed_distance_grid(&bvh, grid, &SdfOptions::default());
    let (mut bad, mut compared) = (0, 0);
    for i in 0..=n {
        for j in 0..=n {
            for k in 0..=n {
                let p = grid.corner_pos(i, j, k);
                // signed distance to each convex part's boundary planes (max over planes)
                let depth = parts
                    .iter()
                    .map(|part| part.depth(p))
                    .fold(f64::INFINITY, f64::min);
                if depth.abs() < 1e-9 {
                    continue; // on a face plane: either sign is right
                }
                compared += 1;
                let s = sdf[grid.corner_index(i, j, k)];
                if (depth < 0.0) != (s < 0.0) {
                    bad += 1;
                }
            }
        }
    }
    (bad, compared)
}

fn mesh_files(dir: &std::path::Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "obj"))
        .collect();
    files.sort();
    files
}

fn check(files: &[PathBuf], n: usize) {
    let (mut bad, mut total) = (0, 0);
    for f in files {
        let (b, t) = sign_disagreement(f, n);
        println!(
            "{}: {b} of {t} corners disagree ({:.4} %)",
            f.display(),
            100.0 * b as f64 / t as f64
        );
        bad += b;
        total += t;
    }
    let share = bad as f64 / total as f64;
    println!(
        "{} meshes at {n}^3: {bad} of {total} corner signs disagree ({:.4} %)",
        files.len(),
        100.0 * share
    );
    assert!(
        share < 1e-3,
        "sign disagreement {:.4} % >= 0.1 %",
        100.0 * share
    );
}

#[test]
fn sdf_sign_matches_exact_union_of_convex_parts_at_64() {
    let Some(dir) = shared_meshes() else { return };
    let files = mesh_files(&dir);
    assert!(!files.is_empty(), "no OBJ files in {}", dir.display());
    // a few meshes spread over the folder (the bench-sized run covers all of them)
    let pick: Vec<PathBuf> = files
        .iter()
        .step_by(files.len().div_ceil(4))
        .cloned()
        .collect();
    check(&pick, 64);
}

#[test]
#[ignore = "all shared meshes at 64^3 take about a minute in release; run with --ignored"]
fn sdf_sign_all_shared_meshes_at_64() {
    let Some(dir) = shared_meshes() else { return };
    check(&mesh_files(&dir), 64);
}

/// Small holes (scattered faces, each smaller than a cell, removed from closed parts)
/// barely move the winding-number sign.
#[test]
fn sdf_sign_survives_small_holes() {
    use qemesh::data::synth::{generate, Category};
    use qemesh::geometry::primitives::subdivide;
    // three subdivisions make every face smaller than a cell face (h = 1/16 at 32^3)
    let mut closed = subdivide(&subdivide(&subdivide(&generate(Category::Car, 2))));
    qemesh::geometry::normalize::normalize_mesh(&mut closed, DEFAULT_MARGIN);
    let grid = Grid::new(32);
    let (reference, _) = signed_distance_grid(&Bvh::new(&closed), grid, &SdfOptions::default());
    let mut holey = closed.clone();
    let mut rng = qemesh::geometry::Rng::new(3);
    let remove = holey.triangles.len() / 100; // 1 % of the faces, scattered single-face holes
    for _ in 0..remove {
        let t = rng.below(holey.triangles.len());
        holey.triangles.swap_remove(t);
    }
    let (sdf, _) = signed_distance_grid(&Bvh::new(&holey), grid, &SdfOptions::default());
    let differ = reference
        .iter()
        .zip(&sdf)
        .filter(|(a, b)| (**a < 0.0) != (**b < 0.0))
        .count();
    let inside = reference.iter().filter(|d| **d < 0.0).count();
    println!(
        "{remove} faces removed: {differ} of {} corner signs changed ({inside} inside)",
        sdf.len()
    );
    assert!(inside > 100);
    assert!(
        (differ as f64) < 0.001 * sdf.len() as f64,
        "{differ} corner signs changed"
    );
}

/// Randomly flipped faces (as in scraped ShapeNet models) break the raw winding number;
/// prepare's orientation repair restores the sign.
#[test]
fn orientation_repair_restores_the_sign_of_flipped_faces() {
    use qemesh::data::prepare::{prepare_mesh, PrepareOptions};
    use qemesh::data::synth::{generate, Category};
    let clean = generate(Category::Chair, 7);
    let mut flipped = clean.clone();
    let mut rng = qemesh::geometry::Rng::new(11);
    for t in &mut flipped.triangles {
        if rng.bool(0.3) {
            t.swap(1, 2);
        }
    }
    let opts = PrepareOptions {
        resolution: 32,
        samples: Some(20_000),
        ..Default::default()
    };
    let raw = PrepareOptions {
        orient: false,
        ..opts.clone()
    };
    let (reference, _) = prepare_mesh(clean, "c", "c", None, &raw).unwrap();
    let (repaired, _) = prepare_mesh(flipped.clone(), "c", "c", None, &opts).unwrap();
    let (broken, _) = prepare_mesh(flipped, "c", "c", None, &raw).unwrap();
    let differ = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .filter(|(x, y)| (**x < 0.0) != (**y < 0.0))
            .count()
    };
    let inside = reference.sdf.iter().filter(|d| **d < 0.0).count();
    assert!(inside > 200);
    assert!(repaired.meta.counts.faces_flipped > 0);
    assert_eq!(differ(&reference.sdf, &repaired.sdf), 0);
    assert!(
        differ(&reference.sdf, &broken.sdf) > inside / 10,
        "the unrepaired sign should be visibly wrong"
    );
}

/// The accelerated sign (certified components, sampled) equals a per-corner winding-number
/// sign: on overlapping closed parts, and on a shape with a large hole that joins inside
/// and outside (a whole side of the car body removed), where components must fall back to
/// corner-by-corner evaluation.
#[test]
fn component_signs_equal_per_corner_winding_numbers() {
    use qemesh::data::synth::{generate, Category};
    use qemesh::geometry::winding::{winding_fast, DEFAULT_BETA};
    let mut closed = generate(Category::Car, 2);
    qemesh::geometry::normalize::normalize_mesh(&mut closed, DEFAULT_MARGIN);
    let mut holed = closed.clone();
    // the body is the first part: drop its faces that look along +z (one whole side)
    let body_faces = 2 * 6 + 2 * 6; // prism of a 6-point profile: 12 side + 12 cap triangles
    let mut t = 0;
    holed.triangles.retain(|_| {
        t += 1;
        let f = t - 1;
        !(f < body_faces && closed.face_cross(f).normalize().z > 0.9)
    });
    assert!(holed.num_triangles() < closed.num_triangles());
    for (name, mesh) in [("closed", &closed), ("holed", &holed)] {
        let grid = Grid::new(32);
        let bvh = Bvh::new(mesh);
        let (sdf, st) = signed_distance_grid(&bvh, grid, &SdfOptions::default());
        let mut differ = 0;
        let mut inside = 0;
        for i in 0..=32 {
            for j in 0..=32 {
                for k in 0..=32 {
                    let w = winding_fast(&bvh, grid.corner_pos(i, j, k), DEFAULT_BETA);
                    let reference = w > 0.5;
                    inside += reference as usize;
                    differ += (reference != (sdf[grid.corner_index(i, j, k)] < 0.0)) as usize;
                }
            }
        }
        println!(
            "{name}: {differ} of {} signs differ from per-corner winding ({inside} inside); {} components, \
             {} ambiguous, {} corners evaluated one by one",
            sdf.len(),
            st.components,
            st.ambiguous_components,
            st.individual_corners
        );
        assert!(inside > 1000, "{name}");
        assert_eq!(differ, 0, "{name}");
        if name == "holed" {
            assert!(
                st.ambiguous_components > 0,
                "the hole should make a component ambiguous"
            );
        }
    }
}
