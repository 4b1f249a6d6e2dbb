//! The whole evaluation: load both sets, build the distance matrices, compute the metrics.
//! `qemesh eval` is a thin wrapper around [`evaluate`].
use super::distance::Cloud;
use super::lfd::{lfd_distance, lfd_features, LfdFeatures};
use super::matrix::{
    cloud_matrix_rows, owns_row, pairwise_rows, parallel_map, DistMatrix, DistanceBackend,
    PointDistance, RowShard,
};
use super::metrics::{jsd_sets, mmd_cov, one_nna};
use super::prepared::{is_prepared, split_sources};
use super::report::{EvalReport, SetScores};
use super::shapes::{
    list_shape_files, load_shapes, CloudParams, LoadFailure, Normalize, Shape, ShapeKind,
};
use crate::{Error, Result};
use std::path::PathBuf;
use std::time::Instant;

/// Exact EMD is O(n³) per pair: refuse clouds it would take minutes per pair on.
pub const EXACT_EMD_MAX_POINTS: usize = 1024;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EmdVariant {
    Approx,
    Exact,
}

/// Which metrics to compute.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MetricSet {
    pub cd: bool,
    pub emd: bool,
    pub lfd: bool,
    pub jsd: bool,
    pub mesh: bool,
}

impl MetricSet {
    pub fn all() -> Self {
        MetricSet {
            cd: true,
            emd: true,
            lfd: true,
            jsd: true,
            mesh: true,
        }
    }
    /// Parse a comma-separated list such as `cd,emd,jsd`.
    pub fn parse(list: &str) -> Result<Self> {
        let mut m = MetricSet {
            cd: false,
            emd: false,
            lfd: false,
            jsd: false,
            mesh: false,
        };
        for item in list.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            match item {
                "cd" => m.cd = true,
                "emd" => m.emd = true,
                "lfd" => m.lfd = true,
                "jsd" => m.jsd = true,
                "mesh" => m.mesh = true,
                other => {
                    return Err(Error::config(format!(
                        "--metrics: unknown metric {other:?} (expected cd, emd, lfd, jsd, mesh)"
                    )))
                }
            }
        }
        if m == (MetricSet {
            cd: false,
            emd: false,
            lfd: false,
            jsd: false,
            mesh: false,
        }) {
            return Err(Error::config("--metrics: no metric given"));
        }
        Ok(m)
    }
    fn names(&self) -> Vec<&'static str> {
        [
            ("cd", self.cd),
            ("emd", self.emd),
            ("lfd", self.lfd),
            ("jsd", self.jsd),
            ("mesh", self.mesh),
        ]
        .iter()
        .filter(|(_, on)| *on)
        .map(|(n, _)| *n)
        .collect()
    }
}

#[derive(Clone, Debug)]
pub struct EvalConfig {
    pub generated: PathBuf,
    /// A folder of shapes, or a folder made by `qemesh prepare` (then `split` picks the shapes).
    pub reference: PathBuf,
    pub split: Option<String>,
    pub metrics: MetricSet,
    pub points: usize,
    pub seed: u64,
    /// None: meshes to [-0.5, 0.5], point clouds as given. Some: both as asked.
    pub normalize: Option<Normalize>,
    pub emd: EmdVariant,
    pub use_cache: bool,
    pub backend: DistanceBackend,
    /// Sample reference meshes on their outer surface only (`CloudParams::outer_surface`).
    pub reference_outer_surface: bool,
}

/// Progress reporting for the long phases (the CLI draws bars; tests pass [`NoProgress`]).
pub trait Progress: Sync {
    fn phase(&self, label: &str, total: u64) -> Box<dyn Phase + '_>;
    /// A line for the user (skipped files...).
    fn note(&self, message: &str);
}
pub trait Phase: Sync {
    fn inc(&self, n: u64);
    fn finish(&self);
}

pub struct NoProgress;
struct NoPhase;
impl Phase for NoPhase {
    fn inc(&self, _: u64) {}
    fn finish(&self) {}
}
impl Progress for NoProgress {
    fn phase(&self, _: &str, _: u64) -> Box<dyn Phase + '_> {
        Box::new(NoPhase)
    }
    fn note(&self, _: &str) {}
}

