//! approxmatch EMD (Fan et al., the number the field reports) on the CPU, float32 like the
//! reference CUDA kernel. The GPU kernel (src/eval/emd.rs) and the tests compare against it.
//!
//! Per level the algorithm makes two passes over the n×m weights exp(level·|x−y|²): row sums
//! that give each left point its ratio, then (after the columns' ratios) the matched mass and
//! cost. Here each level is one sweep:
//! - the cost pass of level L is fused with the row-sum pass of level L+1, and since the levels
//!   step by 4, exp(L·d²) = exp(L/4·d²)^4 comes from the next level's weight by two squarings:
//!   one exp per point pair and level;
//! - the levels are −4^j, so before a sweep both clouds are scaled by 2^j (exactly: a power of
//!   two) and the exponent is the scaled squared distance itself;
//! - points whose mass is used up contribute exact zeros and are compacted away between levels;
//! - both clouds are put in Morton order, so at the sharp levels, where the weights underflow
//!   to 0 beyond a short distance, a block of rows skips the column chunks whose bounding
//!   boxes are all that far away (the terms skipped are exact zeros, so the sums are unchanged);
//! - the row kernels come in two builds with the same arithmetic in the same order: AVX2 + FMA
//!   intrinsics, chosen at run time, and portable element-wise loops that the compiler
//!   vectorizes (SSE2 on any x86-64, NEON on aarch64), followed by sums in LANES accumulators;
//! - a worker thread keeps its buffers ([`ApproxScratch`]) from pair to pair.
use super::distance::Cloud;
use crate::{Error, Result};

/// The approxmatch levels. The reference CUDA kernel (Fan et al., reused by PointFlow and
/// LION) runs j = 7, 6, ..., -1 with level = -4^j and then one last round with level 0 that
/// spreads whatever mass is still unmatched uniformly; without that round up to a few percent
/// of the mass stays unmatched and the EMD comes out low.
pub const APPROXMATCH_LEVELS: [f32; 10] = [
    -16384.0, -4096.0, -1024.0, -256.0, -64.0, -16.0, -4.0, -1.0, -0.25, 0.0,
];

// The sweeps below rely on that shape: −4^j for j = 7..−1, then 0.
const _: () = {
    let mut k = 0;
    while k < 9 {
        assert!(APPROXMATCH_LEVELS[k] == -16384.0 / (1u32 << (2 * k)) as f32);
        k += 1;
    }
    assert!(APPROXMATCH_LEVELS[9] == 0.0);
};

/// Width of the vectorized chunks (one AVX register of f32) and of a column's bounding box.
const LANES: usize = 8;

/// Rows that share one list of live column ranges.
const ROW_BLOCK: usize = 16;

/// Columns per piece of a portable row sweep: the piece's terms go to stack buffers of this
/// size (in L1) between the element-wise loop and the lane sums.
const PIECE: usize = 256;

/// exp(x) is exactly 0 below this (the reference's expf underflows at −87.3; stopping a little
/// earlier keeps 2^−n·p a normal float, so n can simply be subtracted from p's exponent bits).
const EXP_FLOOR: f32 = -86.5;

/// The (scaled) squared distance beyond which a weight exp(−d²) is 0.
const ZERO_BEYOND: f32 = -EXP_FLOOR;

/// 2^f ≈ Σ C[k]·f^k on [−1/2, 1/2]: the degree-5 minimax fit of the relative error with
/// C[0] = 1, so that exp(0) is exactly 1 (9.1e-8 in exact arithmetic). C[1] is the fit's
/// 0.69314700, not ln 2 (0.69314718).
#[allow(clippy::approx_constant)]
const EXP2_POLY: [f32; 6] = [
    1.0,
    0.693_147,
    0.240_222_42,
    0.055_507_336,
    0.009_671_513,
    0.001_326_472_7,
];

/// 1.5·2^23: adding and subtracting it rounds to an integer, which then sits in the low
/// mantissa bits of the sum.
const ROUND: f32 = 12_582_912.0;

/// a·b + c, fused or as two roundings: the AVX2 + FMA build fuses, the portable one (where a
/// fused multiply-add may be a slow library call) does not.
trait Madd {
    fn madd(a: f32, b: f32, c: f32) -> f32;
}

struct Fused;
struct Separate;

impl Madd for Fused {
    #[inline(always)]
    fn madd(a: f32, b: f32, c: f32) -> f32 {
        a.mul_add(b, c)
    }
}

impl Madd for Separate {
    #[inline(always)]
    fn madd(a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }
}

/// exp(−m) for m ≥ 0, branch-free so that it vectorizes: y = m·log2e, n = y rounded, then
/// 2^−y = 2^−n · 2^(n−y) with n − y in [−1/2, 1/2] exact (no ln2 constant to round), a
/// degree-5 minimax polynomial p for 2^(n−y) ([`EXP2_POLY`]) and 2^−n by subtracting n from
/// p's exponent bits; exactly 0 for m > ZERO_BEYOND.
#[inline(always)]
fn exp_minus<M: Madd>(m: f32) -> f32 {
    let mc = if m > ZERO_BEYOND { ZERO_BEYOND } else { m };
    let y = mc * std::f32::consts::LOG2_E;
    let t = y + ROUND;
    let f = (t - ROUND) - y;
    let mut p = EXP2_POLY[5];
    for &c in EXP2_POLY[..5].iter().rev() {
        p = M::madd(p, f, c);
    }
    // n sits in t's low mantissa bits (ROUND's are zero): shifted up it lands on the
    // exponent field; p in [0.7, 1.5] and n in [0, 125] keep the difference a normal float
    let e = f32::from_bits(p.to_bits().wrapping_sub(t.to_bits() << 23));
    if m > ZERO_BEYOND {
        0.0
    } else {
        e
    }
}

