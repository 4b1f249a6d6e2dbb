//! Dataset preparation: one mesh -> one [`ShapeRecord`] (normalize, SDF, samples,
//! targets), and the runner over a whole source (parallel, resumable, sharded) that
//! writes the per-shape files, a manifest and the train/test/val splits.
use super::dataset::{read_meta_checked, to_f32x3, Counts, ShapeMeta, ShapeRecord, FORMAT_VERSION};
use super::ground_truth::{default_sample_count, ground_truth, GroundTruthOptions};
use super::source::{discover, fnv1a64, ShapeSource};
use super::synth::Category;
use super::targets::{compute_targets, TargetOptions};
use crate::geometry::bvh::Bvh;
use crate::geometry::normalize::{normalize_mesh, DEFAULT_MARGIN};
use crate::geometry::orient::{orient_consistently, OrientReport};
use crate::geometry::sdf::{signed_distance_grid, SdfOptions};
use crate::geometry::{Grid, Mesh, Rng};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

#[derive(Clone, Debug)]
pub struct PrepareOptions {
    pub resolution: usize,
    pub truncation_cells: f64,
    /// Surface samples; None = 100k * (N / 32)^2 (docs/representation.md).
    pub samples: Option<usize>,
    pub margin: f64,
    pub seed: u64,
    pub targets: TargetOptions,
    pub beta: f64,
    /// Keep only samples on the solid's outer surface (the filter of `data::ground_truth`,
    /// the same as `remesh`'s), so the targets describe the solid's boundary.
    pub outer_surface_only: bool,
    /// Repair face orientation first (see `geometry::orient`); on by default because a
    /// flipped face corrupts the winding-number sign.
    pub orient: bool,
    /// Threads of one shape's outer-surface filter (0 = every core); does not change the
    /// result. `run` gives each job its share of the cores.
    pub filter_threads: usize,
}

impl Default for PrepareOptions {
    fn default() -> Self {
        PrepareOptions {
            resolution: 64,
            truncation_cells: SdfOptions::default().truncation_cells,
            samples: None,
            margin: DEFAULT_MARGIN,
            seed: 0,
            targets: TargetOptions::default(),
            beta: SdfOptions::default().beta,
            orient: true,
            outer_surface_only: true,
            filter_threads: 0,
        }
    }
}

impl PrepareOptions {
    pub fn sample_count(&self) -> usize {
        self.samples
            .unwrap_or_else(|| default_sample_count(self.resolution))
    }
    /// The ground-truth path's settings (shared with `remesh`).
    pub fn ground_truth_options(&self) -> GroundTruthOptions {
        GroundTruthOptions {
            grid_n: self.resolution,
            k: self.targets.k,
            samples: Some(self.sample_count()),
            outer_surface_only: self.outer_surface_only,
            fit: self.targets.fit.clone(),
            threads: self.filter_threads,
        }
    }
    /// Whether an existing file was made with these settings (so resuming may skip it).
    fn matches(&self, meta: &ShapeMeta) -> bool {
        meta.format_version == FORMAT_VERSION
            && meta.resolution == self.resolution
            && meta.truncation_cells == self.truncation_cells
            && meta.seed == self.seed
            && meta.k == self.targets.k
            && meta.margin == self.margin
            && meta.counts.samples_requested == self.sample_count()
            && meta.outer_surface_only == self.outer_surface_only
            && meta.counts.occupancy_points == self.targets.occupancy_points
            && meta.oriented == self.orient
    }
}

/// Wall time per stage of one shape (summed over shapes by the runner).
#[derive(Clone, Debug, Default)]
pub struct StageTimes {
    pub load: Duration,
    pub bvh: Duration,
    pub distance: Duration,
    pub winding: Duration,
    pub sampling: Duration,
    /// The outer-surface filter of the samples.
    pub outer: Duration,
    pub targets: Duration,
}

