//! Mesh checks every extraction output must pass (docs/representation.md, "The checks"): closed, edge and
//! vertex manifold, self-intersection free (AABB tree + exact triangle–triangle tests
//! that let faces sharing a vertex or an edge touch only there), orientation, genus.
use super::predicates::orient;
use crate::geometry::union_find::find_root as find;
use crate::geometry::Mesh;
use glam::DVec3;
use serde::Serialize;

#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ComponentInfo {
    pub faces: usize,
    pub vertices: usize,
    pub euler_characteristic: i64,
    /// (2 − χ) / 2 for a closed component; None when the component has boundary edges.
    pub genus: Option<i64>,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct MeshCheck {
    pub vertices: usize,
    pub faces: usize,
    /// Every edge used by exactly two faces, in opposite directions.
    pub closed: bool,
    /// Edges used by one face only.
    pub boundary_edges: usize,
    /// Edges used by two faces in the same direction (inconsistent winding).
    pub misoriented_edges: usize,
    /// Edges used by more than two faces.
    pub non_manifold_edges: usize,
    pub edge_manifold: bool,
    /// Vertices whose faces form more than one fan.
    pub non_manifold_vertices: usize,
    pub vertex_manifold: bool,
    pub self_intersecting: bool,
    pub intersecting_pairs: usize,
    /// Faces with collinear (or repeated) vertices; skipped by the intersection test.
    pub degenerate_faces: usize,
    pub signed_volume: f64,
    /// Positive signed volume (outward-oriented).
    pub outward: bool,
    pub components: usize,
    pub euler_characteristic: i64,
    pub per_component: Vec<ComponentInfo>,
}

impl MeshCheck {
    /// Closed, manifold, self-intersection free and outward: what every extraction
    /// output guarantees.
    pub fn is_valid_solid(&self) -> bool {
        self.closed
            && self.edge_manifold
            && self.vertex_manifold
            && !self.self_intersecting
            && self.outward
            && self.degenerate_faces == 0
    }
}

/// Vertices whose faces form more than one fan (the link edges of the vertex, one per
/// incident face, form more than one connected graph).
pub fn non_manifold_vertices(nv: usize, triangles: &[[u32; 3]]) -> Vec<u32> {
    let mut start = vec![0u32; nv + 1];
    for t in triangles {
        for &v in t {
            start[v as usize + 1] += 1;
        }
    }
    for v in 0..nv {
        start[v + 1] += start[v];
    }
    let mut fill = start.clone();
    let mut vf = vec![0u32; triangles.len() * 3];
    for (fi, t) in triangles.iter().enumerate() {
        for &v in t {
            vf[fill[v as usize] as usize] = fi as u32;
            fill[v as usize] += 1;
        }
    }
    let mut out = Vec::new();
    let mut ids: Vec<u32> = Vec::new();
    let mut par: Vec<u32> = Vec::new();
    for v in 0..nv {
        let faces = &vf[start[v] as usize..start[v + 1] as usize];
        if faces.is_empty() {
            continue;
        }
        ids.clear();
        par.clear();
        let id_of =
            |x: u32, ids: &mut Vec<u32>, par: &mut Vec<u32>| match ids.iter().position(|&y| y == x)
            {
                Some(p) => p as u32,
                None => {
                    ids.push(x);
                    par.push(par.len() as u32);
                    (ids.len() - 1) as u32
                }
            };
        for &f in faces {
            let t = triangles[f as usize];
            let k = match t.iter().position(|&x| x == v as u32) {
                Some(k) => k,
                None => continue,
            };
            let (o1, o2) = (t[(k + 1) % 3], t[(k + 2) % 3]);
            if o1 == v as u32 || o2 == v as u32 {
                continue; // degenerate face repeating v
            }
            let a = id_of(o1, &mut ids, &mut par);
            let b = id_of(o2, &mut ids, &mut par);
            let (ra, rb) = (find(&mut par, a), find(&mut par, b));
            par[ra as usize] = rb;
        }
        let roots = (0..par.len() as u32)
            .filter(|&x| find(&mut par, x) == x)
            .count();
        if roots > 1 {
            out.push(v as u32);
        }
    }
    out
}

/// Run every check. Indices must be in range (see `Mesh::validate`).
pub fn check_mesh(mesh: &Mesh) -> MeshCheck {
    let nv = mesh.positions.len();
    let nf = mesh.triangles.len();
    let mut out = MeshCheck {
        vertices: nv,
        faces: nf,
        ..Default::default()
    };

    let (pairs, degenerate) = beside_topology(mesh, &mut out);
    out.intersecting_pairs = pairs;
    out.degenerate_faces = degenerate;
    out.self_intersecting = pairs > 0;
    out
}

/// The pair search (most of the time) on a thread beside the topology checks.
#[cfg(not(target_arch = "wasm32"))]
fn beside_topology(mesh: &Mesh, out: &mut MeshCheck) -> (usize, usize) {
    std::thread::scope(|scope| {
        let intersections = scope.spawn(|| self_intersections(mesh));
        topology(mesh, out);
        intersections
            .join()
            .unwrap_or_else(|e| std::panic::resume_unwind(e))
    })
}

