//! GroupNorm (shaders/norm.wgsl) over `[N, C, spatial...]` (NCDHW for the 3D U-Nets, `[N, C]`
//! for MLP features), with optional affine weight and bias `[C]`, differentiable in the
//! input, the weight and the bias.
//!
//! `y = (x − μ_ng) / sqrt(σ²_ng + eps) · w_c + b_c`, where μ and σ² (biased, as in PyTorch)
//! run over the `C / G` channels of group g and all spatial positions of sample n. The
//! statistics are two-pass (mean first, then squared deviations from it) or, on the vec4
//! rows of the 3D layers, one pass of Welford updates, so data with a large common offset
//! normalizes as accurately as centred data.
//!
//! [`group_norm_silu`] is `silu(group_norm(..))` in the same kernels: the forward applies
//! SiLU as it writes, the backward recomputes the pre-activation from x and the kept
//! statistics, so the layer reads and writes one tensor fewer each way.
use bytemuck::{Pod, Zeroable};

use crate::gpu::{workgroups_for, Arg, Kernel, Launch, Workgroups};
use crate::tensor::Tensor;
use crate::{Error, Result};

pub static KERNEL: Kernel = Kernel {
    family: "norm",
    source: include_str!("../../shaders/norm.wgsl"),
};

/// Elementwise kernels: invocations per workgroup and elements per invocation.
const WG: usize = 256;
const ITEMS: usize = 4;
/// Cooperative row reductions: invocations per row (≤ the WGSL `partial` length).
const ROW_WG: usize = 128;
/// Rows at least this long get a workgroup each; shorter ones an invocation each.
const COOPERATIVE_ROW_LEN: usize = 512;

/// Mirrors `NormParams` in the WGSL.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct NormParams {
    rows: u32,
    row_len: u32,
    n: u32,
    batch: u32,
    groups: u32,
    eps: f32,
    inv_group: f32,
    pad0: u32,
}

/// The shape facts every kernel of one group-norm call shares.
#[derive(Clone, Copy)]
struct Layout {
    batch: usize,
    channels: usize,
    groups: usize,
    spatial: usize,
    affine: bool,
    eps: f32,
    /// SiLU after the (affine) normalization.
    silu: bool,
}

impl Layout {
    fn cpg(&self) -> usize {
        self.channels / self.groups
    }
    fn params(&self, rows: usize, row_len: usize) -> NormParams {
        NormParams {
            rows: rows as u32,
            row_len: row_len as u32,
            n: (self.batch * self.channels * self.spatial) as u32,
            batch: self.batch as u32,
            groups: self.groups as u32,
            eps: self.eps,
            inv_group: 1.0 / (self.cpg() * self.spatial) as f32,
            pad0: 0,
        }
    }
    /// The grid of the per-channel-row kernels (`normalize_rows`, `input_grad_rows`): one
    /// workgroup row per (n, c), vec4 data; None when the spatial size is not a multiple of
    /// 4 or there are more rows than one grid dimension takes.
    fn row_grid(&self, gpu: &crate::gpu::Gpu) -> Option<Workgroups> {
        let rows = u32::try_from(self.batch * self.channels).ok()?;
        let max = gpu.limits().max_compute_workgroups_per_dimension;
        let across = u32::try_from((self.spatial / 4).div_ceil(WG * ITEMS)).ok()?;
        (self.spatial % 4 == 0 && rows <= max && across <= max)
            .then_some(Workgroups::Grid([across, rows, 1]))
    }
    fn constants(&self) -> Vec<(&'static str, f64)> {
        vec![
            ("S", self.spatial as f64),
            ("C", self.channels as f64),
            ("CPG", self.cpg() as f64),
            ("AFFINE", if self.affine { 1.0 } else { 0.0 }),
            ("SILU", if self.silu { 1.0 } else { 0.0 }),
        ]
    }
}

/// GroupNorm of `x` (`[N, C, ...]`, rank ≥ 2) with `num_groups` groups (dividing C).
/// `weight` and `bias` (`[C]`) are given together or not at all.
pub fn group_norm(
    x: &Tensor,
    num_groups: usize,
    weight: Option<&Tensor>,
    bias: Option<&Tensor>,
    eps: f32,
) -> Result<Tensor> {
    group_norm_impl(x, num_groups, weight, bias, eps, false)
}

/// `silu(group_norm(x, num_groups, weight, bias, eps))` fused: one normalize pass writes
/// the activation, and the backward needs neither the normalized tensor nor a SiLU pass.
pub fn group_norm_silu(
    x: &Tensor,
    num_groups: usize,
    weight: Option<&Tensor>,
    bias: Option<&Tensor>,
    eps: f32,
) -> Result<Tensor> {
    group_norm_impl(x, num_groups, weight, bias, eps, true)
}

