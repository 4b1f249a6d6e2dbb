//! `qemesh train vae`: AdamW with warm-up + cosine LR and gradient clipping on prepared
//! data; log.csv (one row per step), val.csv (one row per validation), loss.png, atomic
//! rotating checkpoints with `last` and `best`, exact `--resume` (parameters, optimizer
//! moments and steps, loader position; the noise of step s is keyed by (seed, s)), a NaN
//! guard that stops before the bad update, and Ctrl-C that saves and exits 0.
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use super::dist::{self, Group};
use super::run::{run_loop, LoopSettings, Recipe, StepReport, ValidateWhen, Validation};
use super::{fmt_f, LrSchedule, RunDir};
use crate::data::batch::{BatchOptions, HostBatch, Loader, LoaderPosition, SplitData};
use crate::geometry::sample::SurfaceSamples;
use crate::gpu::Gpu;
use crate::model::bridge;
pub use crate::model::files::{
    check_same_architecture, load_vae, meta_value, EMA_UPDATES_KEY, KIND_KEY, KIND_VAE,
    KIND_VAE_TRAIN,
};
use crate::model::losses::{vae_loss, VaeBatch, TERM_NAMES};
use crate::model::{Vae, VaeConfig};
use crate::nn::store::{AdamWConfig, StoreAdamW, StoreEma};
use crate::nn::{Checkpoint, Ctx};
use crate::ponq::check::check_mesh;
use crate::ponq::extract::{extract, ExtractOptions};
use crate::ponq::metrics::{metrics_against, MetricOptions};
use crate::tensor::no_grad;
use crate::{Error, Result};

#[derive(Clone, Debug)]
pub struct TrainVaeOptions {
    pub data: PathBuf,
    pub config: VaeConfig,
    pub out: PathBuf,
    pub resume: bool,
    pub seed: u64,
    /// Validate every this many steps (None: at the end of every epoch).
    pub val_every: Option<u64>,
    /// Print the progress line (off in tests).
    pub progress: bool,
    /// Batches collated ahead on the loader thread (0: inline).
    pub prefetch: usize,
    /// Stop at this step with a checkpoint (the schedule still spans `max_steps`), to go
    /// on later with `resume`: how a long run is split across sessions.
    pub stop_at: Option<u64>,
    /// Start from the weights of this VAE file or checkpoint (same architecture) with a
    /// fresh optimizer, schedule and step count: fine-tuning on other data.
    pub init: Option<PathBuf>,
    /// Parameter-name prefixes to hold fixed (`encoder`, `decoder.head_points`,
    /// `occupancy`...): they get no gradient, no optimizer state and no average. Fine-tuning
    /// the decoders with the encoder frozen keeps the latent space a trained U-Net knows.
    pub freeze: Vec<String>,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct ValReport {
    pub step: u64,
    pub shapes: usize,
    /// Cell-occupancy accuracy at every cell centre.
    pub occupancy_accuracy: f64,
    /// Median squared Chamfer (both ways summed, [-1,1] frame) of the reconstructions and
    /// of the ground-truth PoNQ's own extraction, against the prepared samples.
    pub chamfer_median: f64,
    pub gt_chamfer_median: f64,
    /// Closed meshes, and valid solids (closed, manifold, no self-intersection, outward).
    pub watertight_fraction: f64,
    pub valid_fraction: f64,
}

#[derive(Clone, Debug, Default)]
pub struct TrainSummary {
    pub first_step: u64,
    pub steps: u64,
    /// The total loss of every step run by this call, in order.
    pub losses: Vec<f32>,
    pub stopped_by_user: bool,
    pub wall_seconds: f64,
    pub shapes_per_second: f64,
    pub last_val: Option<ValReport>,
}

/// `shapes_per_s` is the step alone (upload, forward, backward, AdamW); `wall_s` is this
/// leg's wall time so far, loading, validation and checkpoints included, so a leg's mean
/// throughput is its shapes over its last `wall_s`.
const LOG_EXTRA: [&str; 6] = [
    "epoch",
    "lr",
    "grad_norm",
    "shapes_per_s",
    "gpu_mb",
    "wall_s",
];
const VAL_HEADER: [&str; 8] = [
    "step",
    "shapes",
    "occupancy_accuracy",
    "chamfer_median",
    "gt_chamfer_median",
    "chamfer_ratio",
    "watertight_pct",
    "valid_pct",
];
/// Reference samples per shape for the validation Chamfer.
const VAL_SAMPLES: usize = 20_000;

fn log_header() -> Vec<&'static str> {
    let mut h = vec!["step"];
    h.extend(TERM_NAMES);
    h.extend(LOG_EXTRA);
    h
}