/// wasm32 has no threads: one after the other (the same results).
#[cfg(target_arch = "wasm32")]
fn beside_topology(mesh: &Mesh, out: &mut MeshCheck) -> (usize, usize) {
    topology(mesh, out);
    self_intersections(mesh)
}

/// The edges of `triangles` ascending by (min, max) vertex, each with how many faces use
/// it and how many of them run it from min to max. A counting sort by the min vertex,
/// then the few edges of each vertex sorted by the max one.
fn edge_uses(nv: usize, triangles: &[[u32; 3]]) -> Vec<(u32, u32, u32, u32)> {
    let mut start = vec![0u32; nv + 1];
    for t in triangles {
        for k in 0..3 {
            start[t[k].min(t[(k + 1) % 3]) as usize + 1] += 1;
        }
    }
    for v in 0..nv {
        start[v + 1] += start[v];
    }
    let mut fill = start.clone();
    // (max vertex, forward?) of each half-edge, bucketed by its min vertex
    let mut half = vec![(0u32, false); triangles.len() * 3];
    for t in triangles {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            let slot = &mut fill[a.min(b) as usize];
            half[*slot as usize] = (a.max(b), a < b);
            *slot += 1;
        }
    }
    let mut edges = Vec::with_capacity(triangles.len() * 3 / 2 + 1);
    for v in 0..nv {
        let bucket = &mut half[start[v] as usize..start[v + 1] as usize];
        bucket.sort_unstable();
        let mut i = 0;
        while i < bucket.len() {
            let mut j = i;
            let mut forward = 0;
            while j < bucket.len() && bucket[j].0 == bucket[i].0 {
                forward += bucket[j].1 as u32;
                j += 1;
            }
            edges.push((v as u32, bucket[i].0, (j - i) as u32, forward));
            i = j;
        }
    }
    edges
}

/// The checks of [`check_mesh`] that depend on the triangles only (and the volume).
fn topology(mesh: &Mesh, out: &mut MeshCheck) {
    let nv = mesh.positions.len();
    let nf = mesh.triangles.len();
    let edges = edge_uses(nv, &mesh.triangles);
    let num_edges = edges.len();
    for &(_, _, uses, forward) in &edges {
        match uses {
            1 => out.boundary_edges += 1,
            2 if forward != 1 => out.misoriented_edges += 1,
            2 => {}
            _ => out.non_manifold_edges += 1,
        }
    }
    out.closed =
        out.boundary_edges == 0 && out.misoriented_edges == 0 && out.non_manifold_edges == 0;
    out.edge_manifold = out.non_manifold_edges == 0;

    out.non_manifold_vertices = non_manifold_vertices(nv, &mesh.triangles).len();
    out.vertex_manifold = out.non_manifold_vertices == 0 && out.edge_manifold;

    // components (vertex-connected) and Euler characteristic per component
    let mut parent: Vec<u32> = (0..nv as u32).collect();
    for t in &mesh.triangles {
        let r0 = find(&mut parent, t[0]);
        for &v in &t[1..] {
            let r = find(&mut parent, v);
            parent[r as usize] = r0;
        }
    }
    let mut comp_of_root = vec![u32::MAX; nv];
    let mut comps: Vec<(usize, usize, usize, usize)> = Vec::new(); // V, E, F, boundary edges
    let mut comp_of =
        |v: u32, parent: &mut Vec<u32>, comps: &mut Vec<(usize, usize, usize, usize)>| {
            let r = find(parent, v) as usize;
            if comp_of_root[r] == u32::MAX {
                comp_of_root[r] = comps.len() as u32;
                comps.push((0, 0, 0, 0));
            }
            comp_of_root[r] as usize
        };
    let mut used = vec![false; nv];
    for t in &mesh.triangles {
        let c = comp_of(t[0], &mut parent, &mut comps);
        comps[c].2 += 1;
        for &v in t {
            if !used[v as usize] {
                used[v as usize] = true;
                comps[c].0 += 1;
            }
        }
    }
    for &(min, _, uses, _) in &edges {
        let c = comp_of(min, &mut parent, &mut comps);
        comps[c].1 += 1;
        if uses != 2 {
            comps[c].3 += 1;
        }
    }
    out.components = comps.len();
    out.per_component = comps
        .iter()
        .map(|&(v, e, f, b)| {
            let chi = v as i64 - e as i64 + f as i64;
            ComponentInfo {
                faces: f,
                vertices: v,
                euler_characteristic: chi,
                genus: (b == 0).then_some((2 - chi) / 2),
            }
        })
        .collect();
    let used_vertices = used.iter().filter(|&&u| u).count();
    out.euler_characteristic = used_vertices as i64 - num_edges as i64 + nf as i64;

    out.signed_volume = mesh.signed_volume();
    out.outward = out.signed_volume > 0.0;
}

// ---------------------------------------------------------------------------------------
// exact triangle–triangle tests

fn sign(x: f64) -> i32 {
    (x > 0.0) as i32 - (x < 0.0) as i32
}

