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
use bytemuck::{Pod, Zeroable};

use super::conv3d_tiled;
use super::matmul::{gemm, BiasAxis, Gemm, MatmulVariant};
pub use super::reference::Conv3dShape;
use crate::gpu::{workgroups_for, Arg, Kernel, Launch, Workgroups};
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

/// Invocations per workgroup of the 1-D entry points (also the bias reduction's width,
/// which must be a power of two <= 256).
const WG: usize = 64;
/// Channel block of forward / backward-input (CO_TILE in the WGSL).
const CO_TILE: usize = 8;
/// Largest z block per invocation of forward / backward-input (Z_MAX in the WGSL).
const Z_MAX: usize = 16;

/// z positions per invocation of forward / backward-input (the Z_TILE override) for a z
/// extent: 16 (each loaded weight feeds twice the FMAs of 8) for kernel 3 on extents above
/// 8, else 8. `cargo bench --bench kernels` (llvmpipe, Mesa 25.0.7), forward GFLOP per
/// CPU-second, 8 -> 16: 32->32 32^3 b4 4.5 -> 6.4, 16->16 16^3 b8 5.2 -> 6.5. Only where
/// lavapipe's compiler unrolls the 16-block's tap loops (GALLIVM_DEBUG=asm): with kernel
/// 2 or 4, and in backward-input with stride 2, it does not, and the window is then
/// indexed at run time lane by lane (3x slower than 8). Extents of 4 or less get 4 (the
/// U-Net's 4^3 level computed half its z block as padding with 8): forward and
/// backward-input 2.2x there, side by side (docs/benchmarks.md).
fn z_tile(extent: usize, s: &Conv3dShape, backward_input: bool) -> usize {
    if extent > 8 && s.kernel == 3 && (!backward_input || s.stride == 1) {
        16
    } else if extent <= 4 {
        4
    } else {
        8
    }
}
/// y rows per invocation of forward / backward-input (Y_TILE).
const Y_TILE: usize = 2;
/// Output-channel block of backward-weight (the BWW_CO override): 16, or 8 for
/// c_out <= 8, where a 16-block would compute as many padding channels as real ones.
fn bww_co(s: &Conv3dShape) -> usize {
    if s.c_out <= 8 {
        8
    } else {
        16
    }
}
/// Private z-window capacity (WIN_MAX).
const WIN_MAX: usize = 34;
/// Invocations the split-K weight gradient aims for (enough to fill the device; more
/// splits cost partial sums written and reduced).
const WEIGHT_GRAD_INVOCATIONS: usize = 4096;
/// At most this many splits: the reduce sums the splits serially per weight, and a conv
/// with few invocations per split (c_in 1) would otherwise get thousands of them.
const MAX_WEIGHT_GRAD_SPLITS: usize = 512;

/// Route k=1, stride 1, pad 0 convs to the matmul kernel. `cargo bench --bench kernels`,
/// llvmpipe (Mesa 25.0.7), 16->32 32^3 b8, GFLOP per CPU-second conv kernel vs matmul:
/// forward 3.7 vs 4.0, backward-input 5.0 vs 5.8, backward-weight 1.2 vs 6.2 (the
/// split-K weight gradient has one tap per invocation there, so it is load-bound).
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

/// Mirrors `Conv3dParams` in the WGSL (16 u32).
#[repr(C)]
#[derive(Clone, Copy, Default, Pod, Zeroable)]
struct Conv3dParams {
    batch: u32,
    c_in: u32,
    c_out: u32,
    c_out_padded: u32,
    in_x: u32,
    in_y: u32,
    in_z: u32,
    c_in_padded: u32,
    out_x: u32,
    out_y: u32,
    out_z: u32,
    rows_per_split: u32,
    splits: u32,
    count: u32,
    pad: [u32; 2],
}

