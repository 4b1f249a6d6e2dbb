//! Watertight mesh extraction from a PoNQ (docs/extraction.md; steps 1–9 of the published method): Delaunay of the points
//! and the domain corners, QEM + normal face costs, circumcentre votes, seeding, a
//! min-cut, then (ours) a manifold repair of the inside set and the removal of tiny
//! spurious components. The output is the boundary of a union of Delaunay tets that
//! never touches the hull: closed, outward-oriented and free of self-intersections.
use super::manifold::{repair_manifold, RepairStats};
use super::maxflow::{MaxFlow, Segment};
use super::predicates::delaunay::{Delaunay, FACES_OUT, NONE};
use super::qem::{optimal_vertex, sym3_mul_vec, Quadric4, Sym3};
use super::tet_graph::{FaceCosts, VertexTets};
use super::Ponq;
use crate::geometry::Mesh;
use crate::time::Instant;
use glam::DVec3;
use serde::Serialize;

/// Corners of the extraction domain: slightly outside [-1, 1]^3 so every point is
/// strictly inside the hull (step 1).
pub const CORNER: f64 = 1.05;

#[derive(Clone, Debug, PartialEq)]
pub struct ExtractOptions {
    /// Also seed "outside" (a vertex with no incident label-0 tet gets its most compact
    /// incident tet set to 0), symmetric to PoNQ's inside seeding.
    pub seed_outside: bool,
    /// Repair singular edges and vertices so the output is 2-manifold.
    pub repair_manifold: bool,
    /// Inside components with fewer boundary faces than this (and under 5 % of the largest
    /// component) are dropped as spurious; enclosed outside bubbles that small are filled.
    pub min_component_faces: usize,
    /// Seed of the Delaunay insertion order.
    pub delaunay_seed: u64,
}

impl Default for ExtractOptions {
    fn default() -> Self {
        ExtractOptions {
            seed_outside: true,
            repair_manifold: true,
            min_component_faces: 24,
            delaunay_seed: 1,
        }
    }
}

/// Per-stage timings (milliseconds) and counts of one extraction.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ExtractStats {
    pub points: usize,
    pub tets: usize,
    pub free_tets: usize,
    pub zero_normal_points: usize,
    pub ms_delaunay: f64,
    pub ms_costs: f64,
    pub ms_labels: f64,
    pub ms_maxflow: f64,
    pub ms_repair: f64,
    pub ms_output: f64,
    /// The min-cut's value: the cost of the cut faces next to free tets. Faces between an
    /// inside-labelled and an outside-labelled tet are cut whatever the solve does, so
    /// their costs are not evaluated (on a box-like shape they are most of the surface).
    pub cut_cost: f64,
    pub repair: RepairStats,
    pub dropped_components: usize,
    /// CPU time of the extracting thread (Linux: /proc/thread-self/schedstat), which on
    /// a shared machine is the honest single-thread cost; None elsewhere.
    pub cpu_ms: Option<f64>,
    /// The extracting thread's CPU ms per stage, in the order delaunay, costs, labels,
    /// maxflow, repair, output (NaN where thread CPU time is unavailable): on a shared
    /// machine the wall times above also count the time spent waiting for a core.
    pub cpu_ms_stages: [f64; 6],
}

impl ExtractStats {
    pub fn ms_total(&self) -> f64 {
        self.ms_delaunay
            + self.ms_costs
            + self.ms_labels
            + self.ms_maxflow
            + self.ms_repair
            + self.ms_output
    }
}

/// Extraction input: points with unit (or zero) normals and their full quadrics, and the
/// grid scale g of the face cost.
#[derive(Clone, Debug)]
pub struct ExtractInput {
    pub points: Vec<DVec3>,
    pub normals: Vec<DVec3>,
    pub quadrics: Vec<Quadric4>,
    pub grid_scale: f64,
}

impl ExtractInput {
    /// All K points per cell with Q rebuilt from A and v̂ (g = N).
    pub fn from_ponq(ponq: &Ponq) -> Self {
        let quadrics = ponq
            .points
            .iter()
            .zip(&ponq.quadric_a)
            .map(|(&v, a)| Quadric4::from_a_and_vertex(a, v))
            .collect();
        ExtractInput {
            points: ponq.points.clone(),
            normals: ponq.normals.clone(),
            quadrics,
            grid_scale: ponq.grid_n as f64,
        }
    }

