//! 3D convolution (shaders/conv3d.wgsl): `conv3d` on [batch, channels, x, y, z] with a
//! PyTorch-layout weight [c_out, c_in, k, k, k], zero padding, stride 1 or 2, kernel 1-4,
//! differentiable in the input, the weight and the bias.
//!
//! Each pass is a weight (or gradient) repack followed by a register-blocked kernel (the
//! input gradient of a stride-1 conv is the forward kernel on the flipped weight); the
//! pipelines are specialised by (kernel, stride, padding) through override constants, so
//! the tap loops unroll. The weight gradient is split-K over output rows (no atomics)
//! and reduced by a second kernel. A 1x1x1 conv with stride 1 and no padding is a GEMM
//! and may run on the matmul kernel ([`POINTWISE_VIA_MATMUL`]). On GPUs the three passes
//! run as workgroup-tiled implicit GEMMs instead ([`Conv3dVariant`], conv3d_tiled.rs).
pub use super::conv3d_plan::weight_grad_splits;
use super::conv3d_plan::{
    is_pointwise, plan_backward_bias, plan_backward_input, plan_backward_weight, plan_forward,
    plan_forward_repack, route, BackwardInputPlan, Conv3dRoute, ConvLaunch, WIN_MAX, Z_MAX,
};
use super::conv3d_tiled;
use super::matmul::{gemm, BiasAxis, Gemm, MatmulVariant};
use super::policy::Capabilities;
pub use super::reference::Conv3dShape;
use crate::gpu::{Arg, Kernel, Launch};
use crate::tensor::Tensor;
use crate::{Error, Result};

/// conv3d.wgsl with shaders/conv3d_subgroup.wgsl appended: forward and backward-input with
/// the weights, backward-weight with the output gradient shared across each subgroup. A
/// module of its own because it needs SUBGROUP, which not every device has.
pub static KERNEL_SUBGROUP: Kernel = Kernel {
    family: "conv3d_subgroup",
    source: concat!(
        include_str!("../../shaders/conv3d.wgsl"),
        include_str!("../../shaders/conv3d_subgroup.wgsl")
    ),
};

pub static KERNEL: Kernel = Kernel {
    family: "conv3d",
    source: include_str!("../../shaders/conv3d.wgsl"),
};

/// Route k=1, stride 1, pad 0 convs to the matmul kernels (`conv3d_plan::route`): they
/// run faster there in all three passes (docs/lavapipe.md).
pub const POINTWISE_VIA_MATMUL: bool = true;

/// Which kernels run the k > 1 convs (the 1x1x1 ones go to the matmul kernel's variant).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Conv3dVariant {
    /// conv3d.wgsl: register blocks over channels, y rows and z runs, no workgroup memory;
    /// the fast one on CPU adapters (lavapipe).
    Register,
    /// conv3d_tiled.wgsl: implicit GEMMs on 16 TM x 64 workgroup tiles (real GPUs).
    Tiled,
}

impl Conv3dVariant {
    /// The variant for this device, as for the matmul kernel: by adapter type, or as
    /// forced by [`crate::gpu::Gpu::set_kernel_variants`] / `QEMESH_KERNELS`.
    pub fn for_gpu(gpu: &crate::gpu::Gpu) -> Conv3dVariant {
        if gpu.tiled_kernels() {
            Conv3dVariant::Tiled
        } else {
            Conv3dVariant::Register
        }
    }
}

/// Why the kernels cannot run `kernel` / `stride` / `pad`, or None when they can: kernel
/// 1-4, stride 1-2, and padding small enough that the private z windows fit.
pub fn unsupported(kernel: usize, stride: usize, pad: usize) -> Option<String> {
    let ok_ks = (1..=4).contains(&kernel) && (1..=2).contains(&stride);
    if ok_ks && pad < kernel + 4 {
        let forward = (Z_MAX - 1) * stride + kernel;
        let lo = (pad + stride * kernel + 1 - kernel) as isize / stride as isize - kernel as isize;
        let hi = ((Z_MAX - 1 + pad) / stride) as isize;
        let backward = (hi - lo + 1) as usize;
        if forward <= WIN_MAX && backward <= WIN_MAX {
            return None;
        }
    }
    Some(format!(
        "conv3d kernel {kernel} stride {stride} padding {pad} is outside the supported set \
         (kernel 1-4, stride 1-2, small padding)"
    ))
}