fn failures_json(f: &[LoadFailure]) -> serde_json::Value {
    serde_json::Value::Array(
        f.iter()
            .map(|x| serde_json::json!({"file": x.path.display().to_string(), "error": x.error}))
            .collect(),
    )
}

/// Three matrices (gen×ref, gen×gen, ref×ref) and the set scores from them.
/// Where [`evaluate_with`] takes its distance matrices from.
#[derive(Clone, Debug, Default)]
pub enum Matrices {
    /// Compute every matrix (one process).
    #[default]
    Compute,
    /// Compute the rows i ≡ I (mod N) of every matrix and hand them back, no scores
    /// (`eval --shard I/N`).
    Shard(usize, usize),
    /// The whole matrices, merged from the shards' partial files in this folder
    /// (`eval --merge`; [`super::shard::merge_partials`]).
    Merge(PathBuf),
}

/// Merged matrices by name (`"<metric>/gen_ref"`, `"/gen_gen"`, `"/ref_ref"`).
type Merged = std::collections::BTreeMap<String, DistMatrix>;

impl Matrices {
    fn shard(&self) -> RowShard {
        match self {
            Matrices::Shard(i, n) => Some((*i, *n)),
            _ => None,
        }
    }
}

/// Pairs of an `n` × `m` matrix that a shard computes (for progress bars).
fn pairs_of(n: usize, m: usize, symmetric: bool, shard: RowShard) -> u64 {
    (0..n)
        .filter(|&i| owns_row(shard, i))
        .map(|i| (if symmetric { m - i - 1 } else { m }) as u64)
        .sum()
}

/// The matrix function of a metric: (generated rows?, reference columns?, rows, progress).
type MatrixFn<'a> = dyn Fn(bool, bool, RowShard, &(dyn Fn(u64) + Sync)) -> Result<DistMatrix> + 'a;

/// A metric's MMD / COV / 1-NNA from its three matrices (computed, or merged); `None` for
/// a shard, whose rows go to `computed`.
fn set_scores(
    label: &str,
    progress: &dyn Progress,
    (n_gen, n_ref): (usize, usize),
    matrix: &MatrixFn,
    source: &Matrices,
    merged: Option<&Merged>,
    computed: &mut Vec<(String, DistMatrix)>,
) -> Result<Option<SetScores>> {
    // (generated rows?, reference columns?, name) selects the pair of sets
    let which = [
        (true, true, "gen_ref"),
        (true, false, "gen_gen"),
        (false, true, "ref_ref"),
    ];
    let mut got = Vec::with_capacity(3);
    if let Some(all) = merged {
        for (_, _, part) in which {
            let name = format!("{label}/{part}");
            let m = all.get(&name).ok_or_else(|| {
                Error::config(format!("the merged partials hold no {name} matrix"))
            })?;
            got.push(m.clone());
        }
    } else {
        let shard = source.shard();
        let total = pairs_of(n_gen, n_ref, false, shard)
            + pairs_of(n_gen, n_gen, true, shard)
            + pairs_of(n_ref, n_ref, true, shard);
        let phase = progress.phase(label, total);
        let tick = |n| phase.inc(n);
        for (rows_gen, cols_ref, _) in which {
            got.push(matrix(rows_gen, cols_ref, shard, &tick)?);
        }
        phase.finish();
    }
    if let Matrices::Shard(..) = source {
        for ((_, _, part), m) in which.iter().zip(got) {
            computed.push((format!("{label}/{part}"), m));
        }
        return Ok(None);
    }
    let (gen_ref, gen_gen, ref_ref) = (&got[0], &got[1], &got[2]);
    let mc = mmd_cov(gen_ref)?;
    Ok(Some(SetScores {
        mmd: mc.mmd,
        cov: mc.cov,
        nna: one_nna(gen_gen, ref_ref, gen_ref)?,
    }))
}

fn lfd_set_features(shapes: &[Shape], progress: &dyn Progress, label: &str) -> Vec<LfdFeatures> {
    let phase = progress.phase(label, shapes.len() as u64);
    let features = parallel_map(
        shapes,
        |s| lfd_features(s.mesh.as_ref().expect("meshes were kept for LFD")),
        &|n| phase.inc(n),
    );
    phase.finish();
    features
}

