//! Chamfer distances for many cloud pairs per launch (shaders/chamfer.wgsl), and
//! [`GpuClouds`], the uploaded point sets the evaluation kernels share (see also
//! [`super::emd`]). These are metrics, not losses: no autograd node and no backward.
use bytemuck::{Pod, Zeroable};

use crate::eval::distance::Cloud;
use crate::gpu::{workgroups_for, Arg, Gpu, Kernel, Launch, Storage};
use crate::{Error, Result};

pub static KERNEL: Kernel = Kernel {
    family: "chamfer",
    source: include_str!("../../shaders/chamfer.wgsl"),
};

/// Invocations per workgroup; each owns [`POINTS_PER_INVOCATION`] query points.
pub(crate) const WG: usize = 64;
pub(crate) const POINTS_PER_INVOCATION: usize = 8;

/// Point-pair evaluations per batch of launches: a few seconds of work on lavapipe (so the
/// progress bar moves), enough workgroups to fill a discrete GPU.
pub(crate) fn work_per_batch(gpu: &Gpu, cpu_adapter_work: u64, gpu_work: u64) -> u64 {
    if gpu.info().device_type == wgpu::DeviceType::Cpu {
        cpu_adapter_work
    } else {
        gpu_work
    }
}

/// Point clouds uploaded once: every point as a vec4 (xyz, 0) in one buffer, plus each
/// cloud's (first point, count). Pair launches refer to clouds by index.
pub struct GpuClouds {
    pub(crate) points: Storage,
    pub(crate) spans: Storage,
    pub(crate) lens: Vec<usize>,
}

impl GpuClouds {
    pub fn upload(gpu: &Gpu, clouds: &[&Cloud]) -> Result<GpuClouds> {
        let total: usize = clouds.iter().map(|c| c.len()).sum();
        let mut points = Vec::with_capacity(total * 4);
        let mut spans = Vec::with_capacity(clouds.len() * 2);
        for c in clouds {
            let first = u32::try_from(points.len() / 4)
                .map_err(|_| Error::input("point clouds: more than 2^32 points in one set"))?;
            spans.extend([first, c.len() as u32]);
            for i in 0..c.len() {
                points.extend([c.x[i], c.y[i], c.z[i], 0.0]);
            }
        }
        let points_buf = gpu.alloc((points.len() * 4) as u64, "point clouds (vec4 points)")?;
        gpu.write(&points_buf, bytemuck::cast_slice(&points))?;
        let spans_buf = gpu.alloc((spans.len() * 4) as u64, "point cloud spans")?;
        gpu.write(&spans_buf, bytemuck::cast_slice(&spans))?;
        Ok(GpuClouds {
            points: points_buf,
            spans: spans_buf,
            lens: clouds.iter().map(|c| c.len()).collect(),
        })
    }

    pub fn len(&self) -> usize {
        self.lens.len()
    }

    pub fn is_empty(&self) -> bool {
        self.lens.is_empty()
    }

    /// Point count of cloud `c`.
    pub fn cloud_len(&self, c: usize) -> usize {
        self.lens[c]
    }

    pub(crate) fn check_pairs(&self, pairs: &[(u32, u32)], what: &str) -> Result<()> {
        for &(a, b) in pairs {
            if a as usize >= self.len() || b as usize >= self.len() {
                return Err(Error::input(format!(
                    "{what}: pair ({a}, {b}) names a cloud past the {} uploaded",
                    self.len()
                )));
            }
        }
        Ok(())
    }
}

/// The first `count` floats of `storage` (the readback bytes carry no alignment guarantee).
pub(crate) fn read_f32(gpu: &Gpu, storage: &Storage, count: usize) -> Result<Vec<f32>> {
    let bytes = gpu.read(storage, (count * 4) as u64)?;
    Ok(bytes
        .chunks_exact(4)
        .map(|b| f32::from_ne_bytes([b[0], b[1], b[2], b[3]]))
        .collect())
}

/// Mirrors `ChamferParams` in the WGSL.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ChamferParams {
    entry_count: u32,
    chunks: u32,
    _pad: [u32; 2],
}

