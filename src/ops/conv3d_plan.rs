//! Launch plans of conv3d's register-blocked passes (shaders/conv3d.wgsl and its subgroup
//! module): for each pass the entry point, override constants, params and workgroups, as
//! pure functions of the conv's [`Conv3dShape`] and the device's [`Capabilities`].
//! conv3d.rs executes them; the tests below check them without a GPU. Thresholds are in
//! [`super::policy`].
//!
//! | pass | plan |
//! |---|---|
//! | which kernels | [`route`]: 1x1x1 stride-1 unpadded convs on the matmul kernels; else the tiled family (conv3d_tiled.rs) or the register one, by variant |
//! | weight repack | `conv3d_repack_weight_forward` / `_backward_input`, one invocation per 4 packed floats |
//! | forward | `conv3d_forward`; its subgroup twin `conv3d_forward_subgroup_x4` (input rows whole vec4s) or `conv3d_forward_subgroup` (x's vec4 view covers it) where the output z extent is a multiple of 4 and a (b, channel block)'s invocations fill whole subgroups; workgroups shrunk by [`Capabilities::workgroup_size_for`] |
//! | input gradient | stride 1 with pad < kernel: the forward on the flipped weight ([`BackwardInputPlan::Transposed`]); else `conv3d_backward_input` or its `_subgroup` twin (input z a multiple of 4, subgroups filled) |
//! | weight gradient | at most `CONV_LANES_MAX_PAIRS` (c_in, tap) pairs: `conv3d_backward_weight_lanes` (`_x4` where every lane gets a quad of each row); else gy packed channels-last, the split-K `conv3d_backward_weight` or its `_subgroup` twin; then the reduce over splits (`_vec4` where the weight count is a multiple of 4) |
//! | bias gradient | `conv3d_backward_bias` (`_vec4` where each channel's voxels are whole vec4s), one workgroup per channel |
use bytemuck::{Pod, Zeroable};

use super::conv3d::{Conv3dVariant, KERNEL, KERNEL_SUBGROUP, POINTWISE_VIA_MATMUL};
use super::matmul::MatmulVariant;
use super::policy::{
    conv_weight_grad_co_block, conv_z_tile, Capabilities, CONV_LANES_MAX_PAIRS,
    CONV_MAX_WEIGHT_GRAD_SPLITS, CONV_WEIGHT_GRAD_INVOCATIONS,
};
use super::reference::Conv3dShape;
use crate::gpu::{workgroups_for, Kernel, Workgroups};
use crate::{Error, Result};

/// Invocations per workgroup of the 1-D entry points (also the bias reduction's width,
/// which must be a power of two <= 256).
pub const WG: usize = 64;
/// Channel block of forward / backward-input (CO_TILE in the WGSL).
pub const CO_TILE: usize = 8;
/// Largest z block per invocation of forward / backward-input (Z_MAX in the WGSL).
pub const Z_MAX: usize = 16;
/// y rows per invocation of forward / backward-input (Y_TILE).
pub const Y_TILE: usize = 2;
/// Private z-window capacity (WIN_MAX).
pub const WIN_MAX: usize = 34;
/// Lanes that share a chunk of output rows in `conv3d_backward_weight_lanes` (BWL_LANES).
pub const BWL_LANES: usize = 8;

/// Mirrors `Conv3dParams` in the WGSL (16 u32).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Pod, Zeroable)]
pub struct Conv3dParams {
    pub batch: u32,
    pub c_in: u32,
    pub c_out: u32,
    pub c_out_padded: u32,
    pub in_x: u32,
    pub in_y: u32,
    pub in_z: u32,
    pub c_in_padded: u32,
    pub out_x: u32,
    pub out_y: u32,
    pub out_z: u32,
    pub rows_per_split: u32,
    pub splits: u32,
    pub count: u32,
    pub pad: [u32; 2],
}

