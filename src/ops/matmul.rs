//! Matrix products (shaders/matmul.wgsl): batched `matmul` with a broadcast batch, the
//! PyTorch-layout `linear`, and the raw [`gemm`] launcher the 1x1x1 conv path shares.
//! Every backward is again a GEMM, using the kernel's TRANS_A / TRANS_B variants instead
//! of explicit transposes. Products with few outputs and a long K (weight gradients)
//! split K over more invocations and sum the splits.
use bytemuck::{Pod, Zeroable};

use super::elementwise::broadcast_shapes;
use crate::gpu::{workgroups_for, Arg, Gpu, Kernel, Launch, Workgroups};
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

const WG: usize = 64;
/// Output block of one `matmul` invocation (RM x RN in the WGSL).
const BLOCK: usize = 8;
/// Rows per invocation of `matmul_n1` (N1_ROWS in the WGSL).
const N1_ROWS: usize = 4;
/// Output tile of one `matmul_tiled` workgroup.
const TILE: usize = 64;

/// Mirrors `MatmulParams` in the WGSL.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct MatmulParams {
    m: u32,
    n: u32,
    k: u32,
    batch: u32,
    a_batch_stride: u32,
    b_batch_stride: u32,
    c_batch_stride: u32,
    k_per_split: u32,
}

/// Invocations of `matmul` below which a long K is split: 2 cores x 8 SIMD lanes x a few
/// dozen to keep every core busy. A 1x1x1 conv's weight gradient (16 x 8 outputs per batch
/// entry over 32768 voxels) has 16 invocations without splits, each 32768 steps long.
const SPLIT_BELOW_INVOCATIONS: usize = 512;
/// Shortest K for which a product runs transposed onto the subgroup kernels
/// ([`swapped_for_subgroup`]). The U-Net's 32-wide projections (k = 32 and 96) ran slower
/// that way, transposes included (matmul and shape families 95 -> 101 ms per step); D_occ's
/// dX (k = 128) ran 1.9x faster, and attention's P V (k = 512) takes the subgroup kernels.
const SWAP_MIN_K: usize = 128;
/// Shortest K slice worth a split of its own (each split writes and sums m x n partials).
const MIN_K_PER_SPLIT: usize = 256;

/// Which kernel family runs (the register one has a scalar-store and a vec4-store entry).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MatmulVariant {
    /// `matmul`: an 8x8 register block per invocation, no workgroup memory. The fast one
    /// on CPU adapters (lavapipe), where workgroup-memory tiles run 3-20x slower. Where n
    /// is a multiple of 4 it runs as `matmul_store4`, which writes C as vec4s: lavapipe
    /// stores lane by lane (D_occ's layers and attention's products 16-35 % faster,
    /// docs/benchmarks.md). Long-K products along k without a bias (1x1x1 conv weight
    /// gradients) run as `matmul_k_lanes`, whose neighbouring lanes read neighbouring k,
    /// or where K is a multiple of 4 as `matmul_k_lanes4`, which reads both as vec4s
    /// (+7-9 % on the tiny config's 1x1x1 weight gradients, docs/benchmarks.md). One-column
    /// products with A's rows along k (D_occ's logits) run as `matmul_n1`.
    /// With subgroups the vec4-store products share A across each subgroup
    /// (`matmul_subgroup`, or above 8 rows `matmul_subgroup_rows16` with 16-row blocks;
    /// `_b4` where B is read as vec4s along n, and in 8-row blocks `_bk4` where B is
    /// transposed and read as vec4s along k: unet_tiny's 8-wide attention heads +7-28 %;
    /// a 16-row `_bk4` ran 2x slower, docs/benchmarks.md).
    Register,
    /// `matmul_tiled`: 64x64 workgroup tiles staged through workgroup memory (real GPUs).
    Tiled,
}

