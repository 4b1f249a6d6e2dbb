//! approxmatch EMD (Fan et al., the number the field reports) on the CPU, float32 like the
//! reference CUDA kernel. The GPU kernel (src/eval/emd.rs) and the tests compare against it.
//!
//! Per level the algorithm makes two passes over the n×m weights exp(level·|x−y|²): row sums
//! that give each left point its ratio, then (after the columns' ratios) the matched mass and
//! cost. Here each level is one sweep:
//! - the cost pass of level L is fused with the row-sum pass of level L+1, and since the levels
//!   step by 4, exp(L·d²) = exp(L/4·d²)^4 comes from the next level's weight by two squarings:
//!   one exp per point pair and level;
//! - points whose mass is used up contribute exact zeros and are compacted away between levels;
//! - both clouds are put in Morton order, so at the sharp levels, where exp(L·d²) underflows to
//!   0 beyond a short distance, a block of rows skips the column chunks whose bounding boxes
//!   are all that far away (the terms skipped are exact zeros, so the sums are unchanged);
//! - the inner loops are element-wise loops over structure-of-arrays columns (padded with
//!   massless points to a multiple of LANES) that the compiler vectorizes, followed by sums in
//!   LANES accumulators; on x86-64 with AVX2 + FMA the same code is compiled a second time for
//!   those features and chosen at run time;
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

/// Width of the vectorized chunks (one AVX register of f32) and of a column's bounding box.
const LANES: usize = 8;

/// Rows that share one list of live column ranges.
const ROW_BLOCK: usize = 16;

/// Columns per piece of a row sweep: the piece's terms go to stack buffers of this size (in
/// L1) between the element-wise loop and the lane sums.
const PIECE: usize = 256;

/// exp(x) is 0 below this, as the reference's expf underflows there.
const EXP_FLOOR: f32 = -87.0;

/// exp(EXP_FLOOR / 4): a next-level weight below it gives a current weight of 0.
const QUARTER_FLOOR: f32 = 3.571_284e-10;

/// e^r ≈ Σ C[k]·r^k on [−ln2/2, ln2/2]: the degree-5 minimax fit of the relative error with
/// C[0] = 1, so that exp(0) is exactly 1 (9.1e-8 in exact arithmetic).
const EXP_POLY: [f32; 6] = [
    1.0,
    0.999_999_7,
    0.499_991_5,
    0.166_676_36,
    0.041_897_93,
    0.008_290_315,
];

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

/// exp(x) for x ≤ 0, branch-free so that it vectorizes: Cody–Waite reduction to
/// r in [−ln2/2, ln2/2], a degree-5 minimax polynomial for e^r ([`EXP_POLY`]), and 2^n
/// built from the exponent bits; exactly 0 below −87.
#[inline(always)]
fn exp_neg_in<M: Madd>(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5·2^23: adding and subtracting it rounds to an integer
    const C: [f32; 6] = EXP_POLY;
    let xc = if x < EXP_FLOOR { EXP_FLOOR } else { x };
    let t = M::madd(xc, LOG2E, ROUND);
    let n = t - ROUND;
    let r = M::madd(n, -LN2_LO, M::madd(n, -LN2_HI, xc));
    let mut p = C[5];
    for &c in C[..5].iter().rev() {
        p = M::madd(p, r, c);
    }
    // t's low mantissa bits hold n (ROUND's are zero), so shifting them into the exponent
    // field and adding the bias gives 2^n without a float-to-int conversion.
    let scale = f32::from_bits((t.to_bits() << 23).wrapping_add(127 << 23));
    if x < EXP_FLOOR {
        0.0
    } else {
        p * scale
    }
}

/// The fast exp of the approxmatch sweeps (two roundings per multiply-add), for x ≤ 0.
/// Relative error below 5e-7 on [−87, 0] (tests/eval_distances.rs bounds it against f64 exp);
/// exactly 1 at 0 and exactly 0 below −87.
pub fn exp_neg(x: f32) -> f32 {
    exp_neg_in::<Separate>(x)
}

/// [`exp_neg`] with fused multiply-adds, the variant the AVX2 + FMA build runs.
pub fn exp_neg_fused(x: f32) -> f32 {
    exp_neg_in::<Fused>(x)
}

