//! Scalar losses (shaders/loss.wgsl), each a mean over elements and differentiable in both
//! inputs: MSE, L1, BCE with logits, and the KL divergence of a diagonal Gaussian to N(0, I).
//!
//! Reduction: **mean over every element** (for the KL as well: docs/model.md states the KL
//! weight per element, so `kl_normal` is `0.5 · Σ(μ² + e^logvar − 1 − logvar) / numel`).
//! The weighted forms ([`weighted_loss`]) compute `Σ w·term / Σ w`, the masked mean the QEM
//! losses need (w = 1 on active cells, 0 elsewhere); an all-zero weight gives loss 0 and zero
//! gradients, not NaN. Weights are not differentiated.
use bytemuck::{Pod, Zeroable};

use crate::gpu::{workgroups_for, Arg, Gpu, Kernel, Launch, Workgroups};
use crate::tensor::Tensor;
use crate::{Error, Result};

pub static KERNEL: Kernel = Kernel {
    family: "loss",
    source: include_str!("../../shaders/loss.wgsl"),
};

/// Must match the WGSL's `shared_sums` length.
const WG: usize = 256;
const ITEMS: usize = 32;

/// Mirrors `LossParams` in the WGSL.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct LossParams {
    n: u32,
    partials: u32,
    pad0: u32,
    pad1: u32,
}

/// Which elementwise term is averaged; `a` and `b` are the two inputs of [`weighted_loss`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Loss {
    /// `(a − b)²`, a = prediction, b = target.
    Mse,
    /// `|a − b|`; the gradient at `a == b` is 0.
    L1,
    /// Binary cross-entropy of logits a against targets b in [0, 1], in the overflow-free
    /// form `max(a, 0) − a·b + log(1 + e^−|a|)`.
    BceWithLogits,
    /// `0.5 (a² + e^b − 1 − b)`: KL(N(a, e^b) ‖ N(0, 1)) per element, a = μ, b = log σ².
    KlNormal,
}

impl Loss {
    fn code(self) -> f64 {
        match self {
            Loss::Mse => 0.0,
            Loss::L1 => 1.0,
            Loss::BceWithLogits => 2.0,
            Loss::KlNormal => 3.0,
        }
    }
    fn name(self) -> &'static str {
        match self {
            Loss::Mse => "mse",
            Loss::L1 => "l1",
            Loss::BceWithLogits => "bce_with_logits",
            Loss::KlNormal => "kl_normal",
        }
    }
}

/// Mean squared error.
pub fn mse(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    weighted_loss(Loss::Mse, pred, target, None)
}
/// Mean absolute error.
pub fn l1(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    weighted_loss(Loss::L1, pred, target, None)
}
/// Mean binary cross-entropy of `logits` against `targets` (numerically stable).
pub fn bce_with_logits(logits: &Tensor, targets: &Tensor) -> Result<Tensor> {
    weighted_loss(Loss::BceWithLogits, logits, targets, None)
}
/// KL(N(mu, exp(logvar)) ‖ N(0, I)), averaged per element.
pub fn kl_normal(mu: &Tensor, logvar: &Tensor) -> Result<Tensor> {
    weighted_loss(Loss::KlNormal, mu, logvar, None)
}

fn check_same(what: &str, role: &str, a: &Tensor, t: &Tensor) -> Result<()> {
    if a.shape() != t.shape() {
        return Err(Error::shape(format!(
            "{what}: {role} has shape {:?}, the first input {:?} (shapes must be equal)",
            t.shape(),
            a.shape()
        )));
    }
    Ok(())
}