fn group_norm_impl(
    x: &Tensor,
    num_groups: usize,
    weight: Option<&Tensor>,
    bias: Option<&Tensor>,
    eps: f32,
    silu: bool,
) -> Result<Tensor> {
    let mut layout = check(x, num_groups, weight, bias, eps)?;
    layout.silu = silu;
    let name = if silu {
        "group_norm_silu"
    } else {
        "group_norm"
    };
    let gpu = x.gpu();
    let stats = row_reduce(
        &layout,
        0,
        layout.batch * layout.groups,
        layout.cpg() * layout.spatial,
        &[x, x, x, x, x],
    )?;
    let out = Tensor::empty(gpu, x.shape())?;
    let p = layout.params(0, 0);
    let mut consts = layout.constants();
    consts.extend([("WG", WG as f64), ("ITEMS", ITEMS as f64)]);
    let rows = layout.row_grid(gpu);
    gpu.launch(&Launch {
        kernel: &KERNEL,
        entry: if rows.is_some() {
            "normalize_rows"
        } else {
            "normalize"
        },
        constants: &consts,
        params: bytemuck::bytes_of(&p),
        args: &[
            Arg::write(out.storage()),
            Arg::read(x.storage()),
            Arg::read(stats.storage()),
            Arg::read(weight.unwrap_or(x).storage()),
            Arg::read(bias.unwrap_or(x).storage()),
        ],
        workgroups: rows.unwrap_or_else(|| workgroups_for(x.numel(), WG * ITEMS)),
    })?;
    let mut inputs = vec![x];
    if let (Some(w), Some(b)) = (weight, bias) {
        inputs.extend([w, b]);
    }
    // The closure keeps the statistics (not the output), so the backward needs no second
    // pass over x for them.
    Ok(Tensor::from_op(out, name, &inputs, move |inputs, _, g| {
        backward(
            &layout,
            &inputs[0],
            inputs.get(1),
            inputs.get(2),
            &stats,
            g,
            inputs,
        )
    }))
}

fn check(
    x: &Tensor,
    groups: usize,
    weight: Option<&Tensor>,
    bias: Option<&Tensor>,
    eps: f32,
) -> Result<Layout> {
    let shape = x.shape();
    if shape.len() < 2 {
        return Err(Error::shape(format!(
            "group_norm: input of shape {shape:?} needs [N, C, ...] (rank at least 2)"
        )));
    }
    let (batch, channels) = (shape[0], shape[1]);
    let spatial: usize = shape[2..].iter().product();
    if groups == 0 || channels % groups != 0 {
        return Err(Error::shape(format!(
            "group_norm: {groups} groups do not divide the {channels} channels of {shape:?}"
        )));
    }
    if x.numel() == 0 {
        return Err(Error::shape(format!("group_norm: empty input {shape:?}")));
    }
    if u32::try_from(x.numel()).is_err() {
        return Err(Error::shape(format!("group_norm: {shape:?} is too large")));
    }
    if !(eps > 0.0 && eps.is_finite()) {
        return Err(Error::input(format!(
            "group_norm: eps must be positive, got {eps}"
        )));
    }
    match (weight, bias) {
        (None, None) => {}
        (Some(w), Some(b)) => {
            for (t, name) in [(w, "weight"), (b, "bias")] {
                if t.shape() != [channels] {
                    return Err(Error::shape(format!(
                        "group_norm: {name} has shape {:?}, want [{channels}] for input {shape:?}",
                        t.shape()
                    )));
                }
            }
        }
        _ => {
            return Err(Error::input(
                "group_norm: give both weight and bias, or neither",
            ))
        }
    }
    Ok(Layout {
        batch,
        channels,
        groups,
        spatial,
        affine: weight.is_some(),
        eps,
        silu: false,
    })
}