fn batch_options(cfg: &VaeConfig, seed: u64, train: bool) -> BatchOptions {
    BatchOptions {
        batch: cfg.train.batch,
        surface_samples: cfg.train.surface_samples,
        occupancy_points: cfg.train.occupancy_points,
        seed,
        shuffle: train,
        drop_last: train,
        occupancy_at_centres: cfg.train.occupancy_at_centres,
    }
}

/// Strided subset of a record's samples (they are sorted by cell, so a prefix would not do).
pub fn reference_samples(rec: &crate::data::dataset::ShapeRecord, count: usize) -> SurfaceSamples {
    let n = rec.sample_points.len();
    let stride = n.div_ceil(count.max(1)).max(1);
    let w = |p: &[f32; 3]| glam::DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64);
    let idx: Vec<usize> = (0..n).step_by(stride).collect();
    SurfaceSamples {
        points: idx.iter().map(|&i| w(&rec.sample_points[i])).collect(),
        normals: idx.iter().map(|&i| w(&rec.sample_normals[i])).collect(),
        faces: vec![0; idx.len()],
    }
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let m = v.len() / 2;
    if v.len() % 2 == 1 {
        v[m]
    } else {
        0.5 * (v[m - 1] + v[m])
    }
}

/// Reconstruct up to `limit` shapes of `data` (μ of z, D_occ at every cell centre, the
/// extraction) and measure them: the first `limit` of one fixed shuffle of the split, so
/// that every category of a multi-category split is represented. `gt_cache` keeps the ground-truth Chamfer per shape id.
pub fn validate(
    vae: &Vae,
    data: &SplitData,
    limit: usize,
    step: u64,
    gt_cache: &mut HashMap<String, f64>,
) -> Result<ValReport> {
    let _g = no_grad();
    let cfg = &vae.config;
    let gpu = vae.store.gpu().clone();
    let mut opts = batch_options(cfg, 0, false);
    opts.batch = opts.batch.min(4);
    // A fixed shuffle (seed 0, epoch 0): the first `limit` shapes of a split sorted by name
    // are all of its first category; shuffled, they are the same mix at every validation.
    opts.shuffle = true;
    let total = limit.min(data.len());
    let metric = MetricOptions {
        samples: VAL_SAMPLES,
        ..Default::default()
    };
    let (mut acc, mut cells) = (0usize, 0usize);
    let (mut ch, mut gt) = (Vec::new(), Vec::new());
    let (mut closed, mut valid) = (0usize, 0usize);
    let mut done = 0;
    let mut pos = LoaderPosition::default();
    while done < total {
        let host = data.collate(&opts, pos)?;
        pos.batch_in_epoch += 1;
        let b = host.batch.min(total - done);
        let m = cfg.grid_n + 1;
        let sdf = crate::tensor::Tensor::from_slice(&gpu, &[host.batch, 1, m, m, m], &host.sdf)?;
        let (mu, _) = vae.encode(&sdf, &Ctx::eval())?;
        let decoded = bridge::decode(vae, &mu)?;
        let n3 = cfg.grid_n.pow(3);
        for (i, d) in decoded.iter().enumerate().take(b) {
            let target = &host.occupancy[i * n3..(i + 1) * n3];
            acc += d
                .cell_logits
                .iter()
                .zip(target)
                .filter(|(l, t)| (**l > 0.0) == (**t > 0.5))
                .count();
            cells += n3;
            let rec = data
                .records()
                .iter()
                .find(|r| r.meta.shape_id == host.shape_ids[i])
                .ok_or_else(|| Error::input("validation batch names an unknown shape"))?;
            let reference = reference_samples(rec, VAL_SAMPLES);
            if d.ponq.cells.is_empty() {
                ch.push(f64::INFINITY);
            } else {
                let (mesh, _) = extract(&d.ponq, &ExtractOptions::default());
                let c = check_mesh(&mesh);
                closed += c.closed as usize;
                valid += c.is_valid_solid() as usize;
                ch.push(if mesh.num_triangles() == 0 {
                    f64::INFINITY
                } else {
                    metrics_against(&reference, &mesh, &metric, 0).chamfer
                });
            }
            let id = rec.meta.shape_id.clone();
            let g = match gt_cache.get(&id) {
                Some(&g) => g,
                None => {
                    let (mesh, _) = extract(&rec.ponq(), &ExtractOptions::default());
                    let g = metrics_against(&reference, &mesh, &metric, 0).chamfer;
                    gt_cache.insert(id, g);
                    g
                }
            };
            gt.push(g);
        }
        done += b;
        if host.batch == 0 {
            break;
        }
    }
    let n = done.max(1) as f64;
    Ok(ValReport {
        step,
        shapes: done,
        occupancy_accuracy: acc as f64 / cells.max(1) as f64,
        chamfer_median: median(&mut ch),
        gt_chamfer_median: median(&mut gt),
        watertight_fraction: closed as f64 / n,
        valid_fraction: valid as f64 / n,
    })
}

