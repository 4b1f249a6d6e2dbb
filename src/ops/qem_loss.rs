//! The QEM losses of a predicted PoNQ (shaders/qem_loss.wgsl; docs/representation.md,
//! "Losses on a predicted PoNQ"), differentiable in the predicted points, normals and quadric blocks.
//!
//! With S the batch's surface samples, P = K × (active cells), and a(j) the nearest of the
//! K points of sample j's own cell (ties → lowest k; not differentiated):
//! - `L_v  = (1/S) Σ_j (n_j · (v̂_a(j) − s_j))²` (point-to-plane / QEM)
//! - `L_n  = (1/S) Σ_j ‖n_a(j) − n_j‖²`
//! - `L_Q  = (1/S) Σ_j ‖A_a(j) − n_j n_jᵀ‖²_F` (full symmetric 3×3: off-diagonals twice)
//! - `L_cd = (1/S) Σ_j ‖v̂_a(j) − s_j‖² + (1/P) Σ_cells Σ_k min_{j in cell} ‖v̂_k − s_j‖²`
//!
//! The predicted tensors are the dense head outputs of [`super::ponq_head`] (`[B, 3K, N, N,
//! N]` points and normals, `[B, 6K, N, N, N]` quadrics); only active cells are read, and
//! the gradients are zero elsewhere. The samples live on the GPU in [`QemSamples`], uploaded
//! once per batch.
use std::collections::HashSet;
use std::sync::Arc;

use bytemuck::{Pod, Zeroable};

use super::ponq_head::check_grid;
use crate::gpu::{workgroups_for, Arg, Gpu, Kernel, Launch, Storage, Workgroups};
use crate::tensor::Tensor;
use crate::{Error, Result};

pub static KERNEL: Kernel = Kernel {
    family: "qem_loss",
    source: include_str!("../../shaders/qem_loss.wgsl"),
};

/// Active cells per workgroup; must match `WG` in the WGSL.
const WG: usize = 64;
/// Largest K the kernel's per-cell arrays hold (`MAX_K` in the WGSL).
pub const MAX_K: usize = 8;

/// Term order of [`qem_loss`]'s output.
pub const POINT_PLANE: usize = 0;
pub const NORMAL: usize = 1;
pub const QUADRIC: usize = 2;
pub const CHAMFER: usize = 3;

/// Mirrors `QemParams` in the WGSL.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct QemParams {
    cells: u32,
    grid_cells: u32,
    partials: u32,
    pad0: u32,
    inv_samples: f32,
    inv_points: f32,
    pad1: [f32; 2],
}

/// The surface samples of one training batch, on the GPU: the active-cell table followed by
/// every sample's point and normal, in one buffer (see shaders/qem_loss.wgsl).
#[derive(Clone)]
pub struct QemSamples(Arc<SamplesInner>, Denominators);

/// The losses' denominators: S samples and the active cells of P = K · cells. A batch's
/// own, or those of a larger batch it is one part of ([`QemSamples::as_part_of`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Denominators {
    samples: usize,
    cells: usize,
}

struct SamplesInner {
    data: Storage,
    batch: usize,
    grid_n: usize,
    cells: usize,
    samples: usize,
}

