//! A static 3D kd-tree for nearest-neighbour queries (Chamfer / F-score, Voronoi
//! assignments). Balanced by median splits on the widest axis and stored implicitly: the
//! node of a range is its middle element, the two halves are its children.
use glam::DVec3;

pub struct KdTree {
    /// Points in tree order.
    pts: Vec<DVec3>,
    /// Original index of each tree-order point.
    idx: Vec<u32>,
    /// Split axis of the node at each tree-order position (meaningful for interior nodes).
    axis: Vec<u8>,
}

impl KdTree {
    pub fn new(points: &[DVec3]) -> Self {
        let mut order: Vec<u32> = (0..points.len() as u32).collect();
        let mut axis = vec![0u8; points.len()];
        build(points, &mut order, &mut axis, 0);
        KdTree {
            pts: order.iter().map(|&i| points[i as usize]).collect(),
            idx: order,
            axis,
        }
    }

    pub fn len(&self) -> usize {
        self.pts.len()
    }

    pub fn is_empty(&self) -> bool {
        self.pts.is_empty()
    }

    /// The nearest point to `q`: (original index, squared distance); None when empty.
    pub fn nearest(&self, q: DVec3) -> Option<(usize, f64)> {
        if self.pts.is_empty() {
            return None;
        }
        let mut best = (usize::MAX, f64::INFINITY);
        self.search(0, self.pts.len(), q, &mut best);
        Some((self.idx[best.0] as usize, best.1))
    }

    fn search(&self, lo: usize, hi: usize, q: DVec3, best: &mut (usize, f64)) {
        if hi <= lo {
            return;
        }
        let mid = (lo + hi) / 2;
        let p = self.pts[mid];
        let d = p.distance_squared(q);
        if d < best.1 {
            *best = (mid, d);
        }
        if hi - lo == 1 {
            return;
        }
        let ax = self.axis[mid] as usize;
        let diff = q[ax] - p[ax];
        let (near, far) = if diff < 0.0 {
            ((lo, mid), (mid + 1, hi))
        } else {
            ((mid + 1, hi), (lo, mid))
        };
        self.search(near.0, near.1, q, best);
        if diff * diff < best.1 {
            self.search(far.0, far.1, q, best);
        }
    }
}

/// mean over `from` of the squared distance to its nearest point in `to`; None when either
/// side is empty. The one nearest-distance core behind every CPU Chamfer in the crate
/// (`ponq::metrics`, `eval::distance`).
pub fn mean_nearest_sq(from: &[DVec3], to: &KdTree) -> Option<f64> {
    if from.is_empty() || to.is_empty() {
        return None;
    }
    let sum: f64 = from.iter().map(|&p| to.nearest(p).unwrap().1).sum();
    Some(sum / from.len() as f64)
}

/// CD(A, B) = mean_a min_b |a−b|² + mean_b min_a |a−b|² (squared, summed both ways, no ½),
/// exact in f64 by two kd-trees; None when either set is empty (callers choose what an
/// empty set means: ∞ for a metric, NaN for an evaluation matrix).
pub fn chamfer(a: &[DVec3], b: &[DVec3]) -> Option<f64> {
    if a.is_empty() || b.is_empty() {
        return None;
    }
    let (ta, tb) = (KdTree::new(a), KdTree::new(b));
    Some(mean_nearest_sq(a, &tb)? + mean_nearest_sq(b, &ta)?)
}

fn build(points: &[DVec3], order: &mut [u32], axis: &mut [u8], _depth: usize) {
    if order.len() <= 1 {
        return;
    }
    let (mut lo, mut hi) = (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY));
    for &i in order.iter() {
        lo = lo.min(points[i as usize]);
        hi = hi.max(points[i as usize]);
    }
    let e = hi - lo;
    let ax = if e.x >= e.y && e.x >= e.z {
        0
    } else if e.y >= e.z {
        1
    } else {
        2
    };
    let mid = order.len() / 2;
    order.select_nth_unstable_by(mid, |&a, &b| {
        points[a as usize][ax].total_cmp(&points[b as usize][ax])
    });
    axis[mid] = ax as u8;
    let (l, r) = order.split_at_mut(mid);
    let (al, ar) = axis.split_at_mut(mid);
    build(points, l, al, _depth + 1);
    build(points, &mut r[1..], &mut ar[1..], _depth + 1);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Rng;
    #[test]
    fn matches_brute_force() {
        let mut rng = Rng::new(4);
        let pts: Vec<DVec3> = (0..2000)
            .map(|_| DVec3::new(rng.f64(), rng.f64(), rng.f64() * 0.1))
            .collect();
        let tree = KdTree::new(&pts);
        for _ in 0..500 {
            let q = DVec3::new(
                rng.range(-0.2, 1.2),
                rng.range(-0.2, 1.2),
                rng.range(-0.2, 0.3),
            );
            let (i, d) = tree.nearest(q).unwrap();
            let bd = pts
                .iter()
                .map(|p| p.distance_squared(q))
                .fold(f64::INFINITY, f64::min);
            assert_eq!(d, bd);
            assert_eq!(pts[i].distance_squared(q), d);
        }
        assert!(KdTree::new(&[]).nearest(DVec3::ZERO).is_none());
    }
}
