//! The ground truth of a shape, defined once for the training targets (`prepare`) and for
//! `remesh`: area-weighted surface samples → outer-surface filter → PoNQ fit
//! (`ponq::fit`), on a mesh already in the [-1, 1] frame. So the VAE learns exactly the
//! PoNQ that `remesh` extracts and measures.
//!
//! The outer-surface filter keeps a sample when the generalized winding number of the
//! whole mesh is < 0.5 both just in front of it and at [`CONTACT_GAP`] in front of it:
//! faces of one part buried inside another, and walls where parts touch or face each
//! other across a slit far below a cell, are not on the solid's boundary, and their
//! samples would put PoNQ points and active cells inside the solid.
use crate::geometry::bvh::Bvh;
use crate::geometry::sample::{sample_surface, SurfaceSamples};
use crate::geometry::winding::winding_fast;
use crate::geometry::{Mesh, Rng};
use crate::ponq::fit::{fit_ground_truth, FitOptions};
use crate::ponq::Ponq;
use glam::DVec3;
use std::time::{Duration, Instant};

/// Contact tolerance of the outer-surface filter, in the [-1, 1] frame: a sample is not on
/// the outer surface when the solid lies within this distance in front of it. Parts of
/// ShapeNet-like unions often face each other across slits far below a cell (measured:
/// 1e-4 to 3e-4 between convex parts of the shared meshes, a wedge opening to 3.3e-3
/// under a synthetic car's cabin; a 64³ cell is 3.1e-2). No solid at these resolutions
/// separates such walls and the fit sees two sheets with opposite normals in one cell, so
/// the slit counts as closed, like parts that touch; the filter then only loses strips
/// of this width at concave contacts. Also far above the winding number's rounding.
pub const CONTACT_GAP: f64 = 4e-3;
/// The near probe, just in front of the sample: catches the faces buried under a part
/// thinner than the gap, which the far probe alone would pass through.
const NEAR_PROBE: f64 = 1e-4;
/// The probes' winding numbers use a coarse far field (beta 1: a third of the cost of
/// beta 2), whose error reaches 0.74 next to large faces (synthetic tables); a value that
/// far from 0 and 1 is recomputed with a fine one (beta 4, error below 0.01).
const PROBE_BETA: f64 = 1.0;
const REFINE_BETA: f64 = 4.0;
const AMBIGUOUS: std::ops::Range<f64> = 0.05..0.95;

/// ponq.md's default sample count: 100k·(N/32)².
pub fn default_sample_count(grid_n: usize) -> usize {
    let r = grid_n as f64 / 32.0;
    (100_000.0 * r * r).round() as usize
}

#[derive(Clone, Debug, PartialEq)]
pub struct GroundTruthOptions {
    pub grid_n: usize,
    /// PoNQ points per active cell.
    pub k: usize,
    /// Surface samples; None = [`default_sample_count`].
    pub samples: Option<usize>,
    /// Apply the outer-surface filter (see the module doc).
    pub outer_surface_only: bool,
    pub fit: FitOptions,
    /// Threads of the outer-surface filter (0 = every core); the result does not depend
    /// on it. `prepare` gives each of its jobs a share of the cores.
    pub threads: usize,
}

impl Default for GroundTruthOptions {
    fn default() -> Self {
        GroundTruthOptions {
            grid_n: 64,
            k: 4,
            samples: None,
            outer_surface_only: true,
            fit: FitOptions::default(),
            threads: 0,
        }
    }
}

