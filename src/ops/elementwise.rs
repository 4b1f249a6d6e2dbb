//! Elementwise ops (shaders/elementwise.wgsl): binary arithmetic with numpy broadcasting,
//! scalar ops and unary activations, each with its backward. This file is the worked
//! example of a kernel family: a params struct, a launcher per entry point, and
//! `Tensor::from_op` with a backward made of GPU ops.
use bytemuck::{Pod, Zeroable};

/// numpy broadcasting of two shapes ([`super::broadcast`], also reachable here).
pub use super::broadcast::broadcast_shapes;
use super::broadcast::broadcast_strides;
use super::MAX_RANK;
use crate::gpu::{workgroups_for, Arg, Gpu, Kernel, Launch};
use crate::tensor::Tensor;
use crate::{Error, Result};

pub static KERNEL: Kernel = Kernel {
    family: "elementwise",
    source: include_str!("../../shaders/elementwise.wgsl"),
};

const WG: usize = 256;
const ITEMS: usize = 4;

/// Mirrors `ElementwiseParams` in the WGSL.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ElementwiseParams {
    n: u32,
    rank: u32,
    alpha: f32,
    beta: f32,
    a_strides: [u32; MAX_RANK],
    b_strides: [u32; MAX_RANK],
}

impl ElementwiseParams {
    fn flat(n: usize, alpha: f32) -> Self {
        ElementwiseParams {
            n: n as u32,
            alpha,
            ..Zeroable::zeroed()
        }
    }
}

