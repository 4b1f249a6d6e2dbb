//! Partial shapes for shape completion: a mesh clipped by an axis-aligned plane, or with
//! one octant of space removed. The cut is left open (no cap), as a scan or a broken part
//! would be; vertices made on a cut edge are shared by both triangles of that edge, so the
//! only boundary is the cut.
use std::collections::HashMap;

use super::Mesh;
use glam::DVec3;

/// The part of `mesh` on one side of the plane `p[axis] = value`: above it (`keep_above`)
/// or below. Triangles that cross the plane are clipped to it.
pub fn clip_by_plane(mesh: &Mesh, axis: usize, value: f64, keep_above: bool) -> Mesh {
    let side = |p: DVec3| {
        if keep_above {
            p[axis] - value
        } else {
            value - p[axis]
        }
    };
    let mut positions = mesh.positions.clone();
    let mut cut_vertex: HashMap<(u32, u32), u32> = HashMap::new();
    let mut triangles = Vec::new();
    for t in &mesh.triangles {
        let d = t.map(|v| side(mesh.positions[v as usize]));
        if d.iter().all(|&x| x >= 0.0) {
            triangles.push(*t);
            continue;
        }
        if d.iter().all(|&x| x < 0.0) {
            continue;
        }
        // walk the triangle's edges, keeping inside corners and adding crossings
        let mut poly: Vec<u32> = Vec::with_capacity(4);
        for e in 0..3 {
            let (a, b) = (t[e], t[(e + 1) % 3]);
            let (da, db) = (d[e], d[(e + 1) % 3]);
            if da >= 0.0 {
                poly.push(a);
            }
            if (da >= 0.0) != (db >= 0.0) {
                let key = (a.min(b), a.max(b));
                let v = *cut_vertex.entry(key).or_insert_with(|| {
                    // computed from the edge's canonical order: the same point for both faces
                    let (p, q) = (positions[key.0 as usize], positions[key.1 as usize]);
                    let (dp, dq) = (side(p), side(q));
                    positions.push(p + (q - p) * (dp / (dp - dq)));
                    (positions.len() - 1) as u32
                });
                poly.push(v);
            }
        }
        for i in 1..poly.len().saturating_sub(1) {
            triangles.push([poly[0], poly[i], poly[i + 1]]);
        }
    }
    let mut out = Mesh::new(positions, triangles);
    out.remove_unused_vertices();
    out
}

/// The edges of `mesh` that only one face uses (an open mesh's holes and cuts), sorted.
pub fn boundary_edges(mesh: &Mesh) -> Vec<[u32; 2]> {
    let mut count: HashMap<[u32; 2], u32> = HashMap::new();
    for t in &mesh.triangles {
        for e in 0..3 {
            let (a, b) = (t[e], t[(e + 1) % 3]);
            *count.entry([a.min(b), a.max(b)]).or_default() += 1;
        }
    }
    let mut out: Vec<[u32; 2]> = count
        .into_iter()
        .filter(|&(_, c)| c == 1)
        .map(|(e, _)| e)
        .collect();
    out.sort_unstable();
    out
}

/// `mesh` without the triangles whose centroid lies in the octant `signs` (true: the
/// positive side of that axis) around `centre`.
pub fn remove_octant(mesh: &Mesh, centre: DVec3, signs: [bool; 3]) -> Mesh {
    let triangles = mesh
        .triangles
        .iter()
        .filter(|t| {
            let c = t
                .iter()
                .fold(DVec3::ZERO, |s, &v| s + mesh.positions[v as usize])
                / 3.0;
            !(0..3).all(|a| (c[a] > centre[a]) == signs[a])
        })
        .copied()
        .collect();
    let mut out = Mesh::new(mesh.positions.clone(), triangles);
    out.remove_unused_vertices();
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cube() -> Mesh {
        crate::geometry::primitives::cuboid(DVec3::ZERO, DVec3::ONE)
    }

    #[test]
    fn a_plane_cut_keeps_one_side_and_shares_the_cut_vertices() {
        let half = clip_by_plane(&cube(), 1, 0.0, true);
        let (lo, hi) = half.bounds().unwrap();
        assert_eq!((lo.y, hi.y), (0.0, 1.0));
        // area: the top (4) and half of each of the four sides (4 × 2)
        assert!((half.surface_area() - 12.0).abs() < 1e-9);
        // the only boundary is the cut's square loop, each edge used once
        let open = boundary_edges(&half);
        assert!(!open.is_empty());
        for [a, b] in open {
            assert_eq!(half.positions[a as usize].y, 0.0);
            assert_eq!(half.positions[b as usize].y, 0.0);
        }
    }

    #[test]
    fn an_octant_removal_drops_its_faces() {
        let c = cube();
        let cut = remove_octant(&c, DVec3::ZERO, [true, true, true]);
        assert!(cut.triangles.len() < c.triangles.len());
    }
}
