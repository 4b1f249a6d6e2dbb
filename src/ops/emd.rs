//! approxmatch EMD for a batch of cloud pairs (shaders/emd.wgsl): the algorithm of
//! [`crate::eval::distance::approx_emd`] (same levels, same formulas, float32), three launches
//! per level, weights recomputed on the fly. A metric, not a loss: no autograd node and no
//! backward.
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
        for &level in &APPROXMATCH_LEVELS {
            let params = EmdParams {
                pair_count: p as u32,
                chunks: chunks as u32,
                n: n as u32,
                level,
            };
            let launch = |entry: &'static str, args: &[Arg<'_>]| {
                gpu.launch(&Launch {
                    kernel: &KERNEL,
                    entry,
                    constants: &[("WG", WG as f64)],
                    params: bytemuck::bytes_of(&params),
                    args,
                    workgroups,
                })
            };
            launch(
                "row_ratio",
                &[
                    Arg::write(&ratio_l),
                    Arg::read(&clouds.points),
                    Arg::read(&pairs_buf),
                    Arg::read(&remain_l),
                    Arg::read(&remain_r),
                ],
            )?;
            launch(
                "col_update",
                &[
                    Arg::write(&remain_r),
                    Arg::read(&clouds.points),
                    Arg::read(&pairs_buf),
                    Arg::read(&ratio_l),
                    Arg::write(&ratio_r),
                ],
            )?;
            launch(
                "row_cost",
                &[
                    Arg::write(&remain_l),
                    Arg::read(&clouds.points),
                    Arg::read(&pairs_buf),
                    Arg::read(&ratio_l),
                    Arg::read(&ratio_r),
                    Arg::write(&cost),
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
