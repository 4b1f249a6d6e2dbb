//! Evaluation: point clouds, CD / EMD / LFD distances, MMD / COV / 1-NNA / JSD, mesh-quality rates, reports.
//!
//! The protocol follows docs/evaluation.md (the PointFlow lineage):
//! - [`shapes`]: load a folder of meshes (sampled, normalized, cached) or point clouds.
//! - [`distance`] / [`nearest`] / [`approxmatch`] / [`assignment`]: CPU Chamfer (brute-force
//!   nearest distances at the protocol's sizes), approxmatch EMD and exact EMD.
//! - [`matrix`]: multi-threaded pairwise matrices behind a CPU/GPU backend switch.
//! - [`lfd`]: the light field descriptor (silhouette features and the rotation-min distance).
//! - [`metrics`]: MMD, COV, 1-NNA, JSD; [`report`]: the paper-style table and the JSON.
//! - [`completion`]: the shape-completion metrics UHD, TMD and MMD-CD of completions.
pub mod approxmatch;
pub mod assignment;
pub mod chamfer;
pub mod completion;
pub mod distance;
pub mod emd;
pub mod lfd;
pub mod matrix;
pub mod metrics;
pub mod nearest;
pub mod npy;
pub mod pipeline;
pub mod ply_points;
pub mod prepared;
pub mod quality;
pub mod report;
pub mod shapes;
pub mod shard;

/// The params structs of eval's kernels against naga's layout of their WGSL.
#[test]
#[cfg(test)]
fn every_eval_params_struct_matches_its_wgsl() {
    let mut mirrors = emd::params_mirrors();
    mirrors.extend(chamfer::params_mirrors());
    let failures = crate::gpu::params_layout::check(&mirrors);
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