/// The fast exp of the approxmatch sweeps, for x ≤ 0, as the portable build without fused
/// multiply-adds computes it: relative error below 2e-7 + 7.5e-8·|x| on [−86.5, 0] (the
/// second term is x·log2e's rounding, less than that of x = level·d² itself in float32;
/// tests/eval_approxmatch.rs bounds both builds against f64 exp); exactly 1 at 0, exactly 0
/// below −86.5.
pub fn exp_neg(x: f32) -> f32 {
    exp_minus::<Separate>(-x)
}

/// [`exp_neg`] as the fused builds (AVX2 + FMA, aarch64) compute it (the same error bound).
pub fn exp_neg_fused(x: f32) -> f32 {
    exp_minus::<Fused>(-x)
}

/// The live points of one side (mass not used up), structure-of-arrays, in Morton order,
/// coordinates multiplied by the scratch's `scale`.
#[derive(Default)]
struct Live {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    remain: Vec<f32>,
    /// rows: this level's ratio; columns: this level's ratio after the column update
    ratio: Vec<f32>,
    /// columns only: Σ_rows weight·ratio of the level being summed
    sum: Vec<f32>,
}

impl Live {
    /// The points of `c` in the order `order`, mass 1, plus massless points at the origin up
    /// to a multiple of `pad`.
    fn fill(&mut self, c: &Cloud, order: &[u32], pad: usize) {
        let padded = c.len().div_ceil(pad) * pad;
        for (v, src) in [
            (&mut self.x, &c.x),
            (&mut self.y, &c.y),
            (&mut self.z, &c.z),
        ] {
            v.clear();
            v.extend(order.iter().map(|&i| src[i as usize]));
            v.resize(padded, 0.0);
        }
        self.remain.clear();
        self.remain.resize(c.len(), 1.0);
        self.remain.resize(padded, 0.0);
        for v in [&mut self.ratio, &mut self.sum] {
            v.clear();
            v.resize(padded, 0.0);
        }
    }

    fn len(&self) -> usize {
        self.x.len()
    }

    /// Keep the points with mass left (in order), then pad with massless points to a
    /// multiple of `pad`. Dropped points have remain = 0: every term they feed is an exact 0.
    fn compact(&mut self, pad: usize) {
        let mut kept = 0;
        for i in 0..self.len() {
            if self.remain[i] > 0.0 {
                for v in [
                    &mut self.x,
                    &mut self.y,
                    &mut self.z,
                    &mut self.remain,
                    &mut self.ratio,
                    &mut self.sum,
                ] {
                    v[kept] = v[i];
                }
                kept += 1;
            }
        }
        let padded = kept.div_ceil(pad) * pad;
        for v in [
            &mut self.x,
            &mut self.y,
            &mut self.z,
            &mut self.remain,
            &mut self.ratio,
            &mut self.sum,
        ] {
            v.truncate(kept);
            v.resize(padded, 0.0);
        }
    }

    /// Multiply the coordinates by `factor` (a power of two: exact).
    fn rescale(&mut self, factor: f32) {
        for v in [&mut self.x, &mut self.y, &mut self.z] {
            v.iter_mut().for_each(|c| *c *= factor);
        }
    }

    /// Bounding box of points `start..end` (padding included: it only grows the box).
    fn bounds(&self, start: usize, end: usize) -> Bounds {
        let mut b = Bounds::EMPTY;
        for i in start..end {
            let p = [self.x[i], self.y[i], self.z[i]];
            for ((lo, hi), v) in b.lo.iter_mut().zip(b.hi.iter_mut()).zip(p) {
                *lo = lo.min(v);
                *hi = hi.max(v);
            }
        }
        b
    }
}

#[derive(Clone, Copy)]
struct Bounds {
    lo: [f32; 3],
    hi: [f32; 3],
}

impl Bounds {
    const EMPTY: Bounds = Bounds {
        lo: [f32::INFINITY; 3],
        hi: [f32::NEG_INFINITY; 3],
    };
}

/// Buffers one worker thread reuses across pairs: once they have grown to a pair's size, a
/// pair allocates nothing.
#[derive(Default)]
pub struct ApproxScratch {
    rows: Live,
    cols: Live,
    /// the factor both clouds' coordinates are multiplied by now
    scale: f32,
    /// one row's next-level weights, kept for the column sums once the row's ratio is known
    e_row: Vec<f32>,
    /// Morton keys and point indices, for the ordering
    keys: Vec<(u32, u32)>,
    order: Vec<u32>,
    /// bounding boxes of the LANES-wide column chunks, structure-of-arrays: lo x y z, hi x y z
    chunk_bounds: [Vec<f32>; 6],
    /// per chunk, the lower bound of its squared distance to the current row block
    chunk_gap: Vec<f32>,
    /// column index ranges to sweep; row block b's are `ranges[s..e]`, (s, e) = block_ranges[b]
    ranges: Vec<(u32, u32)>,
    block_ranges: Vec<(u32, u32)>,
}