impl QemSamples {
    /// `cells[c] = [b, flat cell index, first sample, sample count]` for every active cell
    /// of the batch (cells with >= 1 sample; any order; each (b, cell) at most once);
    /// `points` and `normals` (one row per sample) in the [-1, 1] frame, each sample inside
    /// its cell (to 1e-3 of a cell side: an axis mix-up in the cell indices is an error
    /// here, not a silently wrong loss). Ranges may come in any order; S, the losses'
    /// denominator, is the sum of the counts (the sample count when ranges tile the arrays).
    pub fn upload(
        gpu: &Gpu,
        batch: usize,
        grid_n: usize,
        cells: &[[u32; 4]],
        points: &[[f32; 3]],
        normals: &[[f32; 3]],
    ) -> Result<QemSamples> {
        let what = "QEM samples";
        if batch == 0 || grid_n == 0 {
            return Err(Error::input(format!(
                "{what}: batch {batch}, grid {grid_n}: both must be positive"
            )));
        }
        let grid_cells = grid_n
            .checked_pow(3)
            .filter(|&g| u32::try_from(g).is_ok())
            .ok_or_else(|| Error::input(format!("{what}: grid {grid_n}³ is too large")))?;
        if points.len() != normals.len() {
            return Err(Error::input(format!(
                "{what}: {} sample points but {} normals",
                points.len(),
                normals.len()
            )));
        }
        if cells.is_empty() {
            return Err(Error::input(format!(
                "{what}: no active cells (a batch needs at least one sample)"
            )));
        }
        let rows = cells.len() as u64 + 2 * points.len() as u64;
        if u32::try_from(rows).is_err() {
            return Err(Error::input(format!(
                "{what}: {} cells and {} samples are too many for 32-bit indices",
                cells.len(),
                points.len()
            )));
        }
        for (j, (p, n)) in points.iter().zip(normals).enumerate() {
            if !p.iter().chain(n).all(|v| v.is_finite()) {
                return Err(Error::input(format!(
                    "{what}: sample {j} is not finite (point {p:?}, normal {n:?})"
                )));
            }
        }
        let h = 2.0 / grid_n as f64;
        let slack = 1e-3 * h;
        let mut seen = HashSet::with_capacity(cells.len());
        let mut referenced = 0u64;
        for (c, &[b, cell, first, count]) in cells.iter().enumerate() {
            if b as usize >= batch {
                return Err(Error::input(format!(
                    "{what}: cell entry {c} names batch item {b}, past the batch of {batch}"
                )));
            }
            if cell as usize >= grid_cells {
                return Err(Error::input(format!(
                    "{what}: cell entry {c} has flat index {cell}, past the {grid_n}³ = \
                     {grid_cells} cells"
                )));
            }
            if count == 0 {
                return Err(Error::input(format!(
                    "{what}: cell entry {c} (batch {b}, cell {cell}) has no samples; list \
                     only cells with samples"
                )));
            }
            let end = first as u64 + count as u64;
            if end > points.len() as u64 {
                return Err(Error::input(format!(
                    "{what}: cell entry {c} (batch {b}, cell {cell}) has samples \
                     {first}..{end}, past the {} samples",
                    points.len()
                )));
            }
            referenced += count as u64;
            if !seen.insert((b, cell)) {
                return Err(Error::input(format!(
                    "{what}: cell entry {c} repeats batch {b}, cell {cell}"
                )));
            }
            let cell = cell as usize;
            let ijk = [
                cell / (grid_n * grid_n),
                (cell / grid_n) % grid_n,
                cell % grid_n,
            ];
            let range = first as usize..end as usize;
            for (j, p) in range.clone().zip(&points[range]) {
                for axis in 0..3 {
                    let lo = -1.0 + ijk[axis] as f64 * h;
                    let x = p[axis] as f64;
                    if x < lo - slack || x > lo + h + slack {
                        return Err(Error::input(format!(
                            "{what}: sample {j} {:?} lies outside its cell {ijk:?} (flat {cell}, \
                             batch {b}; cell spans [{lo}, {}] on axis {axis})",
                            p,
                            lo + h
                        )));
                    }
                }
            }
        }
        let mut rows_data: Vec<[u32; 4]> = Vec::with_capacity(rows as usize);
        rows_data.extend_from_slice(cells);
        for (p, n) in points.iter().zip(normals) {
            rows_data.push([p[0].to_bits(), p[1].to_bits(), p[2].to_bits(), 0]);
            rows_data.push([n[0].to_bits(), n[1].to_bits(), n[2].to_bits(), 0]);
        }
        let data = gpu.alloc(rows * 16, "QEM samples (cell table + samples)")?;
        gpu.write(&data, bytemuck::cast_slice(&rows_data))?;
        let own = Denominators {
            samples: referenced as usize,
            cells: cells.len(),
        };
        Ok(QemSamples(
            Arc::new(SamplesInner {
                data,
                batch,
                grid_n,
                cells: cells.len(),
                samples: referenced as usize,
            }),
            own,
        ))
    }

    /// These samples as one part of a larger batch with `samples` samples and `cells`
    /// active cells in all: the losses divide by those, so the parts' losses (and their
    /// gradients) sum to the whole batch's. How data-parallel ranks split a batch exactly
    /// when its shapes hold different numbers of active cells.
    pub fn as_part_of(&self, samples: usize, cells: usize) -> Result<QemSamples> {
        if samples < self.0.samples || cells < self.0.cells || cells == 0 {
            return Err(Error::input(format!(
                "QEM samples: a part with {} samples in {} cells cannot belong to a batch of \
                 {samples} samples in {cells} cells",
                self.0.samples, self.0.cells
            )));
        }
        Ok(QemSamples(self.0.clone(), Denominators { samples, cells }))
    }

    /// Active cells of the batch.
    pub fn num_cells(&self) -> usize {
        self.0.cells
    }
    /// Surface samples of the batch: S, the sum of the cells' sample counts.
    pub fn num_samples(&self) -> usize {
        self.0.samples
    }
    /// Batch size B the samples were uploaded for.
    pub fn batch(&self) -> usize {
        self.0.batch
    }
    /// Cells per axis N the samples were uploaded for.
    pub fn grid_n(&self) -> usize {
        self.0.grid_n
    }
}

