//! AdamW with global gradient-norm clipping, entirely on the GPU.
//!
//! Semantics are PyTorch's `torch.nn.utils.clip_grad_norm_(params, max_norm)` followed by
//! `torch.optim.AdamW(params, lr, betas, eps, weight_decay).step()`: the clip scale
//! `min(1, max_norm / (‖g‖₂ + 1e-6))` over all gradients together, decoupled weight decay
//! `p *= 1 - lr·wd`, bias-corrected moments. A parameter without a gradient is skipped and
//! its step count does not advance (as in PyTorch).
//!
//! One step records, per parameter, one partial-norm dispatch and one fused update
//! dispatch, plus one dispatch that reduces the norm and writes the clip scale into a GPU
//! buffer that the updates read: nothing is read back to the CPU unless the caller asks
//! for [`AdamW::last_grad_norm`]. All state (moments, partials, the norm) is allocated at
//! construction, so steps allocate nothing.
use crate::gpu::Gpu;
use crate::ops::optim::{self as kernels, AdamWStep};
use crate::tensor::{Parameter, Tensor, TensorId};
use crate::{Error, Result};

/// Per-parameter optimizer state.
struct Slot {
    id: TensorId,
    name: String,
    shape: Vec<usize>,
    exp_avg: Tensor,
    exp_avg_sq: Tensor,
    /// First slot of this parameter in the partial-norm buffer.
    partial_offset: usize,
    partial_count: usize,
    /// Updates applied to this parameter (PyTorch's `state["step"]`).
    step: u64,
}

/// AdamW over a fixed list of [`Parameter`]s (pass the same list, in the same order, to
/// every [`AdamW::step`]).
pub struct AdamW {
    pub lr: f32,
    pub betas: (f32, f32),
    pub eps: f32,
    /// Decoupled weight decay (multiplies the weights by `1 - lr * weight_decay`).
    pub weight_decay: f32,
    /// Clip the global gradient L2 norm to this (None: no clipping and no norm computed).
    /// `Some(f32::INFINITY)` computes the norm for logging without clipping.
    pub max_grad_norm: Option<f32>,
    /// Optimizer steps taken.
    pub step: u64,
    gpu: Gpu,
    slots: Vec<Slot>,
    partials: Tensor,
    /// `[norm, clip scale]`, written on the GPU each step; `[NaN, 1]` until then.
    norm: Tensor,
}

impl std::fmt::Debug for AdamW {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AdamW")
            .field("lr", &self.lr)
            .field("betas", &self.betas)
            .field("eps", &self.eps)
            .field("weight_decay", &self.weight_decay)
            .field("max_grad_norm", &self.max_grad_norm)
            .field("step", &self.step)
            .field("parameters", &self.slots.len())
            .finish()
    }
}

impl AdamW {
    /// PyTorch's defaults for betas (0.9, 0.999) and eps (1e-8); the model's lr (1e-4),
    /// weight decay 0.01 (torch.optim.AdamW's default) and clip 1.0 (docs/model.md).
    pub fn new(params: &[&Parameter]) -> Result<AdamW> {
        AdamW::with(params, 1e-4, (0.9, 0.999), 1e-8, 0.01, Some(1.0))
    }

    /// An optimizer with explicit hyper-parameters; allocates the moments (zeros) and the
    /// norm buffers now.
    pub fn with(
        params: &[&Parameter],
        lr: f32,
        betas: (f32, f32),
        eps: f32,
        weight_decay: f32,
        max_grad_norm: Option<f32>,
    ) -> Result<AdamW> {
        let first = params
            .first()
            .ok_or_else(|| Error::config("AdamW: no parameters to optimize"))?;
        let gpu = first.tensor().gpu().clone();
        let mut slots = Vec::with_capacity(params.len());
        let mut offset = 0;
        for p in params {
            if slots.iter().any(|s: &Slot| s.id == p.id()) {
                return Err(Error::config(format!(
                    "AdamW: parameter {} is listed twice",
                    p.name()
                )));
            }
            let count = kernels::norm_partials(p.tensor().numel());
            slots.push(Slot {
                id: p.id(),
                name: p.name().to_string(),
                shape: p.shape().to_vec(),
                exp_avg: Tensor::zeros(&gpu, p.shape())?,
                exp_avg_sq: Tensor::zeros(&gpu, p.shape())?,
                partial_offset: offset,
                partial_count: count,
                step: 0,
            });
            offset += count;
        }
        let partials = Tensor::zeros(&gpu, &[offset.max(1)])?;
        let norm = Tensor::from_slice(&gpu, &[2], &[f32::NAN, 1.0])?;
        let opt = AdamW {
            lr,
            betas,
            eps,
            weight_decay,
            max_grad_norm,
            step: 0,
            gpu,
            slots,
            partials,
            norm,
        };
        opt.check_hyper()?;
        Ok(opt)
    }

