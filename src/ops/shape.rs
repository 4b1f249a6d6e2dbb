//! Shape ops (shaders/shape.wgsl): reshape (free: shares the buffer), permute, expand
//! (broadcast_to), narrow (slice along an axis), concat; each with its backward. All data
//! movement is one strided `gather` or `scatter` kernel, on vec4s where the innermost dim
//! and every stride allow (the attention heads' permute 2.2x on lavapipe).
use bytemuck::{Pod, Zeroable};

use super::{contiguous_strides, MAX_RANK};
use crate::gpu::{workgroups_for, Arg, Kernel, Launch};
use crate::tensor::Tensor;
use crate::{Error, Result};

pub static KERNEL: Kernel = Kernel {
    family: "shape",
    source: include_str!("../../shaders/shape.wgsl"),
};

const WG: usize = 256;
const ITEMS: usize = 4;

/// Mirrors `ShapeParams` in the WGSL.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ShapeParams {
    n: u32,
    rank: u32,
    offset: u32,
    pad: u32,
    strides: [u32; MAX_RANK],
}

fn run(
    entry: &'static str,
    dst: &Tensor,
    src: &Tensor,
    shape: &[usize],
    strides: &[usize],
    offset: usize,
) -> Result<()> {
    let n: usize = shape.iter().product();
    if n == 0 {
        return Ok(());
    }
    let (mut dims, mut st) =
        super::collapse_dims(shape, &[contiguous_strides(shape), strides.to_vec()]);
    // Moved as vec4s where the innermost dim runs contiguously on both sides in whole vec4s
    // and every other stride and the offset are whole vec4s too: the same walk in vec4 units.
    let inner = dims.len().saturating_sub(1);
    let vec4 = !dims.is_empty()
        && dims[inner].is_multiple_of(4)
        && st[1][inner] == 1
        && offset.is_multiple_of(4)
        && st[1][..inner].iter().all(|s| s.is_multiple_of(4));
    let (entry, n, offset) = if vec4 {
        dims[inner] /= 4;
        for s in st[1][..inner].iter_mut() {
            *s /= 4;
        }
        let e = match entry {
            "gather" => "gather_vec4",
            "scatter" => "scatter_vec4",
            other => other,
        };
        (e, n / 4, offset / 4)
    } else {
        (entry, n, offset)
    };
    let p = ShapeParams {
        n: n as u32,
        rank: dims.len() as u32,
        offset: offset as u32,
        pad: 0,
        strides: super::pack_reversed(&st[1], entry)?,
    };
    let mut constants = vec![("WG", WG as f64), ("ITEMS", ITEMS as f64)];
    constants.extend(super::dim_constants(&dims));
    dst.gpu().launch(&Launch {
        kernel: &KERNEL,
        entry,
        constants: &constants,
        params: bytemuck::bytes_of(&p),
        args: &[Arg::write(dst.storage()), Arg::read(src.storage())],
        workgroups: workgroups_for(n, WG * ITEMS),
    })
}

/// New contiguous tensor of `out_shape` with `out[c] = x[offset + Σ c_d * strides[d]]`.
pub fn gather_raw(
    x: &Tensor,
    out_shape: &[usize],
    strides: &[usize],
    offset: usize,
) -> Result<Tensor> {
    let out = Tensor::empty(x.gpu(), out_shape)?;
    run("gather", &out, x, out_shape, strides, offset)?;
    Ok(out)
}

/// In place: `dst[offset + Σ c_d * strides[d]] = src[c]` for every index c of `src`.
pub fn scatter_into(dst: &Tensor, src: &Tensor, strides: &[usize], offset: usize) -> Result<()> {
    run("scatter", dst, src, src.shape(), strides, offset)
}

/// The same data under a new shape with as many elements; shares the buffer (no copy).
pub fn reshape(x: &Tensor, shape: &[usize]) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    if n != x.numel() {
        return Err(Error::shape(format!(
            "reshape of {:?} ({} elements) to {shape:?} ({n})",
            x.shape(),
            x.numel()
        )));
    }
    Ok(Tensor::from_op(
        x.view_as(shape),
        "reshape",
        &[x],
        |inputs, _, g| Ok(vec![Some(g.view_as(inputs[0].shape()))]),
    ))
}