fn check_inputs(
    points: &Tensor,
    normals: &Tensor,
    quadrics: &Tensor,
    k: usize,
    samples: &QemSamples,
) -> Result<()> {
    let what = "qem_loss";
    if k == 0 || k > MAX_K {
        return Err(Error::shape(format!(
            "{what}: K = {k} points per cell; the kernel takes 1..={MAX_K}"
        )));
    }
    for (role, t, per_point) in [
        ("points", points, 3),
        ("normals", normals, 3),
        ("quadrics", quadrics, 6),
    ] {
        check_grid(what, role, t, k, per_point)?;
        let s = t.shape();
        if s[0] != samples.batch() || s[2] != samples.grid_n() {
            return Err(Error::shape(format!(
                "{what}: {role} {s:?} is for batch {} at {}³, but the samples were uploaded \
                 for batch {} at {}³",
                s[0],
                s[2],
                samples.batch(),
                samples.grid_n()
            )));
        }
    }
    Ok(())
}

/// `points`, `normals` `[B, 3K, N, N, N]` (the outputs of `cell_points` / `unit_normals`),
/// `quadrics` `[B, 6K, N, N, N]` (`cholesky_quadric`'s output), K in 1..=8. Returns a `[4]`
/// tensor `[L_v, L_n, L_Q, L_cd]` (indices [`POINT_PLANE`], [`NORMAL`], [`QUADRIC`],
/// [`CHAMFER`]), differentiable in points, normals and quadrics.
pub fn qem_loss(
    points: &Tensor,
    normals: &Tensor,
    quadrics: &Tensor,
    k: usize,
    samples: &QemSamples,
) -> Result<Tensor> {
    check_inputs(points, normals, quadrics, k, samples)?;
    let gpu = points.gpu();
    let cells = samples.num_cells();
    let partials = cells.div_ceil(WG);
    let params = QemParams {
        cells: cells as u32,
        grid_cells: samples.grid_n().pow(3) as u32,
        partials: partials as u32,
        pad0: 0,
        inv_samples: (1.0 / samples.1.samples as f64) as f32,
        inv_points: (1.0 / (k * samples.1.cells) as f64) as f32,
        pad1: [0.0; 2],
    };
    let constants = [("K", k as f64)];
    let sums = Tensor::empty(gpu, &[partials, 2, 4])?;
    gpu.launch(&Launch {
        kernel: &KERNEL,
        entry: "qem_partials",
        constants: &constants,
        params: bytemuck::bytes_of(&params),
        args: &[
            Arg::write(sums.storage()),
            Arg::read(points.storage()),
            Arg::read(normals.storage()),
            Arg::read(quadrics.storage()),
            Arg::read(&samples.0.data),
        ],
        workgroups: Workgroups::Linear(partials as u32),
    })?;
    let out = Tensor::empty(gpu, &[4])?;
    gpu.launch(&Launch {
        kernel: &KERNEL,
        entry: "qem_finish",
        constants: &constants,
        params: bytemuck::bytes_of(&params),
        args: &[Arg::write(out.storage()), Arg::read(sums.storage())],
        workgroups: Workgroups::Linear(1),
    })?;
    let samples = samples.clone();
    Ok(Tensor::from_op(
        out,
        "qem_loss",
        &[points, normals, quadrics],
        move |inputs, _, g| {
            let (points, normals, quadrics) = (&inputs[0], &inputs[1], &inputs[2]);
            let gpu = points.gpu();
            // One kernel writes all three gradients; those not asked for are dropped.
            let d_points = Tensor::zeros(gpu, points.shape())?;
            let d_normals = Tensor::zeros(gpu, normals.shape())?;
            let d_quadrics = Tensor::zeros(gpu, quadrics.shape())?;
            gpu.launch(&Launch {
                kernel: &KERNEL,
                entry: "qem_backward",
                constants: &constants,
                params: bytemuck::bytes_of(&params),
                args: &[
                    Arg::write(d_points.storage()),
                    Arg::write(d_normals.storage()),
                    Arg::write(d_quadrics.storage()),
                    Arg::read(points.storage()),
                    Arg::read(normals.storage()),
                    Arg::read(quadrics.storage()),
                    Arg::read(&samples.0.data),
                    Arg::read(g.storage()),
                ],
                workgroups: workgroups_for(cells, WG),
            })?;
            Ok(vec![
                points.requires_grad().then_some(d_points),
                normals.requires_grad().then_some(d_normals),
                quadrics.requires_grad().then_some(d_quadrics),
            ])
        },
    ))
}

/// The params structs of this file and the kernel modules they mirror (checked against
/// the WGSL by `gpu::params_layout`).
#[cfg(test)]
pub(crate) fn params_mirrors() -> Vec<crate::gpu::params_layout::Mirror> {
    vec![crate::gpu::params_layout::mirror!(
        KERNEL,
        QemParams {
            cells,
            grid_cells,
            partials,
            pad0,
            inv_samples,
            inv_points,
            pad1
        }
    )]
}
