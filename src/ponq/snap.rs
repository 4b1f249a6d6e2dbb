//! Meshes valid as written. An extraction output is a valid solid in exact f64
//! arithmetic, but readers parse files as float32 (GPUs, engines, slicers) or float64
//! with float tools whose epsilons misread 1e-16 noise. So every written mesh is first
//! snapped to float32 in the frame it is written in, repaired where snapping broke it
//! (two vertices that became one, a face that became degenerate, a vertex that crossed a
//! neighbouring face) by moving the offending vertices to nearby float32 lattice points,
//! and checked exactly on those very coordinates. A float32 value written with the
//! shortest representation of its float64 widening parses to itself both ways, so the
//! check holds for the file whichever precision reads it.
use super::check::{check_mesh, intersecting_face_pairs, is_degenerate, triangles_intersect};
use super::check::{FaceTree, MeshCheck};
use crate::geometry::Mesh;
use crate::{Error, Result};
use glam::DVec3;
use serde::Serialize;
use std::path::Path;

/// Repair rounds after snapping (each re-runs the exact pair test); outputs seen so far
/// need at most one.
const MAX_ROUNDS: usize = 6;
/// A repaired vertex may move this many float32 steps per axis from its nearest value.
const MAX_STEPS: i32 = 2;

/// What the snapping did.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct SnapStats {
    /// Vertices whose float32 position broke the exact check (degenerate faces,
    /// intersecting pairs, coinciding vertices) before the repair.
    pub problem_vertices: usize,
    /// Vertices moved off their nearest float32 position by the repair.
    pub vertices_moved: usize,
    /// Repair rounds run (0 when plain rounding was already valid).
    pub rounds: usize,
    /// Largest distance of a written vertex from its float64 position.
    pub max_displacement: f64,
}

/// A mesh whose coordinates are float32 values (held in f64), with the exact check of
/// exactly those coordinates.
#[derive(Clone, Debug)]
pub struct SolidF32 {
    pub mesh: Mesh,
    pub check: MeshCheck,
    pub snap: SnapStats,
}

/// The float32 mesh of the embedding API: positions, unit area-weighted vertex normals
/// (of the float32 positions) and u32 triangle indices, three per face, counter-clockwise
/// seen from outside.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MeshF32 {
    pub positions: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    pub indices: Vec<u32>,
}

/// Round each coordinate to the nearest float32; an error when one is beyond its range.
fn nearest_f32(p: DVec3, v: usize) -> Result<DVec3> {
    let q = p.as_vec3().as_dvec3();
    if !q.is_finite() {
        return Err(Error::input(format!(
            "vertex {v} at {p} does not fit in float32 (beyond ±3.4e38)"
        )));
    }
    Ok(q)
}

/// The float32 value `steps` representable steps away from `x` (a float32 value).
fn step_f32(x: f64, steps: i32) -> f64 {
    let mut y = x as f32;
    for _ in 0..steps.abs() {
        y = if steps > 0 {
            y.next_up()
        } else {
            y.next_down()
        };
    }
    y as f64
}

/// Snap `mesh` to float32 and repair what snapping broke; the result carries the exact
/// check of the float32 coordinates (see the module docs). Topology is never changed:
/// the repair only moves vertices, by at most [`MAX_STEPS`] float32 steps per axis.
pub fn snap_to_f32(mesh: &Mesh) -> Result<SolidF32> {
    let out = nearest_mesh(mesh)?;
    let check = check_mesh(&out);
    Ok(repair(mesh, out, check))
}

/// `mesh` with every coordinate (and normal) rounded to the nearest float32.
fn nearest_mesh(mesh: &Mesh) -> Result<Mesh> {
    mesh.validate()?;
    let mut out = mesh.clone();
    for (v, p) in out.positions.iter_mut().enumerate() {
        *p = nearest_f32(*p, v)?;
    }
    if let Some(n) = &mut out.normals {
        n.iter_mut().for_each(|x| *x = x.as_vec3().as_dvec3());
    }
    Ok(out)
}

