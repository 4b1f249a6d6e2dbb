//! The triangle mesh used by every layer. Positions are f64 so that exact predicates
//! (Delaunay, intersection checks) see the same numbers the files held.
use crate::{Error, Result};
use glam::DVec3;

#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    pub positions: Vec<DVec3>,
    /// Counter-clockwise seen from outside (right-hand rule gives the outward normal).
    pub triangles: Vec<[u32; 3]>,
    /// Optional per-vertex normals (same length as `positions`).
    pub normals: Option<Vec<DVec3>>,
}

impl Mesh {
    /// Area-weighted vertex normals (the sum of the incident faces' cross products, whose
    /// lengths are twice their areas), normalized. A vertex whose sum vanishes (faces that
    /// cancel, which a valid solid does not have) takes its largest face's normal, and +y if
    /// it has no face of positive area.
    pub fn vertex_normals_f32(&self) -> Vec<[f32; 3]> {
        let mesh = self;
        let n = mesh.positions.len();
        let mut sum = vec![DVec3::ZERO; n];
        let mut largest = vec![DVec3::ZERO; n];
        for t in 0..mesh.triangles.len() {
            let cross = mesh.face_cross(t);
            for &v in &mesh.triangles[t] {
                let v = v as usize;
                sum[v] += cross;
                if cross.length_squared() > largest[v].length_squared() {
                    largest[v] = cross;
                }
            }
        }
        sum.iter()
            .zip(&largest)
            .map(|(s, l)| {
                let unit = s
                    .try_normalize()
                    .or_else(|| l.try_normalize())
                    .unwrap_or(DVec3::Y);
                unit.as_vec3().to_array()
            })
            .collect()
    }

    pub fn new(positions: Vec<DVec3>, triangles: Vec<[u32; 3]>) -> Self {
        Mesh {
            positions,
            triangles,
            normals: None,
        }
    }

    pub fn num_vertices(&self) -> usize {
        self.positions.len()
    }
    pub fn num_triangles(&self) -> usize {
        self.triangles.len()
    }

    pub fn triangle(&self, t: usize) -> [DVec3; 3] {
        let [a, b, c] = self.triangles[t];
        [
            self.positions[a as usize],
            self.positions[b as usize],
            self.positions[c as usize],
        ]
    }

    /// Unnormalized face normal (length = 2 x area).
    pub fn face_cross(&self, t: usize) -> DVec3 {
        let [a, b, c] = self.triangle(t);
        (b - a).cross(c - a)
    }

    pub fn face_area(&self, t: usize) -> f64 {
        0.5 * self.face_cross(t).length()
    }

    pub fn surface_area(&self) -> f64 {
        (0..self.triangles.len()).map(|t| self.face_area(t)).sum()
    }

    /// Signed volume (positive for a closed, outward-oriented mesh).
    pub fn signed_volume(&self) -> f64 {
        self.triangles
            .iter()
            .map(|&[a, b, c]| {
                let (a, b, c) = (
                    self.positions[a as usize],
                    self.positions[b as usize],
                    self.positions[c as usize],
                );
                a.dot(b.cross(c)) / 6.0
            })
            .sum()
    }

    /// Axis-aligned bounding box (min, max); None for a mesh with no vertices.
    pub fn bounds(&self) -> Option<(DVec3, DVec3)> {
        let first = *self.positions.first()?;
        Some(
            self.positions
                .iter()
                .fold((first, first), |(lo, hi), &p| (lo.min(p), hi.max(p))),
        )
    }

    /// Check the invariants every consumer relies on: at least one face, finite
    /// coordinates, indices in range. Errors say what is wrong (the caller adds the file).
    pub fn validate(&self) -> Result<()> {
        if self.triangles.is_empty() {
            return Err(Error::input("mesh has no faces"));
        }
        if let Some(i) = self.positions.iter().position(|p| !p.is_finite()) {
            return Err(Error::input(format!(
                "vertex {i} has a non-finite coordinate {:?}",
                self.positions[i]
            )));
        }
        let n = self.positions.len() as u32;
        if let Some(t) = self
            .triangles
            .iter()
            .position(|tri| tri.iter().any(|&v| v >= n))
        {
            return Err(Error::input(format!(
                "face {t} references vertex {:?} but the mesh has {n} vertices",
                self.triangles[t]
            )));
        }
        if let Some(normals) = &self.normals {
            if normals.len() != self.positions.len() {
                return Err(Error::input("normal count differs from vertex count"));
            }
        }
        Ok(())
    }

    /// Remove vertices no face uses, keeping the order of the rest.
    pub fn remove_unused_vertices(&mut self) {
        let mut remap = vec![u32::MAX; self.positions.len()];
        let mut next = 0u32;
        for tri in &self.triangles {
            for &v in tri {
                if remap[v as usize] == u32::MAX {
                    remap[v as usize] = 0; // mark used
                }
            }
        }
        let mut positions = Vec::new();
        let mut normals = self.normals.as_ref().map(|_| Vec::new());
        for (i, r) in remap.iter_mut().enumerate() {
            if *r == 0 {
                *r = next;
                next += 1;
                positions.push(self.positions[i]);
                if let (Some(out), Some(src)) = (normals.as_mut(), self.normals.as_ref()) {
                    out.push(src[i]);
                }
            }
        }
        for tri in &mut self.triangles {
            for v in tri.iter_mut() {
                *v = remap[*v as usize];
            }
        }
        self.positions = positions;
        self.normals = normals;
    }

    /// Apply `f` to every position.
    pub fn map_positions(&mut self, f: impl Fn(DVec3) -> DVec3) {
        for p in &mut self.positions {
            *p = f(*p);
        }
    }

    /// Concatenate another mesh into this one.
    pub fn append(&mut self, other: &Mesh) {
        let off = self.positions.len() as u32;
        self.positions.extend_from_slice(&other.positions);
        self.triangles.extend(
            other
                .triangles
                .iter()
                .map(|t| [t[0] + off, t[1] + off, t[2] + off]),
        );
        self.normals = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    fn tet() -> Mesh {
        Mesh::new(
            vec![DVec3::ZERO, DVec3::X, DVec3::Y, DVec3::Z],
            vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
        )
    }
    #[test]
    fn volume_area_validate() {
        let m = tet();
        assert!((m.signed_volume() - 1.0 / 6.0).abs() < 1e-12);
        assert!(m.validate().is_ok());
        let mut bad = m.clone();
        bad.positions[1].x = f64::NAN;
        assert!(bad
            .validate()
            .unwrap_err()
            .to_string()
            .contains("non-finite"));
        let mut bad = m.clone();
        bad.triangles[0][0] = 9;
        assert!(bad.validate().is_err());
        let mut m2 = m.clone();
        m2.positions.push(DVec3::ONE);
        m2.remove_unused_vertices();
        assert_eq!(m2, m);
    }
}
