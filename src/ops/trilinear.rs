//! Trilinear sampling of a feature grid at arbitrary points (shaders/trilinear.wgsl and
//! shaders/trilinear_scatter_f32.wgsl), differentiable in the grid and in the points.
//!
//! # Convention (the one used everywhere in qemesh)
//! - Shapes: grid `[C, X, Y, Z]` with points `[P, 3]` → output `[P, C]`, or batched grid
//!   `[B, C, X, Y, Z]` with points `[B, P, 3]` → `[B, P, C]` (one feature row per point,
//!   ready for a per-point MLP).
//! - Axis order: point `(x, y, z)` indexes grid dims `(X, Y, Z)` in that order — component
//!   0 the first (slowest) spatial axis, component 2 the last (fastest), matching
//!   `geometry::grid` (flat index `[x][y][z]`, z fastest). **PyTorch's `grid_sample` is
//!   reversed**: there the point's first component indexes W (the last axis); to get the
//!   same sample from PyTorch, flip the point components to `(z, y, x)` (and note that
//!   `grid_sample` returns `[B, C, ...points]`, channels first, where this op returns
//!   `[B, P, C]`).
//! - Alignment: values sit at cell centres. With n cells along an axis, coordinate p maps
//!   to the continuous index `u = (p + 1) / 2 · n − 0.5` (PyTorch's `align_corners=False`):
//!   p = −1 and p = 1 are the outer faces of the first and last cell, and cell i's centre
//!   `−1 + (i + ½)·2/n` samples value i exactly.
//! - Border: clamp to edge (PyTorch `padding_mode="border"`): u is clamped to `[0, n − 1]`,
//!   so outside the centres of the outer cells the value is constant and its gradient wrt
//!   the point is 0.
//!
//! The gradient wrt the grid is a scatter-add: `atomicAdd` on `atomic<f32>` where the
//! adapter has `SHADER_FLOAT32_ATOMIC`, otherwise a compare-exchange loop on the u32 bits.
//! Floating-point atomics add in arbitrary order, so that gradient is reproducible only to
//! rounding.
use bytemuck::{Pod, Zeroable};

use crate::gpu::{workgroups_for, Arg, Kernel, Launch};
use crate::tensor::Tensor;
use crate::{Error, Result};

pub static KERNEL: Kernel = Kernel {
    family: "trilinear",
    source: concat!(
        include_str!("../../shaders/trilinear_corners.wgsl"),
        include_str!("../../shaders/trilinear.wgsl")
    ),
};

/// Needs `SHADER_FLOAT32_ATOMIC`; its own module so that [`KERNEL`] builds everywhere.
pub static SCATTER_F32_KERNEL: Kernel = Kernel {
    family: "trilinear_scatter_f32",
    source: concat!(
        include_str!("../../shaders/trilinear_corners.wgsl"),
        include_str!("../../shaders/trilinear_scatter_f32.wgsl")
    ),
};

const WG: usize = 64;

/// Mirrors `TrilinearParams` in the WGSL.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct TrilinearParams {
    points: u32,
    per_batch: u32,
    channels: u32,
    pad0: u32,
    dims: [u32; 4],
}

/// How the gradient wrt the grid is accumulated.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scatter {
    /// Float atomics where the adapter has them, compare-exchange otherwise.
    Auto,
    /// `atomicAdd` on `atomic<f32>` (an error on adapters without `SHADER_FLOAT32_ATOMIC`).
    FloatAtomic,
    /// Compare-exchange loop on `atomic<u32>` bit patterns (any adapter).
    CompareExchange,
}

/// Sample `grid` at `points` (see the module doc for shapes and convention).
pub fn trilinear(grid: &Tensor, points: &Tensor) -> Result<Tensor> {
    trilinear_with(grid, points, Scatter::Auto)
}

