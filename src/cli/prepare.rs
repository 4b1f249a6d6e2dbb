//! `qemesh prepare`: turn a folder of OBJ/PLY files or a ShapeNet Core v1 root into a
//! dataset (one safetensors file per shape, a manifest, train/test/val splits), and
//! `qemesh prepare --merge DIR` / `qemesh data merge DIR` to merge shard manifests.
use crate::data::prepare::{merge, run, PrepareOptions, RunOptions};
use crate::data::synth::Category;
use crate::data::targets::TargetOptions;
use crate::{Error, Result};
use std::io::IsTerminal;
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct PrepareArgs {
    /// A folder of OBJ/PLY files (searched recursively) or a ShapeNet Core v1 root.
    #[arg(long, required_unless_present = "merge")]
    pub input: Option<PathBuf>,
    /// Only this category (word or synset id).
    #[arg(long)]
    pub category: Option<Category>,
    /// Grid cells per axis: 32, 64 or 128 (other positive values work too).
    #[arg(long, default_value_t = 64)]
    pub resolution: usize,
    /// Output folder.
    #[arg(long, required_unless_present = "merge")]
    pub out: Option<PathBuf>,
    /// I/N: prepare only shapes whose index in the sorted source list is I mod N.
    #[arg(long, value_parser = parse_shard)]
    pub shard: Option<(usize, usize)>,
    /// Worker threads (one shape per thread).
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    /// SDF truncation band in cells (values are clamped to ±band·h).
    #[arg(long, default_value_t = 4.0)]
    pub truncation: f64,
    /// Surface samples per shape (default 100k·(N/32)²).
    #[arg(long)]
    pub samples: Option<usize>,
    /// PoNQ points per active cell.
    #[arg(long, default_value_t = 4)]
    pub k: usize,
    /// Occupancy query points per shape.
    #[arg(long, default_value_t = 16384)]
    pub occupancy_points: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Folder with train.txt / test.txt / val.txt of shape ids (e.g. the IM-NET lists)
    /// instead of the 70/20/10 hash split.
    #[arg(long)]
    pub split_lists: Option<PathBuf>,
    /// Keep face orientation as in the files (by default it is made consistent per patch
    /// and outward before the winding-number sign).
    #[arg(long)]
    pub no_orient: bool,
    /// Keep samples on faces buried inside other parts and on walls where parts touch (by
    /// default the outer-surface filter that `remesh` uses drops them, so the targets
    /// describe the solid's outer surface).
    #[arg(long)]
    pub keep_inner_samples: bool,
    /// Merge the shard manifests in this dataset folder and write the splits.
    #[arg(long, conflicts_with_all = ["input", "out", "shard"])]
    pub merge: Option<PathBuf>,
}

pub(super) fn parse_shard(s: &str) -> std::result::Result<(usize, usize), String> {
    let (i, n) = s.split_once('/').ok_or("expected I/N, e.g. 3/16")?;
    let i: usize = i
        .trim()
        .parse()
        .map_err(|_| format!("bad shard index '{i}'"))?;
    let n: usize = n
        .trim()
        .parse()
        .map_err(|_| format!("bad shard count '{n}'"))?;
    if n == 0 || i >= n {
        return Err(format!("shard {i}/{n}: need 0 <= I < N"));
    }
    Ok((i, n))
}

pub fn run_merge(dir: &std::path::Path, split_lists: Option<&std::path::Path>) -> Result<()> {
    let (m, shards) = merge(dir, split_lists)?;
    eprintln!(
        "merged {} shards: {} shapes, {} failures -> {}",
        shards,
        m.shapes.len(),
        m.failures.len(),
        dir.join("manifest.json").display()
    );
    Ok(())
}

pub fn run_prepare(args: PrepareArgs) -> Result<()> {
    if let Some(dir) = &args.merge {
        return run_merge(dir, args.split_lists.as_deref());
    }
    let (Some(input), Some(out)) = (args.input, args.out) else {
        return Err(Error::config(
            "prepare needs --input and --out (or --merge DIR)",
        ));
    };
    if !(args.truncation > 0.0) {
        return Err(Error::config("--truncation must be positive"));
    }
    let opts = RunOptions {
        input,
        out,
        category: args.category,
        shard: args.shard.unwrap_or((0, 1)),
        jobs: args.jobs,
        prepare: PrepareOptions {
            resolution: args.resolution,
            truncation_cells: args.truncation,
            samples: args.samples,
            seed: args.seed,
            orient: !args.no_orient,
            outer_surface_only: !args.keep_inner_samples,
            targets: TargetOptions {
                k: args.k,
                occupancy_points: args.occupancy_points,
                ..Default::default()
            },
            ..Default::default()
        },
        split_lists: args.split_lists,
        progress: std::io::stderr().is_terminal(),
    };
    let s = run(&opts)?;
    let done = s.prepared.max(1) as f64;
    let t = &s.times;
    eprintln!(
        "prepare: {} shapes: {} prepared, {} skipped (already done), {} failed in {:.1} s ({:.2} s per prepared shape per job: \
         distance {:.2}, winding {:.2}, sampling {:.2}, outer filter {:.2}, targets {:.2}); manifest {}",
        s.total,
        s.prepared,
        s.skipped,
        s.failures.len(),
        s.wall.as_secs_f64(),
        t.total().as_secs_f64() / done,
        t.distance.as_secs_f64() / done,
        t.winding.as_secs_f64() / done,
        t.sampling.as_secs_f64() / done,
        t.outer.as_secs_f64() / done,
        t.targets.as_secs_f64() / done,
        s.manifest.display()
    );
    for f in &s.failures {
        eprintln!("  failed: {}", f.reason);
    }
    Ok(())
}
