//! Pairwise distance matrices between two sets of shapes, multi-threaded over pairs.
//! The backend is one switch so that the GPU kernels slot in without touching the metrics.
use super::chamfer::{chamfer_pairs, GpuClouds};
use super::distance::{approx_emd_with, chamfer, exact_emd, ApproxScratch, Cloud};
use super::emd::approx_emd_pairs;
use crate::gpu::Gpu;
use crate::{Error, Result};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::sync::OnceLock;

/// Row-major distance matrix, `rows` × `cols`.
#[derive(Clone, Debug, PartialEq)]
pub struct DistMatrix {
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<f64>,
}

impl DistMatrix {
    pub fn new(rows: usize, cols: usize, data: Vec<f64>) -> Self {
        assert_eq!(data.len(), rows * cols);
        DistMatrix { rows, cols, data }
    }
    pub fn get(&self, r: usize, c: usize) -> f64 {
        self.data[r * self.cols + c]
    }
    pub fn transpose(&self) -> DistMatrix {
        let mut data = vec![0.0; self.data.len()];
        for r in 0..self.rows {
            for c in 0..self.cols {
                data[c * self.rows + r] = self.get(r, c);
            }
        }
        DistMatrix::new(self.cols, self.rows, data)
    }
}

/// Which point-cloud distance a matrix holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PointDistance {
    Chamfer,
    /// approxmatch EMD (Fan et al.), the field's reported number.
    ApproxEmd,
    /// Exact EMD by assignment (slow, O(n³) per pair).
    ExactEmd,
}

/// Where the distance matrices are computed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DistanceBackend {
    /// Multi-threaded CPU reference implementations.
    Cpu,
    /// WGSL kernels on the wgpu device.
    Gpu,
}

/// Number of worker threads for CPU matrices (all cores the OS gives us).
pub fn worker_count() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}

