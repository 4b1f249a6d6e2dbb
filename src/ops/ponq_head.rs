//! The PoNQ decoder heads' output parameterization (shaders/ponq_head.wgsl; docs/model.md,
//! "Output parameterisation"): raw network channels over the N³ cell grid → per cell and
//! point k a position inside the cell, a unit normal and a PSD quadric block. Each op is
//! differentiable in its raw input.
//!
//! Layout (as every grid tensor, see `geometry::grid`): `[B, C, N, N, N]` channels first,
//! spatial order `[x][y][z]` with z fastest, cell flat index `(x N + y) N + z`, cell
//! `(i, j, k)` spanning `[-1 + i h, -1 + (i + 1) h]` per axis with `h = 2 / N`. Point k owns
//! channels `3k + axis` (points, normals) or `6k + j` (quadrics).
use bytemuck::{Pod, Zeroable};

use crate::gpu::{workgroups_for, Arg, Kernel, Launch};
use crate::tensor::Tensor;
use crate::{Error, Result};

pub static KERNEL: Kernel = Kernel {
    family: "ponq_head",
    source: include_str!("../../shaders/ponq_head.wgsl"),
};

/// Must match `WG` in the WGSL.
const WG: usize = 64;

/// Mirrors `HeadParams` in the WGSL.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct HeadParams {
    items: u32,
    n: u32,
    cells: u32,
    pad0: u32,
    h: f32,
    pad1: [f32; 3],
}

/// The three heads: entry-point stem, channels per point, invocations per (b, k, cell).
#[derive(Clone, Copy)]
enum Head {
    Points,
    Normals,
    Quadric,
    SquareQuadric,
}

impl Head {
    fn name(self) -> &'static str {
        match self {
            Head::Points => "cell_points",
            Head::Normals => "unit_normals",
            Head::Quadric => "cholesky_quadric",
            Head::SquareQuadric => "square_quadric",
        }
    }
    fn entries(self) -> (&'static str, &'static str) {
        match self {
            Head::Points => ("cell_points_forward", "cell_points_backward"),
            Head::Normals => ("unit_normals_forward", "unit_normals_backward"),
            Head::Quadric => ("cholesky_quadric_forward", "cholesky_quadric_backward"),
            Head::SquareQuadric => ("square_quadric_forward", "square_quadric_backward"),
        }
    }
    fn per_point(self) -> usize {
        match self {
            Head::Points | Head::Normals => 3,
            Head::Quadric | Head::SquareQuadric => 6,
        }
    }
    /// What one invocation handles: an element (points) or a (b, k, cell) group.
    fn per_item(self) -> usize {
        match self {
            Head::Points => 1,
            Head::Normals | Head::Quadric | Head::SquareQuadric => self.per_point(),
        }
    }
}

/// Check that `t` is `[B, per_point · k, N, N, N]` and return `N`.
pub(crate) fn check_grid(
    what: &str,
    role: &str,
    t: &Tensor,
    k: usize,
    per_point: usize,
) -> Result<usize> {
    let s = t.shape();
    let layout = if per_point == 3 {
        "channel 3k + axis"
    } else {
        "channel 6k + j"
    };
    if s.len() != 5 {
        return Err(Error::shape(format!(
            "{what}: {role} has shape {s:?} (rank {}), expected [B, {per_point}·K, N, N, N]",
            s.len()
        )));
    }
    if k == 0 {
        return Err(Error::shape(format!("{what}: K = 0 points per cell")));
    }
    if !s[1].is_multiple_of(per_point) {
        return Err(Error::shape(format!(
            "{what}: {role} {s:?} has {} channels, not a multiple of {per_point} ({layout})",
            s[1]
        )));
    }
    if s[1] != per_point * k {
        return Err(Error::shape(format!(
            "{what}: {role} {s:?} has {} channels, expected {per_point}·K = {} for K = {k} \
             ({layout})",
            s[1],
            per_point * k
        )));
    }
    if s[2] != s[3] || s[3] != s[4] {
        return Err(Error::shape(format!(
            "{what}: {role} {s:?} is not a cubic grid (spatial dims {} x {} x {})",
            s[2], s[3], s[4]
        )));
    }
    if s[2] == 0 || s[0] == 0 {
        return Err(Error::shape(format!("{what}: {role} {s:?} is empty")));
    }
    if u32::try_from(t.numel()).is_err() {
        return Err(Error::shape(format!("{what}: {role} {s:?} is too large")));
    }
    Ok(s[2])
}