    /// PoNQ-lite: per cell the mean of the K quadrics and normals and one QEM-optimal
    /// vertex (reference point: the mean of the K points), with g = N / 2.
    pub fn lite_from_ponq(ponq: &Ponq) -> Self {
        let k = ponq.k;
        let mut out = ExtractInput {
            points: Vec::new(),
            normals: Vec::new(),
            quadrics: Vec::new(),
            grid_scale: ponq.grid_n as f64 / 2.0,
        };
        for c in 0..ponq.cells.len() {
            let mut a: Sym3 = [0.0; 6];
            let mut b = DVec3::ZERO;
            let mut n = DVec3::ZERO;
            let mut p0 = DVec3::ZERO;
            for j in c * k..(c + 1) * k {
                for (x, y) in a.iter_mut().zip(ponq.quadric_a[j]) {
                    *x += y / k as f64;
                }
                b += sym3_mul_vec(&ponq.quadric_a[j], ponq.points[j]) / k as f64;
                n += ponq.normals[j];
                p0 += ponq.points[j] / k as f64;
            }
            let v = optimal_vertex(&a, b, p0, 0.05);
            out.points.push(v);
            out.normals.push(n.normalize_or_zero());
            out.quadrics.push(Quadric4::from_a_and_vertex(&a, v));
        }
        out
    }
}

/// Extract the watertight mesh of a PoNQ (all K points), in the [-1, 1] frame.
pub fn extract(ponq: &Ponq, opts: &ExtractOptions) -> (Mesh, ExtractStats) {
    extract_input(&ExtractInput::from_ponq(ponq), opts)
}

/// PoNQ-lite extraction (one merged vertex per cell, g = N / 2).
pub fn extract_lite(ponq: &Ponq, opts: &ExtractOptions) -> (Mesh, ExtractStats) {
    extract_input(&ExtractInput::lite_from_ponq(ponq), opts)
}

