//! `qemesh remesh`: import → normalize → samples → ground-truth PoNQ → watertight
//! extraction → write, with the mesh check's summary (and quality figures on --report).
use crate::data::remesh::{reference_samples, remesh_normalized, RemeshOptions};
use crate::geometry::io::load_mesh;
use crate::geometry::normalize::normalize_mesh;
use crate::ponq::check::MeshCheck;
use crate::ponq::extract::ExtractOptions;
use crate::ponq::fit::FitOptions;
use crate::ponq::metrics::{metrics_against, points_chamfer, MetricOptions};
use crate::{Error, Result};
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args, Debug)]
pub struct RemeshArgs {
    /// Input mesh (.obj or .ply). Without --input or --synth, a built-in procedural chair
    /// (seed 0) is remeshed, so the pipeline runs with no data at hand.
    #[arg(long, conflicts_with = "synth")]
    pub input: Option<PathBuf>,
    /// Remesh a built-in procedural shape of this category instead of a file
    /// (airplane, car, chair, rifle, table).
    #[arg(long)]
    pub synth: Option<crate::data::synth::Category>,
    /// Seed of the procedural shape (with --synth or the built-in default).
    #[arg(long, default_value_t = 0)]
    pub synth_seed: u64,
    /// Grid resolution N (cells per axis): 32, 64 or 128 (any value in 4..=256 works).
    #[arg(long, default_value_t = 64)]
    pub resolution: usize,
    /// PoNQ points per active cell.
    #[arg(long, default_value_t = 4)]
    pub k: usize,
    /// PoNQ-lite: one merged QEM vertex per cell (extraction at g = N/2).
    #[arg(long)]
    pub lite: bool,
    /// Output mesh (.obj or .ply).
    #[arg(long)]
    pub output: PathBuf,
    /// Keep the output in the [-1, 1] frame instead of the input's coordinates.
    #[arg(long)]
    pub normalized: bool,
    /// Print Chamfer distance, normal consistency and F-score against the input.
    #[arg(long)]
    pub report: bool,
    /// Surface samples for the fit (default 100k·(N/32)²).
    #[arg(long)]
    pub samples: Option<usize>,
    /// Seed of the sampling and the fit.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Lloyd iterations of the K seeds per cell (0 = farthest-point seeds only).
    #[arg(long, default_value_t = 3)]
    pub lloyd: usize,
    /// Seed only "inside" tets (the published PoNQ rule); default seeds both sides.
    #[arg(long)]
    pub no_outside_seeding: bool,
    /// Fit the PoNQ to every sampled face, also faces buried inside the solid (by
    /// default only the outer surface of the union of the input's parts is used).
    #[arg(long)]
    pub keep_inner_surfaces: bool,
    /// Skip the manifold repair (output closed but possibly with singular edges/vertices).
    #[arg(long)]
    pub no_manifold_repair: bool,
}

/// Write `lines` to stdout, one `writeln!` each. A closed pipe (`qemesh check M | head`)
/// ends the output quietly instead of panicking as `println!` would; other write errors
/// are reported.
pub fn print_lines(lines: &[String]) -> Result<()> {
    use std::io::Write;
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    let written = lines
        .iter()
        .try_for_each(|l| writeln!(out, "{l}"))
        .and_then(|_| out.flush());
    match written {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => {
            Err(Error::io("<standard output>", e))
        }
        _ => Ok(()),
    }
}

pub fn summary_line(c: &MeshCheck) -> String {
    let genus: Vec<String> = c
        .per_component
        .iter()
        .map(|p| p.genus.map_or("-".into(), |g| g.to_string()))
        .collect();
    format!(
        "{} vertices, {} faces, {} component(s) (genus {}), closed {}, edge-manifold {}, vertex-manifold {}, self-intersecting {} ({} pairs), volume {:.6} ({})",
        c.vertices,
        c.faces,
        c.components,
        genus.join(","),
        c.closed,
        c.edge_manifold,
        c.vertex_manifold,
        c.self_intersecting,
        c.intersecting_pairs,
        c.signed_volume,
        if c.outward { "outward" } else { "NOT outward" }
    )
}

