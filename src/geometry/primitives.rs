//! Closed, outward-oriented primitive meshes (boxes, cylinders, frustums, ellipsoids, lofts
//! of convex sections) for the procedural shapes and the tests, plus midpoint subdivision.
//!
//! Every builder returns a closed 2-manifold with counter-clockwise (outward) triangles;
//! [`loft`] enforces the orientation from the signed volume, so callers may list section
//! points in either turning direction.
use super::Mesh;
use glam::{DAffine3, DMat3, DVec2, DVec3};
use std::collections::HashMap;

/// A closed tube through `rings` (each a closed loop of the same point count, listed in the
/// same turning direction), capped at both ends: by a fan to `start_apex` / `end_apex` when
/// given (pointed ends, e.g. ellipsoid poles), else by a fan to the ring's centroid (flat
/// caps; sections must be star-shaped around their centroid).
pub fn loft_with_apexes(
    rings: &[Vec<DVec3>],
    start_apex: Option<DVec3>,
    end_apex: Option<DVec3>,
) -> Mesh {
    assert!(
        !rings.is_empty() && rings[0].len() >= 3,
        "loft needs rings of at least 3 points"
    );
    let m = rings[0].len();
    assert!(
        rings.iter().all(|r| r.len() == m),
        "loft rings must have equal point counts"
    );
    let mut positions: Vec<DVec3> = rings.iter().flatten().copied().collect();
    let mut triangles = Vec::new();
    let at = |r: usize, i: usize| (r * m + i % m) as u32;
    for r in 0..rings.len() - 1 {
        for i in 0..m {
            let (a, b, c, d) = (at(r, i), at(r, i + 1), at(r + 1, i + 1), at(r + 1, i));
            triangles.push([a, b, c]);
            triangles.push([a, c, d]);
        }
    }
    let centroid = |ring: &Vec<DVec3>| ring.iter().copied().sum::<DVec3>() / ring.len() as f64;
    let first_cap = start_apex.unwrap_or_else(|| centroid(&rings[0]));
    let last_ring = rings.len() - 1;
    let last_cap = end_apex.unwrap_or_else(|| centroid(&rings[last_ring]));
    positions.push(first_cap);
    let s = (positions.len() - 1) as u32;
    for i in 0..m {
        triangles.push([s, at(0, i + 1), at(0, i)]);
    }
    positions.push(last_cap);
    let e = (positions.len() - 1) as u32;
    for i in 0..m {
        triangles.push([e, at(last_ring, i), at(last_ring, i + 1)]);
    }
    let mut mesh = Mesh::new(positions, triangles);
    if mesh.signed_volume() < 0.0 {
        flip(&mut mesh);
    }
    mesh
}

/// [`loft_with_apexes`] with flat caps at both ends.
pub fn loft(rings: &[Vec<DVec3>]) -> Mesh {
    loft_with_apexes(rings, None, None)
}

/// Reverse every triangle (turns an inward-oriented mesh outward).
pub fn flip(mesh: &mut Mesh) {
    for t in &mut mesh.triangles {
        t.swap(1, 2);
    }
}

/// Apply an affine map; a mirroring map (negative determinant) keeps the triangles outward.
pub fn transform(mesh: &Mesh, map: &DAffine3) -> Mesh {
    let mut out = mesh.clone();
    out.normals = None;
    out.map_positions(|p| map.transform_point3(p));
    if map.matrix3.determinant() < 0.0 {
        flip(&mut out);
    }
    out
}