/// Which build of the row sweeps runs. [`approx_emd`] takes [`Sweeps::Auto`]; the others
/// are there so that tests can run every build on one machine.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sweeps {
    /// The fastest this CPU has: `Avx2Fma` where the CPU has AVX2 and FMA, `PortableFused`
    /// on aarch64 (its multiply-add is fused in hardware), `Portable` elsewhere.
    Auto,
    /// AVX2 + FMA intrinsics, x86-64 only (an error where the CPU lacks them).
    Avx2Fma,
    /// The portable loops with fused multiply-adds: the arithmetic of `Avx2Fma` in the same
    /// order, so the same bits (slow on x86-64, where `mul_add` is then a library call).
    PortableFused,
    /// The portable loops with a separate multiply and add: what x86-64 CPUs without AVX2 +
    /// FMA run (SSE2 vectors).
    Portable,
}

/// Approximate EMD by approxmatch: the matching cost Σ match(x,y)·|x−y| divided by n, float32
/// like the reference. Both clouds must have the same size; empty clouds give NaN.
pub fn approx_emd(a: &Cloud, b: &Cloud) -> Result<f64> {
    approx_emd_with(a, b, &mut ApproxScratch::default())
}

/// [`approx_emd`] with buffers reused across calls (one scratch per thread).
pub fn approx_emd_with(a: &Cloud, b: &Cloud, s: &mut ApproxScratch) -> Result<f64> {
    approx_emd_using(a, b, s, Sweeps::Auto)
}

/// [`approx_emd_with`] on a chosen build of the sweeps.
pub fn approx_emd_using(
    a: &Cloud,
    b: &Cloud,
    s: &mut ApproxScratch,
    sweeps: Sweeps,
) -> Result<f64> {
    let (n, m) = (a.len(), b.len());
    if n != m {
        return Err(Error::input(format!(
            "EMD needs clouds of equal size, got {n} and {m} points"
        )));
    }
    let avx2 = Avx2::detect();
    let sweeps = match sweeps {
        Sweeps::Auto if avx2.is_some() => Sweeps::Avx2Fma,
        Sweeps::Auto if cfg!(target_arch = "aarch64") => Sweeps::PortableFused,
        Sweeps::Auto => Sweeps::Portable,
        other => other,
    };
    if sweeps == Sweeps::Avx2Fma && avx2.is_none() {
        return Err(Error::input(
            "approxmatch EMD: the AVX2 + FMA sweeps need an x86-64 CPU with AVX2 and FMA",
        ));
    }
    if n == 0 {
        return Ok(f64::NAN);
    }
    for (c, name) in [(a, "first"), (b, "second")] {
        if ![&c.x, &c.y, &c.z]
            .iter()
            .all(|v| v.iter().all(|v| v.is_finite()))
        {
            return Err(Error::input(format!(
                "EMD: the {name} point cloud has a non-finite coordinate"
            )));
        }
    }
    let mut bounds = Bounds::EMPTY;
    for c in [a, b] {
        for (axis, v) in [&c.x, &c.y, &c.z].into_iter().enumerate() {
            for &v in v.iter() {
                bounds.lo[axis] = bounds.lo[axis].min(v);
                bounds.hi[axis] = bounds.hi[axis].max(v);
            }
        }
    }
    morton_order(a, &bounds, &mut s.keys, &mut s.order);
    s.rows.fill(a, &s.order, 1);
    morton_order(b, &bounds, &mut s.keys, &mut s.order);
    s.cols.fill(b, &s.order, LANES);
    s.scale = 1.0;
    s.e_row.clear();
    s.e_row.resize(s.cols.len(), 0.0);
    // the planning buffers at their largest (a block's ranges are runs of chunks, at most
    // every other one), so that no pair of this size allocates again
    let (blocks, chunks) = (n.div_ceil(ROW_BLOCK), s.cols.len() / LANES);
    for v in s.chunk_bounds.iter_mut().chain([&mut s.chunk_gap]) {
        v.clear();
        v.reserve(chunks);
    }
    s.ranges.clear();
    s.ranges.reserve(blocks * chunks.div_ceil(2));
    s.block_ranges.clear();
    s.block_ranges.reserve(blocks);
    let diameter_sq: f32 = (0..3).map(|a| (bounds.hi[a] - bounds.lo[a]).powi(2)).sum();
    let cost = match (sweeps, avx2) {
        (Sweeps::Avx2Fma, Some(k)) => approxmatch(s, &k, diameter_sq),
        (Sweeps::PortableFused, _) => {
            approxmatch(s, &Portable::<Fused>(Default::default()), diameter_sq)
        }
        _ => approxmatch(s, &Portable::<Separate>(Default::default()), diameter_sq),
    };
    Ok(cost / n as f64)
}

/// The points of `a` and of `b` in Morton order over their joint bounding box, as f64.
pub(super) fn morton_sorted_dvec3(a: &Cloud, b: &Cloud) -> (Vec<glam::DVec3>, Vec<glam::DVec3>) {
    let mut bounds = Bounds::EMPTY;
    for c in [a, b] {
        for (axis, v) in [&c.x, &c.y, &c.z].into_iter().enumerate() {
            for &v in v.iter() {
                bounds.lo[axis] = bounds.lo[axis].min(v);
                bounds.hi[axis] = bounds.hi[axis].max(v);
            }
        }
    }
    let (mut keys, mut order) = (Vec::new(), Vec::new());
    let mut sorted = |c: &Cloud| {
        morton_order(c, &bounds, &mut keys, &mut order);
        order
            .iter()
            .map(|&i| {
                let i = i as usize;
                glam::DVec3::new(c.x[i] as f64, c.y[i] as f64, c.z[i] as f64)
            })
            .collect::<Vec<_>>()
    };
    (sorted(a), sorted(b))
}

