//! A bounding-volume hierarchy over a mesh's triangles: closest-point queries (unsigned
//! distance) and, per node, the moments the fast winding number needs (see `winding`).
//!
//! Built top-down by a median split of triangle centroids on the longest axis; leaves hold
//! at most `LEAF_SIZE` triangles. Nodes are stored flat, children after their parent.
use super::Mesh;
use glam::{DMat3, DVec3};

/// Triangles per leaf. Measured on teddy_vhacd subdivided (9.7k faces) at 64^3: leaves of
/// 8 beat 2, 4 and 16 by about 10 % on distance + winding.
pub const LEAF_SIZE: usize = 8;

#[derive(Clone, Debug)]
pub struct Node {
    pub lo: DVec3,
    pub hi: DVec3,
    /// Interior node: index of the first child (the second is `right`); leaf: usize::MAX.
    pub left: usize,
    pub right: usize,
    /// Range into `Bvh::order` of the triangles below this node.
    pub start: usize,
    pub end: usize,
    /// Sum over the node's triangles of area x unit normal (half the cross product): the
    /// first-order (dipole) moment of the winding-number far field.
    pub area_normal: DVec3,
    /// Area-weighted centroid of the node's triangles (the expansion centre).
    pub centroid: DVec3,
    /// Largest distance from `centroid` to a vertex of the node's triangles.
    pub radius: f64,
    /// Second-order moment sum_t area_t (c_t - centroid) n_t^T (c_t: triangle centroid,
    /// exact for the triangle's first moment), for the quadrupole far-field term.
    pub second_moment: DMat3,
}

impl Node {
    pub fn is_leaf(&self) -> bool {
        self.left == usize::MAX
    }
    /// Squared distance from `p` to the node's box (0 inside).
    pub fn box_dist2(&self, p: DVec3) -> f64 {
        let d = (self.lo - p).max(p - self.hi).max(DVec3::ZERO);
        d.length_squared()
    }
}

pub struct Bvh {
    /// Triangle corner positions, in `order`: tri(i) = tris[i] is the triangle order[i].
    pub tris: Vec<[DVec3; 3]>,
    /// Original triangle index of each entry of `tris`.
    pub order: Vec<u32>,
    pub nodes: Vec<Node>,
}

