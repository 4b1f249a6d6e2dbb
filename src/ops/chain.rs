//! Chaining methods on [`Tensor`], so that a block reads like its formula
//! (`x.add(&h)?.silu()?`). Each is exactly the op of the same name in this folder.
use crate::ops::{self, elementwise as ew};
use crate::tensor::Tensor;
use crate::Result;

impl Tensor {
    pub fn add(&self, other: &Tensor) -> Result<Tensor> {
        ops::add(self, other)
    }
    pub fn sub(&self, other: &Tensor) -> Result<Tensor> {
        ops::sub(self, other)
    }
    pub fn mul(&self, other: &Tensor) -> Result<Tensor> {
        ops::mul(self, other)
    }
    pub fn div(&self, other: &Tensor) -> Result<Tensor> {
        ops::div(self, other)
    }
    pub fn maximum(&self, other: &Tensor) -> Result<Tensor> {
        ops::maximum(self, other)
    }
    pub fn minimum(&self, other: &Tensor) -> Result<Tensor> {
        ops::minimum(self, other)
    }
    /// `min(max(self, lo), hi)` with broadcasting bounds (`lo <= hi` is the caller's).
    pub fn clamp_between(&self, lo: &Tensor, hi: &Tensor) -> Result<Tensor> {
        ops::minimum(&ops::maximum(self, lo)?, hi)
    }
    pub fn silu(&self) -> Result<Tensor> {
        ew::silu(self)
    }
    pub fn leaky_relu(&self, slope: f32) -> Result<Tensor> {
        ew::leaky_relu(self, slope)
    }
    pub fn sigmoid(&self) -> Result<Tensor> {
        ew::sigmoid(self)
    }
    pub fn tanh(&self) -> Result<Tensor> {
        ew::tanh(self)
    }
    pub fn exp(&self) -> Result<Tensor> {
        ew::exp(self)
    }
    pub fn square(&self) -> Result<Tensor> {
        ew::square(self)
    }
    pub fn scale(&self, s: f32) -> Result<Tensor> {
        ew::mul_scalar(self, s)
    }
    pub fn shift(&self, s: f32) -> Result<Tensor> {
        ew::add_scalar(self, s)
    }
    pub fn reshape(&self, shape: &[usize]) -> Result<Tensor> {
        ops::reshape(self, shape)
    }
    pub fn permute(&self, perm: &[usize]) -> Result<Tensor> {
        ops::permute(self, perm)
    }
    pub fn narrow(&self, axis: usize, start: usize, len: usize) -> Result<Tensor> {
        ops::narrow(self, axis, start, len)
    }
    pub fn mean_all(&self) -> Result<Tensor> {
        ops::mean_all(self)
    }
    pub fn sum_all(&self) -> Result<Tensor> {
        ops::sum_all(self)
    }
}
