//! qemesh: watertight 3D mesh generation with PoNQ latent diffusion (QEMesh, ICME 2025).
//!
//! To embed the generator in a wgpu application, start at [`Generator`] (module
//! [`generator`]): it loads a generation bundle on the host's device and queue, makes
//! meshes from seeds and hands back vertex and index buffers. The other modules are the
//! engine underneath.
//!
//! Layers (data flows one way, top to bottom):
//! - `cli` (not part of the API): one file per subcommand; `main.rs` only parses and dispatches.
//! - [`data`], [`eval`]: dataset preparation, metrics (the model layer, VAE + diffusion,
//!   will sit beside them).
//! - [`nn`]: AdamW, EMA, safetensors checkpoints (layers come with the model).
//! - [`ops`]: one file per WGSL kernel family (forward + backward launchers).
//! - [`tensor`]: GPU tensors and reverse-mode autograd.
//! - [`gpu`]: wgpu runtime (adapter, pipeline cache, buffer pool, batching).
//! - [`render`]: PNG previews of meshes (a wgpu render pipeline) and loss-curve charts.
//! - [`geometry`] and [`ponq`]: CPU geometry; they need no GPU and depend on nothing above.
mod bar;
#[cfg(feature = "cli")]
#[doc(hidden)]
pub mod cli;
pub mod data;
pub mod error;
pub mod eval;
pub mod generator;
pub mod geometry;
pub mod gpu;
pub mod model;
pub mod nn;
pub mod ops;
pub mod ponq;
pub mod render;
pub mod tensor;
#[doc(hidden)]
pub mod testing;
pub mod train;

/// The wgpu this crate is built against: a host passes its own `wgpu::Device` and `Queue`,
/// which must come from this version (`qemesh::wgpu::...` names it without guessing).
pub use wgpu;

pub use error::{Error, GpuError, Result};
pub use generator::{
    ExtractOptions, GenerateOptions, GenerationJob, Generator, Guidance, LoadOptions, Mesh,
    MeshBuffers, Progress, Sampler, Spacing, Stage, Vertex, Weights,
};
