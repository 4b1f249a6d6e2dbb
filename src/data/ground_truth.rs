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

/// The ground truth's default sample count (docs/representation.md): 100k·(N/32)².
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
/// so a face's samples share probes. The probes of one face's samples lie in a prism over
/// that face (its plane's normal and its three edges' in-plane normals, the offsets taken
/// from the probes themselves); the triangles that may meet that prism are collected once
/// per face (a BVH box query, then the triangle clipped by the prism's five half-spaces).
/// When there are none, which is most faces, no segment between the face's probes
/// crosses anything and one winding number decides every sample of the face. Otherwise
/// the face's samples are walked in Morton order: a far probe takes the value of the
/// previous one when the segment between them crosses none of those triangles, and the
/// near probe that of its own far probe when the segment along the normal crosses none.
/// Only the other probes cost a winding number (see [`outer_surface_mask_per_probe`], the
/// same decision with one for every probe).
pub fn outer_surface_mask(
    mesh: &Mesh,
    samples: &SurfaceSamples,
    gap: f64,
    threads: usize,
) -> Vec<bool> {
    let bvh = Bvh::new(mesh);
    let n = samples.points.len();
    let faces = mesh.triangles.len();
    let threads = if threads == 0 {
        std::thread::available_parallelism().map_or(1, |t| t.get())
    } else {
        threads
    }
    .clamp(1, 16);
    let ctx = FilterContext {
        bvh: &bvh,
        samples,
        gap,
        near: NEAR_PROBE.min(gap),
        faces,
    };
    let plans = ctx.face_plans(mesh, threads);
    let decided = |i: usize| match ctx.face_of(i).map(|f| &plans[f]) {
        Some(Plan::Decided(keep)) => Some(*keep),
        _ => None,
    };
    // 3. the other samples, grouped by face (counting sort; index order within a face),
    // then those without a usable face index, each a group of its own
    let mut starts = vec![0usize; faces + 2];
    for i in 0..n {
        if decided(i).is_none() {
            starts[ctx.face_of(i).unwrap_or(faces) + 1] += 1;
        }
    }
    for f in 0..=faces {
        starts[f + 1] += starts[f];
    }
    let walked = starts[faces + 1];
    let mut order = vec![0u32; walked];
    let mut fill = starts.clone();
    for i in 0..n {
        if decided(i).is_none() {
            let g = ctx.face_of(i).unwrap_or(faces);
            order[fill[g]] = i as u32;
            fill[g] += 1;
        }
    }
    let mut groups: Vec<(std::ops::Range<usize>, Option<usize>)> = (0..faces)
        .filter(|&f| starts[f + 1] > starts[f])
        .map(|f| (starts[f]..starts[f + 1], Some(f)))
        .collect();
    groups.extend((starts[faces]..walked).map(|k| (k..k + 1, None)));
    // 4. walk the groups, in chunks of whole groups with about the same number of samples
    let mut bounds = vec![0usize];
    let target = walked.div_ceil(threads).max(1);
    let mut begun = 0;
    for (gi, (r, _)) in groups.iter().enumerate() {
        if r.start - begun >= target {
            bounds.push(gi);
            begun = r.start;
        }
    }
    bounds.push(groups.len());
    // each worker owns its slice of `order` (it reorders a group in place to walk it in
    // Morton order) and returns the decisions in that slice's final order
    type Groups<'g> = &'g [(std::ops::Range<usize>, Option<usize>)];
    let mut slices: Vec<(&mut [u32], Groups)> = Vec::new();
    let mut rest: &mut [u32] = &mut order;
    let mut offset = 0;
    for w in bounds.windows(2) {
        let gs = &groups[w[0]..w[1]];
        let end = gs.last().map_or(offset, |(r, _)| r.end);
        let (mine, tail) = std::mem::take(&mut rest).split_at_mut(end - offset);
        slices.push((mine, gs));
        rest = tail;
        offset = end;
    }
    let work = |slice: &mut [u32], gs: Groups| {
        let base = gs.first().map_or(0, |(r, _)| r.start);
        let mut out = vec![false; slice.len()];
        for (r, face) in gs {
            let local = r.start - base..r.end - base;
            let idx = &mut slice[local.clone()];
            morton_sort(idx, samples);
            let out = &mut out[local];
            match face.map(|f| &plans[f]) {
                Some(Plan::Walk(Some(candidates))) => ctx.walk_candidates(idx, out, candidates),
                _ => ctx.walk(idx, out, |p, q| segment_may_cross(&bvh, p, q)),
            }
        }
        out
    };
    let parts: Vec<(Vec<bool>, &[u32])> = if slices.len() <= 1 {
        slices
            .into_iter()
            .map(|(slice, gs)| (work(slice, gs), &*slice))
            .collect()
    } else {
        std::thread::scope(|s| {
            let handles: Vec<_> = slices
                .into_iter()
                .map(|(slice, gs)| {
                    let work = &work;
                    s.spawn(move || (work(slice, gs), &*slice))
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("outer-surface filter worker panicked"))
                .collect()
        })
    };
    let mut keep: Vec<bool> = (0..n).map(|i| decided(i).unwrap_or(false)).collect();
    for (out, slice) in parts {
        for (&i, kept) in slice.iter().zip(out) {
            keep[i as usize] = kept;
        }
    }
    keep
}

/// `f` over `items`, on up to `threads` scoped threads (contiguous chunks), in order.
fn par_map<T: Sync, R: Send>(items: &[T], threads: usize, f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let chunk = items.len().div_ceil(threads.max(1)).max(1);
    if threads <= 1 || items.len() <= chunk {
        return items.iter().map(&f).collect();
    }
    std::thread::scope(|s| {
        let handles: Vec<_> = items
            .chunks(chunk)
            .map(|part| {
                let f = &f;
                s.spawn(move || part.iter().map(f).collect::<Vec<R>>())
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("outer-surface filter worker panicked"))
            .collect()
    })
}

/// What a face's samples need (see [`outer_surface_mask`]).
enum Plan {
    /// No sample lies on the face.
    Unsampled,
    /// No triangle meets the face's prism: every sample of the face gets this decision.
    Decided(bool),
    /// Walk the samples, testing segments against these triangles (None: through the BVH).
    Walk(Option<Vec<Candidate>>),
}

/// Triangles a face's prism query may return before the face falls back to testing its
/// segments through the BVH (a face passing through a dense region of small triangles).
const MAX_CANDIDATES: usize = 64;

/// Samples per run of a face's walk against its candidates ([`FilterContext::walk_candidates`]).
const SUB_CELL: usize = 16;

/// A triangle that may meet a face's probe prism, with its bounding box.
#[derive(Clone, Copy)]
struct Candidate {
    tri: [DVec3; 3],
    lo: DVec3,
    hi: DVec3,
}

/// The directions of a face's prism: its unit normal and its edges' in-plane normals;
/// None for a face without a usable normal.
fn prism_axes(mesh: &Mesh, face: usize) -> Option<[DVec3; 4]> {
    let [a, b, c] = mesh.triangle(face);
    let normal = (b - a).cross(c - a).try_normalize()?;
    let mut axes = [normal; 4];
    for (e, (u, v)) in [(a, b), (b, c), (c, a)].into_iter().enumerate() {
        axes[1 + e] = normal.cross(v - u).try_normalize()?;
    }
    Some(axes)
}

struct FilterContext<'a> {
    bvh: &'a Bvh,
    samples: &'a SurfaceSamples,
    gap: f64,
    near: f64,
    faces: usize,
}

impl FilterContext<'_> {
    /// Each face's plan: its probe prism from one pass over the samples, then one winding
    /// number for the face when no triangle meets the prism.
    fn face_plans(&self, mesh: &Mesh, threads: usize) -> Vec<Plan> {
        let axes: Vec<Option<[DVec3; 4]>> = (0..self.faces).map(|f| prism_axes(mesh, f)).collect();
        let prisms = self.face_prisms(&axes, threads);
        par_map(&prisms, threads, |prism| match prism {
            Some(p) if p.count > 0 => {
                let candidates = self.candidates(p);
                if candidates.is_empty() {
                    Plan::Decided(!probe_inside(self.bvh, p.first_far))
                } else if candidates.len() > MAX_CANDIDATES {
                    Plan::Walk(None)
                } else {
                    Plan::Walk(Some(candidates))
                }
            }
            Some(_) => Plan::Unsampled,
            // a face without a normal: its samples' segments go through the BVH
            None => Plan::Walk(None),
        })
    }

    /// A sample's face, when it names one of the mesh's.
    fn face_of(&self, i: usize) -> Option<usize> {
        self.samples
            .faces
            .get(i)
            .map(|&f| f as usize)
            .filter(|&f| f < self.faces)
    }

    fn probes(&self, i: usize) -> (DVec3, DVec3) {
        let (p, nrm) = (self.samples.points[i], self.samples.normals[i]);
        (p + nrm * self.gap, p + nrm * self.near)
    }

    /// The prism bounding every probe of each face's samples (and so every segment between
    /// them): half-spaces along the face's axes both ways, the offsets the probes' extremes.
    /// One pass over the samples in memory order (chunks on `threads` threads, merged);
    /// None for a face without axes.
    fn face_prisms(&self, axes: &[Option<[DVec3; 4]>], threads: usize) -> Vec<Option<Prism>> {
        let n = self.samples.points.len();
        let chunk = n.div_ceil(threads).max(1);
        let ranges: Vec<std::ops::Range<usize>> = (0..n)
            .step_by(chunk)
            .map(|s| s..(s + chunk).min(n))
            .collect();
        let parts = par_map(&ranges, threads, |r| {
            let mut acc: Vec<Option<Prism>> = axes.iter().map(|a| a.map(Prism::empty)).collect();
            for i in r.clone() {
                if let Some(Some(prism)) = self.face_of(i).map(|f| acc[f].as_mut()) {
                    let (far, close) = self.probes(i);
                    prism.add(far, close);
                }
            }
            acc
        });
        let mut parts = parts.into_iter();
        let mut all = parts
            .next()
            .unwrap_or_else(|| axes.iter().map(|a| a.map(Prism::empty)).collect());
        // later chunks hold later samples: the first far probe stays the first chunk's
        for part in parts {
            for (a, b) in all.iter_mut().zip(part) {
                if let (Some(a), Some(b)) = (a.as_mut(), b) {
                    a.merge(&b);
                }
            }
        }
        all
    }

    /// The triangles whose box meets the prism's box and that survive clipping by the
    /// prism (both with CROSS_EPS of slack).
    fn candidates(&self, prism: &Prism) -> Vec<Candidate> {
        let mut found = Vec::new();
        let bvh = self.bvh;
        if bvh.nodes.is_empty() {
            return found;
        }
        let (plo, phi) = (prism.lo - CROSS_EPS, prism.hi + CROSS_EPS);
        let overlaps = |lo: DVec3, hi: DVec3| lo.cmple(phi).all() && hi.cmpge(plo).all();
        let mut stack: Vec<usize> = Vec::with_capacity(64);
        stack.push(0);
        while let Some(ni) = stack.pop() {
            let node = &bvh.nodes[ni];
            if !overlaps(node.lo, node.hi) {
                continue;
            }
            if !node.is_leaf() {
                stack.push(node.left);
                stack.push(node.right);
                continue;
            }
            for &tri in &bvh.tris[node.start..node.end] {
                let [a, b, c] = tri;
                let (lo, hi) = (a.min(b).min(c), a.max(b).max(c));
                if overlaps(lo, hi) && prism.may_meet(tri) {
                    found.push(Candidate { tri, lo, hi });
                }
            }
        }
        found
    }

    /// [`Self::walk`] against a face's candidates, in runs of [`SUB_CELL`] consecutive
    /// samples (Morton order: a compact patch of the face): a run's segments test only the
    /// candidates whose box meets the box of the run's probes, which are all those their
    /// own box test could pass, so every answer is the same as against all candidates.
    /// The segment into a run, from the previous run's last probe, tests all of them.
    fn walk_candidates(&self, idx: &[u32], out: &mut [bool], candidates: &[Candidate]) {
        let mut local: Vec<Candidate> = Vec::with_capacity(candidates.len());
        let mut known: Option<(DVec3, bool)> = None;
        for (run, out) in idx.chunks(SUB_CELL).zip(out.chunks_mut(SUB_CELL)) {
            let (mut lo, mut hi) = (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY));
            for &i in run {
                let (far, close) = self.probes(i as usize);
                lo = lo.min(far).min(close);
                hi = hi.max(far).max(close);
            }
            // the same slack and comparisons as segment_crosses_any's box test
            let (lo, hi) = (lo - CROSS_EPS, hi + CROSS_EPS);
            local.clear();
            local.extend(
                candidates
                    .iter()
                    .filter(|c| c.lo.cmple(hi).all() && c.hi.cmpge(lo).all()),
            );
            for (k, &i) in run.iter().enumerate() {
                let (far, close) = self.probes(i as usize);
                let into = if k == 0 { candidates } else { &local };
                let far_inside = match known {
                    Some((q, inside)) if !segment_crosses_any(into, q, far) => inside,
                    _ => probe_inside(self.bvh, far),
                };
                known = Some((far, far_inside));
                out[k] = !far_inside
                    && (!segment_crosses_any(&local, close, far) || !probe_inside(self.bvh, close));
            }
        }
    }

    /// One group's samples in the given order: far probes shared along the walk, near
    /// probes shared with their own far probe, wherever `crosses` says no triangle lies
    /// between them.
    fn walk(&self, idx: &[u32], out: &mut [bool], crosses: impl Fn(DVec3, DVec3) -> bool) {
        let mut known: Option<(DVec3, bool)> = None;
        for (k, &i) in idx.iter().enumerate() {
            let (far, close) = self.probes(i as usize);
            let far_inside = match known {
                Some((q, inside)) if !crosses(q, far) => inside,
                _ => probe_inside(self.bvh, far),
            };
            known = Some((far, far_inside));
            out[k] = !far_inside && (!crosses(close, far) || !probe_inside(self.bvh, close));
        }
    }
}

