//! Mesh-quality rates of the generated set: watertight %, manifold %, self-intersection %,
//! mean vertex and face counts.
use super::report::MeshRates;
use super::shapes::Shape;
use crate::geometry::Mesh;
use crate::ponq::check::check_mesh;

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
    mut check: impl FnMut(&Mesh) -> MeshFlags,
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

/// The flags of `ponq::check::check_mesh`: watertight = closed (every edge used by exactly
/// two faces, in opposite directions), manifold = edge- and vertex-manifold.
pub fn check_flags(mesh: &Mesh) -> MeshFlags {
    let c = check_mesh(mesh);
    MeshFlags {
        watertight: c.closed,
        manifold: c.edge_manifold && c.vertex_manifold,
        self_intersecting: c.self_intersecting,
    }
}

/// Rates over the shapes that are meshes (checked on all cores); None if there is none.
pub fn mesh_rates(shapes: &[Shape], progress: &(dyn Fn(u64) + Sync)) -> Option<MeshRates> {
    let meshes: Vec<&Mesh> = shapes.iter().filter_map(|s| s.mesh.as_ref()).collect();
    let flags = super::matrix::parallel_map(&meshes, |m| check_flags(m), progress);
    let mut next = flags.into_iter();
    rates_with(meshes.iter().copied(), |_| {
        next.next().expect("one flag set per mesh")
    })
}