/// Metadata key of a training checkpoint: its frozen prefixes, comma-separated.
pub const FROZEN_KEY: &str = "frozen";

/// Freeze the parameters under each prefix; an error for a prefix that names none.
fn freeze(vae: &Vae, prefixes: &[String]) -> Result<()> {
    for p in prefixes {
        if vae.store.set_frozen(p, true) == 0 {
            let mut tops: Vec<String> = vae
                .store
                .named_tensors()
                .iter()
                .filter_map(|(n, _)| n.split('.').next().map(str::to_string))
                .collect();
            tops.dedup();
            return Err(Error::config(format!(
                "--freeze {p}: no parameter of config {} starts with it (its parameters start \
                 with {}; `qemesh checkpoint-info` on a VAE file lists every name)",
                vae.config.name,
                tops.join(", ")
            )));
        }
    }
    Ok(())
}

/// Everything a training checkpoint holds besides the config.
fn checkpoint_state(
    vae: &Vae,
    opt: &StoreAdamW,
    ema: Option<&StoreEma>,
    frozen: &[String],
    step: u64,
    next: LoaderPosition,
    seed: u64,
    best: f64,
) -> (
    Vec<(String, crate::tensor::Tensor)>,
    BTreeMap<String, String>,
) {
    let mut tensors = vae.store.named_tensors();
    let (moments, steps) = opt.state();
    tensors.extend(moments);
    let mut meta = BTreeMap::new();
    meta.insert(KIND_KEY.into(), KIND_VAE_TRAIN.into());
    meta.insert("step".into(), step.to_string());
    meta.insert("seed".into(), seed.to_string());
    meta.insert(
        "loader_position".into(),
        serde_json::to_string(&next).expect("plain JSON"),
    );
    meta.insert("adamw_steps".into(), steps);
    meta.insert("best_chamfer".into(), best.to_string());
    meta.insert(FROZEN_KEY.into(), frozen.join(","));
    if let Some(ema) = ema {
        tensors.extend(ema.state());
        meta.insert(EMA_UPDATES_KEY.into(), ema.inner.updates.to_string());
    }
    (tensors, meta)
}

