//! Quadric error metric utilities (PoNQ): plane quadrics, the truncated-SVD optimal
//! vertex, the rebuild of the full 4x4 quadric from its 3x3 block A and v̂, and the
//! normalization by σ₁(A).
use glam::{DMat3, DVec3};

/// A symmetric 3x3 matrix stored as [xx, xy, xz, yy, yz, zz] (the `Ponq::quadric_a` layout).
pub type Sym3 = [f64; 6];

pub fn sym3_to_mat(a: &Sym3) -> DMat3 {
    DMat3::from_cols(
        DVec3::new(a[0], a[1], a[2]),
        DVec3::new(a[1], a[3], a[4]),
        DVec3::new(a[2], a[4], a[5]),
    )
}

pub fn sym3_outer(n: DVec3) -> Sym3 {
    [
        n.x * n.x,
        n.x * n.y,
        n.x * n.z,
        n.y * n.y,
        n.y * n.z,
        n.z * n.z,
    ]
}

pub fn sym3_mul_vec(a: &Sym3, v: DVec3) -> DVec3 {
    DVec3::new(
        a[0] * v.x + a[1] * v.y + a[2] * v.z,
        a[1] * v.x + a[3] * v.y + a[4] * v.z,
        a[2] * v.x + a[4] * v.y + a[5] * v.z,
    )
}

/// Eigen-decomposition of a symmetric 3x3 matrix by cyclic Jacobi rotations: returns the
/// eigenvalues in descending order and the matching unit eigenvectors (columns). Jacobi
/// is unconditionally stable and accurate for repeated eigenvalues, which flat (rank 1)
/// and edge-like (rank 2) patches produce all the time.
pub fn sym3_eigen(a: &Sym3) -> ([f64; 3], [DVec3; 3]) {
    let mut m = [[a[0], a[1], a[2]], [a[1], a[3], a[4]], [a[2], a[4], a[5]]];
    let mut v = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for _sweep in 0..32 {
        let off = m[0][1] * m[0][1] + m[0][2] * m[0][2] + m[1][2] * m[1][2];
        let diag = m[0][0] * m[0][0] + m[1][1] * m[1][1] + m[2][2] * m[2][2];
        if off <= 1e-30 * diag || off == 0.0 {
            break;
        }
        for (p, q) in [(0usize, 1usize), (0, 2), (1, 2)] {
            if m[p][q] == 0.0 {
                continue;
            }
            let theta = (m[q][q] - m[p][p]) / (2.0 * m[p][q]);
            let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
            let t = if theta == 0.0 { 1.0 } else { t };
            let c = 1.0 / (t * t + 1.0).sqrt();
            let s = t * c;
            // m <- Jᵀ m J with the rotation J in the (p, q) plane
            for k in 0..3 {
                let (mkp, mkq) = (m[k][p], m[k][q]);
                m[k][p] = c * mkp - s * mkq;
                m[k][q] = s * mkp + c * mkq;
            }
            for k in 0..3 {
                let (mpk, mqk) = (m[p][k], m[q][k]);
                m[p][k] = c * mpk - s * mqk;
                m[q][k] = s * mpk + c * mqk;
            }
            for row in v.iter_mut() {
                let (vp, vq) = (row[p], row[q]);
                row[p] = c * vp - s * vq;
                row[q] = s * vp + c * vq;
            }
        }
    }
    let mut order = [0usize, 1, 2];
    order.sort_by(|&i, &j| {
        m[j][j]
            .partial_cmp(&m[i][i])
            .unwrap_or(std::cmp::Ordering::Equal)
    });
    let vals = [
        m[order[0]][order[0]],
        m[order[1]][order[1]],
        m[order[2]][order[2]],
    ];
    let col = |c: usize| DVec3::new(v[0][c], v[1][c], v[2][c]);
    (vals, [col(order[0]), col(order[1]), col(order[2])])
}

/// Largest eigenvalue (= largest singular value, A is PSD) of A.
///
/// Closed form (the trigonometric solution of the characteristic cubic), not Jacobi
/// sweeps: the extraction normalizes one quadric per point, and the sweeps with their
/// eigenvectors were a tenth of its time. The largest root is well conditioned.
pub fn sigma1(a: &Sym3) -> f64 {
    let [xx, xy, xz, yy, yz, zz] = *a;
    let off = xy * xy + xz * xz + yz * yz;
    let q = (xx + yy + zz) / 3.0;
    let (dx, dy, dz) = (xx - q, yy - q, zz - q);
    let p2 = dx * dx + dy * dy + dz * dz + 2.0 * off;
    if !(p2 > 1e-30 * q * q) {
        // a multiple of the identity (or NaN, which max() turns into 0 below)
        return q.max(0.0);
    }
    let p = (p2 / 6.0).sqrt();
    // det((A − qI) / p) / 2 ∈ [−1, 1]; the largest eigenvalue is q + 2p·cos(acos(r)/3)
    let det = dx * (dy * dz - yz * yz) - xy * (xy * dz - yz * xz) + xz * (xy * yz - dy * xz);
    let r = (det / (2.0 * p * p * p)).clamp(-1.0, 1.0);
    (q + 2.0 * p * (r.acos() / 3.0).cos()).max(0.0)
}