fn run_head(head: Head, raw: &Tensor, k: usize) -> Result<Tensor> {
    let what = head.name();
    let n = check_grid(what, "raw", raw, k, head.per_point())?;
    let cells = n * n * n;
    let items = raw.numel() / head.per_item();
    let params = HeadParams {
        items: items as u32,
        n: n as u32,
        cells: cells as u32,
        pad0: 0,
        h: (2.0 / n as f64) as f32,
        pad1: [0.0; 3],
    };
    let (forward, backward) = head.entries();
    let gpu = raw.gpu();
    let out = Tensor::empty(gpu, raw.shape())?;
    gpu.launch(&Launch {
        kernel: &KERNEL,
        entry: forward,
        constants: &[],
        params: bytemuck::bytes_of(&params),
        args: &[Arg::write(out.storage()), Arg::read(raw.storage())],
        workgroups: workgroups_for(items, WG),
    })?;
    Ok(Tensor::from_op(out, what, &[raw], move |inputs, _, g| {
        let raw = &inputs[0];
        let d = Tensor::empty(raw.gpu(), raw.shape())?;
        raw.gpu().launch(&Launch {
            kernel: &KERNEL,
            entry: backward,
            constants: &[],
            params: bytemuck::bytes_of(&params),
            args: &[
                Arg::write(d.storage()),
                Arg::read(raw.storage()),
                Arg::read(g.storage()),
            ],
            workgroups: workgroups_for(items, WG),
        })?;
        Ok(vec![Some(d)])
    }))
}

/// `raw [B, 3K, N, N, N]`, channel `3k + axis` → `v̂ = cell centre + (h/2)·tanh(raw)`, same
/// shape: every point stays inside its cell.
pub fn cell_points(raw: &Tensor, k: usize) -> Result<Tensor> {
    run_head(Head::Points, raw, k)
}

/// `raw [B, 3K, N, N, N]` → unit normals per (k, cell): `n = raw / sqrt(|raw|² + 1e-12)`
/// (a zero raw gives a zero, finite normal). Same shape.
pub fn unit_normals(raw: &Tensor, k: usize) -> Result<Tensor> {
    run_head(Head::Normals, raw, k)
}

/// `raw [B, 6K, N, N, N]`, channel `6k + j`, j = (L00, L10, L11, L20, L21, L22) of a
/// lower-triangular Cholesky factor whose diagonal goes through softplus (PyTorch's: beta 1,
/// linear above 20) → `A = L Lᵀ`, `[B, 6K, N, N, N]`, channel `6k + (xx, xy, xz, yy, yz, zz)`
/// (the order of the dataset's `ponq.quadric_a`). A is symmetric PSD by construction.
pub fn cholesky_quadric(raw: &Tensor, k: usize) -> Result<Tensor> {
    run_head(Head::Quadric, raw, k)
}

/// `raw [B, 6K, N, N, N]`, channel `6k + j`, j = (xx, xy, xz, yy, yz, zz) of a symmetric
/// matrix S with 1/√3 added to its diagonal → `A = S S` (= S Sᵀ, so PSD), same layout as
/// [`cholesky_quadric`]'s output. The PSD square root is continuous in A, where the
/// Cholesky factor of a rank-1 `n nᵀ` flips a column's sign as n_x crosses zero; a zero raw
/// gives `A = I / 3`, the best constant under the quadric loss.
pub fn square_quadric(raw: &Tensor, k: usize) -> Result<Tensor> {
    run_head(Head::SquareQuadric, raw, k)
}

/// The params structs of this file and the kernel modules they mirror (checked against
/// the WGSL by `gpu::params_layout`).
#[cfg(test)]
pub(crate) fn params_mirrors() -> Vec<crate::gpu::params_layout::Mirror> {
    vec![crate::gpu::params_layout::mirror!(
        KERNEL,
        HeadParams {
            items,
            n,
            cells,
            pad0,
            h,
            pad1
        }
    )]
}