/// Run the evaluation described by `config`.
pub fn evaluate(config: &EvalConfig, progress: &dyn Progress) -> Result<EvalReport> {
    Ok(evaluate_with(config, progress, &Matrices::Compute)?.report)
}

/// What [`evaluate_with`] produced.
pub struct Evaluation {
    /// The report (of a shard: its protocol, no scores).
    pub report: EvalReport,
    /// A shard's rows of every matrix.
    pub computed: Vec<(String, DistMatrix)>,
    /// What every shard of this evaluation and its merge share: the metrics, the
    /// protocol's settings and the loaded shapes in order.
    pub fingerprint: serde_json::Value,
}

/// [`evaluate`] with the matrices from `source`: computed whole, a shard's rows (no
/// scores, JSD or mesh rates), or merged from the shards.
pub fn evaluate_with(
    config: &EvalConfig,
    progress: &dyn Progress,
    source: &Matrices,
) -> Result<Evaluation> {
    let started = Instant::now();
    let (params, ref_params) = cloud_params(config);
    if config.points == 0 {
        return Err(Error::config("--points must be at least 1"));
    }
    let sets = load_sets(config, progress, &params, &ref_params)?;
    let mut timings = serde_json::Map::new();
    timings.insert("load".into(), started.elapsed().as_secs_f64().into());
    let fingerprint = fingerprint_of(config, &params, &sets);
    let merged: Option<Merged> = match source {
        Matrices::Merge(dir) => Some(super::shard::merge_partials(dir, &fingerprint)?),
        _ => None,
    };
    let mut run = Scoring {
        config,
        progress,
        source,
        merged,
        sizes: (sets.generated.len(), sets.reference.len()),
        computed: Vec::new(),
        notes: Vec::new(),
        timings,
    };
    let mut report = EvalReport {
        nna_ideal: super::metrics::nna_ideal(sets.generated.len(), sets.reference.len()),
        ..Default::default()
    };
    point_cloud_scores(&mut run, &sets, &mut report)?;
    if config.metrics.lfd {
        lfd_scores(&mut run, &sets, &mut report)?;
    }
    // JSD and the mesh rates need whole sets, which a shard does not score
    let sharded = matches!(source, Matrices::Shard(..));
    if config.metrics.jsd && !sharded {
        let t = Instant::now();
        let g: Vec<&[[f32; 3]]> = sets.generated.iter().map(|s| s.points.as_slice()).collect();
        let r: Vec<&[[f32; 3]]> = sets.reference.iter().map(|s| s.points.as_slice()).collect();
        report.jsd = Some(jsd_sets(&g, &r)?);
        run.timed("jsd", t);
    }
    if config.metrics.mesh && !sharded {
        mesh_rates(&mut run, &sets, &mut report);
    }
    run.timed("total", started);
    report.protocol = protocol_json(config, &params, &sets, source, &run.notes, run.timings);
    Ok(Evaluation {
        report,
        computed: run.computed,
        fingerprint,
    })
}

/// How the generated and the reference shapes are sampled (the reference may be sampled
/// on its outer surface only).
fn cloud_params(config: &EvalConfig) -> (CloudParams, CloudParams) {
    let params = CloudParams {
        points: config.points,
        seed: config.seed,
        mesh_normalize: config.normalize.unwrap_or(Normalize::Unit),
        cloud_normalize: config.normalize.unwrap_or(Normalize::None),
        outer_surface: false,
    };
    let ref_params = CloudParams {
        outer_surface: config.reference_outer_surface,
        ..params
    };
    (params, ref_params)
}

/// Both sets, loaded, and what failed to load.
struct Sets {
    generated: Vec<Shape>,
    gen_failures: Vec<LoadFailure>,
    reference: Vec<Shape>,
    ref_failures: Vec<LoadFailure>,
    /// Where the reference's files came from, for the report.
    ref_source: String,
}