impl MatmulVariant {
    /// The variant for this device: by adapter type, or as forced by
    /// [`Gpu::set_kernel_variants`] / `QEMESH_KERNELS`.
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
#[derive(Clone, Copy, Debug)]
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

fn to_u32(v: usize, what: &str) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::shape(format!("{what}: {v} does not fit in 32 bits")))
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
/// bias: (C, whether it was applied). Only the entry that runs D_occ's hidden layers on
/// subgroup devices, `matmul_subgroup_rows16_b4` without K splits, applies it; for any
/// other product C comes back without it and the caller applies it.
pub fn gemm_epilogue(
    a: &Tensor,
    b: &Tensor,
    bias: Option<(&Tensor, BiasAxis)>,
    g: &Gemm,
    out_shape: &[usize],
    leaky: Option<f32>,
) -> Result<(Tensor, bool)> {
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
    let gpu = a.gpu();
    // Long-K products with few outputs and both operands along k take `matmul_k_lanes`.
    let k_lanes = bias.is_none()
        && g.variant == MatmulVariant::Register
        && !g.trans_a
        && g.trans_b
        && k_splits(g).0 > 1;
    if !k_lanes && !takes_n1(g) {
        if let Some(t) = swapped_for_subgroup(gpu, g) {
            // C^T = op(B)^T op(A)^T on the subgroup kernel, then each batch entry transposed.
            let swapped_bias = bias.map(|(t, axis)| {
                let other = match axis {
                    BiasAxis::Rows => BiasAxis::Columns,
                    BiasAxis::Columns => BiasAxis::Rows,
                };
                (t, other)
            });
            // (an elementwise epilogue commutes with the transpose)
            let (ct, applied) = gemm_epilogue(b, a, swapped_bias, &t, &[g.batch, g.n, g.m], leaky)?;
            let c = super::reshape(&super::permute(&ct, &[0, 2, 1])?, out_shape)?;
            return Ok((c, applied));
        }
    }
    if let Some(t) = untransposed_b_for_subgroup(gpu, g, k_lanes) {
        // B^T stored once (a small matrix: a weight), so that the product reads B as vec4s.
        let b_rows = if g.b_broadcast { 1 } else { g.batch };
        let bt = super::permute(&super::reshape(b, &[b_rows, g.n, g.k])?, &[0, 2, 1])?;
        return gemm_epilogue(a, &bt, bias, &t, out_shape, leaky);
    }
    let (splits, k_per_split) = if k_lanes {
        k_lane_splits(g)
    } else {
        k_splits(g)
    };
    // Split products write [splits, batch, m, n] partials, summed below.
    let out = Tensor::empty(gpu, &[splits * g.batch * g.m * g.n])?;
    if out.numel() == 0 {
        return Ok((super::reshape(&out, out_shape)?, false));
    }
    let what = "matmul";
    let params = MatmulParams {
        m: to_u32(g.m, what)?,
        n: to_u32(g.n, what)?,
        k: to_u32(g.k, what)?,
        batch: to_u32(g.batch, what)?,
        a_batch_stride: if g.a_broadcast {
            0
        } else {
            to_u32(g.m * g.k, what)?
        },
        b_batch_stride: if g.b_broadcast {
            0
        } else {
            to_u32(g.k * g.n, what)?
        },
        c_batch_stride: to_u32(g.m * g.n, what)?,
        k_per_split: to_u32(k_per_split, what)?,
    };
    let flag = |on: bool| if on { 1.0 } else { 0.0 };
    let constants = [
        ("TRANS_A", flag(g.trans_a)),
        ("TRANS_B", flag(g.trans_b)),
        ("HAS_BIAS", flag(bias.is_some())),
        ("BIAS_ROWS", flag(matches!(bias, Some((_, BiasAxis::Rows))))),
        ("WG", WG as f64),
    ];
    // Rows of C whole vec4s: the register kernel stores vec4s.
    let store4 = g.n.is_multiple_of(4);
    // Both operands' rows whole vec4s along k, and chunks of whole vec4s.
    let lanes4 = g.k.is_multiple_of(4) && k_per_split.is_multiple_of(4);
    let n1 = !k_lanes && splits == 1 && takes_n1(g);
    let (entry, workgroups) = match g.variant {
        MatmulVariant::Register if n1 => (
            "matmul_n1",
            workgroups_for(g.batch * g.m.div_ceil(N1_ROWS), WG),
        ),
        MatmulVariant::Register => (
            if k_lanes && lanes4 {
                "matmul_k_lanes4"
            } else if k_lanes {
                "matmul_k_lanes"
            } else if store4 {
                "matmul_store4"
            } else {
                "matmul"
            },
            workgroups_for(
                splits * g.batch * g.m.div_ceil(BLOCK) * g.n.div_ceil(BLOCK),
                WG,
            ),
        ),
        MatmulVariant::Tiled => (
            "matmul_tiled",
            Workgroups::Grid([
                to_u32(g.n.div_ceil(TILE), what)?,
                to_u32(g.m.div_ceil(TILE), what)?,
                to_u32(g.batch, what)?,
            ]),
        ),
    };
    // Unused bias binding: any read-only buffer (never read with HAS_BIAS off).
    let bias_storage = bias.map_or(a.storage(), |(t, _)| t.storage());
    // The register kernel with A shared across each subgroup, where whole subgroups share
    // a row block (their lanes are neighbouring column blocks of one row block).
    let subgroup = g.variant == MatmulVariant::Register
        && !k_lanes
        && store4
        && gpu
            .subgroup_lanes()
            .is_some_and(|s| g.n.div_ceil(BLOCK).is_multiple_of(s as usize));
    // More than 8 rows: 16-row blocks, each B value feeding twice the FMAs; B read as
    // vec4s where its rows run along n (not TRANS_B).
    let rows16 = subgroup && g.m > BLOCK;
    let workgroups = if rows16 {
        workgroups_for(
            splits * g.batch * g.m.div_ceil(2 * BLOCK) * g.n.div_ceil(BLOCK),
            WG,
        )
    } else {
        workgroups
    };
    if log_gemm() {
        eprintln!(
            "gemm: {g:?}, {splits} split(s){}",
            if bias.is_some() { ", bias" } else { "" }
        );
    }
    // The leaky ReLU epilogue, where the entry has it and C is not a sum of splits.
    let leaky_here = leaky.is_some() && rows16 && !g.trans_b && splits == 1;
    let mut constants = constants.to_vec();
    if leaky_here {
        constants.push(("LEAKY", 1.0));
        constants.push(("LEAKY_SLOPE", leaky.unwrap_or(0.0) as f64));
    }
    gpu.launch(&Launch {
        kernel: if subgroup { &KERNEL_SUBGROUP } else { &KERNEL },
        entry: if rows16 && !g.trans_b {
            "matmul_subgroup_rows16_b4"
        } else if rows16 {
            "matmul_subgroup_rows16"
        } else if subgroup && !g.trans_b {
            "matmul_subgroup_b4"
        } else if subgroup && lanes4 {
            "matmul_subgroup_bk4"
        } else if subgroup {
            "matmul_subgroup"
        } else {
            entry
        },
        constants: &constants,
        params: bytemuck::bytes_of(&params),
        args: &[
            Arg::read(a.storage()),
            Arg::read(b.storage()),
            Arg::read(bias_storage),
            Arg::write(out.storage()),
        ],
        workgroups,
    })?;
    if splits == 1 {
        return Ok((super::reshape(&out, out_shape)?, leaky_here));
    }
    let partials = super::reshape(&out, &[splits, g.batch * g.m * g.n])?;
    Ok((
        super::reshape(&super::sum(&partials, &[0], false)?, out_shape)?,
        false,
    ))
}

