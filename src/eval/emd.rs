//! approxmatch EMD for a batch of cloud pairs (shaders/emd.wgsl): the algorithm of
//! [`crate::eval::distance::approx_emd`] (same levels, same formulas, float32), two launches
//! per level (the cost sweep is fused with the next level's ratios), weights recomputed on
//! the fly. A metric, not a loss: no autograd node and no backward.
use bytemuck::{Pod, Zeroable};

use super::chamfer::{read_f32, work_per_batch, GpuClouds, POINTS_PER_INVOCATION, WG};
use crate::eval::distance::APPROXMATCH_LEVELS;
use crate::gpu::{workgroups_for, Arg, Gpu, Kernel, Launch};
use crate::{Error, Result};

pub static KERNEL: Kernel = Kernel {
    family: "emd",
    source: include_str!("../../shaders/emd.wgsl"),
};

/// Mirrors `EmdParams` in the WGSL.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct EmdParams {
    pair_count: u32,
    chunks: u32,
    n: u32,
    level: f32,
    next_level: f32,
    _pad: [u32; 3],
}

/// approxmatch EMD (matching cost / n) of each pair of cloud indices. Every cloud of
/// `clouds` must have the same point count n (the kernels address cloud c at c·n), as the
/// reference requires; n = 0 gives NaN. `progress` is told of each finished pair.
pub fn approx_emd_pairs(
    gpu: &Gpu,
    clouds: &GpuClouds,
    pairs: &[(u32, u32)],
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Vec<f64>> {
    clouds.check_pairs(pairs, "approxmatch EMD")?;
    let sizes: std::collections::BTreeSet<usize> = clouds.lens.iter().copied().collect();
    if sizes.len() > 1 {
        return Err(Error::input(format!(
            "approxmatch EMD on the GPU needs clouds of equal size, got sizes {sizes:?}"
        )));
    }
    let n = sizes.into_iter().next().unwrap_or(0);
    if n == 0 || pairs.is_empty() {
        progress(pairs.len() as u64);
        return Ok(vec![f64::NAN; pairs.len()]);
    }
    // SAFETY: the kernels index points at cloud·n + i with cloud checked above and i < n
    // (past-the-end slots clamp to n − 1), and state at pair·n + i < P·n, the size of every
    // state buffer allocated below (tested on odd sizes in tests/eval_gpu.rs).
    unsafe { gpu.trust_kernel_family(KERNEL.family) };
    let budget = work_per_batch(gpu, 1 << 26, 1 << 30);
    let by_memory = (gpu.max_tensor_bytes() / (4 * n as u64)).max(1);
    let per_batch = (budget / (n * n) as u64).clamp(1, by_memory) as usize;
    let chunks = n.div_ceil(WG * POINTS_PER_INVOCATION);
    let mut out = Vec::with_capacity(pairs.len());
    for batch in pairs.chunks(per_batch) {
        let p = batch.len();
        let floats = p * n;
        let bytes = (floats * 4) as u64;
        let flat: Vec<u32> = batch.iter().flat_map(|&(a, b)| [a, b]).collect();
        let pairs_buf = gpu.alloc((flat.len() * 4) as u64, "EMD pair list")?;
        gpu.write(&pairs_buf, bytemuck::cast_slice(&flat))?;
        let ones = vec![1f32; floats];
        let remain_l = gpu.alloc(bytes, "EMD remaining left mass")?;
        gpu.write(&remain_l, bytemuck::cast_slice(&ones))?;
        let remain_r = gpu.alloc(bytes, "EMD remaining right mass")?;
        gpu.write(&remain_r, bytemuck::cast_slice(&ones))?;
        let cost = gpu.alloc(bytes, "EMD row costs")?;
        gpu.write(&cost, bytemuck::cast_slice(&vec![0f32; floats]))?;
        let ratio_l = gpu.alloc(bytes, "EMD left ratios")?;
        let ratio_r = gpu.alloc(bytes, "EMD right ratios")?;
        let workgroups = workgroups_for(p * chunks, 1);
        let levels = APPROXMATCH_LEVELS;
        for (step, &level) in levels.iter().enumerate() {
            let next = levels.get(step + 1).copied();
            let params = EmdParams {
                pair_count: p as u32,
                chunks: chunks as u32,
                n: n as u32,
                level,
                next_level: next.unwrap_or(0.0),
                _pad: [0; 3],
            };
            let fuse = next.is_some();
            let quarter = next.is_some_and(|nl| level == 4.0 * nl);
            let launch =
                |entry: &'static str, constants: &[(&'static str, f64)], args: &[Arg<'_>]| {
                    gpu.launch(&Launch {
                        kernel: &KERNEL,
                        entry,
                        constants,
                        params: bytemuck::bytes_of(&params),
                        args,
                        workgroups,
                    })
                };
            let wg = [("WG", WG as f64)];
            // Later levels get their ratio_l from the previous level's fused row_cost.
            if step == 0 {
                launch(
                    "row_ratio",
                    &wg,
                    &[
                        Arg::write(&ratio_l),
                        Arg::read(&clouds.points),
                        Arg::read(&pairs_buf),
                        Arg::read(&remain_l),
                        Arg::read(&remain_r),
                    ],
                )?;
            }
            launch(
                "col_update",
                &wg,
                &[
                    Arg::write(&remain_r),
                    Arg::read(&clouds.points),
                    Arg::read(&pairs_buf),
                    Arg::read(&ratio_l),
                    Arg::write(&ratio_r),
                ],
            )?;
            // ratio_r and remain_r are separate buffers: the fused sweep reads the updated
            // remain_r for the next level and this level's ratio_r.
            launch(
                "row_cost",
                &[
                    ("WG", WG as f64),
                    ("FUSE_NEXT", f64::from(u8::from(fuse))),
                    ("QUARTER", f64::from(u8::from(quarter))),
                ],
                &[
                    Arg::write(&remain_l),
                    Arg::read(&clouds.points),
                    Arg::read(&pairs_buf),
                    Arg::write(&ratio_l),
                    Arg::read(&ratio_r),
                    Arg::write(&cost),
                    Arg::read(&remain_r),
                ],
            )?;
        }
        let rows = read_f32(gpu, &cost, floats)?;
        out.extend(
            rows.chunks_exact(n)
                .map(|r| r.iter().map(|&v| v as f64).sum::<f64>() / n as f64),
        );
        progress(p as u64);
    }
    Ok(out)
}

/// The params structs of this file and the kernel modules they mirror (checked against
/// the WGSL by `gpu::params_layout`).
#[cfg(test)]
pub(crate) fn params_mirrors() -> Vec<crate::gpu::params_layout::Mirror> {
    vec![crate::gpu::params_layout::mirror!(
        KERNEL,
        EmdParams {
            pair_count,
            chunks,
            n,
            level,
            next_level,
            _pad
        }
    )]
}