/// The reference's files: a prepared folder's split (its missing sources are failures),
/// or every shape file of a plain folder; and how they were found.
fn reference_files(config: &EvalConfig) -> Result<(Vec<PathBuf>, String, Vec<LoadFailure>)> {
    let mut failures = Vec::new();
    if is_prepared(&config.reference) {
        let split = config.split.clone().unwrap_or_else(|| "test".to_string());
        let mut files = Vec::new();
        for r in split_sources(&config.reference, &split)? {
            match r {
                Ok(p) => files.push(p),
                Err((path, error)) => failures.push(LoadFailure { path, error }),
            }
        }
        return Ok((files, format!("prepared data, split {split}"), failures));
    }
    if let Some(split) = &config.split {
        return Err(Error::config(format!(
            "--split {split}: {} is a plain folder (no manifest.json or split files)",
            config.reference.display()
        )));
    }
    Ok((
        list_shape_files(&config.reference)?,
        "folder".to_string(),
        failures,
    ))
}

/// Load both sets (with a progress phase each), note every file skipped, and refuse an
/// empty set.
fn load_sets(
    config: &EvalConfig,
    progress: &dyn Progress,
    params: &CloudParams,
    ref_params: &CloudParams,
) -> Result<Sets> {
    let gen_files = list_shape_files(&config.generated)?;
    let (ref_files, ref_source, mut ref_failures) = reference_files(config)?;
    // LFD and the mesh rates need the generated meshes, LFD the reference's too
    let keep_gen_mesh = config.metrics.lfd || config.metrics.mesh;
    let load = |files: &[PathBuf], params: &CloudParams, keep: bool, label: &str| {
        let phase = progress.phase(label, files.len() as u64);
        let r = load_shapes(files, params, config.use_cache, keep, &|n| phase.inc(n));
        phase.finish();
        r
    };
    let (generated, gen_failures) = load(&gen_files, params, keep_gen_mesh, "load generated");
    let (reference, more_ref_failures) =
        load(&ref_files, ref_params, config.metrics.lfd, "load reference");
    ref_failures.extend(more_ref_failures);
    for f in gen_failures.iter().chain(&ref_failures) {
        progress.note(&format!("skipped {}: {}", f.path.display(), f.error));
    }
    for (set, dir) in [
        (&generated, &config.generated),
        (&reference, &config.reference),
    ] {
        if set.is_empty() {
            return Err(Error::config(format!(
                "no usable shape in {}",
                dir.display()
            )));
        }
    }
    Ok(Sets {
        generated,
        gen_failures,
        reference,
        ref_failures,
        ref_source,
    })
}

/// What every shard of an evaluation and its merge must agree on.
fn fingerprint_of(config: &EvalConfig, params: &CloudParams, sets: &Sets) -> serde_json::Value {
    let names = |s: &[Shape]| s.iter().map(|x| x.name.clone()).collect::<Vec<_>>();
    serde_json::json!({
        "metrics": config.metrics.names(),
        "points": config.points,
        "seed": config.seed,
        "normalize_meshes": params.mesh_normalize.name(),
        "normalize_point_clouds": params.cloud_normalize.name(),
        "emd": match config.emd { EmdVariant::Approx => "approx", EmdVariant::Exact => "exact" },
        "reference_surface": if config.reference_outer_surface { "outer" } else { "all" },
        "generated": names(&sets.generated),
        "reference": names(&sets.reference),
    })
}

/// What the metrics of one evaluation share (where the matrices come from) and add to
/// (a shard's matrices, the notes, the timings).
struct Scoring<'a> {
    config: &'a EvalConfig,
    progress: &'a dyn Progress,
    source: &'a Matrices,
    merged: Option<Merged>,
    /// (generated, reference) shapes.
    sizes: (usize, usize),
    computed: Vec<(String, DistMatrix)>,
    notes: Vec<String>,
    timings: serde_json::Map<String, serde_json::Value>,
}

impl Scoring<'_> {
    /// [`set_scores`] of one metric.
    fn scores(&mut self, label: &str, matrix: &MatrixFn) -> Result<Option<SetScores>> {
        set_scores(
            label,
            self.progress,
            self.sizes,
            matrix,
            self.source,
            self.merged.as_ref(),
            &mut self.computed,
        )
    }

    /// Record the seconds since `t` under `key`.
    fn timed(&mut self, key: &str, t: Instant) {
        self.timings
            .insert(key.into(), t.elapsed().as_secs_f64().into());
    }

    /// Tell the user and the report that a metric was skipped.
    fn skipped(&mut self, message: &str) {
        self.notes.push(message.to_string());
        self.progress.note(message);
    }
}