/// The live points of one side (mass not used up), structure-of-arrays, in Morton order.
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

    /// Bounding box of points `start..end` (padding included: it only grows the box).
    fn bounds(&self, start: usize, end: usize) -> Bounds {
        let mut b = Bounds::EMPTY;
        for i in start..end {
            let p = [self.x[i], self.y[i], self.z[i]];
            for a in 0..3 {
                b.lo[a] = b.lo[a].min(p[a]);
                b.hi[a] = b.hi[a].max(p[a]);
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

    /// A lower bound of |p − q|² for p in `self` and q in `o`.
    fn gap_sq(&self, o: &Bounds) -> f32 {
        (0..3)
            .map(|a| {
                let g = (self.lo[a] - o.hi[a]).max(o.lo[a] - self.hi[a]).max(0.0);
                g * g
            })
            .sum()
    }
}

/// Buffers one worker thread reuses across pairs: once they have grown to a pair's size, a
/// pair allocates nothing.
#[derive(Default)]
pub struct ApproxScratch {
    rows: Live,
    cols: Live,
    /// one row's next-level weights, kept for the column sums once the row's ratio is known
    e_row: Vec<f32>,
    /// Morton keys and point indices, for the ordering
    keys: Vec<(u32, u32)>,
    order: Vec<u32>,
    /// bounding box of each LANES-wide column chunk
    chunk_bounds: Vec<Bounds>,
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
    let sweeps = match sweeps {
        Sweeps::Auto if Avx2::detect().is_some() => Sweeps::Avx2Fma,
        Sweeps::Auto if cfg!(target_arch = "aarch64") => Sweeps::PortableFused,
        Sweeps::Auto => Sweeps::Portable,
        other => other,
    };
    let avx2 = Avx2::detect();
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
    s.e_row.clear();
    s.e_row.resize(s.cols.len(), 0.0);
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

/// A sweep's weights from d²: (this level's, the next level's).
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

/// Level 4L then L: exp(4L·d²) = exp(L·d²)^4, one exp for both (field: L).
struct Quarter(f32);
/// Any two levels: two exps.
struct Both(f32, f32);
/// A level followed by level 0 (every next weight 1).
struct ThenUniform(f32);
/// The last level (no next weights).
struct Last(f32);
/// Level 0 as the last level: every weight 1.
struct LastUniform;

impl Weights for Quarter {
    #[inline(always)]
    fn at<M: Madd>(&self, d2: f32) -> (f32, f32) {
        let e_next = exp_neg_in::<M>(self.0 * d2);
        // mask first: squaring a tiny weight would make subnormals, which are slow
        let e = if e_next < QUARTER_FLOOR { 0.0 } else { e_next };
        let e2 = e * e;
        (e2 * e2, e_next)
    }
    #[cfg(target_arch = "x86_64")]
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn at_avx2(&self, d2: avx2::V) -> (avx2::V, avx2::V) {
        let e_next = avx2::exp_neg(avx2::mul(avx2::splat(self.0), d2));
        let e = avx2::zero_below(e_next, QUARTER_FLOOR);
        let e2 = avx2::mul(e, e);
        (avx2::mul(e2, e2), e_next)
    }
}

impl Weights for Both {
    #[inline(always)]
    fn at<M: Madd>(&self, d2: f32) -> (f32, f32) {
        (exp_neg_in::<M>(self.0 * d2), exp_neg_in::<M>(self.1 * d2))
    }
    #[cfg(target_arch = "x86_64")]
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn at_avx2(&self, d2: avx2::V) -> (avx2::V, avx2::V) {
        (
            avx2::exp_neg(avx2::mul(avx2::splat(self.0), d2)),
            avx2::exp_neg(avx2::mul(avx2::splat(self.1), d2)),
        )
    }
}

impl Weights for ThenUniform {
    #[inline(always)]
    fn at<M: Madd>(&self, d2: f32) -> (f32, f32) {
        (exp_neg_in::<M>(self.0 * d2), 1.0)
    }
    #[cfg(target_arch = "x86_64")]
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn at_avx2(&self, d2: avx2::V) -> (avx2::V, avx2::V) {
        (
            avx2::exp_neg(avx2::mul(avx2::splat(self.0), d2)),
            avx2::splat(1.0),
        )
    }
}

impl Weights for Last {
    #[inline(always)]
    fn at<M: Madd>(&self, d2: f32) -> (f32, f32) {
        (exp_neg_in::<M>(self.0 * d2), 0.0)
    }
    #[cfg(target_arch = "x86_64")]
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn at_avx2(&self, d2: avx2::V) -> (avx2::V, avx2::V) {
        (
            avx2::exp_neg(avx2::mul(avx2::splat(self.0), d2)),
            avx2::splat(0.0),
        )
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
    /// e_row = exp(level·|p − col|²) over `ranges`; returns the lanes of Σ e·remain.
    fn first_row(
        &self,
        level: f32,
        p: [f32; 3],
        cols: &Live,
        e_row: &mut [f32],
        ranges: &[(u32, u32)],
    ) -> [f32; LANES];
    /// Over `ranges`, with (w, w_next) = weights(|p − col|²) and t = w·(column ratio): the
    /// lanes of Σ t, Σ t·|p − col| and (when `NEXT`, which also stores w_next in e_row)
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
        level: f32,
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
                *e = exp_neg_in::<M>(level * sq_dist::<M>(p, *x, *y, *z));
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
        let (mut terms, mut costs) = ([0f32; PIECE], [0f32; PIECE]);
        for &(c0, c1) in ranges {
            for start in (c0 as usize..c1 as usize).step_by(PIECE) {
                let end = (start + PIECE).min(c1 as usize);
                let len = end - start;
                let coords = cols.x[start..end]
                    .iter()
                    .zip(&cols.y[start..end])
                    .zip(&cols.z[start..end]);
                let outs = terms[..len].iter_mut().zip(costs[..len].iter_mut());
                for ((((x, y), z), col_ratio), ((term, c), e)) in coords
                    .zip(&cols.ratio[start..end])
                    .zip(outs.zip(e_row[start..end].iter_mut()))
                {
                    let d2 = sq_dist::<M>(p, *x, *y, *z);
                    let (w, w_next) = weights.at::<M>(d2);
                    let t = w * col_ratio;
                    *term = t;
                    *c = t * d2.sqrt();
                    if NEXT {
                        *e = w_next;
                    }
                }
                add_lanes(&mut used, &terms[..len]);
                add_lanes(&mut row_cost, &costs[..len]);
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
        level: f32,
        p: [f32; 3],
        cols: &Live,
        e_row: &mut [f32],
        ranges: &[(u32, u32)],
    ) -> [f32; LANES] {
        // SAFETY: an Avx2 exists only where the CPU has AVX2 and FMA (Avx2::detect).
        unsafe { avx2::first_row(level, p, cols, e_row, ranges) }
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
    fn first_row(
        &self,
        _: f32,
        _: [f32; 3],
        _: &Live,
        _: &mut [f32],
        _: &[(u32, u32)],
    ) -> [f32; LANES] {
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

/// Beyond this squared distance every weight of a sweep over levels `levels` is an exact 0
/// (exp underflows), or None where no distance is that far (a level 0 weight is never 0).
fn zero_beyond(levels: &[f32]) -> Option<f32> {
    let mildest = levels.iter().map(|l| l.abs()).fold(f32::INFINITY, f32::min);
    // the margin covers the rounding of d² and of level·d² against the bound
    (mildest > 0.0).then(|| -EXP_FLOOR / mildest * 1.001)
}

/// The whole matching; returns Σ match·distance (not yet divided by n).
fn approxmatch(s: &mut ApproxScratch, k: &impl Kernel, diameter_sq: f32) -> f64 {
    let levels = APPROXMATCH_LEVELS;
    plan_ranges(s, zero_beyond(&levels[..1]), diameter_sq);
    first_row_ratios(s, k, levels[0]);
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
        let swept = match next {
            Some(next) => zero_beyond(&[level, next]),
            None => zero_beyond(&[level]),
        };
        plan_ranges(s, swept, diameter_sq);
        cost += match next {
            Some(next) if next == 0.0 => sweep_rows::<_, _, true>(s, k, &ThenUniform(level)),
            Some(next) if level == 4.0 * next => sweep_rows::<_, _, true>(s, k, &Quarter(next)),
            Some(next) => sweep_rows::<_, _, true>(s, k, &Both(level, next)),
            None if level == 0.0 => sweep_rows::<_, _, false>(s, k, &LastUniform),
            None => sweep_rows::<_, _, false>(s, k, &Last(level)),
        };
    }
    cost
}

/// For each block of ROW_BLOCK rows, the column ranges (whole LANES-wide chunks) it must
/// sweep: the chunks whose bounding box comes within `zero_beyond` (a squared distance) of
/// the block's; all columns when there is no such distance or it exceeds the diameter.
fn plan_ranges(s: &mut ApproxScratch, zero_beyond: Option<f32>, diameter_sq: f32) {
    let (rows, cols) = (&s.rows, &s.cols);
    let blocks = rows.len().div_ceil(ROW_BLOCK);
    s.ranges.clear();
    s.block_ranges.clear();
    let limit = match zero_beyond {
        Some(d) if d < diameter_sq => d,
        _ => {
            // every block shares the one range
            s.ranges.push((0, cols.len() as u32));
            s.block_ranges.resize(blocks, (0, 1));
            return;
        }
    };
    s.chunk_bounds.clear();
    s.chunk_bounds
        .extend((0..cols.len() / LANES).map(|c| cols.bounds(c * LANES, (c + 1) * LANES)));
    for b in 0..blocks {
        let first = s.ranges.len() as u32;
        let block = rows.bounds(b * ROW_BLOCK, ((b + 1) * ROW_BLOCK).min(rows.len()));
        let mut open: Option<u32> = None;
        for (c, chunk) in s.chunk_bounds.iter().enumerate() {
            let near = block.gap_sq(chunk) <= limit;
            match (near, open) {
                (true, None) => open = Some((c * LANES) as u32),
                (false, Some(start)) => {
                    s.ranges.push((start, (c * LANES) as u32));
                    open = None;
                }
                _ => {}
            }
        }
        if let Some(start) = open {
            s.ranges.push((start, cols.len() as u32));
        }
        s.block_ranges.push((first, s.ranges.len() as u32));
    }
}

/// The first level's row pass: each row's ratio remain / Σ_cols weight·remain, and the
/// columns' Σ_rows weight·ratio.
fn first_row_ratios(s: &mut ApproxScratch, k: &impl Kernel, level: f32) {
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
        let total = k.first_row(level, p, cols, e_row, block);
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
/// of `weights.at(d²)`, times the row's and the column's ratios) and, when `NEXT`, the next
/// level's row ratios from the second weight and the updated masses, and the next level's
/// column sums. Returns this level's cost.
fn sweep_rows<K: Kernel, W: Weights, const NEXT: bool>(
    s: &mut ApproxScratch,
    k: &K,
    weights: &W,
) -> f64 {
    let ApproxScratch {
        rows,
        cols,
        e_row,
        ranges,
        block_ranges,
        ..
    } = s;
    let mut cost = 0f64;
    for i in 0..rows.len() {
        let (first, end) = block_ranges[i / ROW_BLOCK];
        let block = &ranges[first as usize..end as usize];
        let ratio = rows.ratio[i];
        let p = [rows.x[i], rows.y[i], rows.z[i]];
        let [used, row_cost, next_total] = k.sweep_row::<W, NEXT>(weights, p, cols, e_row, block);
        let remain = (rows.remain[i] - ratio * lane_sum(used)).max(0.0);
        rows.remain[i] = remain;
        cost += ratio as f64 * lane_sum(row_cost) as f64;
        if NEXT {
            let next_ratio = if remain > 0.0 {
                remain / (1e-9 + lane_sum(next_total))
            } else {
                0.0
            };
            rows.ratio[i] = next_ratio;
            if next_ratio != 0.0 {
                k.add_scaled(&mut cols.sum, e_row, block, next_ratio);
            }
        }
    }
    cost
}

/// The AVX2 + FMA row kernels: the portable loops' operations, lane for lane, on __m256.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{Live, Weights, EXP_FLOOR, LANES};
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

    /// v where v ≥ floor, else 0.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn zero_below(v: V, floor: f32) -> V {
        _mm256_and_ps(_mm256_cmp_ps::<_CMP_GE_OQ>(v, splat(floor)), v)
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

    /// super::exp_neg_in::<Fused>, lane for lane.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn exp_neg(x: V) -> V {
        let floor = splat(EXP_FLOOR);
        let round = splat(12_582_912.0);
        let xc = _mm256_max_ps(x, floor);
        let t = _mm256_fmadd_ps(xc, splat(std::f32::consts::LOG2_E), round);
        let n = _mm256_sub_ps(t, round);
        let r = _mm256_fmadd_ps(n, splat(-0.693_359_4), xc);
        let r = _mm256_fmadd_ps(n, splat(2.121_944_4e-4), r);
        let c = super::EXP_POLY;
        let mut p = splat(c[5]);
        for &c in c[..5].iter().rev() {
            p = _mm256_fmadd_ps(p, r, splat(c));
        }
        let bits = _mm256_add_epi32(
            _mm256_slli_epi32::<23>(_mm256_castps_si256(t)),
            _mm256_set1_epi32(127 << 23),
        );
        let e = _mm256_mul_ps(p, _mm256_castsi256_ps(bits));
        _mm256_and_ps(_mm256_cmp_ps::<_CMP_GE_OQ>(x, floor), e)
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
        level: f32,
        p: [f32; 3],
        cols: &Live,
        e_row: &mut [f32],
        ranges: &[(u32, u32)],
    ) -> [f32; LANES] {
        let p = [splat(p[0]), splat(p[1]), splat(p[2])];
        let lv = splat(level);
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
                let w = exp_neg(_mm256_mul_ps(lv, sq_dist(p, load(x), load(y), load(z))));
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
                // SAFETY: this function's features are the ones at_avx2 needs.
                let (w, w_next) = unsafe { weights.at_avx2(d2) };
                let t = _mm256_mul_ps(w, load(col_ratio));
                used = _mm256_add_ps(used, t);
                row_cost = _mm256_add_ps(row_cost, _mm256_mul_ps(t, _mm256_sqrt_ps(d2)));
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
