//! The launch plan of one matrix product: which entry point of shaders/matmul.wgsl (or its
//! subgroup module) runs a [`Gemm`], with which override constants, params, K splits and
//! workgroups, as a pure function of the product's shape and the device's
//! [`Capabilities`]. [`super::matmul::gemm`] executes the plan; the tests below check
//! plans without a GPU.
//!
//! The choice, in the order [`plan`] makes it (thresholds in [`super::policy`]):
//!
//! | condition | plan |
//! |---|---|
//! | no outputs | [`MatmulPlan::Empty`] |
//! | register, not K-lanes, not N1, C's rows cannot fill subgroups but Cᵀ's can, K ≥ `SWAP_MIN_K` | [`MatmulPlan::Swapped`]: Cᵀ = op(B)ᵀ op(A)ᵀ, then transposed |
//! | register, would run on `matmul_subgroup_rows16` with B transposed, m ≥ `TRANSPOSE_B_MIN_ROWS` | [`MatmulPlan::UntransposedB`]: Bᵀ stored first |
//! | tiled variant | `matmul_tiled`, 64 x 64 tiles of C per workgroup, no splits |
//! | register, n = 1, A not transposed, K a multiple of 4, one split | `matmul_n1`: 4 rows per invocation |
//! | register, no bias, B transposed, A not, K split | `matmul_k_lanes4` (K and the split a multiple of 4) or `matmul_k_lanes` |
//! | register, n a multiple of 4, the column blocks of a row block fill whole subgroups | the subgroup kernels: `matmul_subgroup_rows16_b4` / `_rows16` (m > 8: 16-row blocks; `_b4` where B is not transposed), else `matmul_subgroup_b4` (B not transposed), `matmul_subgroup_bk4` (K and the split a multiple of 4), `matmul_subgroup` |
//! | register, n a multiple of 4 | `matmul_store4` (C stored as vec4s) |
//! | register | `matmul`: an 8 x 8 block of C per invocation |
//!
//! K splits (register only): one unless the output blocks give fewer than
//! `SPLIT_BELOW_INVOCATIONS` invocations and K holds slices of `MIN_K_PER_SPLIT`; split
//! products write `[splits, batch, m, n]` partials that the launcher sums. A leaky ReLU
//! asked for runs in the epilogue only on `matmul_subgroup_rows16_b4` without splits.
use bytemuck::{Pod, Zeroable};

use super::matmul::{BiasAxis, Gemm, MatmulVariant, KERNEL, KERNEL_SUBGROUP};
use super::policy::{
    Capabilities, MIN_K_PER_SPLIT, SPLIT_BELOW_INVOCATIONS, SWAP_MIN_K, TRANSPOSE_B_MIN_ROWS,
};
use crate::gpu::{workgroups_for, Kernel, Workgroups};
use crate::{Error, Result};

/// Invocations per workgroup of the register entries (WG in the WGSL).
pub const WG: usize = 64;
/// Output block of one register invocation (RM x RN in the WGSL).
pub const BLOCK: usize = 8;
/// Rows per invocation of `matmul_n1` (N1_ROWS in the WGSL).
pub const N1_ROWS: usize = 4;
/// Output tile of one `matmul_tiled` workgroup.
pub const TILE: usize = 64;
/// Lanes of one k chunk in `matmul_k_lanes` (K_LANES in the WGSL).
pub const K_LANES: usize = 8;

/// Mirrors `MatmulParams` in the WGSL.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, Pod, Zeroable)]
pub struct MatmulParams {
    pub m: u32,
    pub n: u32,
    pub k: u32,
    pub batch: u32,
    pub a_batch_stride: u32,
    pub b_batch_stride: u32,
    pub c_batch_stride: u32,
    pub k_per_split: u32,
}

/// What [`super::matmul::gemm`] does for one product.
#[derive(Clone, Debug)]
pub enum MatmulPlan {
    /// Nothing to compute: the output has no elements.
    Empty,
    /// Compute Cᵀ as this product (operands swapped, transposes flipped, the bias on the
    /// other axis), then transpose each batch entry.
    Swapped(Gemm),
    /// Store B (n x k) transposed as k x n first, then run this product.
    UntransposedB(Gemm),
    /// One dispatch.
    Launch(MatmulLaunch),
}

