//! Nearest squared distances both ways between two small point sets by brute force, for the
//! evaluation's Chamfer: every point of A against every point of B, keeping the minimum of
//! each row (A's nearest in B) and of each column (B's nearest in A) in one pass over the
//! n × m distances. At the protocol's 2048 points this is 5-6x faster than two kd-tree
//! searches, and still 3.6x at 32768 (`cargo bench --bench eval`), because the distances
//! run 4 to a vector with no branches, where the trees' searches branch at every node.
//!
//! The distances are the kd-tree's to the bit: |a − b|² in f64 as ((dx² + dy²) + dz²), no
//! fused multiply-adds, so each minimum is the same f64 and a Chamfer summed in the same
//! order is the same number (tests/eval_chamfer_cpu.rs checks it against
//! [`crate::geometry::kdtree`]).
use glam::DVec3;

/// Row and column minima of the squared distances between `a` and `b`:
/// `(min_j |a_i − b_j|² for each i, min_i |a_i − b_j|² for each j)`; every entry +∞ when
/// the other set is empty.
pub fn nearest_sq_both_ways(a: &[DVec3], b: &[DVec3]) -> (Vec<f64>, Vec<f64>) {
    let mut rows = vec![f64::INFINITY; a.len()];
    let mut cols = vec![f64::INFINITY; b.len()];
    if a.is_empty() || b.is_empty() {
        return (rows, cols);
    }
    let soa = Soa::new(b);
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above).
        unsafe { avx2::minima(a, &soa, &mut rows, &mut cols) };
        return (rows, cols);
    }
    portable_minima(a, &soa, &mut rows, &mut cols);
    (rows, cols)
}

/// B as structure of arrays, padded to whole chunks of [`CHUNK`] with points at +∞ (their
/// distances are +∞, so they never win a row; their columns are dropped).
struct Soa {
    x: Vec<f64>,
    y: Vec<f64>,
    z: Vec<f64>,
    /// Points before the padding (read by the x86-64 kernel; the portable one pads B's
    /// columns itself).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    len: usize,
}

/// Columns per vector step.
const CHUNK: usize = 4;
/// Rows of A per pass over B: each loaded chunk of B feeds this many rows, and the column
/// minima are loaded and stored once per pass.
#[cfg(target_arch = "x86_64")]
const ROWS: usize = 4;

impl Soa {
    fn new(b: &[DVec3]) -> Soa {
        let padded = b.len().next_multiple_of(CHUNK);
        let coord = |f: fn(&DVec3) -> f64| {
            let mut v: Vec<f64> = b.iter().map(f).collect();
            v.resize(padded, f64::INFINITY);
            v
        };
        Soa {
            x: coord(|p| p.x),
            y: coord(|p| p.y),
            z: coord(|p| p.z),
            len: b.len(),
        }
    }
}

/// The distance in the kd-tree's operations (`DVec3::distance_squared`).
#[inline(always)]
fn dist_sq(p: DVec3, x: f64, y: f64, z: f64) -> f64 {
    let (dx, dy, dz) = (p.x - x, p.y - y, p.z - z);
    dx * dx + dy * dy + dz * dz
}

