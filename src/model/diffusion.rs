//! The diffusion process on normalised latents: the linear β schedule and its ᾱ_t, the
//! forward noising q(x_t | x_0), the training targets (ε or v, [`target`]), and the DDPM
//! and DDIM samplers, which take the network's ε̂ (a v-network's output is turned into ε̂
//! by [`predicted_eps`]).
//!
//! Every sampler step is `x_prev = a·x_t + b·ε̂ + σ·z` with scalars `(a, b, σ)` from the
//! schedule ([`StepCoefs`], computed in f64 on the host: constants of the schedule, not
//! model math) and GPU tensors for everything else. Timesteps are 0-based: step t uses
//! β_t, ᾱ_t = Π_{s ≤ t} (1 - β_s), and t = 0 is the last denoising step.
//!
//! Noise is keyed per sample, not per batch: sample j of a run with seed S starts from
//! `normal(S, j·STREAM_STRIDE)` and step k adds `normal(S, j·STREAM_STRIDE + 1 + k)`, so a
//! sample's result does not depend on the batch it was drawn in.
use crate::model::config::{DiffusionConfig, Prediction};
use crate::model::latents::LatentStats;
use crate::model::unet::Unet;
use crate::nn::Ctx;
use crate::ops;
use crate::tensor::{no_grad, Tensor};
use crate::{Error, Result};

/// Philox offsets reserved per sample (initial noise + one per step).
pub const STREAM_STRIDE: u64 = crate::nn::streams::SAMPLE_STRIDE;

/// β_t and ᾱ_t for t in 0..T.
#[derive(Clone, Debug, PartialEq)]
pub struct Schedule {
    pub betas: Vec<f64>,
    pub alphas_cumprod: Vec<f64>,
}

impl Schedule {
    /// Linear β from `beta_start` (t = 0) to `beta_end` (t = T - 1).
    pub fn linear(timesteps: usize, beta_start: f64, beta_end: f64) -> Schedule {
        let betas: Vec<f64> = (0..timesteps)
            .map(|t| {
                beta_start + (beta_end - beta_start) * t as f64 / (timesteps.max(2) - 1) as f64
            })
            .collect();
        let mut prod = 1.0;
        let alphas_cumprod = betas
            .iter()
            .map(|b| {
                prod *= 1.0 - b;
                prod
            })
            .collect();
        Schedule {
            betas,
            alphas_cumprod,
        }
    }

    pub fn from_config(c: &DiffusionConfig) -> Schedule {
        Schedule::linear(c.timesteps, c.beta_start, c.beta_end)
    }

    pub fn timesteps(&self) -> usize {
        self.betas.len()
    }

    /// ᾱ_t, with ᾱ_{-1} = 1 (`None`: before the first step).
    pub fn alpha_bar(&self, t: Option<usize>) -> f64 {
        t.map_or(1.0, |t| self.alphas_cumprod[t])
    }

    /// Variance of the posterior q(x_{t-1} | x_t, x_0): β̃_t = (1 - ᾱ_{t-1}) / (1 - ᾱ_t) β_t.
    pub fn posterior_variance(&self, t: usize) -> f64 {
        let prev = self.alpha_bar(t.checked_sub(1));
        (1.0 - prev) / (1.0 - self.alphas_cumprod[t]) * self.betas[t]
    }
}

/// One sampler step `x_prev = a·x_t + b·ε̂ + σ·z`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepCoefs {
    pub t: usize,
    pub a: f64,
    pub b: f64,
    pub sigma: f64,
}

/// DDPM (Ho et al.): mean `(x_t - β_t / √(1 - ᾱ_t) ε̂) / √α_t`, σ² = β̃_t (0 at t = 0).
pub fn ddpm_coefs(s: &Schedule, t: usize) -> StepCoefs {
    let alpha = 1.0 - s.betas[t];
    let ab = s.alphas_cumprod[t];
    StepCoefs {
        t,
        a: 1.0 / alpha.sqrt(),
        b: -s.betas[t] / (alpha.sqrt() * (1.0 - ab).sqrt()),
        sigma: if t == 0 {
            0.0
        } else {
            s.posterior_variance(t).sqrt()
        },
    }
}

