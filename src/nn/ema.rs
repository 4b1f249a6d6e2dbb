//! Exponential moving average of the weights (diffusion training samples with the EMA
//! weights): after each optimizer step, `shadow = decay·shadow + (1 − decay)·weight`, one
//! GPU dispatch per parameter, no readback and no allocation.
use crate::ops::optim as kernels;
use crate::tensor::{Parameter, Tensor, TensorId};
use crate::{Error, Result};

fn flush_gpu_of(params: &[&Parameter]) -> Result<()> {
    match params.first() {
        Some(p) => p.tensor().gpu().flush(),
        None => Ok(()),
    }
}

/// The model's EMA decay (docs/model.md).
pub const DEFAULT_DECAY: f32 = 0.999;

struct Shadow {
    id: TensorId,
    name: String,
    value: Tensor,
}

/// Shadow copies of a fixed list of parameters (pass the same list to every call).
pub struct Ema {
    pub decay: f32,
    /// Updates applied.
    pub updates: u64,
    /// Warm the decay up: update n (from 0) uses min(decay, (1 + n) / (10 + n)), so an
    /// average begun at initialisation forgets the untrained weights within the run
    /// (with decay 0.998 alone, 800 updates still leave them a fifth of the weight); the
    /// window grows with the run until the decay itself takes over (n ≈ 4500 at 0.998).
    pub warmup: bool,
    shadows: Vec<Shadow>,
}

impl std::fmt::Debug for Ema {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Ema(decay {}, {} updates, {} parameters)",
            self.decay,
            self.updates,
            self.shadows.len()
        )
    }
}

impl Ema {
    /// Shadows initialized to the parameters' current values (copied on the GPU).
    pub fn new(params: &[&Parameter], decay: f32) -> Result<Ema> {
        if !(0.0..=1.0).contains(&decay) {
            return Err(Error::config(format!(
                "EMA decay must lie in [0, 1], got {decay}"
            )));
        }
        let mut shadows = Vec::with_capacity(params.len());
        for p in params {
            let value = p.tensor();
            let shadow = Tensor::empty(value.gpu(), value.shape())?;
            kernels::copy_into(&shadow, &value)?;
            shadows.push(Shadow {
                id: p.id(),
                name: p.name().to_string(),
                value: shadow,
            });
        }
        Ok(Ema {
            decay,
            updates: 0,
            warmup: false,
            shadows,
        })
    }

    fn check(&self, params: &[&Parameter], what: &str) -> Result<()> {
        if params.len() != self.shadows.len() {
            return Err(Error::config(format!(
                "EMA {what}: given {} parameters, built for {}",
                params.len(),
                self.shadows.len()
            )));
        }
        for (p, s) in params.iter().zip(&self.shadows) {
            if p.id() != s.id {
                return Err(Error::config(format!(
                    "EMA {what}: got parameter {} where {} was expected",
                    p.name(),
                    s.name
                )));
            }
        }
        Ok(())
    }

    /// The decay the next update uses (see [`Ema::warmup`]).
    pub fn current_decay(&self) -> f32 {
        let n = self.updates as f64;
        match self.warmup {
            true => self.decay.min(((1.0 + n) / (10.0 + n)) as f32),
            false => self.decay,
        }
    }

    /// Move every shadow toward its parameter's current value.
    pub fn update(&mut self, params: &[&Parameter]) -> Result<()> {
        self.check(params, "update")?;
        let decay = self.current_decay();
        for (p, s) in params.iter().zip(&self.shadows) {
            kernels::ema_update(&s.value, &p.tensor(), decay)?;
        }
        self.updates += 1;
        // Submit now (like AdamW::step), so every training step leaves the recording queue
        // in the same state and steady steps need no new params slots.
        flush_gpu_of(params)
    }

    /// Overwrite the parameters with the shadow weights (before sampling or saving).
    pub fn copy_to(&self, params: &[&Parameter]) -> Result<()> {
        self.check(params, "copy_to")?;
        for (p, s) in params.iter().zip(&self.shadows) {
            kernels::copy_into(&p.tensor(), &s.value)?;
        }
        Ok(())
    }

    /// The shadow of the parameter called `name`.
    pub fn shadow(&self, name: &str) -> Option<&Tensor> {
        self.shadows
            .iter()
            .find(|s| s.name == name)
            .map(|s| &s.value)
    }

    /// `(parameter name, shadow)` pairs, for saving the EMA weights as a checkpoint (under
    /// the parameters' own names, so the file loads into the model directly).
    pub fn named_tensors(&self) -> Vec<(String, Tensor)> {
        self.shadows
            .iter()
            .map(|s| (s.name.clone(), s.value.clone()))
            .collect()
    }
}