/// `order` = the indices of `c` sorted by the Morton code of the point in `bounds`
/// (10 bits per axis), so that consecutive points are near each other.
fn morton_order(c: &Cloud, bounds: &Bounds, keys: &mut Vec<(u32, u32)>, order: &mut Vec<u32>) {
    fn spread(v: u32) -> u32 {
        // bit k of v goes to bit 3k
        let mut v = v & 0x3ff;
        v = (v | (v << 16)) & 0x0300_00ff;
        v = (v | (v << 8)) & 0x0300_f00f;
        v = (v | (v << 4)) & 0x030c_30c3;
        (v | (v << 2)) & 0x0924_9249
    }
    let scale: [f32; 3] =
        std::array::from_fn(|a| 1023.0 / (bounds.hi[a] - bounds.lo[a]).max(f32::MIN_POSITIVE));
    keys.clear();
    keys.extend((0..c.len()).map(|i| {
        let q = |a: usize, v: f32| ((v - bounds.lo[a]) * scale[a]).clamp(0.0, 1023.0) as u32;
        let code = spread(q(0, c.x[i])) | (spread(q(1, c.y[i])) << 1) | (spread(q(2, c.z[i])) << 2);
        (code, i as u32)
    }));
    keys.sort_unstable();
    order.clear();
    order.extend(keys.iter().map(|&(_, i)| i));
}

/// Σ of the lanes, pairwise (both builds sum their lanes here, in this order).
#[inline(always)]
fn lane_sum(v: [f32; LANES]) -> f32 {
    let h: [f32; 4] = std::array::from_fn(|l| v[l] + v[l + 4]);
    (h[0] + h[2]) + (h[1] + h[3])
}

/// A sweep's weights from the scaled squared distance: (this level's, the next level's).
trait Weights {
    fn at<M: Madd>(&self, d2: f32) -> (f32, f32);
    /// The same on 8 lanes with AVX2 + FMA, in the same operations as `at::<Fused>`.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    unsafe fn at_avx2(
        &self,
        d2: std::arch::x86_64::__m256,
    ) -> (std::arch::x86_64::__m256, std::arch::x86_64::__m256);
}

/// Level 4L then L, clouds scaled by √|L|: the next weight is exp(−d²), this level's its 4th
/// power (0 where 4d² passes ZERO_BEYOND, as exp itself would give).
struct Quarter;
/// A level followed by level 0, clouds scaled by √|level|: exp(−d²), and next weights of 1
/// (the caller handles those without storing them).
struct ThenUniform;
/// Level 0 as the last level: every weight 1.
struct LastUniform;

impl Weights for Quarter {
    #[inline(always)]
    fn at<M: Madd>(&self, d2: f32) -> (f32, f32) {
        let e_next = exp_minus::<M>(d2);
        // mask first: squaring a tiny weight would make subnormals, which are slow
        let e = if d2 > ZERO_BEYOND / 4.0 { 0.0 } else { e_next };
        let e2 = e * e;
        (e2 * e2, e_next)
    }
    #[cfg(target_arch = "x86_64")]
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn at_avx2(&self, d2: avx2::V) -> (avx2::V, avx2::V) {
        let e_next = avx2::exp_minus(d2);
        let e = avx2::zero_beyond(d2, ZERO_BEYOND / 4.0, e_next);
        let e2 = avx2::mul(e, e);
        (avx2::mul(e2, e2), e_next)
    }
}

impl Weights for ThenUniform {
    #[inline(always)]
    fn at<M: Madd>(&self, d2: f32) -> (f32, f32) {
        (exp_minus::<M>(d2), 1.0)
    }
    #[cfg(target_arch = "x86_64")]
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn at_avx2(&self, d2: avx2::V) -> (avx2::V, avx2::V) {
        (avx2::exp_minus(d2), avx2::splat(1.0))
    }
}

impl Weights for LastUniform {
    #[inline(always)]
    fn at<M: Madd>(&self, _d2: f32) -> (f32, f32) {
        (1.0, 0.0)
    }
    #[cfg(target_arch = "x86_64")]
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn at_avx2(&self, _d2: avx2::V) -> (avx2::V, avx2::V) {
        (avx2::splat(1.0), avx2::splat(0.0))
    }
}

/// The per-row work of the sweeps, in one of the builds of [`Sweeps`]. Each sums in LANES
/// accumulators, lane = column index mod LANES, column chunks in order, so that the builds
/// differ only in how a multiply-add rounds.
trait Kernel {
    /// e_row = exp(−|p − col|²) over `ranges`; returns the lanes of Σ e·remain.
    fn first_row(
        &self,
        p: [f32; 3],
        cols: &Live,
        e_row: &mut [f32],
        ranges: &[(u32, u32)],
    ) -> [f32; LANES];
    /// Over `ranges`, with (w, w_next) = weights(|p − col|²) and t = w·(column ratio): the
    /// lanes of Σ t, Σ t·|p − col| and, when `NEXT` (which also stores w_next in e_row),
    /// Σ w_next·remain.
    fn sweep_row<W: Weights, const NEXT: bool>(
        &self,
        weights: &W,
        p: [f32; 3],
        cols: &Live,
        e_row: &mut [f32],
        ranges: &[(u32, u32)],
    ) -> [[f32; LANES]; 3];
    /// col_sum += e_row·r over `ranges`.
    fn add_scaled(&self, col_sum: &mut [f32], e_row: &[f32], ranges: &[(u32, u32)], r: f32);
}

