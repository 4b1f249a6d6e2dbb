//! `qemesh train diffusion`: ε- or v-prediction (the config's `diffusion.prediction`) with
//! the L1 loss on normalised latents, AdamW
//! with warm-up + cosine LR and clipping, an EMA of the weights (kept beside the training
//! weights, never over them), and the services of `train vae`: log.csv, loss.png, atomic
//! rotating checkpoints, exact `--resume` (parameters, moments, EMA, data position; the
//! timesteps, noise and dropout of step s are keyed by (seed, s)), the NaN guard and Ctrl-C.
//! Every `sample_every` steps a few latents are sampled with the EMA weights, decoded and
//! extracted, and the fraction of valid solids goes to val.csv.
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use super::dist::{self, Group};
use super::run::{run_loop, LoopSettings, Recipe, StepReport, ValidateWhen, Validation};
use super::{fmt_f, LrSchedule, RunDir};
use crate::data::batch::{LoaderPosition, SplitData};
use crate::geometry::rng::Rng;
use crate::gpu::Gpu;
use crate::model::config::UnetConfig;
use crate::model::diffusion::{q_sample, sample, target, ClipRange, Sampler, Schedule};
pub use crate::model::files::{
    latent_metadata, load_diffusion, unet_from_file, KIND_DIFFUSION, KIND_DIFFUSION_TRAIN,
};
use crate::model::generate::{finish_sample, SampleStats};
use crate::model::latents::{file_hash, LatentCache, LatentStats};
use crate::model::unet::Unet;
use crate::model::{bridge, Vae};
use crate::nn::store::{AdamWConfig, StoreAdamW, StoreEma};
use crate::nn::streams;
use crate::nn::Ctx;
use crate::ops;
use crate::ponq::extract::ExtractOptions;
use crate::tensor::{no_grad, Tensor};
use crate::{Error, Result};

/// Fraction of conditional training rows given the null label (so it means "any category").
const NULL_LABEL_RATE: f32 = 0.1;

/// Where the latents come from.
#[derive(Clone, Debug)]
pub enum LatentSource {
    /// An existing cache (`DIR/latents.safetensors`).
    Cache(PathBuf),
    /// Encode the train split of a prepared dataset with a VAE once, into `RUN_DIR/latents`.
    Encode { data: PathBuf, vae: PathBuf },
}

#[derive(Clone, Debug)]
pub struct TrainDiffusionOptions {
    pub latents: LatentSource,
    /// The VAE that decodes samples during training (from `Encode`, or given with a cache;
    /// `None`: no sample check).
    pub vae: Option<PathBuf>,
    pub config: UnetConfig,
    pub out: PathBuf,
    pub resume: bool,
    pub seed: u64,
    /// Condition on the dataset's categories (a label embedding), when it has them.
    pub conditional: bool,
    pub progress: bool,
    pub stop_at: Option<u64>,
}

#[derive(Clone, Debug, Default)]
pub struct DiffusionSummary {
    pub first_step: u64,
    pub steps: u64,
    pub losses: Vec<f32>,
    pub stopped_by_user: bool,
    pub wall_seconds: f64,
    pub latents_per_second: f64,
    /// Valid-solid fraction of the last sample check.
    pub last_valid_fraction: Option<f64>,
}

/// The training latents, normalised, with what every later file carries.
pub struct TrainingLatents {
    pub cache: LatentCache,
    /// The statistics of the config's normalisation (what the files carry).
    pub stats: LatentStats,
    /// `[N, c, n³]`, normalised by `stats`.
    pub normalized: Vec<f32>,
    /// Label per row (indices into `labels`), when conditional.
    pub rows_labels: Option<Vec<usize>>,
    pub labels: Vec<String>,
}

