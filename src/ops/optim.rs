//! Optimizer kernels (shaders/optim.wgsl): partial sums of squares and the clip scale of
//! the global gradient norm, the fused AdamW update, the EMA update and a buffer copy.
//! The state machines around them (`nn::optim::AdamW`, `nn::ema::Ema`) live in `nn`.
//! Every launcher works in place on tensors the caller owns and allocates nothing.
use bytemuck::{Pod, Zeroable};

use crate::gpu::{workgroups_for, Arg, Kernel, Launch, Workgroups};
use crate::tensor::Tensor;
use crate::{Error, Result};

pub static KERNEL: Kernel = Kernel {
    family: "optim",
    source: include_str!("../../shaders/optim.wgsl"),
};

const WG: usize = 256;
const ITEMS: usize = 4;
/// Gradient elements summed by one invocation of `sumsq_partial` (one partial each).
pub const NORM_CHUNK: usize = 256;

/// Mirrors `OptimParams` in the WGSL.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable, Default)]
struct OptimParams {
    n: u32,
    chunk: u32,
    out_offset: u32,
    pad0: u32,
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    decay_factor: f32,
    step_size: f32,
    bias_correction2_sqrt: f32,
    value: f32,
}

fn count(n: usize, what: &str) -> Result<u32> {
    u32::try_from(n).map_err(|_| Error::shape(format!("{what}: {n} elements is too many")))
}

fn same_len(a: &Tensor, b: &Tensor, what: &str) -> Result<()> {
    if a.numel() != b.numel() {
        return Err(Error::shape(format!(
            "{what}: shapes {:?} and {:?} differ in size",
            a.shape(),
            b.shape()
        )));
    }
    Ok(())
}

/// Partials a gradient of `n` elements takes in the norm buffer.
pub fn norm_partials(n: usize) -> usize {
    n.div_ceil(NORM_CHUNK)
}

/// `partials[offset + t] = Σ grad[t*CHUNK .. (t+1)*CHUNK]²` for `t < norm_partials(n)`.
pub fn sumsq_partial(partials: &Tensor, offset: usize, grad: &Tensor) -> Result<()> {
    let slots = norm_partials(grad.numel());
    if slots == 0 {
        return Ok(());
    }
    if offset + slots > partials.numel() {
        return Err(Error::shape(format!(
            "sumsq_partial: slots {offset}..{} outside a partials buffer of {}",
            offset + slots,
            partials.numel()
        )));
    }
    let p = OptimParams {
        n: count(grad.numel(), "sumsq_partial")?,
        chunk: NORM_CHUNK as u32,
        out_offset: offset as u32,
        ..Default::default()
    };
    grad.gpu().launch(&Launch {
        kernel: &KERNEL,
        entry: if vec4(grad) {
            "sumsq_partial_vec4"
        } else {
            "sumsq_partial"
        },
        constants: &[("WG", WG as f64)],
        params: bytemuck::bytes_of(&p),
        args: &[Arg::write(partials.storage()), Arg::read(grad.storage())],
        workgroups: workgroups_for(slots, WG),
    })
}

/// `partials[offset .. offset + slots] = 0`.
pub fn zero_partials(partials: &Tensor, offset: usize, slots: usize) -> Result<()> {
    if slots == 0 {
        return Ok(());
    }
    if offset + slots > partials.numel() {
        return Err(Error::shape(format!(
            "zero_partials: slots {offset}..{} outside a partials buffer of {}",
            offset + slots,
            partials.numel()
        )));
    }
    let p = OptimParams {
        n: slots as u32,
        out_offset: offset as u32,
        ..Default::default()
    };
    partials.gpu().launch(&Launch {
        kernel: &KERNEL,
        entry: "zero_partials",
        constants: &[("WG", WG as f64)],
        params: bytemuck::bytes_of(&p),
        args: &[Arg::write(partials.storage())],
        workgroups: workgroups_for(slots, WG),
    })
}

/// `norm_out = [sqrt(Σ partials), clip scale]` where the scale is
/// `min(1, max_norm / (norm + 1e-6))` (torch.nn.utils.clip_grad_norm_), or 1 for `None`.
pub fn clip_scale(norm_out: &Tensor, partials: &Tensor, max_norm: Option<f32>) -> Result<()> {
    if norm_out.numel() < 2 {
        return Err(Error::shape(format!(
            "clip_scale: the norm buffer needs 2 elements, has {}",
            norm_out.numel()
        )));
    }
    let p = OptimParams {
        n: count(partials.numel(), "clip_scale")?,
        chunk: u32::from(max_norm.is_some()),
        value: max_norm.unwrap_or(0.0),
        ..Default::default()
    };
    partials.gpu().launch(&Launch {
        kernel: &KERNEL,
        entry: "clip_scale",
        constants: &[("WG", WG as f64)],
        params: bytemuck::bytes_of(&p),
        args: &[
            Arg::write(norm_out.storage()),
            Arg::read(partials.storage()),
        ],
        workgroups: Workgroups::Linear(1),
    })
}