impl Conv3dParams {
    pub fn new(s: &Conv3dShape) -> Self {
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

/// Which kernels run a conv's passes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Conv3dRoute {
    /// A 1x1x1 conv with stride 1 and no padding is a GEMM: the matmul kernels of this
    /// variant.
    Pointwise(MatmulVariant),
    /// conv3d_tiled.wgsl.
    Tiled,
    /// conv3d.wgsl and its subgroup module, planned here.
    Register,
}

/// The kernels for `s` on `variant`.
pub fn route(s: &Conv3dShape, variant: Conv3dVariant) -> Conv3dRoute {
    match variant {
        _ if POINTWISE_VIA_MATMUL && is_pointwise(s) => Conv3dRoute::Pointwise(match variant {
            Conv3dVariant::Register => MatmulVariant::Register,
            Conv3dVariant::Tiled => MatmulVariant::Tiled,
        }),
        Conv3dVariant::Tiled => Conv3dRoute::Tiled,
        Conv3dVariant::Register => Conv3dRoute::Register,
    }
}

/// Kernel 1, stride 1, no padding.
pub fn is_pointwise(s: &Conv3dShape) -> bool {
    s.kernel == 1 && s.stride == 1 && s.pad == 0
}

/// One dispatch of the register conv family.
#[derive(Clone, Debug, PartialEq)]
pub struct ConvLaunch {
    /// The entry is in the subgroup module ([`KERNEL_SUBGROUP`]), not [`KERNEL`].
    pub subgroup_module: bool,
    pub entry: &'static str,
    pub constants: Vec<(&'static str, f64)>,
    pub params: Conv3dParams,
    pub workgroups: Workgroups,
    /// Invocations the pass needs (the workgroups hold at least these).
    pub invocations: usize,
    /// Invocations per workgroup.
    pub workgroup_size: usize,
}

impl ConvLaunch {
    fn new(
        entry: &'static str,
        constants: Vec<(&'static str, f64)>,
        params: Conv3dParams,
        invocations: usize,
    ) -> ConvLaunch {
        ConvLaunch {
            subgroup_module: false,
            entry,
            constants,
            params,
            workgroups: workgroups_for(invocations, WG),
            invocations,
            workgroup_size: WG,
        }
    }

    /// The WGSL module holding the entry.
    pub fn kernel(&self) -> &'static Kernel {
        if self.subgroup_module {
            &KERNEL_SUBGROUP
        } else {
            &KERNEL
        }
    }