/// The portable build: element-wise loops the compiler vectorizes, then lane sums.
struct Portable<M>(std::marker::PhantomData<M>);

#[inline(always)]
fn sq_dist<M: Madd>(p: [f32; 3], x: f32, y: f32, z: f32) -> f32 {
    let (dx, dy, dz) = (p[0] - x, p[1] - y, p[2] - z);
    M::madd(dz, dz, M::madd(dy, dy, dx * dx))
}

/// Σ a into the lanes.
#[inline(always)]
fn add_lanes(acc: &mut [f32; LANES], a: &[f32]) {
    let (a, _) = a.as_chunks::<LANES>();
    for a in a {
        for l in 0..LANES {
            acc[l] += a[l];
        }
    }
}

/// Σ a·b into the lanes.
#[inline(always)]
fn madd_lanes<M: Madd>(acc: &mut [f32; LANES], a: &[f32], b: &[f32]) {
    let (a, _) = a.as_chunks::<LANES>();
    let (b, _) = b.as_chunks::<LANES>();
    for (a, b) in a.iter().zip(b) {
        for l in 0..LANES {
            acc[l] = M::madd(a[l], b[l], acc[l]);
        }
    }
}

impl<M: Madd> Kernel for Portable<M> {
    fn first_row(
        &self,
        p: [f32; 3],
        cols: &Live,
        e_row: &mut [f32],
        ranges: &[(u32, u32)],
    ) -> [f32; LANES] {
        let mut total = [0f32; LANES];
        for &(c0, c1) in ranges {
            let (c0, c1) = (c0 as usize, c1 as usize);
            let coords = cols.x[c0..c1]
                .iter()
                .zip(&cols.y[c0..c1])
                .zip(&cols.z[c0..c1]);
            for (((x, y), z), e) in coords.zip(e_row[c0..c1].iter_mut()) {
                *e = exp_minus::<M>(sq_dist::<M>(p, *x, *y, *z));
            }
            madd_lanes::<M>(&mut total, &e_row[c0..c1], &cols.remain[c0..c1]);
        }
        total
    }

    fn sweep_row<W: Weights, const NEXT: bool>(
        &self,
        weights: &W,
        p: [f32; 3],
        cols: &Live,
        e_row: &mut [f32],
        ranges: &[(u32, u32)],
    ) -> [[f32; LANES]; 3] {
        let (mut used, mut row_cost, mut next_total) =
            ([0f32; LANES], [0f32; LANES], [0f32; LANES]);
        let (mut terms, mut dists) = ([0f32; PIECE], [0f32; PIECE]);
        for &(c0, c1) in ranges {
            for start in (c0 as usize..c1 as usize).step_by(PIECE) {
                let end = (start + PIECE).min(c1 as usize);
                let len = end - start;
                let coords = cols.x[start..end]
                    .iter()
                    .zip(&cols.y[start..end])
                    .zip(&cols.z[start..end]);
                let outs = terms[..len].iter_mut().zip(dists[..len].iter_mut());
                for ((((x, y), z), col_ratio), ((term, dist), e)) in coords
                    .zip(&cols.ratio[start..end])
                    .zip(outs.zip(e_row[start..end].iter_mut()))
                {
                    let d2 = sq_dist::<M>(p, *x, *y, *z);
                    let (w, w_next) = weights.at::<M>(d2);
                    *term = w * col_ratio;
                    *dist = d2.sqrt();
                    if NEXT {
                        *e = w_next;
                    }
                }
                add_lanes(&mut used, &terms[..len]);
                madd_lanes::<M>(&mut row_cost, &terms[..len], &dists[..len]);
                if NEXT {
                    madd_lanes::<M>(
                        &mut next_total,
                        &e_row[start..end],
                        &cols.remain[start..end],
                    );
                }
            }
        }
        [used, row_cost, next_total]
    }

    fn add_scaled(&self, col_sum: &mut [f32], e_row: &[f32], ranges: &[(u32, u32)], r: f32) {
        for &(c0, c1) in ranges {
            let (c0, c1) = (c0 as usize, c1 as usize);
            for (c, e) in col_sum[c0..c1].iter_mut().zip(&e_row[c0..c1]) {
                *c = M::madd(*e, r, *c);
            }
        }
    }
}

/// The AVX2 + FMA build; a value exists only where the CPU has both.
#[derive(Clone, Copy)]
struct Avx2(());

impl Avx2 {
    fn detect() -> Option<Avx2> {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            return Some(Avx2(()));
        }
        None
    }
}

#[cfg(target_arch = "x86_64")]
impl Kernel for Avx2 {
    fn first_row(
        &self,
        p: [f32; 3],
        cols: &Live,
        e_row: &mut [f32],
        ranges: &[(u32, u32)],
    ) -> [f32; LANES] {
        // SAFETY: an Avx2 exists only where the CPU has AVX2 and FMA (Avx2::detect).
        unsafe { avx2::first_row(p, cols, e_row, ranges) }
    }