/// The shape of `conv3d(x, w, stride, padding)`, validated.
pub fn conv3d_shape(x: &Tensor, w: &Tensor, stride: usize, padding: usize) -> Result<Conv3dShape> {
    let (xs, ws) = (x.shape(), w.shape());
    if xs.len() != 5 || ws.len() != 5 {
        return Err(Error::shape(format!(
            "conv3d needs x [batch, c_in, x, y, z] and w [c_out, c_in, k, k, k], got {xs:?} and {ws:?}"
        )));
    }
    if ws[1] != xs[1] || ws[2] != ws[3] || ws[3] != ws[4] {
        return Err(Error::shape(format!(
            "conv3d: weight {ws:?} does not fit input {xs:?} (needs [c_out, {}, k, k, k])",
            xs[1]
        )));
    }
    if let Some(problem) = unsupported(ws[2], stride, padding) {
        return Err(Error::shape(problem));
    }
    let shape = Conv3dShape {
        batch: xs[0],
        c_in: xs[1],
        c_out: ws[0],
        in_dims: [xs[2], xs[3], xs[4]],
        kernel: ws[2],
        stride,
        pad: padding,
    };
    if let Some(problem) = shape.problem() {
        return Err(Error::shape(problem));
    }
    Ok(shape)
}

fn out_shape(s: &Conv3dShape) -> Vec<usize> {
    let o = s.out_dims();
    vec![s.batch, s.c_out, o[0], o[1], o[2]]
}

/// Compile the family without wgpu's runtime bounds checks.
fn trust(x: &Tensor) {
    // SAFETY: every entry point returns for indices past its element or invocation count,
    // clamps every activation read to the tensor's extent (the z windows clamp, the x / y
    // taps skip or clamp rows outside; the channels-last pack and the weight repacks clamp
    // their padding channels), and reads the packed weights / channels-last gradient,
    // sized here from the same shape (tests/ops_conv3d.rs: odd sizes and channel counts).
    // The few-pair weight gradient reads gy channels-first at clamped channels and x at
    // clamped z (row 0 for rows outside), both sized from the same shape; its x4 twin reads
    // gy as the vec4s of whole rows (out_z a multiple of 4, quads below out_z / 4). The
    // bias gradient's vec4 twin reads each channel's voxels / 4 vec4s (voxels a multiple of 4),
    // the splits' vec4 reduce count / 4 vec4s of each split (split sizes multiples of 8).
    // The subgroup family holds the same entry points plus four that differ only in
    // which lane loads each shared value (the same indices, x indices clamped); the
    // forward's x4 twin reads x as vec4s at clamped vec4 indices of a row whose length is
    // a multiple of 4, into a window array longer than its last write; its scalar-window
    // twin reads x's vec4 view at indices clamped to the view's length into an array of
    // XA_MAX floats, at least the longest window's loads (10 vec4s for 34 floats + 3).
    unsafe {
        x.gpu().trust_kernel_family(KERNEL.family);
        x.gpu().trust_kernel_family(KERNEL_SUBGROUP.family);
    }
}