/// The same minima without SIMD intrinsics (other CPUs; also the reference the AVX2 build
/// is tested against).
fn portable_minima(a: &[DVec3], b: &Soa, rows: &mut [f64], cols: &mut [f64]) {
    for (p, row) in a.iter().zip(rows.iter_mut()) {
        for (j, col) in cols.iter_mut().enumerate() {
            let d = dist_sq(*p, b.x[j], b.y[j], b.z[j]);
            if d < *row {
                *row = d;
            }
            if d < *col {
                *col = d;
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{Soa, CHUNK, ROWS};
    use glam::DVec3;
    use std::arch::x86_64::*;

    /// [`super::portable_minima`] on 4 columns at a time, [`ROWS`] rows per pass.
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn minima(a: &[DVec3], b: &Soa, rows: &mut [f64], cols: &mut [f64]) {
        let chunks = b.x.len() / CHUNK;
        // column minima of the padded chunks, copied back at the end
        let mut col_min = vec![f64::INFINITY; b.x.len()];
        for (r0, block) in a.chunks(ROWS).enumerate() {
            // A short last block repeats its last point: the same distances again, which
            // leave the column minima as they are.
            let p: [DVec3; ROWS] = std::array::from_fn(|r| block[r.min(block.len() - 1)]);
            let (px, py, pz): ([__m256d; ROWS], [__m256d; ROWS], [__m256d; ROWS]) = (
                std::array::from_fn(|r| _mm256_set1_pd(p[r].x)),
                std::array::from_fn(|r| _mm256_set1_pd(p[r].y)),
                std::array::from_fn(|r| _mm256_set1_pd(p[r].z)),
            );
            let mut row_min = [_mm256_set1_pd(f64::INFINITY); ROWS];
            for c in 0..chunks {
                let at = c * CHUNK;
                // SAFETY: at + CHUNK <= the padded length of every coordinate array.
                let (bx, by, bz, mut cm) = unsafe {
                    (
                        _mm256_loadu_pd(b.x.as_ptr().add(at)),
                        _mm256_loadu_pd(b.y.as_ptr().add(at)),
                        _mm256_loadu_pd(b.z.as_ptr().add(at)),
                        _mm256_loadu_pd(col_min.as_ptr().add(at)),
                    )
                };
                for r in 0..ROWS {
                    let dx = _mm256_sub_pd(px[r], bx);
                    let dy = _mm256_sub_pd(py[r], by);
                    let dz = _mm256_sub_pd(pz[r], bz);
                    // ((dx² + dy²) + dz²), as the scalar code rounds it
                    let d = _mm256_add_pd(
                        _mm256_add_pd(_mm256_mul_pd(dx, dx), _mm256_mul_pd(dy, dy)),
                        _mm256_mul_pd(dz, dz),
                    );
                    // min(d, m) is d where d < m, else m: the scalar `if d < m`
                    row_min[r] = _mm256_min_pd(d, row_min[r]);
                    cm = _mm256_min_pd(d, cm);
                }
                // SAFETY: as for the loads.
                unsafe { _mm256_storeu_pd(col_min.as_mut_ptr().add(at), cm) };
            }
            for (r, row) in rows[r0 * ROWS..].iter_mut().take(block.len()).enumerate() {
                let mut lanes = [0f64; CHUNK];
                // SAFETY: lanes holds CHUNK f64s.
                unsafe { _mm256_storeu_pd(lanes.as_mut_ptr(), row_min[r]) };
                *row = lanes.into_iter().fold(f64::INFINITY, f64::min);
            }
        }
        cols.copy_from_slice(&col_min[..b.len]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud(n: usize, seed: u64) -> Vec<DVec3> {
        let mut s = seed;
        let mut next = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f64 / (1u64 << 24) as f64) as f32 as f64 - 0.5
        };
        (0..n).map(|_| DVec3::new(next(), next(), next())).collect()
    }

    #[test]
    fn simd_minima_equal_the_portable_ones_on_ragged_sizes() {
        for (n, m) in [(1, 1), (5, 3), (7, 13), (64, 61), (130, 257)] {
            let (a, b) = (cloud(n, n as u64), cloud(m, 1000 + m as u64));
            let (rows, cols) = nearest_sq_both_ways(&a, &b);
            let mut want_rows = vec![f64::INFINITY; n];
            let mut want_cols = vec![f64::INFINITY; m];
            portable_minima(&a, &Soa::new(&b), &mut want_rows, &mut want_cols);
            assert_eq!(rows, want_rows, "rows {n} x {m}");
            assert_eq!(cols, want_cols, "cols {n} x {m}");
            // and the brute-force minima are the true ones
            for (i, p) in a.iter().enumerate() {
                let best = b
                    .iter()
                    .map(|q| p.distance_squared(*q))
                    .fold(f64::INFINITY, f64::min);
                assert_eq!(rows[i], best);
            }
        }
    }

    #[test]
    fn empty_sets_give_infinite_minima() {
        let a = cloud(3, 1);
        let (rows, cols) = nearest_sq_both_ways(&a, &[]);
        assert!(rows.iter().all(|r| r.is_infinite()) && cols.is_empty());
        let (rows, cols) = nearest_sq_both_ways(&[], &a);
        assert!(rows.is_empty() && cols.iter().all(|c| c.is_infinite()));
    }
}