/// The repair of [`snap_to_f32`]: `out` is `mesh` rounded to float32 and `check` its
/// exact check; problem vertices move to nearby float32 lattice points.
fn repair(mesh: &Mesh, mut out: Mesh, mut check: MeshCheck) -> SolidF32 {
    let mut snap = SnapStats::default();
    if check.intersecting_pairs > 0 || check.degenerate_faces > 0 {
        let base = out.positions.clone();
        let mut moved = vec![false; base.len()];
        let vf = vertex_faces(&out);
        // every vertex stays within MAX_STEPS of `base`: a box margin covering twice that
        // keeps one tree valid for the whole repair
        let max_abs = base
            .iter()
            .fold(0.0f64, |m, p| m.max(p.abs().max_element()));
        let margin = 4.0 * (step_f32(max_abs, MAX_STEPS) - max_abs) + f64::MIN_POSITIVE;
        let tree = FaceTree::new(&out, (0..out.triangles.len() as u32).collect(), margin);
        for round in 0..MAX_ROUNDS {
            let problems = problem_vertices(&out);
            if problems.is_empty() {
                break;
            }
            if round == 0 {
                snap.problem_vertices = problems.len();
            }
            snap.rounds = round + 1;
            for &v in &problems {
                let (orig, b) = (mesh.positions[v as usize], base[v as usize]);
                let best = best_position(&out, mesh, &vf, &tree, v as usize, orig, b);
                if best != out.positions[v as usize] {
                    out.positions[v as usize] = best;
                    moved[v as usize] = true;
                }
            }
        }
        snap.vertices_moved = moved.iter().filter(|&&m| m).count();
        check = check_mesh(&out);
    }
    snap.max_displacement = out
        .positions
        .iter()
        .zip(&mesh.positions)
        .map(|(a, b)| a.distance(*b))
        .fold(0.0, f64::max);
    SolidF32 {
        mesh: out,
        check,
        snap,
    }
}

/// The vertices of degenerate faces and of intersecting face pairs, ascending.
fn problem_vertices(mesh: &Mesh) -> Vec<u32> {
    let (pairs, degenerate) = intersecting_face_pairs(mesh);
    let faces = degenerate
        .iter()
        .copied()
        .chain(pairs.iter().flat_map(|&(a, b)| [a, b]));
    let mut v: Vec<u32> = faces.flat_map(|f| mesh.triangles[f as usize]).collect();
    v.sort_unstable();
    v.dedup();
    v
}

/// Vertex → incident faces.
fn vertex_faces(mesh: &Mesh) -> Vec<Vec<u32>> {
    let mut vf = vec![Vec::new(); mesh.positions.len()];
    for (f, t) in mesh.triangles.iter().enumerate() {
        for &v in t {
            vf[v as usize].push(f as u32);
        }
    }
    vf
}

/// Degenerate faces around `v`, faces around `v` turned against their float64 normal
/// (`original` holds the float64 positions), plus intersecting pairs between a face around
/// `v` and any other face, with `v` at `at` and every other vertex where it is.
fn local_problems(
    mesh: &Mesh,
    original: &[DVec3],
    vf: &[Vec<u32>],
    tree: &FaceTree,
    v: usize,
    at: DVec3,
) -> usize {
    let corners = |f: u32| {
        mesh.triangles[f as usize].map(|u| {
            if u as usize == v {
                at
            } else {
                mesh.positions[u as usize]
            }
        })
    };
    let mut bad = 0;
    for &f in &vf[v] {
        let p = corners(f);
        if is_degenerate(p) {
            bad += 1;
            continue;
        }
        let o = mesh.triangles[f as usize].map(|u| original[u as usize]);
        if (p[1] - p[0])
            .cross(p[2] - p[0])
            .dot((o[1] - o[0]).cross(o[2] - o[0]))
            <= 0.0
        {
            bad += 1;
        }
        let (lo, hi) = (p[0].min(p[1]).min(p[2]), p[0].max(p[1]).max(p[2]));
        tree.query(lo, hi, |g| {
            if g == f {
                return;
            }
            let q = corners(g);
            let (tf, tg) = (mesh.triangles[f as usize], mesh.triangles[g as usize]);
            if !is_degenerate(q) && triangles_intersect(tf, p, tg, q) {
                bad += 1;
            }
        });
    }
    bad
}