/// DDIM (Song et al.) from t to `t_prev` (`None`: to x_0) with stochasticity η:
/// x̂_0 = (x_t - √(1 - ᾱ_t) ε̂) / √ᾱ_t, σ = η √((1 - ᾱ_p)/(1 - ᾱ_t)) √(1 - ᾱ_t/ᾱ_p),
/// x_prev = √ᾱ_p x̂_0 + √(1 - ᾱ_p - σ²) ε̂ + σ z.
pub fn ddim_coefs(s: &Schedule, t: usize, t_prev: Option<usize>, eta: f64) -> StepCoefs {
    let ab = s.alphas_cumprod[t];
    let ap = s.alpha_bar(t_prev);
    let sigma = eta * ((1.0 - ap) / (1.0 - ab)).sqrt() * (1.0 - ab / ap).max(0.0).sqrt();
    let dir = (1.0 - ap - sigma * sigma).max(0.0).sqrt();
    StepCoefs {
        t,
        a: (ap / ab).sqrt(),
        b: dir - (ap * (1.0 - ab) / ab).sqrt(),
        sigma,
    }
}

/// Where DDIM's S timesteps sit among the T (Lin et al. 2024, "Common diffusion noise
/// schedules and sample steps are flawed", table 2).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Spacing {
    /// `i·T/S` for i < S: ends at 0, starts at T − T/S (the DDIM paper's; never the last
    /// timestep, so the first step sees less noise than the pure noise it is given).
    #[default]
    Leading,
    /// `T − 1 − i·T/S`: starts at T − 1, where the input is the noise it was trained on.
    Trailing,
}

impl Spacing {
    pub fn name(self) -> &'static str {
        match self {
            Spacing::Leading => "leading",
            Spacing::Trailing => "trailing",
        }
    }
}

/// The S timesteps DDIM visits, descending, evenly spaced over 0..T and ending at 0.
pub fn ddim_timesteps(timesteps: usize, steps: usize) -> Result<Vec<usize>> {
    ddim_timesteps_spaced(timesteps, steps, Spacing::Leading)
}

/// The S timesteps DDIM visits, descending, placed as `spacing` says.
pub fn ddim_timesteps_spaced(
    timesteps: usize,
    steps: usize,
    spacing: Spacing,
) -> Result<Vec<usize>> {
    if steps == 0 || steps > timesteps {
        return Err(Error::input(format!(
            "DDIM steps {steps} must be in 1..={timesteps} (the schedule's T)"
        )));
    }
    let mut ts: Vec<usize> = match spacing {
        Spacing::Leading => (0..steps).map(|i| i * timesteps / steps).collect(),
        Spacing::Trailing => (0..steps)
            .map(|i| timesteps - 1 - i * timesteps / steps)
            .rev()
            .collect(),
    };
    ts.dedup();
    ts.reverse();
    Ok(ts)
}

/// Which sampler, with its options.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Sampler {
    /// All T steps.
    Ddpm,
    /// `steps` of the T, with η, placed by `spacing`.
    Ddim {
        steps: usize,
        eta: f64,
        spacing: Spacing,
    },
}

impl Sampler {
    /// The step coefficients in order (first step first).
    pub fn plan(&self, s: &Schedule) -> Result<Vec<StepCoefs>> {
        match *self {
            Sampler::Ddpm => Ok((0..s.timesteps()).rev().map(|t| ddpm_coefs(s, t)).collect()),
            Sampler::Ddim {
                steps,
                eta,
                spacing,
            } => {
                if !(eta >= 0.0 && eta.is_finite()) {
                    return Err(Error::input(format!("DDIM eta {eta} must be >= 0")));
                }
                let ts = ddim_timesteps_spaced(s.timesteps(), steps, spacing)?;
                Ok(ts
                    .iter()
                    .enumerate()
                    .map(|(i, &t)| ddim_coefs(s, t, ts.get(i + 1).copied(), eta))
                    .collect())
            }
        }
    }
    pub fn name(&self) -> String {
        match self {
            Sampler::Ddpm => "ddpm".into(),
            Sampler::Ddim {
                steps,
                eta,
                spacing: Spacing::Leading,
            } => format!("ddim-{steps} eta {eta}"),
            Sampler::Ddim {
                steps,
                eta,
                spacing,
            } => format!("ddim-{steps} eta {eta} {}", spacing.name()),
        }
    }
}

