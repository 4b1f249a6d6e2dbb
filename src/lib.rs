//! qemesh: watertight 3D mesh generation with PoNQ latent diffusion (QEMesh, ICME 2025).
//!
//! To embed the generator in a wgpu application, start at [`Generator`] (module
//! [`generator`]): it loads a generation bundle on the host's device and queue, makes
//! meshes from seeds and hands back vertex and index buffers. The other modules are the
//! engine underneath.
//!
//! Layers, top to bottom (docs/architecture.md describes each and the one-way rule: a
//! layer imports only from layers below it; the exceptions that remain are listed there):
//! - `cli` (not part of the API): one file per subcommand; `main.rs` only parses and dispatches.
//! - [`generator`]: the embedding API over the generation pipeline.
//! - [`train`]: the VAE and diffusion trainers, `diagnose`.
//! - [`model`]: the VAE, the occupancy decoder, the U-Net, diffusion sampling, the
//!   generation bundle (`model::bundle`) and the pipeline (`model::generate`).
//! - [`data`], [`eval`], [`render`]: dataset preparation, metrics, PNG previews of meshes
//!   (a wgpu render pipeline) and loss-curve charts.
//! - [`nn`]: layers, AdamW, EMA, safetensors checkpoints.
//! - [`ops`]: one file per WGSL kernel family (forward + backward launchers).
//! - [`tensor`]: GPU tensors and reverse-mode autograd.
//! - [`gpu`]: wgpu runtime (adapter, pipeline cache, buffer pool, batching).
//! - [`ponq`] and [`geometry`]: CPU geometry; they need no GPU and depend on nothing above.
#![warn(missing_docs)]

// The user's API is the crate root, `generator` and `error`, documented item by item
// (`missing_docs` holds them to it). The other modules are the engine API: public so that
// new layers, models, benches and the tests can be written on them, documented module by
// module, and not covered by the lint (allowed below) nor by semver promises yet. `cli`
// exists only with the feature `cli` (the binary's code, hidden from the docs) and
// `testing` only with the feature `testing`, which only this crate's tests turn on.
mod bar;
#[cfg(feature = "cli")]
#[doc(hidden)]
#[allow(missing_docs)]
pub mod cli;
#[allow(missing_docs)]
pub mod data;
pub mod error;
#[allow(missing_docs)]
pub mod eval;
pub mod generator;
#[allow(missing_docs)]
pub mod geometry;
#[allow(missing_docs)]
pub mod gpu;
#[allow(missing_docs)]
pub mod model;
#[allow(missing_docs)]
pub mod nn;
#[allow(missing_docs)]
pub mod ops;
#[allow(missing_docs)]
pub mod ponq;
#[allow(missing_docs)]
pub mod render;
#[allow(missing_docs)]
pub mod tensor;
#[cfg(feature = "testing")]
#[doc(hidden)]
#[allow(missing_docs)]
pub mod testing;
mod time;
#[allow(missing_docs)]
pub mod train;
#[cfg(target_arch = "wasm32")]
pub mod web;

/// The wgpu this crate is built against: a host passes its own `wgpu::Device` and `Queue`,
/// which must come from this version (`qemesh::wgpu::...` names it without guessing).
pub use wgpu;

pub use error::{Error, GpuError, Result};
pub use generator::{
    CompleteOptions, ExtractOptions, Frame, FrameBox, GenerateOptions, GenerationJob, Generator,
    Guidance, Keep, LoadOptions, Mesh, MeshBuffers, Progress, Resample, Sampler, Spacing, Stage,
    Vertex, Weights,
};
