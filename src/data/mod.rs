//! Datasets: procedural shapes, preparation (SDF grids, PoNQ targets, occupancy samples), dataset files, loaders. CPU only.
pub mod batch;
pub mod dataset;
pub mod outer;
pub mod prepare;
pub mod source;
pub mod synth;
pub mod targets;
