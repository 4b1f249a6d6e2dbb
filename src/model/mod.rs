//! The networks: the PoNQ VAE (encoder, field decoders, occupancy decoder), its configs and
//! losses, and the bridge from dense network outputs to a sparse [`crate::ponq::Ponq`].
pub mod config;
pub mod occupancy;

pub use config::VaeConfig;