/// CPU nanoseconds of the calling thread, where the OS reports them.
pub fn thread_cpu_ns() -> Option<u64> {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

/// Thread CPU ms since `c0` (NaN when unavailable).
fn cpu_since(c0: Option<u64>) -> f64 {
    c0.and_then(|c0| thread_cpu_ns().map(|c1| c1.saturating_sub(c0) as f64 * 1e-6))
        .unwrap_or(f64::NAN)
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Circumcentre of a tet, or None when it is too flat for a stable one.
fn circumcentre(p: [DVec3; 4]) -> Option<DVec3> {
    let (a, b, c) = (p[1] - p[0], p[2] - p[0], p[3] - p[0]);
    let det = 2.0 * a.dot(b.cross(c));
    let scale = a.length() * b.length() * c.length();
    if !(det.abs() > 1e-12 * scale) {
        return None;
    }
    let x = (b.cross(c) * a.length_squared()
        + c.cross(a) * b.length_squared()
        + a.cross(b) * c.length_squared())
        / det;
    Some(p[0] + x)
}

/// Tet labels of the min-cut problem.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Label {
    Inside,
    Outside,
    Free,
}

/// Watertight extraction of any [`ExtractInput`] (any number of points per cell), in the
/// [-1, 1] frame: the steps below, timed per stage.
pub fn extract_input(input: &ExtractInput, opts: &ExtractOptions) -> (Mesh, ExtractStats) {
    let mut stats = ExtractStats::default();
    let cpu0 = thread_cpu_ns();
    let t0 = Instant::now();
    let c0 = thread_cpu_ns();
    let pts = domain_points(input);
    stats.zero_normal_points = pts.normals[..pts.n_in]
        .iter()
        .filter(|n| **n == DVec3::ZERO)
        .count();
    stats.points = pts.n_in;
    // step 3
    let del = Delaunay::build(&pts.pos, opts.delaunay_seed);
    stats.ms_delaunay = ms(t0);
    stats.cpu_ms_stages[0] = cpu_since(c0);
    stats.tets = del.tets.len();

    // steps 4–5 (face costs) are evaluated on demand: the cut needs only the faces next
    // to free tets, a few percent of them
    let costs = FaceCosts::new(
        &del,
        &pts.pos,
        &pts.normals,
        &pts.quad,
        input.grid_scale * input.grid_scale,
    );

    let t2 = Instant::now();
    let c2 = thread_cpu_ns();
    let mut labels = vote_labels(&del, &pts.normals, pts.n_in);
    let inc = VertexTets::new(&del.tets, pts.pos.len());
    let limit = 3.0 * (2.0 / input.grid_scale).powi(2);
    seed_labels(&mut labels, &inc, pts.n_in, Label::Inside, limit);
    if opts.seed_outside {
        seed_labels(&mut labels, &inc, pts.n_in, Label::Outside, limit);
    }
    stats.ms_labels = ms(t2);
    stats.cpu_ms_stages[2] = cpu_since(c2);

    let (mut inside, free) = min_cut(&del, &costs, &labels.label, &mut stats);
    stats.free_tets = free;

    // (ours) manifold repair and spurious components
    let t4 = Instant::now();
    let c4 = thread_cpu_ns();
    if opts.repair_manifold {
        stats.repair = repair_manifold(&del, &inc, &costs, &labels.fixed, &mut inside);
    }
    stats.dropped_components =
        drop_small_components(&del, &mut inside, &labels.fixed, opts.min_component_faces);
    stats.ms_repair = ms(t4);
    stats.cpu_ms_stages[4] = cpu_since(c4);

    let t5 = Instant::now();
    let c5 = thread_cpu_ns();
    let mesh = boundary_mesh(&del, pts.pos, &inside);
    stats.ms_output = ms(t5);
    stats.cpu_ms_stages[5] = cpu_since(c5);
    stats.cpu_ms =
        cpu0.and_then(|c0| thread_cpu_ns().map(|c1| c1.saturating_sub(c0) as f64 * 1e-6));
    (mesh, stats)
}

/// The Delaunay's input: the finite points (clamped into the domain) with their normals
/// and normalized quadrics, then the 8 domain corners.
struct DomainPoints {
    pos: Vec<DVec3>,
    normals: Vec<DVec3>,
    quad: Vec<Quadric4>,
    /// Points before the corners.
    n_in: usize,
}

/// Steps 1–2: vertices clamped into the domain, corners added, quadrics normalized.
/// Non-finite points (a network can emit them) cannot enter exact predicates and are
/// skipped; a non-finite or short normal counts as cancelled (zero).
fn domain_points(input: &ExtractInput) -> DomainPoints {
    let keep: Vec<usize> = (0..input.points.len())
        .filter(|&i| input.points[i].is_finite())
        .collect();
    let mut pos: Vec<DVec3> = keep
        .iter()
        .map(|&i| input.points[i].clamp(DVec3::splat(-1.0), DVec3::ONE))
        .collect();
    let mut normals: Vec<DVec3> = keep
        .iter()
        .map(|&i| input.normals.get(i).copied().unwrap_or(DVec3::ZERO))
        .collect();
    let mut quad: Vec<Quadric4> = keep
        .iter()
        .map(|&i| {
            input
                .quadrics
                .get(i)
                .copied()
                .unwrap_or(Quadric4::identity())
                .normalized()
        })
        .collect();
    let n_in = pos.len();
    for i in 0..8 {
        let c = DVec3::new(
            if i & 4 != 0 { CORNER } else { -CORNER },
            if i & 2 != 0 { CORNER } else { -CORNER },
            if i & 1 != 0 { CORNER } else { -CORNER },
        );
        pos.push(c);
        normals.push(-c.normalize());
        quad.push(Quadric4::identity());
    }
    for n in normals.iter_mut() {
        if !n.is_finite() || n.length_squared() < 0.25 {
            *n = DVec3::ZERO;
        }
    }
    DomainPoints {
        pos,
        normals,
        quad,
        n_in,
    }
}

/// Per tet: its label, whether it is fixed (a corner tet) and its compactness (mean
/// squared distance of its vertices to its barycentre).
struct TetLabels {
    label: Vec<Label>,
    fixed: Vec<bool>,
    compact: Vec<f64>,
}

/// Step 6: circumcentre vote with the barycentre correction; corner tets outside.
fn vote_labels(del: &Delaunay, normals: &[DVec3], n_in: usize) -> TetLabels {
    let nt = del.tets.len();
    let mut out = TetLabels {
        label: vec![Label::Free; nt],
        fixed: vec![false; nt],
        compact: vec![0.0f64; nt],
    };
    for t in 0..nt {
        let tv = del.tets[t];
        let p = del.tet_points(t);
        let bary = (p[0] + p[1] + p[2] + p[3]) * 0.25;
        out.compact[t] = p.iter().map(|&q| q.distance_squared(bary)).sum::<f64>() * 0.25;
        if tv.iter().any(|&v| v as usize >= n_in) {
            out.label[t] = Label::Outside;
            out.fixed[t] = true;
            continue;
        }
        let cc = circumcentre(p).unwrap_or(bary);
        let votes = (0..4)
            .filter(|&k| (p[k] - cc).dot(normals[tv[k] as usize]) > 0.0)
            .count();
        let m: f64 = (0..4)
            .map(|k| (bary - p[k]).dot(normals[tv[k] as usize]))
            .sum::<f64>()
            * 0.25;
        out.label[t] = match votes {
            4 if !(m > 0.0) => Label::Inside,
            0 if !(m < 0.0) => Label::Outside,
            _ => Label::Free,
        };
    }
    out
}

/// Step 7: a vertex with no incident `want` tet gets its most compact incident tet set
/// to `want`, when that tet is compact enough (`limit`). Outside seeding never undoes an
/// inside label; corner tets stay outside.
fn seed_labels(labels: &mut TetLabels, inc: &VertexTets, n_in: usize, want: Label, limit: f64) {
    let TetLabels {
        label,
        fixed,
        compact,
    } = labels;
    for v in 0..n_in {
        let star = inc.star(v);
        if star.is_empty() || star.iter().any(|&t| label[t as usize] == want) {
            continue;
        }
        let best = star
            .iter()
            .copied()
            .filter(|&t| {
                !fixed[t as usize]
                    && !(want == Label::Outside && label[t as usize] == Label::Inside)
            })
            .min_by(|&a, &b| compact[a as usize].total_cmp(&compact[b as usize]));
        if let Some(t) = best {
            if compact[t as usize] < limit {
                label[t as usize] = want;
            }
        }
    }
}

/// Step 8: the min-cut over the free tets (arc b→a with the cost of a's face record);
/// returns per tet whether it is inside, and the number of free tets. Records the costs
/// stage (the evaluation of the costs the graph needs and its construction) and the
/// max-flow stage in `stats`.
fn min_cut(
    del: &Delaunay,
    costs: &FaceCosts,
    label: &[Label],
    stats: &mut ExtractStats,
) -> (Vec<bool>, usize) {
    let t1 = Instant::now();
    let c1 = thread_cpu_ns();
    let nt = del.tets.len();
    let mut node = vec![u32::MAX; nt];
    let mut free = 0usize;
    for t in 0..nt {
        if label[t] == Label::Free {
            node[t] = free as u32;
            free += 1;
        }
    }
    let mut g = MaxFlow::new(free);
    for a in 0..nt {
        for i in 0..4 {
            let b = del.neighbors[a][i];
            if b == NONE {
                continue;
            }
            let b = b as usize;
            match (label[b], label[a]) {
                // one edge per face, both directions' capacities at once
                (Label::Free, Label::Free) if a < b => {
                    let (w_a, w_b) = costs.pair(a, i);
                    g.add_edge(node[b] as usize, node[a] as usize, w_a, w_b)
                }
                (Label::Inside, Label::Free) => {
                    g.add_terminal(node[a] as usize, costs.get(a, i), 0.0)
                }
                (Label::Free, Label::Outside) => {
                    g.add_terminal(node[b] as usize, 0.0, costs.get(a, i))
                }
                _ => {}
            }
        }
    }
    stats.ms_costs = ms(t1);
    stats.cpu_ms_stages[1] = cpu_since(c1);
    let t3 = Instant::now();
    let c3 = thread_cpu_ns();
    stats.cut_cost = g.solve();
    let inside: Vec<bool> = (0..nt)
        .map(|t| match label[t] {
            Label::Inside => true,
            Label::Outside => false,
            Label::Free => g.segment(node[t] as usize) == Segment::Source,
        })
        .collect();
    stats.ms_maxflow = ms(t3);
    stats.cpu_ms_stages[3] = cpu_since(c3);
    (inside, free)
}

/// Step 9: the faces of inside tets that face outside tets (or the hull), outward;
/// unused vertices dropped.
fn boundary_mesh(del: &Delaunay, pos: Vec<DVec3>, inside: &[bool]) -> Mesh {
    let mut mesh = Mesh::new(pos, Vec::new());
    for t in 0..del.tets.len() {
        if !inside[t] {
            continue;
        }
        for (i, f) in FACES_OUT.iter().enumerate() {
            let n = del.neighbors[t][i];
            if n == NONE || !inside[n as usize] {
                let tv = del.tets[t];
                mesh.triangles.push([tv[f[0]], tv[f[1]], tv[f[2]]]);
            }
        }
    }
    mesh.remove_unused_vertices();
    mesh
}

/// Face-connected components of the inside tets and of the outside tets, in one pass:
/// per tet its component id (numbered by their first tet), per component (boundary face
/// count, touches the hull or a corner tet, is inside). Union–find over the faces in tet
/// order: sequential reads, where a flood fill per side jumped around the whole
/// triangulation twice per shape.
fn components(
    del: &Delaunay,
    inside: &[bool],
    fixed: &[bool],
) -> (Vec<u32>, Vec<(usize, bool, bool)>) {
    use crate::geometry::union_find::find_root as find;
    let nt = del.tets.len();
    let mut parent: Vec<u32> = (0..nt as u32).collect();
    for t in 0..nt {
        for &n in &del.neighbors[t] {
            if n != NONE && (n as usize) < t && inside[n as usize] == inside[t] {
                let (a, b) = (find(&mut parent, t as u32), find(&mut parent, n));
                // the smaller index stays the root, so a root is its component's first tet
                parent[a.max(b) as usize] = a.min(b);
            }
        }
    }
    let mut comp = vec![u32::MAX; nt];
    let mut info: Vec<(usize, bool, bool)> = Vec::new();
    for t in 0..nt {
        let root = find(&mut parent, t as u32) as usize;
        if root == t {
            comp[t] = info.len() as u32;
            info.push((0, false, inside[t]));
        } else {
            comp[t] = comp[root];
        }
        let c = &mut info[comp[t] as usize];
        c.1 |= fixed[t];
        for &n in &del.neighbors[t] {
            if n == NONE {
                c.1 = true;
            } else if inside[n as usize] != inside[t] {
                c.0 += 1;
            }
        }
    }
    (comp, info)
}

/// Remove tiny spurious pieces: inside components with fewer than `min_faces` boundary
/// faces (and under 5 % of the largest) become outside, and enclosed outside bubbles
/// with fewer than `min_faces` faces become inside. Returns how many were changed.
fn drop_small_components(
    del: &Delaunay,
    inside: &mut [bool],
    fixed: &[bool],
    min_faces: usize,
) -> usize {
    let mut changed = 0;
    let (comp, info) = components(del, inside, fixed);
    let largest = info.iter().filter(|c| c.2).map(|c| c.0).max().unwrap_or(0);
    let drop: Vec<bool> = info
        .iter()
        .map(|&(f, _, is_inside)| is_inside && f < min_faces && f * 20 < largest)
        .collect();
    let dropped = drop.iter().filter(|&&d| d).count();
    changed += dropped;
    for t in 0..inside.len() {
        if inside[t] && drop[comp[t] as usize] {
            inside[t] = false;
        }
    }
    // a dropped piece merges with the outside around it: only then recount
    let (comp, info) = if dropped > 0 {
        components(del, inside, fixed)
    } else {
        (comp, info)
    };
    let fill: Vec<bool> = info
        .iter()
        .map(|&(f, exterior, is_inside)| !is_inside && !exterior && f < min_faces)
        .collect();
    changed += fill.iter().filter(|&&d| d).count();
    for t in 0..inside.len() {
        if !inside[t] && fill[comp[t] as usize] {
            inside[t] = true;
        }
    }
    changed
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Rng;

    #[test]
    fn union_find_components_match_a_flood_fill() {
        let mut rng = Rng::new(3);
        let pts: Vec<DVec3> = (0..300)
            .map(|_| DVec3::new(rng.f64(), rng.f64(), rng.f64()))
            .collect();
        let del = Delaunay::build(&pts, 1);
        let nt = del.tets.len();
        let mut multi = 0;
        for density in [0.2, 0.5, 0.8] {
            let inside: Vec<bool> = (0..nt).map(|_| rng.f64() < density).collect();
            let fixed: Vec<bool> = (0..nt).map(|_| rng.f64() < 0.01).collect();
            let (comp, info) = components(&del, &inside, &fixed);
            // flood fill from each unlabelled tet, in tet order, within its side
            let mut want = vec![u32::MAX; nt];
            let mut want_info = Vec::new();
            for s in 0..nt {
                if want[s] != u32::MAX {
                    continue;
                }
                let side = inside[s];
                let id = want_info.len() as u32;
                let (mut faces, mut exterior) = (0, false);
                let mut stack = vec![s];
                want[s] = id;
                while let Some(t) = stack.pop() {
                    exterior |= fixed[t];
                    for &n in &del.neighbors[t] {
                        if n == NONE {
                            exterior = true;
                        } else if inside[n as usize] != side {
                            faces += 1;
                        } else if want[n as usize] == u32::MAX {
                            want[n as usize] = id;
                            stack.push(n as usize);
                        }
                    }
                }
                want_info.push((faces, exterior, side));
            }
            assert_eq!(comp, want, "density {density}");
            assert_eq!(info, want_info, "density {density}");
            multi += (info.iter().filter(|c| c.2).count() > 1) as usize;
            multi += (info.iter().filter(|c| !c.2).count() > 1) as usize;
        }
        assert!(multi > 3, "random sets must split into several components");
    }
}