/// [`trilinear`] with an explicit choice of the grid-gradient scatter.
pub fn trilinear_with(grid: &Tensor, points: &Tensor, scatter: Scatter) -> Result<Tensor> {
    let (params, out_shape) = check(grid, points)?;
    let gpu = grid.gpu();
    let scatter = match scatter {
        Scatter::Auto if gpu.has(wgpu::Features::SHADER_FLOAT32_ATOMIC) => Scatter::FloatAtomic,
        Scatter::Auto => Scatter::CompareExchange,
        Scatter::FloatAtomic if !gpu.has(wgpu::Features::SHADER_FLOAT32_ATOMIC) => {
            return Err(Error::gpu(format!(
                "trilinear: float-atomic scatter asked for, but {} lacks SHADER_FLOAT32_ATOMIC",
                gpu.info().name
            )))
        }
        s => s,
    };
    let out = Tensor::empty(gpu, &out_shape)?;
    if params.points > 0 && params.channels > 0 {
        gpu.launch(&Launch {
            kernel: &KERNEL,
            entry: "sample",
            constants: &[("WG", WG as f64)],
            params: bytemuck::bytes_of(&params),
            args: &[
                Arg::write(out.storage()),
                Arg::read(grid.storage()),
                Arg::read(points.storage()),
            ],
            workgroups: workgroups_for(params.points as usize, WG),
        })?;
    }
    Ok(Tensor::from_op(
        out,
        "trilinear",
        &[grid, points],
        move |inputs, _, g| {
            let (grid, points) = (&inputs[0], &inputs[1]);
            let empty = params.points == 0 || params.channels == 0;
            let d_grid = if grid.requires_grad() {
                let d = Tensor::zeros(grid.gpu(), grid.shape())?;
                if !empty {
                    let (kernel, entry) = match scatter {
                        Scatter::FloatAtomic => (&SCATTER_F32_KERNEL, "scatter_f32"),
                        _ => (&KERNEL, "scatter_cas"),
                    };
                    grid.gpu().launch(&Launch {
                        kernel,
                        entry,
                        constants: &[("WG", WG as f64)],
                        params: bytemuck::bytes_of(&params),
                        args: &[
                            Arg::write(d.storage()),
                            Arg::read(points.storage()),
                            Arg::read(g.storage()),
                        ],
                        workgroups: workgroups_for(params.points as usize, WG),
                    })?;
                }
                Some(d)
            } else {
                None
            };
            let d_points = if points.requires_grad() {
                if empty {
                    Some(Tensor::zeros(points.gpu(), points.shape())?)
                } else {
                    let d = Tensor::empty(points.gpu(), points.shape())?;
                    points.gpu().launch(&Launch {
                        kernel: &KERNEL,
                        entry: "point_grad",
                        constants: &[("WG", WG as f64)],
                        params: bytemuck::bytes_of(&params),
                        args: &[
                            Arg::write(d.storage()),
                            Arg::read(grid.storage()),
                            Arg::read(points.storage()),
                            Arg::read(g.storage()),
                        ],
                        workgroups: workgroups_for(params.points as usize, WG),
                    })?;
                    Some(d)
                }
            } else {
                None
            };
            Ok(vec![d_grid, d_points])
        },
    ))
}

fn check(grid: &Tensor, points: &Tensor) -> Result<(TrilinearParams, Vec<usize>)> {
    let (gs, ps) = (grid.shape(), points.shape());
    let bad = || {
        Error::shape(format!(
            "trilinear: grid {gs:?} and points {ps:?} must be [C, X, Y, Z] with [P, 3], or \
             [B, C, X, Y, Z] with [B, P, 3]"
        ))
    };
    let (batch, c, dims, p) = match (gs.len(), ps.len()) {
        (4, 2) if ps[1] == 3 => (1, gs[0], [gs[1], gs[2], gs[3]], ps[0]),
        (5, 3) if ps[2] == 3 && ps[0] == gs[0] => (gs[0], gs[1], [gs[2], gs[3], gs[4]], ps[1]),
        _ => return Err(bad()),
    };
    if dims.contains(&0) {
        return Err(Error::shape(format!(
            "trilinear: grid {gs:?} has an empty spatial axis"
        )));
    }
    let cells = dims[0] * dims[1] * dims[2];
    let fits = |v: usize| u32::try_from(v).is_ok();
    if !fits(grid.numel()) || !fits(points.numel()) || !fits(batch * p * c) {
        return Err(Error::shape(format!(
            "trilinear: grid {gs:?} / points {ps:?} too large"
        )));
    }
    let out_shape = if gs.len() == 4 {
        vec![p, c]
    } else {
        vec![batch, p, c]
    };
    Ok((
        TrilinearParams {
            points: (batch * p) as u32,
            per_batch: p.max(1) as u32,
            channels: c as u32,
            pad0: 0,
            dims: [dims[0] as u32, dims[1] as u32, dims[2] as u32, cells as u32],
        },
        out_shape,
    ))
}

/// The params structs of this file and the kernel modules they mirror (checked against
/// the WGSL by `gpu::params_layout`).
#[cfg(test)]
pub(crate) fn params_mirrors() -> Vec<crate::gpu::params_layout::Mirror> {
    vec![crate::gpu::params_layout::mirror!(
        KERNEL,
        TrilinearParams {
            points,
            per_batch,
            channels,
            pad0,
            dims
        }
    )]
}