    fn sweep_row<W: Weights, const NEXT: bool>(
        &self,
        weights: &W,
        p: [f32; 3],
        cols: &Live,
        e_row: &mut [f32],
        ranges: &[(u32, u32)],
    ) -> [[f32; LANES]; 3] {
        // SAFETY: as in first_row.
        unsafe { avx2::sweep_row::<W, NEXT>(weights, p, cols, e_row, ranges) }
    }

    fn add_scaled(&self, col_sum: &mut [f32], e_row: &[f32], ranges: &[(u32, u32)], r: f32) {
        // SAFETY: as in first_row.
        unsafe { avx2::add_scaled(col_sum, e_row, ranges, r) }
    }
}

#[cfg(not(target_arch = "x86_64"))]
impl Kernel for Avx2 {
    fn first_row(&self, _: [f32; 3], _: &Live, _: &mut [f32], _: &[(u32, u32)]) -> [f32; LANES] {
        unreachable!("Avx2::detect is None off x86-64")
    }
    fn sweep_row<W: Weights, const NEXT: bool>(
        &self,
        _: &W,
        _: [f32; 3],
        _: &Live,
        _: &mut [f32],
        _: &[(u32, u32)],
    ) -> [[f32; LANES]; 3] {
        unreachable!("Avx2::detect is None off x86-64")
    }
    fn add_scaled(&self, _: &mut [f32], _: &[f32], _: &[(u32, u32)], _: f32) {
        unreachable!("Avx2::detect is None off x86-64")
    }
}

/// Scale both clouds by `scale` (from whatever they are scaled by now; both powers of two).
fn rescale(s: &mut ApproxScratch, scale: f32) {
    let factor = scale / s.scale;
    if factor != 1.0 {
        s.rows.rescale(factor);
        s.cols.rescale(factor);
    }
    s.scale = scale;
}

/// What a sweep does for the next level.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Next {
    /// the next level's row ratios and column sums from its weights
    Weights,
    /// the next level is 0: every weight 1, so the row sums are Σ remain and every column's
    /// sum is Σ of the row ratios
    Uniform,
    /// this is the last level
    None,
}

/// The whole matching; returns Σ match·distance (not yet divided by n).
fn approxmatch(s: &mut ApproxScratch, k: &impl Kernel, diameter_sq: f32) -> f64 {
    let levels = APPROXMATCH_LEVELS;
    rescale(s, (-levels[0]).sqrt());
    plan_ranges(s, true, diameter_sq);
    first_row_ratios(s, k);
    let mut cost = 0f64;
    for (step, &level) in levels.iter().enumerate() {
        if step > 0 {
            s.rows.compact(1);
            s.cols.compact(LANES);
            s.e_row.truncate(s.cols.len());
        }
        if s.rows.len() == 0 || s.cols.remain.iter().all(|&r| r <= 0.0) {
            break;
        }
        update_columns(&mut s.cols);
        let next = levels.get(step + 1).copied();
        cost += match next {
            Some(next) if next != 0.0 => {
                // the exp is the next level's: scale by √|next|
                rescale(s, (-next).sqrt());
                plan_ranges(s, true, diameter_sq);
                sweep_rows(s, k, &Quarter, Next::Weights)
            }
            Some(_) => {
                rescale(s, (-level).sqrt());
                plan_ranges(s, false, diameter_sq);
                sweep_rows(s, k, &ThenUniform, Next::Uniform)
            }
            None => {
                plan_ranges(s, false, diameter_sq);
                sweep_rows(s, k, &LastUniform, Next::None)
            }
        };
    }
    cost
}

/// For each block of ROW_BLOCK rows, the column ranges (whole LANES-wide chunks) it must
/// sweep: with `skip`, the chunks whose bounding box comes within ZERO_BEYOND (a scaled
/// squared distance) of the block's; else, or when nothing is that far, all columns.
fn plan_ranges(s: &mut ApproxScratch, skip: bool, diameter_sq: f32) {
    let blocks = s.rows.len().div_ceil(ROW_BLOCK);
    s.ranges.clear();
    s.block_ranges.clear();
    // the margin covers the rounding of the scaled d² against the bound
    let limit = ZERO_BEYOND * 1.001;
    if !skip || limit >= diameter_sq * s.scale * s.scale {
        // every block shares the one range
        s.ranges.push((0, s.cols.len() as u32));
        s.block_ranges.resize(blocks, (0, 1));
        return;
    }
    let chunks = s.cols.len() / LANES;
    for v in s.chunk_bounds.iter_mut() {
        v.clear();
    }
    for c in 0..chunks {
        let b = s.cols.bounds(c * LANES, (c + 1) * LANES);
        for a in 0..3 {
            s.chunk_bounds[a].push(b.lo[a]);
            s.chunk_bounds[3 + a].push(b.hi[a]);
        }
    }
    s.chunk_gap.resize(chunks, 0.0);
    let [lo_x, lo_y, lo_z, hi_x, hi_y, hi_z] = &s.chunk_bounds;
    for b in 0..blocks {
        let first = s.ranges.len() as u32;
        let block = s
            .rows
            .bounds(b * ROW_BLOCK, ((b + 1) * ROW_BLOCK).min(s.rows.len()));
        // the gaps along each axis between the block's box and each chunk's, element-wise
        let gap = |lo: f32, hi: f32, c_lo: f32, c_hi: f32| (lo - c_hi).max(c_lo - hi).max(0.0);
        let boxes = lo_x
            .iter()
            .zip(hi_x)
            .zip(lo_y.iter().zip(hi_y))
            .zip(lo_z.iter().zip(hi_z));
        for (g, (((lx, hx), (ly, hy)), (lz, hz))) in s.chunk_gap.iter_mut().zip(boxes) {
            let gx = gap(block.lo[0], block.hi[0], *lx, *hx);
            let gy = gap(block.lo[1], block.hi[1], *ly, *hy);
            let gz = gap(block.lo[2], block.hi[2], *lz, *hz);
            *g = gx * gx + gy * gy + gz * gz;
        }
        let mut open: Option<u32> = None;
        for (c, &g) in s.chunk_gap.iter().enumerate() {
            match (g <= limit, open) {
                (true, None) => open = Some((c * LANES) as u32),
                (false, Some(start)) => {
                    s.ranges.push((start, (c * LANES) as u32));
                    open = None;
                }
                _ => {}
            }
        }
        if let Some(start) = open {
            s.ranges.push((start, s.cols.len() as u32));
        }
        s.block_ranges.push((first, s.ranges.len() as u32));
    }
}

