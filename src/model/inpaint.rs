//! Masked sampling on the latent grid (RePaint, Lugmayr et al. 2022): the U-Net regenerates
//! the latent cells a [`LatentMask`] does not keep, while at every reverse step the kept
//! cells are replaced by the known latent noised to that step's level,
//! `√ᾱ x_known + √(1 − ᾱ) ε`. After the last step the kept cells are the known latent
//! itself, bit for bit. Resampling ([`Resample`]) jumps back `jump` levels by the forward
//! process after every `jump` steps and goes down again, `resample − 1` extra times per
//! block, so the regenerated cells can agree with the kept ones at the seam.
//!
//! Works with every [`Sampler`] (its plan's steps are the levels), with labels and
//! classifier-free guidance, and with x̂_0 clipping. Noise is keyed per sample id as in
//! [`crate::model::diffusion`]: the same seed gives the same result whatever the batch.
use crate::model::diffusion::{
    apply_step, check_sampler_inputs, clipped_eps, guided_forward, predicted_eps, sample_noise,
    ClipRange, Guidance, Sampler, Schedule, STREAM_STRIDE,
};
use crate::model::unet::Unet;
use crate::tensor::{no_grad, Tensor};
use crate::{Error, Result};

/// Which latent cells are kept (taken from the input) and which are regenerated, over the
/// `n³` latent grid in flat order ([x][y][z], z fastest, the grid's convention). Latent
/// cell (i, j, k) covers `[-1 + i·2/n, -1 + (i+1)·2/n]` on x, and so on: the normalised
/// frame of `prepare`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LatentMask {
    n: usize,
    keep: Vec<bool>,
}

/// An axis-aligned box in the normalised frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrameBox {
    pub lo: [f64; 3],
    pub hi: [f64; 3],
}

impl FrameBox {
    /// A box from `X0 Y0 Z0 X1 Y1 Z1`; an error when a side is inverted or empty, a value is
    /// not finite, or the box misses the frame [-1, 1]³.
    pub fn new(v: &[f64]) -> Result<FrameBox> {
        if v.len() != 6 || v.iter().any(|x| !x.is_finite()) {
            return Err(Error::input(format!(
                "a box is six finite numbers X0 Y0 Z0 X1 Y1 Z1, got {v:?}"
            )));
        }
        let b = FrameBox {
            lo: [v[0], v[1], v[2]],
            hi: [v[3], v[4], v[5]],
        };
        if (0..3).any(|a| b.lo[a] >= b.hi[a]) {
            return Err(Error::input(format!(
                "box {v:?}: each lower corner coordinate must be below the upper one"
            )));
        }
        if (0..3).any(|a| b.hi[a] <= -1.0 || b.lo[a] >= 1.0) {
            return Err(Error::input(format!(
                "box {v:?} lies outside the normalised frame [-1, 1]³ (the frame `prepare` \
                 uses: the whole shape's bounding box centred, its longest side 1.8)"
            )));
        }
        Ok(b)
    }
}

impl LatentMask {
    /// A mask from one flag per cell.
    pub fn new(n: usize, keep: Vec<bool>) -> Result<LatentMask> {
        if n == 0 || keep.len() != n * n * n {
            return Err(Error::shape(format!(
                "latent mask of {} flags for a {n}³ grid",
                keep.len()
            )));
        }
        Ok(LatentMask { n, keep })
    }

    /// A mask from a predicate on each cell's bounds `(lo, hi)` in the normalised frame.
    pub fn from_cells(n: usize, keep: impl Fn([f64; 3], [f64; 3]) -> bool) -> LatentMask {
        let h = 2.0 / n as f64;
        let mut flags = Vec::with_capacity(n * n * n);
        for x in 0..n {
            for y in 0..n {
                for z in 0..n {
                    let lo = [x, y, z].map(|i| -1.0 + i as f64 * h);
                    flags.push(keep(lo, lo.map(|v| v + h)));
                }
            }
        }
        LatentMask { n, keep: flags }
    }

    /// Keep the cells that lie wholly inside `b` (a cell the box only grazes is
    /// regenerated, so the seam is left to the model).
    pub fn inside(n: usize, b: &FrameBox) -> LatentMask {
        LatentMask::from_cells(n, |lo, hi| {
            (0..3).all(|a| lo[a] >= b.lo[a] && hi[a] <= b.hi[a])
        })
    }

    /// Keep every cell that does not overlap `b` (the region to regenerate).
    pub fn outside(n: usize, b: &FrameBox) -> LatentMask {
        LatentMask::from_cells(n, |lo, hi| {
            (0..3).any(|a| hi[a] <= b.lo[a] || lo[a] >= b.hi[a])
        })
    }

    pub fn side(&self) -> usize {
        self.n
    }

