//! Every random stream qemesh draws from, in one place. A draw is Philox keyed by
//! `(seed, offset)`; these are the offsets (or key mixes) each user owns, so no two
//! draw the same numbers and a resumed or re-batched run redraws exactly what the
//! uninterrupted one drew. Changing a value changes every trained or sampled result
//! that used it: the determinism and exact-resume tests pin them.
//!
//! Within one training pass ([`crate::nn::Ctx::stream`]) offsets are
//! `step · Ctx::STREAMS + stream`, with `stream` below `Ctx::STREAMS` (2¹⁶):
//!
//! | stream | user |
//! |---|---|
//! | `0 .. DIFFUSION_TRAIN_NOISE` | the U-Net's dropout, one per residual block in construction order ([`unet_dropout`]) |
//! | [`VAE_POSTERIOR_NOISE`] | the VAE's reparameterisation ε (a VAE pass draws nothing else; it never shares a pass with the U-Net) |
//! | [`DIFFUSION_TRAIN_NOISE`] | ε of the diffusion loss |
//!
//! Outside a pass:
//! - sampling: sample j owns offsets `j · SAMPLE_STRIDE ..` (initial noise, then one
//!   per sampler step; [`crate::model::diffusion`]);
//! - the diffusion trainer's timesteps and null labels: the CPU Philox twin keyed by
//!   `seed ^ DIFFUSION_TIMESTEP_KEY` at the step.

/// The VAE posterior's ε in a training pass.
pub const VAE_POSTERIOR_NOISE: u64 = 1;
/// The diffusion loss's ε in a training pass.
pub const DIFFUSION_TRAIN_NOISE: u64 = 60_000;
/// Seed mix of the diffusion trainer's timestep and null-label draws ("time").
pub const DIFFUSION_TIMESTEP_KEY: u64 = 0x7469_6d65;
/// Philox offsets reserved per sample when sampling (initial noise + one per step).
pub const SAMPLE_STRIDE: u64 = 1 << 20;

/// The dropout stream of the U-Net's `block`-th residual block (construction order).
pub fn unet_dropout(block: u64) -> u64 {
    debug_assert!(block < DIFFUSION_TRAIN_NOISE);
    block
}
