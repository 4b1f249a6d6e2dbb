//! The networks: the PoNQ VAE (encoder, field decoders, occupancy decoder), its configs and
//! losses, and the bridge from dense network outputs to a sparse [`crate::ponq::Ponq`].
pub mod bridge;
pub mod bundle;
pub mod completion;
pub mod config;
pub mod diffusion;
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