/// The point-cloud metrics: Chamfer and EMD, on the backend the config names.
fn point_cloud_scores(run: &mut Scoring, sets: &Sets, report: &mut EvalReport) -> Result<()> {
    let config = run.config;
    let gen_clouds: Vec<Cloud> = sets
        .generated
        .iter()
        .map(|s| Cloud::from_points(&s.points))
        .collect();
    let ref_clouds: Vec<Cloud> = sets
        .reference
        .iter()
        .map(|s| Cloud::from_points(&s.points))
        .collect();
    let cloud_fn = |kind: PointDistance| {
        let (g, r) = (&gen_clouds, &ref_clouds);
        move |rows_gen: bool,
              cols_ref: bool,
              rows: RowShard,
              tick: &(dyn Fn(u64) + Sync)|
              -> Result<DistMatrix> {
            let b = config.backend;
            match (rows_gen, cols_ref) {
                (true, true) => cloud_matrix_rows(g, r, false, rows, kind, b, tick),
                (true, false) => cloud_matrix_rows(g, g, true, rows, kind, b, tick),
                _ => cloud_matrix_rows(r, r, true, rows, kind, b, tick),
            }
        }
    };
    if config.metrics.cd {
        let t = Instant::now();
        report.cd = run.scores("Chamfer", &cloud_fn(PointDistance::Chamfer))?;
        run.timed("cd", t);
    }
    if config.metrics.emd {
        let kind = emd_distance(config, sets)?;
        let t = Instant::now();
        report.emd = run.scores("EMD", &cloud_fn(kind))?;
        run.timed("emd", t);
    }
    Ok(())
}

/// The EMD the config asks for, once the clouds allow it: one size for all, and not too
/// many points for the exact assignment.
fn emd_distance(config: &EvalConfig, sets: &Sets) -> Result<PointDistance> {
    let sizes: std::collections::BTreeSet<usize> = sets
        .generated
        .iter()
        .chain(&sets.reference)
        .map(|s| s.points.len())
        .collect();
    if sizes.len() > 1 {
        return Err(Error::config(format!(
            "EMD needs every cloud to have the same number of points; found sizes {sizes:?}"
        )));
    }
    let n = *sizes.iter().next().unwrap();
    if config.emd == EmdVariant::Exact && n > EXACT_EMD_MAX_POINTS {
        return Err(Error::config(format!(
            "--emd exact is O(n³) per pair; {n} points is above {EXACT_EMD_MAX_POINTS} (use --points or --emd approx)"
        )));
    }
    Ok(if config.emd == EmdVariant::Exact {
        PointDistance::ExactEmd
    } else {
        PointDistance::ApproxEmd
    })
}

/// The light-field distance: features of every mesh, then its three matrices (skipped,
/// with a note, when a set holds point clouds).
fn lfd_scores(run: &mut Scoring, sets: &Sets, report: &mut EvalReport) -> Result<()> {
    let (generated, reference) = (&sets.generated, &sets.reference);
    if generated
        .iter()
        .chain(reference)
        .any(|s| s.kind != ShapeKind::Mesh)
    {
        run.skipped("LFD skipped: it needs meshes and a set holds point clouds");
        return Ok(());
    }
    let t = Instant::now();
    // merged matrices need no features
    let (gf, rf) = if run.merged.is_some() {
        (Vec::new(), Vec::new())
    } else {
        (
            lfd_set_features(generated, run.progress, "LFD features (generated)"),
            lfd_set_features(reference, run.progress, "LFD features (reference)"),
        )
    };
    run.timed("lfd_features", t);
    let t = Instant::now();
    let lfd = |a: &LfdFeatures, b: &LfdFeatures, _: &mut ()| Ok(lfd_distance(a, b) as f64);
    let matrix =
        |rows_gen: bool, cols_ref: bool, rows: RowShard, tick: &(dyn Fn(u64) + Sync)| match (
            rows_gen, cols_ref,
        ) {
            (true, true) => pairwise_rows(&gf, &rf, false, rows, || (), lfd, tick),
            (true, false) => pairwise_rows(&gf, &gf, true, rows, || (), lfd, tick),
            _ => pairwise_rows(&rf, &rf, true, rows, || (), lfd, tick),
        };
    report.lfd = run.scores("LFD", &matrix)?;
    run.timed("lfd_distances", t);
    Ok(())
}

