//! Host-side training batches: the prepared shapes of one split held in memory
//! ([`SplitData`]), one batch collated from them deterministically in (seed, position)
//! ([`SplitData::collate`]), and a background loader that keeps a few batches ready
//! ([`Loader`]).
//!
//! Layouts follow the dataset file (see `data::dataset`): grids are [x][y][z], z fastest;
//! flat cell indices are those of `cells.active`. Per step and shape, surface samples and
//! occupancy points are drawn without replacement from the stored ones, so an epoch sees
//! a fresh subset of each shape.
use super::dataset::{ShapeRecord, FORMAT_VERSION};
use super::prepare::Manifest;
use crate::geometry::{Grid, Rng};
use crate::{Error, Result};
use glam::DVec3;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, SyncSender};
use std::sync::Arc;
use std::thread::JoinHandle;

/// The model's SDF input band (docs/model.md): corner SDF clamped to ±4h, divided by 4h.
pub const SDF_INPUT_BAND_CELLS: f64 = 4.0;

/// The split names `prepare` writes (`<name>.txt`, one shape id per line).
pub const SPLITS: [&str; 3] = ["train", "test", "val"];

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct BatchOptions {
    /// Shapes per batch.
    pub batch: usize,
    /// Surface samples per shape per step, drawn without replacement (all of them when a
    /// shape has fewer).
    pub surface_samples: usize,
    /// Occupancy query points per shape per step, drawn without replacement from
    /// `occ.points` / `occ.targets`; every shape of the split must hold at least this many.
    pub occupancy_points: usize,
    pub seed: u64,
    /// Reshuffle the shapes every epoch (seeded by seed and epoch); false keeps the split's
    /// order (evaluation).
    pub shuffle: bool,
    /// Leave out the last, partial batch of an epoch.
    pub drop_last: bool,
    /// Move every occupancy query point to the centre of its cell (same target). D_occ is
    /// only ever asked at cell centres; points anywhere in a cell make it learn the
    /// cell indicator's steps at the cell faces, which costs accuracy at the centres.
    pub occupancy_at_centres: bool,
}

impl Default for BatchOptions {
    /// The tiny config's training batches (docs/model.md).
    fn default() -> Self {
        BatchOptions {
            batch: 8,
            surface_samples: 8192,
            occupancy_points: 2048,
            seed: 0,
            shuffle: true,
            drop_last: true,
            occupancy_at_centres: false,
        }
    }
}

/// Where a loader is in its stream; saved in checkpoints so `--resume` continues exactly.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct LoaderPosition {
    pub epoch: u64,
    pub batch_in_epoch: u64,
}

impl LoaderPosition {
    /// The position after this one, in an epoch of `batches_per_epoch` batches.
    pub fn next(self, batches_per_epoch: u64) -> LoaderPosition {
        if self.batch_in_epoch + 1 >= batches_per_epoch {
            LoaderPosition {
                epoch: self.epoch + 1,
                batch_in_epoch: 0,
            }
        } else {
            LoaderPosition {
                batch_in_epoch: self.batch_in_epoch + 1,
                ..self
            }
        }
    }
}

/// One collated batch, every tensor flat in row-major order.
#[derive(Clone, Debug, PartialEq)]
pub struct HostBatch {
    /// Of this batch.
    pub position: LoaderPosition,
    pub shape_ids: Vec<String>,
    /// Shapes in this batch (smaller than `BatchOptions::batch` only for the last batch of
    /// an epoch without drop_last).
    pub batch: usize,
    pub grid_n: usize,
    pub k: usize,
    /// Occupancy query points per shape (P).
    pub occ_per_shape: usize,
    /// [B, 1, N+1, N+1, N+1] corner SDF clamped to ±4h and divided by 4h (docs/model.md's input).
    pub sdf: Vec<f32>,
    /// Active cells of the batch: [b, flat cell, first sample, count] into sample_points,
    /// ordered by b then cell; exactly what `ops::qem_loss::QemSamples::upload` takes.
    /// Only cells holding at least one drawn sample are listed.
    pub cells: Vec<[u32; 4]>,
    /// Drawn samples, grouped as `cells` says; each lies in its cell by `Grid::cell_of`.
    pub sample_points: Vec<[f32; 3]>,
    pub sample_normals: Vec<[f32; 3]>,
    /// [B, P, 3] query points and [B, P] 0/1 targets.
    pub occ_points: Vec<f32>,
    pub occ_targets: Vec<f32>,
    /// [B, N³] dense cell occupancy (0/1), for validation accuracy.
    pub occupancy: Vec<f32>,
}

