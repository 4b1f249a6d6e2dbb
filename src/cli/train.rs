//! `qemesh train vae` and `qemesh train diffusion`: train the PoNQ VAE on a prepared dataset
//! (see `train::vae`) or the latent-diffusion U-Net on its latents (see `train::diffusion`).
use std::path::PathBuf;

use crate::gpu::Gpu;
use crate::model::VaeConfig;
use crate::train::vae::{train_vae, TrainVaeOptions};
use crate::Result;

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
    use crate::train::diffusion::{train_diffusion, LatentSource, TrainDiffusionOptions};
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
    let gpu = Gpu::new()?;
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
    let s = train_diffusion(&gpu, &opts)?;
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
            let gpu = Gpu::new()?;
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
            let s = train_vae(&gpu, &opts)?;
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