/// `writer`: this process saves an encoded cache (the other ranks of a data-parallel run
/// encode the same latents and keep them in memory).
fn load_latents(
    opts: &TrainDiffusionOptions,
    run: &RunDir,
    gpu: &Gpu,
    writer: bool,
) -> Result<TrainingLatents> {
    let norm = opts.config.diffusion.latent_norm;
    let cache = match &opts.latents {
        LatentSource::Cache(dir) => LatentCache::load(dir)?,
        LatentSource::Encode { data, vae } => {
            let dir = run.dir.join("latents");
            let hash = file_hash(vae)?;
            let cached = dir.join(crate::model::latents::CACHE_FILE);
            match LatentCache::load(&cached) {
                Ok(c) if c.vae_hash == hash => c,
                _ => {
                    let v = super::vae::load_vae(gpu, vae)?;
                    let split = SplitData::open(data, "train")?;
                    eprintln!(
                        "encoding {} training shapes with {} into {}",
                        split.len(),
                        vae.display(),
                        dir.display()
                    );
                    let mut c = LatentCache::encode(&v, &split, &hash, 8)?;
                    if writer {
                        c.save(&dir)?;
                    }
                    c
                }
            }
        }
    };
    let plane = cache.side.pow(3);
    let stats = LatentStats::of_with(&cache.data, cache.len(), cache.channels, norm)?;
    let normalized = stats.normalize_host(&cache.data, plane);
    let labels = if opts.conditional {
        cache.labels()
    } else {
        Vec::new()
    };
    if opts.conditional && labels.is_empty() {
        return Err(Error::config(format!(
            "{}: --conditional needs a category for every shape (the manifest has none for some)",
            cache.path.display()
        )));
    }
    let rows_labels = (!labels.is_empty()).then(|| {
        cache
            .categories
            .iter()
            .map(|c| {
                labels
                    .iter()
                    .position(|l| Some(l) == c.as_ref())
                    .expect("from the same list")
            })
            .collect()
    });
    Ok(TrainingLatents {
        cache,
        stats,
        normalized,
        rows_labels,
        labels,
    })
}

/// Sample `count` latents with `unet` (DDIM, `steps`), decode them with `vae` and count the
/// valid solids, judged as `sample` judges them: the float32 mesh as written
/// ([`finish_sample`]).
pub fn sample_check(
    unet: &Unet,
    vae: &Vae,
    stats: &LatentStats,
    count: usize,
    steps: usize,
    seed: u64,
) -> Result<f64> {
    let _g = no_grad();
    let ids: Vec<u64> = (0..count as u64).collect();
    let labels = (unet.classes > 0).then(|| vec![unet.null_label(); count]);
    let clip = ClipRange::of_latents(unet.store.gpu(), &stats)?;
    let x = sample(
        unet,
        &Sampler::Ddim {
            steps,
            eta: 0.0,
            spacing: crate::model::diffusion::Spacing::Leading,
        },
        labels.as_deref(),
        Some(&clip),
        seed,
        &ids,
        |_, _| {},
    )?;
    let z = stats.denormalize(&x)?;
    let mut valid = 0usize;
    for d in bridge::decode(vae, &z)? {
        let shape = finish_sample(SampleStats::default(), &d, &ExtractOptions::default())?;
        valid += shape.stats.valid as usize;
    }
    Ok(valid as f64 / count.max(1) as f64)
}

/// The rows of batch `position` in the epoch's seeded order (full batches only).
fn batch_rows(n: usize, batch: usize, seed: u64, pos: LoaderPosition) -> Vec<usize> {
    let mut order: Vec<usize> = (0..n).collect();
    let mut rng = Rng::derive(seed, pos.epoch);
    for i in (1..n).rev() {
        order.swap(i, rng.below(i + 1));
    }
    let first = pos.batch_in_epoch as usize * batch;
    order[first..first + batch].to_vec()
}

/// The U-Net's part of the training loop.
struct DiffusionRecipe<'a> {
    gpu: &'a Gpu,
    cfg: &'a UnetConfig,
    seed: u64,
    data: TrainingLatents,
    unet: Unet,
    sched: Schedule,
    opt: StoreAdamW,
    ema: StoreEma,
    /// The VAE and the second U-Net (holding the EMA weights) of the sample check.
    check: Option<(Vae, Unet)>,
    position: LoaderPosition,
    batches_per_epoch: u64,
    meta_base: BTreeMap<String, String>,
    /// The computed step's loss, global batch and start (its gradients accumulated).
    pending: Option<(f32, usize, Instant)>,
    last_valid_fraction: Option<f64>,
    dist: Option<dist::Ranks>,
}

