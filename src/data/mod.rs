//! Datasets: procedural shapes, preparation (SDF grids, PoNQ targets, occupancy samples), dataset files, loaders. CPU only.
pub mod synth;
