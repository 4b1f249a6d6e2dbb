//! Seeded random tensors on the GPU (shaders/random.wgsl): uniform and normal fills from a
//! Philox4x32-10 counter-based generator.
//!
//! Reproducibility contract: the value of element `i` is a function of `(seed, offset, i)`
//! alone. The 32-bit words are identical on every run and every adapter (integer
//! arithmetic only), so uniform values are bit-exact everywhere. Normal values use no
//! builtin `log`/`cos`/`sin` (whose precision the WGSL spec leaves loose: cos and sin only
//! to 2^-11 absolute): their own series from `+ - * /` and `sqrt`, mirrored on the CPU by
//! [`normal_cpu`], so adapters agree to the rounding of those operations (a few ulp at
//! most, bit for bit on lavapipe; `tests/ops_random.rs`).
//!
//! `offset` selects an independent stream for the same seed (the counter's high words), so
//! callers draw successive noise tensors with `offset = 0, 1, 2, ...` (e.g. the diffusion
//! step) instead of re-deriving seeds.
use bytemuck::{Pod, Zeroable};

use crate::gpu::{workgroups_for, Arg, Gpu, Kernel, Launch};
use crate::tensor::Tensor;
use crate::{Error, Result};

pub static KERNEL: Kernel = Kernel {
    family: "random",
    source: include_str!("../../shaders/random.wgsl"),
};

const WG: usize = 64;
/// Each invocation computes one Philox block: four values.
const PER_BLOCK: usize = 4;

/// Mirrors `RandomParams` in the WGSL.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct RandomParams {
    n: u32,
    key_lo: u32,
    key_hi: u32,
    offset_lo: u32,
    offset_hi: u32,
    a: f32,
    b: f32,
    pad: u32,
}

fn fill(t: &Tensor, entry: &'static str, seed: u64, offset: u64, a: f32, b: f32) -> Result<()> {
    if t.numel() == 0 {
        return Ok(());
    }
    let n = u32::try_from(t.numel()).map_err(|_| {
        Error::shape(format!(
            "random {entry}: {} elements is more than one launch indexes",
            t.numel()
        ))
    })?;
    let p = RandomParams {
        n,
        key_lo: seed as u32,
        key_hi: (seed >> 32) as u32,
        offset_lo: offset as u32,
        offset_hi: (offset >> 32) as u32,
        a,
        b,
        pad: 0,
    };
    t.gpu().launch(&Launch {
        kernel: &KERNEL,
        entry,
        constants: &[("WG", WG as f64)],
        params: bytemuck::bytes_of(&p),
        args: &[Arg::write(t.storage())],
        workgroups: workgroups_for(t.numel().div_ceil(PER_BLOCK), WG),
    })
}

/// Overwrite `t` with uniform values `lo + (hi - lo) * u`, `u` in `[0, 1)` on a 2^-24 grid.
pub fn fill_uniform(t: &Tensor, seed: u64, offset: u64, lo: f32, hi: f32) -> Result<()> {
    fill(t, "uniform_fill", seed, offset, lo, hi)
}

/// Overwrite `t` with normal values `mean + std * z` (Box–Muller; `z` is always finite:
/// the radius's uniform lies in `(0, 1]`, so `|z| <= sqrt(-2 ln 2^-24) ≈ 5.77`).
pub fn fill_normal(t: &Tensor, seed: u64, offset: u64, mean: f32, std: f32) -> Result<()> {
    fill(t, "normal_fill", seed, offset, mean, std)
}

/// In place: uniform `[0, 1)`.
pub fn uniform_(t: &Tensor, seed: u64, offset: u64) -> Result<()> {
    fill_uniform(t, seed, offset, 0.0, 1.0)
}

/// In place: standard normal.
pub fn normal_(t: &Tensor, seed: u64, offset: u64) -> Result<()> {
    fill_normal(t, seed, offset, 0.0, 1.0)
}