/// The per-sample noise of samples `ids` (each a `[1, c, n, n, n]` draw) stacked to a batch:
/// offset `id·STREAM_STRIDE + stream`.
pub fn sample_noise(
    gpu: &crate::gpu::Gpu,
    shape: &[usize],
    seed: u64,
    ids: &[u64],
    stream: u64,
) -> Result<Tensor> {
    let mut one = shape.to_vec();
    one[0] = 1;
    let parts = ids
        .iter()
        .map(|&id| ops::random::normal(gpu, &one, seed, id * STREAM_STRIDE + stream))
        .collect::<Result<Vec<_>>>()?;
    if parts.len() == 1 {
        return Ok(parts.into_iter().next().expect("one part"));
    }
    let refs: Vec<&Tensor> = parts.iter().collect();
    ops::concat(&refs, 0)
}

/// `x_t = √ᾱ_t x_0 + √(1 - ᾱ_t) ε` with one t per row (differentiable in x_0 and ε).
pub fn q_sample(s: &Schedule, x0: &Tensor, eps: &Tensor, t: &[usize]) -> Result<Tensor> {
    mix_rows(s, x0, eps, t, |ab| ab.sqrt(), |ab| (1.0 - ab).sqrt())
}

/// `ca(ᾱ_t)·a + cb(ᾱ_t)·b` with one t per row.
fn mix_rows(
    s: &Schedule,
    a: &Tensor,
    b: &Tensor,
    t: &[usize],
    ca: impl Fn(f64) -> f64,
    cb: impl Fn(f64) -> f64,
) -> Result<Tensor> {
    let rows = a.shape()[0];
    if t.len() != rows || b.shape() != a.shape() {
        return Err(Error::shape(format!(
            "diffusion: {:?} and {:?} with {} timesteps",
            a.shape(),
            b.shape(),
            t.len()
        )));
    }
    let coef = |f: &dyn Fn(f64) -> f64| -> Result<Tensor> {
        let v: Vec<f32> = t.iter().map(|&t| f(s.alphas_cumprod[t]) as f32).collect();
        Tensor::from_vec(a.gpu(), &[rows, 1, 1, 1, 1], v)
    };
    a.mul(&coef(&ca)?)?.add(&b.mul(&coef(&cb)?)?)
}

/// The training target of `prediction` for clean latents `x0` and noise `eps` at `t` (one
/// per row): ε itself, or v = √ᾱ ε - √(1 - ᾱ) x_0.
pub fn target(
    s: &Schedule,
    prediction: Prediction,
    x0: &Tensor,
    eps: &Tensor,
    t: &[usize],
) -> Result<Tensor> {
    match prediction {
        Prediction::Epsilon => Ok(eps.clone()),
        Prediction::V => mix_rows(s, eps, x0, t, |ab| ab.sqrt(), |ab| -(1.0 - ab).sqrt()),
    }
}

/// The noise estimate ε̂ implied by the network output `out` at `x_t` (every row at step
/// t): `out` itself for ε-prediction, √(1 - ᾱ) x_t + √ᾱ v̂ for v.
pub fn predicted_eps(
    s: &Schedule,
    prediction: Prediction,
    t: usize,
    x: &Tensor,
    out: &Tensor,
) -> Result<Tensor> {
    match prediction {
        Prediction::Epsilon => Ok(out.clone()),
        Prediction::V => {
            let ab = s.alphas_cumprod[t];
            x.scale((1.0 - ab).sqrt() as f32)?
                .add(&out.scale(ab.sqrt() as f32)?)
        }
    }
}

