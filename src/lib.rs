//! qemesh: watertight 3D mesh generation with PoNQ latent diffusion (QEMesh, ICME 2025).
//!
//! Layers (data flows one way, top to bottom):
//! - [`cli`]: one file per subcommand; `main.rs` only parses and dispatches.
//! - [`data`], [`eval`]: dataset preparation, metrics (the model layer, VAE + diffusion,
//!   will sit beside them).
//! - [`nn`]: AdamW, EMA, safetensors checkpoints (layers come with the model).
//! - [`ops`]: one file per WGSL kernel family (forward + backward launchers).
//! - [`tensor`]: GPU tensors and reverse-mode autograd.
//! - [`gpu`]: wgpu runtime (adapter, pipeline cache, buffer pool, batching).
//! - [`render`]: PNG previews of meshes (a wgpu render pipeline) and loss-curve charts.
//! - [`geometry`] and [`ponq`]: CPU geometry; they need no GPU and depend on nothing above.
pub mod cli;
pub mod data;
pub mod error;
pub mod eval;
pub mod geometry;
pub mod gpu;
pub mod model;
pub mod nn;
pub mod ops;
pub mod ponq;
pub mod render;
pub mod tensor;
pub mod testing;
pub mod train;

pub use error::{Error, Result};