/// A new tensor of uniform `[0, 1)` values.
pub fn uniform(gpu: &Gpu, shape: &[usize], seed: u64, offset: u64) -> Result<Tensor> {
    let t = Tensor::empty(gpu, shape)?;
    uniform_(&t, seed, offset)?;
    Ok(t)
}

/// A new tensor of standard normal values.
pub fn normal(gpu: &Gpu, shape: &[usize], seed: u64, offset: u64) -> Result<Tensor> {
    let t = Tensor::empty(gpu, shape)?;
    normal_(&t, seed, offset)?;
    Ok(t)
}

const M0: u32 = 0xD251_1F53;
const M1: u32 = 0xCD9E_8D57;
const W0: u32 = 0x9E37_79B9;
const W1: u32 = 0xBB67_AE85;

/// Philox4x32-10 of one 128-bit counter under a 64-bit key: the CPU twin of the shader's
/// generator (and its reference in tests).
pub fn philox4x32_10(counter: [u32; 4], key: [u32; 2]) -> [u32; 4] {
    let mut c = counter;
    let mut k = key;
    for _ in 0..10 {
        let p0 = u64::from(M0) * u64::from(c[0]);
        let p1 = u64::from(M1) * u64::from(c[2]);
        c = [
            (p1 >> 32) as u32 ^ c[1] ^ k[0],
            p1 as u32,
            (p0 >> 32) as u32 ^ c[3] ^ k[1],
            p0 as u32,
        ];
        k = [k[0].wrapping_add(W0), k[1].wrapping_add(W1)];
    }
    c
}

/// The four words of block `block` for `(seed, offset)`, as the shader computes them.
pub fn block_bits(seed: u64, offset: u64, block: u32) -> [u32; 4] {
    philox4x32_10(
        [block, offset as u32, (offset >> 32) as u32, 0],
        [seed as u32, (seed >> 32) as u32],
    )
}

fn to_unit(x: u32) -> f32 {
    (x >> 8) as f32 * (1.0 / 16_777_216.0)
}

fn to_unit_open0(x: u32) -> f32 {
    ((x >> 8) + 1) as f32 * (1.0 / 16_777_216.0)
}

/// CPU reference of [`uniform`]: bit-identical to the GPU.
pub fn uniform_cpu(n: usize, seed: u64, offset: u64) -> Vec<f32> {
    (0..n)
        .map(|i| to_unit(block_bits(seed, offset, (i / PER_BLOCK) as u32)[i % PER_BLOCK]))
        .collect()
}

/// The shader's `ln_unit`, operation for operation in f32: `ln u` for `0 < u <= 1` to about
/// 1 ulp without the platform's `log`.
pub fn ln_unit(u: f32) -> f32 {
    let bits = u.to_bits();
    let mut e = (bits >> 23) as i32 - 127;
    let mut m = f32::from_bits((bits & 0x007F_FFFF) | 0x3F80_0000);
    if m > std::f32::consts::SQRT_2 {
        m *= 0.5;
        e += 1;
    }
    let f = m - 1.0;
    let s = f / (2.0 + f);
    let s2 = s * s;
    let p = 0.666_666_7
        + s2 * (0.4
            + s2 * (0.285_714_3 + s2 * (0.222_222_22 + s2 * (0.181_818_19 + s2 * 0.153_846_16))));
    let ln_m = 2.0 * s + (s * s2) * p;
    let ef = e as f32;
    ef * 0.693_145_75 + (ef * 1.428_606_8e-6 + ln_m)
}

/// The shader's `sincos_pi`: `(sin(pi t), cos(pi t))` for `|t| <= 1`.
pub fn sincos_pi(t: f32) -> (f32, f32) {
    let q = (2.0 * t).round_ties_even();
    let r = t - 0.5 * q;
    let r2 = r * r;
    let s = r
        * (std::f32::consts::PI
            + r2 * (-5.167_712_7
                + r2 * (2.550_164
                    + r2 * (-0.599_264_5 + r2 * (0.082_145_885 + r2 * -0.007_370_431)))));
    let c = 1.0
        + r2 * (-4.934_802
            + r2 * (4.058_712
                + r2 * (-1.335_262_8
                    + r2 * (0.235_330_63 + r2 * (-0.025_806_89 + r2 * 0.001_929_574_3)))));
    match (q as i32) & 3 {
        0 => (s, c),
        1 => (c, -s),
        2 => (-s, -c),
        _ => (-c, s),
    }
}