    /// The twin `twin` in the subgroup module where whole subgroups share a block of
    /// `per_block` invocations and `fits` holds.
    fn twin_where(
        mut self,
        caps: &Capabilities,
        per_block: usize,
        fits: bool,
        twin: &'static str,
    ) -> Self {
        if fits
            && caps
                .subgroup_lanes
                .is_some_and(|s| per_block.is_multiple_of(s as usize))
        {
            self.subgroup_module = true;
            self.entry = twin;
        }
        self
    }
}

/// The override constants every pass of `s` starts from.
pub fn constants(s: &Conv3dShape) -> Vec<(&'static str, f64)> {
    vec![
        ("KSIZE", s.kernel as f64),
        ("STRIDE", s.stride as f64),
        ("PAD", s.pad as f64),
        ("WG", WG as f64),
    ]
}

/// The weight repack `entry` of `s` into `len` floats (one invocation per 4 packed
/// floats; the padded channel counts are multiples of 8).
fn repack(
    entry: &'static str,
    constants: Vec<(&'static str, f64)>,
    s: &Conv3dShape,
    len: usize,
) -> ConvLaunch {
    ConvLaunch::new(entry, constants, Conv3dParams::new(s), len / 4)
}

/// The forward's weight repack into [c_in, taps, c_out_padded].
pub fn plan_forward_repack(s: &Conv3dShape) -> ConvLaunch {
    let len = s.c_in * s.kernel.pow(3) * s.c_out.next_multiple_of(CO_TILE);
    repack("conv3d_repack_weight_forward", constants(s), s, len)
}

/// The forward on a repacked weight; `x_vec4_view_covers`: the input's binding covers its
/// last vec4 (what the unaligned subgroup twin reads).
pub fn plan_forward(
    s: &Conv3dShape,
    has_bias: bool,
    x_vec4_view_covers: bool,
    caps: &Capabilities,
) -> ConvLaunch {
    let mut c = constants(s);
    c.push(("HAS_BIAS", if has_bias { 1.0 } else { 0.0 }));
    let o = s.out_dims();
    let z = conv_z_tile(o[2], s.kernel, s.stride, false);
    c.push(("Z_TILE", z as f64));
    let p = Conv3dParams::new(s);
    // one invocation per (b, 8-channel block, ox, pair of oy, block of Z_TILE z)
    let per_block = o[0] * o[1].div_ceil(Y_TILE) * o[2].div_ceil(z);
    let n = s.batch * (p.c_out_padded as usize / CO_TILE) * per_block;
    // The twin with vec4 z windows where the input's rows are whole vec4s, else the one that
    // picks its windows out of aligned vec4s, which needs the binding to cover x's last vec4.
    let aligned = s.in_dims[2].is_multiple_of(4);
    let twin = if aligned {
        "conv3d_forward_subgroup_x4"
    } else {
        "conv3d_forward_subgroup"
    };
    let fits = o[2].is_multiple_of(4) && (aligned || x_vec4_view_covers);
    // Small dispatches in smaller workgroups, so that every thread of a CPU adapter gets one.
    let wg = caps.workgroup_size_for(n, WG);
    for k in c.iter_mut().filter(|k| k.0 == "WG") {
        k.1 = wg as f64;
    }
    let mut l = ConvLaunch::new("conv3d_forward", c, p, n);
    l.workgroups = workgroups_for(n, wg);
    l.workgroup_size = wg;
    l.twin_where(caps, per_block, fits, twin)
}

/// The forward conv that computes the input gradient of a stride-1 conv `s`: gy
/// convolved with the weight's taps flipped and its channel axes swapped, padded by
/// k - 1 - pad (None where that is negative, or for stride 2). The forward kernel runs
/// closer to the multiply-add ceiling than the gather form (docs/lavapipe.md).
pub fn transposed_forward(s: &Conv3dShape) -> Option<Conv3dShape> {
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

/// How the register family computes an input gradient.
#[derive(Clone, Debug, PartialEq)]
pub enum BackwardInputPlan {
    /// The repack (taps flipped), then the forward of this shape on it
    /// ([`plan_forward`], no bias).
    Transposed {
        repack: ConvLaunch,
        forward: Conv3dShape,
    },
    /// The repack, then the gather form of the transposed conv.
    Gather {
        repack: ConvLaunch,
        gather: ConvLaunch,
    },
}

/// The input gradient of `s`.
pub fn plan_backward_input(s: &Conv3dShape, caps: &Capabilities) -> BackwardInputPlan {
    let mut c = constants(s);
    let transposed = transposed_forward(s);
    c.push(("FLIP_TAPS", if transposed.is_some() { 1.0 } else { 0.0 }));
    let len = s.c_out * s.kernel.pow(3) * s.c_in.next_multiple_of(CO_TILE);
    let repack = repack("conv3d_repack_weight_backward_input", c.clone(), s, len);
    if let Some(forward) = transposed {
        return BackwardInputPlan::Transposed { repack, forward };
    }
    let i = s.in_dims;
    let z = conv_z_tile(i[2], s.kernel, s.stride, true);
    let p = Conv3dParams::new(s);
    // one invocation per (b, 8-channel ci block, ix, pair of iy, block of Z_TILE z)
    let per_block = i[0] * i[1].div_ceil(Y_TILE) * i[2].div_ceil(z);
    let n = s.batch * (p.c_in_padded as usize / CO_TILE) * per_block;
    c.push(("Z_TILE", z as f64));
    let gather = ConvLaunch::new("conv3d_backward_input", c, p, n).twin_where(
        caps,
        per_block,
        i[2].is_multiple_of(4),
        "conv3d_backward_input_subgroup",
    );
    BackwardInputPlan::Gather { repack, gather }
}

/// How the register family computes a weight gradient: `main` writes
/// `partial_len` floats of split partials, `reduce` sums them into the gradient.
#[derive(Clone, Debug, PartialEq)]
pub struct WeightGradPlan {
    /// gy packed channels-last first (`packed_len` floats), for the split-K kernel.
    pub pack: Option<(ConvLaunch, usize)>,
    pub main: ConvLaunch,
    pub partial_len: usize,
    pub reduce: ConvLaunch,
}

/// (splits, output rows per split) of the split-K weight gradient: about
/// `CONV_WEIGHT_GRAD_INVOCATIONS` invocations, at most one split per output row (b, x, y).
pub fn weight_grad_splits(s: &Conv3dShape) -> (usize, usize) {
    let o = s.out_dims();
    let rows = s.batch * o[0] * o[1];
    let per_split = s.c_out.div_ceil(conv_weight_grad_co_block(s.c_out)) * s.c_in * s.kernel;
    let wanted = CONV_WEIGHT_GRAD_INVOCATIONS
        .div_ceil(per_split)
        .clamp(1, rows.clamp(1, CONV_MAX_WEIGHT_GRAD_SPLITS));
    let rows_per_split = rows.div_ceil(wanted).max(1);
    (rows.div_ceil(rows_per_split), rows_per_split)
}

/// The weight gradient of `s`.
pub fn plan_backward_weight(s: &Conv3dShape, caps: &Capabilities) -> WeightGradPlan {
    if s.c_in * s.kernel.pow(3) <= CONV_LANES_MAX_PAIRS {
        return plan_backward_weight_lanes(s);
    }
    let co = conv_weight_grad_co_block(s.c_out);
    let mut c = constants(s);
    c.push(("BWW_CO", co as f64));
    let mut p = Conv3dParams::new(s);
    let (splits, rows_per_split) = weight_grad_splits(s);
    p.splits = splits as u32;
    p.rows_per_split = rows_per_split as u32;
    p.count = s.weight_len() as u32;
    p.c_out_padded = s.c_out.next_multiple_of(co) as u32;
    let cop = p.c_out_padded as usize;
    let voxels = s.batch * s.out_dims().iter().product::<usize>();
    // one invocation per (b, voxel)
    let pack = ConvLaunch::new("conv3d_pack_channels_last", c.clone(), p, voxels);
    // one invocation per (split, BWW_CO-channel block, ci, kd)
    let per_block = s.c_in * s.kernel;
    let n = splits * (cop / co) * per_block;
    let main = ConvLaunch::new("conv3d_backward_weight", c.clone(), p, n).twin_where(
        caps,
        per_block,
        true,
        "conv3d_backward_weight_subgroup",
    );
    WeightGradPlan {
        pack: Some((pack, voxels * cop)),
        main,
        partial_len: splits * cop * s.c_in * s.kernel.pow(3),
        reduce: plan_reduce(s, c, p),
    }
}

/// The sum of the split partials into the [c_out, c_in, k, k, k] gradient, on vec4s of
/// neighbouring weights where their count allows (split sizes always do).
fn plan_reduce(s: &Conv3dShape, c: Vec<(&'static str, f64)>, p: Conv3dParams) -> ConvLaunch {
    let count = s.weight_len();
    if count.is_multiple_of(4) {
        ConvLaunch::new("conv3d_backward_weight_reduce_vec4", c, p, count / 4)
    } else {
        ConvLaunch::new("conv3d_backward_weight_reduce", c, p, count)
    }
}

/// Weight gradient of a conv with at most `CONV_LANES_MAX_PAIRS` (c_in, tap) pairs (a
/// 1-channel first conv): gy read channels-first, no pack, splits in groups of
/// [`BWL_LANES`] sharing a chunk of output rows, then the usual reduce. The `_x4` twin (4
/// z per lane and step, gy as vec4s) where every lane gets a quad of each row.
fn plan_backward_weight_lanes(s: &Conv3dShape) -> WeightGradPlan {
    let c = constants(s);
    let mut p = Conv3dParams::new(s);
    let o = s.out_dims();
    let rows = s.batch * o[0] * o[1];
    let co_blocks = s.c_out.div_ceil(CO_TILE);
    let chunks = CONV_WEIGHT_GRAD_INVOCATIONS
        .div_ceil(BWL_LANES * co_blocks)
        .clamp(1, rows.clamp(1, CONV_MAX_WEIGHT_GRAD_SPLITS / BWL_LANES));
    let rows_per_chunk = rows.div_ceil(chunks).max(1);
    let splits = BWL_LANES * rows.div_ceil(rows_per_chunk);
    p.splits = splits as u32;
    p.rows_per_split = rows_per_chunk as u32;
    p.count = s.weight_len() as u32;
    p.c_out_padded = (co_blocks * CO_TILE) as u32;
    let entry = if o[2].is_multiple_of(4) && o[2] / 4 >= BWL_LANES {
        "conv3d_backward_weight_lanes_x4"
    } else {
        "conv3d_backward_weight_lanes"
    };
    WeightGradPlan {
        pack: None,
        main: ConvLaunch::new(entry, c.clone(), p, splits * co_blocks),
        partial_len: splits * co_blocks * CO_TILE * s.c_in * s.kernel.pow(3),
        reduce: plan_reduce(s, c, p),
    }
}

/// The bias gradient: one workgroup per channel, gy read as vec4s where each channel's
/// voxels are whole vec4s. Err where the channels exceed the grid's x limit.
pub fn plan_backward_bias(s: &Conv3dShape, caps: &Capabilities) -> Result<ConvLaunch> {
    let groups = u32::try_from(s.c_out)
        .ok()
        .filter(|&n| n <= caps.max_workgroups_per_dimension)
        .ok_or_else(|| Error::shape(format!("conv3d bias gradient: {} channels", s.c_out)))?;
    let vec4 = s.out_dims().iter().product::<usize>().is_multiple_of(4);
    let entry = if vec4 {
        "conv3d_backward_bias_vec4"
    } else {
        "conv3d_backward_bias"
    };
    let mut l = ConvLaunch::new(entry, constants(s), Conv3dParams::new(s), s.c_out * WG);
    l.workgroups = Workgroups::Grid([groups, 1, 1]);
    Ok(l)
}

/// The params structs of this file and the kernel modules they mirror (checked against
/// the WGSL by `gpu::params_layout`).
#[cfg(test)]
pub(crate) fn params_mirrors() -> Vec<crate::gpu::params_layout::Mirror> {
    let mirror = crate::gpu::params_layout::mirror!(
        KERNEL,
        Conv3dParams {
            batch,
            c_in,
            c_out,
            c_out_padded,
            in_x,
            in_y,
            in_z,
            c_in_padded,
            out_x,
            out_y,
            out_z,
            rows_per_split,
            splits,
            count,
            pad
        }
    );
    crate::gpu::params_layout::for_kernels(mirror, &[&KERNEL, &KERNEL_SUBGROUP])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::KernelVariants;
    use crate::ops::conv3d::unsupported;

    fn caps(lanes: Option<u32>, threads: usize) -> Capabilities {
        Capabilities {
            cpu: true,
            subgroup_lanes: lanes,
            threads,
            max_workgroups_per_dimension: 65535,
            variants: KernelVariants::Auto,
        }
    }

    fn constant(l: &ConvLaunch, name: &str) -> Option<usize> {
        l.constants
            .iter()
            .find(|c| c.0 == name)
            .map(|c| c.1 as usize)
    }

    /// The launch's workgroups hold its invocations, with fewer than one workgroup spare,
    /// within the limit of a linear dispatch.
    fn check_workgroups(l: &ConvLaunch) {
        let Workgroups::Linear(w) = l.workgroups else {
            panic!("{l:?}")
        };
        assert_eq!(
            w as usize,
            l.invocations.div_ceil(l.workgroup_size).max(1),
            "{l:?}"
        );
        assert!((w as u64) < 65535u64.pow(3));
        assert!(
            l.subgroup_module == l.entry.ends_with("subgroup") || l.entry.ends_with("subgroup_x4")
        );
    }

    /// Every supported (kernel, stride, padding) on odd and even extents and channels.
    fn shapes() -> Vec<Conv3dShape> {
        let mut out = Vec::new();
        for kernel in 1..=4 {
            for stride in 1..=2 {
                for pad in 0..=kernel {
                    if unsupported(kernel, stride, pad).is_some() {
                        continue;
                    }
                    for dims in [[4, 4, 4], [5, 6, 7], [8, 8, 8], [16, 9, 16], [33, 3, 32]] {
                        for (c_in, c_out) in [(1, 1), (1, 8), (3, 9), (8, 16), (16, 16), (33, 64)] {
                            for batch in [1, 2] {
                                let s = Conv3dShape {
                                    batch,
                                    c_in,
                                    c_out,
                                    in_dims: dims,
                                    kernel,
                                    stride,
                                    pad,
                                };
                                if s.problem().is_none() {
                                    out.push(s);
                                }
                            }
                        }
                    }
                }
            }
        }
        out
    }

    /// A forward plan's invocations cover (b, channel block, x, y pair, z block) exactly.
    fn check_forward(s: &Conv3dShape, l: &ConvLaunch, c: &Capabilities) {
        let o = s.out_dims();
        let z = constant(l, "Z_TILE").unwrap();
        assert!([4, 8, 16].contains(&z) && z <= Z_MAX);
        let per_block = o[0] * o[1].div_ceil(Y_TILE) * o[2].div_ceil(z);
        assert_eq!(
            l.invocations,
            s.batch * s.c_out.div_ceil(CO_TILE) * per_block
        );
        assert_eq!(constant(l, "WG"), Some(l.workgroup_size));
        let min = c.subgroup_lanes.unwrap_or(8) as usize;
        assert!(WG % l.workgroup_size == 0 && l.workgroup_size >= min.min(WG));
        if l.subgroup_module {
            assert!(o[2] % 4 == 0 && per_block % c.subgroup_lanes.unwrap() as usize == 0);
        }
        check_workgroups(l);
    }

    #[test]
    fn plan_conv3d_every_pass_covers_its_output_once() {
        let mut n = 0;
        for c in [
            caps(None, 2),
            caps(Some(8), 2),
            caps(Some(8), 64),
            caps(Some(32), 4),
        ] {
            for s in shapes() {
                let repack = plan_forward_repack(&s);
                assert_eq!(
                    repack.invocations * 4,
                    s.c_in * s.kernel.pow(3) * s.c_out.next_multiple_of(8)
                );
                check_workgroups(&repack);
                for covers in [false, true] {
                    check_forward(&s, &plan_forward(&s, true, covers, &c), &c);
                }
                match plan_backward_input(&s, &c) {
                    BackwardInputPlan::Transposed { repack, forward } => {
                        assert!(s.stride == 1 && s.pad < s.kernel);
                        assert_eq!((forward.out_dims(), forward.c_out), (s.in_dims, s.c_in));
                        assert_eq!(constant(&repack, "FLIP_TAPS"), Some(1));
                        check_forward(&forward, &plan_forward(&forward, false, true, &c), &c);
                    }
                    BackwardInputPlan::Gather { repack, gather } => {
                        assert!(s.stride == 2 || s.pad >= s.kernel);
                        assert_eq!(constant(&repack, "FLIP_TAPS"), Some(0));
                        let i = s.in_dims;
                        let z = constant(&gather, "Z_TILE").unwrap();
                        let per_block = i[0] * i[1].div_ceil(Y_TILE) * i[2].div_ceil(z);
                        assert_eq!(
                            gather.invocations,
                            s.batch * s.c_in.div_ceil(CO_TILE) * per_block
                        );
                        check_workgroups(&gather);
                    }
                }
                let w = plan_backward_weight(&s, &c);
                let o = s.out_dims();
                let rows = s.batch * o[0] * o[1];
                let (splits, per) = (
                    w.main.params.splits as usize,
                    w.main.params.rows_per_split as usize,
                );
                let chunks = if w.pack.is_none() {
                    splits / BWL_LANES
                } else {
                    splits
                };
                assert!(chunks * per >= rows && (chunks - 1) * per < rows, "{s:?}");
                assert!(splits <= CONV_MAX_WEIGHT_GRAD_SPLITS);
                assert_eq!(w.reduce.params, w.main.params);
                let vec4 = if w.reduce.entry.ends_with("vec4") {
                    4
                } else {
                    1
                };
                assert_eq!(w.reduce.invocations * vec4, s.weight_len());
                let cop = w.main.params.c_out_padded as usize;
                assert_eq!(w.partial_len, splits * cop * s.c_in * s.kernel.pow(3));
                if let Some((pack, len)) = &w.pack {
                    assert_eq!(*len, pack.invocations * cop);
                    check_workgroups(pack);
                }
                check_workgroups(&w.main);
                check_workgroups(&w.reduce);
                let b = plan_backward_bias(&s, &c).unwrap();
                assert_eq!(b.workgroups, Workgroups::Grid([s.c_out as u32, 1, 1]));
                n += 1;
            }
        }
        assert!(n > 1000, "{n}");
    }

    #[test]
    fn plan_conv3d_picks_the_documented_entries() {
        let shape = |c_in, c_out, d, kernel, stride, pad| Conv3dShape {
            batch: 1,
            c_in,
            c_out,
            in_dims: [d, d, d],
            kernel,
            stride,
            pad,
        };
        let c = caps(Some(8), 2);
        // routes: 1x1x1 unpadded stride 1 to the matmul kernels
        assert_eq!(
            route(&shape(8, 8, 8, 1, 1, 0), Conv3dVariant::Register),
            Conv3dRoute::Pointwise(MatmulVariant::Register)
        );
        assert_eq!(
            route(&shape(8, 8, 8, 1, 1, 0), Conv3dVariant::Tiled),
            Conv3dRoute::Pointwise(MatmulVariant::Tiled)
        );
        assert_eq!(
            route(&shape(8, 8, 8, 1, 2, 0), Conv3dVariant::Register),
            Conv3dRoute::Register
        );
        assert_eq!(
            route(&shape(8, 8, 8, 3, 1, 1), Conv3dVariant::Tiled),
            Conv3dRoute::Tiled
        );
        // forward: the subgroup twin on whole-vec4 rows; z blocks by the table
        let f = plan_forward(&shape(32, 32, 32, 3, 1, 1), false, false, &c);
        assert_eq!(
            (f.entry, constant(&f, "Z_TILE")),
            ("conv3d_forward_subgroup_x4", Some(16))
        );
        let f = plan_forward(&shape(16, 16, 4, 3, 1, 1), false, false, &c);
        assert_eq!(
            (f.entry, constant(&f, "Z_TILE")),
            ("conv3d_forward_subgroup_x4", Some(4))
        );
        let f = plan_forward(&shape(16, 16, 4, 3, 1, 1), false, false, &caps(None, 2));
        assert_eq!(f.entry, "conv3d_forward");
        // 4^3 output at batch 1 on 2 threads: 8 invocations, workgroups of 8
        assert_eq!(f.workgroup_size, 8);
        // a z extent of 7 cannot be stored as vec4s
        let f = plan_forward(&shape(8, 8, 7, 3, 1, 1), false, true, &c);
        assert_eq!(f.entry, "conv3d_forward");
        // unaligned input rows: the scalar-window twin, where the vec4 view covers x
        let odd = Conv3dShape {
            in_dims: [9, 9, 9],
            ..shape(8, 8, 9, 2, 1, 0)
        };
        assert_eq!(odd.out_dims(), [8, 8, 8]);
        assert_eq!(
            plan_forward(&odd, false, true, &c).entry,
            "conv3d_forward_subgroup"
        );
        assert_eq!(plan_forward(&odd, false, false, &c).entry, "conv3d_forward");
        // input gradient: stride 2 gathers
        match plan_backward_input(&shape(16, 32, 16, 3, 2, 1), &c) {
            BackwardInputPlan::Gather { gather, .. } => {
                assert_eq!(
                    (gather.entry, constant(&gather, "Z_TILE")),
                    ("conv3d_backward_input_subgroup", Some(8))
                );
            }
            p => panic!("{p:?}"),
        }
        // weight gradient: 8 (c_in, tap) pairs on the lanes kernel, x4 with 32 z
        let w = plan_backward_weight(&shape(1, 16, 33, 2, 1, 0), &c);
        assert_eq!(
            (w.main.entry, w.pack.is_none()),
            ("conv3d_backward_weight_lanes_x4", true)
        );
        let w = plan_backward_weight(&shape(1, 16, 9, 2, 1, 0), &c);
        assert_eq!(w.main.entry, "conv3d_backward_weight_lanes");
        let w = plan_backward_weight(&shape(16, 16, 16, 3, 1, 1), &c);
        assert_eq!(
            (w.main.entry, constant(&w.main, "BWW_CO")),
            ("conv3d_backward_weight_subgroup", Some(16))
        );
        assert_eq!(w.reduce.entry, "conv3d_backward_weight_reduce_vec4");
        let w = plan_backward_weight(&shape(3, 8, 16, 3, 1, 1), &caps(None, 2));
        assert_eq!(
            (w.main.entry, constant(&w.main, "BWW_CO")),
            ("conv3d_backward_weight", Some(8))
        );
        assert_eq!(w.reduce.entry, "conv3d_backward_weight_reduce_vec4");
        let w = plan_backward_weight(&shape(3, 3, 16, 3, 1, 1), &c);
        assert_eq!(w.reduce.entry, "conv3d_backward_weight_reduce");
        // bias: vec4 where each channel's voxels are
        assert_eq!(
            plan_backward_bias(&shape(8, 8, 7, 3, 1, 1), &c)
                .unwrap()
                .entry,
            "conv3d_backward_bias"
        );
        assert_eq!(
            plan_backward_bias(&shape(8, 8, 8, 3, 1, 1), &c)
                .unwrap()
                .entry,
            "conv3d_backward_bias_vec4"
        );
        let mut tiny = c;
        tiny.max_workgroups_per_dimension = 4;
        assert!(plan_backward_bias(&shape(8, 8, 8, 3, 1, 1), &tiny).is_err());
    }

    #[test]
    fn plan_conv3d_tiled_grid_covers_each_gemm() {
        use crate::ops::conv3d_tiled::{plan, Mode};
        for s in shapes() {
            for mode in [Mode::Forward, Mode::BackwardInput, Mode::BackwardWeight] {
                let p = plan(&s, mode, false).unwrap();
                let (m, n) = (p.params.m as usize, p.params.n as usize);
                let tm = p.constants.iter().find(|c| c.0 == "TM").unwrap().1 as usize;
                let Workgroups::Grid([x, y, z]) = p.workgroups else {
                    panic!()
                };
                assert_eq!(y as usize, m.div_ceil(16 * tm));
                if mode == Mode::BackwardWeight {
                    assert_eq!(x as usize, n.div_ceil(64));
                    assert_eq!(z as usize, p.splits);
                    let (k, per) = (p.params.k as usize, p.params.k_per_split as usize);
                    assert!(per % 16 == 0 && p.splits * per >= k && (p.splits - 1) * per < k);
                } else {
                    assert!(x as usize * z as usize >= n.div_ceil(64));
                    assert!((x as usize) * (z as usize - 1) < n.div_ceil(64));
                    assert_eq!(p.splits, 1);
                }
                assert!(x <= 65535 && y <= 65535 && z <= 65535);
            }
        }
    }
}
