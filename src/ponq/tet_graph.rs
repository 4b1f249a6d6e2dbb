//! The tet graph shared by the min-cut (`extract`) and the manifold repair
//! (`manifold`): on-demand face costs of the Delaunay's (tet, face) records and the
//! vertex → incident tets map. A module of its own so neither of the two imports the other.
use super::predicates::delaunay::{Delaunay, FACES_OUT};
use super::qem::Quadric4;
use glam::DVec3;

/// Angle between two unit vectors, safe against rounding outside [-1, 1].
/// Angle between unit vectors, by [`fast_acos`]: the cost loop takes three per face of
/// the Delaunay (about 1.5 M per shape at 64³), and libm's acos was a quarter of it.
fn angle(a: DVec3, b: DVec3) -> f64 {
    fast_acos(a.dot(b))
}

/// acos(x) within 3e-8 rad on [-1, 1] (x clamped): Abramowitz & Stegun 4.4.46,
/// acos(x) ≈ √(1 − x)·P₇(x) on [0, 1], and acos(−x) = π − acos(x). The energy only needs
/// a few digits; the min-cut is unchanged unless two cuts tie to 1e-7.
fn fast_acos(x: f64) -> f64 {
    let x = x.clamp(-1.0, 1.0);
    let a = x.abs();
    let p = 1.570_796_305_0
        + a * (-0.214_598_801_6
            + a * (0.088_978_987_4
                + a * (-0.050_174_304_6
                    + a * (0.030_891_881_0
                        + a * (-0.017_088_125_6 + a * (0.006_670_090_1 - a * 0.001_262_491_1))))));
    let r = (1.0 - a).sqrt() * p;
    if x < 0.0 {
        std::f64::consts::PI - r
    } else {
        r
    }
}

/// E_Q of a face: Σ over the 6 ordered pairs i ≠ j of Q̂_i(v_j). Each Q_i is summed over
/// the two other vertices at once, Σ_j Q_i(v_j) = tr(A_i M_i) − 2 b_i·s_i + 2 c_i with
/// M_i = Σ_j v_j v_jᵀ and s_i = Σ_j v_j, about half the work of six evaluations.
fn face_quadric_cost(q: &[&Quadric4; 3], p: &[DVec3; 3]) -> f64 {
    let mut e = 0.0;
    for i in 0..3 {
        let (x, y) = (p[(i + 1) % 3], p[(i + 2) % 3]);
        let a = &q[i].a;
        let s = x + y;
        // M = x xᵀ + y yᵀ in the [xx, xy, xz, yy, yz, zz] layout of Sym3
        let m = [
            x.x * x.x + y.x * y.x,
            x.x * x.y + y.x * y.y,
            x.x * x.z + y.x * y.z,
            x.y * x.y + y.y * y.y,
            x.y * x.z + y.y * y.z,
            x.z * x.z + y.z * y.z,
        ];
        let trace = a[0] * m[0]
            + a[3] * m[3]
            + a[5] * m[5]
            + 2.0 * (a[1] * m[1] + a[2] * m[2] + a[4] * m[4]);
        e += trace - 2.0 * q[i].b.dot(s) + 2.0 * q[i].c;
    }
    e
}

/// Steps 4–5 on demand: the cost of a (tet, face) record, g²E_Q + (E_n/1.5)² with the
/// face normal pointing into the tet (quadric-only where a normal cancelled out). The
/// min-cut needs the faces next to free tets and the repair a few around singular
/// edges, so evaluating every face of the Delaunay up front was mostly wasted.
pub struct FaceCosts<'a> {
    del: &'a Delaunay,
    pos: &'a [DVec3],
    normals: &'a [DVec3],
    quad: &'a [Quadric4],
    g2: f64,
}

impl<'a> FaceCosts<'a> {
    /// The costs over `del` with its points' positions, normals (unit or zero) and
    /// normalized quadrics, for the grid scale g (`g2` = g²).
    pub fn new(
        del: &'a Delaunay,
        pos: &'a [DVec3],
        normals: &'a [DVec3],
        quad: &'a [Quadric4],
        g2: f64,
    ) -> Self {
        FaceCosts {
            del,
            pos,
            normals,
            quad,
            g2,
        }
    }