/// CPU reference of [`normal`]: the shader's arithmetic in the same order, so it matches
/// the GPU bit for bit where the adapter rounds `+ - * / sqrt` like IEEE and does not fuse
/// multiply-adds, and to a few ulp where it does.
pub fn normal_cpu(n: usize, seed: u64, offset: u64) -> Vec<f32> {
    let mut out = Vec::with_capacity(n);
    for block in 0..n.div_ceil(PER_BLOCK) {
        let r = block_bits(seed, offset, block as u32);
        for pair in 0..2 {
            let radius = (-2.0 * ln_unit(to_unit_open0(r[2 * pair]))).sqrt();
            let (sin, cos) = sincos_pi(2.0 * to_unit(r[2 * pair + 1]) - 1.0);
            out.push(radius * cos);
            out.push(radius * sin);
        }
    }
    out.truncate(n);
    out
}

/// The params structs of this file and the kernel modules they mirror (checked against
/// the WGSL by `gpu::params_layout`).
#[cfg(test)]
pub(crate) fn params_mirrors() -> Vec<crate::gpu::params_layout::Mirror> {
    vec![crate::gpu::params_layout::mirror!(
        KERNEL,
        RandomParams {
            n,
            key_lo,
            key_hi,
            offset_lo,
            offset_hi,
            a,
            b,
            pad
        }
    )]
}

#[cfg(test)]
mod tests {
    use super::philox4x32_10;

    #[test]
    fn series_match_the_platform_functions() {
        let mut worst_ln = 0.0f64;
        for k in (1..=1u32 << 24)
            .step_by(997)
            .chain([1, 2, (1 << 24) - 1, 1 << 24])
        {
            let u = k as f32 / 16_777_216.0;
            let want = (u as f64).ln();
            let got = super::ln_unit(u) as f64;
            if want != 0.0 {
                worst_ln = worst_ln.max((got - want).abs() / want.abs());
            } else {
                assert_eq!(got, 0.0);
            }
        }
        assert!(worst_ln < 2.5e-7, "ln_unit relative error {worst_ln:e}");
        let mut worst_trig = 0.0f64;
        for k in -(1i32 << 23)..(1 << 23) {
            if k % 613 != 0 && k.abs() != 1 << 23 {
                continue;
            }
            let t = k as f32 / 8_388_608.0;
            let (s, c) = super::sincos_pi(t);
            let a = std::f64::consts::PI * t as f64;
            worst_trig = worst_trig
                .max((s as f64 - a.sin()).abs())
                .max((c as f64 - a.cos()).abs());
        }
        assert!(
            worst_trig < 2.5e-7,
            "sincos_pi absolute error {worst_trig:e}"
        );
    }

    #[test]
    fn philox_matches_random123_known_answers() {
        assert_eq!(
            philox4x32_10([0; 4], [0; 2]),
            [0x6627e8d5, 0xe169c58d, 0xbc57ac4c, 0x9b00dbd8]
        );
        assert_eq!(
            philox4x32_10([u32::MAX; 4], [u32::MAX; 2]),
            [0x408f276d, 0x41c83b0e, 0xa20bc7c6, 0x6d5451fd]
        );
        assert_eq!(
            philox4x32_10(
                [0x243f6a88, 0x85a308d3, 0x13198a2e, 0x03707344],
                [0xa4093822, 0x299f31d0]
            ),
            [0xd16cfe09, 0x94fdcceb, 0x5001e420, 0x24126ea1]
        );
    }
}