/// Write the weights-only file (`RUN_DIR/vae.safetensors`): what `reconstruct`, the
/// latent cache and `bundle` read.
pub fn save_weights(vae: &Vae, path: &Path, step: u64) -> Result<()> {
    let mut meta = BTreeMap::new();
    meta.insert(KIND_KEY.into(), KIND_VAE.into());
    meta.insert("step".into(), step.to_string());
    vae.store.save(path, &vae.config.to_json(), &meta)
}

fn val_row(v: &ValReport) -> Vec<String> {
    vec![
        v.step.to_string(),
        v.shapes.to_string(),
        fmt_f(v.occupancy_accuracy),
        fmt_f(v.chamfer_median),
        fmt_f(v.gt_chamfer_median),
        fmt_f(v.chamfer_median / v.gt_chamfer_median),
        format!("{:.1}", 100.0 * v.watertight_fraction),
        format!("{:.1}", 100.0 * v.valid_fraction),
    ]
}

fn val_message(v: &ValReport) -> String {
    format!(
        "validation at step {}: {} shapes, occupancy accuracy {:.4}, Chamfer median {:.3e} \
         (ground-truth PoNQ {:.3e}, ratio {:.2}), watertight {:.0} %, valid solids {:.0} %",
        v.step,
        v.shapes,
        v.occupancy_accuracy,
        v.chamfer_median,
        v.gt_chamfer_median,
        v.chamfer_median / v.gt_chamfer_median,
        100.0 * v.watertight_fraction,
        100.0 * v.valid_fraction
    )
}

/// The VAE's part of the training loop.
struct VaeRecipe<'a> {
    gpu: &'a Gpu,
    cfg: &'a VaeConfig,
    seed: u64,
    frozen: Vec<String>,
    vae: Vae,
    /// The weight average and the second network it is evaluated in (validation and the
    /// weights file use it; training goes on with the live weights).
    ema: Option<StoreEma>,
    averaged: Option<Vae>,
    opt: StoreAdamW,
    loader: Loader,
    batches_per_epoch: u64,
    test: Option<SplitData>,
    gt_cache: HashMap<String, f64>,
    started: Instant,
    pending: Option<PendingStep>,
    last_val: Option<ValReport>,
    /// The data-parallel group this rank computes its share of each batch in.
    dist: Option<dist::Ranks>,
}

/// A computed step waiting for [`Recipe::apply`] (its gradients already accumulated into
/// the parameters, summed over the ranks in a data-parallel run).
struct PendingStep {
    terms: Vec<f32>,
    host_batch: usize,
    position: LoaderPosition,
    started: Instant,
}

/// The network validation measures and the weights file holds: the average when the run
/// keeps one (its shadows copied in first), else the live weights.
fn eval_net<'v>(
    vae: &'v Vae,
    ema: &Option<StoreEma>,
    averaged: &'v Option<Vae>,
) -> Result<&'v Vae> {
    match (ema, averaged) {
        (Some(e), Some(net)) => {
            e.copy_into(&net.store)?;
            Ok(net)
        }
        _ => Ok(vae),
    }
}

