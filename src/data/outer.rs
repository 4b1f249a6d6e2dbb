//! Keep only surface samples on the outer surface of a union of closed parts (ShapeNet
//! style): faces of a part buried inside another part, and back-to-back walls where parts
//! touch, are not on the solid's boundary, and their samples would put PoNQ points and
//! active cells inside the solid.
//!
//! A sample s (unit normal n) is dropped when s + eps n lies inside a closed connected
//! component other than its own (winding number of that component > 0.5). Only closed
//! components (every edge used by exactly two of its faces) act as occluders, so open
//! pieces never hide anything and a sample is only dropped when provably covered. The
//! sample's own component is not tested (a component that intersects itself keeps its
//! buried faces: a known limit).
//!
//! Cost: per occluder, one distance query per face inside its box tells whether its
//! surface passes near the face. Faces it does not cut, joined by shared edges, form
//! patches that are wholly inside or outside it: one winding number per patch (none if the
//! patch leaves the box). Cut faces are split recursively (see `classify`) so that only
//! samples right next to the cut get their own winding number.
use crate::geometry::bvh::Bvh;
use crate::geometry::sample::SurfaceSamples;
use crate::geometry::union_find::find_root as find;
use crate::geometry::winding::winding_fast;
use crate::geometry::Mesh;
use glam::DVec3;
use std::collections::HashMap;

/// Probe offset in front of a sample, in the [-1, 1] frame: far below any cell, far above
/// rounding.
const PROBE_OFFSET: f64 = 1e-5;
/// Only ~0 against >= 1 must be told apart, so a coarse far field is enough.
const PROBE_BETA: f64 = 1.5;

#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct OuterStats {
    pub components: usize,
    pub closed_components: usize,
    pub removed: usize,
    /// Winding numbers spent on patches of faces no other part cuts.
    pub patch_probes: usize,
    /// Samples that needed their own winding number (next to where another part cuts
    /// their face).
    pub per_sample_probes: usize,
}

struct Occluder {
    bvh: Bvh,
    /// The part's triangles in its own order (as `Bvh::closest` reports them).
    tris: Vec<[DVec3; 3]>,
    lo: DVec3,
    hi: DVec3,
}

/// Inside test of a point near a closed, outward part: when the closest surface point lies
/// inside a face (not on an edge or a vertex), the side of that face's plane decides
/// exactly; otherwise (and on the surface) the winding number does.
fn inside_closed(occ: &Occluder, p: DVec3) -> bool {
    if let Some((d2, q, t)) = occ.bvh.closest(p, f64::INFINITY) {
        let [a, b, c] = occ.tris[t as usize];
        let n = (b - a).cross(c - a);
        let area2 = n.length_squared();
        if d2 > 0.0 && area2 > 0.0 {
            // barycentric coordinates of q: sub-triangle areas over the whole
            let l = [
                (b - q).cross(c - q),
                (c - q).cross(a - q),
                (a - q).cross(b - q),
            ]
            .map(|x| x.dot(n) / area2);
            if l.iter().all(|&x| x > 1e-6) {
                return (p - q).dot(n) < 0.0;
            }
        }
    }
    winding_fast(&occ.bvh, p, PROBE_BETA) > 0.5
}

/// Decide for the samples `idx` of the (sub-)triangle `tri` whether they are inside the
/// occluder. A piece whose circumscribed ball misses the occluder's surface is wholly
/// inside or outside it: one winding number decides. Otherwise split the piece into its
/// four midpoint children, down to a few samples, which get one winding number each; so
/// the probes follow the curve where the occluder cuts the face, not the face's area.
#[allow(clippy::too_many_arguments)]
fn classify(
    occ: &Occluder,
    tri: [DVec3; 3],
    normal: DVec3,
    idx: &mut [u32],
    depth: usize,
    samples: &SurfaceSamples,
    keep: &mut [bool],
    stats: &mut OuterStats,
) {
    if idx.is_empty() {
        return;
    }
    let [a, b, c] = tri;
    let centroid = (a + b + c) / 3.0;
    let radius = [a, b, c]
        .iter()
        .map(|v| (*v - centroid).length())
        .fold(0.0, f64::max);
    let margin = radius + 2.0 * PROBE_OFFSET;
    if occ.bvh.distance(centroid, margin) >= margin {
        // near the occluder (the parent piece was cut), where the closest-point test is
        // cheaper than a winding number
        if inside_closed(occ, centroid + normal * PROBE_OFFSET) {
            for &i in idx.iter() {
                keep[i as usize] = false;
            }
        }
        return;
    }
    if idx.len() <= 1 || depth >= 16 {
        for &i in idx.iter() {
            let i = i as usize;
            stats.per_sample_probes += 1;
            let p = samples.points[i] + samples.normals[i] * PROBE_OFFSET;
            if inside_closed(occ, p) {
                keep[i] = false;
            }
        }
        return;
    }
    // barycentric coordinates pick the midpoint child of each sample
    let (e0, e1) = (b - a, c - a);
    let (d00, d01, d11) = (e0.dot(e0), e0.dot(e1), e1.dot(e1));
    let denom = d00 * d11 - d01 * d01;
    let child_of = |p: DVec3| -> usize {
        let e2 = p - a;
        let (d20, d21) = (e2.dot(e0), e2.dot(e1));
        let v = (d11 * d20 - d01 * d21) / denom;
        let w = (d00 * d21 - d01 * d20) / denom;
        let u = 1.0 - v - w;
        if u > 0.5 {
            0
        } else if v > 0.5 {
            1
        } else if w > 0.5 {
            2
        } else {
            3
        }
    };
    idx.sort_by_key(|&i| child_of(samples.points[i as usize]));
    let (ab, bc, ca) = ((a + b) * 0.5, (b + c) * 0.5, (c + a) * 0.5);
    let children = [[a, ab, ca], [ab, b, bc], [ca, bc, c], [ab, bc, ca]];
    let mut start = 0;
    for (k, child) in children.iter().enumerate() {
        let end = start
            + idx[start..]
                .iter()
                .take_while(|&&i| child_of(samples.points[i as usize]) == k)
                .count();
        classify(
            occ,
            *child,
            normal,
            &mut idx[start..end],
            depth + 1,
            samples,
            keep,
            stats,
        );
        start = end;
    }
}

