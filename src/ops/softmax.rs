//! Softmax over the last axis (shaders/softmax.wgsl), differentiable: the attention
//! logits' softmax where attention runs as matmuls (CPU adapters, [`super::attention`]).
//! One invocation per row; rows of a length that is a multiple of 4 run as vec4s.
use bytemuck::{Pod, Zeroable};

use crate::gpu::{workgroups_for, Arg, Kernel, Launch};
use crate::tensor::Tensor;
use crate::{Error, Result};

pub static KERNEL: Kernel = Kernel {
    family: "softmax",
    source: include_str!("../../shaders/softmax.wgsl"),
};

const WG: usize = 64;

/// Mirrors `SoftmaxParams` in the WGSL.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct SoftmaxParams {
    rows: u32,
    n: u32,
    pad0: u32,
    pad1: u32,
}

/// (rows, row length) of `x` viewed as [rows, last axis], validated.
fn rows_of(x: &Tensor) -> Result<SoftmaxParams> {
    let n = x.shape().last().copied().unwrap_or(0);
    if x.rank() == 0 || n == 0 {
        return Err(Error::shape(format!(
            "softmax needs a non-empty last axis, got {:?}",
            x.shape()
        )));
    }
    let rows = x.numel() / n;
    match (u32::try_from(rows), u32::try_from(n)) {
        (Ok(rows), Ok(n)) if u32::try_from(x.numel()).is_ok() => Ok(SoftmaxParams {
            rows,
            n,
            pad0: 0,
            pad1: 0,
        }),
        _ => Err(Error::shape(format!(
            "softmax: {:?} is too large",
            x.shape()
        ))),
    }
}

/// `entry`, or its `_vec4` twin where the rows are whole vec4s.
fn entry(p: &SoftmaxParams, scalar: &'static str, vec4: &'static str) -> &'static str {
    if p.n.is_multiple_of(4) {
        vec4
    } else {
        scalar
    }
}

/// `softmax(x)` along the last axis, like `torch.softmax(x, -1)`.
pub fn softmax(x: &Tensor) -> Result<Tensor> {
    let p = rows_of(x)?;
    let gpu = x.gpu();
    let y = Tensor::empty(gpu, x.shape())?;
    gpu.launch(&Launch {
        kernel: &KERNEL,
        entry: entry(&p, "softmax_forward", "softmax_forward_vec4"),
        constants: &[("WG", WG as f64)],
        params: bytemuck::bytes_of(&p),
        args: &[Arg::write(y.storage()), Arg::read(x.storage())],
        workgroups: workgroups_for(p.rows as usize, WG),
    })?;
    // The backward needs only the output.
    Ok(Tensor::from_op(y, "softmax", &[x], move |_, y, g| {
        let dx = Tensor::empty(y.gpu(), y.shape())?;
        y.gpu().launch(&Launch {
            kernel: &KERNEL,
            entry: entry(&p, "softmax_backward", "softmax_backward_vec4"),
            constants: &[("WG", WG as f64)],
            params: bytemuck::bytes_of(&p),
            args: &[
                Arg::write(dx.storage()),
                Arg::read(y.storage()),
                Arg::read(g.storage()),
            ],
            workgroups: workgroups_for(p.rows as usize, WG),
        })?;
        Ok(vec![Some(dx)])
    }))
}

/// The params structs of this file and the kernel modules they mirror (checked against
/// the WGSL by `gpu::params_layout`).
#[cfg(test)]
pub(crate) fn params_mirrors() -> Vec<crate::gpu::params_layout::Mirror> {
    vec![crate::gpu::params_layout::mirror!(
        KERNEL,
        SoftmaxParams {
            rows,
            n,
            pad0,
            pad1
        }
    )]
}