impl StageTimes {
    pub fn add(&mut self, o: &StageTimes) {
        self.load += o.load;
        self.bvh += o.bvh;
        self.distance += o.distance;
        self.winding += o.winding;
        self.sampling += o.sampling;
        self.outer += o.outer;
        self.targets += o.targets;
    }
    pub fn total(&self) -> Duration {
        self.load
            + self.bvh
            + self.distance
            + self.winding
            + self.sampling
            + self.outer
            + self.targets
    }
}

/// Prepare one mesh (any frame; it is normalized here). The RNG stream is derived from
/// the seed and the shape id, so a shape's file does not depend on sharding or job order.
pub fn prepare_mesh(
    mut mesh: Mesh,
    shape_id: &str,
    source: &str,
    category: Option<Category>,
    opts: &PrepareOptions,
) -> Result<(ShapeRecord, StageTimes)> {
    if opts.resolution == 0 || opts.targets.k == 0 || opts.sample_count() == 0 {
        return Err(Error::config(
            "resolution, k and the sample count must be positive",
        ));
    }
    mesh.validate()?;
    let mut times = StageTimes::default();
    let grid = Grid::new(opts.resolution);
    let oriented = if opts.orient {
        orient_consistently(&mut mesh)
    } else {
        OrientReport::default()
    };
    let normalization = normalize_mesh(&mut mesh, opts.margin);
    let t = Instant::now();
    let bvh = Bvh::new(&mesh);
    times.bvh = t.elapsed();
    let sdf_opts = SdfOptions {
        truncation_cells: opts.truncation_cells,
        beta: opts.beta,
    };
    let (sdf, stats) = signed_distance_grid(&bvh, grid, &sdf_opts);
    times.distance = stats.distance_time;
    times.winding = stats.winding_time;
    let mut rng = Rng::derive(opts.seed, fnv1a64(shape_id));
    let gt = ground_truth(&mesh, &opts.ground_truth_options(), &mut rng);
    times.sampling = gt.times.sample;
    times.outer = gt.times.filter;
    if gt.samples.points.is_empty() {
        return Err(Error::input("mesh has zero surface area"));
    }
    let t = Instant::now();
    let targets = compute_targets(
        &gt.samples,
        gt.ponq,
        grid,
        opts.targets.occupancy_points,
        &mut rng,
    );
    // the PoNQ fit is part of the targets' time, as before the shared path
    times.targets = t.elapsed() + gt.times.fit;
    let meta = ShapeMeta {
        format_version: FORMAT_VERSION,
        shape_id: shape_id.to_string(),
        source: source.to_string(),
        category: category.map(|c| c.name().to_string()),
        normalization,
        margin: opts.margin,
        resolution: opts.resolution,
        truncation_cells: opts.truncation_cells,
        seed: opts.seed,
        k: opts.targets.k,
        oriented: opts.orient,
        outer_surface_only: opts.outer_surface_only,
        counts: Counts {
            vertices: mesh.num_vertices(),
            faces: mesh.num_triangles(),
            samples: targets.buckets.points.len(),
            samples_requested: gt.requested,
            inner_samples_removed: gt.removed,
            active_cells: targets.buckets.cells.len(),
            occupancy_points: targets.occ_points.len(),
            faces_flipped: oriented.faces_flipped,
            duplicate_faces_removed: oriented.duplicates_removed,
        },
    };
    let p = &targets.ponq;
    let record = ShapeRecord {
        meta,
        sdf,
        sample_points: to_f32x3(&targets.buckets.points),
        sample_normals: to_f32x3(&targets.buckets.normals),
        cells: targets.buckets.cells.clone(),
        cell_offsets: targets.buckets.offsets.clone(),
        occupancy: targets.occupancy,
        occ_points: to_f32x3(&targets.occ_points),
        occ_targets: targets.occ_labels,
        ponq_points: to_f32x3(&p.points),
        ponq_normals: to_f32x3(&p.normals),
        ponq_quadric_a: p.quadric_a.iter().map(|a| a.map(|x| x as f32)).collect(),
    };
    if p.cells != record.cells {
        return Err(Error::input(
            "internal: PoNQ cells differ from the sample buckets",
        ));
    }
    Ok((record, times))
}