/// The prepared shapes of one split, loaded into memory once.
#[derive(Debug)]
pub struct SplitData {
    dir: PathBuf,
    split: String,
    records: Vec<ShapeRecord>,
    paths: Vec<PathBuf>,
    grid_n: usize,
    k: usize,
    /// The fewest occupancy points any shape holds (the most a batch may draw).
    min_occ_points: usize,
}

fn read_text(path: &Path, missing: impl FnOnce() -> String) -> Result<String> {
    match std::fs::read_to_string(path) {
        Ok(t) => Ok(t),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err(Error::bad_file(path, missing())),
        Err(e) => Err(Error::io(path, e)),
    }
}

impl SplitData {
    /// Reads DIR/manifest.json and DIR/<split>.txt (`train`, `test` or `val`) and loads
    /// each listed shape. Errors name the file: a missing folder, manifest or split list,
    /// a stale format version, a shape of another resolution or K than the manifest's, an
    /// id the manifest lacks, an empty split.
    pub fn open(dir: &Path, split: &str) -> Result<SplitData> {
        if !SPLITS.contains(&split) {
            return Err(Error::config(format!(
                "unknown split '{split}' (use train, test or val)"
            )));
        }
        if !dir.is_dir() {
            return Err(Error::config(format!(
                "{}: dataset folder not found",
                dir.display()
            )));
        }
        let manifest_path = dir.join("manifest.json");
        let text = read_text(&manifest_path, || {
            "no manifest.json: not a prepared dataset folder (run qemesh prepare, or \
             qemesh data merge after a sharded run)"
                .to_string()
        })?;
        let manifest: Manifest = serde_json::from_str(&text)
            .map_err(|e| Error::bad_file(&manifest_path, format!("bad manifest: {e}")))?;
        if manifest.format_version != FORMAT_VERSION {
            return Err(Error::bad_file(
                &manifest_path,
                format!(
                    "dataset format version {} but this build reads {FORMAT_VERSION}: \
                     prepare the dataset again",
                    manifest.format_version
                ),
            ));
        }
        let split_path = dir.join(format!("{split}.txt"));
        let text = read_text(&split_path, || {
            format!("no '{split}' split list (prepare writes train.txt, test.txt and val.txt)")
        })?;
        let ids: Vec<&str> = text
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty())
            .collect();
        if ids.is_empty() {
            return Err(Error::bad_file(
                &split_path,
                format!(
                    "split '{split}' is empty ({} shapes in the dataset)",
                    manifest.shapes.len()
                ),
            ));
        }
        let mut paths = Vec::with_capacity(ids.len());
        for id in &ids {
            let entry = manifest
                .shapes
                .iter()
                .find(|s| s.id == *id)
                .ok_or_else(|| {
                    Error::bad_file(
                        &split_path,
                        format!("lists shape '{id}', which manifest.json does not have"),
                    )
                })?;
            paths.push(dir.join(&entry.file));
        }
        let records = load_all(&paths)?;
        for ((rec, path), id) in records.iter().zip(&paths).zip(&ids) {
            let m = &rec.meta;
            if m.resolution != manifest.resolution || m.k != manifest.k {
                return Err(Error::bad_file(
                    path,
                    format!(
                        "resolution {} with K = {}, but the dataset (manifest.json) is {} with \
                         K = {}: mixed resolutions or K in one dataset",
                        m.resolution, m.k, manifest.resolution, manifest.k
                    ),
                ));
            }
            if m.shape_id != *id {
                return Err(Error::bad_file(
                    path,
                    format!("holds shape '{}', the manifest says '{id}'", m.shape_id),
                ));
            }
            if rec.sample_points.is_empty() || rec.occ_points.is_empty() {
                return Err(Error::bad_file(
                    path,
                    "no surface samples or no occupancy points",
                ));
            }
        }
        let min_occ_points = records
            .iter()
            .map(|r| r.occ_points.len())
            .min()
            .unwrap_or(0);
        Ok(SplitData {
            dir: dir.to_path_buf(),
            split: split.to_string(),
            records,
            paths,
            grid_n: manifest.resolution,
            k: manifest.k,
            min_occ_points,
        })
    }

    pub fn len(&self) -> usize {
        self.records.len()
    }
    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }
    pub fn grid_n(&self) -> usize {
        self.grid_n
    }
    pub fn k(&self) -> usize {
        self.k
    }
    pub fn split(&self) -> &str {
        &self.split
    }
    pub fn dir(&self) -> &Path {
        &self.dir
    }
    /// In the split list's order.
    pub fn records(&self) -> &[ShapeRecord] {
        &self.records
    }

    pub fn batches_per_epoch(&self, opts: &BatchOptions) -> u64 {
        if opts.batch == 0 {
            return 0;
        }
        let n = self.len();
        if opts.drop_last {
            (n / opts.batch) as u64
        } else {
            n.div_ceil(opts.batch) as u64
        }
    }

    /// The order in which an epoch visits the shapes (indices into `records`).
    pub fn epoch_order(&self, opts: &BatchOptions, epoch: u64) -> Vec<usize> {
        let mut order: Vec<usize> = (0..self.len()).collect();
        if opts.shuffle {
            let mut rng = Rng::derive(opts.seed, 2 * epoch);
            for i in (1..order.len()).rev() {
                order.swap(i, rng.below(i + 1));
            }
        }
        order
    }

    fn check(&self, opts: &BatchOptions) -> Result<u64> {
        if opts.batch == 0 || opts.surface_samples == 0 || opts.occupancy_points == 0 {
            return Err(Error::config(
                "batch, surface samples and occupancy points per shape must be positive",
            ));
        }
        if opts.occupancy_points > self.min_occ_points {
            return Err(Error::config(format!(
                "{} occupancy points per shape requested, but a shape of split '{}' in {} \
                 holds only {} (prepare --occupancy-points)",
                opts.occupancy_points,
                self.split,
                self.dir.display(),
                self.min_occ_points
            )));
        }
        let bpe = self.batches_per_epoch(opts);
        if bpe == 0 {
            return Err(Error::config(format!(
                "split '{}' in {} has {} shapes, fewer than one batch of {} with drop_last",
                self.split,
                self.dir.display(),
                self.len(),
                opts.batch
            )));
        }
        Ok(bpe)
    }

    /// One batch, deterministic in (opts.seed, position): the same position always gives
    /// byte-identical batches, whatever came before. A shape's draws depend on the seed,
    /// the epoch and the shape, not on which batch it lands in.
    pub fn collate(&self, opts: &BatchOptions, position: LoaderPosition) -> Result<HostBatch> {
        let bpe = self.check(opts)?;
        if position.batch_in_epoch >= bpe {
            return Err(Error::config(format!(
                "loader position {position:?} is past the end of an epoch ({bpe} batches)"
            )));
        }
        let order = self.epoch_order(opts, position.epoch);
        let first = position.batch_in_epoch as usize * opts.batch;
        let shapes = &order[first..(first + opts.batch).min(order.len())];
        let (n, b_count, p) = (self.grid_n, shapes.len(), opts.occupancy_points);
        let grid = Grid::new(n);
        let corners = (n + 1).pow(3);
        let band = SDF_INPUT_BAND_CELLS * grid.h();
        let draw_base = Rng::derive(opts.seed, 2 * position.epoch + 1).next_u64();
        let mut out = HostBatch {
            position,
            shape_ids: Vec::with_capacity(b_count),
            batch: b_count,
            grid_n: n,
            k: self.k,
            occ_per_shape: p,
            sdf: Vec::with_capacity(b_count * corners),
            cells: Vec::new(),
            sample_points: Vec::with_capacity(b_count * opts.surface_samples),
            sample_normals: Vec::with_capacity(b_count * opts.surface_samples),
            occ_points: Vec::with_capacity(b_count * p * 3),
            occ_targets: Vec::with_capacity(b_count * p),
            occupancy: Vec::with_capacity(b_count * grid.num_cells()),
        };
        for (b, &i) in shapes.iter().enumerate() {
            let rec = &self.records[i];
            let mut rng = Rng::derive(draw_base, i as u64);
            out.shape_ids.push(rec.meta.shape_id.clone());
            out.sdf.extend(
                rec.sdf
                    .iter()
                    .map(|&v| ((v as f64).clamp(-band, band) / band) as f32),
            );
            out.occupancy.extend(
                rec.occupancy
                    .iter()
                    .map(|&o| if o != 0 { 1.0 } else { 0.0 }),
            );
            // samples are stored sorted by cell, so sorted draws come grouped by cell
            let drawn = draw_sorted(rec.sample_points.len(), opts.surface_samples, &mut rng);
            let mut c = 0;
            for &s in &drawn {
                while rec.cell_offsets[c + 1] <= s {
                    c += 1;
                }
                let cell = rec.cells[c];
                let start = out.sample_points.len() as u32;
                match out.cells.last_mut() {
                    Some(last) if last[0] == b as u32 && last[1] == cell => last[3] += 1,
                    _ => out.cells.push([b as u32, cell, start, 1]),
                }
                let point =
                    snap_into_cell(rec.sample_points[s as usize], cell, grid).ok_or_else(|| {
                        Error::bad_file(
                            &self.paths[i],
                            format!("sample {s} lies outside its cell {cell}"),
                        )
                    })?;
                out.sample_points.push(point);
                out.sample_normals.push(rec.sample_normals[s as usize]);
            }
            for q in draw_sorted(rec.occ_points.len(), p, &mut rng) {
                let point = rec.occ_points[q as usize];
                let point = if opts.occupancy_at_centres {
                    cell_centre_of(point, grid).unwrap_or(point)
                } else {
                    point
                };
                out.occ_points.extend(point);
                out.occ_targets.push(if rec.occ_targets[q as usize] != 0 {
                    1.0
                } else {
                    0.0
                });
            }
        }
        Ok(out)
    }
}