impl Recipe for VaeRecipe<'_> {
    fn compute(&mut self, step: u64, _lr: f32) -> Result<Vec<(&'static str, f32)>> {
        let host: HostBatch = self.loader.next()?;
        let mut ctx = Ctx::train(self.seed, step);
        let batch = match &self.dist {
            None => VaeBatch::upload(self.gpu, &host, self.cfg)?,
            Some(d) => {
                // this rank's rows of the global batch, its losses its part of the whole's
                let (first, count) = d.group.share(host.batch)?;
                ctx = ctx.with_part(first, host.batch);
                let part = dist::rows_of(&host, first, count)?;
                VaeBatch::upload(self.gpu, &part, self.cfg)?.as_part_of(&host)?
            }
        };
        let started = Instant::now();
        let loss = vae_loss(&self.vae, &batch, &ctx)?;
        let grads = loss.total.backward()?;
        let mut terms = loss.terms.to_vec()?;
        self.vae.store.accumulate_grads(&grads)?;
        drop(grads);
        if let Some(d) = &mut self.dist {
            d.sum_step(step + 1, &self.vae.store.trainable(), &mut terms, started)?;
        }
        let named = TERM_NAMES
            .iter()
            .copied()
            .zip(terms.iter().copied())
            .collect();
        self.pending = Some(PendingStep {
            terms,
            host_batch: host.batch,
            position: host.position,
            started,
        });
        Ok(named)
    }

    fn apply(&mut self, step: u64, lr: f32) -> Result<StepReport> {
        let p = self
            .pending
            .take()
            .ok_or_else(|| Error::config("VAE step applied before it was computed"))?;
        self.opt.set_lr(lr);
        self.opt.step()?;
        self.opt.zero_grad();
        if let Some(ema) = &mut self.ema {
            ema.update()?;
        }
        let grad_norm = self.opt.inner.last_grad_norm()?.unwrap_or(f32::NAN);
        let rate = p.host_batch as f64 / p.started.elapsed().as_secs_f64();
        let stats = self.gpu.pool_stats();
        let mut row: Vec<String> = p.terms.iter().map(|&v| fmt_f(v as f64)).collect();
        row.extend([
            p.position.epoch.to_string(),
            fmt_f(lr as f64),
            fmt_f(grad_norm as f64),
            format!("{rate:.3}"),
            format!("{:.1}", stats.bytes_in_use as f64 / 1048576.0),
            format!("{:.1}", self.started.elapsed().as_secs_f64()),
        ]);
        let t = &p.terms;
        let message = format!(
            "loss {:.4} (pp {:.2e} n {:.3} q {:.3} cd {:.2e} occ {:.3} kl {:.2}) {rate:.2} shapes/s",
            t[0], t[1], t[2], t[3], t[4], t[5], t[6]
        );
        let epoch_done = (p.position.batch_in_epoch + 1 == self.batches_per_epoch).then(|| {
            format!(
                "epoch {} done at step {}: GPU memory in use {:.1} MB ({} buffers created)",
                p.position.epoch,
                step + 1,
                stats.bytes_in_use as f64 / 1048576.0,
                stats.allocations
            )
        });
        Ok(StepReport {
            row,
            examples: p.host_batch,
            message,
            epoch_done,
        })
    }

    fn agree_stop(&mut self, local: bool) -> Result<bool> {
        Ok(self.dist.as_ref().map_or(local, dist::Ranks::stop))
    }

    fn validate(&mut self, step: u64) -> Result<Option<Validation>> {
        let Some(test) = &self.test else {
            return Ok(None);
        };
        let net = eval_net(&self.vae, &self.ema, &self.averaged)?;
        let v = validate(
            net,
            test,
            self.cfg.train.validate_shapes,
            step,
            &mut self.gt_cache,
        )?;
        let out = Validation {
            row: val_row(&v),
            score: Some(v.chamfer_median),
            message: val_message(&v),
        };
        self.last_val = Some(v);
        Ok(Some(out))
    }

    fn save(&mut self, run: &RunDir, step: u64, best: f64) -> Result<()> {
        let next = self.loader.position();
        let (tensors, mut meta) = checkpoint_state(
            &self.vae,
            &self.opt,
            self.ema.as_ref(),
            &self.frozen,
            step,
            next,
            self.seed,
            best,
        );
        dist::note_world(&mut meta, self.dist.as_ref());
        run.save_checkpoint(step, &tensors, &self.cfg.to_json(), &meta)?;
        let net = eval_net(&self.vae, &self.ema, &self.averaged)?;
        save_weights(net, &run.dir.join("vae.safetensors"), step)
    }
}