/// Convex region { x : planes[j] · x >= offsets[j] } with its bounding box, grown probe
/// by probe; also the face's first far probe and how many samples it holds.
#[derive(Clone, Copy)]
struct Prism {
    planes: [DVec3; 5],
    offsets: [f64; 5],
    lo: DVec3,
    hi: DVec3,
    first_far: DVec3,
    count: usize,
}

impl Prism {
    fn empty(axes: [DVec3; 4]) -> Prism {
        Prism {
            planes: [axes[0], -axes[0], axes[1], axes[2], axes[3]],
            offsets: [f64::INFINITY; 5],
            lo: DVec3::splat(f64::INFINITY),
            hi: DVec3::splat(f64::NEG_INFINITY),
            first_far: DVec3::ZERO,
            count: 0,
        }
    }

    fn add(&mut self, far: DVec3, close: DVec3) {
        if self.count == 0 {
            self.first_far = far;
        }
        self.count += 1;
        for q in [far, close] {
            for (o, w) in self.offsets.iter_mut().zip(&self.planes) {
                *o = o.min(w.dot(q));
            }
            self.lo = self.lo.min(q);
            self.hi = self.hi.max(q);
        }
    }

    /// Grow by the probes of `later`, whose samples come after this one's.
    fn merge(&mut self, later: &Prism) {
        if later.count == 0 {
            return;
        }
        if self.count == 0 {
            self.first_far = later.first_far;
        }
        self.count += later.count;
        for (o, l) in self.offsets.iter_mut().zip(&later.offsets) {
            *o = o.min(*l);
        }
        self.lo = self.lo.min(later.lo);
        self.hi = self.hi.max(later.hi);
    }