/// Accumulated plane quadric of a patch: A = Σ n nᵀ, b = Σ n (n·s), c = Σ (n·s)², with
/// the sample count, so that means (PoNQ's convention) are `A / count` etc.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct QuadricSum {
    pub a: Sym3,
    pub b: DVec3,
    pub c: f64,
    pub count: usize,
}

impl QuadricSum {
    /// Add the plane through `s` with unit normal `n` (plane p = [n, -n·s]).
    pub fn add_plane(&mut self, s: DVec3, n: DVec3) {
        let d = n.dot(s);
        let o = sym3_outer(n);
        for (acc, x) in self.a.iter_mut().zip(o) {
            *acc += x;
        }
        self.b += n * d;
        self.c += d * d;
        self.count += 1;
    }

    /// The mean quadric (A, b, c); the zero quadric for an empty patch.
    pub fn mean(&self) -> (Sym3, DVec3, f64) {
        if self.count == 0 {
            return ([0.0; 6], DVec3::ZERO, 0.0);
        }
        let inv = 1.0 / self.count as f64;
        (self.a.map(|x| x * inv), self.b * inv, self.c * inv)
    }
}

/// Quadric of one plane [n, -n·s] as (A, b, c).
pub fn plane_quadric(s: DVec3, n: DVec3) -> (Sym3, DVec3, f64) {
    let d = n.dot(s);
    (sym3_outer(n), n * d, d * d)
}

/// QEM-optimal vertex, robust to flat and edge-like patches (PoNQ):
/// v* = p0 + V Σ⁺ Uᵀ (b − A p0), keeping 1/σ_k only where σ_k/σ_1 > `threshold`.
/// Directions without curvature keep the reference point p0. A zero A returns p0.
pub fn optimal_vertex(a: &Sym3, b: DVec3, p0: DVec3, threshold: f64) -> DVec3 {
    let (vals, vecs) = sym3_eigen(a);
    let s1 = vals[0];
    if !(s1 > 0.0) || !s1.is_finite() {
        return p0;
    }
    let r = b - sym3_mul_vec(a, p0);
    let mut x = p0;
    for k in 0..3 {
        if vals[k] / s1 > threshold {
            x += vecs[k] * (vecs[k].dot(r) / vals[k]);
        }
    }
    x
}

/// Full quadric rebuilt from A and v̂ (PoNQ): Q = [[A, −A v̂], [−(A v̂)ᵀ, v̂ᵀ A v̂]], so v̂
/// is exactly its minimiser and its error there is 0.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Quadric4 {
    pub a: Sym3,
    pub b: DVec3,
    pub c: f64,
}

impl Quadric4 {
    pub fn from_a_and_vertex(a: &Sym3, v: DVec3) -> Self {
        let av = sym3_mul_vec(a, v);
        Quadric4 {
            a: *a,
            b: av,
            c: v.dot(av),
        }
    }

    /// Q = I (4x4): the quadric PoNQ gives the domain corners.
    pub fn identity() -> Self {
        Quadric4 {
            a: [1.0, 0.0, 0.0, 1.0, 0.0, 1.0],
            b: DVec3::ZERO,
            c: 1.0,
        }
    }

    /// [x, 1] Q [x, 1]ᵀ = xᵀ A x − 2 bᵀ x + c.
    pub fn eval(&self, x: DVec3) -> f64 {
        x.dot(sym3_mul_vec(&self.a, x)) - 2.0 * self.b.dot(x) + self.c
    }