/// 2D orientation of three coplanar points, read through the exact 3D orientation with
/// a point `x` off their plane (any such point gives consistent signs).
fn o2(a: DVec3, b: DVec3, c: DVec3, x: DVec3) -> i32 {
    sign(orient(a, b, c, x))
}

fn on_segment_collinear(p: DVec3, a: DVec3, b: DVec3) -> bool {
    p.cmpge(a.min(b)).all() && p.cmple(a.max(b)).all()
}

fn seg_seg_coplanar(p: DVec3, q: DVec3, r: DVec3, s: DVec3, x: DVec3) -> bool {
    let d1 = o2(r, s, p, x);
    let d2 = o2(r, s, q, x);
    let d3 = o2(p, q, r, x);
    let d4 = o2(p, q, s, x);
    if d1 * d2 < 0 && d3 * d4 < 0 {
        return true;
    }
    (d1 == 0 && on_segment_collinear(p, r, s))
        || (d2 == 0 && on_segment_collinear(q, r, s))
        || (d3 == 0 && on_segment_collinear(r, p, q))
        || (d4 == 0 && on_segment_collinear(s, p, q))
}

fn point_in_tri_coplanar(p: DVec3, a: DVec3, b: DVec3, c: DVec3, x: DVec3) -> bool {
    let (s1, s2, s3) = (o2(a, b, p, x), o2(b, c, p, x), o2(c, a, p, x));
    (s1 >= 0 && s2 >= 0 && s3 >= 0) || (s1 <= 0 && s2 <= 0 && s3 <= 0)
}

/// A point off the plane of the non-degenerate triangle (a, b, c).
fn off_plane(a: DVec3, b: DVec3, c: DVec3) -> DVec3 {
    let n = (b - a).cross(c - a);
    let scale = (b - a).length() + (c - a).length();
    a + n.normalize_or_zero() * scale.max(1e-300)
}

/// Closed segment [p, q] against the closed non-degenerate triangle (a, b, c).
fn seg_tri(p: DVec3, q: DVec3, a: DVec3, b: DVec3, c: DVec3) -> bool {
    let (op, oq) = (sign(orient(a, b, c, p)), sign(orient(a, b, c, q)));
    if op == 0 && oq == 0 {
        let x = off_plane(a, b, c);
        return point_in_tri_coplanar(p, a, b, c, x)
            || point_in_tri_coplanar(q, a, b, c, x)
            || seg_seg_coplanar(p, q, a, b, x)
            || seg_seg_coplanar(p, q, b, c, x)
            || seg_seg_coplanar(p, q, c, a, x);
    }
    if op * oq > 0 {
        return false;
    }
    let (s1, s2, s3) = (
        sign(orient(p, q, a, b)),
        sign(orient(p, q, b, c)),
        sign(orient(p, q, c, a)),
    );
    (s1 >= 0 && s2 >= 0 && s3 >= 0) || (s1 <= 0 && s2 <= 0 && s3 <= 0)
}

/// Is the direction w − v inside the closed wedge at v spanned by a − v and b − v
/// (coplanar, the wedge of a non-degenerate triangle)?
fn in_wedge(v: DVec3, a: DVec3, b: DVec3, w: DVec3, x: DVec3) -> bool {
    let s = o2(v, a, b, x);
    o2(v, a, w, x) * s >= 0 && o2(v, w, b, x) * s >= 0
}

/// Do two non-degenerate triangles intersect anywhere but in the vertices they share
/// (given by index)? `ta`, `tb` are the vertex indices, `pa`, `pb` the positions.
pub fn triangles_intersect(ta: [u32; 3], pa: [DVec3; 3], tb: [u32; 3], pb: [DVec3; 3]) -> bool {
    // the shared corners (i in a, j in b), ascending in i: no allocation, this runs on
    // every box-overlapping pair of the self-intersection search
    let mut shared = [(0usize, 0usize); 3];
    let mut n = 0;
    for i in 0..3 {
        for j in 0..3 {
            if ta[i] == tb[j] && n < 3 {
                shared[n] = (i, j);
                n += 1;
            }
        }
    }
    match n {
        0 => {
            // b strictly on one side of a's plane (or a of b's) touches nothing of a:
            // the exact signs decide, so this only skips edge tests that would fail
            let side = |p: [DVec3; 3], q: [DVec3; 3]| {
                let s = q.map(|x| sign(orient(p[0], p[1], p[2], x)));
                (s[0] == s[1] && s[1] == s[2]) && s[0] != 0
            };
            if side(pa, pb) || side(pb, pa) {
                return false;
            }
            (0..3).any(|k| seg_tri(pa[k], pa[(k + 1) % 3], pb[0], pb[1], pb[2]))
                || (0..3).any(|k| seg_tri(pb[k], pb[(k + 1) % 3], pa[0], pa[1], pa[2]))
        }
        1 => {
            let (i, j) = shared[0];
            let v = pa[i];
            let (a, b) = (pa[(i + 1) % 3], pa[(i + 2) % 3]);
            let (c, d) = (pb[(j + 1) % 3], pb[(j + 2) % 3]);
            let (oc, od) = (sign(orient(v, a, b, c)), sign(orient(v, a, b, d)));
            if oc == 0 && od == 0 {
                let x = off_plane(v, a, b);
                in_wedge(v, a, b, c, x)
                    || in_wedge(v, a, b, d, x)
                    || in_wedge(v, c, d, a, x)
                    || in_wedge(v, c, d, b, x)
            } else if oc * od > 0 {
                // c, d strictly on one side of the plane of a: b meets it at v only
                false
            } else {
                seg_tri(a, b, v, c, d) || seg_tri(c, d, v, a, b)
            }
        }
        2 => {
            let (i0, _) = shared[0];
            let (i1, _) = shared[1];
            let ia = 3 - i0 - i1;
            let jb = (0..3)
                .find(|&j| tb[j] != ta[i0] && tb[j] != ta[i1])
                .unwrap();
            let (v, w, a, b) = (pa[i0], pa[i1], pa[ia], pb[jb]);
            if orient(v, w, a, b) != 0.0 {
                return false;
            }
            let x = off_plane(v, w, a);
            o2(v, w, a, x) * o2(v, w, b, x) > 0
        }
        _ => true,
    }
}