impl Recipe for DiffusionRecipe<'_> {
    fn compute(&mut self, step: u64, _lr: f32) -> Result<Vec<(&'static str, f32)>> {
        let (gpu, cfg, data, unet) = (self.gpu, self.cfg, &self.data, &self.unet);
        let (c, n) = (data.cache.channels, data.cache.side);
        let per = c * n.pow(3);
        let global_rows = batch_rows(data.cache.len(), cfg.train.batch, self.seed, self.position);
        let whole = global_rows.len();
        // a data-parallel rank computes its rows of the global batch; the draws below are
        // the whole batch's, so each row's timestep, label and noise do not depend on it
        let (first, b) = match &self.dist {
            Some(d) => d.group.share(whole)?,
            None => (0, whole),
        };
        let batch_rows = &global_rows[first..first + b];
        let mut x0 = Vec::with_capacity(b * per);
        for &r in batch_rows {
            x0.extend_from_slice(&data.normalized[r * per..(r + 1) * per]);
        }
        let x0 = Tensor::from_vec(gpu, &[b, c, n, n, n], x0)?;
        // timesteps and null labels of step s: the CPU twin of Philox keyed by (seed, s)
        let steps_t = cfg.diffusion.timesteps;
        let u =
            ops::random::uniform_cpu(2 * whole, self.seed ^ streams::DIFFUSION_TIMESTEP_KEY, step);
        let ts: Vec<usize> = u[first..first + b]
            .iter()
            .map(|&u| ((u * steps_t as f32) as usize).min(steps_t - 1))
            .collect();
        let labels: Option<Vec<usize>> = data.rows_labels.as_ref().map(|l| {
            batch_rows
                .iter()
                .zip(&u[whole + first..])
                .map(|(&r, &u)| {
                    if u < NULL_LABEL_RATE {
                        unet.null_label()
                    } else {
                        l[r]
                    }
                })
                .collect()
        });
        let ctx = Ctx::train(self.seed, step).with_part(first, whole);
        let eps = ctx.normal_rows(gpu, x0.shape(), streams::DIFFUSION_TRAIN_NOISE)?;
        let started = Instant::now();
        let x_t = q_sample(&self.sched, &x0, &eps, &ts)?;
        let pred = unet.forward(&x_t, &ts, labels.as_deref(), &ctx)?;
        let goal = target(&self.sched, cfg.diffusion.prediction, &x0, &eps, &ts)?;
        let mut loss = ops::l1(&pred, &goal)?;
        if b != whole {
            // the mean over this part's elements, as its share of the whole batch's mean
            loss = loss.scale((b as f64 / whole as f64) as f32)?;
        }
        let grads = loss.backward()?;
        let mut terms = vec![loss.item()?];
        self.unet.store.accumulate_grads(&grads)?;
        drop(grads);
        if let Some(d) = &mut self.dist {
            d.sum_step(step + 1, &self.unet.store.trainable(), &mut terms, started)?;
        }
        let lv = terms[0];
        self.pending = Some((lv, whole, started));
        Ok(vec![("l1", lv)])
    }

    fn apply(&mut self, _step: u64, lr: f32) -> Result<StepReport> {
        let (lv, b, started) = self
            .pending
            .take()
            .ok_or_else(|| Error::config("diffusion step applied before it was computed"))?;
        self.opt.set_lr(lr);
        self.opt.step()?;
        self.opt.zero_grad();
        self.ema.update()?;
        let grad_norm = self.opt.inner.last_grad_norm()?.unwrap_or(f32::NAN);
        self.position = self.position.next(self.batches_per_epoch);
        let rate = b as f64 / started.elapsed().as_secs_f64();
        Ok(StepReport {
            row: vec![
                fmt_f(lv as f64),
                self.position.epoch.to_string(),
                fmt_f(lr as f64),
                fmt_f(grad_norm as f64),
                format!("{rate:.3}"),
            ],
            examples: b,
            message: format!("l1 {lv:.4} {rate:.2} latents/s"),
            epoch_done: None,
        })
    }

    fn agree_stop(&mut self, local: bool) -> Result<bool> {
        Ok(self.dist.as_ref().map_or(local, dist::Ranks::stop))
    }

    fn validate(&mut self, step: u64) -> Result<Option<Validation>> {
        let Some((vae, net)) = &self.check else {
            return Ok(None);
        };
        let t = &self.cfg.train;
        self.ema.copy_into(&net.store)?;
        let f = sample_check(
            net,
            vae,
            &self.data.stats,
            t.sample_count,
            t.sample_steps,
            step,
        )?;
        self.last_valid_fraction = Some(f);
        Ok(Some(Validation {
            row: vec![
                step.to_string(),
                t.sample_count.to_string(),
                format!("{:.1}", 100.0 * f),
            ],
            score: None,
            message: format!(
                "step {step}: {} of {} EMA samples are valid solids",
                (f * t.sample_count as f64).round(),
                t.sample_count
            ),
        }))
    }

    fn save(&mut self, run: &RunDir, step: u64, _best: f64) -> Result<()> {
        let mut tensors = self.unet.store.named_tensors();
        let (moments, steps) = self.opt.state();
        tensors.extend(moments);
        tensors.extend(self.ema.state());
        let mut meta = self.meta_base.clone();
        meta.insert("kind".into(), KIND_DIFFUSION_TRAIN.into());
        meta.insert("step".into(), step.to_string());
        meta.insert("seed".into(), self.seed.to_string());
        meta.insert("adamw_steps".into(), steps);
        meta.insert(
            "loader_position".into(),
            serde_json::to_string(&self.position).expect("plain JSON"),
        );
        dist::note_world(&mut meta, self.dist.as_ref());
        run.save_checkpoint(step, &tensors, &self.cfg.to_json(), &meta)?;
        let mut wmeta = self.meta_base.clone();
        wmeta.insert("kind".into(), KIND_DIFFUSION.into());
        wmeta.insert("step".into(), step.to_string());
        let ema_t = self.ema.named_tensors();
        let named: Vec<(&str, &Tensor)> = ema_t.iter().map(|(n, t)| (n.as_str(), t)).collect();
        crate::nn::checkpoint::save(
            run.dir.join("diffusion.safetensors"),
            &named,
            &self.cfg.to_json(),
            &wmeta,
        )
    }
}