/// Axis-aligned box with the given centre and half extents.
pub fn cuboid(center: DVec3, half: DVec3) -> Mesh {
    let ring = |y: f64| {
        [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
            .iter()
            .map(|&(x, z)| center + DVec3::new(x * half.x, y * half.y, z * half.z))
            .collect::<Vec<_>>()
    };
    // Exactly 12 triangles: two per face, caps as two triangles (not a centroid fan).
    let lo = ring(-1.0);
    let hi = ring(1.0);
    let positions: Vec<DVec3> = lo.into_iter().chain(hi).collect();
    let triangles = vec![
        [0, 1, 2],
        [0, 2, 3], // bottom (y = -1)
        [4, 6, 5],
        [4, 7, 6], // top
        [0, 4, 5],
        [0, 5, 1],
        [1, 5, 6],
        [1, 6, 2],
        [2, 6, 7],
        [2, 7, 3],
        [3, 7, 4],
        [3, 4, 0],
    ];
    let mut m = Mesh::new(positions, triangles);
    if m.signed_volume() < 0.0 {
        flip(&mut m);
    }
    m
}

/// An orthonormal pair perpendicular to `axis` (unit).
fn perpendicular_basis(axis: DVec3) -> (DVec3, DVec3) {
    let helper = if axis.x.abs() < 0.9 {
        DVec3::X
    } else {
        DVec3::Y
    };
    let u = axis.cross(helper).normalize();
    (u, axis.cross(u))
}

/// A circle of `segments` points around `center` in the plane perpendicular to `axis`.
fn circle(center: DVec3, axis: DVec3, radius: f64, segments: usize) -> Vec<DVec3> {
    let (u, v) = perpendicular_basis(axis);
    (0..segments)
        .map(|i| {
            let t = std::f64::consts::TAU * i as f64 / segments as f64;
            center + (u * t.cos() + v * t.sin()) * radius
        })
        .collect()
}

/// Truncated cone from `a` (radius `ra`) to `b` (radius `rb`); a cylinder when equal.
pub fn frustum(a: DVec3, b: DVec3, ra: f64, rb: f64, segments: usize) -> Mesh {
    let axis = (b - a).normalize();
    loft(&[circle(a, axis, ra, segments), circle(b, axis, rb, segments)])
}

pub fn cylinder(a: DVec3, b: DVec3, radius: f64, segments: usize) -> Mesh {
    frustum(a, b, radius, radius, segments)
}

/// Ellipsoid with semi-axes `radii` along x, y, z, as a UV sphere with poles on y.
pub fn ellipsoid(center: DVec3, radii: DVec3, rings: usize, segments: usize) -> Mesh {
    let rings = rings.max(2);
    let loops: Vec<Vec<DVec3>> = (1..rings)
        .map(|r| {
            let phi = std::f64::consts::PI * r as f64 / rings as f64;
            (0..segments)
                .map(|i| {
                    let t = std::f64::consts::TAU * i as f64 / segments as f64;
                    let unit = DVec3::new(phi.sin() * t.cos(), -phi.cos(), phi.sin() * t.sin());
                    center + unit * radii
                })
                .collect()
        })
        .collect();
    loft_with_apexes(
        &loops,
        Some(center - DVec3::Y * radii.y),
        Some(center + DVec3::Y * radii.y),
    )
}

/// A prism: the convex (or star-shaped) 2D `profile`, given in the plane spanned by
/// `u` and `v` around `origin`, extruded by `depth` along `u.cross(v)` (centred).
pub fn prism(profile: &[DVec2], origin: DVec3, u: DVec3, v: DVec3, depth: f64) -> Mesh {
    let w = u.cross(v).normalize() * (depth * 0.5);
    let ring = |off: DVec3| {
        profile
            .iter()
            .map(|p| origin + u * p.x + v * p.y + off)
            .collect::<Vec<_>>()
    };
    loft(&[ring(-w), ring(w)])
}

/// Rotation about `axis` by `angle` radians, as an affine map about `pivot`.
pub fn rotation_about(pivot: DVec3, axis: DVec3, angle: f64) -> DAffine3 {
    DAffine3::from_translation(pivot)
        * DAffine3::from_mat3(DMat3::from_axis_angle(axis.normalize(), angle))
        * DAffine3::from_translation(-pivot)
}

/// Split every triangle into four at its edge midpoints (shared midpoints are reused, so a
/// closed mesh stays closed). Multiplies the face count by 4.
pub fn subdivide(mesh: &Mesh) -> Mesh {
    let mut positions = mesh.positions.clone();
    let mut midpoint: HashMap<(u32, u32), u32> = HashMap::new();
    let mut mid = |a: u32, b: u32, positions: &mut Vec<DVec3>| {
        let key = (a.min(b), a.max(b));
        *midpoint.entry(key).or_insert_with(|| {
            positions.push((positions[a as usize] + positions[b as usize]) * 0.5);
            (positions.len() - 1) as u32
        })
    };
    let mut triangles = Vec::with_capacity(mesh.triangles.len() * 4);
    for &[a, b, c] in &mesh.triangles {
        let ab = mid(a, b, &mut positions);
        let bc = mid(b, c, &mut positions);
        let ca = mid(c, a, &mut positions);
        triangles.extend_from_slice(&[[a, ab, ca], [ab, b, bc], [ca, bc, c], [ab, bc, ca]]);
    }
    Mesh::new(positions, triangles)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Closed: every directed edge appears once and its reverse once.
    fn is_closed(m: &Mesh) -> bool {
        let mut edges = HashMap::new();
        for t in &m.triangles {
            for i in 0..3 {
                *edges.entry((t[i], t[(i + 1) % 3])).or_insert(0) += 1;
            }
        }
        edges
            .iter()
            .all(|(&(a, b), &n)| n == 1 && edges.get(&(b, a)) == Some(&1))
    }

    #[test]
    fn primitives_are_closed_outward_with_the_right_volume() {
        let b = cuboid(DVec3::new(1.0, 2.0, 3.0), DVec3::new(0.5, 1.0, 2.0));
        assert!(is_closed(&b));
        assert!((b.signed_volume() - 8.0).abs() < 1e-12);
        let c = cylinder(DVec3::ZERO, DVec3::new(0.0, 0.0, 2.0), 1.0, 256);
        assert!(is_closed(&c));
        assert!((c.signed_volume() - 2.0 * std::f64::consts::PI).abs() < 1e-3);
        let e = ellipsoid(DVec3::ZERO, DVec3::new(1.0, 2.0, 3.0), 64, 128);
        assert!(is_closed(&e));
        let exact = 4.0 / 3.0 * std::f64::consts::PI * 6.0;
        assert!((e.signed_volume() - exact).abs() / exact < 0.01);
        let s = subdivide(&b);
        assert!(is_closed(&s) && s.num_triangles() == 48);
        assert!((s.signed_volume() - 8.0).abs() < 1e-12);
        let mirrored = transform(&c, &DAffine3::from_scale(DVec3::new(-1.0, 1.0, 1.0)));
        assert!(mirrored.signed_volume() > 0.0);
    }
}