/// Whether a face's three corners are collinear (or repeated), exactly.
pub fn is_degenerate(p: [DVec3; 3]) -> bool {
    super::predicates::collinear(p[0], p[1], p[2])
}

struct Node {
    lo: DVec3,
    hi: DVec3,
    left: u32,
    right: u32,
    start: u32,
    end: u32,
}

/// Spread the low 21 bits of `x` to every third bit (the Morton interleave of one axis).
fn spread3(x: u64) -> u64 {
    let mut x = x & 0x1f_ffff;
    x = (x | x << 32) & 0x001f_0000_0000_ffff;
    x = (x | x << 16) & 0x001f_0000_ff00_00ff;
    x = (x | x << 8) & 0x100f_00f0_0f00_f00f;
    x = (x | x << 4) & 0x10c3_0c30_c30c_30c3;
    x = (x | x << 2) & 0x1249_2492_4924_9249;
    x
}

/// Sort `order` (face ids) along the Morton curve of their box centres (ties by id), so
/// that a contiguous range is a compact region: the tree is cut at the curve's highest
/// differing bit instead of a median search per node, and the faces of a leaf lie next
/// to each other in memory order.
fn morton_sort(lo_t: &[DVec3], hi_t: &[DVec3], order: &mut [u32]) -> Vec<u64> {
    let centre = |t: u32| lo_t[t as usize] + hi_t[t as usize];
    let (mut lo, mut hi) = (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY));
    for &t in order.iter() {
        lo = lo.min(centre(t));
        hi = hi.max(centre(t));
    }
    let scale = DVec3::splat((1u64 << 21) as f64 - 1.0) / (hi - lo).max(DVec3::splat(1e-300));
    let mut keyed: Vec<(u64, u32)> = order
        .iter()
        .map(|&t| {
            let q = ((centre(t) - lo) * scale).clamp(DVec3::ZERO, DVec3::splat(2097151.0));
            let code = spread3(q.x as u64) << 2 | spread3(q.y as u64) << 1 | spread3(q.z as u64);
            (code, t)
        })
        .collect();
    keyed.sort_unstable();
    for (o, &(_, t)) in order.iter_mut().zip(&keyed) {
        *o = t;
    }
    keyed.into_iter().map(|(c, _)| c).collect()
}

/// The subtree of `order[..]` (Morton-sorted, `codes` alike) in preorder: a node is split
/// where the highest bit that differs between its first and last code turns on (at the
/// middle when the codes are all equal); leaves hold at most 4 faces.
fn build(
    lo_t: &[DVec3],
    hi_t: &[DVec3],
    order: &[u32],
    codes: &[u64],
    base: u32,
    nodes: &mut Vec<Node>,
) -> u32 {
    let id = nodes.len() as u32;
    nodes.push(Node {
        lo: DVec3::ZERO,
        hi: DVec3::ZERO,
        left: u32::MAX,
        right: u32::MAX,
        start: base,
        end: base + order.len() as u32,
    });
    let (lo, hi) = if order.len() > 4 {
        let (first, last) = (codes[0], codes[codes.len() - 1]);
        let mid = if first == last {
            order.len() / 2
        } else {
            let bit = 63 - (first ^ last).leading_zeros();
            let prefix = last >> bit << bit;
            codes.partition_point(|&c| c < prefix)
        };
        let left = build(lo_t, hi_t, &order[..mid], &codes[..mid], base, nodes);
        let right = build(
            lo_t,
            hi_t,
            &order[mid..],
            &codes[mid..],
            base + mid as u32,
            nodes,
        );
        let (l, r) = (&nodes[left as usize], &nodes[right as usize]);
        let bounds = (l.lo.min(r.lo), l.hi.max(r.hi));
        nodes[id as usize].left = left;
        nodes[id as usize].right = right;
        bounds
    } else {
        order.iter().fold(
            (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY)),
            |(lo, hi), &t| (lo.min(lo_t[t as usize]), hi.max(hi_t[t as usize])),
        )
    };
    nodes[id as usize].lo = lo;
    nodes[id as usize].hi = hi;
    id
}

