//! Face-orientation repair before the winding-number sign: scraped models (ShapeNet above
//! all) mix clockwise and counter-clockwise faces, and a flipped face subtracts its solid
//! angle instead of adding it.
//!
//! 1. Exact duplicate faces (same three vertices, either orientation) are reduced to one;
//!    opposite twins would cancel in the winding number and read as a hole.
//! 2. Across every manifold edge (exactly two faces), faces are made consistent (the edge
//!    is used in opposite directions); non-manifold edges do not propagate.
//! 3. Each connected patch is then turned so that its signed volume, taken about the
//!    patch's own centroid (translation-invariant for open patches), is positive.
use super::Mesh;
use glam::DVec3;
use std::collections::HashMap;

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct OrientReport {
    pub duplicates_removed: usize,
    pub faces_flipped: usize,
    pub patches: usize,
}

pub fn orient_consistently(mesh: &mut Mesh) -> OrientReport {
    let mut report = OrientReport::default();
    let mut seen: HashMap<[u32; 3], ()> = HashMap::with_capacity(mesh.triangles.len());
    let before = mesh.triangles.len();
    mesh.triangles.retain(|t| {
        let mut key = *t;
        key.sort_unstable();
        seen.insert(key, ()).is_none()
    });
    report.duplicates_removed = before - mesh.triangles.len();

    let nf = mesh.triangles.len();
    let mut edges: HashMap<(u32, u32), Vec<u32>> = HashMap::with_capacity(nf * 3 / 2);
    for (f, t) in mesh.triangles.iter().enumerate() {
        for e in 0..3 {
            let (a, b) = (t[e], t[(e + 1) % 3]);
            edges
                .entry((a.min(b), a.max(b)))
                .or_default()
                .push(f as u32);
        }
    }
    let uses_forward =
        |t: &[u32; 3], a: u32, b: u32| (0..3).any(|e| t[e] == a && t[(e + 1) % 3] == b);
    let mut flip = vec![false; nf];
    let mut visited = vec![false; nf];
    let mut queue = Vec::new();
    for seed in 0..nf {
        if visited[seed] {
            continue;
        }
        report.patches += 1;
        visited[seed] = true;
        queue.clear();
        queue.push(seed);
        let mut head = 0;
        while head < queue.len() {
            let f = queue[head];
            head += 1;
            let t = mesh.triangles[f];
            for e in 0..3 {
                let (a, b) = (t[e], t[(e + 1) % 3]);
                let faces = &edges[&(a.min(b), a.max(b))];
                if faces.len() != 2 {
                    continue;
                }
                let g = if faces[0] as usize == f {
                    faces[1]
                } else {
                    faces[0]
                } as usize;
                if visited[g] {
                    continue;
                }
                // f as oriented uses a->b iff flip[f] is false; g must use it the other way
                let f_forward = !flip[f];
                let g_forward = uses_forward(&mesh.triangles[g], a, b);
                flip[g] = g_forward == f_forward;
                visited[g] = true;
                queue.push(g);
            }
        }
        // orient the whole patch by its volume about its own centroid
        let oriented = |f: usize| {
            let mut t = mesh.triangles[f];
            if flip[f] {
                t.swap(1, 2);
            }
            t.map(|v| mesh.positions[v as usize])
        };
        let centroid = queue
            .iter()
            .map(|&f| oriented(f).iter().copied().sum::<DVec3>())
            .sum::<DVec3>()
            / (3 * queue.len()) as f64;
        let volume: f64 = queue
            .iter()
            .map(|&f| {
                let [a, b, c] = oriented(f).map(|p| p - centroid);
                a.dot(b.cross(c))
            })
            .sum();
        if volume < 0.0 {
            for &f in &queue {
                flip[f] = !flip[f];
            }
        }
    }
    for (t, &fl) in mesh.triangles.iter_mut().zip(&flip) {
        if fl {
            t.swap(1, 2);
            report.faces_flipped += 1;
        }
    }
    report
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::primitives::{cuboid, ellipsoid};
    use crate::geometry::Rng;

    #[test]
    fn random_flips_and_twins_are_repaired() {
        let mut good = ellipsoid(DVec3::ZERO, DVec3::new(1.0, 0.7, 0.5), 10, 16);
        let mut inside_out = cuboid(DVec3::new(2.0, 0.0, 0.0), DVec3::splat(0.3));
        crate::geometry::primitives::flip(&mut inside_out);
        good.append(&inside_out);
        let mut bad = good.clone();
        let mut rng = Rng::new(4);
        for t in &mut bad.triangles {
            if rng.bool(0.3) {
                t.swap(0, 1);
            }
        }
        let twin = bad.triangles[5];
        bad.triangles.push([twin[0], twin[2], twin[1]]);
        let r = orient_consistently(&mut bad);
        assert_eq!(r.duplicates_removed, 1);
        assert_eq!(r.patches, 2);
        let mut expected = good.clone();
        crate::geometry::primitives::flip(&mut expected); // undo the flip of the cube only
        let cube_start = good.num_triangles() - 12;
        for (f, t) in bad.triangles.iter().enumerate() {
            let want = if f >= cube_start {
                expected.triangles[f]
            } else {
                good.triangles[f]
            };
            let rot = |t: [u32; 3]| {
                (0..3)
                    .map(|i| [t[i], t[(i + 1) % 3], t[(i + 2) % 3]])
                    .collect::<Vec<_>>()
            };
            assert!(rot(want).contains(t), "face {f}: {t:?} vs {want:?}");
        }
        assert!(bad.signed_volume() > 0.0);
    }
}
