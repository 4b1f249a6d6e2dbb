//! Reductions (shaders/reduce.wgsl): sum and mean over axes or over everything, and the
//! broadcast-undoing `sum_to_shape` used by every broadcasting backward (its axes from
//! [`super::broadcast`]).
use bytemuck::{Pod, Zeroable};

use crate::gpu::{workgroups_for, Arg, Kernel, Launch};
use crate::tensor::Tensor;
use crate::{Error, Result};

pub static KERNEL: Kernel = Kernel {
    family: "reduce",
    source: include_str!("../../shaders/reduce.wgsl"),
};

const WG: usize = 256;
/// Elements one invocation sums per pass when a reduction needs several passes.
const CHUNK: usize = 64;
/// With at least this many independent outputs a single pass is parallel enough.
const PARALLEL_ENOUGH: usize = 4096;

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ReduceParams {
    outer: u32,
    reduced: u32,
    inner: u32,
    chunks: u32,
    chunk_len: u32,
    scale: f32,
    pad0: u32,
    pad1: u32,
}

fn sum_mid_pass(
    src: &Tensor,
    outer: usize,
    reduced: usize,
    inner: usize,
    chunk_len: usize,
    scale: f32,
) -> Result<Tensor> {
    let chunks = reduced.div_ceil(chunk_len);
    let n = outer * chunks * inner;
    let out = Tensor::empty(src.gpu(), &[n])?;
    let p = ReduceParams {
        outer: outer as u32,
        reduced: reduced as u32,
        inner: inner as u32,
        chunks: chunks as u32,
        chunk_len: chunk_len as u32,
        scale,
        pad0: 0,
        pad1: 0,
    };
    src.gpu().launch(&Launch {
        kernel: &KERNEL,
        entry: "sum_mid",
        constants: &[("WG", WG as f64)],
        params: bytemuck::bytes_of(&p),
        args: &[Arg::write(out.storage()), Arg::read(src.storage())],
        workgroups: workgroups_for(n, WG),
    })?;
    Ok(out)
}

fn normalize_axes(x: &Tensor, axes: &[usize]) -> Result<Vec<bool>> {
    let mut reduced = vec![false; x.rank()];
    for &a in axes {
        if a >= x.rank() {
            return Err(Error::shape(format!(
                "reduction axis {a} out of range for shape {:?}",
                x.shape()
            )));
        }
        reduced[a] = true;
    }
    Ok(reduced)
}

/// `scale * Σ` over the flagged axes, keepdim shape, no node.
fn sum_raw(x: &Tensor, reduced: &[bool], scale: f32) -> Result<Tensor> {
    let keep_shape: Vec<usize> = x
        .shape()
        .iter()
        .zip(reduced)
        .map(|(&d, &r)| if r { 1 } else { d })
        .collect();
    if x.numel() == 0 {
        return Tensor::zeros(x.gpu(), &keep_shape);
    }
    // Merge neighbouring axes of the same kind; size-1 axes do not matter.
    let mut groups: Vec<(usize, bool)> = Vec::new();
    for (&d, &r) in x.shape().iter().zip(reduced) {
        if d == 1 {
            continue;
        }
        match groups.last_mut() {
            Some((size, kind)) if *kind == r => *size *= d,
            _ => groups.push((d, r)),
        }
    }
    let mut cur = x.clone();
    let mut applied_scale = false;
    while let Some(j) = groups.iter().rposition(|g| g.1) {
        let outer: usize = groups[..j].iter().map(|g| g.0).product();
        let inner: usize = groups[j + 1..].iter().map(|g| g.0).product();
        let mut len = groups[j].0;
        let last_group = !groups[..j].iter().any(|g| g.1);
        while len > 1 {
            let chunk = if outer * inner >= PARALLEL_ENOUGH || len <= CHUNK {
                len
            } else {
                CHUNK
            };
            let final_pass = last_group && chunk == len;
            let s = if final_pass { scale } else { 1.0 };
            applied_scale |= final_pass;
            cur = sum_mid_pass(&cur, outer, len, inner, chunk, s)?;
            len = len.div_ceil(chunk);
        }
        groups.remove(j);
    }
    if !applied_scale {
        cur = super::elementwise::unary_raw(super::elementwise::Unary::MulScalar(scale), &cur)?;
    }
    Ok(cur.view_as(&keep_shape))
}

fn reduce(x: &Tensor, axes: &[usize], keepdim: bool, mean: bool) -> Result<Tensor> {
    let reduced = normalize_axes(x, axes)?;
    let count: usize = x
        .shape()
        .iter()
        .zip(&reduced)
        .filter(|(_, &r)| r)
        .map(|(&d, _)| d)
        .product();
    let scale = if mean { 1.0 / count.max(1) as f32 } else { 1.0 };
    let out = sum_raw(x, &reduced, scale)?;
    let out_shape: Vec<usize> = if keepdim {
        out.shape().to_vec()
    } else {
        x.shape()
            .iter()
            .zip(&reduced)
            .filter(|(_, &r)| !r)
            .map(|(&d, _)| d)
            .collect()
    };
    let out = out.view_as(&out_shape);
    let name = if mean { "mean" } else { "sum" };
    Ok(Tensor::from_op(out, name, &[x], move |inputs, _, g| {
        let x = &inputs[0];
        let keep: Vec<usize> = x
            .shape()
            .iter()
            .zip(&reduced)
            .map(|(&d, &r)| if r { 1 } else { d })
            .collect();
        let g = if mean {
            super::elementwise::mul_scalar(g, scale)?
        } else {
            g.clone()
        };
        Ok(vec![Some(super::shape::expand(
            &g.view_as(&keep),
            x.shape(),
        )?)])
    }))
}

/// Sum over `axes` (any subset, any order); `keepdim` keeps them as size 1.
pub fn sum(x: &Tensor, axes: &[usize], keepdim: bool) -> Result<Tensor> {
    reduce(x, axes, keepdim, false)
}
/// Mean over `axes`.
pub fn mean(x: &Tensor, axes: &[usize], keepdim: bool) -> Result<Tensor> {
    reduce(x, axes, keepdim, true)
}
/// Sum of all elements, shape `[]`.
pub fn sum_all(x: &Tensor) -> Result<Tensor> {
    let axes: Vec<usize> = (0..x.rank()).collect();
    reduce(x, &axes, false, false)
}
/// Mean of all elements, shape `[]`.
pub fn mean_all(x: &Tensor) -> Result<Tensor> {
    let axes: Vec<usize> = (0..x.rank()).collect();
    reduce(x, &axes, false, true)
}

/// Sum `g` over the axes along which a tensor of `shape` was broadcast to `g.shape()`
/// (numpy rules), giving a tensor of exactly `shape`. Differentiable.
pub fn sum_to_shape(g: &Tensor, shape: &[usize]) -> Result<Tensor> {
    if g.shape() == shape {
        return Ok(g.clone());
    }
    let axes = super::broadcast::broadcast_axes(g.shape(), shape)?;
    let s = sum(g, &axes, true)?;
    super::shape::reshape(&s, shape)
}

/// The params structs of this file and the kernel modules they mirror (checked against
/// the WGSL by `gpu::params_layout`).
#[cfg(test)]
pub(crate) fn params_mirrors() -> Vec<crate::gpu::params_layout::Mirror> {
    vec![crate::gpu::params_layout::mirror!(
        KERNEL,
        ReduceParams {
            outer,
            reduced,
            inner,
            chunks,
            chunk_len,
            scale,
            pad0,
            pad1
        }
    )]
}