/// Restore a run from its last checkpoint after checking that it is this run (network,
/// latent shape, labels, diffusion settings, latent statistics): weights, optimizer, EMA,
/// step and data position. Returns `(step, position)`.
fn resume_diffusion(
    gpu: &Gpu,
    run: &RunDir,
    opts: &TrainDiffusionOptions,
    data: &TrainingLatents,
    unet: &Unet,
    opt: &mut StoreAdamW,
    ema: &mut StoreEma,
) -> Result<(u64, LoaderPosition)> {
    let cfg = &opts.config;
    let (c, n) = (data.cache.channels, data.cache.side);
    let ck = run.resume_checkpoint()?;
    if ck.metadata.get("kind").map(String::as_str) != Some(KIND_DIFFUSION_TRAIN) {
        return Err(Error::bad_file(
            &ck.path,
            "not a diffusion training checkpoint",
        ));
    }
    let (theirs, stats, labels) = unet_from_file(gpu, &ck)?;
    if theirs.config.architecture() != cfg.architecture()
        || (theirs.latent_channels, theirs.latent_n) != (c, n)
        || labels != data.labels
    {
        return Err(Error::bad_file(
            &ck.path,
            format!(
                "its network (config {}, {}×{}³ latent, {} labels) differs from the requested \
                 config {} on {c}×{n}³ latents with {} labels",
                theirs.config.name,
                theirs.latent_channels,
                theirs.latent_n,
                labels.len(),
                cfg.name,
                data.labels.len()
            ),
        ));
    }
    if theirs.config.diffusion != cfg.diffusion {
        return Err(Error::bad_file(
            &ck.path,
            format!(
                "it was trained with the diffusion settings {}, the config asks for {}",
                serde_json::to_string(&theirs.config.diffusion).expect("plain JSON"),
                serde_json::to_string(&cfg.diffusion).expect("plain JSON")
            ),
        ));
    }
    if stats != data.stats {
        return Err(Error::bad_file(
            &ck.path,
            "its latent statistics differ from these latents' (another VAE or dataset?)",
        ));
    }
    unet.store.load_from(&ck, false)?;
    let (step, position) = super::resume_optimizer_and_position(&ck, opt, opts.seed)?;
    ema.load_state(&ck)?;
    eprintln!("resuming {} at step {step}", run.dir.display());
    Ok((step, position))
}