fn overlap(alo: DVec3, ahi: DVec3, blo: DVec3, bhi: DVec3) -> bool {
    alo.cmple(bhi).all() && blo.cmple(ahi).all()
}

/// An AABB tree over a set of faces (their boxes grown by `margin` on every side, so the
/// tree stays valid while vertices move by less than that).
pub struct FaceTree {
    lo: Vec<DVec3>,
    hi: Vec<DVec3>,
    nodes: Vec<Node>,
    order: Vec<u32>,
}

impl FaceTree {
    pub fn new(mesh: &Mesh, faces: Vec<u32>, margin: f64) -> FaceTree {
        let nf = mesh.triangles.len();
        let (mut lo, mut hi) = (Vec::with_capacity(nf), Vec::with_capacity(nf));
        for t in 0..nf {
            let p = mesh.triangle(t);
            lo.push(p[0].min(p[1]).min(p[2]) - DVec3::splat(margin));
            hi.push(p[0].max(p[1]).max(p[2]) + DVec3::splat(margin));
        }
        let mut nodes = Vec::new();
        let mut order = faces;
        if !order.is_empty() {
            let codes = morton_sort(&lo, &hi, &mut order);
            build(&lo, &hi, &order, &codes, 0, &mut nodes);
        }
        FaceTree {
            lo,
            hi,
            nodes,
            order,
        }
    }

    /// Every face of the tree whose (grown) box overlaps [lo, hi].
    pub fn query(&self, lo: DVec3, hi: DVec3, mut f: impl FnMut(u32)) {
        if self.nodes.is_empty() {
            return;
        }
        let mut stack = vec![0u32];
        while let Some(n) = stack.pop() {
            let node = &self.nodes[n as usize];
            if !overlap(node.lo, node.hi, lo, hi) {
                continue;
            }
            if node.left == u32::MAX {
                for &t in &self.order[node.start as usize..node.end as usize] {
                    if overlap(self.lo[t as usize], self.hi[t as usize], lo, hi) {
                        f(t);
                    }
                }
            } else {
                stack.push(node.left);
                stack.push(node.right);
            }
        }
    }
}

/// The degenerate faces (collinear or repeated corners), ascending.
pub fn degenerate_faces(mesh: &Mesh) -> Vec<u32> {
    (0..mesh.triangles.len() as u32)
        .filter(|&t| is_degenerate(mesh.triangle(t as usize)))
        .collect()
}

/// Number of intersecting face pairs (non-degenerate faces only) and of degenerate faces.
pub fn self_intersections(mesh: &Mesh) -> (usize, usize) {
    let (pairs, degenerate) = intersecting_face_pairs(mesh);
    (pairs.len(), degenerate.len())
}

/// The intersecting pairs of non-degenerate faces (a < b, in no particular order) and the
/// degenerate faces, which the pair test skips. Runs on every core (see
/// [`intersecting_face_pairs_on`]).
pub fn intersecting_face_pairs(mesh: &Mesh) -> (Vec<(u32, u32)>, Vec<u32>) {
    let threads = std::thread::available_parallelism().map_or(1, |t| t.get());
    intersecting_face_pairs_on(mesh, threads)
}

/// Node pairs the traversal is split into before `threads` > 1 workers take over.
const PAIR_TASKS: usize = 64;

/// [`intersecting_face_pairs`] on up to `threads` threads; the result (the order of the
/// pairs included) does not depend on the thread count. The tree-against-itself traversal
/// is a depth-first walk of node pairs on a stack, whose output is each stacked pair's own
/// walk, top first; a pair of interior nodes has no output of its own, so replacing it on
/// the stack by its children keeps the output. Pairs are split so until PAIR_TASKS are
/// stacked; then workers walk them (taking the next from a shared counter) and the
/// outputs are joined in stack order.
pub fn intersecting_face_pairs_on(mesh: &Mesh, threads: usize) -> (Vec<(u32, u32)>, Vec<u32>) {
    let nf = mesh.triangles.len();
    let mut keep = Vec::with_capacity(nf);
    let mut degenerate = Vec::new();
    for t in 0..nf {
        if is_degenerate(mesh.triangle(t)) {
            degenerate.push(t as u32);
        } else {
            keep.push(t as u32);
        }
    }
    let mut pairs = Vec::new();
    if keep.len() < 2 {
        return (pairs, degenerate);
    }
    let tree = FaceTree::new(mesh, keep, 0.0);
    let walk = PairWalk::new(mesh, &tree);
    let mut stack: Vec<(u32, u32)> = vec![(0, 0)];
    if threads <= 1 {
        walk.run(&mut stack, &mut pairs);
        return (pairs, degenerate);
    }
    loop {
        let mut split = Vec::with_capacity(3 * stack.len());
        let mut changed = false;
        for &task in &stack {
            match walk.step(task) {
                Step::Pruned => changed = true,
                Step::Leaves => split.push(task),
                Step::Split(children, k) => {
                    split.extend_from_slice(&children[..k]);
                    changed = true;
                }
            }
        }
        stack = split;
        if !changed || stack.len() >= PAIR_TASKS {
            break;
        }
    }
    let tasks: Vec<(u32, u32)> = stack.into_iter().rev().collect();
    let next = std::sync::atomic::AtomicUsize::new(0);
    let slots: Vec<std::sync::Mutex<Vec<(u32, u32)>>> = tasks
        .iter()
        .map(|_| std::sync::Mutex::new(Vec::new()))
        .collect();
    std::thread::scope(|s| {
        for _ in 0..threads.min(tasks.len()) {
            s.spawn(|| {
                let mut stack = Vec::new();
                loop {
                    let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(&task) = tasks.get(k) else { break };
                    let mut found = Vec::new();
                    stack.push(task);
                    walk.run(&mut stack, &mut found);
                    *slots[k].lock().unwrap_or_else(|e| e.into_inner()) = found;
                }
            });
        }
    });
    for slot in slots {
        pairs.extend(slot.into_inner().unwrap_or_else(|e| e.into_inner()));
    }
    (pairs, degenerate)
}

