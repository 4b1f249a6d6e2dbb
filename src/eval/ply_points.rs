//! PLY files that hold only vertices (point clouds). A PLY with faces is a mesh and goes to
//! the mesh loader instead; [`read_ply_points`] says which one a file is. The format is
//! read by the one PLY reader, `geometry::io::parse_ply_data`.
use crate::geometry::io::parse_ply_data;
use crate::{Error, Result};
use std::path::Path;

/// What a PLY file holds.
pub enum PlyContent {
    /// No faces (no `face` element, or zero of them): the vertex positions.
    Points(Vec<[f32; 3]>),
    /// The file has faces: load it as a mesh.
    Mesh,
}

/// Read a PLY file; vertex-only files yield their points, files with faces yield `Mesh`.
pub fn read_ply_points(path: &Path) -> Result<PlyContent> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_ply_points(path, &bytes)
}

pub fn parse_ply_points(path: &Path, bytes: &[u8]) -> Result<PlyContent> {
    let bad = |p: String| Error::bad_file(path, p);
    let data = parse_ply_data(bytes).map_err(|e| e.in_file(path))?;
    if data.face_entries > 0 {
        return Ok(PlyContent::Mesh);
    }
    if data.positions.is_empty() {
        return Err(bad("PLY has neither faces nor vertices".into()));
    }
    let points: Vec<[f32; 3]> = data
        .positions
        .iter()
        .map(|p| p.as_vec3().to_array())
        .collect();
    if let Some(i) = points.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        return Err(bad(format!(
            "vertex {i} has a non-finite coordinate {:?}",
            points[i]
        )));
    }
    Ok(PlyContent::Points(points))
}