impl GroundTruthOptions {
    pub fn sample_count(&self) -> usize {
        self.samples
            .unwrap_or_else(|| default_sample_count(self.grid_n))
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct GroundTruthTimes {
    pub sample: Duration,
    pub filter: Duration,
    pub fit: Duration,
}

#[derive(Clone, Debug)]
pub struct GroundTruth {
    /// The samples the fit used (after the filter), in draw order.
    pub samples: SurfaceSamples,
    /// Samples drawn, and how many of them the filter dropped.
    pub requested: usize,
    pub removed: usize,
    pub ponq: Ponq,
    pub times: GroundTruthTimes,
}

/// Sample the normalized `mesh`, keep the outer surface, fit the PoNQ. The RNG drives the
/// sampling and then the fit, so a caller's stream decides the result. When the filter
/// would drop every sample (a malformed mesh), they are all kept and `removed` is 0.
/// Panics like `fit_ground_truth` when grid_n or k is 0 (callers check their options).
pub fn ground_truth(mesh: &Mesh, opts: &GroundTruthOptions, rng: &mut Rng) -> GroundTruth {
    let mut times = GroundTruthTimes::default();
    let requested = opts.sample_count();
    let t = Instant::now();
    let mut samples = sample_surface(mesh, requested, rng);
    times.sample = t.elapsed();
    let t = Instant::now();
    let mut removed = 0;
    if opts.outer_surface_only {
        let keep = outer_surface_mask(mesh, &samples, CONTACT_GAP, opts.threads);
        let kept = keep.iter().filter(|&&k| k).count();
        if kept > 0 {
            removed = samples.points.len() - kept;
            samples = select(&samples, &keep);
        }
    }
    times.filter = t.elapsed();
    let t = Instant::now();
    let ponq = fit_ground_truth(&samples, opts.grid_n, opts.k, &opts.fit, rng);
    times.fit = t.elapsed();
    GroundTruth {
        samples,
        requested,
        removed,
        ponq,
        times,
    }
}

/// Whether `q` is inside the solid (winding number above 0.5).
fn probe_inside(bvh: &Bvh, q: DVec3) -> bool {
    let w = winding_fast(bvh, q, PROBE_BETA);
    if AMBIGUOUS.contains(&w) {
        winding_fast(bvh, q, REFINE_BETA) > 0.5
    } else {
        w > 0.5
    }
}

/// Which samples are on the outer surface (`keep[i]`): the generalized winding number of
/// the whole mesh is < 0.5 both just in front of the sample and at s + gap · n (gap > 0;
/// see [`CONTACT_GAP`]). `threads` = 0 uses every core; the result does not depend on it.
///
/// The winding number is constant between two points whose segment crosses no triangle,
/// so a face's samples share probes: in each face's run of samples (in Morton order), a
/// far probe takes the value of the run's previous one when the segment between them
/// crosses nothing, and the near probe that of its own far probe when the segment along
/// the normal crosses nothing. Only the other probes cost a winding number (see
/// [`outer_surface_mask_per_probe`], the same decision with one for every probe): on
/// synthetic shapes at 100k samples, 1-3 thousand instead of about 100 thousand.
pub fn outer_surface_mask(
    mesh: &Mesh,
    samples: &SurfaceSamples,
    gap: f64,
    threads: usize,
) -> Vec<bool> {
    let bvh = Bvh::new(mesh);
    let n = samples.points.len();
    // runs of one face, in Morton order of the points: consecutive probes are close, so
    // the segments between them are short
    let morton = |p: DVec3| -> u64 {
        let q = ((p + 1.0) * 512.0).clamp(DVec3::ZERO, DVec3::splat(1023.0));
        let spread = |x: f64| {
            let mut v = x as u64;
            v = (v | (v << 16)) & 0x0300_00ff;
            v = (v | (v << 8)) & 0x0300_f00f;
            v = (v | (v << 4)) & 0x030c_30c3;
            (v | (v << 2)) & 0x0924_9249
        };
        spread(q.x) | (spread(q.y) << 1) | (spread(q.z) << 2)
    };
    // a sample without a face index is a run of its own
    let group = |i: u32| {
        samples
            .faces
            .get(i as usize)
            .map_or((1u64 << 32) + i as u64, |&f| f as u64)
    };
    let mut order: Vec<u32> = (0..n as u32).collect();
    order.sort_by_cached_key(|&i| (group(i), morton(samples.points[i as usize]), i));
    let face_of = |k: usize| group(order[k]);
    let near = NEAR_PROBE.min(gap);
    let run = |range: std::ops::Range<usize>| -> Vec<bool> {
        let mut out = Vec::with_capacity(range.len());
        let mut known: Option<(DVec3, bool)> = None;
        for k in range {
            if k > 0 && face_of(k) != face_of(k - 1) {
                known = None;
            }
            let i = order[k] as usize;
            let (p, nrm) = (samples.points[i], samples.normals[i]);
            let far = p + nrm * gap;
            let far_inside = match known {
                Some((q, inside)) if !segment_may_cross(&bvh, q, far) => inside,
                _ => probe_inside(&bvh, far),
            };
            known = Some((far, far_inside));
            let close = p + nrm * near;
            out.push(
                !far_inside && (!segment_may_cross(&bvh, close, far) || !probe_inside(&bvh, close)),
            );
        }
        out
    };
    let threads = if threads == 0 {
        std::thread::available_parallelism().map_or(1, |t| t.get())
    } else {
        threads
    }
    .clamp(1, 16);
    // chunks end where a face's run ends, so they do not change which probes are shared
    let mut bounds = vec![0];
    let target = n.div_ceil(threads).max(1);
    for k in 1..n {
        if k - bounds[bounds.len() - 1] >= target && face_of(k) != face_of(k - 1) {
            bounds.push(k);
        }
    }
    bounds.push(n);
    let parts: Vec<Vec<bool>> = if bounds.len() <= 2 || threads == 1 {
        vec![run(0..n)]
    } else {
        std::thread::scope(|s| {
            let handles: Vec<_> = bounds
                .windows(2)
                .map(|w| {
                    let r = w[0]..w[1];
                    let run = &run;
                    s.spawn(move || run(r))
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("winding worker panicked"))
                .collect()
        })
    };
    let mut keep = vec![false; n];
    for (k, kept) in parts.into_iter().flatten().enumerate() {
        keep[order[k] as usize] = kept;
    }
    keep
}

/// [`outer_surface_mask`] with the winding number of every probe evaluated (the near one
/// skipped only when no surface comes near the segment between the probes): the
/// straightforward form of the same decision, kept as its reference.
pub fn outer_surface_mask_per_probe(mesh: &Mesh, samples: &SurfaceSamples, gap: f64) -> Vec<bool> {
    let bvh = Bvh::new(mesh);
    let near = NEAR_PROBE.min(gap);
    (0..samples.points.len())
        .map(|i| {
            let (p, n) = (samples.points[i], samples.normals[i]);
            if probe_inside(&bvh, p + n * gap) {
                return false;
            }
            let r = 0.5 * (gap - near);
            let mid = p + n * (0.5 * (gap + near));
            bvh.distance(mid, r) >= r || !probe_inside(&bvh, p + n * near)
        })
        .collect()
}

/// Slack of the crossing tests, in the [-1, 1] frame: far above rounding, far below a gap.
const CROSS_EPS: f64 = 1e-9;

/// Whether the segment p–q may cross a triangle of the mesh (true when in doubt: within
/// CROSS_EPS of a triangle, or nearly in its plane).
fn segment_may_cross(bvh: &Bvh, p: DVec3, q: DVec3) -> bool {
    if bvh.nodes.is_empty() {
        return false;
    }
    let d = q - p;
    let inv = DVec3::ONE / d;
    let hits_box = |lo: DVec3, hi: DVec3| -> bool {
        let (lo, hi) = (lo - CROSS_EPS, hi + CROSS_EPS);
        let (mut t0, mut t1) = (0.0f64, 1.0f64);
        for a in 0..3 {
            if d[a] == 0.0 {
                if p[a] < lo[a] || p[a] > hi[a] {
                    return false;
                }
            } else {
                let (ta, tb) = ((lo[a] - p[a]) * inv[a], (hi[a] - p[a]) * inv[a]);
                t0 = t0.max(ta.min(tb));
                t1 = t1.min(ta.max(tb));
                if t0 > t1 {
                    return false;
                }
            }
        }
        true
    };
    let mut stack: Vec<usize> = Vec::with_capacity(64);
    stack.push(0);
    while let Some(ni) = stack.pop() {
        let node = &bvh.nodes[ni];
        if !hits_box(node.lo, node.hi) {
            continue;
        }
        if node.is_leaf() {
            if bvh.tris[node.start..node.end]
                .iter()
                .any(|&[a, b, c]| segment_may_cross_triangle(p, q, a, b, c))
            {
                return true;
            }
        } else {
            stack.push(node.left);
            stack.push(node.right);
        }
    }
    false
}

fn segment_may_cross_triangle(p: DVec3, q: DVec3, a: DVec3, b: DVec3, c: DVec3) -> bool {
    let n = (b - a).cross(c - a);
    let len = n.length();
    if len.is_nan() || len <= 0.0 {
        // no area: the winding number does not jump across it
        return false;
    }
    let n = n / len;
    let (dp, dq) = ((p - a).dot(n), (q - a).dot(n));
    if (dp > CROSS_EPS && dq > CROSS_EPS) || (dp < -CROSS_EPS && dq < -CROSS_EPS) {
        return false;
    }
    if (dp - dq).abs() <= CROSS_EPS {
        return true; // along the plane, within the slack
    }
    let x = p + (q - p) * (dp / (dp - dq)).clamp(0.0, 1.0);
    [(a, b), (b, c), (c, a)]
        .iter()
        .all(|&(u, v)| (v - u).cross(x - u).dot(n) >= -CROSS_EPS * (v - u).length())
}

fn select(samples: &SurfaceSamples, keep: &[bool]) -> SurfaceSamples {
    let mut out = SurfaceSamples::default();
    for (i, &k) in keep.iter().enumerate() {
        if k {
            out.points.push(samples.points[i]);
            out.normals.push(samples.normals[i]);
            out.faces.push(samples.faces[i]);
        }
    }
    out
}

/// The samples on the outer surface (see [`outer_surface_mask`], at [`CONTACT_GAP`]).
pub fn outer_surface_samples(mesh: &Mesh, samples: SurfaceSamples) -> SurfaceSamples {
    outer_surface_samples_within(mesh, samples, CONTACT_GAP)
}

/// [`outer_surface_samples`] with a given contact tolerance `gap` (> 0).
pub fn outer_surface_samples_within(
    mesh: &Mesh,
    samples: SurfaceSamples,
    gap: f64,
) -> SurfaceSamples {
    let keep = outer_surface_mask(mesh, &samples, gap, 0);
    select(&samples, &keep)
}
