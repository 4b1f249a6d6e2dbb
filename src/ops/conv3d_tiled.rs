//! The GPU variant of conv3d (shaders/conv3d_tiled.wgsl): each pass as an implicit GEMM
//! whose workgroups stage 16-deep slices of the operands in workgroup memory, the layout
//! real GPUs are built for. [`super::conv3d::Conv3dVariant::for_gpu`] picks it on every
//! adapter that is not a CPU; lavapipe runs the register-blocked kernels of conv3d.rs,
//! and the tests run both there against the same CPU reference.
use bytemuck::{Pod, Zeroable};

use super::policy::CONV_TILED_WEIGHT_GRAD_WORKGROUPS;
use super::reference::Conv3dShape;
use crate::gpu::{Arg, Kernel, Launch, Workgroups};
use crate::tensor::Tensor;
use crate::{Error, Result};

pub static KERNEL: Kernel = Kernel {
    family: "conv3d_tiled",
    source: include_str!("../../shaders/conv3d_tiled.wgsl"),
};

/// Columns (N) per workgroup tile (BN in the WGSL).
const BN: usize = 64;
/// K slice staged per step (BK).
const BK: usize = 16;
/// The per-dimension workgroup limit WebGPU guarantees.
const MAX_GRID: usize = 65535;

/// Mirrors `TiledParams` in the WGSL (16 u32).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Pod, Zeroable)]
pub struct TiledParams {
    pub m: u32,
    pub n: u32,
    pub k: u32,
    pub k_per_split: u32,
    pub batch: u32,
    pub c_in: u32,
    pub c_out: u32,
    pub pad0: u32,
    pub in_x: u32,
    pub in_y: u32,
    pub in_z: u32,
    pub pad1: u32,
    pub out_x: u32,
    pub out_y: u32,
    pub out_z: u32,
    pub pad2: u32,
}

/// Which GEMM a launch computes (the MODE override).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    Forward = 0,
    BackwardInput = 1,
    BackwardWeight = 2,
}

fn to_u32(v: usize, what: &str) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::shape(format!("{what}: {v} does not fit in 32 bits")))
}

impl TiledParams {
    /// The GEMM dimensions (m, n, k) of `mode` on `s`, with the conv's extents.
    fn new(s: &Conv3dShape, mode: Mode) -> Result<Self> {
        let o = s.out_dims();
        let taps = s.kernel.pow(3);
        let out_vox: usize = o.iter().product();
        let in_vox: usize = s.in_dims.iter().product();
        let (m, n, k) = match mode {
            Mode::Forward => (s.c_out, s.batch * out_vox, s.c_in * taps),
            Mode::BackwardInput => (s.c_in, s.batch * in_vox, s.c_out * taps),
            Mode::BackwardWeight => (s.c_out, s.c_in * taps, s.batch * out_vox),
        };
        let what = "conv3d (tiled)";
        Ok(TiledParams {
            m: to_u32(m, what)?,
            n: to_u32(n, what)?,
            k: to_u32(k, what)?,
            k_per_split: to_u32(k, what)?,
            batch: to_u32(s.batch, what)?,
            c_in: to_u32(s.c_in, what)?,
            c_out: to_u32(s.c_out, what)?,
            in_x: s.in_dims[0] as u32,
            in_y: s.in_dims[1] as u32,
            in_z: s.in_dims[2] as u32,
            out_x: o[0] as u32,
            out_y: o[1] as u32,
            out_z: o[2] as u32,
            ..Default::default()
        })
    }
}

/// Rows per invocation (TM): the workgroup tile is 16 TM rows high, so small channel
/// counts (the tiny config's 8 and 16) do not fill a 64-row tile with padding.
fn rows_per_invocation(m: usize) -> usize {
    match m {
        0..=16 => 1,
        17..=32 => 2,
        _ => 4,
    }
}

/// Row tiles, column tiles and the grid that covers them for MODE 0 / 1 (column tiles
/// folded over x and z when they exceed the per-dimension limit).
fn grid(p: &TiledParams) -> Result<Workgroups> {
    let rows = (p.m as usize).div_ceil(16 * rows_per_invocation(p.m as usize));
    let cols = (p.n as usize).div_ceil(BN);
    let x = cols.min(MAX_GRID);
    let z = cols.div_ceil(x);
    if rows > MAX_GRID || z > MAX_GRID {
        return Err(Error::shape(format!(
            "conv3d (tiled): a {} x {} GEMM needs more workgroups than a grid holds",
            p.m, p.n
        )));
    }
    Ok(Workgroups::Grid([x as u32, rows as u32, z as u32]))
}