/// One dispatch of a matmul entry point.
#[derive(Clone, Debug)]
pub struct MatmulLaunch {
    /// The entry is in the subgroup module ([`KERNEL_SUBGROUP`]), not [`KERNEL`].
    pub subgroup_module: bool,
    pub entry: &'static str,
    pub constants: Vec<(&'static str, f64)>,
    pub params: MatmulParams,
    pub workgroups: Workgroups,
    /// K splits: C is their sum (the dispatch writes `splits` partial products).
    pub splits: usize,
    /// Rows x columns of C one work unit computes: an invocation of the register entries,
    /// a workgroup of `matmul_tiled`.
    pub block: [usize; 2],
    /// Invocations per work unit's workgroup: `WG` for the register entries (one work
    /// unit each), 1 for `matmul_tiled` (a work unit is a workgroup).
    pub units_per_workgroup: usize,
    /// Whether the leaky ReLU asked for runs in the kernel's epilogue.
    pub leaky_applied: bool,
}

impl MatmulLaunch {
    /// The WGSL module holding the entry.
    pub fn kernel(&self) -> &'static Kernel {
        if self.subgroup_module {
            &KERNEL_SUBGROUP
        } else {
            &KERNEL
        }
    }
}

fn to_u32(v: usize, what: &str) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::shape(format!("{what}: {v} does not fit in 32 bits")))
}