/// Closest point on triangle (a, b, c) to p (Ericson, Real-Time Collision Detection 5.1.5:
/// Voronoi regions of vertices, edges, face).
pub fn closest_point_on_triangle(p: DVec3, a: DVec3, b: DVec3, c: DVec3) -> DVec3 {
    let ab = b - a;
    let ac = c - a;
    let ap = p - a;
    let d1 = ab.dot(ap);
    let d2 = ac.dot(ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return a;
    }
    let bp = p - b;
    let d3 = ab.dot(bp);
    let d4 = ac.dot(bp);
    if d3 >= 0.0 && d4 <= d3 {
        return b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return a + ab * v;
    }
    let cp = p - c;
    let d5 = ab.dot(cp);
    let d6 = ac.dot(cp);
    if d6 >= 0.0 && d5 <= d6 {
        return c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return a + ac * w;
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return b + (c - b) * w;
    }
    let denom = va + vb + vc;
    if !(denom.abs() > 0.0) {
        // degenerate (zero-area) triangle: nearest of its three edges
        let on_edge = |s: DVec3, e: DVec3| {
            let d = e - s;
            let len2 = d.length_squared();
            let t = if len2 > 0.0 {
                ((p - s).dot(d) / len2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            s + d * t
        };
        let cands = [on_edge(a, b), on_edge(b, c), on_edge(c, a)];
        return cands
            .into_iter()
            .min_by(|x, y| {
                (*x - p)
                    .length_squared()
                    .total_cmp(&(*y - p).length_squared())
            })
            .unwrap_or(a);
    }
    let v = vb / denom;
    let w = vc / denom;
    a + ab * v + ac * w
}

impl Bvh {
    pub fn new(mesh: &Mesh) -> Bvh {
        Self::with_leaf_size(mesh, LEAF_SIZE)
    }

    pub fn with_leaf_size(mesh: &Mesh, leaf_size: usize) -> Bvh {
        let leaf_size = leaf_size.max(1);
        let n = mesh.triangles.len();
        let mut order: Vec<u32> = (0..n as u32).collect();
        let centroids: Vec<DVec3> = (0..n)
            .map(|t| {
                let [a, b, c] = mesh.triangle(t);
                (a + b + c) / 3.0
            })
            .collect();
        let mut nodes = Vec::with_capacity(2 * n / LEAF_SIZE + 2);
        if n > 0 {
            build(mesh, &centroids, &mut order, 0, n, leaf_size, &mut nodes);
        }
        let tris = order.iter().map(|&t| mesh.triangle(t as usize)).collect();
        Bvh { tris, order, nodes }
    }

    /// The closest surface point to `p` within `max_dist` (exclusive): (squared distance,
    /// point, original triangle index), or None if no triangle is that close.
    pub fn closest(&self, p: DVec3, max_dist: f64) -> Option<(f64, DVec3, u32)> {
        if self.nodes.is_empty() {
            return None;
        }
        let mut best_d2 = if max_dist.is_finite() {
            max_dist * max_dist
        } else {
            f64::INFINITY
        };
        let mut best: Option<(DVec3, usize)> = None;
        let mut stack: Vec<(usize, f64)> = Vec::with_capacity(64);
        let root_d2 = self.nodes[0].box_dist2(p);
        if root_d2 < best_d2 {
            stack.push((0, root_d2));
        }
        while let Some((ni, d2)) = stack.pop() {
            if d2 >= best_d2 {
                continue;
            }
            let node = &self.nodes[ni];
            if node.is_leaf() {
                for i in node.start..node.end {
                    let [a, b, c] = self.tris[i];
                    let q = closest_point_on_triangle(p, a, b, c);
                    let dq = (q - p).length_squared();
                    if dq < best_d2 {
                        best_d2 = dq;
                        best = Some((q, i));
                    }
                }
            } else {
                let (l, r) = (node.left, node.right);
                let dl = self.nodes[l].box_dist2(p);
                let dr = self.nodes[r].box_dist2(p);
                // push the farther child first so the nearer one is searched first
                let (near, dn, far, df) = if dl <= dr {
                    (l, dl, r, dr)
                } else {
                    (r, dr, l, dl)
                };
                if df < best_d2 {
                    stack.push((far, df));
                }
                if dn < best_d2 {
                    stack.push((near, dn));
                }
            }
        }
        best.map(|(q, i)| (best_d2, q, self.order[i]))
    }

    /// Unsigned distance to the surface, capped at `max_dist` (returned when nothing is
    /// closer).
    pub fn distance(&self, p: DVec3, max_dist: f64) -> f64 {
        self.closest(p, max_dist)
            .map_or(max_dist, |(d2, _, _)| d2.sqrt())
    }
}

fn build(
    mesh: &Mesh,
    centroids: &[DVec3],
    order: &mut [u32],
    start: usize,
    end: usize,
    leaf_size: usize,
    nodes: &mut Vec<Node>,
) -> usize {
    let idx = nodes.len();
    let (mut lo, mut hi) = (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY));
    let (mut clo, mut chi) = (lo, hi);
    let mut area_normal = DVec3::ZERO;
    let mut weighted = DVec3::ZERO;
    let mut area_sum = 0.0;
    for &t in &order[start..end] {
        let [a, b, c] = mesh.triangle(t as usize);
        lo = lo.min(a).min(b).min(c);
        hi = hi.max(a).max(b).max(c);
        let cen = centroids[t as usize];
        clo = clo.min(cen);
        chi = chi.max(cen);
        let an = (b - a).cross(c - a) * 0.5;
        let area = an.length();
        area_normal += an;
        weighted += cen * area;
        area_sum += area;
    }
    let centroid = if area_sum > 0.0 {
        weighted / area_sum
    } else {
        (lo + hi) * 0.5
    };
    let mut radius: f64 = 0.0;
    let mut second_moment = DMat3::ZERO;
    for &t in &order[start..end] {
        let [a, b, c] = mesh.triangle(t as usize);
        for v in [a, b, c] {
            radius = radius.max((v - centroid).length());
        }
        let an = (b - a).cross(c - a) * 0.5;
        let d = centroids[t as usize] - centroid;
        // outer product d an^T, column-major: column j = d * an[j]
        second_moment += DMat3::from_cols(d * an.x, d * an.y, d * an.z);
    }
    nodes.push(Node {
        lo,
        hi,
        left: usize::MAX,
        right: usize::MAX,
        start,
        end,
        area_normal,
        centroid,
        radius,
        second_moment,
    });
    if end - start <= leaf_size {
        return idx;
    }
    let ext = chi - clo;
    let axis = if ext.x >= ext.y && ext.x >= ext.z {
        0
    } else if ext.y >= ext.z {
        1
    } else {
        2
    };
    let mid = (start + end) / 2;
    order[start..end].select_nth_unstable_by(mid - start, |&a, &b| {
        centroids[a as usize][axis].total_cmp(&centroids[b as usize][axis])
    });
    let left = build(mesh, centroids, order, start, mid, leaf_size, nodes);
    let right = build(mesh, centroids, order, mid, end, leaf_size, nodes);
    nodes[idx].left = left;
    nodes[idx].right = right;
    idx
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Rng;

    #[test]
    fn closest_matches_brute_force() {
        let mesh =
            crate::geometry::primitives::ellipsoid(DVec3::ZERO, DVec3::new(1.0, 0.5, 0.3), 12, 20);
        let bvh = Bvh::new(&mesh);
        let mut rng = Rng::new(5);
        for _ in 0..300 {
            let p = DVec3::new(
                rng.range(-2.0, 2.0),
                rng.range(-2.0, 2.0),
                rng.range(-2.0, 2.0),
            );
            let brute = (0..mesh.num_triangles())
                .map(|t| {
                    let [a, b, c] = mesh.triangle(t);
                    (closest_point_on_triangle(p, a, b, c) - p).length_squared()
                })
                .fold(f64::INFINITY, f64::min);
            let (d2, _, _) = bvh.closest(p, f64::INFINITY).unwrap();
            assert!((d2 - brute).abs() < 1e-12, "{d2} vs {brute}");
            let capped = bvh.distance(p, 0.1);
            assert!((capped - brute.sqrt().min(0.1)).abs() < 1e-9);
        }
    }
}
