//! CPU point-cloud distances: Chamfer (a wrapper of the geometry kd-tree one), the approxmatch EMD of Fan et al. (the number the
//! field reports) and the exact EMD (an assignment problem). These are the path `eval` uses
//! without a GPU and the references the GPU kernels are tested against.
use super::assignment::min_cost_assignment;
use crate::geometry::kdtree;
use crate::{Error, Result};
use glam::DVec3;

/// A point cloud stored as structure-of-arrays so that the inner nearest-neighbour loops
/// vectorize.
#[derive(Clone, Debug, Default)]
pub struct Cloud {
    pub x: Vec<f32>,
    pub y: Vec<f32>,
    pub z: Vec<f32>,
}

impl Cloud {
    pub fn from_points(points: &[[f32; 3]]) -> Self {
        Cloud {
            x: points.iter().map(|p| p[0]).collect(),
            y: points.iter().map(|p| p[1]).collect(),
            z: points.iter().map(|p| p[2]).collect(),
        }
    }
    pub fn len(&self) -> usize {
        self.x.len()
    }
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }
    pub fn point(&self, i: usize) -> [f32; 3] {
        [self.x[i], self.y[i], self.z[i]]
    }
    /// The points widened (exactly) to f64.
    pub fn to_dvec3(&self) -> Vec<DVec3> {
        (0..self.len())
            .map(|i| DVec3::new(self.x[i] as f64, self.y[i] as f64, self.z[i] as f64))
            .collect()
    }
}

const LANES: usize = 8;

