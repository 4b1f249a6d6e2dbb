//! Named trainable parameters: what `nn` layers hold and checkpoints save by name.
use std::sync::Mutex;

use super::{Grads, Tensor, TensorId};
use crate::gpu::{lock, Gpu};
use crate::{Error, Result};

/// A named leaf tensor that requires grad, plus its accumulated gradient.
///
/// The id is stable for the parameter's life: optimizers update the value **in place**
/// (a kernel binding `Arg::write(p.tensor().storage())`) and [`Parameter::load`] writes into
/// the same buffer, so graphs built in later steps refer to the same tensor id.
pub struct Parameter {
    name: String,
    value: Tensor,
    grad: Mutex<Option<Tensor>>,
}

impl std::fmt::Debug for Parameter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Parameter({:?}, {:?})", self.name, self.value.shape())
    }
}

impl Parameter {
    /// A parameter initialized with `data` (row-major, PyTorch layout of the layer).
    pub fn new(
        gpu: &Gpu,
        name: impl Into<String>,
        shape: &[usize],
        data: &[f32],
    ) -> Result<Parameter> {
        let name = name.into();
        let value = Tensor::from_slice(gpu, shape, data)
            .map_err(|e| Error::shape(format!("parameter {name}: {e}")))?
            .requires_grad_leaf();
        Ok(Parameter {
            name,
            value,
            grad: Mutex::new(None),
        })
    }

    /// Wrap an existing tensor's data (shares its buffer).
    pub fn from_tensor(name: impl Into<String>, value: &Tensor) -> Parameter {
        Parameter {
            name: name.into(),
            value: value.requires_grad_leaf(),
            grad: Mutex::new(None),
        }
    }

    pub fn name(&self) -> &str {
        &self.name
    }
    /// The value, for use in a forward pass (a cheap clone of the same leaf).
    pub fn tensor(&self) -> Tensor {
        self.value.clone()
    }
    pub fn id(&self) -> TensorId {
        self.value.id()
    }
    pub fn shape(&self) -> &[usize] {
        self.value.shape()
    }

    /// Overwrite the value (checkpoint loading); the length must match.
    pub fn load(&self, data: &[f32]) -> Result<()> {
        if data.len() != self.value.numel() {
            return Err(Error::shape(format!(
                "parameter {}: {} values for shape {:?}",
                self.name,
                data.len(),
                self.value.shape()
            )));
        }
        self.value
            .gpu()
            .write(self.value.storage(), bytemuck::cast_slice(data))
    }

    /// The gradient accumulated since the last [`Parameter::zero_grad`].
    pub fn grad(&self) -> Option<Tensor> {
        lock(&self.grad).clone()
    }

    /// Add this parameter's gradient from `grads` (if any) to its accumulated gradient with
    /// `add` (`Parameter::accumulate_grad`, in ops, supplies the kernel).
    pub(crate) fn accumulate_grad_with(&self, grads: &Grads, add: super::AddFn) -> Result<()> {
        let Some(g) = grads.get(&self.value) else {
            return Ok(());
        };
        let _g = super::no_grad();
        let mut slot = lock(&self.grad);
        let sum = match slot.take() {
            Some(prev) => add(&prev, g)?,
            None => g.clone(),
        };
        *slot = Some(sum);
        Ok(())
    }

    pub fn zero_grad(&self) {
        *lock(&self.grad) = None;
    }

    /// Replace the accumulated gradient (data-parallel training writes back the gradient
    /// summed over ranks); its shape must be the parameter's.
    pub fn set_grad(&self, g: Tensor) -> Result<()> {
        if g.shape() != self.value.shape() {
            return Err(Error::shape(format!(
                "parameter {}: gradient of shape {:?} for shape {:?}",
                self.name,
                g.shape(),
                self.value.shape()
            )));
        }
        *lock(&self.grad) = Some(g);
        Ok(())
    }
}