/// The plan of `g` with a bias on `bias`'s axis and, where asked, a leaky ReLU of slope
/// `leaky` after it, on a device of `caps`.
pub fn plan(
    g: &Gemm,
    bias: Option<BiasAxis>,
    leaky: Option<f32>,
    caps: &Capabilities,
) -> Result<MatmulPlan> {
    let lanes = caps.subgroup_lanes.map(|s| s as usize);
    let k_lanes = takes_k_lanes(g, bias);
    if !k_lanes && !takes_n1(g) {
        if let Some(t) = swapped_for_subgroup(lanes, g) {
            return Ok(MatmulPlan::Swapped(t));
        }
    }
    if let Some(t) = untransposed_b_for_subgroup(lanes, g, k_lanes) {
        return Ok(MatmulPlan::UntransposedB(t));
    }
    let (splits, k_per_split) = if k_lanes {
        k_lane_splits(g)
    } else {
        k_splits(g)
    };
    if splits * g.batch * g.m * g.n == 0 {
        return Ok(MatmulPlan::Empty);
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
    let mut constants = vec![
        ("TRANS_A", flag(g.trans_a)),
        ("TRANS_B", flag(g.trans_b)),
        ("HAS_BIAS", flag(bias.is_some())),
        ("BIAS_ROWS", flag(bias == Some(BiasAxis::Rows))),
        ("WG", WG as f64),
    ];
    let mut launch = MatmulLaunch {
        subgroup_module: false,
        entry: "matmul_tiled",
        constants: Vec::new(),
        params,
        workgroups: Workgroups::Linear(1),
        splits,
        block: [BLOCK, BLOCK],
        units_per_workgroup: WG,
        leaky_applied: false,
    };
    if g.variant == MatmulVariant::Tiled {
        launch.workgroups = Workgroups::Grid([
            to_u32(g.n.div_ceil(TILE), what)?,
            to_u32(g.m.div_ceil(TILE), what)?,
            to_u32(g.batch, what)?,
        ]);
        launch.block = [TILE, TILE];
        launch.units_per_workgroup = 1;
        launch.constants = constants;
        return Ok(MatmulPlan::Launch(launch));
    }
    // Both operands' rows whole vec4s along k, and chunks of whole vec4s.
    let lanes4 = g.k.is_multiple_of(4) && k_per_split.is_multiple_of(4);
    let (entry, block) = register_entry(g, lanes, k_lanes, lanes4, splits);
    launch.subgroup_module = entry.starts_with("matmul_subgroup");
    launch.entry = entry;
    launch.block = block;
    launch.workgroups = workgroups_for(
        splits * g.batch * g.m.div_ceil(block[0]) * g.n.div_ceil(block[1]),
        WG,
    );
    // The epilogue's leaky ReLU, where the entry has one and C is not a sum of splits.
    launch.leaky_applied = leaky.is_some() && entry == "matmul_subgroup_rows16_b4" && splits == 1;
    if launch.leaky_applied {
        constants.push(("LEAKY", 1.0));
        constants.push(("LEAKY_SLOPE", leaky.unwrap_or(0.0) as f64));
    }
    launch.constants = constants;
    Ok(MatmulPlan::Launch(launch))
}

/// The register entry point of `g` and the block of C one invocation computes.
fn register_entry(
    g: &Gemm,
    lanes: Option<usize>,
    k_lanes: bool,
    lanes4: bool,
    splits: usize,
) -> (&'static str, [usize; 2]) {
    if !k_lanes && splits == 1 && takes_n1(g) {
        return ("matmul_n1", [N1_ROWS, 1]);
    }
    // Rows of C whole vec4s: the register kernels store vec4s.
    let store4 = g.n.is_multiple_of(4);
    // A shared across each subgroup where whole subgroups share a row block (their lanes
    // are neighbouring column blocks of one row block).
    let subgroup =
        !k_lanes && store4 && lanes.is_some_and(|s| g.n.div_ceil(BLOCK).is_multiple_of(s));
    // More than 8 rows: 16-row blocks, each B value feeding twice the multiply-adds; B
    // read as vec4s where its rows run along n (not TRANS_B).
    let rows16 = subgroup && g.m > BLOCK;
    let entry = if rows16 && !g.trans_b {
        "matmul_subgroup_rows16_b4"
    } else if rows16 {
        "matmul_subgroup_rows16"
    } else if subgroup && !g.trans_b {
        "matmul_subgroup_b4"
    } else if subgroup && lanes4 {
        "matmul_subgroup_bk4"
    } else if subgroup {
        "matmul_subgroup"
    } else if k_lanes && lanes4 {
        "matmul_k_lanes4"
    } else if k_lanes {
        "matmul_k_lanes"
    } else if store4 {
        "matmul_store4"
    } else {
        "matmul"
    };
    let rows = if rows16 { 2 * BLOCK } else { BLOCK };
    (entry, [rows, BLOCK])
}

/// Whether `g` runs on `matmul_k_lanes`: a register product without a bias, with both
/// operands' rows along k (B transposed, A not) and K split (few outputs, long K), so
/// that neighbouring lanes read neighbouring k.
fn takes_k_lanes(g: &Gemm, bias: Option<BiasAxis>) -> bool {
    bias.is_none()
        && g.variant == MatmulVariant::Register
        && !g.trans_a
        && g.trans_b
        && k_splits(g).0 > 1
}

/// Whether `g` has the shape of `matmul_n1`: one column, A's rows and K whole vec4s (it
/// runs there unless K is split). On the subgroup kernels such a product would run
/// transposed with one real row in 8.
fn takes_n1(g: &Gemm) -> bool {
    g.variant == MatmulVariant::Register && g.n == 1 && !g.trans_a && g.k.is_multiple_of(4)
}

/// Products with B transposed (n x k) that would run on `matmul_subgroup_rows16` and have
/// at least [`TRANSPOSE_B_MIN_ROWS`] rows, enough FLOPs per element of B to pay for
/// transposing it (`k * n` floats moved once against `2 m n k` FLOPs): the same product
/// with B stored k x n, which `matmul_subgroup_rows16_b4` reads as vec4s. None otherwise.
fn untransposed_b_for_subgroup(lanes: Option<usize>, g: &Gemm, k_lanes: bool) -> Option<Gemm> {
    let lanes = lanes?;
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

/// The product Cᵀ = op(B)ᵀ op(A)ᵀ where C's rows cannot take the subgroup kernels (n not
/// a multiple of 4, or too few column blocks to fill a subgroup) but Cᵀ's can, and the
/// product has enough FLOPs per output (k >= [`SWAP_MIN_K`]) to pay for the transpose.
/// None otherwise.
fn swapped_for_subgroup(lanes: Option<usize>, g: &Gemm) -> Option<Gemm> {
    let lanes = lanes?;
    // Rows of this many columns are whole vec4s in blocks that fill whole subgroups.
    let fills = |cols: usize| cols.is_multiple_of(4) && cols.div_ceil(BLOCK).is_multiple_of(lanes);
    let fits =
        g.variant == MatmulVariant::Register && !fills(g.n) && fills(g.m) && g.k >= SWAP_MIN_K;
    fits.then_some(Gemm {
        m: g.n,
        n: g.m,
        // op(B)ᵀ is n x k: stored k x n (B untransposed) is TRANS_A, and so on.
        trans_a: !g.trans_b,
        trans_b: !g.trans_a,
        a_broadcast: g.b_broadcast,
        b_broadcast: g.a_broadcast,
        ..*g
    })
}

/// (splits, K per split) of a register product: one split unless the output blocks give
/// fewer than [`SPLIT_BELOW_INVOCATIONS`] invocations and K is long enough to share out in
/// slices of at least [`MIN_K_PER_SPLIT`]. The tiled variant never splits.
pub fn k_splits(g: &Gemm) -> (usize, usize) {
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

/// The params structs of this file and the kernel modules they mirror (checked against
/// the WGSL by `gpu::params_layout`).
#[cfg(test)]
pub(crate) fn params_mirrors() -> Vec<crate::gpu::params_layout::Mirror> {
    let mirror = crate::gpu::params_layout::mirror!(
        KERNEL,
        MatmulParams {
            m,
            n,
            k,
            batch,
            a_batch_stride,
            b_batch_stride,
            c_batch_stride,
            k_per_split
        }
    );
    crate::gpu::params_layout::for_kernels(mirror, &[&KERNEL, &KERNEL_SUBGROUP])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::KernelVariants;

    fn caps(lanes: Option<u32>) -> Capabilities {
        Capabilities {
            cpu: true,
            subgroup_lanes: lanes,
            threads: 2,
            max_workgroups_per_dimension: 65535,
            variants: KernelVariants::Auto,
        }
    }

    fn gemm(batch: usize, m: usize, n: usize, k: usize) -> Gemm {
        Gemm {
            batch,
            m,
            n,
            k,
            trans_a: false,
            trans_b: false,
            a_broadcast: false,
            b_broadcast: false,
            variant: MatmulVariant::Register,
        }
    }

    /// The launch `g` ends in, following swaps and transposes (at most two steps).
    fn launch_of(g: &Gemm, bias: Option<BiasAxis>, caps: &Capabilities) -> Option<MatmulLaunch> {
        let mut g = *g;
        let mut bias = bias;
        for _ in 0..3 {
            match plan(&g, bias, Some(0.2), caps).unwrap() {
                MatmulPlan::Launch(l) => return Some(l),
                MatmulPlan::Empty => return None,
                MatmulPlan::Swapped(t) => {
                    assert_eq!((t.m, t.n, t.k, t.batch), (g.n, g.m, g.k, g.batch));
                    bias = bias.map(|a| match a {
                        BiasAxis::Rows => BiasAxis::Columns,
                        BiasAxis::Columns => BiasAxis::Rows,
                    });
                    g = t;
                }
                MatmulPlan::UntransposedB(t) => {
                    assert!(g.trans_b && !t.trans_b);
                    g = t;
                }
            }
        }
        panic!("{g:?}: the plan does not end in a launch");
    }

    fn entry(g: &Gemm, bias: Option<BiasAxis>, lanes: Option<u32>) -> &'static str {
        launch_of(g, bias, &caps(lanes)).expect("a launch").entry
    }

    /// The work units of a launch cover C (times its splits) exactly, and its grid is
    /// within the per-dimension limit.
    fn check_covers(g: &Gemm, l: &MatmulLaunch, max: u32) {
        let [rows, cols] = l.block;
        let units = l.splits * g.batch * g.m.div_ceil(rows) * g.n.div_ceil(cols);
        match l.workgroups {
            Workgroups::Linear(w) => {
                let w = w as usize;
                assert_eq!(
                    w,
                    units.div_ceil(l.units_per_workgroup).max(1),
                    "{g:?} {l:?}"
                );
                assert!((w as u64) <= (max as u64).pow(3));
            }
            Workgroups::Grid([x, y, z]) => {
                assert_eq!(l.units_per_workgroup, 1);
                assert_eq!(
                    [x as usize, y as usize, z as usize],
                    [g.n.div_ceil(cols), g.m.div_ceil(rows), g.batch],
                    "{g:?}"
                );
                assert!(x <= max && y <= max && z <= max);
            }
        }
        // every split gets K, and together they hold all of it
        let kps = l.params.k_per_split as usize;
        assert!(
            kps >= 1 && l.splits * kps >= g.k,
            "{g:?}: {} x {kps}",
            l.splits
        );
        if l.entry.starts_with("matmul_k_lanes") {
            assert_eq!(l.splits % K_LANES, 0);
            assert!((l.splits / K_LANES - 1) * kps < g.k);
        } else {
            assert!((l.splits - 1) * kps < g.k.max(1), "{g:?}: an empty split");
        }
        assert!(l.splits == 1 || g.variant == MatmulVariant::Register);
        assert!(!l.leaky_applied || (l.splits == 1 && l.entry == "matmul_subgroup_rows16_b4"));
    }

    #[test]
    fn plan_matmul_dispatch_covers_every_output_once() {
        let dims = [1, 3, 4, 8, 9, 16, 59, 64, 128, 130, 512, 4096];
        let ks = [1, 4, 7, 32, 128, 256, 1000, 4096, 32768];
        let mut launches = 0;
        for lanes in [None, Some(8), Some(16), Some(32)] {
            for variant in [MatmulVariant::Register, MatmulVariant::Tiled] {
                for (&m, &n) in dims.iter().flat_map(|m| dims.iter().map(move |n| (m, n))) {
                    for &k in &ks {
                        for t in 0..4 {
                            for (batch, bias) in [
                                (1, None),
                                (3, Some(BiasAxis::Rows)),
                                (2, Some(BiasAxis::Columns)),
                            ] {
                                let g = Gemm {
                                    trans_a: t & 1 == 1,
                                    trans_b: t & 2 == 2,
                                    variant,
                                    ..gemm(batch, m, n, k)
                                };
                                let l = launch_of(&g, bias, &caps(lanes)).expect("outputs");
                                // the swapped product has m and n exchanged
                                let (lm, ln) = (l.params.m as usize, l.params.n as usize);
                                let lg = Gemm { m: lm, n: ln, ..g };
                                check_covers(&lg, &l, 65535);
                                launches += 1;
                            }
                        }
                    }
                }
            }
        }
        assert!(launches > 10_000);
        assert!(launch_of(&gemm(1, 0, 8, 8), None, &caps(None)).is_none());
        assert!(launch_of(&gemm(0, 8, 8, 8), None, &caps(Some(8))).is_none());
    }

    #[test]
    fn plan_matmul_picks_the_documented_entry() {
        let nt = |g: Gemm| Gemm { trans_b: true, ..g };
        // tiled: one entry for every shape
        let tiled = Gemm {
            variant: MatmulVariant::Tiled,
            ..gemm(2, 100, 1, 4096)
        };
        assert_eq!(entry(&tiled, None, Some(8)), "matmul_tiled");
        // one column, K whole vec4s
        assert_eq!(entry(&gemm(1, 16384, 1, 128), None, Some(8)), "matmul_n1");
        assert_eq!(entry(&gemm(1, 16384, 1, 127), None, None), "matmul");
        // no subgroups: vec4 stores where n is a multiple of 4
        assert_eq!(entry(&gemm(1, 64, 64, 64), None, None), "matmul_store4");
        assert_eq!(entry(&gemm(1, 64, 59, 64), None, None), "matmul");
        // few outputs and a long K along both operands' rows: K along the lanes
        let wgrad = nt(gemm(1, 16, 8, 32768));
        assert_eq!(entry(&wgrad, None, Some(8)), "matmul_k_lanes4");
        assert_eq!(
            entry(&nt(gemm(1, 16, 8, 32767)), None, None),
            "matmul_k_lanes"
        );
        assert_eq!(entry(&wgrad, Some(BiasAxis::Rows), None), "matmul_store4");
        // subgroups of 8: 64 columns are 8 column blocks, one subgroup
        assert_eq!(
            entry(&gemm(1, 8, 64, 64), None, Some(8)),
            "matmul_subgroup_b4"
        );
        assert_eq!(
            entry(&nt(gemm(1, 8, 64, 64)), None, Some(8)),
            "matmul_subgroup_bk4"
        );
        assert_eq!(
            entry(&nt(gemm(1, 8, 64, 63)), None, Some(8)),
            "matmul_subgroup"
        );
        assert_eq!(
            entry(&gemm(1, 16, 64, 64), None, Some(8)),
            "matmul_subgroup_rows16_b4"
        );
        assert_eq!(
            entry(&nt(gemm(1, 1024, 64, 64)), None, Some(8)),
            "matmul_subgroup_rows16"
        );
        // 32-lane subgroups need 32 column blocks
        assert_eq!(entry(&gemm(1, 16, 64, 64), None, Some(32)), "matmul_store4");
        assert_eq!(
            entry(&gemm(1, 16, 256, 64), None, Some(32)),
            "matmul_subgroup_rows16_b4"
        );
    }

    #[test]
    fn plan_matmul_rewrites_products_for_the_subgroup_kernels() {
        let c = caps(Some(8));
        let nt = |g: Gemm| Gemm { trans_b: true, ..g };
        // many rows with B transposed: B stored untransposed first
        let fwd = nt(gemm(1, TRANSPOSE_B_MIN_ROWS, 64, 128));
        assert!(
            matches!(plan(&fwd, None, None, &c).unwrap(), MatmulPlan::UntransposedB(t) if !t.trans_b)
        );
        let few = nt(gemm(1, TRANSPOSE_B_MIN_ROWS - 1, 64, 128));
        assert!(matches!(
            plan(&few, None, None, &c).unwrap(),
            MatmulPlan::Launch(_)
        ));
        // 59 columns cannot fill subgroups, 64 rows can: C^T on them when K pays for it
        let odd = gemm(2, 64, 59, SWAP_MIN_K);
        match plan(&odd, Some(BiasAxis::Columns), None, &c).unwrap() {
            MatmulPlan::Swapped(t) => {
                assert_eq!((t.m, t.n, t.trans_a, t.trans_b), (59, 64, true, true));
            }
            p => panic!("{p:?}"),
        }
        let short = gemm(2, 64, 59, SWAP_MIN_K - 1);
        assert!(
            matches!(plan(&short, None, None, &c).unwrap(), MatmulPlan::Launch(l) if l.entry == "matmul")
        );
        // nothing is rewritten without subgroups
        assert!(matches!(
            plan(&odd, None, None, &caps(None)).unwrap(),
            MatmulPlan::Launch(_)
        ));
        assert!(matches!(
            plan(&fwd, None, None, &caps(None)).unwrap(),
            MatmulPlan::Launch(_)
        ));
    }

    #[test]
    fn plan_matmul_splits_long_k_and_applies_leaky_only_on_its_entry() {
        let c = caps(Some(8));
        // 16 x 8 outputs: 2 blocks, far below the split threshold; K 4096 in slices of 256
        let g = gemm(1, 16, 8, 4096);
        let Ok(MatmulPlan::Launch(l)) = plan(&g, None, None, &caps(None)) else {
            panic!()
        };
        assert_eq!((l.splits, l.params.k_per_split), (16, 256));
        // enough outputs: one split
        let Ok(MatmulPlan::Launch(l)) = plan(&gemm(1, 512, 64, 4096), None, None, &c) else {
            panic!()
        };
        assert_eq!(l.splits, 1);
        // the epilogue: rows16_b4 without splits only
        let Ok(MatmulPlan::Launch(l)) = plan(&gemm(1, 64, 64, 64), None, Some(0.2), &c) else {
            panic!()
        };
        assert!(l.leaky_applied && l.constants.contains(&("LEAKY", 1.0)));
        let Ok(MatmulPlan::Launch(l)) = plan(&gemm(1, 8, 64, 64), None, Some(0.2), &c) else {
            panic!()
        };
        assert!(!l.leaky_applied && !l.constants.iter().any(|c| c.0 == "LEAKY"));
        // params: a broadcast operand has batch stride 0
        let b = Gemm {
            a_broadcast: true,
            ..gemm(4, 16, 32, 8)
        };
        let Ok(MatmulPlan::Launch(l)) = plan(&b, None, None, &c) else {
            panic!()
        };
        assert_eq!(
            (
                l.params.a_batch_stride,
                l.params.b_batch_stride,
                l.params.c_batch_stride
            ),
            (0, 8 * 32, 16 * 32)
        );
    }
}
