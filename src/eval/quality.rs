//! Mesh-quality rates of the generated set: watertight %, manifold %, self-intersection %,
//! mean vertex and face counts.
use super::report::MeshRates;
use crate::geometry::Mesh;

/// What one mesh check says about a mesh.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MeshFlags {
    /// Every edge used by exactly two faces, in opposite directions.
    pub watertight: bool,
    /// Edge- and vertex-manifold.
    pub manifold: bool,
    pub self_intersecting: bool,
}

/// Rates over `meshes` with `check` deciding each mesh's flags; None for no mesh.
pub fn rates_with<'a>(
    meshes: impl IntoIterator<Item = &'a Mesh>,
    check: impl Fn(&Mesh) -> MeshFlags,
) -> Option<MeshRates> {
    let (mut n, mut wt, mut mf, mut si, mut verts, mut faces) =
        (0usize, 0usize, 0usize, 0usize, 0usize, 0usize);
    for m in meshes {
        let f = check(m);
        n += 1;
        wt += f.watertight as usize;
        mf += f.manifold as usize;
        si += f.self_intersecting as usize;
        verts += m.num_vertices();
        faces += m.num_triangles();
    }
    (n > 0).then(|| {
        let d = n as f64;
        MeshRates {
            watertight: wt as f64 / d,
            manifold: mf as f64 / d,
            self_intersecting: si as f64 / d,
            mean_vertices: verts as f64 / d,
            mean_faces: faces as f64 / d,
            meshes: n,
        }
    })
}