/// Whether QEMESH_LOG_GEMM is set: every product is then printed to stderr as it launches
/// (what the kernels bench's per-step GEMM lists were taken from).
fn log_gemm() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var_os("QEMESH_LOG_GEMM").is_some())
}

/// Whether `g` has the shape of `matmul_n1`: one column, A's rows and K whole vec4s (it
/// runs there unless K is split). Such products ran transposed on `matmul_subgroup`, one
/// real row in 8; on `matmul_n1` D_occ's logits (16384 rows of 128) went 0.7 -> 1.1
/// GFLOP/s, interleaved (8 rows per invocation: the same).
fn takes_n1(g: &Gemm) -> bool {
    g.variant == MatmulVariant::Register && g.n == 1 && !g.trans_a && g.k.is_multiple_of(4)
}

/// Products with B transposed (N x K) that would run on `matmul_subgroup_rows16`, with
/// enough FLOPs per element of B to pay for transposing it (`k * n` floats moved once
/// against `2 m n k` FLOPs): the same product with B stored K x N, which
/// `matmul_subgroup_rows16_b4` reads as vec4s (D_occ's Linear forwards, x W^T with W
/// [out, in]). None otherwise.
fn untransposed_b_for_subgroup(gpu: &crate::gpu::Gpu, g: &Gemm, k_lanes: bool) -> Option<Gemm> {
    let lanes = gpu.subgroup_lanes()? as usize;
    let rows16 = g.variant == MatmulVariant::Register
        && !k_lanes
        && g.n.is_multiple_of(4)
        && g.n.div_ceil(BLOCK).is_multiple_of(lanes)
        && g.m > BLOCK;
    let worth = g.m >= TRANSPOSE_B_MIN_ROWS;
    (rows16 && g.trans_b && worth).then_some(Gemm {
        trans_b: false,
        ..*g
    })
}