    /// The hyper-parameters PyTorch accepts (the fields are public, so checked each step).
    fn check_hyper(&self) -> Result<()> {
        let (b1, b2) = self.betas;
        let problem = if !(self.lr >= 0.0 && self.lr.is_finite()) {
            Some(format!("lr must be finite and >= 0, got {}", self.lr))
        } else if !((0.0..1.0).contains(&b1) && (0.0..1.0).contains(&b2)) {
            Some(format!("betas must lie in [0, 1), got ({b1}, {b2})"))
        } else if !(self.eps >= 0.0 && self.eps.is_finite()) {
            Some(format!("eps must be finite and >= 0, got {}", self.eps))
        } else if !(self.weight_decay >= 0.0 && self.weight_decay.is_finite()) {
            Some(format!(
                "weight_decay must be finite and >= 0, got {}",
                self.weight_decay
            ))
        } else if self.max_grad_norm.is_some_and(|m| m.is_nan() || m <= 0.0) {
            Some(format!(
                "max_grad_norm must be > 0, got {:?}",
                self.max_grad_norm
            ))
        } else {
            None
        };
        match problem {
            Some(p) => Err(Error::config(format!("AdamW: {p}"))),
            None => Ok(()),
        }
    }

    fn check_params(&self, params: &[&Parameter]) -> Result<()> {
        if params.len() != self.slots.len() {
            return Err(Error::config(format!(
                "AdamW: given {} parameters, built for {}",
                params.len(),
                self.slots.len()
            )));
        }
        for (i, (p, s)) in params.iter().zip(&self.slots).enumerate() {
            if p.id() != s.id {
                return Err(Error::config(format!(
                    "AdamW: parameter {i} is {}, the optimizer was built with {} there",
                    p.name(),
                    s.name
                )));
            }
        }
        Ok(())
    }

    /// One optimization step from the parameters' accumulated gradients (it does not zero
    /// them: call [`AdamW::zero_grad`]). Records GPU work and submits it; never waits.
    pub fn step(&mut self, params: &[&Parameter]) -> Result<()> {
        self.check_hyper()?;
        self.check_params(params)?;
        let grads: Vec<Option<Tensor>> = params.iter().map(|p| p.grad()).collect();
        for ((g, s), p) in grads.iter().zip(&self.slots).zip(params) {
            if let Some(g) = g {
                if g.shape() != s.shape.as_slice() {
                    return Err(Error::shape(format!(
                        "AdamW: gradient of {} has shape {:?}, the parameter {:?}",
                        p.name(),
                        g.shape(),
                        s.shape
                    )));
                }
            }
        }
        if self.max_grad_norm.is_some() {
            for (g, s) in grads.iter().zip(&self.slots) {
                match g {
                    Some(g) => kernels::sumsq_partial(&self.partials, s.partial_offset, g)?,
                    None => {
                        kernels::zero_partials(&self.partials, s.partial_offset, s.partial_count)?
                    }
                }
            }
            kernels::clip_scale(&self.norm, &self.partials, self.max_grad_norm)?;
        }
        for ((g, s), p) in grads.iter().zip(self.slots.iter_mut()).zip(params) {
            let Some(g) = g else { continue };
            s.step += 1;
            kernels::adamw_update(
                &p.tensor(),
                &s.exp_avg,
                &s.exp_avg_sq,
                g,
                &self.norm,
                &AdamWStep {
                    lr: self.lr,
                    beta1: self.betas.0,
                    beta2: self.betas.1,
                    eps: self.eps,
                    weight_decay: self.weight_decay,
                    step: s.step,
                },
            )?;
        }
        self.step += 1;
        // Submit now: the step's work starts while the caller builds the next batch, and
        // every step leaves the recording queue in the same state (steady buffer use).
        self.gpu.flush()
    }

    /// Drop every parameter's accumulated gradient.
    pub fn zero_grad(&self, params: &[&Parameter]) {
        for p in params {
            p.zero_grad();
        }
    }

    /// The global gradient L2 norm (before clipping) of the last step, read back from the
    /// GPU (waits for it). None before the first step or when clipping is off.
    pub fn last_grad_norm(&self) -> Result<Option<f32>> {
        if self.max_grad_norm.is_none() || self.step == 0 {
            return Ok(None);
        }
        Ok(Some(self.norm.to_vec()?[0]))
    }

    /// The moments by name, for saving a resumable checkpoint:
    /// `"<param>.exp_avg"` and `"<param>.exp_avg_sq"`, plus each parameter's step count.
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.slots.len());
        for s in &self.slots {
            out.push((format!("{}.exp_avg", s.name), s.exp_avg.clone()));
            out.push((format!("{}.exp_avg_sq", s.name), s.exp_avg_sq.clone()));
        }
        out
    }

    /// Each parameter's step count, by name (for checkpoint metadata).
    pub fn parameter_steps(&self) -> Vec<(String, u64)> {
        self.slots
            .iter()
            .map(|s| (s.name.clone(), s.step))
            .collect()
    }

    /// Restore a parameter's step count (resuming from a checkpoint).
    pub fn set_parameter_step(&mut self, name: &str, step: u64) -> Result<()> {
        let s = self
            .slots
            .iter_mut()
            .find(|s| s.name == name)
            .ok_or_else(|| Error::config(format!("AdamW: no parameter named {name}")))?;
        s.step = step;
        Ok(())
    }
}
