//! `qemesh check MESH [--json]`: closed / manifold / self-intersection / orientation /
//! genus checks of a mesh file.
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

pub fn run(args: CheckArgs) -> Result<()> {
    let mesh = load_mesh(&args.mesh)?;
    mesh.validate().map_err(|e| e.in_file(&args.mesh))?;
    let c = check_mesh(&mesh);
    if args.json {
        let s = serde_json::to_string_pretty(&c)
            .map_err(|e| Error::input(format!("JSON encoding failed: {e}")))?;
        println!("{s}");
    } else {
        println!(
            "{}: {}",
            args.mesh.display(),
            super::remesh::summary_line(&c)
        );
        println!(
            "boundary edges {}, misoriented edges {}, non-manifold edges {}, non-manifold vertices {}, degenerate faces {}; valid solid: {}",
            c.boundary_edges,
            c.misoriented_edges,
            c.non_manifold_edges,
            c.non_manifold_vertices,
            c.degenerate_faces,
            c.is_valid_solid()
        );
    }
    Ok(())
}
