//! `qemesh eval`: the paper's table (MMD / COV / 1-NNA × CD, EMD, LFD, JSD, mesh rates)
//! for a folder of generated shapes against reference shapes.
use crate::eval::matrix::{shared_gpu, DistanceBackend};
use crate::eval::pipeline::{
    evaluate_with, EmdVariant, EvalConfig, Matrices, MetricSet, Phase, Progress,
};
use crate::eval::shapes::Normalize;
use crate::{Error, Result};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// Folder of generated shapes: meshes (.obj, .ply) or point clouds (.npy N×3, vertex-only .ply).
    #[arg(long)]
    pub generated: PathBuf,
    /// Folder of reference shapes, or a folder made by `qemesh prepare`.
    #[arg(long)]
    pub reference: PathBuf,
    /// Split of prepared reference data (default test).
    #[arg(long)]
    pub split: Option<String>,
    /// Comma-separated metrics: cd, emd, lfd, jsd, mesh.
    #[arg(long, default_value = "cd,emd,lfd,jsd,mesh")]
    pub metrics: String,
    /// Write every number and the protocol as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Points sampled per mesh.
    #[arg(long, default_value_t = 2048)]
    pub points: usize,
    /// Sampling seed (each shape's stream is derived from it and its file name).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// unit ([-0.5, 0.5]), minus-one-one ([-1, 1]) or none. Default: meshes unit, point clouds as given.
    #[arg(long)]
    pub normalize: Option<String>,
    /// approx (approxmatch, the field's number) or exact (assignment; ≤ 1024 points).
    #[arg(long, default_value = "approx")]
    pub emd: String,
    /// Where the CD / EMD distance matrices run: auto (the GPU kernels when the adapter is a
    /// real GPU, the CPU code when it runs on the CPU, like lavapipe, where the CPU code is
    /// faster), gpu (the WGSL kernels on whatever adapter; falls back to the CPU with a
    /// warning when there is none) or cpu (all cores).
    #[arg(long, default_value = "auto")]
    pub device: String,
    /// Do not read or write the sampled-cloud cache (<dir>/.qemesh-eval-cache).
    #[arg(long)]
    pub no_cache: bool,
    /// Where reference meshes are sampled: all (every face, the published protocol and the
    /// default, so figures compare with the papers') or outer (the outer surface only, with
    /// the filter `prepare` uses: faces buried inside another closed part and walls in
    /// contact are dropped). Sources made of overlapping parts, as the procedural shapes
    /// are, put samples on buried faces that no watertight generator can reach; `outer`
    /// scores against what a solid's surface can be. Generated shapes are always sampled
    /// on every face.
    #[arg(long, default_value = "all")]
    pub reference_surface: String,
    /// Compute only the rows i ≡ I (mod N) of every distance matrix (one job of N, each on
    /// its own machine or core set) and write them to PARTIALS/eval.shard-I-of-N.json; no
    /// scores. `--merge` then reads all N and reports what one run would.
    #[arg(long, value_name = "I/N", value_parser = super::prepare::parse_shard,
          requires = "partials", conflicts_with_all = ["merge", "json"])]
    pub shard: Option<(usize, usize)>,
    /// Take the distance matrices from the shards' partial files in PARTIALS (same
    /// shapes, metrics and protocol, checked) instead of computing them.
    #[arg(long, requires = "partials")]
    pub merge: bool,
    /// Folder of the partial matrices of `--shard` and `--merge`.
    #[arg(long, value_name = "DIR")]
    pub partials: Option<PathBuf>,
}

struct Bars {
    multi: MultiProgress,
}

struct Bar(ProgressBar);

impl Phase for Bar {
    fn inc(&self, n: u64) {
        self.0.inc(n);
    }
    fn finish(&self) {
        self.0.finish();
    }
}

impl Progress for Bars {
    fn phase(&self, label: &str, total: u64) -> Box<dyn Phase + '_> {
        let bar = self.multi.add(ProgressBar::new(total));
        let style =
            ProgressStyle::with_template("{msg:<26} [{bar:30}] {pos}/{len} {per_sec} ETA {eta}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> ");
        bar.set_style(style);
        bar.set_message(label.to_string());
        Box::new(Bar(bar))
    }
    fn note(&self, message: &str) {
        let _ = self.multi.println(format!("warning: {message}"));
    }
}

