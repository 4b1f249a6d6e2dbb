//! `qemesh extract --input PONQ --output MESH`: the watertight extraction alone, for
//! people who already have PoNQs. A drop-in for the published code's
//! `MeshFromPoNQ(vstars, eigs, quadrics, normals, grid_scale=g).get_surface()`
//! (`min_cut_surface`): its tensors in a safetensors file or an `.npz` (see `ponq::io`),
//! any number of points per cell, or qemesh's own prepared files (`ponq.*` tensors).
use super::remesh::{print_lines, summary_line};
use crate::data::dataset::{ShapeRecord, META_KEY};
use crate::ponq::diagnose::empty_extraction_reason;
use crate::ponq::extract::{extract_input, ExtractInput, ExtractOptions};
use crate::ponq::io::parse_ponq_tensors;
use crate::ponq::snap::write_solid;
use crate::{Error, Result};
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args, Debug)]
pub struct ExtractArgs {
    /// PoNQ file: safetensors or .npz with vstars [M,3], normals [M,3], quadrics [M,4,4]
    /// and grid_scale (tensor or safetensors metadata), or a qemesh prepared shape file.
    #[arg(long)]
    pub input: PathBuf,
    /// Output mesh (.obj or .ply), float32-exact and checked on the written coordinates.
    #[arg(long)]
    pub output: PathBuf,
    /// The grid scale g of the face cost (PoNQ's `grid_scale`, the grid resolution);
    /// overrides the file's value.
    #[arg(long)]
    pub grid_scale: Option<f64>,
    /// qemesh prepared files: PoNQ-lite (one merged QEM vertex per cell, g = N/2).
    #[arg(long)]
    pub lite: bool,
    /// qemesh prepared files: keep the [-1, 1] frame instead of the source mesh's
    /// coordinates. (PoNQ tensors carry no frame: their meshes stay in [-1, 1].)
    #[arg(long)]
    pub normalized: bool,
    /// Seed only "inside" tets (the published PoNQ rule); default seeds both sides.
    #[arg(long)]
    pub no_outside_seeding: bool,
    /// Skip the manifold repair (output closed but possibly with singular edges/vertices).
    #[arg(long)]
    pub no_manifold_repair: bool,
}

/// Whether `bytes` are a safetensors file written by `qemesh prepare`.
fn is_prepared_shape(bytes: &[u8]) -> bool {
    safetensors::SafeTensors::read_metadata(bytes)
        .ok()
        .and_then(|(_, h)| h.metadata().as_ref().map(|m| m.contains_key(META_KEY)))
        .unwrap_or(false)
}

pub fn run(args: ExtractArgs) -> Result<()> {
    let t = Instant::now();
    let path = &args.input;
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let (input, normalization, what): (ExtractInput, _, String) = if is_prepared_shape(&bytes) {
        let record = ShapeRecord::from_bytes(&bytes).map_err(|e| e.in_file(path))?;
        let ponq = record.ponq();
        let mut input = if args.lite {
            ExtractInput::lite_from_ponq(&ponq)
        } else {
            ExtractInput::from_ponq(&ponq)
        };
        if let Some(g) = args.grid_scale {
            input.grid_scale = g;
        }
        let what = format!(
            "qemesh prepared shape '{}', {}³ K={}{}",
            record.meta.shape_id,
            ponq.grid_n,
            ponq.k,
            if args.lite { " lite" } else { "" }
        );
        (input, Some(record.meta.normalization), what)
    } else {
        if args.lite {
            return Err(Error::config(
                "--lite merges the K points of each cell of a qemesh prepared file; a PoNQ tensor file has no cells (give it PoNQ-lite points directly)",
            ));
        }
        let input = parse_ponq_tensors(path, &bytes, args.grid_scale)?;
        (input, None, "PoNQ tensors".to_string())
    };
    let ms_load = t.elapsed().as_secs_f64() * 1e3;
    let opts = ExtractOptions {
        seed_outside: !args.no_outside_seeding,
        repair_manifold: !args.no_manifold_repair,
        ..Default::default()
    };
    let (mut mesh, s) = extract_input(&input, &opts);
    if mesh.triangles.is_empty() {
        return Err(Error::bad_file(path, empty_extraction_reason(&input)));
    }
    if let (Some(n), false) = (normalization, args.normalized) {
        n.invert_mesh(&mut mesh);
    }
    let t = Instant::now();
    let solid = write_solid(&args.output, &mesh)?;
    let ms_write = t.elapsed().as_secs_f64() * 1e3;
    let lines = vec![
        format!("{}: {}", args.output.display(), summary_line(&solid.check)),
        format!(
            "{what}: {} points (g = {}), {} tets ({} free), {} zero normals; repair: {} singular edges, {} singular vertices fixed, {} spurious components dropped",
            s.points,
            input.grid_scale,
            s.tets,
            s.free_tets,
            s.zero_normal_points,
            s.repair.singular_edges_fixed,
            s.repair.singular_vertices_fixed,
            s.dropped_components
        ),
        format!(
            "written as float32 values, checked on exactly those: {} vertices broke the check after rounding, {} moved to a neighbouring float32 value in {} rounds (largest move {:.2e}); valid solid: {}",
            solid.snap.problem_vertices,
            solid.snap.vertices_moved,
            solid.snap.rounds,
            solid.snap.max_displacement,
            solid.check.is_valid_solid()
        ),
        format!(
            "time ms: load {ms_load:.0}, delaunay {:.0}, costs {:.0}, labels {:.0}, maxflow {:.0}, repair {:.0}, output {:.0} (extraction {:.0}), snap + check + write {ms_write:.0}",
            s.ms_delaunay, s.ms_costs, s.ms_labels, s.ms_maxflow, s.ms_repair, s.ms_output, s.ms_total()
        ),
    ];
    print_lines(&lines)
}