fn constants(kind: Loss, weighted: bool, which: f64) -> [(&'static str, f64); 5] {
    [
        ("WG", WG as f64),
        ("ITEMS", ITEMS as f64),
        ("KIND", kind.code()),
        ("WEIGHTED", if weighted { 1.0 } else { 0.0 }),
        ("WHICH", which),
    ]
}

/// The mean of `kind`'s term over all elements of `a`, `b` (equal shapes), or the
/// `weight`-weighted mean `Σ w·term / Σ w` (weight of the same shape). Returns a scalar
/// (shape `[]`) differentiable in `a` and `b`.
pub fn weighted_loss(
    kind: Loss,
    a: &Tensor,
    b: &Tensor,
    weight: Option<&Tensor>,
) -> Result<Tensor> {
    let what = kind.name();
    check_same(what, "the second input", a, b)?;
    if let Some(w) = weight {
        check_same(what, "the weight", a, w)?;
    }
    let n = a.numel();
    if n == 0 {
        return Err(Error::shape(format!("{what}: empty input {:?}", a.shape())));
    }
    let n32 = u32::try_from(n).map_err(|_| Error::shape(format!("{what}: {n} elements")))?;
    let gpu = a.gpu();
    let partials = n.div_ceil(WG * ITEMS);
    let p = LossParams {
        n: n32,
        partials: partials as u32,
        pad0: 0,
        pad1: 0,
    };
    let consts = constants(kind, weight.is_some(), 0.0);
    let w_storage = weight.unwrap_or(a).storage();
    let sums = Tensor::empty(gpu, &[partials, 2])?;
    gpu.launch(&Launch {
        kernel: &KERNEL,
        entry: "loss_partials",
        constants: &consts,
        params: bytemuck::bytes_of(&p),
        args: &[
            Arg::write(sums.storage()),
            Arg::read(a.storage()),
            Arg::read(b.storage()),
            Arg::read(w_storage),
        ],
        workgroups: Workgroups::Linear(partials as u32),
    })?;
    // Element 0 is the loss, element 1 the denominator the backward divides by; the
    // scalar tensor is a view of element 0.
    let result = Tensor::empty(gpu, &[2])?;
    gpu.launch(&Launch {
        kernel: &KERNEL,
        entry: "loss_finish",
        constants: &consts,
        params: bytemuck::bytes_of(&p),
        args: &[Arg::write(result.storage()), Arg::read(sums.storage())],
        workgroups: Workgroups::Linear(1),
    })?;
    let out = result.view_as(&[]);
    let weight = weight.cloned();
    Ok(Tensor::from_op(
        out,
        what,
        &[a, b],
        move |inputs, output, g| {
            let (a, b) = (&inputs[0], &inputs[1]);
            let grad = |which: f64| -> Result<Tensor> {
                loss_grad(kind, a, b, weight.as_ref(), output, g, which, p)
            };
            Ok(vec![
                a.requires_grad().then(|| grad(0.0)).transpose()?,
                b.requires_grad().then(|| grad(1.0)).transpose()?,
            ])
        },
    ))
}

#[allow(clippy::too_many_arguments)]
fn loss_grad(
    kind: Loss,
    a: &Tensor,
    b: &Tensor,
    weight: Option<&Tensor>,
    forward: &Tensor,
    upstream: &Tensor,
    which: f64,
    p: LossParams,
) -> Result<Tensor> {
    let gpu: &Gpu = a.gpu();
    let out = Tensor::empty(gpu, a.shape())?;
    gpu.launch(&Launch {
        kernel: &KERNEL,
        entry: "loss_grad",
        constants: &constants(kind, weight.is_some(), which),
        params: bytemuck::bytes_of(&p),
        args: &[
            Arg::write(out.storage()),
            Arg::read(a.storage()),
            Arg::read(b.storage()),
            Arg::read(weight.unwrap_or(a).storage()),
            Arg::read(forward.storage()),
            Arg::read(upstream.storage()),
        ],
        workgroups: workgroups_for(a.numel(), WG * ITEMS),
    })?;
    Ok(out)
}

/// The params structs of this file and the kernel modules they mirror (checked against
/// the WGSL by `gpu::params_layout`).
#[cfg(test)]
pub(crate) fn params_mirrors() -> Vec<crate::gpu::params_layout::Mirror> {
    vec![crate::gpu::params_layout::mirror!(
        KERNEL,
        LossParams {
            n,
            partials,
            pad0,
            pad1
        }
    )]
}