    /// Whether the triangle may meet the prism grown by CROSS_EPS: the triangle clipped by
    /// each grown half-space in turn keeps a vertex (Sutherland–Hodgman). A triangle with
    /// no area never does (no winding number jumps across it).
    fn may_meet(&self, [a, b, c]: [DVec3; 3]) -> bool {
        let len = (b - a).cross(c - a).length();
        if len.is_nan() || len <= 0.0 {
            return false;
        }
        // a triangle clipped by five planes has at most 8 vertices
        let mut poly = [DVec3::ZERO; 8];
        let mut next = [DVec3::ZERO; 8];
        poly[..3].copy_from_slice(&[a, b, c]);
        let mut len = 3;
        for (w, &o) in self.planes.iter().zip(&self.offsets) {
            let limit = o - CROSS_EPS;
            let mut m = 0;
            for k in 0..len {
                let (p, q) = (poly[k], poly[(k + 1) % len]);
                let (dp, dq) = (w.dot(p) - limit, w.dot(q) - limit);
                if dp >= 0.0 {
                    next[m] = p;
                    m += 1;
                }
                if (dp >= 0.0) != (dq >= 0.0) {
                    next[m] = p + (q - p) * (dp / (dp - dq));
                    m += 1;
                }
            }
            if m == 0 {
                return false;
            }
            len = m;
            std::mem::swap(&mut poly, &mut next);
        }
        true
    }
}