/// The float32 lattice point within [`MAX_STEPS`] of `base` (per axis) with the fewest
/// local problems, the closest to `original` among those.
fn best_position(
    mesh: &Mesh,
    original_mesh: &Mesh,
    vf: &[Vec<u32>],
    tree: &FaceTree,
    v: usize,
    original: DVec3,
    base: DVec3,
) -> DVec3 {
    let current = mesh.positions[v];
    let mut best = (
        local_problems(mesh, &original_mesh.positions, vf, tree, v, current),
        current,
    );
    if best.0 == 0 {
        return current;
    }
    let axis = |a: usize| -> Vec<f64> {
        (-MAX_STEPS..=MAX_STEPS)
            .map(|s| step_f32(base[a], s))
            .collect()
    };
    let (xs, ys, zs) = (axis(0), axis(1), axis(2));
    let mut candidates: Vec<DVec3> = Vec::with_capacity(xs.len() * ys.len() * zs.len());
    for &x in &xs {
        for &y in &ys {
            for &z in &zs {
                candidates.push(DVec3::new(x, y, z));
            }
        }
    }
    candidates.sort_by(|a, b| {
        a.distance_squared(original)
            .total_cmp(&b.distance_squared(original))
    });
    for c in candidates {
        if c == current {
            continue;
        }
        let bad = local_problems(mesh, &original_mesh.positions, vf, tree, v, c);
        if bad < best.0 {
            best = (bad, c);
            if bad == 0 {
                break;
            }
        }
    }
    best.1
}

/// [`snap_to_f32`] as the embedding API's float32 mesh, with its exact check.
pub fn solid_f32(mesh: &Mesh) -> Result<(MeshF32, MeshCheck)> {
    let s = snap_to_f32(mesh)?;
    Ok((to_mesh_f32(&s.mesh), s.check))
}

/// The float32 arrays of a mesh whose coordinates are float32 values (see
/// [`snap_to_f32`]), with unit area-weighted vertex normals of those coordinates.
pub fn to_mesh_f32(mesh: &Mesh) -> MeshF32 {
    let mut acc = vec![DVec3::ZERO; mesh.positions.len()];
    for t in 0..mesh.triangles.len() {
        let n = mesh.face_cross(t);
        for &v in &mesh.triangles[t] {
            acc[v as usize] += n;
        }
    }
    MeshF32 {
        positions: mesh
            .positions
            .iter()
            .map(|p| p.as_vec3().to_array())
            .collect(),
        normals: acc
            .iter()
            .map(|n| n.normalize_or_zero().as_vec3().to_array())
            .collect(),
        indices: mesh.triangles.iter().flatten().copied().collect(),
    }
}

/// Snap, repair, check and write `mesh` (in the frame it is written in) to `path` (.obj
/// or .ply, atomically). The returned check is of exactly the written coordinates.
///
/// The file's bytes are formatted beside the check, from the rounded coordinates; in the
/// rare case that the repair then moves a vertex they are formatted again.
pub fn write_solid(path: &Path, mesh: &Mesh) -> Result<SolidF32> {
    let rounded = nearest_mesh(mesh).map_err(|e| e.in_file(path))?;
    let (check, bytes) = std::thread::scope(|scope| {
        let bytes = scope.spawn(|| crate::geometry::io::mesh_bytes(path, &rounded));
        let check = check_mesh(&rounded);
        let bytes = bytes
            .join()
            .unwrap_or_else(|e| std::panic::resume_unwind(e));
        (check, bytes)
    });
    let s = repair(mesh, rounded, check);
    let bytes = if s.snap.vertices_moved == 0 {
        bytes?
    } else {
        crate::geometry::io::mesh_bytes(path, &s.mesh)?
    };
    crate::error::write_atomic(path, &bytes)?;
    Ok(s)
}
