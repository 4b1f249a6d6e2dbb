//! Datasets: procedural shapes, preparation (SDF grids, PoNQ targets, occupancy samples), dataset files, loaders. CPU only.
pub mod batch;
pub mod dataset;
pub mod ground_truth;
pub mod prepare;
pub mod remesh;
pub mod source;
pub mod synth;
pub mod targets;