/// `out.shape[d] = x.shape[perm[d]]`, like `torch.permute`.
pub fn permute(x: &Tensor, perm: &[usize]) -> Result<Tensor> {
    let rank = x.rank();
    let mut seen = vec![false; rank];
    if perm.len() != rank
        || perm
            .iter()
            .any(|&p| p >= rank || std::mem::replace(&mut seen[p], true))
    {
        return Err(Error::shape(format!(
            "permute: {perm:?} is not a permutation of the {rank} axes of {:?}",
            x.shape()
        )));
    }
    let xs = contiguous_strides(x.shape());
    let out_shape: Vec<usize> = perm.iter().map(|&p| x.shape()[p]).collect();
    let strides: Vec<usize> = perm.iter().map(|&p| xs[p]).collect();
    let out = gather_raw(x, &out_shape, &strides, 0)?;
    let mut inverse = vec![0; rank];
    for (d, &p) in perm.iter().enumerate() {
        inverse[p] = d;
    }
    Ok(Tensor::from_op(out, "permute", &[x], move |_, _, g| {
        Ok(vec![Some(permute(g, &inverse)?)])
    }))
}

/// Broadcast `x` to `shape` (numpy rules), materialized.
pub fn expand(x: &Tensor, shape: &[usize]) -> Result<Tensor> {
    let full = super::broadcast::broadcast_shapes(x.shape(), shape)?;
    if full != shape {
        return Err(Error::shape(format!(
            "expand: {:?} does not broadcast to {shape:?}",
            x.shape()
        )));
    }
    let strides = super::broadcast::broadcast_strides(x.shape(), shape);
    let out = gather_raw(x, shape, &strides, 0)?;
    Ok(Tensor::from_op(out, "expand", &[x], |inputs, _, g| {
        Ok(vec![Some(super::reduce::sum_to_shape(
            g,
            inputs[0].shape(),
        )?)])
    }))
}

/// Elements `start..start + len` along `axis` (like `torch.narrow`).
pub fn narrow(x: &Tensor, axis: usize, start: usize, len: usize) -> Result<Tensor> {
    if axis >= x.rank() || start + len > x.shape()[axis] {
        return Err(Error::shape(format!(
            "narrow: axis {axis}, {start}..{} out of range for {:?}",
            start + len,
            x.shape()
        )));
    }
    let xs = contiguous_strides(x.shape());
    let mut out_shape = x.shape().to_vec();
    out_shape[axis] = len;
    let out = gather_raw(x, &out_shape, &xs, start * xs[axis])?;
    Ok(Tensor::from_op(out, "narrow", &[x], move |inputs, _, g| {
        let gx = Tensor::zeros(g.gpu(), inputs[0].shape())?;
        let s = contiguous_strides(inputs[0].shape());
        scatter_into(&gx, g, &s, start * s[axis])?;
        Ok(vec![Some(gx)])
    }))
}

/// Concatenate along `axis`; all other dims must agree.
pub fn concat(xs: &[&Tensor], axis: usize) -> Result<Tensor> {
    let first = xs
        .first()
        .ok_or_else(|| Error::shape("concat of no tensors"))?;
    let rank = first.rank();
    if axis >= rank {
        return Err(Error::shape(format!(
            "concat: axis {axis} out of range for {:?}",
            first.shape()
        )));
    }
    let mut out_shape = first.shape().to_vec();
    out_shape[axis] = 0;
    for x in xs {
        let compatible =
            x.rank() == rank && (0..rank).all(|d| d == axis || x.shape()[d] == first.shape()[d]);
        if !compatible {
            return Err(Error::shape(format!(
                "concat along {axis}: {:?} vs {:?}",
                first.shape(),
                x.shape()
            )));
        }
        out_shape[axis] += x.shape()[axis];
    }
    let out = Tensor::empty(first.gpu(), &out_shape)?;
    let os = contiguous_strides(&out_shape);
    let mut starts = Vec::with_capacity(xs.len());
    let mut at = 0;
    for x in xs {
        scatter_into(&out, x, &os, at * os[axis])?;
        starts.push(at);
        at += x.shape()[axis];
    }
    Ok(Tensor::from_op(
        out,
        "concat",
        xs,
        move |inputs, output, g| {
            let gs = contiguous_strides(output.shape());
            inputs
                .iter()
                .zip(&starts)
                .map(|(x, &s)| {
                    if !x.requires_grad() {
                        return Ok(None);
                    }
                    let mut shape = output.shape().to_vec();
                    shape[axis] = x.shape()[axis];
                    Ok(Some(gather_raw(g, &shape, &gs, s * gs[axis])?))
                })
                .collect()
        },
    ))
}

/// The params structs of this file and the kernel modules they mirror (checked against
/// the WGSL by `gpu::params_layout`).
#[cfg(test)]
pub(crate) fn params_mirrors() -> Vec<crate::gpu::params_layout::Mirror> {
    vec![crate::gpu::params_layout::mirror!(
        KERNEL,
        ShapeParams {
            n,
            rank,
            offset,
            pad,
            strides
        }
    )]
}