/// Which samples are on the outer surface (`keep[i]`), and what it took.
pub fn outer_surface_mask(mesh: &Mesh, samples: &SurfaceSamples) -> (Vec<bool>, OuterStats) {
    let mut stats = OuterStats::default();
    let nv = mesh.positions.len();
    let mut parent: Vec<u32> = (0..nv as u32).collect();
    for t in &mesh.triangles {
        let a = find(&mut parent, t[0]);
        for &v in &t[1..] {
            let b = find(&mut parent, v);
            parent[b as usize] = a;
        }
    }
    // component id per face
    let mut comp_of_root: HashMap<u32, usize> = HashMap::new();
    let face_comp: Vec<usize> = mesh
        .triangles
        .iter()
        .map(|t| {
            let r = find(&mut parent, t[0]);
            let next = comp_of_root.len();
            *comp_of_root.entry(r).or_insert(next)
        })
        .collect();
    let nc = comp_of_root.len();
    stats.components = nc;
    let mut faces_of: Vec<Vec<u32>> = vec![Vec::new(); nc];
    for (f, &c) in face_comp.iter().enumerate() {
        faces_of[c].push(f as u32);
    }
    let mut keep = vec![true; samples.points.len()];
    if nc < 2 {
        return (keep, stats);
    }
    // closed components become occluders
    let occluders: Vec<Option<Occluder>> = faces_of
        .iter()
        .map(|faces| {
            let mut edges: HashMap<(u32, u32), i32> = HashMap::with_capacity(faces.len() * 2);
            for &f in faces {
                let t = mesh.triangles[f as usize];
                for e in 0..3 {
                    let (a, b) = (t[e], t[(e + 1) % 3]);
                    *edges.entry((a.min(b), a.max(b))).or_insert(0) += 1;
                }
            }
            if faces.len() < 4 || edges.values().any(|&n| n != 2) {
                return None;
            }
            let part = Mesh::new(
                mesh.positions.clone(),
                faces.iter().map(|&f| mesh.triangles[f as usize]).collect(),
            );
            let bvh = Bvh::new(&part);
            let root = &bvh.nodes[0];
            let (lo, hi) = (root.lo, root.hi);
            let tris = (0..part.num_triangles())
                .map(|t| part.triangle(t))
                .collect();
            Some(Occluder { bvh, tris, lo, hi })
        })
        .collect();
    stats.closed_components = occluders.iter().filter(|o| o.is_some()).count();
    // samples grouped by face
    let nf = mesh.triangles.len();
    let mut samples_of: Vec<Vec<u32>> = vec![Vec::new(); nf];
    for (i, &f) in samples.faces.iter().enumerate() {
        samples_of[f as usize].push(i as u32);
    }
    // neighbours across manifold edges
    let mut edge_faces: HashMap<(u32, u32), Vec<u32>> = HashMap::with_capacity(nf * 3 / 2);
    for (f, t) in mesh.triangles.iter().enumerate() {
        for e in 0..3 {
            let (a, b) = (t[e], t[(e + 1) % 3]);
            edge_faces
                .entry((a.min(b), a.max(b)))
                .or_default()
                .push(f as u32);
        }
    }
    let mut adjacent: Vec<Vec<u32>> = vec![Vec::new(); nf];
    for faces in edge_faces.values() {
        if let [f, g] = faces[..] {
            adjacent[f as usize].push(g);
            adjacent[g as usize].push(f);
        }
    }
    const OUTSIDE_BOX: u8 = 1; // outside the occluder's box: outside it
    const UNCUT: u8 = 2; // circumscribed ball misses the occluder's surface
    const CUT: u8 = 3;
    const SKIP: u8 = 4; // the occluder's own faces
    let mut state = vec![0u8; nf];
    let mut visited = vec![false; nf];
    let mut patch: Vec<usize> = Vec::new();
    for (d, occ) in occluders.iter().enumerate() {
        let Some(occ) = occ else { continue };
        for f in 0..nf {
            state[f] = if face_comp[f] == d {
                SKIP
            } else {
                let [a, b, c] = mesh.triangle(f);
                let (tlo, thi) = (a.min(b).min(c), a.max(b).max(c));
                if tlo.cmpgt(occ.hi + PROBE_OFFSET).any() || thi.cmplt(occ.lo - PROBE_OFFSET).any()
                {
                    OUTSIDE_BOX
                } else {
                    let centroid = (a + b + c) / 3.0;
                    let radius = [a, b, c]
                        .iter()
                        .map(|v| (*v - centroid).length())
                        .fold(0.0, f64::max);
                    let margin = radius + 2.0 * PROBE_OFFSET;
                    if occ.bvh.distance(centroid, margin) >= margin {
                        UNCUT
                    } else {
                        CUT
                    }
                }
            };
        }
        // patches of uncut faces joined by shared edges are wholly inside or outside: one
        // winding number each, none when the patch reaches outside the box
        visited.iter_mut().for_each(|v| *v = false);
        for seed in 0..nf {
            if visited[seed] || !(state[seed] == UNCUT || state[seed] == OUTSIDE_BOX) {
                continue;
            }
            visited[seed] = true;
            patch.clear();
            patch.push(seed);
            let mut head = 0;
            let mut reaches_out = false;
            while head < patch.len() {
                let f = patch[head];
                head += 1;
                reaches_out |= state[f] == OUTSIDE_BOX;
                for &g in &adjacent[f] {
                    let g = g as usize;
                    if !visited[g] && (state[g] == UNCUT || state[g] == OUTSIDE_BOX) {
                        visited[g] = true;
                        patch.push(g);
                    }
                }
            }
            if reaches_out
                || patch
                    .iter()
                    .all(|&f| samples_of[f].iter().all(|&i| !keep[i as usize]))
            {
                continue;
            }
            let [a, b, c] = mesh.triangle(patch[0]);
            let probe = (a + b + c) / 3.0 + (b - a).cross(c - a).normalize_or_zero() * PROBE_OFFSET;
            stats.patch_probes += 1;
            if winding_fast(&occ.bvh, probe, PROBE_BETA) > 0.5 {
                for &f in &patch {
                    for &i in &samples_of[f] {
                        keep[i as usize] = false;
                    }
                }
            }
        }
        for f in 0..nf {
            if state[f] != CUT {
                continue;
            }
            let mut live: Vec<u32> = samples_of[f]
                .iter()
                .copied()
                .filter(|&i| keep[i as usize])
                .collect();
            if live.is_empty() {
                continue;
            }
            let tri = mesh.triangle(f);
            let normal = (tri[1] - tri[0]).cross(tri[2] - tri[0]).normalize_or_zero();
            classify(
                occ, tri, normal, &mut live, 0, samples, &mut keep, &mut stats,
            );
        }
    }
    stats.removed = keep.iter().filter(|k| !**k).count();
    (keep, stats)
}

