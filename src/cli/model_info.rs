//! `qemesh model-info CONFIG`: parameter count and forward GFLOP per shape of each network.
use crate::gpu::Gpu;
use crate::model::info::vae_costs;
use crate::model::{Vae, VaeConfig};
use crate::Result;

#[derive(clap::Args, Debug)]
pub struct ModelInfoArgs {
    /// tiny, small, paper, high, or a config JSON file.
    pub config: String,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: &ModelInfoArgs) -> Result<()> {
    let cfg = VaeConfig::resolve(&args.config)?;
    let gpu = Gpu::new()?;
    let vae = Vae::new(&gpu, &cfg, 0)?;
    let mut rows = vae_costs(&vae);
    // the diffusion U-Net paired with this VAE config (`unet_<name>`), where one ships
    if let Ok(ucfg) = crate::model::config::UnetConfig::resolve(&format!("unet_{}", cfg.name)) {
        let unet =
            crate::model::unet::Unet::new(&gpu, &ucfg, cfg.latent_channels, cfg.latent_n, 0, 0)?;
        rows.push(crate::model::info::unet_cost(&unet));
    }
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&rows).expect("plain JSON")
        );
        return Ok(());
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
    println!(
        "{:<34} {:>12} {:>16}",
        "network", "parameters", "GFLOP per shape"
    );
    for r in &rows {
        println!(
            "{:<34} {:>12} {:>16.3}",
            r.network, r.parameters, r.gflop_per_shape
        );
    }
    println!("(forward, 2 FLOP per multiply-add of the convs and linears; norms, activations and trilinear taps left out)");
    Ok(())
}