    /// Q / σ₁(A) (PoNQ's normalization, so every point's quadric has unit scale); a zero
    /// A is returned unchanged.
    pub fn normalized(&self) -> Self {
        let s = sigma1(&self.a);
        if !(s > 0.0) || !s.is_finite() {
            return *self;
        }
        let inv = 1.0 / s;
        Quadric4 {
            a: self.a.map(|x| x * inv),
            b: self.b * inv,
            c: self.c * inv,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closed_form_sigma1_matches_jacobi() {
        let mut rng = crate::geometry::Rng::new(8);
        for k in 0..20_000 {
            // general, rank-deficient (plane quadrics: n nᵀ sums) and near-identity
            let a: Sym3 = match k % 3 {
                0 => std::array::from_fn(|_| rng.normal()),
                1 => {
                    let mut a = [0.0; 6];
                    for _ in 0..1 + k % 4 {
                        let n =
                            glam::DVec3::new(rng.normal(), rng.normal(), rng.normal()).normalize();
                        for (x, o) in a.iter_mut().zip(sym3_outer(n)) {
                            *x += o;
                        }
                    }
                    a
                }
                _ => {
                    let e = 1e-9 * rng.normal();
                    [2.0 + e, e, 0.0, 2.0, -e, 2.0 - e]
                }
            };
            let want = sym3_eigen(&a).0[0].max(0.0);
            let got = sigma1(&a);
            let scale = a.iter().fold(0.0f64, |m, x| m.max(x.abs()));
            assert!((got - want).abs() <= 1e-9 * scale, "{a:?}: {got} vs {want}");
        }
        assert_eq!(sigma1(&[0.0; 6]), 0.0);
        assert_eq!(sigma1(&[f64::NAN; 6]), 0.0);
    }

    #[test]
    fn eigen_reconstructs_and_sorts() {
        let a: Sym3 = [4.0, 1.0, 0.5, 3.0, -0.25, 2.0];
        let (vals, vecs) = sym3_eigen(&a);
        assert!(vals[0] >= vals[1] && vals[1] >= vals[2]);
        for k in 0..3 {
            let av = sym3_mul_vec(&a, vecs[k]);
            assert!((av - vecs[k] * vals[k]).length() < 1e-12, "{k}");
            assert!((vecs[k].length() - 1.0).abs() < 1e-12);
        }
        // repeated eigenvalues: rank-1 matrix of a plane
        let n = DVec3::new(1.0, 2.0, -2.0).normalize();
        let (vals, vecs) = sym3_eigen(&sym3_outer(n));
        assert!((vals[0] - 1.0).abs() < 1e-12 && vals[1].abs() < 1e-12 && vals[2].abs() < 1e-12);
        assert!((vecs[0].dot(n).abs() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn optimal_vertex_corner_edge_and_plane() {
        // three orthogonal planes through (0.1, 0.2, 0.3): the corner is recovered exactly
        let c = DVec3::new(0.1, 0.2, 0.3);
        let mut q = QuadricSum::default();
        for n in [DVec3::X, DVec3::Y, DVec3::Z] {
            q.add_plane(c + n.any_orthonormal_vector() * 0.05, n);
        }
        let (a, b, _) = q.mean();
        assert!((optimal_vertex(&a, b, DVec3::ZERO, 0.05) - c).length() < 1e-12);
        // two planes (an edge along z): z keeps the reference point's value
        let mut q = QuadricSum::default();
        q.add_plane(c, DVec3::X);
        q.add_plane(c, DVec3::Y);
        let (a, b, _) = q.mean();
        let v = optimal_vertex(&a, b, DVec3::new(0.0, 0.0, 0.7), 0.05);
        assert!((v - DVec3::new(0.1, 0.2, 0.7)).length() < 1e-12, "{v}");
        // one plane: projection of the reference point onto it
        let mut q = QuadricSum::default();
        q.add_plane(c, DVec3::Z);
        let (a, b, _) = q.mean();
        let v = optimal_vertex(&a, b, DVec3::new(0.5, -0.5, 0.9), 0.05);
        assert!((v - DVec3::new(0.5, -0.5, 0.3)).length() < 1e-12, "{v}");
        // a weak direction below the threshold is ignored
        let mut q = QuadricSum::default();
        for _ in 0..100 {
            q.add_plane(c, DVec3::Z);
        }
        q.add_plane(c, DVec3::X);
        let (a, b, _) = q.mean();
        let v = optimal_vertex(&a, b, DVec3::new(0.5, -0.5, 0.9), 0.05);
        assert!((v - DVec3::new(0.5, -0.5, 0.3)).length() < 1e-12, "{v}");
    }

    #[test]
    fn rebuilt_quadric_matches_plane_distances_and_normalizes() {
        let s = DVec3::new(0.3, -0.1, 0.2);
        let n = DVec3::new(1.0, 1.0, 0.0).normalize();
        let q = Quadric4::from_a_and_vertex(&sym3_outer(n), s);
        let x = DVec3::new(-0.4, 0.9, 0.1);
        let dist = n.dot(x - s);
        assert!((q.eval(x) - dist * dist).abs() < 1e-12);
        assert!(q.eval(s).abs() < 1e-15);
        let scaled = Quadric4::from_a_and_vertex(&sym3_outer(n * 3.0), s).normalized();
        assert!((scaled.eval(x) - dist * dist).abs() < 1e-12);
        let (pa, pb, pc) = plane_quadric(s, n);
        let full = Quadric4 {
            a: pa,
            b: pb,
            c: pc,
        };
        assert!((full.eval(x) - dist * dist).abs() < 1e-12);
        assert!((Quadric4::identity().eval(x) - (x.length_squared() + 1.0)).abs() < 1e-12);
    }
}
