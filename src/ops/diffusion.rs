//! The diffusion U-Net's own kernels (shaders/diffusion.wgsl): the sinusoidal timestep
//! embedding and dropout.
//!
//! Dropout is `x ⊙ m` with a mask `m = (u >= p) / (1 - p)` built on the GPU from a Philox
//! uniform tensor keyed by `(seed, offset)` ([`crate::ops::random`]), so the same pass
//! redraws the same mask and the product's autograd is dropout's backward (`g ⊙ m`).
use bytemuck::{Pod, Zeroable};

use crate::gpu::{workgroups_for, Arg, Kernel, Launch};
use crate::ops::random;
use crate::tensor::Tensor;
use crate::{Error, Result};

pub static KERNEL: Kernel = Kernel {
    family: "diffusion",
    source: include_str!("../../shaders/diffusion.wgsl"),
};

const WG: usize = 64;

/// The longest period of the embedding's frequencies (DDPM / guided-diffusion's 10 000).
pub const MAX_PERIOD: f32 = 10_000.0;

/// Mirrors `DiffusionParams` in the WGSL.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct DiffusionParams {
    rows: u32,
    half: u32,
    a: f32,
    b: f32,
}

/// `t [B]` (timesteps as f32) → `[B, dim]`: `[cos(t f_i) | sin(t f_i)]` with
/// `f_i = MAX_PERIOD^(-i / (dim/2))`, `i < dim/2`. Not differentiable (no learned input).
pub fn timestep_embedding(t: &Tensor, dim: usize) -> Result<Tensor> {
    if t.rank() != 1 || t.numel() == 0 {
        return Err(Error::shape(format!(
            "timestep_embedding needs timesteps [B], got {:?}",
            t.shape()
        )));
    }
    if dim < 2 || dim % 2 != 0 {
        return Err(Error::shape(format!(
            "timestep_embedding: width {dim} must be even and at least 2"
        )));
    }
    let rows = t.numel();
    let out = Tensor::empty(t.gpu(), &[rows, dim])?;
    let p = DiffusionParams {
        rows: u32::try_from(rows).map_err(|_| Error::shape("timestep_embedding: too many rows"))?,
        half: (dim / 2) as u32,
        a: MAX_PERIOD.ln(),
        b: 0.0,
    };
    t.gpu().launch(&Launch {
        kernel: &KERNEL,
        entry: "timestep_embedding",
        constants: &[("WG", WG as f64)],
        params: bytemuck::bytes_of(&p),
        args: &[Arg::read(t.storage()), Arg::write(out.storage())],
        workgroups: workgroups_for(out.numel(), WG),
    })?;
    Ok(out)
}

/// CPU reference of [`timestep_embedding`] (in f64).
pub fn timestep_embedding_cpu(t: &[f32], dim: usize) -> Vec<f32> {
    let half = dim / 2;
    let mut out = Vec::with_capacity(t.len() * dim);
    for &tb in t {
        let f = |i: usize| (-(MAX_PERIOD as f64).ln() * i as f64 / half as f64).exp();
        out.extend((0..half).map(|i| (tb as f64 * f(i)).cos() as f32));
        out.extend((0..half).map(|i| (tb as f64 * f(i)).sin() as f32));
    }
    out
}

/// The mask `(u >= p) / (1 - p)` of a uniform tensor `u` (no graph).
pub fn dropout_mask(u: &Tensor, p: f32) -> Result<Tensor> {
    if !(0.0..1.0).contains(&p) {
        return Err(Error::input(format!(
            "dropout probability {p} must be in [0, 1)"
        )));
    }
    let out = Tensor::empty(u.gpu(), u.shape())?;
    if out.numel() == 0 {
        return Ok(out);
    }
    let params = DiffusionParams {
        rows: u32::try_from(u.numel()).map_err(|_| Error::shape("dropout: too many elements"))?,
        half: 0,
        a: p,
        b: 1.0 / (1.0 - p),
    };
    u.gpu().launch(&Launch {
        kernel: &KERNEL,
        entry: "dropout_mask",
        constants: &[("WG", WG as f64)],
        params: bytemuck::bytes_of(&params),
        args: &[Arg::read(u.storage()), Arg::write(out.storage())],
        workgroups: workgroups_for(out.numel(), WG),
    })?;
    Ok(out)
}

/// CPU reference of the mask [`dropout`] multiplies by for `(seed, offset)`.
pub fn dropout_mask_cpu(n: usize, p: f32, seed: u64, offset: u64) -> Vec<f32> {
    let keep = 1.0 / (1.0 - p);
    random::uniform_cpu(n, seed, offset)
        .into_iter()
        .map(|u| if u >= p { keep } else { 0.0 })
        .collect()
}

/// Dropout with probability `p`, its mask keyed by `(seed, offset)`; differentiable in `x`.
/// `p = 0` returns `x` itself.
pub fn dropout(x: &Tensor, p: f32, seed: u64, offset: u64) -> Result<Tensor> {
    if p == 0.0 {
        return Ok(x.clone());
    }
    let u = random::uniform(x.gpu(), x.shape(), seed, offset)?;
    let mask = dropout_mask(&u, p)?;
    x.mul(&mask)
}

/// The params structs of this file and the kernel modules they mirror (checked against
/// the WGSL by `gpu::params_layout`).
#[cfg(test)]
pub(crate) fn params_mirrors() -> Vec<crate::gpu::params_layout::Mirror> {
    vec![crate::gpu::params_layout::mirror!(
        KERNEL,
        DiffusionParams { rows, half, a, b }
    )]
}
