//! `qemesh check MESH [--json]`: closed / manifold / self-intersection / orientation /
//! genus checks of a mesh file.
use super::remesh::print_lines;
use crate::geometry::io::load_mesh;
use crate::ponq::check::check_mesh;
use crate::{Error, Result};
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct CheckArgs {
    /// Mesh file (.obj or .ply). Loading welds bit-identical vertices and drops faces
    /// that repeat a vertex or have zero area (see geometry::io).
    pub mesh: PathBuf,
    /// Print the full check as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Exit status of `qemesh check` when the mesh loads but is not a valid solid (closed,
/// edge- and vertex-manifold, no self-intersection, no degenerate face, outward). 0 means
/// a valid solid; 1 is any error (unreadable or malformed file).
pub const EXIT_NOT_A_VALID_SOLID: i32 = 2;

/// Print the check; returns whether the mesh is a valid solid (the caller turns `false`
/// into exit status [`EXIT_NOT_A_VALID_SOLID`]).
pub fn run(args: CheckArgs) -> Result<bool> {
    let mesh = load_mesh(&args.mesh)?;
    mesh.validate().map_err(|e| e.in_file(&args.mesh))?;
    let c = check_mesh(&mesh);
    if args.json {
        let s = serde_json::to_string_pretty(&c)
            .map_err(|e| Error::input(format!("JSON encoding failed: {e}")))?;
        print_lines(&[s])?;
    } else {
        let mut lines = vec![format!(
            "{}: {}",
            args.mesh.display(),
            super::remesh::summary_line(&c)
        )];
        lines.push(format!(
            "boundary edges {}, misoriented edges {}, non-manifold edges {}, non-manifold vertices {}, degenerate faces {}; valid solid: {}",
            c.boundary_edges,
            c.misoriented_edges,
            c.non_manifold_edges,
            c.non_manifold_vertices,
            c.degenerate_faces,
            c.is_valid_solid()
        ));
        print_lines(&lines)?;
    }
    Ok(c.is_valid_solid())
}