/// Load and prepare one source file.
pub fn prepare_source(
    src: &ShapeSource,
    opts: &PrepareOptions,
) -> Result<(ShapeRecord, StageTimes)> {
    let t = Instant::now();
    let mesh = crate::geometry::io::load_mesh(&src.path)?;
    let load = t.elapsed();
    let (record, mut times) = prepare_mesh(
        mesh,
        &src.id,
        &src.path.to_string_lossy(),
        src.category,
        opts,
    )
    .map_err(|e| e.in_file(&src.path))?;
    times.load = load;
    Ok((record, times))
}

// ---------------------------------------------------------------------------------------
// The runner

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ManifestEntry {
    pub id: String,
    /// File name relative to the dataset folder.
    pub file: String,
    pub source: String,
    pub category: Option<String>,
    pub faces: usize,
    pub active_cells: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Failure {
    pub source: String,
    pub reason: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format_version: u32,
    pub resolution: usize,
    pub truncation_cells: f64,
    pub k: usize,
    pub seed: u64,
    /// (index, count) of the shard this manifest covers; (0, 1) for a whole run or a merge.
    pub shard: (usize, usize),
    pub shapes: Vec<ManifestEntry>,
    pub failures: Vec<Failure>,
}

#[derive(Clone, Debug)]
pub struct RunOptions {
    pub input: PathBuf,
    pub out: PathBuf,
    pub category: Option<Category>,
    /// (index, count): shape number i (in the sorted source order) belongs to shard i % count.
    pub shard: (usize, usize),
    pub jobs: usize,
    pub prepare: PrepareOptions,
    /// A folder with train.txt / test.txt / val.txt of shape ids to use instead of the hash.
    pub split_lists: Option<PathBuf>,
    pub progress: bool,
}

#[derive(Clone, Debug, Default)]
pub struct RunSummary {
    pub total: usize,
    pub prepared: usize,
    pub skipped: usize,
    pub failures: Vec<Failure>,
    pub times: StageTimes,
    pub wall: Duration,
    pub manifest: PathBuf,
}

pub fn shard_manifest_name(i: usize, n: usize) -> String {
    format!("manifest.shard-{i}-of-{n}.json")
}

fn entry(src: &ShapeSource, meta: &ShapeMeta) -> ManifestEntry {
    ManifestEntry {
        id: src.id.clone(),
        file: src.file_name(),
        source: src.path.to_string_lossy().into_owned(),
        category: meta.category.clone(),
        faces: meta.counts.faces,
        active_cells: meta.counts.active_cells,
    }
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value)
        .map_err(|e| Error::input(format!("{}: {e}", path.display())))?;
    crate::error::write_atomic(path, text.as_bytes())
}

/// (index in this shard's list, Ok((metadata, skipped as already done)) or the failure
/// reason, stage times).
type ShapeOutcome = (
    usize,
    std::result::Result<(ShapeMeta, bool), String>,
    StageTimes,
);

/// Run one shape's work, turning a panic (a bug this input exposed) into that shape's
/// failure, so one bad file among thousands cannot stop a cluster job.
fn guarded<T>(src: &ShapeSource, work: impl FnOnce() -> Result<T>) -> Result<T> {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(work)) {
        Ok(r) => r,
        Err(payload) => {
            let msg = payload
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".to_string());
            Err(Error::bad_file(
                &src.path,
                format!("internal error while preparing (please report): {msg}"),
            ))
        }
    }
}