/// One sampler step on the GPU: `a·x + b·ε̂ + σ·z` (`z` drawn only where σ > 0).
pub fn apply_step(x: &Tensor, eps: &Tensor, c: &StepCoefs, z: Option<&Tensor>) -> Result<Tensor> {
    let mut y = x.scale(c.a as f32)?.add(&eps.scale(c.b as f32)?)?;
    if c.sigma > 0.0 {
        let z = z.ok_or_else(|| Error::input("sampler step with σ > 0 needs noise"))?;
        y = y.add(&z.scale(c.sigma as f32)?)?;
    }
    Ok(y)
}

/// Per-channel bounds `[1, c, 1, 1, 1]` that a sampler clips its estimate of x_0 to at
/// every step (Ho et al.'s "clipped" sampling): the training latents' range in the
/// normalised space ([`LatentStats::normalized_range`]). An
/// ε-network's x̂_0 = (x_t - √(1 - ᾱ_t) ε̂) / √ᾱ_t multiplies the error of ε̂ by up to
/// 1/√ᾱ_t (166 at t = 999 of the default schedule); unclipped, a weak network's early
/// errors carry into latents far outside anything the decoders saw.
#[derive(Clone, Debug)]
pub struct ClipRange {
    lo: Tensor,
    hi: Tensor,
}

impl ClipRange {
    pub fn new(gpu: &crate::gpu::Gpu, lo: &[f32], hi: &[f32]) -> Result<ClipRange> {
        if lo.len() != hi.len() || lo.is_empty() || lo.iter().zip(hi).any(|(l, h)| !(l <= h)) {
            return Err(Error::input(format!(
                "x_0 clip range: {} lower and {} upper bounds, each lower at most its upper",
                lo.len(),
                hi.len()
            )));
        }
        let shape = [1, lo.len(), 1, 1, 1];
        Ok(ClipRange {
            lo: Tensor::from_slice(gpu, &shape, lo)?,
            hi: Tensor::from_slice(gpu, &shape, hi)?,
        })
    }

    /// The training latents' range in the normalised space
    /// ([`LatentStats::normalized_range`]), for the sampler.
    pub fn of_latents(gpu: &crate::gpu::Gpu, stats: &LatentStats) -> Result<ClipRange> {
        let (lo, hi) = stats.normalized_range();
        ClipRange::new(gpu, &lo, &hi)
    }
}

/// ε̂ replaced by the noise consistent with the clipped x̂_0:
/// x̂_0 = clip((x_t - √(1 - ᾱ) ε̂) / √ᾱ), ε' = (x_t - √ᾱ x̂_0) / √(1 - ᾱ). Every step
/// coefficient set is exact in (x_t, ε̂), so stepping with ε' is stepping from the clipped
/// x̂_0.
pub fn clipped_eps(
    s: &Schedule,
    t: usize,
    x: &Tensor,
    eps: &Tensor,
    clip: &ClipRange,
) -> Result<Tensor> {
    let ab = s.alphas_cumprod[t];
    let x0 = x
        .sub(&eps.scale((1.0 - ab).sqrt() as f32)?)?
        .scale((1.0 / ab.sqrt()) as f32)?
        .clamp_between(&clip.lo, &clip.hi)?;
    x.sub(&x0.scale(ab.sqrt() as f32)?)?
        .scale((1.0 / (1.0 - ab).sqrt()) as f32)
}

/// Classifier-free guidance (Ho & Salimans 2022): the network output is
/// `out(∅) + w·(out(c) − out(∅))`, with ∅ the conditional U-Net's null label (trained on a
/// tenth of the rows). `weight` 1 is the plain conditional model; above 1 pushes the sample
/// towards what tells its category apart, at twice the U-Net cost per step. Mixing the
/// output is mixing ε̂ for v-prediction too: ε̂ is affine in v̂ at a fixed x_t.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Guidance {
    pub weight: f64,
}