    pub fn flags(&self) -> &[bool] {
        &self.keep
    }

    /// Cells kept.
    pub fn kept(&self) -> usize {
        self.keep.iter().filter(|&&k| k).count()
    }

    /// An error when the mask keeps nothing (there is no input to complete from) or
    /// everything (there is nothing to generate); `what` says how it was built.
    pub fn check_useful(&self, what: &str) -> Result<()> {
        let (kept, all) = (self.kept(), self.keep.len());
        if kept == 0 {
            return Err(Error::input(format!(
                "{what} keeps no latent cell of the {n}³ grid (each cell is {h} wide in the \
                 normalised frame): there is nothing to complete from",
                n = self.n,
                h = 2.0 / self.n as f64
            )));
        }
        if kept == all {
            return Err(Error::input(format!(
                "{what} keeps all {all} latent cells: there is nothing left to generate"
            )));
        }
        Ok(())
    }

    /// `(mask, 1 − mask)` as `[1, 1, n, n, n]` tensors (broadcast over batch and channels).
    fn tensors(&self, gpu: &crate::gpu::Gpu) -> Result<(Tensor, Tensor)> {
        let n = self.n;
        let m: Vec<f32> = self.keep.iter().map(|&k| k as u8 as f32).collect();
        let inv: Vec<f32> = m.iter().map(|v| 1.0 - v).collect();
        Ok((
            Tensor::from_vec(gpu, &[1, 1, n, n, n], m)?,
            Tensor::from_vec(gpu, &[1, 1, n, n, n], inv)?,
        ))
    }
}

/// RePaint's resampling: after every `jump` steps, go back up `jump` levels and down again,
/// so each block of steps runs `resample` times in all (`resample` 1: no resampling).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Resample {
    pub resample: usize,
    pub jump: usize,
}

impl Default for Resample {
    fn default() -> Self {
        Resample {
            resample: 1,
            jump: 1,
        }
    }
}

/// One move of the masked sampler between levels (level k is the input of plan step k;
/// level S, after the last step, is the clean latent).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Move {
    /// Plan step k: level k → level k + 1.
    Down(usize),
    /// The forward process from level `from` back up to level `to` (< `from`).
    Up { from: usize, to: usize },
}

/// The moves of `steps` plan steps with `r` (see [`Resample`]).
pub fn moves(steps: usize, r: Resample) -> Result<Vec<Move>> {
    if r.resample == 0 || r.jump == 0 {
        return Err(Error::input(format!(
            "--resample {} --jump {}: both must be at least 1",
            r.resample, r.jump
        )));
    }
    let mut out = Vec::new();
    let mut again = vec![0usize; steps + 1];
    let mut k = 0;
    while k < steps {
        out.push(Move::Down(k));
        k += 1;
        if r.resample > 1 && k % r.jump == 0 && k < steps && again[k] + 1 < r.resample {
            again[k] += 1;
            out.push(Move::Up {
                from: k,
                to: k - r.jump,
            });
            k -= r.jump;
        }
    }
    // three noise streams per move plus the first merge must fit one sample's range
    if 3 * (out.len() as u64 + 2) >= STREAM_STRIDE {
        return Err(Error::input(format!(
            "{} sampler moves with --resample {} --jump {}: too many for one sample's noise \
             stream; use fewer steps or less resampling",
            out.len(),
            r.resample,
            r.jump
        )));
    }
    Ok(out)
}

/// What the masked sampler keeps: the known latents (normalised space, `[B, c, n, n, n]`)
/// and the mask.
pub struct Inpaint<'a> {
    pub known: &'a Tensor,
    pub mask: &'a LatentMask,
    pub resample: Resample,
}

/// The noise stream of move `a` (0: before the first step), `which` 0: the sampler's own
/// noise, 1: the known cells', 2: a jump's.
fn stream(a: usize, which: u64) -> u64 {
    1 + 3 * a as u64 + which
}

