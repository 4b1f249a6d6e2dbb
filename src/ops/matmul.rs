//! Matrix products (shaders/matmul.wgsl): batched `matmul` with a broadcast batch, the
//! PyTorch-layout `linear`, and the raw [`gemm`] launcher the 1x1x1 conv path shares.
//! Every backward is again a GEMM, using the kernel's TRANS_A / TRANS_B variants instead
//! of explicit transposes. Products with few outputs and a long K (weight gradients)
//! split K over more invocations and sum the splits.
use super::broadcast::broadcast_shapes;
use super::matmul_plan::{plan, MatmulPlan};
use super::policy::{log_gemm, Capabilities};
use crate::gpu::{Arg, Gpu, Kernel, Launch};
use crate::tensor::Tensor;
use crate::{Error, Result};

pub static KERNEL: Kernel = Kernel {
    family: "matmul",
    source: include_str!("../../shaders/matmul.wgsl"),
};

/// `matmul_subgroup` and `matmul_subgroup_rows16(_b4)` (shaders/matmul_subgroup.wgsl,
/// appended to matmul.wgsl): a module of its own because it needs SUBGROUP, which not every
/// device has.
pub static KERNEL_SUBGROUP: Kernel = Kernel {
    family: "matmul_subgroup",
    source: concat!(
        include_str!("../../shaders/matmul.wgsl"),
        include_str!("../../shaders/matmul_subgroup.wgsl")
    ),
};

/// Which kernel family runs a product ([`super::matmul_plan`] picks the entry point).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MatmulVariant {
    /// Register-blocked entries: an 8x8 (or 16x8) block of C per invocation, no workgroup
    /// memory, with twins by shape (vec4 stores, one column, K along lanes) and by
    /// capability (A shared across a subgroup). The fast family on CPU adapters.
    Register,
    /// `matmul_tiled`: 64x64 workgroup tiles staged through workgroup memory (GPUs).
    Tiled,
}

impl MatmulVariant {
    /// The variant for this device: by adapter type, or as forced by
    /// [`Gpu::set_kernel_variants`] / `QEMESH_KERNELS` ([`super::policy`]).
    pub fn for_gpu(gpu: &Gpu) -> MatmulVariant {
        if gpu.tiled_kernels() {
            MatmulVariant::Tiled
        } else {
            MatmulVariant::Register
        }
    }
}

/// Where the bias of a [`gemm`] goes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BiasAxis {
    /// `bias[n]` added to every row (Linear).
    Columns,
    /// `bias[m]` added to every column (the 1x1x1 conv `W X`).
    Rows,
}

/// One batched product `C[b] = op(A[b]) op(B[b])` on contiguous operands; op(A) is m x k,
/// op(B) k x n. `trans_a`: A is stored k x m; `trans_b`: B is stored n x k. A broadcast
/// operand holds one matrix used for every batch entry.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Gemm {
    pub batch: usize,
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub trans_a: bool,
    pub trans_b: bool,
    pub a_broadcast: bool,
    pub b_broadcast: bool,
    pub variant: MatmulVariant,
}

impl Gemm {
    /// FLOPs of the product (2 per multiply-add).
    pub fn flops(&self) -> u64 {
        2 * (self.batch * self.m * self.n) as u64 * self.k as u64
    }
}

/// Launch one GEMM into a new tensor of `out_shape` (batch * m * n elements); `bias` with
/// its axis. Checks the operands' element counts against the description.
pub fn gemm(
    a: &Tensor,
    b: &Tensor,
    bias: Option<(&Tensor, BiasAxis)>,
    g: &Gemm,
    out_shape: &[usize],
) -> Result<Tensor> {
    gemm_epilogue(a, b, bias, g, out_shape, None).map(|(c, _)| c)
}