/// Whether the segment p–q may cross one of the candidates (conservative like
/// [`segment_may_cross`]).
fn segment_crosses_any(candidates: &[Candidate], p: DVec3, q: DVec3) -> bool {
    let (lo, hi) = (p.min(q) - CROSS_EPS, p.max(q) + CROSS_EPS);
    candidates.iter().any(|c| {
        c.lo.cmple(hi).all()
            && c.hi.cmpge(lo).all()
            && segment_may_cross_triangle(p, q, c.tri[0], c.tri[1], c.tri[2])
    })
}

/// Sort one group's samples in Morton order of their points (index order among equal
/// codes): consecutive far probes are then close, so the segments between them are short.
fn morton_sort(idx: &mut [u32], samples: &SurfaceSamples) {
    if idx.len() < 2 {
        return;
    }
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
    idx.sort_by_cached_key(|&i| (morton(samples.points[i as usize]), i));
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::primitives::{cuboid, ellipsoid};

    /// (decided faces, faces walked against their candidates, faces walked through the BVH)
    fn plan_counts(mesh: &Mesh, samples: &SurfaceSamples) -> (usize, usize, usize) {
        let bvh = Bvh::new(mesh);
        let ctx = FilterContext {
            bvh: &bvh,
            samples,
            gap: CONTACT_GAP,
            near: NEAR_PROBE,
            faces: mesh.triangles.len(),
        };
        let mut counts = (0, 0, 0);
        for plan in ctx.face_plans(mesh, 2) {
            match plan {
                Plan::Decided(_) => counts.0 += 1,
                Plan::Walk(Some(_)) => counts.1 += 1,
                Plan::Walk(None) => counts.2 += 1,
                Plan::Unsampled => {}
            }
        }
        counts
    }

    /// A box whose top is two triangles, a fine sphere sunk through that top (so the top's
    /// prism meets more than MAX_CANDIDATES triangles), and a small box resting 1e-3 above
    /// the top (inside the gap: its faces meet the top's prism and the top's meet its).
    fn every_path_mesh() -> Mesh {
        let mut m = cuboid(DVec3::ZERO, DVec3::new(0.8, 0.8, 0.4));
        m.append(&ellipsoid(
            DVec3::new(-0.4, 0.0, 0.41),
            DVec3::splat(0.3),
            24,
            48,
        ));
        m.append(&cuboid(
            DVec3::new(0.45, 0.2, 0.4 + 1e-3 + 0.1),
            DVec3::new(0.15, 0.15, 0.1),
        ));
        m
    }

    #[test]
    fn every_plan_of_the_shared_probes_decides_like_one_winding_number_per_probe() {
        let m = every_path_mesh();
        let s = sample_surface(&m, 30_000, &mut Rng::new(3));
        let (decided, candidates, bvh) = plan_counts(&m, &s);
        assert!(decided > 1000, "{decided} faces decided at once");
        assert!(
            candidates > 10,
            "{candidates} faces walked against candidates"
        );
        assert!(bvh >= 1, "{bvh} faces walked through the BVH");
        let want = outer_surface_mask_per_probe(&m, &s, CONTACT_GAP);
        let removed = want.iter().filter(|k| !**k).count();
        assert!(removed > 1000, "the sunk sphere and the box top: {removed}");
        for threads in [1, 2, 3, 7] {
            let got = outer_surface_mask(&m, &s, CONTACT_GAP, threads);
            let wrong = got.iter().zip(&want).filter(|(a, b)| a != b).count();
            assert_eq!(wrong, 0, "{threads} threads: {wrong} of {removed} differ");
        }
    }

    /// The walk in runs against the candidates near each run gives the plain walk's
    /// decisions (against all candidates) on every walked face, and the runs do drop
    /// candidates (the box top's samples in runs far from the resting box).
    #[test]
    fn walking_in_runs_decides_like_the_plain_walk() {
        let m = every_path_mesh();
        let s = sample_surface(&m, 30_000, &mut Rng::new(3));
        let bvh = Bvh::new(&m);
        let ctx = FilterContext {
            bvh: &bvh,
            samples: &s,
            gap: CONTACT_GAP,
            near: NEAR_PROBE,
            faces: m.triangles.len(),
        };
        let plans = ctx.face_plans(&m, 1);
        let (mut long_groups, mut dropping_runs) = (0, 0);
        for (f, plan) in plans.iter().enumerate() {
            let Plan::Walk(Some(candidates)) = plan else {
                continue;
            };
            let mut idx: Vec<u32> = (0..s.points.len() as u32)
                .filter(|&i| ctx.face_of(i as usize) == Some(f))
                .collect();
            morton_sort(&mut idx, &s);
            let mut plain = vec![false; idx.len()];
            ctx.walk(&idx, &mut plain, |p, q| {
                segment_crosses_any(candidates, p, q)
            });
            let mut runs = vec![true; idx.len()];
            ctx.walk_candidates(&idx, &mut runs, candidates);
            assert!(runs == plain, "face {f}");
            long_groups += (idx.len() > SUB_CELL) as usize;
            for run in idx.chunks(SUB_CELL) {
                let (lo, hi) = run.iter().fold(
                    (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY)),
                    |(lo, hi), &i| {
                        let (a, b) = ctx.probes(i as usize);
                        (lo.min(a).min(b), hi.max(a).max(b))
                    },
                );
                let (lo, hi) = (lo - CROSS_EPS, hi + CROSS_EPS);
                let near = candidates
                    .iter()
                    .filter(|c| c.lo.cmple(hi).all() && c.hi.cmpge(lo).all())
                    .count();
                dropping_runs += (near < candidates.len()) as usize;
            }
        }
        assert!(
            long_groups > 2 && dropping_runs > 10,
            "{long_groups} {dropping_runs}"
        );
    }

    /// Samples naming no face, a face out of range, or the wrong face (its prism then comes
    /// from that face's axes and still bounds the probes) decide like the reference.
    #[test]
    fn samples_without_their_own_face_decide_like_one_winding_number_per_probe() {
        let m = every_path_mesh();
        let faces = m.triangles.len() as u32;
        let mut s = sample_surface(&m, 6_000, &mut Rng::new(4));
        let want = outer_surface_mask_per_probe(&m, &s, CONTACT_GAP);
        for (i, f) in s.faces.iter_mut().enumerate() {
            match i % 3 {
                0 => *f = (*f + 7) % faces,
                1 => *f += faces,
                _ => {}
            }
        }
        s.faces.truncate(4_000);
        for threads in [1, 2] {
            assert!(outer_surface_mask(&m, &s, CONTACT_GAP, threads) == want);
        }
        assert!(outer_surface_mask(&m, &SurfaceSamples::default(), CONTACT_GAP, 2).is_empty());
    }
}
