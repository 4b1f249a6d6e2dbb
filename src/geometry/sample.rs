//! Area-weighted, seeded surface sampling with face normals.
use super::{Mesh, Rng};
use glam::DVec3;

#[derive(Clone, Debug, Default)]
pub struct SurfaceSamples {
    pub points: Vec<DVec3>,
    /// Unit face normal of the face each point lies on.
    pub normals: Vec<DVec3>,
    /// Index of the face each point lies on.
    pub faces: Vec<u32>,
}

/// Sample `count` points uniformly by area. Degenerate faces (zero area) are never picked;
/// a mesh with zero total area yields no samples.
pub fn sample_surface(mesh: &Mesh, count: usize, rng: &mut Rng) -> SurfaceSamples {
    let mut cdf = Vec::with_capacity(mesh.triangles.len());
    let mut total = 0.0;
    for t in 0..mesh.triangles.len() {
        let a = mesh.face_area(t);
        total += if a.is_finite() { a } else { 0.0 };
        cdf.push(total);
    }
    let mut out = SurfaceSamples::default();
    if !(total > 0.0) {
        return out;
    }
    out.points.reserve(count);
    out.normals.reserve(count);
    out.faces.reserve(count);
    for _ in 0..count {
        let r = rng.f64() * total;
        let t = cdf.partition_point(|&c| c <= r).min(cdf.len() - 1);
        let [a, b, c] = mesh.triangle(t);
        let (mut u, mut v) = (rng.f64(), rng.f64());
        if u + v > 1.0 {
            u = 1.0 - u;
            v = 1.0 - v;
        }
        out.points.push(a + (b - a) * u + (c - a) * v);
        out.normals.push((b - a).cross(c - a).normalize_or_zero());
        out.faces.push(t as u32);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn samples_follow_area_and_are_seeded() {
        // two unit-height triangles, the second with 3x the area
        let m = Mesh::new(
            vec![
                DVec3::ZERO,
                DVec3::X,
                DVec3::Y,
                DVec3::new(10.0, 0.0, 0.0),
                DVec3::new(13.0, 0.0, 0.0),
                DVec3::new(10.0, 1.0, 0.0),
            ],
            vec![[0, 1, 2], [3, 4, 5]],
        );
        let s = sample_surface(&m, 4000, &mut Rng::new(1));
        let second = s.faces.iter().filter(|&&f| f == 1).count() as f64 / 4000.0;
        assert!((second - 0.75).abs() < 0.03, "{second}");
        assert!(s.normals.iter().all(|n| (*n - DVec3::Z).length() < 1e-12));
        let s2 = sample_surface(&m, 4000, &mut Rng::new(1));
        assert_eq!(s.points, s2.points);
    }
}