/// [`gemm`] with a leaky ReLU of slope `leaky` asked for in the kernel's epilogue, after the
/// bias: (C, whether it was applied). Only the entry the plan picks for products with B
/// not transposed on 16-row subgroup blocks without K splits applies it
/// ([`super::matmul_plan::MatmulLaunch::leaky_applied`]); for any other product C comes back without it and
/// the caller applies it.
pub fn gemm_epilogue(
    a: &Tensor,
    b: &Tensor,
    bias: Option<(&Tensor, BiasAxis)>,
    g: &Gemm,
    out_shape: &[usize],
    leaky: Option<f32>,
) -> Result<(Tensor, bool)> {
    check_operands(a, b, bias, g, out_shape)?;
    let gpu = a.gpu();
    let caps = Capabilities::of(gpu)?;
    match plan(g, bias.map(|(_, axis)| axis), leaky, &caps)? {
        MatmulPlan::Swapped(t) => {
            // C^T = op(B)^T op(A)^T, then each batch entry transposed; the bias moves to
            // the other axis (an elementwise epilogue commutes with the transpose).
            let swapped_bias = bias.map(|(t, axis)| {
                let other = match axis {
                    BiasAxis::Rows => BiasAxis::Columns,
                    BiasAxis::Columns => BiasAxis::Rows,
                };
                (t, other)
            });
            let (ct, applied) = gemm_epilogue(b, a, swapped_bias, &t, &[g.batch, g.n, g.m], leaky)?;
            let c = super::reshape(&super::permute(&ct, &[0, 2, 1])?, out_shape)?;
            Ok((c, applied))
        }
        MatmulPlan::UntransposedB(t) => {
            // B^T stored once (n x k to k x n), so that the product reads B as vec4s.
            let b_rows = if g.b_broadcast { 1 } else { g.batch };
            let bt = super::permute(&super::reshape(b, &[b_rows, g.n, g.k])?, &[0, 2, 1])?;
            gemm_epilogue(a, &bt, bias, &t, out_shape, leaky)
        }
        MatmulPlan::Empty => {
            let out = Tensor::empty(gpu, &[0])?;
            Ok((super::reshape(&out, out_shape)?, false))
        }
        MatmulPlan::Launch(l) => {
            if log_gemm() {
                eprintln!(
                    "gemm: {g:?}, {} split(s){}",
                    l.splits,
                    if bias.is_some() { ", bias" } else { "" }
                );
            }
            // Split products write [splits, batch, m, n] partials, summed below.
            let out = Tensor::empty(gpu, &[l.splits * g.batch * g.m * g.n])?;
            // Unused bias binding: any read-only buffer (never read with HAS_BIAS off).
            let bias_storage = bias.map_or(a.storage(), |(t, _)| t.storage());
            gpu.launch(&Launch {
                kernel: l.kernel(),
                entry: l.entry,
                constants: &l.constants,
                params: bytemuck::bytes_of(&l.params),
                args: &[
                    Arg::read(a.storage()),
                    Arg::read(b.storage()),
                    Arg::read(bias_storage),
                    Arg::write(out.storage()),
                ],
                workgroups: l.workgroups,
            })?;
            if l.splits == 1 {
                return Ok((super::reshape(&out, out_shape)?, l.leaky_applied));
            }
            let partials = super::reshape(&out, &[l.splits, g.batch * g.m * g.n])?;
            Ok((
                super::reshape(&super::sum(&partials, &[0], false)?, out_shape)?,
                false,
            ))
        }
    }
}

/// The operands' element counts, the output's and the bias's against the description.
fn check_operands(
    a: &Tensor,
    b: &Tensor,
    bias: Option<(&Tensor, BiasAxis)>,
    g: &Gemm,
    out_shape: &[usize],
) -> Result<()> {
    let a_len = g.m * g.k * if g.a_broadcast { 1 } else { g.batch };
    let b_len = g.k * g.n * if g.b_broadcast { 1 } else { g.batch };
    if a.numel() != a_len || b.numel() != b_len {
        return Err(Error::shape(format!(
            "matmul {g:?}: operands of {} and {} elements, expected {a_len} and {b_len}",
            a.numel(),
            b.numel()
        )));
    }
    if out_shape.iter().product::<usize>() != g.batch * g.m * g.n {
        return Err(Error::shape(format!(
            "matmul {g:?}: output shape {out_shape:?} does not hold batch * m * n elements"
        )));
    }
    if let Some((t, axis)) = bias {
        let want = if axis == BiasAxis::Rows { g.m } else { g.n };
        if t.numel() != want {
            return Err(Error::shape(format!(
                "matmul {g:?}: bias of shape {:?}, expected {want} elements ({axis:?})",
                t.shape()
            )));
        }
    }
    Ok(())
}

/// `a @ b` over the last two axes (`[.., m, k] @ [.., k, n]`, both of rank 2 or more) with
/// numpy broadcasting of the batch axes, differentiable; the adapter's variant.
pub fn matmul(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    matmul_with(a, b, MatmulVariant::for_gpu(a.gpu()))
}