/// The train split, checked against the config (resolution, K, one batch at least).
fn open_train_split(opts: &TrainVaeOptions) -> Result<Arc<SplitData>> {
    let cfg = &opts.config;
    let train = Arc::new(SplitData::open(&opts.data, "train")?);
    if train.grid_n() != cfg.grid_n || train.k() != cfg.k {
        return Err(Error::config(format!(
            "{}: the data is prepared at {}³ with K = {}, config {} needs {}³ with K = {} \
             (prepare again with --resolution {} --k {}, or pick another config)",
            opts.data.display(),
            train.grid_n(),
            train.k(),
            cfg.name,
            cfg.grid_n,
            cfg.k,
            cfg.grid_n,
            cfg.k
        )));
    }
    if train.batches_per_epoch(&batch_options(cfg, opts.seed, true)) == 0 {
        return Err(Error::config(format!(
            "{}: the train split has {} shapes, fewer than one batch of {} (use --batch)",
            opts.data.display(),
            train.len(),
            cfg.train.batch
        )));
    }
    Ok(train)
}

/// Restore a run from its last checkpoint: weights, optimizer, step, data position and
/// best score. Returns `(step, position, best, checkpoint)`.
fn resume_vae(
    run: &RunDir,
    cfg: &VaeConfig,
    seed: u64,
    frozen: &[String],
    vae: &Vae,
    opt: &mut StoreAdamW,
) -> Result<(u64, LoaderPosition, f64, Checkpoint)> {
    let ck = run.resume_checkpoint()?;
    check_same_architecture(&ck, cfg)?;
    if ck.metadata.get(KIND_KEY).map(String::as_str) != Some(KIND_VAE_TRAIN) {
        return Err(Error::bad_file(&ck.path, "not a VAE training checkpoint"));
    }
    let theirs = ck.metadata.get(FROZEN_KEY).map_or("", String::as_str);
    if theirs != frozen.join(",") {
        let say = |s: &str| match s {
            "" => "nothing frozen".to_string(),
            s => format!("--freeze {}", s.replace(',', " --freeze ")),
        };
        return Err(Error::config(format!(
            "--resume: {} was trained with {}, this command asks for {} (the optimizer state \
             covers exactly the trained parameters: resume with the same --freeze)",
            ck.path.display(),
            say(theirs),
            say(&frozen.join(","))
        )));
    }
    vae.store.load_from(&ck, false)?;
    let (step, position) = super::resume_optimizer_and_position(&ck, opt, seed)?;
    let best = meta_value(&ck, "best_chamfer")?;
    eprintln!("resuming {} at step {step}", run.dir.display());
    Ok((step, position, best, ck))
}

/// The run's weight average, made after the weights are loaded (a fresh one starts from
/// them), continued from `resumed` when that checkpoint holds one. A run that turns the
/// average on part-way resets `best` (the first averaged validation becomes `best`).
fn weight_average(
    vae: &Vae,
    cfg: &VaeConfig,
    resumed: Option<&Checkpoint>,
    best: &mut f64,
) -> Result<Option<StoreEma>> {
    if cfg.train.ema_decay <= 0.0 {
        return Ok(None);
    }
    // warmed up: a run from scratch must not keep its untrained weights in the average
    let mut ema = vae.store.ema(cfg.train.ema_decay)?.with_warmup();
    if let Some(ck) = resumed {
        if ema.in_checkpoint(ck) && ck.metadata.contains_key(EMA_UPDATES_KEY) {
            ema.load_state(ck)?;
            ema.inner.updates = meta_value(ck, EMA_UPDATES_KEY)?;
        } else {
            *best = f64::INFINITY;
            eprintln!(
                "note: {} has no weight average; starting one (decay {}) from its weights",
                ck.path.display(),
                cfg.train.ema_decay
            );
        }
    }
    Ok(Some(ema))
}

/// Train (or resume training) a VAE. See the module doc.
pub fn train_vae(gpu: &Gpu, opts: &TrainVaeOptions) -> Result<TrainSummary> {
    train_vae_in(gpu, opts, None)
}