/// Load the records on a few threads (reading and checking 3 MB files is I/O and copies).
fn load_all(paths: &[PathBuf]) -> Result<Vec<ShapeRecord>> {
    let threads = std::thread::available_parallelism()
        .map_or(1, |t| t.get())
        .clamp(1, 8)
        .min(paths.len().max(1));
    let chunk = paths.len().div_ceil(threads).max(1);
    std::thread::scope(|s| {
        let handles: Vec<_> = paths
            .chunks(chunk)
            .map(|part| {
                s.spawn(move || {
                    part.iter()
                        .map(|p| ShapeRecord::load(p))
                        .collect::<Result<Vec<_>>>()
                })
            })
            .collect();
        let mut all = Vec::with_capacity(paths.len());
        for h in handles {
            all.extend(
                h.join()
                    .map_err(|_| Error::input("a dataset loading thread panicked"))??,
            );
        }
        Ok(all)
    })
}

/// `m` of `0..n` without replacement (all of them when m >= n), ascending.
fn draw_sorted(n: usize, m: usize, rng: &mut Rng) -> Vec<u32> {
    let mut idx: Vec<u32> = (0..n as u32).collect();
    if m >= n {
        return idx;
    }
    // partial Fisher-Yates: the first m entries are a uniform draw
    for t in 0..m {
        let j = t + rng.below(n - t);
        idx.swap(t, j);
    }
    idx.truncate(m);
    idx.sort_unstable();
    idx
}