/// [`matmul`] with an explicit kernel variant (tests and benches compare both).
pub fn matmul_with(a: &Tensor, b: &Tensor, variant: MatmulVariant) -> Result<Tensor> {
    let (ra, rb) = (a.rank(), b.rank());
    if ra < 2 || rb < 2 {
        return Err(Error::shape(format!(
            "matmul needs operands of rank 2 or more, got {:?} and {:?}",
            a.shape(),
            b.shape()
        )));
    }
    let (m, k) = (a.shape()[ra - 2], a.shape()[ra - 1]);
    let (kb, n) = (b.shape()[rb - 2], b.shape()[rb - 1]);
    if k != kb {
        return Err(Error::shape(format!(
            "matmul {:?} @ {:?}: inner dimensions {k} and {kb} differ",
            a.shape(),
            b.shape()
        )));
    }
    let batch_shape = broadcast_shapes(&a.shape()[..ra - 2], &b.shape()[..rb - 2])
        .map_err(|e| Error::shape(format!("matmul batch axes: {e}")))?;
    let batch: usize = batch_shape.iter().product();
    // The kernel takes a batch stride of 0 or one full matrix per batch entry; an operand
    // broadcast along only some batch axes is expanded first (differentiably).
    let fit = |t: &Tensor, rows: usize, cols: usize| -> Result<(Tensor, bool)> {
        let own = &t.shape()[..t.rank() - 2];
        let own_batch: usize = own.iter().product();
        if own_batch == 1 && batch != 1 {
            return Ok((t.clone(), true));
        }
        if own_batch == batch {
            return Ok((t.clone(), false));
        }
        let mut full = batch_shape.clone();
        full.extend([rows, cols]);
        let lead = full.len() - t.rank();
        let mut padded = vec![1; lead];
        padded.extend_from_slice(t.shape());
        let aligned = super::reshape(t, &padded)?;
        Ok((super::expand(&aligned, &full)?, false))
    };
    let (a, a_broadcast) = fit(a, m, k)?;
    let (b, b_broadcast) = fit(b, k, n)?;
    let g = Gemm {
        batch,
        m,
        n,
        k,
        trans_a: false,
        trans_b: false,
        a_broadcast,
        b_broadcast,
        variant,
    };
    let mut out_shape = batch_shape;
    out_shape.extend([m, n]);
    let out = gemm(&a, &b, None, &g, &out_shape)?;
    Ok(Tensor::from_op(
        out,
        "matmul",
        &[&a, &b],
        move |inputs, _output, grad| {
            let (a, b) = (&inputs[0], &inputs[1]);
            // At most one operand is broadcast: both broadcast means a batch of one.
            let ga = if !a.requires_grad() {
                None
            } else {
                // dA[b] = G[b] B[b]^T, summed over the batch when A was broadcast.
                let t = Gemm {
                    m,
                    n: k,
                    k: n,
                    trans_a: false,
                    trans_b: true,
                    a_broadcast: false,
                    ..g
                };
                let per_batch = gemm(grad, b, None, &t, &[batch, m * k])?;
                let ga = if a_broadcast {
                    super::sum(&per_batch, &[0], false)?
                } else {
                    per_batch
                };
                Some(super::reshape(&ga, a.shape())?)
            };
            let gb = if !b.requires_grad() {
                None
            } else if b_broadcast {
                // dB = sum_b A[b]^T G[b] = A_flat^T G_flat with the batch folded into k:
                // the rows of A and of G are contiguous across batch entries.
                let t = Gemm {
                    batch: 1,
                    m: k,
                    n,
                    k: batch * m,
                    trans_a: true,
                    trans_b: false,
                    a_broadcast: false,
                    b_broadcast: false,
                    ..g
                };
                Some(super::reshape(
                    &gemm(a, grad, None, &t, &[k, n])?,
                    b.shape(),
                )?)
            } else {
                let t = Gemm {
                    m: k,
                    n,
                    k: m,
                    trans_a: true,
                    trans_b: false,
                    b_broadcast: false,
                    ..g
                };
                Some(super::reshape(
                    &gemm(a, grad, None, &t, &[batch, k * n])?,
                    b.shape(),
                )?)
            };
            Ok(vec![ga, gb])
        },
    ))
}

/// PyTorch `Linear`: `y = x w^T + bias` for `x [.., in]`, `w [out, in]`, `bias [out]`;
/// differentiable in all three; the adapter's variant.
pub fn linear(x: &Tensor, w: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    linear_with(x, w, bias, MatmulVariant::for_gpu(x.gpu()))
}

/// `leaky_relu(linear(x, w, bias), slope)` in one op ([`linear_leaky_relu_with`]).
pub fn linear_leaky_relu(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    slope: f32,
) -> Result<Tensor> {
    linear_leaky_relu_with(x, w, bias, slope, MatmulVariant::for_gpu(x.gpu()))
}

/// [`linear`] with an explicit kernel variant.
pub fn linear_with(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    variant: MatmulVariant,
) -> Result<Tensor> {
    let lp = LinearProduct::new(x, w, bias, variant)?;
    let out = gemm(
        x,
        w,
        bias.map(|b| (b, BiasAxis::Columns)),
        &lp.g,
        &lp.out_shape,
    )?;
    let mut inputs = vec![x, w];
    inputs.extend(bias);
    Ok(Tensor::from_op(
        out,
        "linear",
        &inputs,
        move |inputs, _, grad| lp.backward(inputs, grad),
    ))
}

