//! `qemesh train vae` and `qemesh train diffusion`: train the PoNQ VAE on a prepared dataset
//! (see `train::vae`) or the latent-diffusion U-Net on its latents (see `train::diffusion`).
use std::path::PathBuf;

use crate::gpu::Gpu;
use crate::model::VaeConfig;
use crate::train::dist::Group;
use crate::train::vae::{train_vae_in, TrainVaeOptions};
use crate::Result;

/// The data-parallel group this process is a rank of (`None`: one process) and its GPU.
/// Built with the feature `mpi`, a process started by `mpirun` / `srun` with more than
/// one rank joins the job; each rank takes `QEMESH_ADAPTER`, or the GPU of its local rank.
#[cfg(feature = "mpi")]
fn start() -> Result<(Option<Group>, Gpu)> {
    let (group, local) = crate::train::dist::mpi_world()?;
    if group.size() == 1 {
        return Ok((None, Gpu::new()?));
    }
    if std::env::var_os("QEMESH_ADAPTER").is_none() {
        if let Some(f) = crate::train::dist::adapter_filter(local) {
            // read by Gpu::new below; set before any other thread reads the environment
            std::env::set_var("QEMESH_ADAPTER", f);
        }
    }
    let gpu = match Gpu::new() {
        Ok(g) => g,
        Err(e) => fail(&group, &e),
    };
    eprintln!(
        "rank {} of {} (local rank {local}): adapter {}",
        group.rank(),
        group.size(),
        gpu.info().name
    );
    Ok((Some(group), gpu))
}

#[cfg(not(feature = "mpi"))]
fn start() -> Result<(Option<Group>, Gpu)> {
    if let Some(n) = launched_ranks() {
        return Err(crate::Error::config(format!(
            "this process is one of {n} ranks started by an MPI launcher, but this qemesh is \
             built without MPI: rebuild it with `cargo build --release --features mpi` \
             (docs/distributed.md), or run it without mpirun/srun"
        )));
    }
    Ok((None, Gpu::new()?))
}

/// The world size an MPI launcher announces in the environment, when above 1.
#[cfg(not(feature = "mpi"))]
fn launched_ranks() -> Option<usize> {
    ["PMI_SIZE", "OMPI_COMM_WORLD_SIZE", "PMIX_SIZE"]
        .iter()
        .find_map(|k| std::env::var(k).ok()?.trim().parse::<usize>().ok())
        .filter(|&n| n > 1)
}

/// A rank's failure ends every rank of the job (the others would wait for it in the next
/// gradient sum), after printing which rank failed and why.
///
/// The line goes out in one write, and the abort waits a moment: an error that every rank
/// meets at once (a batch smaller than the world) has each rank abort within microseconds,
/// and the first abort kills the others, so a line written piecewise came out cut after
/// "configuration error: " and the launcher dropped output not yet forwarded.
#[cfg(feature = "mpi")]
fn fail(group: &Group, e: &crate::Error) -> ! {
    use std::io::Write;
    let line = format!("error on rank {} of {}: {e}\n", group.rank(), group.size());
    let mut err = std::io::stderr().lock();
    let _ = err.write_all(line.as_bytes());
    let _ = err.flush();
    drop(err);
    std::thread::sleep(std::time::Duration::from_millis(500));
    crate::train::dist::abort(2)
}

/// A trainer's result, passed on; in a data-parallel run an error on this rank ends the
/// whole job instead (the other ranks would wait for it in the next gradient sum).
fn ranked<T>(group: Option<&Group>, r: Result<T>) -> Result<T> {
    #[cfg(feature = "mpi")]
    if let (Some(g), Err(e)) = (group, &r) {
        if g.size() > 1 {
            fail(g, e)
        }
    }
    let _ = group;
    r
}

#[derive(clap::Subcommand, Debug)]
pub enum TrainCommand {
    /// Train the VAE (encoder, PoNQ decoders, occupancy decoder) on `prepare`d data.
    Vae(TrainVaeArgs),
    /// Train the latent-diffusion U-Net on a VAE's latents (`--latents DIR`, or `--data DIR
    /// --vae VAE` to encode the train split once into RUN_DIR/latents).
    Diffusion(TrainDiffusionArgs),
}