/// One dispatch of `conv3d_tiled`.
#[derive(Clone, Debug, PartialEq)]
pub struct TiledPlan {
    pub constants: Vec<(&'static str, f64)>,
    pub params: TiledParams,
    pub workgroups: Workgroups,
    /// K splits of the weight gradient (1 for the other modes): the output holds this many
    /// partial gradients, summed after.
    pub splits: usize,
}

/// The launch of `mode` on `s`: TM by the GEMM's rows, the grid over its tiles, and for
/// the weight gradient the K splits ([`weight_grad_splits`]). Err where the grid would
/// exceed the per-dimension limit WebGPU guarantees.
pub fn plan(s: &Conv3dShape, mode: Mode, has_bias: bool) -> Result<TiledPlan> {
    let mut p = TiledParams::new(s, mode)?;
    let tm = rows_per_invocation(p.m as usize);
    let (workgroups, splits) = if mode == Mode::BackwardWeight {
        let (splits, per_split) = weight_grad_splits(s);
        p.k_per_split = per_split as u32;
        let rows = s.c_out.div_ceil(16 * tm);
        let cols = (p.n as usize).div_ceil(BN);
        if rows > MAX_GRID || cols > MAX_GRID {
            return Err(Error::shape(format!(
                "conv3d (tiled) weight gradient of {s:?} needs more workgroups than a grid holds"
            )));
        }
        (
            Workgroups::Grid([cols as u32, rows as u32, splits as u32]),
            splits,
        )
    } else {
        (grid(&p)?, 1)
    };
    let flag = |on: bool| if on { 1.0 } else { 0.0 };
    Ok(TiledPlan {
        constants: vec![
            ("MODE", mode as u32 as f64),
            ("KSIZE", s.kernel as f64),
            ("STRIDE", s.stride as f64),
            ("PAD", s.pad as f64),
            ("TM", tm as f64),
            ("HAS_BIAS", flag(has_bias)),
        ],
        params: p,
        workgroups,
        splits,
    })
}

fn launch(x: &Tensor, plan: &TiledPlan, args: &[Arg<'_>]) -> Result<()> {
    // SAFETY: every load is guarded by its GEMM bounds (k < the split's end, m < M,
    // n < N) and by the conv's extents (read_x / read_gy_gather return zero outside), the
    // stores by m < M and n < N, and the workgroup tiles are indexed below BK x 65 by
    // construction; tests/ops_conv3d.rs runs every (kernel, stride, padding) on odd
    // sizes and odd channel counts through all three modes.
    unsafe { x.gpu().trust_kernel_family(KERNEL.family) };
    x.gpu().launch(&Launch {
        kernel: &KERNEL,
        entry: "conv3d_tiled",
        constants: &plan.constants,
        params: bytemuck::bytes_of(&plan.params),
        args,
        workgroups: plan.workgroups,
    })
}

/// y = conv3d(x, w) (+ bias) on the tiled kernel. No graph.
pub fn forward_raw(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    s: &Conv3dShape,
) -> Result<Tensor> {
    let o = s.out_dims();
    let y = Tensor::empty(x.gpu(), &[s.batch, s.c_out, o[0], o[1], o[2]])?;
    if y.numel() == 0 {
        return Ok(y);
    }
    launch(
        x,
        &plan(s, Mode::Forward, bias.is_some())?,
        &[
            Arg::read(w.storage()),
            Arg::read(x.storage()),
            // Unused without a bias: any read-only buffer.
            Arg::read(bias.map_or(w.storage(), |b| b.storage())),
            Arg::write(y.storage()),
        ],
    )?;
    Ok(y)
}

/// The input gradient on the tiled kernel (the gather form of the transposed conv).
pub fn backward_input_raw(gy: &Tensor, w: &Tensor, s: &Conv3dShape) -> Result<Tensor> {
    let i = s.in_dims;
    let gx = Tensor::empty(gy.gpu(), &[s.batch, s.c_in, i[0], i[1], i[2]])?;
    if gx.numel() == 0 {
        return Ok(gx);
    }
    launch(
        gy,
        &plan(s, Mode::BackwardInput, false)?,
        &[
            Arg::read(w.storage()),
            Arg::read(gy.storage()),
            Arg::read(w.storage()),
            Arg::write(gx.storage()),
        ],
    )?;
    Ok(gx)
}

/// (splits, K elements per split) of the tiled weight gradient: about
/// [`CONV_TILED_WEIGHT_GRAD_WORKGROUPS`] workgroups, each split a multiple of the K slice.
pub fn weight_grad_splits(s: &Conv3dShape) -> (usize, usize) {
    let k = s.batch * s.out_dims().iter().product::<usize>();
    let tiles = s.c_out.div_ceil(16 * rows_per_invocation(s.c_out))
        * (s.c_in * s.kernel.pow(3)).div_ceil(BN);
    let wanted = CONV_TILED_WEIGHT_GRAD_WORKGROUPS
        .div_ceil(tiles)
        .clamp(1, k.div_ceil(BK).clamp(1, MAX_GRID));
    let per_split = k.div_ceil(wanted).next_multiple_of(BK);
    (k.div_ceil(per_split).max(1), per_split)
}

/// The weight gradient [c_out, c_in, k, k, k] on the tiled kernel: split-K partial GEMMs
/// over (batch, voxels), then their sum.
pub fn backward_weight_raw(x: &Tensor, gy: &Tensor, s: &Conv3dShape) -> Result<Tensor> {
    let k = s.kernel;
    let gpu = x.gpu();
    if s.batch * s.out_dims().iter().product::<usize>() == 0 {
        return Tensor::zeros(gpu, &[s.c_out, s.c_in, k, k, k]);
    }
    let plan = plan(s, Mode::BackwardWeight, false)?;
    let partial = Tensor::empty(gpu, &[plan.splits, s.c_out, s.c_in, k, k, k])?;
    launch(
        x,
        &plan,
        &[
            Arg::read(gy.storage()),
            Arg::read(x.storage()),
            Arg::read(gy.storage()),
            Arg::write(partial.storage()),
        ],
    )?;
    if plan.splits == 1 {
        return super::reshape(&partial, &[s.c_out, s.c_in, k, k, k]);
    }
    super::sum(&partial, &[0], false)
}

/// The params structs of this file and the kernel modules they mirror (checked against
/// the WGSL by `gpu::params_layout`).
#[cfg(test)]
pub(crate) fn params_mirrors() -> Vec<crate::gpu::params_layout::Mirror> {
    vec![crate::gpu::params_layout::mirror!(
        KERNEL,
        TiledParams {
            m,
            n,
            k,
            k_per_split,
            batch,
            c_in,
            c_out,
            pad0,
            in_x,
            in_y,
            in_z,
            pad1,
            out_x,
            out_y,
            out_z,
            pad2
        }
    )]
}
