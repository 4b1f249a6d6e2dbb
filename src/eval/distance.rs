//! CPU point-cloud distances: Chamfer, the approxmatch EMD of Fan et al. (the number the
//! field reports) and the exact EMD (an assignment problem). These are the path `eval` uses
//! without a GPU and the references the GPU kernels are tested against.
use super::assignment::min_cost_assignment;
use crate::{Error, Result};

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
}

/// mean over a of min over b of the squared distance, in float32 like the reference kernels.
fn mean_nearest_sq(a: &Cloud, b: &Cloud) -> f64 {
    let mut sum = 0f64;
    for i in 0..a.len() {
        let (px, py, pz) = (a.x[i], a.y[i], a.z[i]);
        let mut best = f32::INFINITY;
        for j in 0..b.len() {
            let dx = px - b.x[j];
            let dy = py - b.y[j];
            let dz = pz - b.z[j];
            best = best.min(dx * dx + dy * dy + dz * dz);
        }
        sum += best as f64;
    }
    sum / a.len() as f64
}

/// CD(X, Y) = mean_x min_y |x-y|² + mean_y min_x |x-y|² (squared, summed, no ½).
pub fn chamfer(a: &Cloud, b: &Cloud) -> f64 {
    if a.is_empty() || b.is_empty() {
        return f64::NAN;
    }
    mean_nearest_sq(a, b) + mean_nearest_sq(b, a)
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

/// Buffers reused across pairs by one worker thread (n×m squared distances dominate).
#[derive(Default)]
pub struct ApproxScratch {
    d2: Vec<f32>,
    e: Vec<f32>,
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
    s.d2.resize(n * m, 0.0);
    s.e.resize(n * m, 0.0);
    for i in 0..n {
        let row = &mut s.d2[i * m..(i + 1) * m];
        for (j, d) in row.iter_mut().enumerate() {
            let dx = a.x[i] - b.x[j];
            let dy = a.y[i] - b.y[j];
            let dz = a.z[i] - b.z[j];
            *d = dx * dx + dy * dy + dz * dz;
        }
    }
    let mut remain_l = vec![1f32; n];
    let mut remain_r = vec![1f32; m];
    let mut ratio_l = vec![0f32; n];
    let mut ratio_r = vec![0f32; m];
    let mut col = vec![0f32; m];
    let mut cost = 0f64;
    for &level in &APPROXMATCH_LEVELS {
        for (e, &d) in s.e.iter_mut().zip(&s.d2) {
            *e = (level * d).exp();
        }
        for i in 0..n {
            let row = &s.e[i * m..(i + 1) * m];
            let mut sum = 1e-9f32;
            for j in 0..m {
                sum += row[j] * remain_r[j];
            }
            ratio_l[i] = remain_l[i] / sum;
        }
        col.iter_mut().for_each(|c| *c = 0.0);
        for i in 0..n {
            let row = &s.e[i * m..(i + 1) * m];
            let r = ratio_l[i];
            for j in 0..m {
                col[j] += row[j] * r;
            }
        }
        for j in 0..m {
            let sj = col[j] * remain_r[j];
            ratio_r[j] = (remain_r[j] / (sj + 1e-9)).min(1.0) * remain_r[j];
            remain_r[j] = (remain_r[j] - sj).max(0.0);
        }
        for i in 0..n {
            let row = &s.e[i * m..(i + 1) * m];
            let drow = &s.d2[i * m..(i + 1) * m];
            let r = ratio_l[i];
            let mut used = 0f32;
            let mut row_cost = 0f32;
            for j in 0..m {
                let w = row[j] * r * ratio_r[j];
                used += w;
                row_cost += w * drow[j].sqrt();
            }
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
