//! `qemesh model-info CONFIG`: parameter count and forward GFLOP per shape of each network,
//! of a VAE config (with its paired U-Net) or of a U-Net config alone.
use crate::gpu::Gpu;
use crate::model::config::UnetConfig;
use crate::model::info::{unet_cost, vae_costs, NetworkCost};
use crate::model::unet::Unet;
use crate::model::{Vae, VaeConfig};
use crate::{Error, Result};

#[derive(clap::Args, Debug)]
pub struct ModelInfoArgs {
    /// A VAE config (tiny, small, paper, high, or a JSON file), or a U-Net config
    /// (unet_tiny, unet_paper, unet_high, or a JSON file of that schema).
    pub config: String,
    /// The latent a U-Net config alone is costed on, CHANNELSxSIDE (8x8: the 8 × 8³ latents
    /// of tiny and small; paper's are 8x16).
    #[arg(long, default_value = "8x8", value_parser = parse_latent)]
    pub latent: (usize, usize),
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

fn parse_latent(s: &str) -> std::result::Result<(usize, usize), String> {
    let bad = || format!("--latent {s:?}: expected CHANNELSxSIDE, e.g. 8x8");
    let (c, n) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    match (c.trim().parse::<usize>(), n.trim().parse::<usize>()) {
        (Ok(c), Ok(n)) if c > 0 && n > 0 => Ok((c, n)),
        _ => Err(bad()),
    }
}

pub fn run(args: &ModelInfoArgs) -> Result<()> {
    let cfg = match VaeConfig::resolve(&args.config) {
        Ok(cfg) => cfg,
        Err(vae_err) => match UnetConfig::resolve(&args.config) {
            Ok(ucfg) => return run_unet(args, &ucfg),
            Err(unet_err) => {
                return Err(Error::config(format!(
                    "{} is neither a VAE config ({}) nor a U-Net config ({})",
                    args.config,
                    reason(&vae_err),
                    reason(&unet_err)
                )))
            }
        },
    };
    let gpu = Gpu::new()?;
    let vae = Vae::new(&gpu, &cfg, 0)?;
    let mut rows = vae_costs(&vae);
    // the diffusion U-Net paired with this VAE config (`unet_<name>`), where one ships
    if let Ok(ucfg) = UnetConfig::resolve(&format!("unet_{}", cfg.name)) {
        let unet = Unet::new(&gpu, &ucfg, cfg.latent_channels, cfg.latent_n, 0, 0)?;
        rows.push(unet_cost(&unet));
    }
    if args.json {
        return print_json(&rows);
    }
    println!(
        "config {}: {}³ cells, K = {}, latent {} × {}³, {} parameters in all",
        cfg.name,
        cfg.grid_n,
        cfg.k,
        cfg.latent_channels,
        cfg.latent_n,
        vae.store.num_values()
    );
    print_table(&rows);
    Ok(())
}

/// A U-Net config alone, on `--latent` latents (unconditional: the label embedding is a
/// few hundred parameters and no FLOPs to speak of).
fn run_unet(args: &ModelInfoArgs, ucfg: &UnetConfig) -> Result<()> {
    let (channels, side) = args.latent;
    let gpu = Gpu::new()?;
    // a latent the config cannot halve is refused by Unet::new, naming both
    let unet = Unet::new(&gpu, ucfg, channels, side, 0, 0)?;
    let rows = vec![unet_cost(&unet)];
    if args.json {
        return print_json(&rows);
    }
    println!(
        "U-Net config {} on a {channels} × {side}³ latent",
        ucfg.name
    );
    print_table(&rows);
    Ok(())
}

/// A configuration error's message without its "configuration error: " prefix, to nest it.
fn reason(e: &Error) -> String {
    match e {
        Error::Config(m) => m.clone(),
        e => e.to_string(),
    }
}

fn print_json(rows: &[NetworkCost]) -> Result<()> {
    println!(
        "{}",
        serde_json::to_string_pretty(rows).expect("plain JSON")
    );
    Ok(())
}

fn print_table(rows: &[NetworkCost]) {
    println!(
        "{:<34} {:>12} {:>16}",
        "network", "parameters", "GFLOP per shape"
    );
    for r in rows {
        println!(
            "{:<34} {:>12} {:>16.3}",
            r.network, r.parameters, r.gflop_per_shape
        );
    }
    println!("(forward, 2 FLOP per multiply-add of the convs and linears; norms, activations and trilinear taps left out)");
}