/// Σ a·b with 8 independent accumulators so that the loop vectorizes (a strict
/// left-to-right float sum cannot be reordered by the compiler).
#[inline]
fn dot_lanes(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for l in 0..LANES {
            acc[l] += x[l] * y[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}

#[inline]
fn sum_lanes(a: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let chunks = a.chunks_exact(LANES);
    let tail: f32 = chunks.remainder().iter().sum();
    for x in chunks {
        for l in 0..LANES {
            acc[l] += x[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// CD(X, Y) = mean_x min_y |x-y|² + mean_y min_x |x-y|² (squared, summed, no ½); NaN when a
/// cloud is empty. The crate's one CPU Chamfer ([`crate::geometry::kdtree::chamfer`], exact
/// in f64 on the f32 coordinates); the GPU kernel, which takes its minima in f32, is
/// tested against it to 1e-4 relative.
pub fn chamfer(a: &Cloud, b: &Cloud) -> f64 {
    kdtree::chamfer(&a.to_dvec3(), &b.to_dvec3()).unwrap_or(f64::NAN)
}

/// The approxmatch levels. The reference CUDA kernel (Fan et al., reused by PointFlow and
/// LION) runs j = 7, 6, ..., -1 with level = -4^j and then one last round with level 0 that
/// spreads whatever mass is still unmatched uniformly; without that round up to a few percent
/// of the mass stays unmatched and the EMD comes out low.
pub const APPROXMATCH_LEVELS: [f32; 10] = [
    -16384.0, -4096.0, -1024.0, -256.0, -64.0, -16.0, -4.0, -1.0, -0.25, 0.0,
];

/// Approximate EMD by approxmatch, float32 throughout like the reference: the matching cost
/// Σ match(x,y)·|x−y| divided by n. Both clouds must have the same size.
pub fn approx_emd(a: &Cloud, b: &Cloud) -> Result<f64> {
    let mut scratch = ApproxScratch::default();
    approx_emd_with(a, b, &mut scratch)
}

/// exp(x) for x ≤ 0 in float32, written so the compiler vectorizes it: Cody–Waite range
/// reduction to r in [-ln2/2, ln2/2], a degree-6 polynomial, and 2^n built from the
/// exponent bits. Relative error about 2e-7 (1–2 ulp, the accuracy class of CUDA's expf
/// that the reference kernel uses); underflows to exactly 0 below -87.
#[inline(always)]
pub fn exp_neg(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding and subtracting rounds to an integer
    let xc = x.max(-87.0);
    let t = xc * LOG2E + ROUND;
    let n = t - ROUND;
    let r = xc - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    // n as an integer straight from t's mantissa bits (no float-to-int conversion)
    let n_int = t.to_bits() as i32 - ROUND.to_bits() as i32;
    let scale = f32::from_bits(((n_int + 127) as u32) << 23);
    if x < -87.0 {
        0.0
    } else {
        p * scale
    }
}

/// Buffers reused across pairs by one worker thread.
#[derive(Default)]
pub struct ApproxScratch {
    e_row: Vec<f32>,
    /// distances (not squared) of the current row in the matching sweep
    dist_row: Vec<f32>,
    bx: Vec<f32>,
    by: Vec<f32>,
    bz: Vec<f32>,
    remain_rc: Vec<f32>,
    ratio_rc: Vec<f32>,
    col: Vec<f32>,
    active_r: Vec<usize>,
}

pub fn approx_emd_with(a: &Cloud, b: &Cloud, s: &mut ApproxScratch) -> Result<f64> {
    let (n, m) = (a.len(), b.len());
    if n != m {
        return Err(Error::input(format!(
            "EMD needs clouds of equal size, got {n} and {m} points"
        )));
    }
    if n == 0 {
        return Ok(f64::NAN);
    }
    let mut remain_l = vec![1f32; n];
    let mut remain_r = vec![1f32; m];
    let mut ratio_l = vec![0f32; n];
    let mut cost = 0f64;
    for &level in &APPROXMATCH_LEVELS {
        // Points whose mass is used up contribute exact zeros: compact the live columns (as
        // the reference kernel does with its listR) and skip the dead rows.
        s.active_r.clear();
        s.active_r.extend((0..m).filter(|&j| remain_r[j] > 0.0));
        let k = s.active_r.len();
        if k == 0 {
            break;
        }
        s.bx.clear();
        s.by.clear();
        s.bz.clear();
        s.remain_rc.clear();
        for &j in &s.active_r {
            s.bx.push(b.x[j]);
            s.by.push(b.y[j]);
            s.bz.push(b.z[j]);
            s.remain_rc.push(remain_r[j]);
        }
        s.col.clear();
        s.col.resize(k, 0.0);
        s.e_row.resize(k, 0.0);
        s.dist_row.resize(k, 0.0);
        for i in 0..n {
            ratio_l[i] = 0.0;
            if remain_l[i] <= 0.0 {
                continue;
            }
            let (px, py, pz) = (a.x[i], a.y[i], a.z[i]);
            // zipped slices: no bounds checks, so the exp loop vectorizes
            let coords = s.bx[..k].iter().zip(&s.by[..k]).zip(&s.bz[..k]);
            for (e, ((&x, &y), &z)) in s.e_row[..k].iter_mut().zip(coords) {
                let (dx, dy, dz) = (px - x, py - y, pz - z);
                *e = exp_neg(level * (dx * dx + dy * dy + dz * dz));
            }
            let sum = 1e-9f32 + dot_lanes(&s.e_row, &s.remain_rc);
            let r = remain_l[i] / sum;
            ratio_l[i] = r;
            for jc in 0..k {
                s.col[jc] += s.e_row[jc] * r;
            }
        }
        s.ratio_rc.clear();
        for jc in 0..k {
            let rem = s.remain_rc[jc];
            let consumed = s.col[jc] * rem;
            s.ratio_rc.push((rem / (consumed + 1e-9)).min(1.0) * rem);
            remain_r[s.active_r[jc]] = (rem - consumed).max(0.0);
        }
        for i in 0..n {
            let r = ratio_l[i];
            if r == 0.0 {
                continue;
            }
            let (px, py, pz) = (a.x[i], a.y[i], a.z[i]);
            let coords = s.bx[..k]
                .iter()
                .zip(&s.by[..k])
                .zip(&s.bz[..k])
                .zip(&s.ratio_rc[..k]);
            for ((w, dist), (((&x, &y), &z), &rr)) in s.e_row[..k]
                .iter_mut()
                .zip(s.dist_row[..k].iter_mut())
                .zip(coords)
            {
                let (dx, dy, dz) = (px - x, py - y, pz - z);
                let d2 = dx * dx + dy * dy + dz * dz;
                *dist = d2.sqrt();
                *w = exp_neg(level * d2) * r * rr;
            }
            let used = sum_lanes(&s.e_row);
            let row_cost = dot_lanes(&s.e_row, &s.dist_row);
            remain_l[i] = (remain_l[i] - used).max(0.0);
            cost += row_cost as f64;
        }
    }
    Ok(cost / n as f64)
}

/// Exact EMD: the minimum-cost perfect matching between equal-size clouds, reported as the
/// mean matched Euclidean distance. O(n³); meant for n up to about a thousand.
pub fn exact_emd(a: &Cloud, b: &Cloud) -> Result<f64> {
    let (n, m) = (a.len(), b.len());
    if n != m {
        return Err(Error::input(format!(
            "exact EMD needs clouds of equal size, got {n} and {m} points"
        )));
    }
    if n == 0 {
        return Ok(f64::NAN);
    }
    let mut cost = vec![0f64; n * n];
    for i in 0..n {
        for j in 0..n {
            let p = a.point(i);
            let q = b.point(j);
            let d: f64 = (0..3).map(|k| (p[k] as f64 - q[k] as f64).powi(2)).sum();
            cost[i * n + j] = d.sqrt();
        }
    }
    let assignment = min_cost_assignment(&cost, n);
    let total: f64 = assignment
        .iter()
        .enumerate()
        .map(|(i, &j)| cost[i * n + j])
        .sum();
    Ok(total / n as f64)
}