/// `dims`: the output dims, only for a broadcasting binary op (shape-specialized pipeline);
/// `extra`: more override constants (the vec4 entries' splat flags).
fn run(
    gpu: &Gpu,
    entry: &'static str,
    op: u32,
    dims: Option<&[usize]>,
    extra: &[(&'static str, f64)],
    params: &ElementwiseParams,
    args: &[Arg<'_>],
) -> Result<()> {
    let mut constants = vec![
        ("WG", WG as f64),
        ("ITEMS", ITEMS as f64),
        ("OP", op as f64),
        ("BROADCAST", if dims.is_some() { 1.0 } else { 0.0 }),
    ];
    if let Some(dims) = dims {
        constants.extend(super::dim_constants(dims));
    }
    constants.extend_from_slice(extra);
    gpu.launch(&Launch {
        kernel: &KERNEL,
        entry,
        constants: &constants,
        params: bytemuck::bytes_of(params),
        args,
        workgroups: workgroups_for(params.n as usize, WG * ITEMS),
    })
}

/// Whether every tensor of an op can be read as vec4 elements: sizes a multiple of 4 (so
/// that each binding is whole vec4s).
fn all_vec4(tensors: &[&Tensor]) -> bool {
    tensors.iter().all(|t| t.numel() % 4 == 0)
}

/// Write `value` into every element of `t` (in place; used by `Tensor::full`), as vec4
/// stores where `t` is whole vec4s (3x the scalar stores' GB/s on lavapipe).
pub fn fill_into(t: &Tensor, value: f32) -> Result<()> {
    if t.numel() == 0 {
        return Ok(());
    }
    let vec4 = all_vec4(&[t]);
    let p = ElementwiseParams::flat(if vec4 { t.numel() / 4 } else { t.numel() }, value);
    run(
        t.gpu(),
        if vec4 { "fill_vec4" } else { "fill" },
        0,
        None,
        &[],
        &p,
        &[Arg::write(t.storage())],
    )
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BinaryOp {
    Add = 0,
    Sub = 1,
    Mul = 2,
    Div = 3,
    Maximum = 4,
    Minimum = 5,
    /// `1.0` where `a >= b`, else `0.0` (not differentiable: the selection mask of
    /// `Maximum` and `Minimum`'s backward).
    GreaterEqual = 6,
}

/// Forward only (no node): `op(a, b)` with broadcasting.
pub fn binary_raw(op: BinaryOp, a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let shape =
        broadcast_shapes(a.shape(), b.shape()).map_err(|e| Error::shape(format!("{op:?}: {e}")))?;
    let gpu = a.gpu();
    let out = Tensor::empty(gpu, &shape)?;
    if out.numel() == 0 {
        return Ok(out);
    }
    let what = format!("{op:?}");
    let operands = [
        super::contiguous_strides(&shape),
        broadcast_strides(a.shape(), &shape),
        broadcast_strides(b.shape(), &shape),
    ];
    let (dims, strides) = super::collapse_dims(&shape, &operands);
    let broadcast = strides[1] != strides[0] || strides[2] != strides[0];
    // vec4 when whole vec4s line up: the innermost collapsed dim a multiple of 4 and each
    // operand either contiguous along it (stride 1; its other strides are then multiples
    // of that dim) or constant along it (stride 0, read as a splat).
    let inner = dims.len().checked_sub(1);
    let vec4 = all_vec4(&[&out, a, b])
        && match inner {
            None => true,
            Some(d) => !broadcast || (dims[d] % 4 == 0 && strides[1][d] <= 1 && strides[2][d] <= 1),
        };
    let splat = |k: usize| inner.is_some_and(|d| strides[k][d] == 0);
    let p = ElementwiseParams {
        n: if vec4 { out.numel() / 4 } else { out.numel() } as u32,
        rank: dims.len() as u32,
        alpha: 0.0,
        beta: 0.0,
        a_strides: super::pack_reversed(&strides[1], &what)?,
        b_strides: super::pack_reversed(&strides[2], &what)?,
    };
    let extra: &[(&'static str, f64)] = if vec4 && broadcast {
        &[
            ("A_SPLAT", splat(1) as u8 as f64),
            ("B_SPLAT", splat(2) as u8 as f64),
        ]
    } else {
        &[]
    };
    run(
        gpu,
        if vec4 { "binary_vec4" } else { "binary" },
        op as u32,
        broadcast.then_some(dims.as_slice()),
        extra,
        &p,
        &[
            Arg::write(out.storage()),
            Arg::read(a.storage()),
            Arg::read(b.storage()),
        ],
    )?;
    Ok(out)
}

/// `a op b` with numpy broadcasting, differentiable. The backward sums each gradient over
/// the dims its input was broadcast along ([`super::reduce::sum_to_shape`]).
pub fn binary(op: BinaryOp, a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let out = binary_raw(op, a, b)?;
    Ok(Tensor::from_op(
        out,
        binary_name(op),
        &[a, b],
        move |inputs, output, g| {
            let (a, b) = (&inputs[0], &inputs[1]);
            let to_a = |t: Tensor| super::reduce::sum_to_shape(&t, a.shape());
            let to_b = |t: Tensor| super::reduce::sum_to_shape(&t, b.shape());
            let (ga, gb) = match op {
                BinaryOp::Add => (to_a(g.clone())?, to_b(g.clone())?),
                BinaryOp::Sub => (to_a(g.clone())?, to_b(neg(g)?)?),
                BinaryOp::Mul => (to_a(mul(g, b)?)?, to_b(mul(g, a)?)?),
                // d(a/b)/db = -a/b² = -(a/b)/b
                BinaryOp::Div => {
                    let g_over_b = div(g, b)?;
                    let gb = neg(&mul(&g_over_b, output)?)?;
                    (to_a(g_over_b)?, to_b(gb)?)
                }
                // The gradient goes to the operand selected (to a on a tie).
                BinaryOp::Maximum | BinaryOp::Minimum => {
                    let picks_a = if op == BinaryOp::Maximum {
                        binary_raw(BinaryOp::GreaterEqual, a, b)?
                    } else {
                        binary_raw(BinaryOp::GreaterEqual, b, a)?
                    };
                    let ga = mul(g, &picks_a)?;
                    (to_a(ga.clone())?, to_b(sub(g, &ga)?)?)
                }
                BinaryOp::GreaterEqual => {
                    return Err(Error::input("greater_equal is a mask: it has no gradient"))
                }
            };
            Ok(vec![
                a.requires_grad().then_some(ga),
                b.requires_grad().then_some(gb),
            ])
        },
    ))
}

fn binary_name(op: BinaryOp) -> &'static str {
    match op {
        BinaryOp::Add => "add",
        BinaryOp::Sub => "sub",
        BinaryOp::Mul => "mul",
        BinaryOp::Div => "div",
        BinaryOp::Maximum => "maximum",
        BinaryOp::Minimum => "minimum",
        BinaryOp::GreaterEqual => "greater_equal",
    }
}

pub fn add(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    binary(BinaryOp::Add, a, b)
}
pub fn sub(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    binary(BinaryOp::Sub, a, b)
}
pub fn mul(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    binary(BinaryOp::Mul, a, b)
}
/// The larger of `a` and `b` elementwise (broadcasting); the gradient goes to the larger
/// (to `a` on a tie).
pub fn maximum(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    binary(BinaryOp::Maximum, a, b)
}
/// The smaller of `a` and `b` elementwise (broadcasting); the gradient goes to the smaller
/// (to `a` on a tie).
pub fn minimum(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    binary(BinaryOp::Minimum, a, b)
}
/// `1.0` where `a >= b`, else `0.0` (broadcasting; no gradient).
pub fn greater_equal(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    binary_raw(BinaryOp::GreaterEqual, a, b)
}
pub fn div(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    binary(BinaryOp::Div, a, b)
}

/// Unary functions; the discriminant is the WGSL `OP` code.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Unary {
    Silu,
    /// max(x, 0) + slope * min(x, 0)
    LeakyRelu(f32),
    Sigmoid,
    Tanh,
    Softplus,
    Exp,
    Log,
    Sqrt,
    Square,
    Neg,
    Abs,
    AddScalar(f32),
    MulScalar(f32),
}

impl Unary {
    fn code_and_alpha(self) -> (u32, f32) {
        match self {
            Unary::Silu => (0, 0.0),
            Unary::LeakyRelu(s) => (1, s),
            Unary::Sigmoid => (2, 0.0),
            Unary::Tanh => (3, 0.0),
            Unary::Softplus => (4, 0.0),
            Unary::Exp => (5, 0.0),
            Unary::Log => (6, 0.0),
            Unary::Sqrt => (7, 0.0),
            Unary::Square => (8, 0.0),
            Unary::Neg => (9, 0.0),
            Unary::Abs => (10, 0.0),
            Unary::AddScalar(s) => (11, s),
            Unary::MulScalar(s) => (12, s),
        }
    }
    fn name(self) -> &'static str {
        match self {
            Unary::Silu => "silu",
            Unary::LeakyRelu(_) => "leaky_relu",
            Unary::Sigmoid => "sigmoid",
            Unary::Tanh => "tanh",
            Unary::Softplus => "softplus",
            Unary::Exp => "exp",
            Unary::Log => "log",
            Unary::Sqrt => "sqrt",
            Unary::Square => "square",
            Unary::Neg => "neg",
            Unary::Abs => "abs",
            Unary::AddScalar(_) => "add_scalar",
            Unary::MulScalar(_) => "mul_scalar",
        }
    }
}

/// Forward only (no node).
pub fn unary_raw(f: Unary, x: &Tensor) -> Result<Tensor> {
    let out = Tensor::empty(x.gpu(), x.shape())?;
    if out.numel() == 0 {
        return Ok(out);
    }
    let (code, alpha) = f.code_and_alpha();
    let vec4 = all_vec4(&[x]);
    let p = ElementwiseParams::flat(if vec4 { x.numel() / 4 } else { x.numel() }, alpha);
    run(
        x.gpu(),
        if vec4 { "unary_vec4" } else { "unary" },
        code,
        None,
        &[],
        &p,
        &[Arg::write(out.storage()), Arg::read(x.storage())],
    )?;
    Ok(out)
}

/// `grad_x = grad_y * f'(x)` in one kernel (it reads x and y = f(x)).
pub fn unary_backward(f: Unary, x: &Tensor, y: &Tensor, grad_y: &Tensor) -> Result<Tensor> {
    let out = Tensor::empty(x.gpu(), x.shape())?;
    if out.numel() == 0 {
        return Ok(out);
    }
    let (code, alpha) = f.code_and_alpha();
    if y.numel() != x.numel() || grad_y.numel() != x.numel() {
        return Err(Error::shape(format!(
            "{} backward: x {:?}, y {:?}, grad {:?}",
            f.name(),
            x.shape(),
            y.shape(),
            grad_y.shape()
        )));
    }
    let vec4 = all_vec4(&[x]);
    let p = ElementwiseParams::flat(if vec4 { x.numel() / 4 } else { x.numel() }, alpha);
    run(
        x.gpu(),
        if vec4 {
            "unary_backward_vec4"
        } else {
            "unary_backward"
        },
        code,
        None,
        &[],
        &p,
        &[
            Arg::write(out.storage()),
            Arg::read(x.storage()),
            Arg::read(y.storage()),
            Arg::read(grad_y.storage()),
        ],
    )?;
    Ok(out)
}

/// `f(x)`, differentiable.
pub fn unary(f: Unary, x: &Tensor) -> Result<Tensor> {
    let out = unary_raw(f, x)?;
    Ok(Tensor::from_op(
        out,
        f.name(),
        &[x],
        move |inputs, output, g| Ok(vec![Some(unary_backward(f, &inputs[0], output, g)?)]),
    ))
}

pub fn silu(x: &Tensor) -> Result<Tensor> {
    unary(Unary::Silu, x)
}
pub fn leaky_relu(x: &Tensor, slope: f32) -> Result<Tensor> {
    unary(Unary::LeakyRelu(slope), x)
}
pub fn sigmoid(x: &Tensor) -> Result<Tensor> {
    unary(Unary::Sigmoid, x)
}
pub fn tanh(x: &Tensor) -> Result<Tensor> {
    unary(Unary::Tanh, x)
}
pub fn softplus(x: &Tensor) -> Result<Tensor> {
    unary(Unary::Softplus, x)
}
pub fn exp(x: &Tensor) -> Result<Tensor> {
    unary(Unary::Exp, x)
}
pub fn log(x: &Tensor) -> Result<Tensor> {
    unary(Unary::Log, x)
}
pub fn sqrt(x: &Tensor) -> Result<Tensor> {
    unary(Unary::Sqrt, x)
}
pub fn square(x: &Tensor) -> Result<Tensor> {
    unary(Unary::Square, x)
}
pub fn neg(x: &Tensor) -> Result<Tensor> {
    unary(Unary::Neg, x)
}
pub fn abs(x: &Tensor) -> Result<Tensor> {
    unary(Unary::Abs, x)
}
pub fn add_scalar(x: &Tensor, s: f32) -> Result<Tensor> {
    unary(Unary::AddScalar(s), x)
}
pub fn mul_scalar(x: &Tensor, s: f32) -> Result<Tensor> {
    unary(Unary::MulScalar(s), x)
}

/// The params structs of this file and the kernel modules they mirror (checked against
/// the WGSL by `gpu::params_layout`).
#[cfg(test)]
pub(crate) fn params_mirrors() -> Vec<crate::gpu::params_layout::Mirror> {
    vec![crate::gpu::params_layout::mirror!(
        KERNEL,
        ElementwiseParams {
            n,
            rank,
            alpha,
            beta,
            a_strides,
            b_strides
        }
    )]
}