/// The kept samples (see [`outer_surface_mask`]).
pub fn filter_samples(samples: &SurfaceSamples, keep: &[bool]) -> SurfaceSamples {
    let mut out = SurfaceSamples::default();
    for (i, &k) in keep.iter().enumerate() {
        if k {
            out.points.push(samples.points[i]);
            out.normals.push(samples.normals[i]);
            out.faces.push(samples.faces[i]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::primitives::cuboid;
    use crate::geometry::sample::sample_surface;
    use crate::geometry::Rng;

    #[test]
    fn buried_faces_of_overlapping_boxes_are_dropped() {
        // box A [-1,1]^3 scaled 0.5, box B shifted by 0.5 in x: the part of each box's
        // surface inside the other is buried
        let mut m = cuboid(DVec3::ZERO, DVec3::splat(0.5));
        m.append(&cuboid(DVec3::new(0.5, 0.0, 0.0), DVec3::splat(0.5)));
        let s = sample_surface(&m, 20_000, &mut Rng::new(2));
        let (keep, st) = outer_surface_mask(&m, &s);
        assert_eq!((st.components, st.closed_components), (2, 2));
        for (i, p) in s.points.iter().enumerate() {
            // the two buried faces are x = 0 (of B) and x = 0.5 (of A); points on them
            // with |y|,|z| < 0.5 are inside the other box
            let on_buried_face = ((p.x - 0.0).abs() < 1e-9 || (p.x - 0.5).abs() < 1e-9)
                && p.y.abs() < 0.5 - 1e-6
                && p.z.abs() < 0.5 - 1e-6;
            // the sides of the overlap slab (0 < x < 0.5) are outer surface of both: kept
            assert_eq!(keep[i], !on_buried_face, "sample {p}");
        }
        // 2 of 12 box faces are buried: about 1/6 of the samples
        let share = st.removed as f64 / s.points.len() as f64;
        assert!((share - 1.0 / 6.0).abs() < 0.02, "{share}");
    }
}