/// The first level's row pass: each row's ratio remain / Σ_cols weight·remain, and the
/// columns' Σ_rows weight·ratio.
fn first_row_ratios(s: &mut ApproxScratch, k: &impl Kernel) {
    let ApproxScratch {
        rows,
        cols,
        e_row,
        ranges,
        block_ranges,
        ..
    } = s;
    for i in 0..rows.len() {
        let (first, end) = block_ranges[i / ROW_BLOCK];
        let block = &ranges[first as usize..end as usize];
        let p = [rows.x[i], rows.y[i], rows.z[i]];
        let total = k.first_row(p, cols, e_row, block);
        let ratio = rows.remain[i] / (1e-9 + lane_sum(total));
        rows.ratio[i] = ratio;
        k.add_scaled(&mut cols.sum, e_row, block, ratio);
    }
}

/// The column pass: how much of each column's mass the rows ask for, the column's ratio
/// (capped so no column gives more than it has) and its remaining mass. Resets the sums.
fn update_columns(cols: &mut Live) {
    for ((rem, ratio), sum) in cols
        .remain
        .iter_mut()
        .zip(cols.ratio.iter_mut())
        .zip(cols.sum.iter_mut())
    {
        let consumed = *sum * *rem;
        *ratio = (*rem / (consumed + 1e-9)).min(1.0) * *rem;
        *rem = (*rem - consumed).max(0.0);
        *sum = 0.0;
    }
}

/// One sweep over the live rows: the matched mass and cost of this level (weight = the first
/// of `weights.at(d²)`, times the row's and the column's ratios) and, as `next` says, the
/// next level's row ratios and column sums. Returns this level's cost.
fn sweep_rows<K: Kernel, W: Weights>(s: &mut ApproxScratch, k: &K, weights: &W, next: Next) -> f64 {
    let ApproxScratch {
        rows,
        cols,
        scale,
        e_row,
        ranges,
        block_ranges,
        ..
    } = s;
    // with next weights of 1: Σ remain is every row's sum, in the lanes as the kernels sum
    let uniform_total = {
        let mut lanes = [0f32; LANES];
        add_lanes(&mut lanes, &cols.remain);
        lane_sum(lanes)
    };
    let mut uniform_sum = 0f32;
    let mut cost = 0f64;
    for i in 0..rows.len() {
        let (first, end) = block_ranges[i / ROW_BLOCK];
        let block = &ranges[first as usize..end as usize];
        let ratio = rows.ratio[i];
        let p = [rows.x[i], rows.y[i], rows.z[i]];
        let [used, row_cost, next_total] = if next == Next::Weights {
            k.sweep_row::<W, true>(weights, p, cols, e_row, block)
        } else {
            k.sweep_row::<W, false>(weights, p, cols, e_row, block)
        };
        let remain = (rows.remain[i] - ratio * lane_sum(used)).max(0.0);
        rows.remain[i] = remain;
        // the distances were of the scaled clouds
        cost += ratio as f64 * lane_sum(row_cost) as f64 / *scale as f64;
        if next == Next::None {
            continue;
        }
        let total = if next == Next::Weights {
            lane_sum(next_total)
        } else {
            uniform_total
        };
        let next_ratio = if remain > 0.0 {
            remain / (1e-9 + total)
        } else {
            0.0
        };
        rows.ratio[i] = next_ratio;
        if next == Next::Weights && next_ratio != 0.0 {
            k.add_scaled(&mut cols.sum, e_row, block, next_ratio);
        }
        uniform_sum += next_ratio;
    }
    if next == Next::Uniform {
        cols.sum.fill(uniform_sum);
    }
    cost
}