/// `leaky_relu(linear(x, w, bias), slope)` as one op: the leaky ReLU runs in the product's
/// epilogue where the planned kernel has one ([`gemm_epilogue`]), saving a pass that reads and writes the activation; elsewhere
/// it runs after the product. The backward needs only the output: for a slope >= 0 the
/// output is positive exactly where the product is (a negative slope runs as the two ops).
pub fn linear_leaky_relu_with(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    slope: f32,
    variant: MatmulVariant,
) -> Result<Tensor> {
    if slope.is_nan() || slope < 0.0 {
        return super::elementwise::leaky_relu(&linear_with(x, w, bias, variant)?, slope);
    }
    let lp = LinearProduct::new(x, w, bias, variant)?;
    let (c, applied) = gemm_epilogue(
        x,
        w,
        bias.map(|b| (b, BiasAxis::Columns)),
        &lp.g,
        &lp.out_shape,
        Some(slope),
    )?;
    let leaky = super::elementwise::Unary::LeakyRelu(slope);
    let out = if applied {
        c
    } else {
        super::elementwise::unary_raw(leaky, &c)?
    };
    let mut inputs = vec![x, w];
    inputs.extend(bias);
    Ok(Tensor::from_op(
        out,
        "linear_leaky_relu",
        &inputs,
        move |inputs, y, grad| {
            // d/dz leaky(z) from y: 1 where y > 0, else the slope
            let g_pre = super::elementwise::unary_backward(leaky, y, y, grad)?;
            lp.backward(inputs, &g_pre)
        },
    ))
}

/// A Linear's product `x w^T` on validated shapes, and its backward.
struct LinearProduct {
    g: Gemm,
    rows: usize,
    in_f: usize,
    out_f: usize,
    out_shape: Vec<usize>,
}

impl LinearProduct {
    fn new(
        x: &Tensor,
        w: &Tensor,
        bias: Option<&Tensor>,
        variant: MatmulVariant,
    ) -> Result<LinearProduct> {
        if x.rank() < 1 || w.rank() != 2 {
            return Err(Error::shape(format!(
                "linear needs x [.., in] and w [out, in], got {:?} and {:?}",
                x.shape(),
                w.shape()
            )));
        }
        let (out_f, in_f) = (w.shape()[0], w.shape()[1]);
        if x.shape()[x.rank() - 1] != in_f {
            return Err(Error::shape(format!(
                "linear: x {:?} has {} input features, w {:?} takes {in_f}",
                x.shape(),
                x.shape()[x.rank() - 1],
                w.shape()
            )));
        }
        if let Some(b) = bias {
            if b.shape() != [out_f] {
                return Err(Error::shape(format!(
                    "linear: bias of shape {:?}, expected [{out_f}]",
                    b.shape()
                )));
            }
        }
        let rows = x.numel() / in_f.max(1);
        let g = Gemm {
            batch: 1,
            m: rows,
            n: out_f,
            k: in_f,
            trans_a: false,
            trans_b: true,
            a_broadcast: false,
            b_broadcast: false,
            variant,
        };
        let mut out_shape = x.shape().to_vec();
        *out_shape.last_mut().expect("rank >= 1") = out_f;
        Ok(LinearProduct {
            g,
            rows,
            in_f,
            out_f,
            out_shape,
        })
    }

    /// Gradients of (x, w[, bias]) from the gradient of the product's output.
    fn backward(&self, inputs: &[Tensor], grad: &Tensor) -> Result<Vec<Option<Tensor>>> {
        let (x, w) = (&inputs[0], &inputs[1]);
        let (g, rows, in_f, out_f) = (self.g, self.rows, self.in_f, self.out_f);
        // dx = G w: [rows, out] [out, in]
        let gx = x
            .requires_grad()
            .then(|| {
                let t = Gemm {
                    m: rows,
                    n: in_f,
                    k: out_f,
                    trans_b: false,
                    ..g
                };
                gemm(grad, w, None, &t, x.shape())
            })
            .transpose()?;
        // dw = G^T x: [out, rows] [rows, in]
        let gw = w
            .requires_grad()
            .then(|| {
                let t = Gemm {
                    m: out_f,
                    n: in_f,
                    k: rows,
                    trans_a: true,
                    trans_b: false,
                    ..g
                };
                gemm(grad, x, None, &t, w.shape())
            })
            .transpose()?;
        let mut grads = vec![gx, gw];
        if let Some(b) = inputs.get(2) {
            let gb = b
                .requires_grad()
                .then(|| {
                    let flat = super::reshape(grad, &[rows, out_f])?;
                    super::sum(&flat, &[0], false)
                })
                .transpose()?;
            grads.push(gb);
        }
        Ok(grads)
    }
}