/// Run `sampler` from `x_t` with the cells of `inpaint.mask` held to the known latents;
/// returns x_0 in the normalised space (the kept cells equal to `inpaint.known`). The
/// arguments are [`crate::model::diffusion::sample_from`]'s; `on_step(i, total)` counts
/// moves.
#[allow(clippy::too_many_arguments)]
pub fn sample_inpaint(
    unet: &Unet,
    sampler: &Sampler,
    x_t: Tensor,
    inpaint: &Inpaint,
    labels: Option<&[usize]>,
    clip: Option<&ClipRange>,
    guidance: Option<Guidance>,
    seed: u64,
    ids: &[u64],
    mut on_step: impl FnMut(usize, usize) -> Result<()>,
) -> Result<Tensor> {
    let _g = no_grad();
    let sched = Schedule::from_config(&unet.config.diffusion);
    let plan = sampler.plan(&sched)?;
    check_sampler_inputs(unet, x_t.shape()[0], ids, labels, guidance)?;
    if inpaint.known.shape() != x_t.shape() || inpaint.mask.side() != unet.latent_n {
        return Err(Error::shape(format!(
            "masked sampler: known latents {:?} and a {}³ mask for a batch {:?}",
            inpaint.known.shape(),
            inpaint.mask.side(),
            x_t.shape()
        )));
    }
    let gpu = x_t.gpu().clone();
    let (m, inv) = inpaint.mask.tensors(&gpu)?;
    let steps = plan.len();
    // ᾱ of each level; level S (after the last step) is the clean latent
    let level_ab: Vec<f64> = (0..=steps)
        .map(|k| plan.get(k).map_or(1.0, |c| sched.alphas_cumprod[c.t]))
        .collect();
    let known_at = |level: usize, a: usize| -> Result<Tensor> {
        if level == steps {
            return Ok(inpaint.known.clone());
        }
        let ab = level_ab[level];
        let z = sample_noise(&gpu, x_t.shape(), seed, ids, stream(a, 1))?;
        inpaint
            .known
            .scale(ab.sqrt() as f32)?
            .add(&z.scale((1.0 - ab).sqrt() as f32)?)
    };
    // k·1 + x·0 keeps the known values exactly where the mask is 1
    let merge =
        |x: &Tensor, known: &Tensor| -> Result<Tensor> { known.mul(&m)?.add(&x.mul(&inv)?) };
    let all = moves(steps, inpaint.resample)?;
    let mut x = merge(&x_t, &known_at(0, 0)?)?;
    for (i, mv) in all.iter().enumerate() {
        let a = i + 1;
        x = match *mv {
            Move::Down(k) => {
                let c = &plan[k];
                let out = guided_forward(unet, &x, c.t, labels, guidance)?;
                let mut eps =
                    predicted_eps(&sched, unet.config.diffusion.prediction, c.t, &x, &out)?;
                if let Some(clip) = clip {
                    eps = clipped_eps(&sched, c.t, &x, &eps, clip)?;
                }
                let z = match c.sigma > 0.0 {
                    true => Some(sample_noise(&gpu, x.shape(), seed, ids, stream(a, 0))?),
                    false => None,
                };
                let stepped = apply_step(&x, &eps, c, z.as_ref())?;
                merge(&stepped, &known_at(k + 1, a)?)?
            }
            Move::Up { from, to } => {
                // q(x_to | x_from): the forward process over the levels in between
                let ratio = level_ab[to] / level_ab[from];
                let z = sample_noise(&gpu, x.shape(), seed, ids, stream(a, 2))?;
                x.scale(ratio.sqrt() as f32)?
                    .add(&z.scale((1.0 - ratio).max(0.0).sqrt() as f32)?)?
            }
        };
        on_step(i + 1, all.len())?;
    }
    Ok(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moves_without_resampling_are_the_plan() {
        let m = moves(4, Resample::default()).unwrap();
        assert_eq!(m, (0..4).map(Move::Down).collect::<Vec<_>>());
    }

    #[test]
    fn resampling_repeats_each_block() {
        // 4 steps, jump 2, every block twice: 0 1 ↑ 0 1 2 3 (no jump after the last step)
        let m = moves(
            4,
            Resample {
                resample: 2,
                jump: 2,
            },
        )
        .unwrap();
        use Move::*;
        assert_eq!(
            m,
            vec![
                Down(0),
                Down(1),
                Up { from: 2, to: 0 },
                Down(0),
                Down(1),
                Down(2),
                Down(3)
            ]
        );
        assert!(moves(
            4,
            Resample {
                resample: 0,
                jump: 1
            }
        )
        .is_err());
    }

    #[test]
    fn box_masks_keep_whole_cells_and_their_complement() {
        let b = FrameBox::new(&[-1.0, 0.0, -1.0, 1.0, 1.0, 1.0]).unwrap();
        let inside = LatentMask::inside(4, &b);
        let outside = LatentMask::outside(4, &b);
        assert_eq!(inside.kept(), 32);
        assert_eq!(outside.kept(), 32);
        assert!(inside
            .flags()
            .iter()
            .zip(outside.flags())
            .all(|(a, b)| a != b));
        // a box that covers part of a cell only keeps none of it
        let thin = FrameBox::new(&[-1.0, 0.1, -1.0, 1.0, 0.4, 1.0]).unwrap();
        assert!(LatentMask::inside(4, &thin).check_useful("--keep").is_err());
        assert!(FrameBox::new(&[1.5, 0.0, 0.0, 2.0, 1.0, 1.0]).is_err());
        assert!(FrameBox::new(&[0.0, 0.0, 0.0, -1.0, 1.0, 1.0]).is_err());
    }
}