pub fn run(args: EvalArgs) -> Result<()> {
    let emd = match args.emd.as_str() {
        "approx" => EmdVariant::Approx,
        "exact" => EmdVariant::Exact,
        other => {
            return Err(Error::config(format!(
                "--emd {other}: expected approx or exact"
            )))
        }
    };
    let metrics = MetricSet::parse(&args.metrics)?;
    let backend = match args.device.as_str() {
        "cpu" => DistanceBackend::Cpu,
        // Only CD and EMD use the device; don't open one for the other metrics.
        "gpu" | "auto" if !(metrics.cd || metrics.emd) => DistanceBackend::Cpu,
        "auto" => match shared_gpu() {
            Ok(gpu) if gpu.info().device_type != wgpu::DeviceType::Cpu => {
                eprintln!(
                    "distances on {} ({:?})",
                    gpu.info().name,
                    gpu.info().backend
                );
                DistanceBackend::Gpu
            }
            // measured on 2 cores (docs/evaluation.md): the CPU code is 1.6-1.8x
            // faster than the same kernels on lavapipe
            Ok(_) => {
                eprintln!("distances on the CPU (the adapter runs on the CPU; --device gpu forces the kernels)");
                DistanceBackend::Cpu
            }
            Err(e) => {
                eprintln!("distances on the CPU (no GPU adapter: {e})");
                DistanceBackend::Cpu
            }
        },
        "gpu" => match shared_gpu() {
            Ok(gpu) => {
                eprintln!(
                    "distances on {} ({:?})",
                    gpu.info().name,
                    gpu.info().backend
                );
                if gpu.info().device_type == wgpu::DeviceType::Cpu {
                    // measured on 2 cores (docs/evaluation.md): the CPU code is 1.6-1.8x faster than lavapipe
                    eprintln!(
                        "note: this adapter runs on the CPU; --device cpu computes the same CD / EMD matrices faster here"
                    );
                }
                DistanceBackend::Gpu
            }
            Err(e) => {
                eprintln!(
                    "warning: --device gpu: {e}\nwarning: computing the CD / EMD matrices on the CPU instead (about 15 minutes on 2 cores for 200 vs 200)"
                );
                DistanceBackend::Cpu
            }
        },
        other => {
            return Err(Error::config(format!(
                "--device {other}: expected auto, gpu or cpu"
            )))
        }
    };
    let config = EvalConfig {
        generated: args.generated,
        reference: args.reference,
        split: args.split,
        metrics,
        points: args.points,
        seed: args.seed,
        normalize: args
            .normalize
            .as_deref()
            .map(Normalize::parse)
            .transpose()?,
        emd,
        use_cache: !args.no_cache,
        backend,
        reference_outer_surface: match args.reference_surface.as_str() {
            "all" => false,
            "outer" => true,
            other => {
                return Err(Error::config(format!(
                    "--reference-surface {other}: expected all or outer"
                )))
            }
        },
    };
    let bars = Bars {
        multi: MultiProgress::new(),
    };
    if args.partials.is_some() && args.shard.is_none() && !args.merge {
        return Err(Error::config(
            "--partials DIR is where --shard I/N writes and --merge reads partial matrices: \
             give one of them",
        ));
    }
    let source = match (args.shard, args.merge, &args.partials) {
        (Some((i, n)), _, _) => Matrices::Shard(i, n),
        (None, true, Some(dir)) => Matrices::Merge(dir.clone()),
        _ => Matrices::Compute,
    };
    let done = evaluate_with(&config, &bars, &source)?;
    if let (Some(shard), Some(dir)) = (args.shard, &args.partials) {
        let path =
            crate::eval::shard::write_partial(dir, shard, &done.fingerprint, &done.computed)?;
        println!(
            "wrote {} (rows i mod {} = {} of {} distance matrices); when every shard is done: \
             qemesh eval ... --merge --partials {}",
            path.display(),
            shard.1,
            shard.0,
            done.computed.len(),
            dir.display()
        );
        return Ok(());
    }
    let report = done.report;
    let p = &report.protocol;
    println!(
        "generated: {} shapes ({} failed), reference: {} shapes ({} failed, surface {}); {} points, normalization {}, EMD {}",
        p["generated"]["count"], p["generated"]["failed"], p["reference"]["count"], p["reference"]["failed"],
        p["reference"]["surface"],
        p["points"], p["normalize_meshes"], p["emd"]
    );
    print!("{}", report.table());
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&report.to_json())
            .map_err(|e| Error::config(format!("JSON: {e}")))?;
        crate::error::write_atomic(path, text.as_bytes())?;
        println!("wrote {}", path.display());
    }
    Ok(())
}