/// Fill an `a.len()` × `b.len()` matrix with `dist(a[i], b[j], scratch)`, spreading pairs over
/// threads (each with its own scratch). `symmetric` (a and b the same set) computes only
/// i < j, mirrors it and puts 0 on the diagonal. `progress` is told of each finished pair.
pub fn pairwise<T: Sync, S>(
    a: &[T],
    b: &[T],
    symmetric: bool,
    make_scratch: impl Fn() -> S + Sync,
    dist: impl Fn(&T, &T, &mut S) -> Result<f64> + Sync,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<DistMatrix> {
    pairwise_rows(a, b, symmetric, None, make_scratch, dist, progress)
}

/// A shard of a matrix's rows, `(I, N)`: the rows i ≡ I (mod N). `None`: every row.
pub type RowShard = Option<(usize, usize)>;

/// Whether row `i` is in `shard`.
pub fn owns_row(shard: RowShard, i: usize) -> bool {
    shard.is_none_or(|(k, n)| i % n == k)
}

/// The pairs `(i, j)` of an `n` × `m` matrix that are computed (`symmetric`: i < j), of
/// the rows of `shard`; `offset` is added to j.
fn matrix_pairs(
    n: usize,
    m: usize,
    symmetric: bool,
    shard: RowShard,
    offset: u32,
) -> Vec<(u32, u32)> {
    (0..n)
        .filter(|&i| owns_row(shard, i))
        .flat_map(|i| {
            let from = if symmetric { i + 1 } else { 0 };
            (from..m).map(move |j| (i as u32, offset + j as u32))
        })
        .collect()
}

/// [`pairwise`] for the rows of `shard` only: the entries of the other rows are NaN (of a
/// symmetric matrix, the shard's rows hold their entries right of the diagonal, as the
/// whole matrix computes them, and their mirror images; the diagonal is 0). The shards'
/// entries are those of the whole matrix, bit for bit (`eval --shard`, `--merge`).
pub fn pairwise_rows<T: Sync, S>(
    a: &[T],
    b: &[T],
    symmetric: bool,
    shard: RowShard,
    make_scratch: impl Fn() -> S + Sync,
    dist: impl Fn(&T, &T, &mut S) -> Result<f64> + Sync,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<DistMatrix> {
    let (n, m) = (a.len(), b.len());
    if symmetric && n != m {
        return Err(Error::input("a symmetric distance matrix needs one set"));
    }
    let pairs = matrix_pairs(n, m, symmetric, shard, 0);
    let next = AtomicUsize::new(0);
    let first_error: Mutex<Option<Error>> = Mutex::new(None);
    let results: Mutex<Vec<(usize, f64)>> = Mutex::new(Vec::with_capacity(pairs.len()));
    std::thread::scope(|scope| {
        for _ in 0..worker_count().min(pairs.len().max(1)) {
            scope.spawn(|| {
                let mut scratch = make_scratch();
                let mut local = Vec::new();
                loop {
                    let k = next.fetch_add(1, Ordering::Relaxed);
                    if k >= pairs.len() || first_error.lock().unwrap().is_some() {
                        break;
                    }
                    let (i, j) = pairs[k];
                    match dist(&a[i as usize], &b[j as usize], &mut scratch) {
                        Ok(d) => local.push((k, d)),
                        Err(e) => {
                            first_error.lock().unwrap().get_or_insert(e);
                            break;
                        }
                    }
                    progress(1);
                }
                results.lock().unwrap().extend(local);
            });
        }
    });
    if let Some(e) = first_error.into_inner().unwrap() {
        return Err(e);
    }
    let mut data = empty_matrix(n, m, symmetric, shard);
    for (k, d) in results.into_inner().unwrap() {
        let (i, j) = (pairs[k].0 as usize, pairs[k].1 as usize);
        data[i * m + j] = d;
        if symmetric {
            data[j * m + i] = d;
        }
    }
    Ok(DistMatrix::new(n, m, data))
}

/// The matrix before its pairs are filled in: 0 everywhere for a whole matrix (the
/// diagonal of a symmetric one stays 0), NaN outside a shard's rows.
fn empty_matrix(n: usize, m: usize, symmetric: bool, shard: RowShard) -> Vec<f64> {
    let mut data = vec![0.0; n * m];
    if shard.is_some() {
        for i in 0..n {
            for j in 0..m {
                if !(symmetric && i == j) {
                    data[i * m + j] = f64::NAN;
                }
            }
        }
    }
    data
}

/// `f` over every item on all cores, results in item order; `progress` told of each item.
pub fn parallel_map<T: Sync, R: Send>(
    items: &[T],
    f: impl Fn(&T) -> R + Sync,
    progress: &(dyn Fn(u64) + Sync),
) -> Vec<R> {
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<(usize, R)>> = Mutex::new(Vec::with_capacity(items.len()));
    std::thread::scope(|scope| {
        for _ in 0..worker_count().min(items.len().max(1)) {
            scope.spawn(|| loop {
                let k = next.fetch_add(1, Ordering::Relaxed);
                if k >= items.len() {
                    break;
                }
                let r = f(&items[k]);
                results.lock().unwrap().push((k, r));
                progress(1);
            });
        }
    });
    let mut results = results.into_inner().unwrap();
    results.sort_by_key(|(k, _)| *k);
    results.into_iter().map(|(_, r)| r).collect()
}

/// Pairs a matrix needs (for progress bars).
pub fn pair_count(n: usize, m: usize, symmetric: bool) -> u64 {
    if symmetric {
        (n * n.saturating_sub(1) / 2) as u64
    } else {
        (n * m) as u64
    }
}

/// A point-cloud distance matrix on the chosen backend.
pub fn cloud_matrix(
    a: &[Cloud],
    b: &[Cloud],
    symmetric: bool,
    kind: PointDistance,
    backend: DistanceBackend,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<DistMatrix> {
    cloud_matrix_rows(a, b, symmetric, None, kind, backend, progress)
}

/// [`cloud_matrix`] for the rows of `shard` (see [`pairwise_rows`]).
pub fn cloud_matrix_rows(
    a: &[Cloud],
    b: &[Cloud],
    symmetric: bool,
    shard: RowShard,
    kind: PointDistance,
    backend: DistanceBackend,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<DistMatrix> {
    match backend {
        DistanceBackend::Cpu => match kind {
            PointDistance::Chamfer => pairwise_rows(
                a,
                b,
                symmetric,
                shard,
                || (),
                |x, y, _| Ok(chamfer(x, y)),
                progress,
            ),
            PointDistance::ApproxEmd => pairwise_rows(
                a,
                b,
                symmetric,
                shard,
                ApproxScratch::default,
                approx_emd_with,
                progress,
            ),
            PointDistance::ExactEmd => pairwise_rows(
                a,
                b,
                symmetric,
                shard,
                || (),
                |x, y, _| exact_emd(x, y),
                progress,
            ),
        },
        DistanceBackend::Gpu => {
            cloud_matrix_gpu_rows(&shared_gpu()?, a, b, symmetric, shard, kind, progress)
        }
    }
}

/// The process's GPU for distance matrices, created on first use (QEMESH_ADAPTER /
/// WGPU_BACKEND apply); the error names the driver to install when there is no adapter.
pub fn shared_gpu() -> Result<Gpu> {
    static GPU: OnceLock<std::result::Result<Gpu, String>> = OnceLock::new();
    GPU.get_or_init(|| {
        // keep the bare message: Error::gpu adds the "GPU error" prefix again below
        Gpu::new().map_err(|e| match e {
            Error::Gpu { message, .. } => message,
            other => other.to_string(),
        })
    })
    .clone()
    .map_err(Error::gpu)
}

/// [`cloud_matrix`] on a given GPU: both sets are uploaded once, then the pairs run in
/// batches (shaders/chamfer.wgsl, shaders/emd.wgsl). Exact EMD has no GPU kernel (an
/// assignment problem, not a dense sweep) and runs on the CPU.
pub fn cloud_matrix_gpu(
    gpu: &Gpu,
    a: &[Cloud],
    b: &[Cloud],
    symmetric: bool,
    kind: PointDistance,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<DistMatrix> {
    cloud_matrix_gpu_rows(gpu, a, b, symmetric, None, kind, progress)
}

/// [`cloud_matrix_gpu`] for the rows of `shard` (see [`pairwise_rows`]).
pub fn cloud_matrix_gpu_rows(
    gpu: &Gpu,
    a: &[Cloud],
    b: &[Cloud],
    symmetric: bool,
    shard: RowShard,
    kind: PointDistance,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<DistMatrix> {
    let (n, m) = (a.len(), b.len());
    if symmetric && n != m {
        return Err(Error::input("a symmetric distance matrix needs one set"));
    }
    if kind == PointDistance::ExactEmd {
        return cloud_matrix_rows(a, b, symmetric, shard, kind, DistanceBackend::Cpu, progress);
    }
    // One upload: a's clouds are 0..n, b's follow (a symmetric matrix uploads a once).
    let mut all: Vec<&Cloud> = a.iter().collect();
    let offset = if symmetric { 0 } else { n as u32 };
    if !symmetric {
        all.extend(b.iter());
    }
    let clouds = GpuClouds::upload(gpu, &all)?;
    let pairs = matrix_pairs(n, m, symmetric, shard, offset);
    let values = match kind {
        // a shard may hold no pair of a matrix (the last row of a symmetric one)
        _ if pairs.is_empty() => Vec::new(),
        PointDistance::Chamfer => chamfer_pairs(gpu, &clouds, &pairs, progress)?,
        _ => approx_emd_pairs(gpu, &clouds, &pairs, progress)?,
    };
    let mut data = empty_matrix(n, m, symmetric, shard);
    for (&(i, j), d) in pairs.iter().zip(values) {
        let (i, j) = (i as usize, (j - offset) as usize);
        data[i * m + j] = d;
        if symmetric {
            data[j * m + i] = d;
        }
    }
    Ok(DistMatrix::new(n, m, data))
}
