//! Nearest x2 upsampling of [batch, channels, x, y, z] volumes (shaders/upsample.wgsl),
//! differentiable: the backward sums each coarse cell's 8 children.
use bytemuck::{Pod, Zeroable};

use crate::gpu::{workgroups_for, Arg, Kernel, Launch};
use crate::tensor::Tensor;
use crate::{Error, Result};

pub static KERNEL: Kernel = Kernel {
    family: "upsample",
    source: include_str!("../../shaders/upsample.wgsl"),
};

const WG: usize = 64;

/// Mirrors `UpsampleParams` in the WGSL.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct UpsampleParams {
    planes: u32,
    in_x: u32,
    in_y: u32,
    in_z: u32,
}

/// `src` -> `dst` through `entry`; `coarse` is the coarse shape [B, C, X, Y, Z].
fn run(entry: &'static str, src: &Tensor, dst: &Tensor, coarse: &[usize]) -> Result<()> {
    let p = UpsampleParams {
        planes: (coarse[0] * coarse[1]) as u32,
        in_x: coarse[2] as u32,
        in_y: coarse[3] as u32,
        in_z: coarse[4] as u32,
    };
    // one invocation per coarse element, both ways, or per 4 or 2 coarse z where the
    // coarse z extent allows (the `_quads` / `_pairs` entries: vec4 / vec2 loads and stores)
    let n: usize = coarse.iter().product();
    let (entry, invocations) = match (coarse[4] % 4, entry) {
        (0, "upsample2_forward") => ("upsample2_forward_quads", n / 4),
        (0, "upsample2_backward") => ("upsample2_backward_quads", n / 4),
        (2, "upsample2_forward") => ("upsample2_forward_pairs", n / 2),
        (2, "upsample2_backward") => ("upsample2_backward_pairs", n / 2),
        _ => (entry, n),
    };
    src.gpu().launch(&Launch {
        kernel: &KERNEL,
        entry,
        constants: &[("WG", WG as f64)],
        params: bytemuck::bytes_of(&p),
        args: &[Arg::read(src.storage()), Arg::write(dst.storage())],
        workgroups: workgroups_for(invocations, WG),
    })
}

/// Nearest-neighbour x2 upsampling of `x [B, C, X, Y, Z]` to `[B, C, 2X, 2Y, 2Z]`.
pub fn upsample_nearest2(x: &Tensor) -> Result<Tensor> {
    let s = x.shape().to_vec();
    if s.len() != 5 {
        return Err(Error::shape(format!(
            "upsample_nearest2 needs [batch, channels, x, y, z], got {s:?}"
        )));
    }
    let fine = [s[0], s[1], 2 * s[2], 2 * s[3], 2 * s[4]];
    let y = Tensor::empty(x.gpu(), &fine)?;
    if y.numel() > 0 {
        run("upsample2_forward", x, &y, &s)?;
    }
    Ok(Tensor::from_op(
        y,
        "upsample_nearest2",
        &[x],
        move |_, _, gy| Ok(vec![Some(upsample2_backward_raw(gy, &s)?)]),
    ))
}

/// The adjoint of [`upsample_nearest2`]: `gy [B, C, 2X, 2Y, 2Z]` summed over each coarse
/// cell's 8 children into `coarse` = `[B, C, X, Y, Z]`. No graph.
pub fn upsample2_backward_raw(gy: &Tensor, coarse: &[usize]) -> Result<Tensor> {
    let fine: Vec<usize> = coarse
        .iter()
        .enumerate()
        .map(|(i, &d)| if i < 2 { d } else { 2 * d })
        .collect();
    if coarse.len() != 5 || gy.shape() != fine {
        return Err(Error::shape(format!(
            "upsample2 backward: gradient {:?} is not the x2 upsampling of {coarse:?}",
            gy.shape()
        )));
    }
    let gx = Tensor::empty(gy.gpu(), coarse)?;
    if gx.numel() > 0 {
        run("upsample2_backward", gy, &gx, coarse)?;
    }
    Ok(gx)
}

/// The params structs of this file and the kernel modules they mirror (checked against
/// the WGSL by `gpu::params_layout`).
#[cfg(test)]
pub(crate) fn params_mirrors() -> Vec<crate::gpu::params_layout::Mirror> {
    vec![crate::gpu::params_layout::mirror!(
        KERNEL,
        UpsampleParams {
            planes,
            in_x,
            in_y,
            in_z
        }
    )]
}