/// MODE 0: `(mean, rstd)` per group row of `x`; MODE 1: `(Σ g, Σ g·x̂)` per channel row
/// (g times silu' of the pre-activation with SILU). `bufs`: x, g, stats, weight, bias
/// (any tensor in the slots the mode does not read).
fn row_reduce(
    layout: &Layout,
    mode: u32,
    rows: usize,
    row_len: usize,
    bufs: &[&Tensor; 5],
) -> Result<Tensor> {
    let x = bufs[0];
    let gpu = x.gpu();
    let out = Tensor::empty(gpu, &[rows, 2])?;
    let cooperative = row_len >= COOPERATIVE_ROW_LEN;
    let (wg, workgroups) = if cooperative {
        (ROW_WG, Workgroups::Linear(rows as u32))
    } else {
        (WG, workgroups_for(rows, WG))
    };
    let mut consts = layout.constants();
    consts.extend([
        ("WG", wg as f64),
        ("MODE", mode as f64),
        ("COOPERATIVE", if cooperative { 1.0 } else { 0.0 }),
    ]);
    let p = layout.params(rows, row_len);
    // Rows of whole vec4s (every row length here is a multiple of S).
    let vec4 = cooperative && layout.spatial % 4 == 0;
    gpu.launch(&Launch {
        kernel: &KERNEL,
        entry: if vec4 {
            "row_reduce_vec4"
        } else {
            "row_reduce"
        },
        constants: &consts,
        params: bytemuck::bytes_of(&p),
        args: &[
            Arg::write(out.storage()),
            Arg::read(bufs[0].storage()),
            Arg::read(bufs[1].storage()),
            Arg::read(bufs[2].storage()),
            Arg::read(bufs[3].storage()),
            Arg::read(bufs[4].storage()),
        ],
        workgroups,
    })?;
    Ok(out)
}

fn backward(
    layout: &Layout,
    x: &Tensor,
    weight: Option<&Tensor>,
    bias: Option<&Tensor>,
    stats: &Tensor,
    g: &Tensor,
    inputs: &[Tensor],
) -> Result<Vec<Option<Tensor>>> {
    let gpu = x.gpu();
    let l = layout;
    let (w, b) = (weight.unwrap_or(x), bias.unwrap_or(x));
    let sums = row_reduce(l, 1, l.batch * l.channels, l.spatial, &[x, g, stats, w, b])?;
    let mut consts = l.constants();
    consts.push(("WG", WG as f64));
    let p = l.params(0, 0);
    let mut grads = Vec::with_capacity(inputs.len());
    if x.requires_grad() {
        let coeffs = Tensor::empty(gpu, &[l.batch * l.groups, 2])?;
        gpu.launch(&Launch {
            kernel: &KERNEL,
            entry: "group_coeffs",
            constants: &consts,
            params: bytemuck::bytes_of(&p),
            args: &[
                Arg::write(coeffs.storage()),
                Arg::read(sums.storage()),
                Arg::read(weight.unwrap_or(x).storage()),
            ],
            workgroups: workgroups_for(l.batch * l.groups, WG),
        })?;
        let dx = Tensor::empty(gpu, x.shape())?;
        let mut c = consts.clone();
        c.push(("ITEMS", ITEMS as f64));
        let rows = l.row_grid(gpu);
        gpu.launch(&Launch {
            kernel: &KERNEL,
            entry: if rows.is_some() {
                "input_grad_rows"
            } else {
                "input_grad"
            },
            constants: &c,
            params: bytemuck::bytes_of(&p),
            args: &[
                Arg::write(dx.storage()),
                Arg::read(x.storage()),
                Arg::read(g.storage()),
                Arg::read(stats.storage()),
                Arg::read(w.storage()),
                Arg::read(coeffs.storage()),
                Arg::read(b.storage()),
            ],
            workgroups: rows.unwrap_or_else(|| workgroups_for(x.numel(), WG * ITEMS)),
        })?;
        grads.push(Some(dx));
    } else {
        grads.push(None);
    }
    // inputs[1], inputs[2]: weight (Σ g·x̂) and bias (Σ g), WHICH 0 and 1.
    for (which, input) in inputs.iter().enumerate().skip(1) {
        if !input.requires_grad() {
            grads.push(None);
            continue;
        }
        let out = Tensor::empty(gpu, &[l.channels])?;
        let mut c = consts.clone();
        c.push(("WHICH", (which - 1) as f64));
        gpu.launch(&Launch {
            kernel: &KERNEL,
            entry: "param_grad",
            constants: &c,
            params: bytemuck::bytes_of(&p),
            args: &[Arg::write(out.storage()), Arg::read(sums.storage())],
            workgroups: workgroups_for(l.channels, WG),
        })?;
        grads.push(Some(out));
    }
    Ok(grads)
}

/// The params structs of this file and the kernel modules they mirror (checked against
/// the WGSL by `gpu::params_layout`).
#[cfg(test)]
pub(crate) fn params_mirrors() -> Vec<crate::gpu::params_layout::Mirror> {
    vec![crate::gpu::params_layout::mirror!(
        KERNEL,
        NormParams {
            rows,
            row_len,
            n,
            batch,
            groups,
            eps,
            inv_group,
            pad0
        }
    )]
}