/// The tree-against-itself traversal of [`intersecting_face_pairs_on`].
struct PairWalk<'a> {
    tree: &'a FaceTree,
    /// The faces in the tree's leaf order (a leaf's faces are contiguous), with what the
    /// pair test reads, so the leaf loops read memory in order.
    faces: Vec<PackedFace>,
}

struct PackedFace {
    lo: DVec3,
    hi: DVec3,
    corners: [DVec3; 3],
    vertices: [u32; 3],
    id: u32,
}

/// What the traversal does with one node pair.
enum Step {
    /// The boxes do not overlap.
    Pruned,
    /// Two leaves (or a leaf with itself): test their faces.
    Leaves,
    /// Interior: these children go on the stack, in this order.
    Split([(u32, u32); 3], usize),
}

impl<'a> PairWalk<'a> {
    fn new(mesh: &Mesh, tree: &'a FaceTree) -> PairWalk<'a> {
        let faces = tree
            .order
            .iter()
            .map(|&t| PackedFace {
                lo: tree.lo[t as usize],
                hi: tree.hi[t as usize],
                corners: mesh.triangle(t as usize),
                vertices: mesh.triangles[t as usize],
                id: t,
            })
            .collect();
        PairWalk { tree, faces }
    }

    fn test(a: &PackedFace, b: &PackedFace, pairs: &mut Vec<(u32, u32)>) {
        if overlap(a.lo, a.hi, b.lo, b.hi)
            && triangles_intersect(a.vertices, a.corners, b.vertices, b.corners)
        {
            pairs.push((a.id.min(b.id), a.id.max(b.id)));
        }
    }

    fn step(&self, (a, b): (u32, u32)) -> Step {
        let nodes = &self.tree.nodes;
        let (na, nb) = (&nodes[a as usize], &nodes[b as usize]);
        if !overlap(na.lo, na.hi, nb.lo, nb.hi) {
            return Step::Pruned;
        }
        let (la, lb) = (na.left == u32::MAX, nb.left == u32::MAX);
        if a == b {
            if la {
                Step::Leaves
            } else {
                Step::Split(
                    [
                        (na.left, na.left),
                        (na.right, na.right),
                        (na.left, na.right),
                    ],
                    3,
                )
            }
        } else if la && lb {
            Step::Leaves
        } else if lb || (!la && na.end - na.start >= nb.end - nb.start) {
            Step::Split([(na.left, b), (na.right, b), (0, 0)], 2)
        } else {
            Step::Split([(a, nb.left), (a, nb.right), (0, 0)], 2)
        }
    }

    /// Walk the node pairs on `stack` depth-first until it is empty.
    fn run(&self, stack: &mut Vec<(u32, u32)>, pairs: &mut Vec<(u32, u32)>) {
        let nodes = &self.tree.nodes;
        while let Some((a, b)) = stack.pop() {
            match self.step((a, b)) {
                Step::Pruned => {}
                Step::Split(children, k) => stack.extend_from_slice(&children[..k]),
                Step::Leaves => {
                    let (na, nb) = (&nodes[a as usize], &nodes[b as usize]);
                    let sa = &self.faces[na.start as usize..na.end as usize];
                    if a == b {
                        for (i, x) in sa.iter().enumerate() {
                            for y in &sa[i + 1..] {
                                Self::test(x, y, pairs);
                            }
                        }
                    } else {
                        for x in sa {
                            for y in &self.faces[nb.start as usize..nb.end as usize] {
                                Self::test(x, y, pairs);
                            }
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tri(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> [DVec3; 3] {
        [DVec3::from(a), DVec3::from(b), DVec3::from(c)]
    }

    #[test]
    fn pairwise_cases() {
        let t1 = tri([0., 0., 0.], [1., 0., 0.], [0., 1., 0.]);
        // crossing, no shared vertex
        let t2 = tri([0.2, 0.2, -1.], [0.2, 0.2, 1.], [2., 2., 0.5]);
        assert!(triangles_intersect([0, 1, 2], t1, [3, 4, 5], t2));
        // separated
        let t3 = tri([0., 0., 1.], [1., 0., 1.], [0., 1., 1.]);
        assert!(!triangles_intersect([0, 1, 2], t1, [3, 4, 5], t3));
        // touching at a point without sharing it: an intersection
        let t4 = tri([1., 0., 0.], [2., 0., 1.], [2., 0., -1.]);
        assert!(triangles_intersect([0, 1, 2], t1, [3, 4, 5], t4));
        assert!(!triangles_intersect([0, 1, 2], t1, [1, 4, 5], t4));
        // shared edge, folded onto the same side (coplanar overlap) vs opposite sides
        let same = tri([0., 0., 0.], [1., 0., 0.], [0.5, 0.5, 0.]);
        assert!(triangles_intersect([0, 1, 2], t1, [0, 1, 9], same));
        let opp = tri([0., 0., 0.], [1., 0., 0.], [0.5, -0.5, 0.]);
        assert!(!triangles_intersect([0, 1, 2], t1, [0, 1, 9], opp));
        let bent = tri([0., 0., 0.], [1., 0., 0.], [0.5, 0.3, 0.4]);
        assert!(!triangles_intersect([0, 1, 2], t1, [0, 1, 9], bent));
        // shared vertex: coplanar overlapping wedge vs disjoint wedge
        let w1 = tri([0., 0., 0.], [1., 1., 0.], [0.2, 1., 0.]);
        assert!(triangles_intersect([0, 1, 2], t1, [0, 7, 8], w1));
        let w2 = tri([0., 0., 0.], [-1., -0.1, 0.], [-0.2, -1., 0.]);
        assert!(!triangles_intersect([0, 1, 2], t1, [0, 7, 8], w2));
        // shared vertex, non-coplanar, piercing vs fanning away
        let p1 = tri([0., 0., 0.], [0.3, 0.3, 1.], [0.3, 0.3, -1.]);
        assert!(triangles_intersect([0, 1, 2], t1, [0, 7, 8], p1));
        let p2 = tri([0., 0., 0.], [-0.3, -0.3, 1.], [-0.3, 0.1, 1.]);
        assert!(!triangles_intersect([0, 1, 2], t1, [0, 7, 8], p2));
    }

    /// The pair test without its early outs (every case decided by the edge/triangle
    /// tests), as the reference of the early outs.
    fn triangles_intersect_by_edges(
        ta: [u32; 3],
        pa: [DVec3; 3],
        tb: [u32; 3],
        pb: [DVec3; 3],
    ) -> bool {
        let shared: Vec<(usize, usize)> = (0..3)
            .flat_map(|i| (0..3).map(move |j| (i, j)))
            .filter(|&(i, j)| ta[i] == tb[j])
            .collect();
        match shared.len() {
            0 => {
                (0..3).any(|k| seg_tri(pa[k], pa[(k + 1) % 3], pb[0], pb[1], pb[2]))
                    || (0..3).any(|k| seg_tri(pb[k], pb[(k + 1) % 3], pa[0], pa[1], pa[2]))
            }
            1 => {
                let (i, j) = shared[0];
                let v = pa[i];
                let (a, b) = (pa[(i + 1) % 3], pa[(i + 2) % 3]);
                let (c, d) = (pb[(j + 1) % 3], pb[(j + 2) % 3]);
                if orient(v, a, b, c) == 0.0 && orient(v, a, b, d) == 0.0 {
                    let x = off_plane(v, a, b);
                    in_wedge(v, a, b, c, x)
                        || in_wedge(v, a, b, d, x)
                        || in_wedge(v, c, d, a, x)
                        || in_wedge(v, c, d, b, x)
                } else {
                    seg_tri(a, b, v, c, d) || seg_tri(c, d, v, a, b)
                }
            }
            _ => triangles_intersect(ta, pa, tb, pb),
        }
    }

    /// The early outs (one triangle strictly on one side of the other's plane, or the two
    /// far corners of a vertex-sharing pair on one side) agree with the edge tests on
    /// lattice triangles, where coplanar, touching and crossing cases are common.
    #[test]
    fn early_outs_agree_with_the_edge_tests() {
        let mut rng = crate::geometry::Rng::new(11);
        let mut point = || {
            DVec3::new(
                rng.below(4) as f64,
                rng.below(4) as f64,
                rng.below(3) as f64,
            )
        };
        let (mut hits, mut cases) = ([0usize; 2], [0usize; 2]);
        for k in 0..40_000 {
            let pa = [point(), point(), point()];
            let mut pb = [point(), point(), point()];
            let (ta, mut tb) = ([0u32, 1, 2], [3u32, 4, 5]);
            let shared = k % 2;
            if shared == 1 {
                let (i, j) = (k / 2 % 3, k / 6 % 3);
                tb[j] = ta[i];
                pb[j] = pa[i];
            }
            if is_degenerate(pa) || is_degenerate(pb) {
                continue;
            }
            let fast = triangles_intersect(ta, pa, tb, pb);
            assert_eq!(
                fast,
                triangles_intersect_by_edges(ta, pa, tb, pb),
                "{pa:?} {pb:?} {ta:?} {tb:?}"
            );
            cases[shared] += 1;
            hits[shared] += fast as usize;
        }
        // both answers are common in both kinds of pair
        for s in 0..2 {
            assert!(
                hits[s] > cases[s] / 10 && hits[s] < cases[s] * 9 / 10,
                "{hits:?} of {cases:?}"
            );
        }
    }

    /// The bucketed edge list is the sorted half-edge list grouped, on faces with
    /// repeated, boundary, non-manifold and misoriented edges.
    #[test]
    fn edge_uses_group_the_sorted_half_edges() {
        let mut rng = crate::geometry::Rng::new(3);
        let nv = 40;
        let triangles: Vec<[u32; 3]> = (0..300)
            .map(|_| [0; 3].map(|_| rng.below(nv) as u32))
            .collect();
        let mut half: Vec<(u32, u32, bool)> = triangles
            .iter()
            .flat_map(|t| (0..3).map(move |k| (t[k], t[(k + 1) % 3])))
            .map(|(a, b)| (a.min(b), a.max(b), a < b))
            .collect();
        half.sort_unstable();
        let mut want = Vec::new();
        for h in half.chunk_by(|x, y| (x.0, x.1) == (y.0, y.1)) {
            let forward = h.iter().filter(|e| e.2).count() as u32;
            want.push((h[0].0, h[0].1, h.len() as u32, forward));
        }
        assert_eq!(edge_uses(nv + 3, &triangles), want);
    }

    #[test]
    fn cube_is_valid_and_two_overlapping_cubes_intersect() {
        let cube = |o: DVec3| {
            let p: Vec<DVec3> = (0..8)
                .map(|i| o + DVec3::new((i >> 2 & 1) as f64, (i >> 1 & 1) as f64, (i & 1) as f64))
                .collect();
            let t = vec![
                [0, 1, 3],
                [0, 3, 2],
                [4, 6, 7],
                [4, 7, 5],
                [0, 4, 5],
                [0, 5, 1],
                [2, 3, 7],
                [2, 7, 6],
                [0, 2, 6],
                [0, 6, 4],
                [1, 5, 7],
                [1, 7, 3],
            ];
            Mesh::new(p, t)
        };
        let c = check_mesh(&cube(DVec3::ZERO));
        assert!(
            c.closed && c.edge_manifold && c.vertex_manifold && !c.self_intersecting,
            "{c:?}"
        );
        assert!((c.signed_volume - 1.0).abs() < 1e-12 && c.outward);
        assert_eq!(c.per_component[0].genus, Some(0));
        let mut two = cube(DVec3::ZERO);
        two.append(&cube(DVec3::splat(0.5)));
        let c2 = check_mesh(&two);
        assert!(
            c2.closed && c2.self_intersecting && c2.components == 2,
            "{c2:?}"
        );
        // two cubes sharing one corner vertex: closed but not vertex-manifold
        let mut touch = cube(DVec3::ZERO);
        let other = cube(DVec3::ONE);
        let off = touch.positions.len() as u32;
        touch.positions.extend_from_slice(&other.positions[1..]);
        touch.triangles.extend(
            other
                .triangles
                .iter()
                .map(|t| t.map(|v| if v == 0 { 7 } else { v - 1 + off })),
        );
        let c3 = check_mesh(&touch);
        assert!(
            c3.closed && c3.edge_manifold && !c3.vertex_manifold && c3.non_manifold_vertices == 1,
            "{c3:?}"
        );
        assert!(!c3.self_intersecting);
        // an open box (one face removed) and a flipped one
        let mut open = cube(DVec3::ZERO);
        open.triangles.truncate(10);
        assert!(!check_mesh(&open).closed);
        let mut flipped = cube(DVec3::ZERO);
        flipped.triangles.iter_mut().for_each(|t| t.swap(1, 2));
        let cf = check_mesh(&flipped);
        assert!(cf.closed && !cf.outward);
    }

    /// The parallel pair search gives the serial one's pairs, in the same order, at any
    /// thread count; and they are the pairs a brute-force test of every pair finds.
    #[test]
    fn pair_search_is_the_same_on_any_thread_count() {
        use crate::geometry::primitives::ellipsoid;
        let mut m = ellipsoid(DVec3::ZERO, DVec3::new(0.5, 0.4, 0.3), 10, 20);
        m.append(&ellipsoid(
            DVec3::new(0.3, 0.1, 0.0),
            DVec3::splat(0.35),
            9,
            18,
        ));
        m.append(&ellipsoid(
            DVec3::new(-0.2, 0.2, 0.1),
            DVec3::splat(0.25),
            8,
            16,
        ));
        let (serial, degenerate) = intersecting_face_pairs_on(&m, 1);
        assert!(
            serial.len() > 100 && degenerate.is_empty(),
            "{}",
            serial.len()
        );
        for threads in [2, 3, 8] {
            assert_eq!(
                intersecting_face_pairs_on(&m, threads),
                (serial.clone(), vec![])
            );
        }
        let nf = m.triangles.len();
        let mut brute = Vec::new();
        for a in 0..nf {
            for b in a + 1..nf {
                if triangles_intersect(m.triangles[a], m.triangle(a), m.triangles[b], m.triangle(b))
                {
                    brute.push((a as u32, b as u32));
                }
            }
        }
        let mut sorted = serial;
        sorted.sort_unstable();
        assert_eq!(sorted, brute);
    }
}
