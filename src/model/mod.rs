//! The networks and the generation pipeline: the PoNQ VAE (encoder, field decoders,
//! occupancy decoder), its configs and losses, the latent cache and its normalisation, the
//! latent-diffusion U-Net and its samplers, the bridge from dense network outputs to a
//! sparse [`crate::ponq::Ponq`], the generation bundle's file format ([`bundle`]) and the
//! pipeline that samples meshes from it ([`generate`]). docs/model.md describes the
//! networks.
pub mod bridge;
pub mod bundle;
pub mod completion;
pub mod config;
pub mod diffusion;
pub mod files;
pub mod generate;
pub mod generate_async;
pub mod info;
pub mod inpaint;
pub mod latents;
pub mod losses;
pub mod occupancy;
pub mod rebundle;
pub mod unet;
pub mod vae;

pub use config::VaeConfig;
pub use vae::Vae;