#[derive(clap::Args, Debug)]
pub struct TrainDiffusionArgs {
    /// A latent cache folder (latents.safetensors), e.g. RUN_DIR/latents of an earlier run.
    #[arg(long, conflicts_with = "data")]
    pub latents: Option<PathBuf>,
    /// Prepared dataset folder whose train split is encoded with --vae.
    #[arg(long, requires = "vae")]
    pub data: Option<PathBuf>,
    /// VAE weights (RUN_DIR/vae.safetensors of `train vae`): encodes --data, and decodes
    /// the samples of the periodic validity check.
    #[arg(long)]
    pub vae: Option<PathBuf>,
    /// U-Net config: tiny, paper, high (unet_*), or a JSON file of the same schema.
    #[arg(long, default_value = "tiny")]
    pub config: String,
    /// Run folder: log.csv, val.csv, loss.png, checkpoints/, diffusion.safetensors, latents/.
    #[arg(long)]
    pub out: PathBuf,
    /// Sample, decode and check this many steps (default: the config's; 0: never).
    #[arg(long)]
    pub sample_every: Option<u64>,
    /// Condition on the dataset's categories (one model for several categories).
    #[arg(long)]
    pub conditional: bool,
    #[command(flatten)]
    pub run: RunArgs,
}

/// The options both trainers share.
#[derive(clap::Args, Debug)]
pub struct RunArgs {
    /// Stop after this many optimizer steps (default: the config's train.max_steps); the
    /// learning-rate schedule spans this many steps.
    #[arg(long)]
    pub max_steps: Option<u64>,
    /// Examples per batch (default: the config's).
    #[arg(long)]
    pub batch: Option<usize>,
    /// Peak learning rate (default: the config's).
    #[arg(long)]
    pub lr: Option<f32>,
    /// Save a checkpoint every N steps (default: the config's).
    #[arg(long)]
    pub checkpoint_every: Option<u64>,
    /// Continue the run in --out from its last checkpoint, exactly.
    #[arg(long)]
    pub resume: bool,
    /// Seed of the initialisation, the data order and the noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Stop at this step with a checkpoint (the schedule still spans --max-steps), to
    /// continue later with --resume.
    #[arg(long)]
    pub stop_at: Option<u64>,
    /// No progress bar (log lines only).
    #[arg(long)]
    pub no_progress: bool,
}

fn run_diffusion(args: TrainDiffusionArgs) -> Result<()> {
    use crate::train::diffusion::{train_diffusion_in, LatentSource, TrainDiffusionOptions};
    let mut cfg = crate::model::config::UnetConfig::resolve(&args.config)?;
    let r = &args.run;
    if let Some(n) = r.max_steps {
        cfg.train.max_steps = n;
    }
    if let Some(b) = r.batch {
        cfg.train.batch = b;
    }
    if let Some(lr) = r.lr {
        cfg.train.lr = lr;
    }
    if let Some(s) = args.sample_every {
        cfg.train.sample_every = s;
    }
    if let Some(c) = r.checkpoint_every {
        cfg.train.checkpoint_every = c.max(1);
    }
    cfg.validate()?;
    let latents = match (&args.latents, &args.data, &args.vae) {
        (Some(dir), _, _) => LatentSource::Cache(dir.clone()),
        (None, Some(data), Some(vae)) => LatentSource::Encode {
            data: data.clone(),
            vae: vae.clone(),
        },
        _ => {
            return Err(crate::Error::config(
                "train diffusion needs --latents DIR, or --data DIR with --vae VAE",
            ))
        }
    };
    let (group, gpu) = start()?;
    let opts = TrainDiffusionOptions {
        latents,
        vae: args.vae.clone(),
        config: cfg,
        out: args.out.clone(),
        resume: r.resume,
        seed: r.seed,
        conditional: args.conditional,
        progress: !r.no_progress,
        stop_at: r.stop_at,
    };
    let s = ranked(
        group.as_ref(),
        train_diffusion_in(&gpu, &opts, group.as_ref()),
    )?;
    if group.as_ref().is_some_and(|g| !g.is_writer()) {
        return Ok(());
    }
    let first = s.losses.first().copied().unwrap_or(f32::NAN);
    let last = s.losses.last().copied().unwrap_or(f32::NAN);
    println!(
        "trained steps {}..{} in {:.1} s ({:.2} latents/s); L1 {first:.4} -> {last:.4}; run \
         folder {}",
        s.first_step,
        s.steps,
        s.wall_seconds,
        s.latents_per_second,
        args.out.display()
    );
    if let Some(f) = s.last_valid_fraction {
        println!("last sample check: {:.0} % valid solids", 100.0 * f);
    }
    if s.stopped_by_user {
        println!("stopped by Ctrl-C; continue with the same command and --resume");
    }
    Ok(())
}