/// The network output at `x` for `labels`, guided when asked: one forward over the batch
/// stacked with itself, the second half under the null label.
pub(crate) fn guided_forward(
    unet: &Unet,
    x: &Tensor,
    t: usize,
    labels: Option<&[usize]>,
    guidance: Option<Guidance>,
) -> Result<Tensor> {
    let b = x.shape()[0];
    let (Some(g), Some(labels)) = (guidance, labels) else {
        return unet.forward(x, &vec![t; b], labels, &Ctx::eval());
    };
    let null = unet.null_label();
    let mut both: Vec<usize> = labels.to_vec();
    both.extend(std::iter::repeat_n(null, b));
    let out = unet.forward(
        &crate::ops::concat(&[x, x], 0)?,
        &vec![t; 2 * b],
        Some(&both),
        &Ctx::eval(),
    )?;
    let cond = out.narrow(0, 0, b)?;
    let uncond = out.narrow(0, b, b)?;
    uncond.add(&cond.sub(&uncond)?.scale(g.weight as f32)?)
}

/// The checks every sampler makes before its first step: one id per row, and guidance only
/// with a conditional U-Net, labels and a finite weight.
pub(crate) fn check_sampler_inputs(
    unet: &Unet,
    b: usize,
    ids: &[u64],
    labels: Option<&[usize]>,
    guidance: Option<Guidance>,
) -> Result<()> {
    if ids.len() != b {
        return Err(Error::shape(format!(
            "sampler: {} sample ids for a batch of {b}",
            ids.len()
        )));
    }
    if let Some(g) = guidance {
        if labels.is_none() || unet.classes == 0 {
            return Err(Error::input(
                "classifier-free guidance needs a conditional U-Net and a label per sample",
            ));
        }
        if !(g.weight.is_finite() && g.weight >= 0.0) {
            return Err(Error::input(format!(
                "guidance weight {} must be finite and >= 0 (1: no guidance)",
                g.weight
            )));
        }
    }
    Ok(())
}

/// Run a sampler from `x_T` for the samples `ids` of a run with `seed`; returns x_0 (in the
/// normalised latent space). `clip`: clip x̂_0 at every step ([`ClipRange`]; `None`: the
/// plain sampler). `guidance`: classifier-free guidance ([`Guidance`]; needs `labels` and a
/// conditional U-Net). `on_step(i, total)` reports progress after step i; an error it
/// returns (such as [`Error::Cancelled`]) stops the sampler there and is returned.
#[allow(clippy::too_many_arguments)]
pub fn sample_from(
    unet: &Unet,
    sampler: &Sampler,
    x_t: Tensor,
    labels: Option<&[usize]>,
    clip: Option<&ClipRange>,
    guidance: Option<Guidance>,
    seed: u64,
    ids: &[u64],
    mut on_step: impl FnMut(usize, usize) -> Result<()>,
) -> Result<Tensor> {
    let _g = no_grad();
    let mut run = Denoiser::new(unet, sampler, x_t, labels, clip, guidance, seed, ids)?;
    while run.step()? {
        on_step(run.done(), run.steps())?;
    }
    Ok(run.into_latent())
}

/// [`sample_from`] one sampler move at a time, for a caller that does something between
/// the moves (the web build awaits the GPU there, to report progress and to cancel).
/// Call it under `no_grad`.
pub struct Denoiser<'a> {
    unet: &'a Unet,
    sched: Schedule,
    plan: Vec<StepCoefs>,
    labels: Option<&'a [usize]>,
    clip: Option<&'a ClipRange>,
    guidance: Option<Guidance>,
    seed: u64,
    ids: &'a [u64],
    x: Tensor,
    done: usize,
}