pub fn run(args: RemeshArgs) -> Result<()> {
    if !(4..=256).contains(&args.resolution) {
        return Err(Error::config(format!(
            "--resolution {} is out of range (use 32, 64 or 128)",
            args.resolution
        )));
    }
    if !(1..=64).contains(&args.k) {
        return Err(Error::config(format!(
            "--k {} is out of range 1..=64",
            args.k
        )));
    }
    let t = Instant::now();
    let (input, input_name) = match &args.input {
        Some(path) => {
            let mesh = load_mesh(path)?;
            mesh.validate().map_err(|e| e.in_file(path))?;
            (mesh, path.display().to_string())
        }
        None => {
            let category = args.synth.unwrap_or(crate::data::synth::Category::Chair);
            let mesh = crate::data::synth::generate(category, args.synth_seed);
            (
                mesh,
                format!("built-in {category} (seed {})", args.synth_seed),
            )
        }
    };
    let mut normalized_input = input.clone();
    let norm = normalize_mesh(
        &mut normalized_input,
        crate::geometry::normalize::DEFAULT_MARGIN,
    );
    let ms_load = t.elapsed().as_secs_f64() * 1e3;
    let opts = RemeshOptions {
        grid_n: args.resolution,
        k: args.k,
        lite: args.lite,
        samples: args.samples,
        seed: args.seed,
        outer_surface_only: !args.keep_inner_surfaces,
        fit: FitOptions {
            lloyd_iterations: args.lloyd,
            ..Default::default()
        },
        extract: ExtractOptions {
            seed_outside: !args.no_outside_seeding,
            repair_manifold: !args.no_manifold_repair,
            ..Default::default()
        },
    };
    let r = remesh_normalized(&normalized_input, &opts);
    if r.mesh.triangles.is_empty() {
        return Err(Error::input(format!(
            "{}: {}",
            input_name,
            crate::ponq::diagnose::empty_remesh_reason(&input, &normalized_input)
        )));
    }
    let mut out = r.mesh.clone();
    if !args.normalized {
        norm.invert_mesh(&mut out);
    }
    let t = Instant::now();
    // snapped to float32, repaired where snapping broke it, checked on exactly the
    // coordinates written (the check's time is part of the save)
    let written = crate::ponq::snap::write_solid(&args.output, &out)?;
    let check = written.check;
    let ms_save = t.elapsed().as_secs_f64() * 1e3;
    let s = &r.stats;
    let mut lines = vec![format!(
        "{}: {}",
        args.output.display(),
        summary_line(&check)
    )];
    lines.push(format!(
        "PoNQ {}³ K={}{}: {} points, {} tets ({} free), {} zero normals; repair: {} singular edges, {} singular vertices fixed in {} rounds ({} tets by the fallback), {} spurious components dropped",
        args.resolution,
        args.k,
        if args.lite { " lite" } else { "" },
        s.points,
        s.tets,
        s.free_tets,
        s.zero_normal_points,
        s.repair.singular_edges_fixed,
        s.repair.singular_vertices_fixed,
        s.repair.rounds,
        s.repair.fallback_removals,
        s.dropped_components
    ));
    lines.push(format!(
        "time ms: load {:.0}, sample {:.0}, outer-surface filter {:.0} ({} samples removed), fit {:.0}, delaunay {:.0}, costs {:.0}, labels {:.0}, maxflow {:.0}, repair {:.0}, output {:.0} (extraction {:.0}), float32 snap + check + save {:.0}",
        ms_load, r.ms_sample, r.ms_filter, r.removed_inner_samples, r.ms_fit, s.ms_delaunay, s.ms_costs, s.ms_labels, s.ms_maxflow, s.ms_repair, s.ms_output, s.ms_total(), ms_save
    ));
    if args.report {
        let t = Instant::now();
        let mopts = MetricOptions::default();
        let ref_samples = reference_samples(
            &normalized_input,
            mopts.samples,
            opts.outer_surface_only,
            args.seed ^ 0xfeed,
        );
        let m = metrics_against(&ref_samples, &r.mesh, &mopts, args.seed ^ 0x5eed);
        // the points the extraction used (PoNQ-lite merges the K points of a cell)
        let own = if args.lite {
            points_chamfer(
                &crate::ponq::extract::ExtractInput::lite_from_ponq(&r.ponq).points,
                &ref_samples,
            )
        } else {
            points_chamfer(&r.ponq.points, &ref_samples)
        };
        lines.push(format!(
            "report ([-1,1] frame, {} samples each way{}): Chamfer (squared, both ways summed) {:.4e} (the PoNQ points' own: {:.4e}), normal consistency {:.4}, F-score@{} {:.4} (precision {:.4}, recall {:.4}), faces {} ({:.0} ms)",
            mopts.samples,
            if opts.outer_surface_only { ", input restricted to its outer surface" } else { "" },
            m.chamfer,
            own,
            m.normal_consistency,
            mopts.f_threshold,
            m.f_score,
            m.precision,
            m.recall,
            check.faces,
            t.elapsed().as_secs_f64() * 1e3
        ));
    }
    print_lines(&lines)
}