/// Train (or resume) the diffusion U-Net. See the module doc.
pub fn train_diffusion(gpu: &Gpu, opts: &TrainDiffusionOptions) -> Result<DiffusionSummary> {
    train_diffusion_in(gpu, opts, None)
}

/// [`train_diffusion`] as one rank of a data-parallel `group` (`None`: one process): every
/// rank calls it with the same options; rank 0 writes the run folder.
pub fn train_diffusion_in(
    gpu: &Gpu,
    opts: &TrainDiffusionOptions,
    group: Option<&Group>,
) -> Result<DiffusionSummary> {
    let cfg = &opts.config;
    cfg.validate()?;
    let t = &cfg.train;
    let writer = group.is_none_or(Group::is_writer);
    let run = RunDir::create(&opts.out, t.keep_checkpoints)?;
    let data = load_latents(opts, &run, gpu, writer)?;
    let (c, n) = (data.cache.channels, data.cache.side);
    let rows = data.cache.len();
    if rows < t.batch {
        return Err(Error::config(format!(
            "{}: {rows} latents, fewer than one batch of {}",
            data.cache.path.display(),
            t.batch
        )));
    }
    let unet = Unet::new(gpu, cfg, c, n, data.labels.len(), opts.seed)?;
    let mut opt: StoreAdamW = unet.store.adamw(&AdamWConfig {
        lr: t.lr,
        weight_decay: t.weight_decay,
        max_grad_norm: Some(t.clip),
        ..Default::default()
    })?;
    let mut ema = unet.store.ema(t.ema_decay)?;
    let (step, position) = if opts.resume {
        resume_diffusion(gpu, &run, opts, &data, &unet, &mut opt, &mut ema)?
    } else {
        super::refuse_existing_run(&run)?;
        (0, LoaderPosition::default())
    };
    let vae_path = opts.vae.clone().or(match &opts.latents {
        LatentSource::Encode { vae, .. } => Some(vae.clone()),
        LatentSource::Cache(_) => None,
    });
    // the sample check is rank 0's
    let check = match (&vae_path, t.sample_every) {
        (Some(p), s) if s > 0 && writer => Some((
            super::vae::load_vae(gpu, p)?,
            Unet::new(gpu, cfg, c, n, data.labels.len(), opts.seed)?,
        )),
        _ => None,
    };
    let meta_base = latent_metadata(&unet, &data.stats, &data.labels);
    let mut recipe = DiffusionRecipe {
        gpu,
        cfg,
        seed: opts.seed,
        sched: Schedule::from_config(&cfg.diffusion),
        batches_per_epoch: (rows / t.batch) as u64,
        data,
        unet,
        opt,
        ema,
        check,
        position,
        meta_base,
        pending: None,
        last_valid_fraction: None,
        dist: dist::Ranks::open(group, &run, t.batch, step)?,
    };
    let settings = LoopSettings {
        run: &run,
        log_header: vec!["step", "loss", "epoch", "lr", "grad_norm", "latents_per_s"],
        val_header: vec!["step", "samples", "valid_pct"],
        schedule: LrSchedule {
            lr: t.lr,
            min_lr: t.lr * 0.1,
            warmup: t.warmup_steps,
            total: t.max_steps,
        },
        max_steps: t.max_steps,
        stop_at: opts.stop_at,
        checkpoint_every: t.checkpoint_every,
        validate: match t.sample_every {
            0 => ValidateWhen::Never,
            every => ValidateWhen::Every(every),
        },
        progress: opts.progress,
        writer,
    };
    let out = run_loop(&mut recipe, &settings, step, f64::INFINITY)?;
    Ok(DiffusionSummary {
        first_step: out.first_step,
        steps: out.steps,
        losses: out.losses,
        stopped_by_user: out.stopped_by_user,
        wall_seconds: out.wall_seconds,
        latents_per_second: out.examples_per_second,
        last_valid_fraction: recipe.last_valid_fraction,
    })
}
