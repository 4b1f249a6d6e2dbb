//! `qemesh check MESH [--json] [--precision both|f64|f32]`: closed / manifold /
//! self-intersection / orientation / genus checks of a mesh file, judged on the
//! coordinates as a float64 reader and as a float32 reader sees them.
use super::remesh::print_lines;
use crate::geometry::io::load_mesh;
use crate::geometry::Mesh;
use crate::ponq::check::{check_mesh, MeshCheck};
use crate::{Error, Result};
use serde::Serialize;
use std::path::PathBuf;

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Precision {
    /// Valid only when valid both as float64 and as float32 (what qemesh writes).
    Both,
    /// The coordinates as a float64 reader parses them (the file's exact values).
    F64,
    /// Every coordinate rounded to the nearest float32, as a float32 reader parses it.
    F32,
}

#[derive(clap::Args, Debug)]
pub struct CheckArgs {
    /// Mesh file (.obj or .ply). Loading welds bit-identical vertices and drops faces
    /// that repeat a vertex or have zero area (see geometry::io).
    pub mesh: PathBuf,
    /// Print the full check as JSON.
    #[arg(long)]
    pub json: bool,
    /// Which reading of the coordinates to judge. A file whose coordinates are all
    /// float32 values reads the same both ways and is checked once.
    #[arg(long, value_enum, default_value_t = Precision::Both)]
    pub precision: Precision,
}

/// Exit status of `qemesh check` (and `sample`) when the mesh loads but is not a valid
/// solid (closed, edge- and vertex-manifold, no self-intersection, no degenerate face,
/// outward). 0 means a valid solid; 1 is any error (unreadable or malformed file); 2 is a
/// usage error (clap's), so a script can tell a typo from a bad mesh.
pub const EXIT_NOT_A_VALID_SOLID: i32 = 3;

/// The checks of one file: the float64 reading, the float32 reading, or both.
#[derive(Serialize)]
struct Report {
    /// "float32" when every coordinate is a float32 value (both readings agree),
    /// else "float64".
    coordinates: &'static str,
    /// The reading(s) judged: "float64", "float32" or "float64 and float32".
    judged: String,
    valid_solid: bool,
    /// The float64 reading's check at the top level (the float32 one with
    /// `--precision f32`), so scripts reading the plain check's fields keep working.
    #[serde(flatten)]
    primary: MeshCheck,
    /// The float32 reading's check when it was judged apart from the float64 one.
    #[serde(skip_serializing_if = "Option::is_none")]
    float32: Option<MeshCheck>,
}

fn rounded_to_f32(mesh: &Mesh) -> Mesh {
    let mut m = mesh.clone();
    m.map_positions(|p| p.as_vec3().as_dvec3());
    m
}

/// Print the check; returns whether the mesh is a valid solid (the caller turns `false`
/// into exit status [`EXIT_NOT_A_VALID_SOLID`]).
pub fn run(args: CheckArgs) -> Result<bool> {
    let mesh = load_mesh(&args.mesh)?;
    mesh.validate().map_err(|e| e.in_file(&args.mesh))?;
    if let Some(p) = mesh.positions.iter().find(|p| !p.as_vec3().is_finite()) {
        if args.precision != Precision::F64 {
            return Err(Error::bad_file(
                &args.mesh,
                format!("vertex {p} does not fit in float32; judge it with --precision f64"),
            ));
        }
    }
    let f32_exact = mesh.positions.iter().all(|p| p.as_vec3().as_dvec3() == *p);
    let want64 = args.precision != Precision::F32;
    let want32 = args.precision != Precision::F64;
    let c64 = want64.then(|| check_mesh(&mesh));
    let c32 = if want32 && f32_exact && c64.is_some() {
        c64.clone()
    } else if want32 {
        Some(check_mesh(&rounded_to_f32(&mesh)))
    } else {
        None
    };
    let judged = match (&c64, &c32) {
        (Some(_), Some(_)) => "float64 and float32",
        (Some(_), None) => "float64",
        _ => "float32",
    };
    let valid_solid = [&c64, &c32]
        .iter()
        .all(|c| c.as_ref().is_none_or(|c| c.is_valid_solid()));
    let coordinates = if f32_exact { "float32" } else { "float64" };
    if args.json {
        let report = Report {
            coordinates,
            judged: judged.to_string(),
            valid_solid,
            primary: c64.clone().or_else(|| c32.clone()).unwrap_or_default(),
            float32: if c64.is_some() && !f32_exact {
                c32.clone()
            } else {
                None
            },
        };
        let s = serde_json::to_string_pretty(&report)
            .map_err(|e| Error::input(format!("JSON encoding failed: {e}")))?;
        print_lines(&[s])?;
        return Ok(valid_solid);
    }
    let readings: Vec<(&str, &MeshCheck)> = match (&c64, &c32) {
        (Some(c), Some(_)) if f32_exact => vec![("float64 = float32", c)],
        _ => [("float64", &c64), ("float32", &c32)]
            .into_iter()
            .filter_map(|(n, c)| c.as_ref().map(|c| (n, c)))
            .collect(),
    };
    let mut lines = Vec::new();
    for (name, c) in readings {
        lines.push(format!(
            "{} (as {name}): {}",
            args.mesh.display(),
            super::remesh::summary_line(c)
        ));
        lines.push(format!(
            "  boundary edges {}, misoriented edges {}, non-manifold edges {}, non-manifold vertices {}, degenerate faces {}; valid solid: {}",
            c.boundary_edges,
            c.misoriented_edges,
            c.non_manifold_edges,
            c.non_manifold_vertices,
            c.degenerate_faces,
            c.is_valid_solid()
        ));
    }
    lines.push(format!(
        "coordinates: {coordinates} values; judged as {judged}; valid solid: {valid_solid}"
    ));
    print_lines(&lines)?;
    Ok(valid_solid)
}