/// Record one planned dispatch.
fn launch(x: &Tensor, l: &ConvLaunch, args: &[Arg<'_>]) -> Result<()> {
    x.gpu().launch(&Launch {
        kernel: l.kernel(),
        entry: l.entry,
        constants: &l.constants,
        params: bytemuck::bytes_of(&l.params),
        args,
        workgroups: l.workgroups,
    })
}

/// Forward on the conv kernels: y = conv3d(x, w) (+ bias). No graph.
pub fn forward_raw(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    s: &Conv3dShape,
) -> Result<Tensor> {
    trust(x);
    let repack = plan_forward_repack(s);
    let packed = packed_weight(w, &repack, s)?;
    forward_packed(x, &packed, bias, s)
}

/// `w` repacked by the planned `repack` (four floats per invocation), or the repack kept on the weight's buffer since its contents
/// last changed ([`Storage::derived`]): sampling runs every conv many times on the same
/// weights, so it repacks each once; training updates the weights every step and repacks
/// as before.
///
/// [`Storage::derived`]: crate::gpu::Storage::derived
fn packed_weight(w: &Tensor, repack: &ConvLaunch, s: &Conv3dShape) -> Result<Tensor> {
    let flip = repack
        .constants
        .iter()
        .any(|&(name, v)| name == "FLIP_TAPS" && v != 0.0);
    let key = (repack.entry, [s.c_in, s.c_out, s.kernel, usize::from(flip)]);
    let writes = w.storage().writes();
    if let Some(packed) = w.storage().derived::<Tensor>(&key) {
        return Ok(packed);
    }
    let packed = Tensor::empty(w.gpu(), &[repack.invocations * 4])?;
    launch(
        w,
        repack,
        &[Arg::read(w.storage()), Arg::write(packed.storage())],
    )?;
    w.storage().set_derived(key, packed.clone(), writes);
    Ok(packed)
}

/// The forward's kernel on a weight already repacked ([c_in, taps, c_out_padded]).
fn forward_packed(
    x: &Tensor,
    packed: &Tensor,
    bias: Option<&Tensor>,
    s: &Conv3dShape,
) -> Result<Tensor> {
    let caps = Capabilities::of(x.gpu())?;
    let l = plan_forward(s, bias.is_some(), x.storage().vec4_view_covers(), &caps);
    let y = Tensor::empty(x.gpu(), &out_shape(s))?;
    launch(
        x,
        &l,
        &[
            Arg::read(x.storage()),
            Arg::read(packed.storage()),
            Arg::read(bias.map_or(packed.storage(), |b| b.storage())),
            Arg::write(y.storage()),
        ],
    )?;
    Ok(y)
}

/// Input gradient on the conv kernels: for stride 1 the forward kernel on the flipped
/// weight ([`super::conv3d_plan::transposed_forward`]), for stride 2 the gather form of
/// the transposed conv.
pub fn backward_input_raw(gy: &Tensor, w: &Tensor, s: &Conv3dShape) -> Result<Tensor> {
    trust(gy);
    let caps = Capabilities::of(gy.gpu())?;
    match plan_backward_input(s, &caps) {
        BackwardInputPlan::Transposed { repack, forward } => {
            let packed = packed_weight(w, &repack, s)?;
            forward_packed(gy, &packed, None, &forward)
        }
        BackwardInputPlan::Gather { repack, gather } => {
            let packed = packed_weight(w, &repack, s)?;
            let i = s.in_dims;
            let gx = Tensor::empty(gy.gpu(), &[s.batch, s.c_in, i[0], i[1], i[2]])?;
            launch(
                gy,
                &gather,
                &[
                    Arg::read(gy.storage()),
                    Arg::read(packed.storage()),
                    Arg::write(gx.storage()),
                ],
            )?;
            Ok(gx)
        }
    }
}

/// Weight gradient [c_out, c_in, k, k, k] on the conv kernels: gy to channels-last, the
/// split-K GEMM, the reduce over splits; or, for convs of few (c_in, tap) pairs, the
/// lanes kernel on gy as it is, then the reduce.
pub fn backward_weight_raw(x: &Tensor, gy: &Tensor, s: &Conv3dShape) -> Result<Tensor> {
    trust(x);
    let gpu = x.gpu();
    let plan = plan_backward_weight(s, &Capabilities::of(gpu)?);
    // The operand the main kernel reads gy from: packed channels-last, or as it is.
    let packed = match &plan.pack {
        Some((pack, len)) => {
            let packed = Tensor::empty(gpu, &[*len])?;
            launch(
                x,
                pack,
                &[Arg::read(gy.storage()), Arg::write(packed.storage())],
            )?;
            packed
        }
        None => gy.clone(),
    };
    let partial = Tensor::empty(gpu, &[plan.partial_len])?;
    launch(
        x,
        &plan.main,
        &[
            Arg::read(x.storage()),
            Arg::read(packed.storage()),
            Arg::write(partial.storage()),
        ],
    )?;
    let k = s.kernel;
    let gw = Tensor::empty(gpu, &[s.c_out, s.c_in, k, k, k])?;
    launch(
        x,
        &plan.reduce,
        &[Arg::read(partial.storage()), Arg::write(gw.storage())],
    )?;
    Ok(gw)
}

/// Bias gradient [c_out]: gy summed over batch and voxels, one workgroup per channel.
pub fn backward_bias_raw(gy: &Tensor, s: &Conv3dShape) -> Result<Tensor> {
    trust(gy);
    let l = plan_backward_bias(s, &Capabilities::of(gy.gpu())?)?;
    let gb = Tensor::empty(gy.gpu(), &[s.c_out])?;
    launch(gy, &l, &[Arg::read(gy.storage()), Arg::write(gb.storage())])?;
    Ok(gb)
}

/// The 1x1x1 conv as GEMMs on `matmul.wgsl`: y[b] = W x[b] with x[b] a [c_in, voxels]
/// matrix and W [c_out, c_in] shared by the batch.
fn pointwise_gemm(s: &Conv3dShape, variant: MatmulVariant) -> Gemm {
    Gemm {
        batch: s.batch,
        m: s.c_out,
        n: s.in_dims.iter().product(),
        k: s.c_in,
        trans_a: false,
        trans_b: false,
        a_broadcast: true,
        b_broadcast: false,
        variant,
    }
}

/// Forward of the 1x1x1 stride-1 unpadded conv on the matmul kernel. No graph.
pub fn pointwise_forward_raw(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    s: &Conv3dShape,
    variant: MatmulVariant,
) -> Result<Tensor> {
    if !is_pointwise(s) {
        return Err(Error::shape(format!(
            "conv3d on the matmul kernel needs kernel 1, stride 1, padding 0: {s:?}"
        )));
    }
    let g = pointwise_gemm(s, variant);
    gemm(w, x, bias.map(|b| (b, BiasAxis::Rows)), &g, &out_shape(s))
}

/// Input gradient of the pointwise conv on the matmul kernel: gx[b] = W^T gy[b].
pub fn pointwise_backward_input_raw(
    gy: &Tensor,
    w: &Tensor,
    s: &Conv3dShape,
    variant: MatmulVariant,
) -> Result<Tensor> {
    let g = Gemm {
        m: s.c_in,
        k: s.c_out,
        trans_a: true,
        ..pointwise_gemm(s, variant)
    };
    let i = s.in_dims;
    gemm(w, gy, None, &g, &[s.batch, s.c_in, i[0], i[1], i[2]])
}

/// Weight gradient of the pointwise conv on the matmul kernel: sum over b of gy[b] x[b]^T.
pub fn pointwise_backward_weight_raw(
    x: &Tensor,
    gy: &Tensor,
    s: &Conv3dShape,
    variant: MatmulVariant,
) -> Result<Tensor> {
    let voxels: usize = s.in_dims.iter().product();
    let g = Gemm {
        batch: s.batch,
        m: s.c_out,
        n: s.c_in,
        k: voxels,
        trans_a: false,
        trans_b: true,
        a_broadcast: false,
        b_broadcast: false,
        variant,
    };
    let per_batch = gemm(gy, x, None, &g, &[s.batch, s.c_out * s.c_in])?;
    let summed = if s.batch == 1 {
        per_batch
    } else {
        super::sum(&per_batch, &[0], false)?
    };
    super::reshape(&summed, &[s.c_out, s.c_in, 1, 1, 1])
}

/// `conv3d(x [B, c_in, X, Y, Z], w [c_out, c_in, k, k, k], bias [c_out])` with zero
/// `padding` on every side and `stride` (1 or 2) on every axis; kernel 1-4. Output
/// [B, c_out, (X + 2 padding - k) / stride + 1, ..]. Differentiable in x, w and bias. Runs
/// the adapter's variant ([`Conv3dVariant::for_gpu`]).
pub fn conv3d(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    conv3d_with(x, w, bias, stride, padding, Conv3dVariant::for_gpu(x.gpu()))
}

/// [`conv3d`] on an explicit variant (the tests run both on every adapter).
pub fn conv3d_with(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
    conv_variant: Conv3dVariant,
) -> Result<Tensor> {
    let s = conv3d_shape(x, w, stride, padding)?;
    if let Some(b) = bias {
        if b.shape() != [s.c_out] {
            return Err(Error::shape(format!(
                "conv3d: bias of shape {:?}, expected [{}]",
                b.shape(),
                s.c_out
            )));
        }
    }
    let route = route(&s, conv_variant);
    let y = match route {
        Conv3dRoute::Pointwise(variant) => pointwise_forward_raw(x, w, bias, &s, variant)?,
        Conv3dRoute::Tiled => conv3d_tiled::forward_raw(x, w, bias, &s)?,
        Conv3dRoute::Register => forward_raw(x, w, bias, &s)?,
    };
    let mut inputs = vec![x, w];
    inputs.extend(bias);
    Ok(Tensor::from_op(
        y,
        "conv3d",
        &inputs,
        move |inputs, _, gy| {
            let (x, w) = (&inputs[0], &inputs[1]);
            let gx = x
                .requires_grad()
                .then(|| match route {
                    Conv3dRoute::Pointwise(variant) => {
                        pointwise_backward_input_raw(gy, w, &s, variant)
                    }
                    Conv3dRoute::Tiled => conv3d_tiled::backward_input_raw(gy, w, &s),
                    Conv3dRoute::Register => backward_input_raw(gy, w, &s),
                })
                .transpose()?;
            let gw = w
                .requires_grad()
                .then(|| match route {
                    Conv3dRoute::Pointwise(variant) => {
                        pointwise_backward_weight_raw(x, gy, &s, variant)
                    }
                    Conv3dRoute::Tiled => conv3d_tiled::backward_weight_raw(x, gy, &s),
                    Conv3dRoute::Register => backward_weight_raw(x, gy, &s),
                })
                .transpose()?;
            let mut grads = vec![gx, gw];
            if let Some(b) = inputs.get(2) {
                grads.push(
                    b.requires_grad()
                        .then(|| backward_bias_raw(gy, &s))
                        .transpose()?,
                );
            }
            Ok(grads)
        },
    ))
}