#[derive(clap::Args, Debug)]
pub struct TrainVaeArgs {
    /// Prepared dataset folder (manifest.json, train.txt, test.txt, shapes/).
    #[arg(long)]
    pub data: PathBuf,
    /// Config: tiny, small, paper, high, or a JSON file of the same schema.
    #[arg(long, default_value = "tiny")]
    pub config: String,
    /// Run folder: log.csv, val.csv, loss.png, checkpoints/, vae.safetensors.
    #[arg(long)]
    pub out: PathBuf,
    /// Start from the weights of this VAE (vae.safetensors or a checkpoint of the same
    /// architecture) with a fresh optimizer and schedule: fine-tune on other data.
    #[arg(long, value_name = "VAE")]
    pub init: Option<PathBuf>,
    /// Validate every N steps (default: at the end of every epoch).
    #[arg(long)]
    pub val_every: Option<u64>,
    /// Hold the parameters whose names start with PREFIX fixed (repeatable): `encoder`,
    /// `decoder`, `occupancy`, or a finer path such as `decoder.head_quadrics`. With
    /// `--init` and `--freeze encoder`, the decoders are fine-tuned while the latent space
    /// (and so a U-Net trained on it) stays valid. A resumed run needs the same set.
    #[arg(long, value_name = "PREFIX")]
    pub freeze: Vec<String>,
    #[command(flatten)]
    pub run: RunArgs,
}

/// The config with the command line's overrides applied.
pub fn config_with_overrides(args: &TrainVaeArgs) -> Result<VaeConfig> {
    let mut cfg = VaeConfig::resolve(&args.config)?;
    let r = &args.run;
    if let Some(n) = r.max_steps {
        cfg.train.max_steps = n;
    }
    if let Some(b) = r.batch {
        cfg.train.batch = b;
    }
    if let Some(lr) = r.lr {
        cfg.train.lr = lr;
        cfg.train.min_lr = cfg.train.min_lr.min(lr);
    }
    if let Some(c) = r.checkpoint_every {
        cfg.train.checkpoint_every = c.max(1);
    }
    cfg.validate()?;
    Ok(cfg)
}

pub fn run(cmd: TrainCommand) -> Result<()> {
    match cmd {
        TrainCommand::Diffusion(args) => run_diffusion(args),
        TrainCommand::Vae(args) => {
            let cfg = config_with_overrides(&args)?;
            let (group, gpu) = start()?;
            let opts = TrainVaeOptions {
                data: args.data.clone(),
                config: cfg,
                out: args.out.clone(),
                resume: args.run.resume,
                seed: args.run.seed,
                val_every: args.val_every,
                progress: !args.run.no_progress,
                prefetch: 2,
                stop_at: args.run.stop_at,
                init: args.init.clone(),
                freeze: args.freeze.clone(),
            };
            let s = ranked(group.as_ref(), train_vae_in(&gpu, &opts, group.as_ref()))?;
            if group.as_ref().is_some_and(|g| !g.is_writer()) {
                return Ok(());
            }
            let first = s.losses.first().copied().unwrap_or(f32::NAN);
            let last = s.losses.last().copied().unwrap_or(f32::NAN);
            println!(
                "trained steps {}..{} in {:.1} s ({:.2} shapes/s); loss {first:.4} -> {last:.4}; \
                 run folder {}",
                s.first_step,
                s.steps,
                s.wall_seconds,
                s.shapes_per_second,
                args.out.display()
            );
            if let Some(v) = s.last_val {
                println!(
                    "last validation (step {}): occupancy accuracy {:.4}, Chamfer median {:.3e} \
                     ({:.2}x the ground-truth PoNQ's {:.3e}), valid solids {:.0} %",
                    v.step,
                    v.occupancy_accuracy,
                    v.chamfer_median,
                    v.chamfer_median / v.gt_chamfer_median,
                    v.gt_chamfer_median,
                    100.0 * v.valid_fraction
                );
            }
            if s.stopped_by_user {
                println!("stopped by Ctrl-C; continue with the same command and --resume");
            }
            Ok(())
        }
    }
}