/// Rows of C from which [`untransposed_b_for_subgroup`] transposes B first. Interleaved on
/// lavapipe (`cargo bench --bench kernels`, QEMESH_BENCH_AB): D_occ's 16384-row forwards
/// +7-14 %, the U-Net's 1024-row projections -25 % to +8 % (the transpose's dispatch
/// weighs more there), so only products of many rows take it.
const TRANSPOSE_B_MIN_ROWS: usize = 4096;

/// The product C^T = op(B)^T op(A)^T where C's rows cannot take the subgroup kernels (n
/// not a multiple of 4, as in D_occ's 59-wide first layer, or too few column blocks for a
/// subgroup, as in attention's 16-wide P V on CPU adapters) but C^T's can, so that C^T runs
/// on them and C is its transpose; only where the product has enough FLOPs per output
/// (k >= [`SWAP_MIN_K`]) to pay for the transpose. None otherwise.
fn swapped_for_subgroup(gpu: &crate::gpu::Gpu, g: &Gemm) -> Option<Gemm> {
    let lanes = gpu.subgroup_lanes()? as usize;
    // Rows of this many columns are whole vec4s in blocks that fill whole subgroups.
    let fills = |cols: usize| cols.is_multiple_of(4) && cols.div_ceil(BLOCK).is_multiple_of(lanes);
    let fits =
        g.variant == MatmulVariant::Register && !fills(g.n) && fills(g.m) && g.k >= SWAP_MIN_K;
    fits.then_some(Gemm {
        m: g.n,
        n: g.m,
        // op(B)^T is n x k: stored k x n (B untransposed) is TRANS_A, and so on.
        trans_a: !g.trans_b,
        trans_b: !g.trans_a,
        a_broadcast: g.b_broadcast,
        b_broadcast: g.a_broadcast,
        ..*g
    })
}

/// (splits, K per split) of a product on `matmul`: one split unless the output blocks
/// give fewer than [`SPLIT_BELOW_INVOCATIONS`] invocations and K is long enough to share
/// out in slices of at least [`MIN_K_PER_SPLIT`]. The tiled variant never splits.
fn k_splits(g: &Gemm) -> (usize, usize) {
    let k = g.k.max(1);
    let blocks = g.batch * g.m.div_ceil(BLOCK) * g.n.div_ceil(BLOCK);
    if g.variant != MatmulVariant::Register || blocks >= SPLIT_BELOW_INVOCATIONS {
        return (1, k);
    }
    let wanted = SPLIT_BELOW_INVOCATIONS
        .div_ceil(blocks.max(1))
        .min(k / MIN_K_PER_SPLIT)
        .max(1);
    // Whole vec4s per split where K is, for the entries that read 4 k at a time.
    let mut per_split = k.div_ceil(wanted);
    if k.is_multiple_of(4) {
        per_split = per_split.next_multiple_of(4);
    }
    (k.div_ceil(per_split), per_split)
}

/// Lanes of one k chunk in `matmul_k_lanes` (K_LANES in the WGSL).
const K_LANES: usize = 8;

/// (splits, chunk length) of a product on `matmul_k_lanes`: K in chunks of at least
/// K_LANES x [`MIN_K_PER_SPLIT`], K_LANES splits per chunk, as many chunks as give
/// [`SPLIT_BELOW_INVOCATIONS`] invocations.
fn k_lane_splits(g: &Gemm) -> (usize, usize) {
    let k = g.k.max(1);
    let blocks = g.batch * g.m.div_ceil(BLOCK) * g.n.div_ceil(BLOCK);
    let chunks = SPLIT_BELOW_INVOCATIONS
        .div_ceil(K_LANES * blocks.max(1))
        .min(k / (K_LANES * MIN_K_PER_SPLIT))
        .max(1);
    // whole vec4s, for `matmul_k_lanes4`
    let chunk = k.div_ceil(chunks).next_multiple_of(4);
    (K_LANES * k.div_ceil(chunk), chunk)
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

/// `leaky_relu(linear(x, w, bias), slope)` as one op: on subgroup devices the leaky ReLU
/// runs in the product's epilogue where its kernel has one ([`gemm_epilogue`]: D_occ's
/// 16384-row hidden layers), saving a pass that reads and writes the activation; elsewhere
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