/// The AVX2 + FMA row kernels: the portable loops' operations, lane for lane, on __m256.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{Live, Weights, EXP2_POLY, LANES, ROUND, ZERO_BEYOND};
    use std::arch::x86_64::*;

    pub(super) type V = __m256;

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn splat(v: f32) -> V {
        _mm256_set1_ps(v)
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn mul(a: V, b: V) -> V {
        _mm256_mul_ps(a, b)
    }

    /// v where d2 ≤ limit, else 0.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn zero_beyond(d2: V, limit: f32, v: V) -> V {
        _mm256_and_ps(_mm256_cmp_ps::<_CMP_LE_OQ>(d2, splat(limit)), v)
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn load(c: &[f32]) -> V {
        assert!(c.len() >= LANES);
        // SAFETY: c holds at least LANES floats (checked above; the callers pass exact chunks).
        unsafe { _mm256_loadu_ps(c.as_ptr()) }
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn store(c: &mut [f32], v: V) {
        assert!(c.len() >= LANES);
        // SAFETY: as in load.
        unsafe { _mm256_storeu_ps(c.as_mut_ptr(), v) }
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn lanes(v: V) -> [f32; LANES] {
        let mut out = [0f32; LANES];
        store(&mut out, v);
        out
    }

    /// super::exp_minus::<Fused>, lane for lane.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn exp_minus(m: V) -> V {
        let round = splat(ROUND);
        let mc = _mm256_min_ps(m, splat(ZERO_BEYOND));
        let y = _mm256_mul_ps(mc, splat(std::f32::consts::LOG2_E));
        let t = _mm256_add_ps(y, round);
        let f = _mm256_sub_ps(_mm256_sub_ps(t, round), y);
        let mut p = splat(EXP2_POLY[5]);
        for &c in EXP2_POLY[..5].iter().rev() {
            p = _mm256_fmadd_ps(p, f, splat(c));
        }
        let e = _mm256_sub_epi32(
            _mm256_castps_si256(p),
            _mm256_slli_epi32::<23>(_mm256_castps_si256(t)),
        );
        zero_beyond(m, ZERO_BEYOND, _mm256_castsi256_ps(e))
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn sq_dist(p: [V; 3], x: V, y: V, z: V) -> V {
        let (dx, dy, dz) = (
            _mm256_sub_ps(p[0], x),
            _mm256_sub_ps(p[1], y),
            _mm256_sub_ps(p[2], z),
        );
        _mm256_fmadd_ps(dz, dz, _mm256_fmadd_ps(dy, dy, _mm256_mul_ps(dx, dx)))
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) fn first_row(
        p: [f32; 3],
        cols: &Live,
        e_row: &mut [f32],
        ranges: &[(u32, u32)],
    ) -> [f32; LANES] {
        let p = [splat(p[0]), splat(p[1]), splat(p[2])];
        let mut total = _mm256_setzero_ps();
        for &(c0, c1) in ranges {
            let (c0, c1) = (c0 as usize, c1 as usize);
            let chunks = cols.x[c0..c1]
                .chunks_exact(LANES)
                .zip(cols.y[c0..c1].chunks_exact(LANES))
                .zip(cols.z[c0..c1].chunks_exact(LANES))
                .zip(cols.remain[c0..c1].chunks_exact(LANES))
                .zip(e_row[c0..c1].chunks_exact_mut(LANES));
            for ((((x, y), z), rem), e) in chunks {
                let w = exp_minus(sq_dist(p, load(x), load(y), load(z)));
                store(e, w);
                total = _mm256_fmadd_ps(w, load(rem), total);
            }
        }
        lanes(total)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) fn sweep_row<W: Weights, const NEXT: bool>(
        weights: &W,
        p: [f32; 3],
        cols: &Live,
        e_row: &mut [f32],
        ranges: &[(u32, u32)],
    ) -> [[f32; LANES]; 3] {
        let p = [splat(p[0]), splat(p[1]), splat(p[2])];
        let zero = _mm256_setzero_ps();
        let (mut used, mut row_cost, mut next_total) = (zero, zero, zero);
        for &(c0, c1) in ranges {
            let (c0, c1) = (c0 as usize, c1 as usize);
            let chunks = cols.x[c0..c1]
                .chunks_exact(LANES)
                .zip(cols.y[c0..c1].chunks_exact(LANES))
                .zip(cols.z[c0..c1].chunks_exact(LANES))
                .zip(cols.ratio[c0..c1].chunks_exact(LANES))
                .zip(cols.remain[c0..c1].chunks_exact(LANES))
                .zip(e_row[c0..c1].chunks_exact_mut(LANES));
            for (((((x, y), z), col_ratio), rem), e) in chunks {
                let d2 = sq_dist(p, load(x), load(y), load(z));
                // SAFETY: this function has the features at_avx2 needs.
                let (w, w_next) = unsafe { weights.at_avx2(d2) };
                let t = _mm256_mul_ps(w, load(col_ratio));
                used = _mm256_add_ps(used, t);
                row_cost = _mm256_fmadd_ps(t, _mm256_sqrt_ps(d2), row_cost);
                if NEXT {
                    store(e, w_next);
                    next_total = _mm256_fmadd_ps(w_next, load(rem), next_total);
                }
            }
        }
        [lanes(used), lanes(row_cost), lanes(next_total)]
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) fn add_scaled(col_sum: &mut [f32], e_row: &[f32], ranges: &[(u32, u32)], r: f32) {
        let r = splat(r);
        for &(c0, c1) in ranges {
            let (c0, c1) = (c0 as usize, c1 as usize);
            let chunks = col_sum[c0..c1]
                .chunks_exact_mut(LANES)
                .zip(e_row[c0..c1].chunks_exact(LANES));
            for (c, e) in chunks {
                let v = _mm256_fmadd_ps(load(e), r, load(c));
                store(c, v);
            }
        }
    }
}