/// The centre of the cell holding `p` (None outside the grid).
fn cell_centre_of(p: [f32; 3], grid: Grid) -> Option<[f32; 3]> {
    let c = grid.cell_of(DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64))?;
    let h = grid.h();
    Some([0, 1, 2].map(|a| (-1.0 + (c[a] as f64 + 0.5) * h) as f32))
}

/// The f32 sample moved into its cell: samples were bucketed in f64, and rounding to f32
/// can carry one lying within an ulp of a cell face across it. Steps each coordinate by
/// at most a few ulps; None when the sample is farther out (an inconsistent file).
fn snap_into_cell(p: [f32; 3], cell: u32, grid: Grid) -> Option<[f32; 3]> {
    let want = grid.cell_coords(cell as usize);
    let widen = |q: [f32; 3]| DVec3::new(q[0] as f64, q[1] as f64, q[2] as f64);
    let mut q = p;
    for _ in 0..4 {
        let have = grid.cell_of(widen(q))?;
        if have == want {
            return Some(q);
        }
        for a in 0..3 {
            if have[a] < want[a] {
                q[a] = q[a].next_up();
            } else if have[a] > want[a] {
                q[a] = q[a].next_down();
            }
        }
    }
    None
}

enum Source {
    /// Collated on the caller's thread (prefetch 0).
    Inline {
        data: Arc<SplitData>,
        opts: BatchOptions,
        failed: bool,
    },
    Thread {
        rx: Option<Receiver<Result<HostBatch>>>,
        worker: Option<JoinHandle<()>>,
    },
}