    /// Cost of record (t, i) and of its twin (the same face seen from the neighbour):
    /// E_Q is symmetric and the angles to the opposite normal are π − angle.
    pub fn pair(&self, t: usize, i: usize) -> (f64, f64) {
        let tv = self.del.tets[t];
        let f = FACES_OUT[i];
        let vs = [tv[f[0]], tv[f[1]], tv[f[2]]].map(|v| v as usize);
        let p = vs.map(|v| self.pos[v]);
        let e_q = face_quadric_cost(&vs.map(|v| &self.quad[v]), &p);
        let inward = -(p[1] - p[0]).cross(p[2] - p[0]).normalize_or_zero();
        let (mut w_in, mut w_out) = (self.g2 * e_q, self.g2 * e_q);
        let n = vs.map(|v| self.normals[v]);
        if n.iter().all(|&m| m != DVec3::ZERO) && inward != DVec3::ZERO {
            let e_n: f64 = n.iter().map(|&m| angle(inward, m)).sum();
            let e_n_opposite = 3.0 * std::f64::consts::PI - e_n;
            w_in += (e_n / 1.5) * (e_n / 1.5);
            w_out += (e_n_opposite / 1.5) * (e_n_opposite / 1.5);
        }
        let finite = |w: f64| if w.is_finite() { w.max(0.0) } else { 0.0 };
        (finite(w_in), finite(w_out))
    }

    /// Cost of record (t, i): the cut weight when t is outside and its neighbour across
    /// face i inside.
    #[inline]
    pub fn get(&self, t: usize, i: usize) -> f64 {
        self.pair(t, i).0
    }
}

/// Vertex → incident tets, in CSR form.
pub struct VertexTets {
    start: Vec<u32>,
    tets: Vec<u32>,
}

impl VertexTets {
    pub fn new(tets: &[[u32; 4]], num_vertices: usize) -> Self {
        let mut start = vec![0u32; num_vertices + 1];
        for t in tets {
            for &v in t {
                start[v as usize + 1] += 1;
            }
        }
        for i in 0..num_vertices {
            start[i + 1] += start[i];
        }
        let mut fill = start.clone();
        let mut out = vec![0u32; tets.len() * 4];
        for (ti, t) in tets.iter().enumerate() {
            for &v in t {
                out[fill[v as usize] as usize] = ti as u32;
                fill[v as usize] += 1;
            }
        }
        VertexTets { start, tets: out }
    }

    pub fn star(&self, v: usize) -> &[u32] {
        &self.tets[self.start[v] as usize..self.start[v + 1] as usize]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Rng;

    #[test]
    fn fast_acos_matches_libm() {
        let mut worst = 0.0f64;
        for i in 0..=200_000 {
            let x = -1.0 + i as f64 * 1e-5;
            worst = worst.max((super::fast_acos(x) - x.clamp(-1.0, 1.0).acos()).abs());
        }
        assert!(worst < 3e-8, "max error {worst}");
        // rounding can push a dot product of unit vectors just past ±1
        assert_eq!(super::fast_acos(1.0 + 1e-15), 0.0);
        assert!((super::fast_acos(-1.0 - 1e-15) - std::f64::consts::PI).abs() < 3e-8);
    }

    #[test]
    fn face_quadric_cost_matches_six_evaluations() {
        let mut rng = Rng::new(3);
        let mut v = || DVec3::new(rng.f64(), rng.f64(), rng.f64()) * 2.0 - DVec3::ONE;
        for _ in 0..100 {
            let q: Vec<Quadric4> = (0..3)
                .map(|_| {
                    let (a, b, c) = (v(), v(), v());
                    Quadric4 {
                        a: [a.x, a.y, a.z, b.x, b.y, b.z],
                        b: c,
                        c: a.x * a.x + 0.5,
                    }
                })
                .collect();
            let p = [v(), v(), v()];
            let mut direct = 0.0;
            for i in 0..3 {
                for j in 0..3 {
                    if i != j {
                        direct += q[i].eval(p[j]);
                    }
                }
            }
            let fast = face_quadric_cost(&[&q[0], &q[1], &q[2]], &p);
            assert!(
                (fast - direct).abs() <= 1e-12 * (1.0 + direct.abs()),
                "{fast} vs {direct}"
            );
        }
    }
}