impl Conv3dParams {
    fn new(s: &Conv3dShape) -> Self {
        let o = s.out_dims();
        // Every tensor is under the storage-binding cap (at most 4 GiB), so element counts
        // and dims fit in u32.
        Conv3dParams {
            batch: s.batch as u32,
            c_in: s.c_in as u32,
            c_out: s.c_out as u32,
            c_out_padded: s.c_out.next_multiple_of(CO_TILE) as u32,
            in_x: s.in_dims[0] as u32,
            in_y: s.in_dims[1] as u32,
            in_z: s.in_dims[2] as u32,
            c_in_padded: s.c_in.next_multiple_of(CO_TILE) as u32,
            out_x: o[0] as u32,
            out_y: o[1] as u32,
            out_z: o[2] as u32,
            ..Default::default()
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

fn constants(s: &Conv3dShape) -> Vec<(&'static str, f64)> {
    vec![
        ("KSIZE", s.kernel as f64),
        ("STRIDE", s.stride as f64),
        ("PAD", s.pad as f64),
        ("WG", WG as f64),
    ]
}

/// Set the override constant `name` (present in `constants`) to `value`.
fn set_constant(constants: &mut [(&'static str, f64)], name: &str, value: usize) {
    for c in constants.iter_mut().filter(|c| c.0 == name) {
        c.1 = value as f64;
    }
}

fn out_shape(s: &Conv3dShape) -> Vec<usize> {
    let o = s.out_dims();
    vec![s.batch, s.c_out, o[0], o[1], o[2]]
}

fn is_pointwise(s: &Conv3dShape) -> bool {
    s.kernel == 1 && s.stride == 1 && s.pad == 0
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

/// `entry` on conv3d, or its `_subgroup` twin `twin` on conv3d_subgroup where whole
/// subgroups share (b, channel block) in forward / backward-input, (split, channel block) in
/// backward-weight: where the `per_block` invocations of one such block are a multiple of
/// the subgroup size, and `twin_fits` holds (the vec4 stores of the forward and
/// input-gradient twins: their output's z extent a multiple of 4).
fn entry_for(
    x: &Tensor,
    per_block: usize,
    twin_fits: bool,
    entry: &'static str,
    twin: &'static str,
) -> (&'static Kernel, &'static str) {
    let subgroup = twin_fits
        && x.gpu()
            .subgroup_lanes()
            .is_some_and(|s| per_block.is_multiple_of(s as usize));
    if subgroup {
        (&KERNEL_SUBGROUP, twin)
    } else {
        (&KERNEL, entry)
    }
}

fn launch(
    x: &Tensor,
    entry: &'static str,
    constants: &[(&'static str, f64)],
    params: &Conv3dParams,
    args: &[Arg<'_>],
    workgroups: Workgroups,
) -> Result<()> {
    launch_on((&KERNEL, entry), x, constants, params, args, workgroups)
}

fn launch_on(
    (kernel, entry): (&'static Kernel, &'static str),
    x: &Tensor,
    constants: &[(&'static str, f64)],
    params: &Conv3dParams,
    args: &[Arg<'_>],
    workgroups: Workgroups,
) -> Result<()> {
    x.gpu().launch(&Launch {
        kernel,
        entry,
        constants,
        params: bytemuck::bytes_of(params),
        args,
        workgroups,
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
    let c = constants(s);
    let p = Conv3dParams::new(s);
    let taps = s.kernel.pow(3);
    let len = s.c_in * taps * p.c_out_padded as usize;
    let packed = packed_weight(w, "conv3d_repack_weight_forward", &c, &p, len, s)?;
    forward_packed(x, &packed, bias, s)
}

/// `w` repacked by the repack entry `entry` (`len` floats), or the repack kept on the
/// weight's buffer since its contents last changed ([`Storage::derived`]): sampling runs
/// every conv of the U-Net 50 times per shape on the same weights, and the 16 repacks per
/// step were 7 % of a DDIM step's GPU time at batch 1 (`cargo bench --bench sample --
/// --profile`). Training updates the weights every step, so it repacks as before.
///
/// [`Storage::derived`]: crate::gpu::Storage::derived
fn packed_weight(
    w: &Tensor,
    entry: &'static str,
    constants: &[(&'static str, f64)],
    p: &Conv3dParams,
    len: usize,
    s: &Conv3dShape,
) -> Result<Tensor> {
    let flip = constants
        .iter()
        .any(|&(name, v)| name == "FLIP_TAPS" && v != 0.0);
    let key = (entry, [s.c_in, s.c_out, s.kernel, usize::from(flip)]);
    let writes = w.storage().writes();
    if let Some(packed) = w.storage().derived::<Tensor>(&key) {
        return Ok(packed);
    }
    let packed = Tensor::empty(w.gpu(), &[len])?;
    launch(
        w,
        entry,
        constants,
        p,
        &[Arg::read(w.storage()), Arg::write(packed.storage())],
        // one invocation per 4 packed channels (the padded channel counts are multiples of 8)
        workgroups_for(len / 4, WG),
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
    let gpu = x.gpu();
    let mut with_bias = constants(s);
    with_bias.push(("HAS_BIAS", if bias.is_some() { 1.0 } else { 0.0 }));
    let z = z_tile(s.out_dims()[2], s, false);
    with_bias.push(("Z_TILE", z as f64));
    let p = Conv3dParams::new(s);
    let y = Tensor::empty(gpu, &out_shape(s))?;
    let o = s.out_dims();
    // one invocation per (b, 8-channel block, ox, pair of oy, block of Z_TILE z)
    let per_block = o[0] * o[1].div_ceil(Y_TILE) * o[2].div_ceil(z);
    let n = s.batch * (p.c_out_padded as usize / CO_TILE) * per_block;
    // The twin with vec4 z windows where the input's rows are whole vec4s, else the one that
    // picks its windows out of aligned vec4s, which needs the binding to cover x's last vec4
    // (it does below the binding cap).
    let aligned = s.in_dims[2].is_multiple_of(4);
    let twin = if aligned {
        "conv3d_forward_subgroup_x4"
    } else {
        "conv3d_forward_subgroup"
    };
    let twin_fits = o[2].is_multiple_of(4) && (aligned || x.storage().vec4_view_covers());
    // Small dispatches (the U-Net at batch 1) in smaller workgroups, so that every thread
    // of a CPU adapter gets one: the 4^3 64-channel forward 13.2 -> 19.9 GFLOP/s
    // (interleaved, docs/benchmarks.md).
    let wg = gpu.workgroup_size_for(n, WG);
    set_constant(&mut with_bias, "WG", wg);
    launch_on(
        entry_for(x, per_block, twin_fits, "conv3d_forward", twin),
        x,
        &with_bias,
        &p,
        &[
            Arg::read(x.storage()),
            Arg::read(packed.storage()),
            Arg::read(bias.map_or(packed.storage(), |b| b.storage())),
            Arg::write(y.storage()),
        ],
        workgroups_for(n, wg),
    )?;
    Ok(y)
}

/// The forward conv that computes the input gradient of a stride-1 conv `s`: gy
/// convolved with the weight's taps flipped and its channel axes swapped, padded by
/// k - 1 - pad (None where that is negative, or for stride 2). On lavapipe the
/// backward-input kernel ran the 16^3 and 32^3 k3 layers at 30-32 % of the FMA ceiling,
/// the forward kernel 40-44 % (51-57 % since its vec4 windows); 8^3 and 4^3 were equal
/// either way (`cargo bench --bench kernels`, interleaved, docs/benchmarks.md).
fn transposed_forward(s: &Conv3dShape) -> Option<Conv3dShape> {
    if s.stride != 1 || s.pad + 1 > s.kernel {
        return None;
    }
    Some(Conv3dShape {
        batch: s.batch,
        c_in: s.c_out,
        c_out: s.c_in,
        in_dims: s.out_dims(),
        kernel: s.kernel,
        stride: 1,
        pad: s.kernel - 1 - s.pad,
    })
}

/// Input gradient on the conv kernels: for stride 1 the forward kernel on the flipped
/// weight ([`transposed_forward`]), for stride 2 the gather form of the transposed conv.
pub fn backward_input_raw(gy: &Tensor, w: &Tensor, s: &Conv3dShape) -> Result<Tensor> {
    trust(gy);
    let gpu = gy.gpu();
    let mut c = constants(s);
    let p = Conv3dParams::new(s);
    let taps = s.kernel.pow(3);
    let len = s.c_out * taps * p.c_in_padded as usize;
    let transposed = transposed_forward(s);
    c.push(("FLIP_TAPS", if transposed.is_some() { 1.0 } else { 0.0 }));
    let packed = packed_weight(w, "conv3d_repack_weight_backward_input", &c, &p, len, s)?;
    if let Some(t) = transposed {
        return forward_packed(gy, &packed, None, &t);
    }
    let i = s.in_dims;
    let gx = Tensor::empty(gpu, &[s.batch, s.c_in, i[0], i[1], i[2]])?;
    let z = z_tile(i[2], s, true);
    // one invocation per (b, 8-channel ci block, ix, pair of iy, block of Z_TILE z)
    let per_block = i[0] * i[1].div_ceil(Y_TILE) * i[2].div_ceil(z);
    let n = s.batch * (p.c_in_padded as usize / CO_TILE) * per_block;
    let mut with_z = c.clone();
    with_z.push(("Z_TILE", z as f64));
    launch_on(
        entry_for(
            gy,
            per_block,
            i[2].is_multiple_of(4),
            "conv3d_backward_input",
            "conv3d_backward_input_subgroup",
        ),
        gy,
        &with_z,
        &p,
        &[
            Arg::read(gy.storage()),
            Arg::read(packed.storage()),
            Arg::write(gx.storage()),
        ],
        workgroups_for(n, WG),
    )?;
    Ok(gx)
}

/// (splits, output rows per split) of the split-K weight gradient: about
/// [`WEIGHT_GRAD_INVOCATIONS`] invocations, at most one split per output row (b, x, y).
pub fn weight_grad_splits(s: &Conv3dShape) -> (usize, usize) {
    let o = s.out_dims();
    let rows = s.batch * o[0] * o[1];
    let per_split = s.c_out.div_ceil(bww_co(s)) * s.c_in * s.kernel;
    let wanted = WEIGHT_GRAD_INVOCATIONS
        .div_ceil(per_split)
        .clamp(1, rows.clamp(1, MAX_WEIGHT_GRAD_SPLITS));
    let rows_per_split = rows.div_ceil(wanted).max(1);
    (rows.div_ceil(rows_per_split), rows_per_split)
}

/// Weight gradient [c_out, c_in, k, k, k] on the conv kernels: gy to channels-last, the
/// split-K GEMM, the reduce over splits.
pub fn backward_weight_raw(x: &Tensor, gy: &Tensor, s: &Conv3dShape) -> Result<Tensor> {
    trust(x);
    if s.c_in * s.kernel.pow(3) <= BWL_PAIRS {
        return backward_weight_lanes(x, gy, s);
    }
    let gpu = x.gpu();
    let mut c = constants(s);
    c.push(("BWW_CO", bww_co(s) as f64));
    let mut p = Conv3dParams::new(s);
    let (splits, rows_per_split) = weight_grad_splits(s);
    p.splits = splits as u32;
    p.rows_per_split = rows_per_split as u32;
    p.count = s.weight_len() as u32;
    p.c_out_padded = s.c_out.next_multiple_of(bww_co(s)) as u32;
    let cop = p.c_out_padded as usize;
    let o = s.out_dims();
    let packed = Tensor::empty(gpu, &[s.batch * o.iter().product::<usize>() * cop])?;
    launch(
        x,
        "conv3d_pack_channels_last",
        &c,
        &p,
        &[Arg::read(gy.storage()), Arg::write(packed.storage())],
        // one invocation per (b, voxel)
        workgroups_for(packed.numel() / cop, WG),
    )?;
    let taps = s.kernel.pow(3);
    let partial = Tensor::empty(gpu, &[splits * cop * s.c_in * taps])?;
    // one invocation per (split, BWW_CO-channel block, ci, kd)
    let per_block = s.c_in * s.kernel;
    let n = splits * (cop / bww_co(s)) * per_block;
    launch_on(
        entry_for(
            x,
            per_block,
            true,
            "conv3d_backward_weight",
            "conv3d_backward_weight_subgroup",
        ),
        x,
        &c,
        &p,
        &[
            Arg::read(x.storage()),
            Arg::read(packed.storage()),
            Arg::write(partial.storage()),
        ],
        workgroups_for(n, WG),
    )?;
    reduce_splits(x, &partial, &c, &p, s)
}

/// The weight gradient [c_out, c_in, k, k, k]: the split-K `partial`s summed
/// (`p.splits` of them, `p.c_out_padded` channels each).
fn reduce_splits(
    x: &Tensor,
    partial: &Tensor,
    c: &[(&'static str, f64)],
    p: &Conv3dParams,
    s: &Conv3dShape,
) -> Result<Tensor> {
    let k = s.kernel;
    let gw = Tensor::empty(x.gpu(), &[s.c_out, s.c_in, k, k, k])?;
    // on vec4s of neighbouring weights where their count allows (split sizes always do)
    let vec4 = gw.numel().is_multiple_of(4);
    launch(
        x,
        if vec4 {
            "conv3d_backward_weight_reduce_vec4"
        } else {
            "conv3d_backward_weight_reduce"
        },
        c,
        p,
        &[Arg::read(partial.storage()), Arg::write(gw.storage())],
        workgroups_for(if vec4 { gw.numel() / 4 } else { gw.numel() }, WG),
    )?;
    Ok(gw)
}

/// Most (ci, tap) pairs of `conv3d_backward_weight_lanes` (BWL_PAIRS in the WGSL).
const BWL_PAIRS: usize = 8;
/// Lanes that share a chunk of output rows there (BWL_LANES in the WGSL).
const BWL_LANES: usize = 8;

/// Weight gradient of a conv with at most [`BWL_PAIRS`] (ci, tap) pairs (the 1-channel k2
/// first conv) on `conv3d_backward_weight_lanes`: gy read channels-first, no pack, splits
/// in groups of [`BWL_LANES`] sharing a chunk of output rows, then the usual reduce. Its
/// `_x4` twin (4 z per lane and step, gy as vec4s) where every lane gets a quad of each
/// row: the first conv's weight gradient 1.3-1.7x, interleaved (docs/benchmarks.md).
fn backward_weight_lanes(x: &Tensor, gy: &Tensor, s: &Conv3dShape) -> Result<Tensor> {
    let gpu = x.gpu();
    let c = constants(s);
    let mut p = Conv3dParams::new(s);
    let o = s.out_dims();
    let rows = s.batch * o[0] * o[1];
    let co_blocks = s.c_out.div_ceil(CO_TILE);
    let chunks = WEIGHT_GRAD_INVOCATIONS
        .div_ceil(BWL_LANES * co_blocks)
        .clamp(1, rows.clamp(1, MAX_WEIGHT_GRAD_SPLITS / BWL_LANES));
    let rows_per_chunk = rows.div_ceil(chunks).max(1);
    let splits = BWL_LANES * rows.div_ceil(rows_per_chunk);
    p.splits = splits as u32;
    p.rows_per_split = rows_per_chunk as u32;
    p.count = s.weight_len() as u32;
    p.c_out_padded = (co_blocks * CO_TILE) as u32;
    let partial = Tensor::empty(
        gpu,
        &[splits * co_blocks * CO_TILE * s.c_in * s.kernel.pow(3)],
    )?;
    // 4 output z per lane and step where gy's rows are whole vec4s and every lane gets a quad
    let entry = if o[2].is_multiple_of(4) && o[2] / 4 >= BWL_LANES {
        "conv3d_backward_weight_lanes_x4"
    } else {
        "conv3d_backward_weight_lanes"
    };
    launch(
        x,
        entry,
        &c,
        &p,
        &[
            Arg::read(x.storage()),
            Arg::read(gy.storage()),
            Arg::write(partial.storage()),
        ],
        workgroups_for(splits * co_blocks, WG),
    )?;
    reduce_splits(x, &partial, &c, &p, s)
}

/// Bias gradient [c_out]: gy summed over batch and voxels, one workgroup per channel.
pub fn backward_bias_raw(gy: &Tensor, s: &Conv3dShape) -> Result<Tensor> {
    trust(gy);
    let groups = u32::try_from(s.c_out)
        .ok()
        .filter(|&n| n <= gy.gpu().limits().max_compute_workgroups_per_dimension)
        .ok_or_else(|| Error::shape(format!("conv3d bias gradient: {} channels", s.c_out)))?;
    let gb = Tensor::empty(gy.gpu(), &[s.c_out])?;
    // gy as vec4s where each channel's voxels are whole vec4s
    let vec4 = s.out_dims().iter().product::<usize>().is_multiple_of(4);
    launch(
        gy,
        if vec4 {
            "conv3d_backward_bias_vec4"
        } else {
            "conv3d_backward_bias"
        },
        &constants(s),
        &Conv3dParams::new(s),
        &[Arg::read(gy.storage()), Arg::write(gb.storage())],
        Workgroups::Grid([groups, 1, 1]),
    )?;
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
    let via_matmul = POINTWISE_VIA_MATMUL && is_pointwise(&s);
    let variant = match conv_variant {
        Conv3dVariant::Register => MatmulVariant::Register,
        Conv3dVariant::Tiled => MatmulVariant::Tiled,
    };
    let tiled = conv_variant == Conv3dVariant::Tiled;
    let y = if via_matmul {
        pointwise_forward_raw(x, w, bias, &s, variant)?
    } else if tiled {
        conv3d_tiled::forward_raw(x, w, bias, &s)?
    } else {
        forward_raw(x, w, bias, &s)?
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
                .then(|| {
                    if via_matmul {
                        pointwise_backward_input_raw(gy, w, &s, variant)
                    } else if tiled {
                        conv3d_tiled::backward_input_raw(gy, w, &s)
                    } else {
                        backward_input_raw(gy, w, &s)
                    }
                })
                .transpose()?;
            let gw = w
                .requires_grad()
                .then(|| {
                    if via_matmul {
                        pointwise_backward_weight_raw(x, gy, &s, variant)
                    } else if tiled {
                        conv3d_tiled::backward_weight_raw(x, gy, &s)
                    } else {
                        backward_weight_raw(x, gy, &s)
                    }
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
