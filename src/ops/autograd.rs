//! The methods of [`Tensor`] and [`Parameter`] that need kernels: filled tensors, the
//! backward pass (its seed gradient of ones and its gradient sums) and gradient
//! accumulation. tensor/ holds the data type and walks the graph but launches nothing, so
//! that it does not depend on this layer; these inherent methods are defined here and
//! hand it the kernels it needs ([`crate::tensor::GradKernels`]).
use super::elementwise::{add, fill_into};
use crate::gpu::Gpu;
use crate::tensor::{GradKernels, Grads, Parameter, Tensor};
use crate::{Error, Result};

/// What [`Tensor::backward`] computes gradients with.
const KERNELS: GradKernels = GradKernels {
    ones: Tensor::ones,
    add,
};

impl Tensor {
    /// Filled with `value` by a GPU kernel (no upload, no flush).
    pub fn full(gpu: &Gpu, shape: &[usize], value: f32) -> Result<Tensor> {
        let t = Tensor::empty(gpu, shape)?;
        fill_into(&t, value)?;
        Ok(t)
    }
    pub fn zeros(gpu: &Gpu, shape: &[usize]) -> Result<Tensor> {
        Tensor::full(gpu, shape, 0.0)
    }
    pub fn ones(gpu: &Gpu, shape: &[usize]) -> Result<Tensor> {
        Tensor::full(gpu, shape, 1.0)
    }

    /// Reverse-mode autograd from this one-element tensor. Returns the gradients of every
    /// leaf that requires grad (intermediate gradients are freed as soon as they are used).
    /// Dropping the returned [`Grads`] and the graph returns all their buffers to the pool.
    pub fn backward(&self) -> Result<Grads> {
        if self.numel() != 1 {
            return Err(Error::shape(format!(
                "backward() needs a one-element loss, got shape {:?}",
                self.shape()
            )));
        }
        self.backward_with(&KERNELS)
    }
}

impl Parameter {
    /// Add this parameter's gradient from `grads` (if any) to its accumulated gradient, so
    /// micro-batches accumulate until [`Parameter::zero_grad`].
    pub fn accumulate_grad(&self, grads: &Grads) -> Result<()> {
        self.accumulate_grad_with(grads, add)
    }
}