impl<'a> Denoiser<'a> {
    /// The arguments of [`sample_from`] (checked here, before the first move).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        unet: &'a Unet,
        sampler: &Sampler,
        x_t: Tensor,
        labels: Option<&'a [usize]>,
        clip: Option<&'a ClipRange>,
        guidance: Option<Guidance>,
        seed: u64,
        ids: &'a [u64],
    ) -> Result<Self> {
        let sched = Schedule::from_config(&unet.config.diffusion);
        let plan = sampler.plan(&sched)?;
        check_sampler_inputs(unet, x_t.shape()[0], ids, labels, guidance)?;
        Ok(Denoiser {
            unet,
            sched,
            plan,
            labels,
            clip,
            guidance,
            seed,
            ids,
            x: x_t,
            done: 0,
        })
    }

    /// Record the next move; false when every move was made (nothing recorded then).
    pub fn step(&mut self) -> Result<bool> {
        let Some(c) = self.plan.get(self.done) else {
            return Ok(false);
        };
        let (unet, x) = (self.unet, &self.x);
        let out = guided_forward(unet, x, c.t, self.labels, self.guidance)?;
        let mut eps = predicted_eps(&self.sched, unet.config.diffusion.prediction, c.t, x, &out)?;
        if let Some(clip) = self.clip {
            eps = clipped_eps(&self.sched, c.t, x, &eps, clip)?;
        }
        let z = if c.sigma > 0.0 {
            let stream = 1 + self.done as u64;
            Some(sample_noise(
                x.gpu(),
                x.shape(),
                self.seed,
                self.ids,
                stream,
            )?)
        } else {
            None
        };
        self.x = apply_step(x, &eps, c, z.as_ref())?;
        self.done += 1;
        Ok(true)
    }

    /// Moves made.
    pub fn done(&self) -> usize {
        self.done
    }

    /// Moves in the plan.
    pub fn steps(&self) -> usize {
        self.plan.len()
    }

    /// The latent after the moves made (x_0 once [`Denoiser::step`] returned false).
    pub fn into_latent(self) -> Tensor {
        self.x
    }
}

/// Sample the latents `ids` of a run with `seed` (initial noise from each id's stream).
pub fn sample(
    unet: &Unet,
    sampler: &Sampler,
    labels: Option<&[usize]>,
    clip: Option<&ClipRange>,
    seed: u64,
    ids: &[u64],
    mut on_step: impl FnMut(usize, usize),
) -> Result<Tensor> {
    let (c, n) = (unet.latent_channels, unet.latent_n);
    let x_t = sample_noise(unet.store.gpu(), &[ids.len(), c, n, n, n], seed, ids, 0)?;
    sample_from(unet, sampler, x_t, labels, clip, None, seed, ids, |k, n| {
        on_step(k, n);
        Ok(())
    })
}

/// Spherical interpolation between two noise tensors `[1, ...]` at weights `w` (one row
/// per weight): `sin((1-w)θ)/sin θ · a + sin(wθ)/sin θ · b`, θ the angle between them
/// (linear where they are parallel).
pub fn slerp(a: &Tensor, b: &Tensor, w: &[f64]) -> Result<Tensor> {
    let _g = no_grad();
    let dot = a.mul(b)?.sum_all()?.item()? as f64;
    let na = a.square()?.sum_all()?.item()?.sqrt() as f64;
    let nb = b.square()?.sum_all()?.item()?.sqrt() as f64;
    let cos = (dot / (na * nb).max(1e-30)).clamp(-1.0, 1.0);
    let theta = cos.acos();
    let rows = w
        .iter()
        .map(|&w| {
            let (ca, cb) = if theta.sin().abs() < 1e-6 {
                (1.0 - w, w)
            } else {
                (
                    ((1.0 - w) * theta).sin() / theta.sin(),
                    (w * theta).sin() / theta.sin(),
                )
            };
            a.scale(ca as f32)?.add(&b.scale(cb as f32)?)
        })
        .collect::<Result<Vec<_>>>()?;
    let refs: Vec<&Tensor> = rows.iter().collect();
    ops::concat(&refs, 0)
}
