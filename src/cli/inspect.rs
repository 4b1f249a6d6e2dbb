//! `qemesh inspect FILE`: what a prepared dataset file holds.
use crate::data::dataset::ShapeRecord;
use crate::Result;
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct InspectArgs {
    /// A prepared .safetensors shape file.
    pub file: PathBuf,
}

pub fn run(args: InspectArgs) -> Result<()> {
    let bytes = std::fs::read(&args.file).map_err(|e| crate::Error::io(&args.file, e))?;
    let rec = ShapeRecord::from_bytes(&bytes).map_err(|e| e.in_file(&args.file))?;
    let m = &rec.meta;
    println!(
        "{}: qemesh dataset file, format version {}",
        args.file.display(),
        m.format_version
    );
    println!("  shape id      {}", m.shape_id);
    println!("  source        {}", m.source);
    println!("  category      {}", m.category.as_deref().unwrap_or("-"));
    println!(
        "  normalization center [{:.6}, {:.6}, {:.6}], scale {:.6} (margin {})",
        m.normalization.center[0],
        m.normalization.center[1],
        m.normalization.center[2],
        m.normalization.scale,
        m.margin
    );
    println!(
        "  resolution    {}^3 cells, SDF truncated at ±{} cells, K = {}, seed {}",
        m.resolution, m.truncation_cells, m.k, m.seed
    );
    println!(
        "  mesh          {} vertices, {} faces; {} samples, {} active cells, {} occupancy points",
        m.counts.vertices,
        m.counts.faces,
        m.counts.samples,
        m.counts.active_cells,
        m.counts.occupancy_points
    );
    println!(
        "  orientation   {}",
        if m.oriented {
            format!(
                "repaired: {} faces flipped, {} duplicate faces dropped",
                m.counts.faces_flipped, m.counts.duplicate_faces_removed
            )
        } else {
            "as in the file".to_string()
        }
    );
    println!(
        "  samples       {} drawn, {} buried inside other parts {}",
        m.counts.samples_requested,
        m.counts.inner_samples_removed,
        if m.outer_surface_only {
            "(dropped)"
        } else {
            "(filter off)"
        }
    );
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| crate::Error::bad_file(&args.file, e.to_string()))?;
    println!("  tensors:");
    for name in crate::data::dataset::TENSOR_NAMES {
        if let Ok(t) = st.tensor(name) {
            println!("    {name:<16} {:?} {:?}", t.dtype(), t.shape());
        }
    }
    let inside = rec.sdf.iter().filter(|&&d| d < 0.0).count();
    let (lo, hi) = rec
        .sdf
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &d| {
            (a.min(d), b.max(d))
        });
    println!(
        "  sdf           {inside} of {} corners inside, range [{lo:.4}, {hi:.4}]",
        rec.sdf.len()
    );
    let occ = rec.occ_targets.iter().filter(|&&t| t == 1).count();
    println!(
        "  occupancy     {occ} of {} query points in occupied cells",
        rec.occ_targets.len()
    );
    Ok(())
}