/// The generated meshes' quality rates (skipped, with a note, for a set of point clouds).
fn mesh_rates(run: &mut Scoring, sets: &Sets, report: &mut EvalReport) {
    let t = Instant::now();
    let meshes = sets.generated.iter().filter(|s| s.mesh.is_some()).count() as u64;
    let phase = run.progress.phase("mesh checks", meshes);
    let rates = super::quality::mesh_rates(&sets.generated, &|n| phase.inc(n));
    match rates {
        Some(rates) => report.mesh = Some(rates),
        None => run.skipped("mesh rates skipped: the generated set holds no meshes"),
    }
    phase.finish();
    run.timed("mesh", t);
}

/// The report's protocol: every setting, both sets and their failures, the notes and
/// timings, and where the matrices came from.
fn protocol_json(
    config: &EvalConfig,
    params: &CloudParams,
    sets: &Sets,
    source: &Matrices,
    notes: &[String],
    timings: serde_json::Map<String, serde_json::Value>,
) -> serde_json::Value {
    let kinds = |s: &[Shape]| {
        let meshes = s.iter().filter(|x| x.kind == ShapeKind::Mesh).count();
        serde_json::json!({"meshes": meshes, "point_clouds": s.len() - meshes})
    };
    let (generated, reference) = (&sets.generated, &sets.reference);
    let (gen_failures, ref_failures) = (&sets.gen_failures, &sets.ref_failures);
    serde_json::json!({
        "points": config.points,
        "seed": config.seed,
        "normalize_meshes": params.mesh_normalize.name(),
        "normalize_point_clouds": params.cloud_normalize.name(),
        "emd": match config.emd { EmdVariant::Approx => "approxmatch (Fan et al., 10 rounds, float32)", EmdVariant::Exact => "exact assignment (mean matched distance)" },
        "cd": "squared distances, mean_x min_y + mean_y min_x",
        "lfd": "Chen et al. 2003: 10 camera sets x 10 views, 256x256, ART35 + 2 FD10 + 2 circ + ecc, min over 10x10 sets x 60 rotations",
        "jsd": "28^3 grid on [-0.5,0.5]^3 (spacing 1/27) clipped to radius 0.5, nearest-point histograms, log base 2",
        "watertight_definition": "every edge used by exactly two faces, in opposite directions",
        // CD and approxmatch follow the chosen backend; the exact EMD always runs on the CPU.
        "backend": match config.backend { DistanceBackend::Cpu => "cpu", DistanceBackend::Gpu => "gpu" },
        "backend_emd": match (config.backend, config.emd) {
            (DistanceBackend::Gpu, EmdVariant::Approx) => "gpu",
            _ => "cpu",
        },
        "metrics": config.metrics.names(),
        "generated": {
            "dir": config.generated.display().to_string(),
            "count": generated.len(), "kinds": kinds(generated),
            "failed": gen_failures.len(), "failures": failures_json(gen_failures),
        },
        "reference": {
            "dir": config.reference.display().to_string(), "source": sets.ref_source,
            "surface": if config.reference_outer_surface { "outer" } else { "all" },
            "count": reference.len(), "kinds": kinds(reference),
            "failed": ref_failures.len(), "failures": failures_json(ref_failures),
        },
        "notes": notes,
        "timings_s": timings,
        "matrices": match source {
            Matrices::Compute => serde_json::json!("computed"),
            Matrices::Shard(i, n) => serde_json::json!(format!("shard {i}/{n} (rows i mod {n} = {i})")),
            Matrices::Merge(dir) => serde_json::json!(format!("merged from the shards in {}", dir.display())),
        },
    })
}