/// [`train_vae`] as one rank of a data-parallel `group` (`None`: one process): every rank
/// calls it with the same options; rank 0 writes the run folder.
pub fn train_vae_in(
    gpu: &Gpu,
    opts: &TrainVaeOptions,
    group: Option<&Group>,
) -> Result<TrainSummary> {
    let cfg = &opts.config;
    cfg.validate()?;
    if opts.resume && opts.init.is_some() {
        return Err(Error::config(
            "--init starts a new run from other weights and --resume continues this one: \
             give one of them (a resumed run already holds the weights it started from)",
        ));
    }
    let train = open_train_split(opts)?;
    // validation is rank 0's
    let writer = group.is_none_or(Group::is_writer);
    let test = match writer.then(|| SplitData::open(&opts.data, "test")) {
        None => None,
        Some(Ok(t)) => Some(t),
        Some(Err(e)) => {
            eprintln!("note: no validation ({e})");
            None
        }
    };
    let bopts = batch_options(cfg, opts.seed, true);
    let batches_per_epoch = train.batches_per_epoch(&bopts);
    let t = &cfg.train;
    let run = RunDir::create(&opts.out, t.keep_checkpoints)?;
    let vae = Vae::new(gpu, cfg, opts.seed)?;
    freeze(&vae, &opts.freeze)?;
    let mut opt = vae.store.adamw(&AdamWConfig {
        lr: t.lr,
        weight_decay: t.weight_decay,
        max_grad_norm: Some(t.clip),
        ..Default::default()
    })?;
    let (step, position, mut best, resumed) = if opts.resume {
        let (step, position, best, ck) =
            resume_vae(&run, cfg, opts.seed, &opts.freeze, &vae, &mut opt)?;
        (step, position, best, Some(ck))
    } else {
        super::refuse_existing_run(&run)?;
        if let Some(init) = &opts.init {
            let ck = Checkpoint::read(init)?;
            check_same_architecture(&ck, cfg)?;
            vae.store.load_from(&ck, false)?;
            eprintln!("starting from the weights of {}", init.display());
        }
        (0, LoaderPosition::default(), f64::INFINITY, None)
    };
    // the average serves validation and the files, which are rank 0's
    let ema = match writer {
        true => weight_average(&vae, cfg, resumed.as_ref(), &mut best)?,
        false => None,
    };
    drop(resumed);
    // The averaged network holds every weight: the frozen ones are copied once (they
    // never change), the trained ones come from the average before each use.
    let averaged = match ema {
        Some(_) => {
            let net = Vae::new(gpu, cfg, opts.seed)?;
            net.store.copy_from(&vae.store)?;
            Some(net)
        }
        None => None,
    };
    let mut recipe = VaeRecipe {
        gpu,
        cfg,
        seed: opts.seed,
        frozen: opts.freeze.clone(),
        vae,
        ema,
        averaged,
        opt,
        loader: Loader::new(train, bopts, position, opts.prefetch),
        batches_per_epoch,
        test,
        gt_cache: HashMap::new(),
        started: Instant::now(),
        pending: None,
        last_val: None,
        dist: dist::Ranks::open(group, &run, cfg.train.batch, step)?,
    };
    let settings = LoopSettings {
        run: &run,
        log_header: log_header(),
        val_header: VAL_HEADER.to_vec(),
        schedule: LrSchedule {
            lr: t.lr,
            min_lr: t.min_lr,
            warmup: t.warmup_steps,
            total: t.max_steps,
        },
        max_steps: t.max_steps,
        stop_at: opts.stop_at,
        checkpoint_every: t.checkpoint_every,
        validate: opts
            .val_every
            .map_or(ValidateWhen::EpochEnd, ValidateWhen::Every),
        progress: opts.progress,
        writer,
    };
    let out = run_loop(&mut recipe, &settings, step, best)?;
    Ok(TrainSummary {
        first_step: out.first_step,
        steps: out.steps,
        losses: out.losses,
        stopped_by_user: out.stopped_by_user,
        wall_seconds: out.wall_seconds,
        shapes_per_second: out.examples_per_second,
        last_val: recipe.last_val,
    })
}