/// Batches in order from `start`, collated on a background thread that keeps `prefetch`
/// batches ready (0: collated inside `next()`); dropping it stops the thread. Errors
/// from the thread come out of `next()`, after which the loader is finished.
pub struct Loader {
    source: Source,
    /// Of the batch the next call to `next()` returns.
    position: LoaderPosition,
    batches_per_epoch: u64,
}

impl Loader {
    pub fn new(
        data: Arc<SplitData>,
        opts: BatchOptions,
        start: LoaderPosition,
        prefetch: usize,
    ) -> Loader {
        let batches_per_epoch = data.batches_per_epoch(&opts);
        let source = if prefetch == 0 {
            Source::Inline {
                data,
                opts,
                failed: false,
            }
        } else {
            // the bound holds prefetch - 1 batches; the worker blocks holding one more
            let (tx, rx) = std::sync::mpsc::sync_channel(prefetch - 1);
            let worker = std::thread::Builder::new()
                .name("qemesh-loader".into())
                .spawn(move || produce(&data, &opts, start, tx));
            match worker {
                Ok(handle) => Source::Thread {
                    rx: Some(rx),
                    worker: Some(handle),
                },
                Err(e) => {
                    // surface the failure from next(), as the API promises for errors
                    let (tx, rx) = std::sync::mpsc::sync_channel(1);
                    let _ = tx.send(Err(Error::input(format!(
                        "cannot start the loader thread: {e}"
                    ))));
                    Source::Thread {
                        rx: Some(rx),
                        worker: None,
                    }
                }
            }
        };
        Loader {
            source,
            position: start,
            batches_per_epoch,
        }
    }

    /// The position of the batch the next call returns (what a checkpoint saves after
    /// training on the batches returned so far).
    pub fn position(&self) -> LoaderPosition {
        self.position
    }

    pub fn batches_per_epoch(&self) -> u64 {
        self.batches_per_epoch
    }

    /// The next batch; advances to the next epoch after the last batch of one.
    #[allow(clippy::should_implement_trait)]
    pub fn next(&mut self) -> Result<HostBatch> {
        let batch = match &mut self.source {
            Source::Inline { data, opts, failed } => {
                if *failed {
                    return Err(Error::input("the loader stopped after an earlier error"));
                }
                let r = data.collate(opts, self.position);
                *failed = r.is_err();
                r?
            }
            Source::Thread { rx, .. } => match rx.as_ref().map(|r| r.recv()) {
                Some(Ok(r)) => r?,
                _ => return Err(Error::input("the loader stopped after an earlier error")),
            },
        };
        self.position = batch.position.next(self.batches_per_epoch);
        Ok(batch)
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        if let Source::Thread { rx, worker } = &mut self.source {
            // closing the channel makes the worker's next send fail, which ends it
            drop(rx.take());
            if let Some(w) = worker.take() {
                let _ = w.join();
            }
        }
    }
}

/// The worker: collate from `start` on until the receiver goes away or an error (sent,
/// then the worker ends). A panic in collation becomes an error too.
fn produce(
    data: &SplitData,
    opts: &BatchOptions,
    start: LoaderPosition,
    tx: SyncSender<Result<HostBatch>>,
) {
    let bpe = data.batches_per_epoch(opts);
    let mut pos = start;
    loop {
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| data.collate(opts, pos)))
            .unwrap_or_else(|_| {
                Err(Error::input(format!(
                    "internal error collating batch {pos:?} of split '{}' (please report)",
                    data.split
                )))
            });
        let stop = r.is_err();
        // send fails once the receiver is gone, also while blocked on a full queue
        if tx.send(r).is_err() || stop {
            return;
        }
        pos = pos.next(bpe);
    }
}