/// CD(a, b) = mean_a min_b |x−y|² + mean_b min_a |x−y|² for each pair of cloud indices, like
/// [`crate::eval::distance::chamfer`] (NaN when a cloud is empty). Minima are computed in
/// float32 on the device and summed in f64 here. `progress` is told of each finished pair.
pub fn chamfer_pairs(
    gpu: &Gpu,
    clouds: &GpuClouds,
    pairs: &[(u32, u32)],
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Vec<f64>> {
    clouds.check_pairs(pairs, "Chamfer")?;
    // SAFETY: every index the kernel forms is in bounds by construction: query and target
    // indices stay inside the spans `GpuClouds::upload` built (past-the-end query slots are
    // clamped to the last point), clouds were checked against the upload just above, and
    // outputs go to offset + i < the minima buffer this function sized (tested on odd sizes
    // in tests/eval_gpu.rs).
    unsafe { gpu.trust_kernel_family(KERNEL.family) };
    let mut out = vec![f64::NAN; pairs.len()];
    let live: Vec<usize> = (0..pairs.len())
        .filter(|&k| {
            let (a, b) = pairs[k];
            clouds.cloud_len(a as usize) > 0 && clouds.cloud_len(b as usize) > 0
        })
        .collect();
    progress((pairs.len() - live.len()) as u64);
    let budget = work_per_batch(gpu, 1 << 27, 1 << 32);
    let max_out_floats = (gpu.max_tensor_bytes() / 4) as usize;
    let mut start = 0;
    while start < live.len() {
        // Grow the batch until it holds `budget` point pairs or fills the output binding.
        let (mut end, mut work, mut floats) = (start, 0u64, 0usize);
        while end < live.len() {
            let (a, b) = pairs[live[end]];
            let (n, m) = (clouds.cloud_len(a as usize), clouds.cloud_len(b as usize));
            if end > start && (work + (n * m) as u64 > budget || floats + n + m > max_out_floats) {
                break;
            }
            work += (n * m) as u64;
            floats += n + m;
            end += 1;
        }
        let batch = &live[start..end];
        let mut entries: Vec<u32> = Vec::with_capacity(batch.len() * 8);
        let mut offsets = Vec::with_capacity(batch.len());
        let mut offset = 0usize;
        let mut longest = 1;
        for &k in batch {
            let (a, b) = pairs[k];
            let (n, m) = (clouds.cloud_len(a as usize), clouds.cloud_len(b as usize));
            // both directions: a's points against b, then b's against a
            entries.extend([a, b, offset as u32, 0, b, a, (offset + n) as u32, 0]);
            offsets.push((offset, n, m));
            offset += n + m;
            longest = longest.max(n).max(m);
        }
        let minima = gpu.alloc((offset * 4) as u64, "Chamfer minima")?;
        let entries_buf = gpu.alloc((entries.len() * 4) as u64, "Chamfer pair list")?;
        gpu.write(&entries_buf, bytemuck::cast_slice(&entries))?;
        let chunks = longest.div_ceil(WG * POINTS_PER_INVOCATION);
        let entry_count = batch.len() * 2;
        let params = ChamferParams {
            entry_count: entry_count as u32,
            chunks: chunks as u32,
            _pad: [0; 2],
        };
        gpu.launch(&Launch {
            kernel: &KERNEL,
            entry: "nearest_sq",
            constants: &[("WG", WG as f64)],
            params: bytemuck::bytes_of(&params),
            args: &[
                Arg::write(&minima),
                Arg::read(&clouds.points),
                Arg::read(&clouds.spans),
                Arg::read(&entries_buf),
            ],
            workgroups: workgroups_for(entry_count * chunks, 1),
        })?;
        let minima = read_f32(gpu, &minima, offset)?;
        for (&k, &(off, n, m)) in batch.iter().zip(&offsets) {
            let sum = |s: &[f32]| s.iter().map(|&v| v as f64).sum::<f64>();
            out[k] = sum(&minima[off..off + n]) / n as f64
                + sum(&minima[off + n..off + n + m]) / m as f64;
        }
        progress(batch.len() as u64);
        start = end;
    }
    Ok(out)
}

/// The params structs of this file and the kernel modules they mirror (checked against
/// the WGSL by `gpu::params_layout`).
#[cfg(test)]
pub(crate) fn params_mirrors() -> Vec<crate::gpu::params_layout::Mirror> {
    vec![crate::gpu::params_layout::mirror!(
        KERNEL,
        ChamferParams {
            entry_count,
            chunks,
            _pad
        }
    )]
}