/// Prepare every shape of this shard; skip shapes whose file exists, is complete and was
/// made with the same settings; record failures with their reasons and go on.
pub fn run(opts: &RunOptions) -> Result<RunSummary> {
    let (shard_i, shard_n) = opts.shard;
    if shard_n == 0 || shard_i >= shard_n {
        return Err(Error::config(format!(
            "--shard {shard_i}/{shard_n}: need 0 <= I < N"
        )));
    }
    if opts.prepare.resolution == 0
        || opts.prepare.targets.k == 0
        || opts.prepare.sample_count() == 0
    {
        return Err(Error::config(
            "resolution, k and the sample count must be positive",
        ));
    }
    let all = discover(&opts.input, opts.category)?;
    if all.is_empty() {
        return Err(Error::config(format!(
            "{}: no OBJ/PLY shapes found",
            opts.input.display()
        )));
    }
    let mine: Vec<ShapeSource> = all
        .into_iter()
        .enumerate()
        .filter(|(i, _)| i % shard_n == shard_i)
        .map(|(_, s)| s)
        .collect();
    std::fs::create_dir_all(&opts.out).map_err(|e| Error::io(&opts.out, e))?;
    let start = Instant::now();
    let bar = crate::bar::Bar::new(
        opts.progress,
        mine.len() as u64,
        "{elapsed_precise} [{bar:40}] {pos}/{len} {per_sec} ETA {eta} {msg}",
    );
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<ShapeOutcome>> = Mutex::new(Vec::new());
    let jobs = opts.jobs.max(1).min(mine.len().max(1));
    // shapes run in parallel already: each shape's filter gets its share of the cores
    let mut per_shape = opts.prepare.clone();
    if per_shape.filter_threads == 0 {
        let cores = std::thread::available_parallelism().map_or(1, |t| t.get());
        per_shape.filter_threads = (cores / jobs).max(1);
    }
    let per_shape = &per_shape;
    std::thread::scope(|scope| {
        for _ in 0..jobs {
            scope.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(src) = mine.get(i) else { break };
                let out_path = opts.out.join(src.file_name());
                let mut times = StageTimes::default();
                let existing = read_meta_checked(&out_path)
                    .ok()
                    .filter(|m| opts.prepare.matches(m) && m.shape_id == src.id);
                let outcome = match existing {
                    Some(meta) => Ok((meta, true)),
                    None => match guarded(src, || {
                        let (rec, t) = prepare_source(src, per_shape)?;
                        rec.save(&out_path)?;
                        Ok((rec.meta, t))
                    }) {
                        Ok((meta, t)) => {
                            times = t;
                            Ok((meta, false))
                        }
                        Err(e) => Err(e.to_string()),
                    },
                };
                if let Ok(mut r) = results.lock() {
                    r.push((i, outcome, times));
                }
                bar.inc(1);
            });
        }
    });
    bar.finish();
    let mut results = results
        .into_inner()
        .map_err(|_| Error::input("a worker thread panicked"))?;
    results.sort_by_key(|r| r.0);
    let mut summary = RunSummary {
        total: mine.len(),
        ..Default::default()
    };
    let mut shapes = Vec::new();
    for (i, outcome, times) in results {
        summary.times.add(&times);
        match outcome {
            Ok((meta, skipped)) => {
                if skipped {
                    summary.skipped += 1;
                } else {
                    summary.prepared += 1;
                }
                shapes.push(entry(&mine[i], &meta));
            }
            Err(reason) => summary.failures.push(Failure {
                source: mine[i].path.to_string_lossy().into_owned(),
                reason,
            }),
        }
    }
    summary.wall = start.elapsed();
    let p = &opts.prepare;
    let manifest = Manifest {
        format_version: FORMAT_VERSION,
        resolution: p.resolution,
        truncation_cells: p.truncation_cells,
        k: p.targets.k,
        seed: p.seed,
        shard: opts.shard,
        shapes,
        failures: summary.failures.clone(),
    };
    if shard_n == 1 {
        summary.manifest = opts.out.join("manifest.json");
        write_json(&summary.manifest, &manifest)?;
        write_splits(&opts.out, &manifest, opts.split_lists.as_deref())?;
    } else {
        summary.manifest = opts.out.join(shard_manifest_name(shard_i, shard_n));
        write_json(&summary.manifest, &manifest)?;
    }
    Ok(summary)
}