/// Hyper-parameters of one AdamW update, bias corrections already folded in.
#[derive(Clone, Copy, Debug)]
pub struct AdamWStep {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    pub weight_decay: f32,
    /// The parameter's step count after this update (1 for the first).
    pub step: u64,
}

/// One fused AdamW update of `param` in place (PyTorch semantics), its gradient first
/// multiplied by `clip[1]` (the scale written by [`clip_scale`]).
pub fn adamw_update(
    param: &Tensor,
    exp_avg: &Tensor,
    exp_avg_sq: &Tensor,
    grad: &Tensor,
    clip: &Tensor,
    h: &AdamWStep,
) -> Result<()> {
    same_len(param, exp_avg, "adamw exp_avg")?;
    same_len(param, exp_avg_sq, "adamw exp_avg_sq")?;
    same_len(param, grad, "adamw grad")?;
    if param.numel() == 0 {
        return Ok(());
    }
    if h.step == 0 {
        return Err(Error::config("adamw_update: step counts start at 1"));
    }
    // Bias corrections in f64, as PyTorch computes them on the host for CPU step counts.
    let t = h.step.min(i32::MAX as u64) as i32;
    let bc1 = 1.0 - f64::from(h.beta1).powi(t);
    let bc2 = 1.0 - f64::from(h.beta2).powi(t);
    let v4 = vec4(param);
    let p = OptimParams {
        n: count(param.numel() / if v4 { 4 } else { 1 }, "adamw")?,
        lr: h.lr,
        beta1: h.beta1,
        beta2: h.beta2,
        eps: h.eps,
        decay_factor: (1.0 - f64::from(h.lr) * f64::from(h.weight_decay)) as f32,
        step_size: (f64::from(h.lr) / bc1) as f32,
        bias_correction2_sqrt: bc2.sqrt() as f32,
        ..Default::default()
    };
    param.gpu().launch(&Launch {
        kernel: &KERNEL,
        entry: if v4 { "adamw_vec4" } else { "adamw" },
        constants: &[("WG", WG as f64), ("ITEMS", ITEMS as f64)],
        params: bytemuck::bytes_of(&p),
        args: &[
            Arg::write(param.storage()),
            Arg::write(exp_avg.storage()),
            Arg::write(exp_avg_sq.storage()),
            Arg::read(grad.storage()),
            Arg::read(clip.storage()),
        ],
        workgroups: workgroups_for(p.n as usize, WG * ITEMS),
    })
}

/// `shadow = shadow + (1 - decay) * (value - shadow)` in place.
pub fn ema_update(shadow: &Tensor, value: &Tensor, decay: f32) -> Result<()> {
    same_len(shadow, value, "ema")?;
    if shadow.numel() == 0 {
        return Ok(());
    }
    let p = OptimParams {
        value: decay,
        ..Default::default()
    };
    run_pair(["ema", "ema_vec4"], p, shadow, value)
}

/// `dst = src` elementwise, in place (no new buffer).
pub fn copy_into(dst: &Tensor, src: &Tensor) -> Result<()> {
    same_len(dst, src, "copy")?;
    if dst.numel() == 0 {
        return Ok(());
    }
    run_pair(["copy", "copy_vec4"], OptimParams::default(), dst, src)
}

/// An elementwise dst/src kernel: its scalar entry, or its vec4 entry when the length is a
/// multiple of 4 (`p.n` is set here, in elements or vec4s).
fn run_pair(
    entries: [&'static str; 2],
    mut p: OptimParams,
    dst: &Tensor,
    src: &Tensor,
) -> Result<()> {
    let v4 = vec4(dst);
    p.n = count(dst.numel() / if v4 { 4 } else { 1 }, entries[0])?;
    dst.gpu().launch(&Launch {
        kernel: &KERNEL,
        entry: entries[usize::from(v4)],
        constants: &[("WG", WG as f64), ("ITEMS", ITEMS as f64)],
        params: bytemuck::bytes_of(&p),
        args: &[Arg::write(dst.storage()), Arg::read(src.storage())],
        workgroups: workgroups_for(p.n as usize, WG * ITEMS),
    })
}

/// Whether a tensor (and the others of the same length its kernel binds) is read as whole
/// vec4s: its length a multiple of 4.
fn vec4(t: &Tensor) -> bool {
    t.numel() % 4 == 0
}

/// The params structs of this file and the kernel modules they mirror (checked against
/// the WGSL by `gpu::params_layout`).
#[cfg(test)]
pub(crate) fn params_mirrors() -> Vec<crate::gpu::params_layout::Mirror> {
    vec![crate::gpu::params_layout::mirror!(
        KERNEL,
        OptimParams {
            n,
            chunk,
            out_offset,
            pad0,
            lr,
            beta1,
            beta2,
            eps,
            decay_factor,
            step_size,
            bias_correction2_sqrt,
            value
        }
    )]
}