/// Merge the shard manifests in `dir` into manifest.json and write the splits. Fails if
/// the shards disagree on settings or a shard of the set is missing. Returns the merged
/// manifest and the number of shards merged.
pub fn merge(dir: &Path, split_lists: Option<&Path>) -> Result<(Manifest, usize)> {
    let mut parts: Vec<Manifest> = Vec::new();
    for e in std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .flatten()
    {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with("manifest.shard-") && name.ends_with(".json") {
            let text = std::fs::read_to_string(e.path()).map_err(|err| Error::io(e.path(), err))?;
            let m: Manifest = serde_json::from_str(&text)
                .map_err(|err| Error::bad_file(e.path(), err.to_string()))?;
            parts.push(m);
        }
    }
    let first = parts.first().ok_or_else(|| {
        Error::config(format!(
            "{}: no manifest.shard-*.json to merge",
            dir.display()
        ))
    })?;
    let n = first.shard.1;
    for m in &parts {
        if (m.resolution, m.truncation_cells, m.k, m.seed, m.shard.1)
            != (
                first.resolution,
                first.truncation_cells,
                first.k,
                first.seed,
                n,
            )
        {
            return Err(Error::config(format!(
                "{}: shard manifests were made with different settings",
                dir.display()
            )));
        }
    }
    let mut seen: Vec<usize> = parts.iter().map(|m| m.shard.0).collect();
    seen.sort_unstable();
    seen.dedup();
    if seen.len() != n {
        let missing: Vec<usize> = (0..n).filter(|i| !seen.contains(i)).collect();
        return Err(Error::config(format!(
            "{}: shards {missing:?} of {n} have no manifest yet",
            dir.display()
        )));
    }
    let mut merged = Manifest {
        shard: (0, 1),
        shapes: Vec::new(),
        failures: Vec::new(),
        ..first.clone()
    };
    for m in parts {
        merged.shapes.extend(m.shapes);
        merged.failures.extend(m.failures);
    }
    merged.shapes.sort_by(|a, b| a.id.cmp(&b.id));
    merged.shapes.dedup_by(|a, b| a.id == b.id);
    merged.failures.sort_by(|a, b| a.source.cmp(&b.source));
    write_json(&dir.join("manifest.json"), &merged)?;
    write_splits(dir, &merged, split_lists)?;
    Ok((merged, n))
}

/// Which split a shape id falls in by the stable hash: 70 % train, 20 % test, 10 % val.
pub fn hash_split(id: &str) -> &'static str {
    match fnv1a64(id) % 100 {
        0..=69 => "train",
        70..=89 => "test",
        _ => "val",
    }
}

/// Write train.txt / test.txt / val.txt (one shape id per line, sorted). With `lists`, the
/// user's files decide; a listed id matches a shape whose id equals it or ends with
/// "/<it>" (so bare ShapeNet model ids work too). Shapes in no list are left out.
pub fn write_splits(dir: &Path, manifest: &Manifest, lists: Option<&Path>) -> Result<()> {
    let names = ["train", "test", "val"];
    let mut out: [Vec<&str>; 3] = Default::default();
    match lists {
        None => {
            for s in &manifest.shapes {
                let which = names
                    .iter()
                    .position(|&n| n == hash_split(&s.id))
                    .unwrap_or(0);
                out[which].push(&s.id);
            }
        }
        Some(list_dir) => {
            for (w, name) in names.iter().enumerate() {
                let path = list_dir.join(format!("{name}.txt"));
                let text = match std::fs::read_to_string(&path) {
                    Ok(t) => t,
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
                    Err(e) => return Err(Error::io(&path, e)),
                };
                let wanted: std::collections::HashSet<&str> = text
                    .lines()
                    .map(str::trim)
                    .filter(|l| !l.is_empty())
                    .collect();
                for s in &manifest.shapes {
                    let tail = s.id.rsplit('/').next().unwrap_or(&s.id);
                    if wanted.contains(s.id.as_str()) || wanted.contains(tail) {
                        out[w].push(&s.id);
                    }
                }
            }
        }
    }
    for (w, name) in names.iter().enumerate() {
        let mut text = out[w].join("\n");
        if !text.is_empty() {
            text.push('\n');
        }
        crate::error::write_atomic(dir.join(format!("{name}.txt")), text.as_bytes())?;
    }
    Ok(())
}
