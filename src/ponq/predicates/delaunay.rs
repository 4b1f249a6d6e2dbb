//! Incremental 3D Delaunay tetrahedralization (Bowyer–Watson) with exact predicates.
//!
//! - Points are inserted in a BRIO order (random rounds of doubling size, each round
//!   sorted along a Hilbert curve), located by a visibility walk from the last created
//!   tet.
//! - Each insertion reuses its cavity's slots for the new tets, and glues their faces
//!   through a dense table indexed by the boundary vertices' local ids (a hash table
//!   for the rare boundaries with more than 64 vertices).
//! - The convex hull is closed by "ghost" tets that share the point at infinity
//!   ([`GHOST`]), so points outside the current hull need no special case.
//! - Degeneracies: a tet is in conflict with a point only when the point lies strictly
//!   inside its circumsphere. That rule alone gives a valid Delaunay tetrahedralization
//!   for cospherical input (grid corners), because the new point then always lies
//!   strictly on the inner side of every cavity face, so no flat tet is ever created.
//!   Exact duplicates are detected and mapped to the first copy. A point coplanar with a
//!   hull face conflicts with its ghost tet only when it lies strictly inside the face's
//!   circumcircle (tested through the finite neighbour's circumsphere).
//! - All finite tets are positively oriented: `orient(v0, v1, v2, v3) > 0`.
use super::{collinear, in_sphere, orient, orient_diffs};
use crate::geometry::Rng;
use glam::DVec3;

/// The vertex at infinity shared by the ghost tets (only inside the builder).
pub const GHOST: u32 = u32::MAX;
/// "No neighbour" across a hull face, in the finished triangulation.
pub const NONE: u32 = u32::MAX;

/// Face opposite vertex i of a positively oriented tet, wound so that its right-hand
/// normal points out of the tet.
pub const FACES_OUT: [[usize; 3]; 4] = [[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]];

#[derive(Clone, Debug, Default)]
pub struct Delaunay {
    /// The input points, unchanged (duplicates included, but used by no tet).
    pub points: Vec<DVec3>,
    /// Finite tets, positively oriented.
    pub tets: Vec<[u32; 4]>,
    /// `neighbors[t][i]`: the tet across the face opposite `tets[t][i]`, or [`NONE`] on
    /// the hull.
    pub neighbors: Vec<[u32; 4]>,
    /// For each input point, the index of the point that represents it in the tets
    /// (itself, or the first exact duplicate inserted).
    pub representative: Vec<u32>,
}

impl Delaunay {
    /// Tetrahedralize `points` (any count; fewer than 4 affinely independent points give
    /// no tets). Non-finite points are not allowed (the caller validates).
    pub fn build(points: &[DVec3], seed: u64) -> Delaunay {
        Self::build_with_table(points, seed, TABLE_SIDE).0
    }

    /// [`Delaunay::build`] with a given dense gluing table size (tests force the hashed
    /// path with a small one), and the number of insertions that took the hashed path.
    fn build_with_table(points: &[DVec3], seed: u64, table_side: usize) -> (Delaunay, usize) {
        let order = brio_order(points, seed);
        // the builder works on a copy in insertion order, so that points inserted one
        // after the other (close in space) are close in memory too
        let mut sorted: Vec<Pt> = Vec::with_capacity(points.len());
        advise_huge_pages(&sorted);
        sorted.extend(order.iter().map(|&i| Pt {
            p: points[i as usize],
            local: NO_LOCAL,
        }));
        let mut b = Builder::new(sorted, table_side);
        let Some(start) = b.initial_simplex() else {
            let d = Delaunay {
                points: points.to_vec(),
                tets: Vec::new(),
                neighbors: Vec::new(),
                representative: (0..points.len() as u32).collect(),
            };
            return (d, 0);
        };
        for i in 0..points.len() as u32 {
            if !start.contains(&i) {
                b.insert(i);
            }
        }
        let hashed = b.hashed_insertions;
        let mut d = b.finish();
        for t in d.tets.iter_mut() {
            *t = t.map(|v| order[v as usize]);
        }
        let mut representative = vec![0u32; points.len()];
        for (k, &rep) in d.representative.iter().enumerate() {
            representative[order[k] as usize] = order[rep as usize];
        }
        d.representative = representative;
        d.points = points.to_vec();
        (d, hashed)
    }

    /// Vertex positions of tet `t`.
    pub fn tet_points(&self, t: usize) -> [DVec3; 4] {
        self.tets[t].map(|v| self.points[v as usize])
    }
}

/// BRIO (Amenta, Choi, Rote): each point joins a random round (the last about half the
/// points, the one before a quarter, …, the first at most ~1000), and each round is sorted
/// along a Hilbert curve so consecutive points are close and walks stay short.
pub fn brio_order(points: &[DVec3], seed: u64) -> Vec<u32> {
    let n = points.len();
    if n == 0 {
        return Vec::new();
    }
    let (lo, hi) = points
        .iter()
        .fold((points[0], points[0]), |(l, h), &p| (l.min(p), h.max(p)));
    let scale = (hi - lo).max_element();
    let scale = if scale > 0.0 { scale } else { 1.0 };
    // rounds 0..=last; a point lands in round last − j with probability 2^-(j+1) (the
    // trailing zeros of a random word), the first round taking the remainder
    let mut last = 0;
    while (n >> last) > 1000 {
        last += 1;
    }
    let mut rng = Rng::new(seed);
    let round: Vec<u8> = (0..n)
        .map(|_| (last - (rng.next_u64().trailing_zeros() as usize).min(last)) as u8)
        .collect();
    let mut start = vec![0usize; last + 2];
    for &r in &round {
        start[r as usize + 1] += 1;
    }
    for r in 0..=last {
        start[r + 1] += start[r];
    }
    let ends = start.clone();
    // keys computed in input order (sequential reads) and dealt to the rounds with the
    // indices (a few sequential streams: no random swaps), so the sorts below never
    // chase an index into the points
    let mut keyed: Vec<(u64, u32)> = vec![(0, 0); n];
    const LANES: usize = 8;
    for (c, chunk) in points.chunks(LANES).enumerate() {
        let mut x = [[0u32; LANES]; 3];
        for (l, &p) in chunk.iter().enumerate() {
            let u = ((p - lo) / scale).clamp(DVec3::ZERO, DVec3::ONE);
            x[0][l] = quantize(u.x);
            x[1][l] = quantize(u.y);
            x[2][l] = quantize(u.z);
        }
        let keys = hilbert_lanes(x);
        for l in 0..chunk.len() {
            let i = c * LANES + l;
            let slot = &mut start[round[i] as usize];
            keyed[*slot] = (keys[l], i as u32);
            *slot += 1;
        }
    }
    for w in ends.windows(2) {
        // stable: equal keys (one Hilbert cell) keep their input order
        keyed[w[0]..w[1]].sort_by_key(|e| e.0);
    }
    keyed.into_iter().map(|e| e.1).collect()
}

/// Index of p ∈ [0,1]^3 along a 3D Hilbert curve (21 bits per axis). Unlike Morton's,
/// consecutive Hilbert cells always touch, so the walk between consecutive points stays
/// short.
#[cfg(test)]
fn hilbert(p: DVec3) -> u64 {
    hilbert_lanes::<1>([[quantize(p.x)], [quantize(p.y)], [quantize(p.z)]])[0]
}

const HILBERT_BITS: u32 = 21;

/// x ∈ [0, 1] to the Hilbert grid's cell coordinate.
#[inline]
fn quantize(x: f64) -> u32 {
    let top = (1u32 << HILBERT_BITS) - 1;
    ((x * top as f64) as u32).min(top)
}

/// Hilbert indices of L cells at once (`x[axis][lane]`): Skilling's transpose form
/// ("Programming the Hilbert curve", 2004): undo the excess rotations/reflections,
/// Gray-encode, then interleave the bits. The steps are branch-free bit operations, the
/// same for every lane, so the compiler runs the lanes in SIMD registers (a lone key
/// is a chain of ~200 dependent operations).
#[inline]
fn hilbert_lanes<const L: usize>(mut x: [[u32; L]; 3]) -> [u64; L] {
    let top = 1u32 << (HILBERT_BITS - 1);
    let mut bit = top;
    while bit > 1 {
        let low = bit - 1;
        for i in 0..3 {
            for l in 0..L {
                let set = 0u32.wrapping_sub((x[i][l] & bit != 0) as u32);
                x[0][l] ^= low & set;
                let t = (x[0][l] ^ x[i][l]) & low & !set;
                x[0][l] ^= t;
                x[i][l] ^= t;
            }
        }
        bit >>= 1;
    }
    let mut key = [0u64; L];
    for l in 0..L {
        x[1][l] ^= x[0][l];
        x[2][l] ^= x[1][l];
        let mut t = 0;
        let mut bit = top;
        while bit > 1 {
            t ^= (bit - 1) & 0u32.wrapping_sub((x[2][l] & bit != 0) as u32);
            bit >>= 1;
        }
        // interleave: bit b of x[0] goes to bit 3b + 2, of x[1] to 3b + 1, of x[2] to 3b
        key[l] = spread3(x[0][l] ^ t) << 2 | spread3(x[1][l] ^ t) << 1 | spread3(x[2][l] ^ t);
    }
    key
}

/// The 21 low bits of v moved to every third bit (bit b to bit 3b).
fn spread3(v: u32) -> u64 {
    let mut x = (v & 0x1f_ffff) as u64;
    x = (x | x << 32) & 0x001f_0000_0000_ffff;
    x = (x | x << 16) & 0x001f_0000_ff00_00ff;
    x = (x | x << 8) & 0x100f_00f0_0f00_f00f;
    x = (x | x << 4) & 0x10c3_0c30_c30c_30c3;
    x = (x | x << 2) & 0x1249_2492_4924_9249;
    x
}

#[cfg(test)]
mod tests {
    use super::{hilbert, spread3, Delaunay};
    use crate::geometry::Rng;
    use glam::DVec3;

    /// The hashed gluing (cavities with more boundary vertices than the dense table
    /// holds) must give exactly the dense table's triangulation.
    fn same_with_tables(points: &[DVec3], small: usize, large: usize) -> (usize, usize) {
        let (a, ha) = Delaunay::build_with_table(points, 3, small);
        let (b, hb) = Delaunay::build_with_table(points, 3, large);
        assert!(!a.tets.is_empty());
        assert_eq!(a.tets, b.tets);
        assert_eq!(a.neighbors, b.neighbors);
        assert_eq!(a.representative, b.representative);
        (ha, hb)
    }

    #[test]
    fn hashed_gluing_matches_dense_table() {
        let mut rng = Rng::new(11);
        let pts: Vec<DVec3> = (0..3000)
            .map(|_| DVec3::new(rng.f64(), rng.f64(), rng.f64()))
            .collect();
        // side 0: every insertion hashed; 8: a mix of both paths
        let (h0, h_dense) = same_with_tables(&pts, 0, 256);
        assert_eq!(h_dense, 0);
        assert!(h0 > 2900, "{h0}");
        let (h8, _) = same_with_tables(&pts, 8, 256);
        assert!(h8 > 0 && h8 < h0, "{h8}");
        let grid: Vec<DVec3> = (0..512)
            .map(|i| DVec3::new((i % 8) as f64, (i / 8 % 8) as f64, (i / 64) as f64))
            .collect();
        same_with_tables(&grid, 0, 256);
    }

    #[test]
    fn large_cospherical_cavity_takes_hashed_path() {
        // the 192 integer points with x² + y² + z² = 146 and one point strictly inside:
        // once it comes, every tet's circumsphere is that sphere, so its cavity is the
        // whole triangulation and the boundary holds every sphere point inserted so far
        let mut sphere = Vec::new();
        for x in -13i32..=13 {
            for y in -13i32..=13 {
                for z in -13i32..=13 {
                    if x * x + y * y + z * z == 146 {
                        sphere.push(DVec3::new(x as f64, y as f64, z as f64));
                    }
                }
            }
        }
        assert_eq!(sphere.len(), 192);
        // the inner point inserted last (the order depends on where it lies)
        let with = |c: DVec3| [vec![c], sphere.clone()].concat();
        let inner = (-6..=6)
            .flat_map(|x| (-6..=6).map(move |y| DVec3::new(x as f64, y as f64, 0.5)))
            .max_by_key(|&c| {
                let order = super::brio_order(&with(c), 3);
                order.iter().position(|&i| i == 0)
            })
            .unwrap();
        let pts = with(inner);
        let (h64, h256) = same_with_tables(&pts, super::TABLE_SIDE, 256);
        assert!(
            h64 > 0,
            "the inner point's cavity must overflow the dense table"
        );
        assert_eq!(h256, 0);
    }

    #[test]
    fn spread3_matches_bit_loop() {
        let mut v = 0x9e37_79b9u32;
        for _ in 0..1000 {
            v ^= v << 13;
            v ^= v >> 17;
            v ^= v << 5;
            let x = v & 0x1f_ffff;
            let want = (0..21).fold(0u64, |k, b| k | (((x >> b) & 1) as u64) << (3 * b));
            assert_eq!(spread3(v), want, "{x:#x}");
        }
    }
    #[test]
    fn hilbert_steps_between_neighbouring_cells() {
        // on an 8^3 lattice, sorting by the key must visit the cells so that each step
        // moves to a face-adjacent cell
        let n = 8;
        let cell = 1.0 / (1u64 << 21) as f64;
        let mut pts: Vec<(u64, [i32; 3])> = Vec::new();
        for i in 0..n {
            for j in 0..n {
                for k in 0..n {
                    // the lattice's cells are the 2^18-wide top-level blocks of the curve
                    let s = (1u64 << 18) as f64 * cell;
                    let p = DVec3::new(i as f64, j as f64, k as f64) * s + DVec3::splat(0.5 * s);
                    pts.push((hilbert(p), [i, j, k]));
                }
            }
        }
        pts.sort();
        for w in pts.windows(2) {
            let d: i32 = (0..3).map(|a| (w[0].1[a] - w[1].1[a]).abs()).sum();
            assert_eq!(d, 1, "{:?} -> {:?}", w[0].1, w[1].1);
        }
    }
}

/// One tet of the builder in 32 bytes (two per cache line): vertices, and neighbour
/// links `tet << 2 | face`, where `face` is the index of the shared face in the
/// neighbour, so that a gluing needs no search of the neighbour's record.
#[derive(Clone, Copy)]
#[repr(align(32))]
struct Tet {
    v: [u32; 4],
    n: [u32; 4],
}

/// Cavity-search marks: the tet was tested, and it is in conflict.
const VISITED: u8 = 1;
const CONFLICT: u8 = 2;

/// Local id of a vertex not on the current cavity boundary.
const NO_LOCAL: u32 = u32::MAX;
/// Cavity-boundary vertices the dense gluing table holds (64² links, 16 KiB); larger
/// boundaries (rare: cospherical input) take the hashed path.
const TABLE_SIDE: usize = 64;

/// `v[0]` of a tet slot on the free list.
const DEAD: u32 = u32::MAX - 1;

/// Hint the cache to load `slice[i]` (no effect where there is no prefetch instruction).
/// The cavity search is bound by cache misses on neighbour records and their marks:
/// asking for all neighbours of a tet at once overlaps those misses.
#[inline(always)]
fn prefetch<T>(slice: &[T], i: usize) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        // a prefetch never faults; the address is only computed, wrapping
        let ptr = slice.as_ptr().wrapping_add(i) as *const i8;
        unsafe { _mm_prefetch::<_MM_HINT_T0>(ptr) };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (slice, i);
}

/// Ask Linux for transparent huge pages on a vector's (untouched) capacity. The builder's
/// arrays are hundreds of MB read at scattered places, so with 4 KiB pages nearly every
/// neighbour access also misses the TLB. Only a hint: a failure changes nothing, and
/// systems with THP set to "always" or "never" ignore it.
fn advise_huge_pages<T>(v: &Vec<T>) {
    #[cfg(target_os = "linux")]
    {
        unsafe extern "C" {
            fn madvise(addr: *mut std::ffi::c_void, len: usize, advice: i32) -> i32;
        }
        const MADV_HUGEPAGE: i32 = 14;
        const PAGE: usize = 4096;
        let start = v.as_ptr() as usize;
        let end = start + v.capacity() * std::mem::size_of::<T>();
        let aligned = start.next_multiple_of(PAGE);
        if end > aligned + (2 << 20) {
            // SAFETY: the range lies inside the vector's own allocation, and
            // MADV_HUGEPAGE does not change its contents or mapping, only its page size
            unsafe {
                madvise(
                    aligned as *mut std::ffi::c_void,
                    end - aligned,
                    MADV_HUGEPAGE,
                )
            };
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = v;
}

#[inline]
fn link(t: u32, face: usize) -> u32 {
    t << 2 | face as u32
}

/// A point of the builder, padded to 32 bytes so that it never straddles two cache
/// lines; the padding holds the point's local id on the current cavity boundary
/// ([`NO_LOCAL`] when not on it), read when the point is hot in cache anyway.
#[derive(Clone, Copy)]
#[repr(C, align(32))]
struct Pt {
    p: DVec3,
    local: u32,
}

struct Builder {
    pts: Vec<Pt>,
    t: Vec<Tet>,
    /// Per tet slot: the cavity search's [`VISITED`] / [`CONFLICT`] bits, apart from the
    /// records (so they stay 32 bytes) and one byte each (so the array mostly stays in
    /// cache); zero again after each insertion.
    mark: Vec<u8>,
    free: Vec<u32>,
    last: u32,
    representative: Vec<u32>,
    walk_rng: u32,
    // scratch, reused between insertions
    cavity: Vec<u32>,
    /// Cavity boundary faces (as seen from inside) with the link to the outer tet and
    /// their vertices' local ids.
    boundary: Vec<([u32; 3], u32, [u8; 3])>,
    /// GHOST's local id on the current cavity boundary (the points' are in [`Pt`]).
    ghost_local: u32,
    /// The vertices given a local id during this insertion (reset after it).
    local_verts: Vec<u32>,
    /// More boundary vertices than `table_side`: glue through `pending_edges` instead.
    local_overflow: bool,
    table_side: usize,
    hashed_insertions: usize,
    /// `table_side`² links of new tet faces by the local ids of their directed edge.
    edge_table: Vec<u32>,
    new_tets: Vec<u32>,
    /// Open-addressing table: edge key, link of the new tet face waiting for its twin.
    pending_edges: Vec<(u64, u32)>,
}

impl Builder {
    fn new(pts: Vec<Pt>, table_side: usize) -> Self {
        // local ids are stored as u8
        let table_side = table_side.min(256);
        let cap = pts.len() * 7 + 16;
        let t = Vec::with_capacity(cap);
        let mark = Vec::with_capacity(cap);
        advise_huge_pages(&t);
        advise_huge_pages(&mark);
        Builder {
            representative: (0..pts.len() as u32).collect(),
            pts,
            t,
            mark,
            free: Vec::new(),
            last: 0,
            walk_rng: 0x9e37_79b9,
            cavity: Vec::new(),
            boundary: Vec::new(),
            ghost_local: NO_LOCAL,
            local_verts: Vec::new(),
            local_overflow: false,
            table_side,
            hashed_insertions: 0,
            edge_table: vec![NONE; table_side * table_side],
            new_tets: Vec::new(),
            pending_edges: Vec::new(),
        }
    }

    #[inline]
    fn p(&self, v: u32) -> DVec3 {
        self.pts[v as usize].p
    }

    /// The first four affinely independent points (in insertion order), as a positive
    /// tet with its four ghost tets; None when all points are coplanar.
    fn initial_simplex(&mut self) -> Option<[u32; 4]> {
        let mut order = 0..self.pts.len() as u32;
        let a = order.next()?;
        let pa = self.p(a);
        let b = order.clone().find(|&i| self.p(i) != pa)?;
        let pb = self.p(b);
        let c = order.clone().find(|&i| !collinear(pa, pb, self.p(i)))?;
        let pc = self.p(c);
        let d = order.find(|&i| orient(pa, pb, pc, self.p(i)) != 0.0)?;
        let tet = if orient(pa, pb, pc, self.p(d)) > 0.0 {
            [a, b, c, d]
        } else {
            [a, c, b, d]
        };
        let t0 = self.alloc(tet);
        let mut all = vec![t0];
        for f in FACES_OUT {
            // the ghost's finite face, seen from the ghost, is the reversed hull face
            let g = self.alloc([tet[f[0]], tet[f[1]], tet[f[2]], GHOST]);
            all.push(g);
        }
        // link the five tets by matching their faces' vertex sets
        let mut faces: Vec<([u32; 3], u32, u8)> = Vec::new();
        for &t in &all {
            for (i, f) in FACES_OUT.iter().enumerate() {
                let v = self.t[t as usize].v;
                let mut key = [v[f[0]], v[f[1]], v[f[2]]];
                key.sort_unstable();
                faces.push((key, t, i as u8));
            }
        }
        faces.sort_unstable();
        for pair in faces.chunks(2) {
            debug_assert_eq!(pair[0].0, pair[1].0);
            self.t[pair[0].1 as usize].n[pair[0].2 as usize] = link(pair[1].1, pair[1].2 as usize);
            self.t[pair[1].1 as usize].n[pair[1].2 as usize] = link(pair[0].1, pair[0].2 as usize);
        }
        self.last = t0;
        Some(tet)
    }

    fn alloc(&mut self, v: [u32; 4]) -> u32 {
        self.alloc_rec(Tet { v, n: [NONE; 4] })
    }

    #[inline(always)]
    fn alloc_rec(&mut self, rec: Tet) -> u32 {
        if let Some(t) = self.free.pop() {
            self.t[t as usize] = rec;
            t
        } else {
            // links keep the tet index in 30 bits
            assert!(self.t.len() < 1 << 30, "too many tets");
            self.t.push(rec);
            self.mark.push(0);
            (self.t.len() - 1) as u32
        }
    }

    #[inline]
    fn ghost_index(v: &[u32; 4]) -> Option<usize> {
        v.iter().position(|&x| x == GHOST)
    }

    #[inline(always)]
    fn finite_in_sphere(&self, t: u32, p: DVec3) -> bool {
        let v = self.t[t as usize].v;
        in_sphere(self.p(v[0]), self.p(v[1]), self.p(v[2]), self.p(v[3]), p) > 0.0
    }

    #[inline(always)]
    fn in_conflict(&self, t: u32, p: DVec3) -> bool {
        let v = self.t[t as usize].v;
        match Self::ghost_index(&v) {
            None => self.finite_in_sphere(t, p),
            Some(j) => {
                let f = FACES_OUT[j];
                let o = orient(self.p(v[f[0]]), self.p(v[f[1]]), self.p(v[f[2]]), p);
                if o < 0.0 {
                    true
                } else if o > 0.0 {
                    false
                } else {
                    self.finite_in_sphere(self.t[t as usize].n[j] >> 2, p)
                }
            }
        }
    }

    /// [`Builder::in_conflict`] for the neighbour across face i of a cavity tet (its
    /// points `cp`, its ghost vertex `cg`), through link `outer`. The shared face F, wound out of
    /// `rec`, followed by the neighbour's far vertex o is a positive ordering of the
    /// neighbour, an even permutation of its own: the same insphere determinant with
    /// one point load instead of four. When o is GHOST, F is a hull face seen from
    /// inside: p conflicts when beyond F, or on its plane and inside the circumsphere
    /// of the finite tet on F, which is `rec` itself, in conflict.
    #[inline(always)]
    fn neighbour_in_conflict(
        &self,
        cp: &[DVec3; 4],
        cg: Option<usize>,
        i: usize,
        outer: u32,
        p: DVec3,
    ) -> bool {
        let n = outer >> 2;
        if cg.is_some_and(|g| g != i) {
            // F holds GHOST: n is a ghost tet too
            return self.in_conflict(n, p);
        }
        let o = self.t[n as usize].v[(outer & 3) as usize];
        let f = FACES_OUT[i];
        match self.pts.get(o as usize) {
            Some(q) => in_sphere(cp[f[0]], cp[f[1]], cp[f[2]], q.p, p) > 0.0,
            None => orient(cp[f[0]], cp[f[1]], cp[f[2]], p) >= 0.0,
        }
    }

    /// A tet containing p (closed), or a ghost tet whose hull face p sees strictly.
    fn locate(&mut self, p: DVec3) -> u32 {
        let mut t = self.last;
        if let Some(j) = Self::ghost_index(&self.t[t as usize].v) {
            t = self.t[t as usize].n[j] >> 2;
        }
        let limit = 4 * self.t.len() + 64;
        // the face of t the walk came through: p lies behind it, no need to test it
        let mut from = 4;
        'walk: for _ in 0..limit {
            let v = self.t[t as usize].v;
            // a varying first face breaks the (theoretical) cycles of a fixed order
            self.walk_rng ^= self.walk_rng << 13;
            self.walk_rng ^= self.walk_rng >> 17;
            self.walk_rng ^= self.walk_rng << 5;
            let off = (self.walk_rng >> 7) as usize;
            // (arrays written out: `map` closures are not always inlined here)
            let q = [self.p(v[0]), self.p(v[1]), self.p(v[2]), self.p(v[3])];
            let dq = [q[0] - p, q[1] - p, q[2] - p, q[3] - p];
            for r in 0..4 {
                let i = (r + off) & 3;
                if i == from {
                    continue;
                }
                let f = FACES_OUT[i];
                let o = orient_diffs(dq[f[0]], dq[f[1]], dq[f[2]], [q[f[0]], q[f[1]], q[f[2]], p]);
                if o > 0.0 {
                    let l = self.t[t as usize].n[i];
                    let n = l >> 2;
                    if Self::ghost_index(&self.t[n as usize].v).is_some() {
                        return n;
                    }
                    t = n;
                    from = (l & 3) as usize;
                    continue 'walk;
                }
            }
            return t;
        }
        // never expected on a Delaunay triangulation; an exhaustive search is the fallback
        (0..self.t.len() as u32)
            .find(|&t| self.t[t as usize].v[0] != DEAD && self.in_conflict(t, p))
            .expect("a point always conflicts with some tet")
    }

    fn insert(&mut self, pi: u32) {
        let p = self.p(pi);
        let t = self.locate(p);
        let v = self.t[t as usize].v;
        if let Some(&dup) = v.iter().find(|&&x| x != GHOST && self.p(x) == p) {
            self.representative[pi as usize] = self.representative[dup as usize];
            return;
        }
        self.cavity.clear();
        self.boundary.clear();
        self.mark[t as usize] = VISITED | CONFLICT;
        for l in self.t[t as usize].n {
            prefetch(&self.t, (l >> 2) as usize);
            prefetch(&self.mark, (l >> 2) as usize);
        }
        self.cavity.push(t);
        // breadth-first over the cavity list itself: a tet found in conflict is expanded
        // only after the ones before it, which leaves time for its neighbours' prefetches
        let mut next = 0;
        while next < self.cavity.len() {
            let c = self.cavity[next];
            next += 1;
            let rec = self.t[c as usize];
            // c's points, loaded once for the tests of its four neighbours
            let cg = Self::ghost_index(&rec.v);
            let ld = |x: u32| self.pts.get(x as usize).map_or(DVec3::ZERO, |q| q.p);
            let cp = [ld(rec.v[0]), ld(rec.v[1]), ld(rec.v[2]), ld(rec.v[3])];
            for i in 0..4 {
                let outer = rec.n[i];
                let n = outer >> 2;
                let m = self.mark[n as usize];
                let inside = if m != 0 {
                    m & CONFLICT != 0
                } else {
                    let k = self.neighbour_in_conflict(&cp, cg, i, outer, p);
                    self.mark[n as usize] = if k { VISITED | CONFLICT } else { VISITED };
                    if k {
                        self.cavity.push(n);
                        // n's neighbours are tested next: start their loads now
                        for l in self.t[n as usize].n {
                            prefetch(&self.t, (l >> 2) as usize);
                            prefetch(&self.mark, (l >> 2) as usize);
                        }
                    }
                    k
                };
                if !inside {
                    let f = FACES_OUT[i];
                    let face = [rec.v[f[0]], rec.v[f[1]], rec.v[f[2]]];
                    let ids = [
                        self.local_id(face[0]),
                        self.local_id(face[1]),
                        self.local_id(face[2]),
                    ];
                    self.boundary.push((face, outer, ids));
                }
            }
        }
        for k in 0..self.cavity.len() {
            self.mark[self.cavity[k] as usize] = 0;
        }
        if self.local_overflow {
            self.hashed_insertions += 1;
            self.glue_hashed(pi);
        } else {
            self.glue_dense(pi);
        }
        for &v in &self.local_verts {
            match self.pts.get_mut(v as usize) {
                Some(pt) => pt.local = NO_LOCAL,
                None => self.ghost_local = NO_LOCAL,
            }
        }
        self.local_verts.clear();
        self.local_overflow = false;
    }

    /// The local id of cavity-boundary vertex `v` (GHOST included), assigned on first
    /// sight; sets `local_overflow` once more than `table_side` vertices were seen.
    #[inline]
    fn local_id(&mut self, v: u32) -> u8 {
        let id = match self.pts.get(v as usize) {
            Some(pt) => pt.local,
            None => self.ghost_local,
        };
        if id != NO_LOCAL {
            return id as u8;
        }
        let next = self.local_verts.len();
        if next >= self.table_side {
            self.local_overflow = true;
            return 0;
        }
        match self.pts.get_mut(v as usize) {
            Some(pt) => pt.local = next as u32,
            None => self.ghost_local = next as u32,
        }
        self.local_verts.push(v);
        next as u8
    }

    /// Create the new tets on the boundary faces; their faces through p pair up by the
    /// boundary edge they hold: each directed boundary edge x→y occurs in exactly one
    /// boundary face (the boundary is a closed oriented surface), its twin y→x in the
    /// neighbour's. A dense table indexed by the edge's local vertex ids holds the link
    /// of each directed edge's face; every entry read was written in this insertion, so
    /// the table is never cleared.
    fn glue_dense(&mut self, pi: u32) {
        let side = self.table_side;
        for k in 0..self.boundary.len() {
            let (_, _, [l0, l1, l2]) = self.boundary[k];
            let nt = self.boundary_tet(k, pi);
            // faces through p: opposite vertex 0 holds f1→f2, 1 f0→f1, 2 f2→f0
            let (l0, l1, l2) = (l0 as usize, l1 as usize, l2 as usize);
            self.edge_table[l1 * side + l2] = link(nt, 0);
            self.edge_table[l0 * side + l1] = link(nt, 1);
            self.edge_table[l2 * side + l0] = link(nt, 2);
            self.new_tets.push(nt);
        }
        for k in 0..self.boundary.len() {
            let (_, _, [l0, l1, l2]) = self.boundary[k];
            let (l0, l1, l2) = (l0 as usize, l1 as usize, l2 as usize);
            let nt = self.new_tets[k] as usize;
            self.t[nt].n[0] = self.edge_table[l2 * side + l1];
            self.t[nt].n[1] = self.edge_table[l1 * side + l0];
            self.t[nt].n[2] = self.edge_table[l0 * side + l2];
        }
        self.finish_insert();
    }

    /// The new tet on cavity boundary face `k` with apex `pi`, glued to the tet outside
    /// that face (whose cavity mark is cleared); its faces through `pi` are the caller's.
    #[inline]
    fn boundary_tet(&mut self, k: usize, pi: u32) -> u32 {
        let ([f0, f1, f2], outer, _) = self.boundary[k];
        let nt = self.alloc_new(
            k,
            Tet {
                v: [f0, f2, f1, pi],
                n: [NONE, NONE, NONE, outer],
            },
        );
        self.t[(outer >> 2) as usize].n[(outer & 3) as usize] = link(nt, 3);
        self.mark[(outer >> 2) as usize] = 0;
        nt
    }

    /// The same gluing for cavities with more boundary vertices than the dense table
    /// holds: an open-addressing table keyed by the undirected edge.
    fn glue_hashed(&mut self, pi: u32) {
        let slots = (self.boundary.len() * 4).next_power_of_two().max(16);
        self.pending_edges.clear();
        self.pending_edges.resize(slots, (u64::MAX, 0));
        let mask = slots - 1;
        for k in 0..self.boundary.len() {
            let ([f0, f1, f2], _, _) = self.boundary[k];
            let nt = self.boundary_tet(k, pi);
            for (i, (x, y)) in [(f1, f2), (f0, f1), (f0, f2)].into_iter().enumerate() {
                let key = if x < y {
                    (x as u64) << 32 | y as u64
                } else {
                    (y as u64) << 32 | x as u64
                };
                let mut h = (key.wrapping_mul(0x9e37_79b9_7f4a_7c15) >> 40) as usize & mask;
                loop {
                    let (k2, other) = self.pending_edges[h];
                    if k2 == u64::MAX {
                        self.pending_edges[h] = (key, link(nt, i));
                        break;
                    }
                    if k2 == key {
                        // each edge is shared by exactly two new tets: the slot is done
                        // (marked with a key no edge has, so probing continues past it)
                        self.pending_edges[h].0 = u64::MAX - 1;
                        self.t[nt as usize].n[i] = other;
                        self.t[(other >> 2) as usize].n[(other & 3) as usize] = link(nt, i);
                        break;
                    }
                    h = (h + 1) & mask;
                }
            }
            self.new_tets.push(nt);
        }
        self.finish_insert();
    }

    /// The slot for the k-th new tet: the cavity's own slots first (their records are
    /// hot in cache), then the free list, then fresh ones. Always inlined: through a
    /// call the record went by the stack, written in 4-byte and reloaded in 16-byte
    /// pieces, a store-forwarding stall per new tet (5 % of the build).
    #[inline(always)]
    fn alloc_new(&mut self, k: usize, rec: Tet) -> u32 {
        if let Some(&t) = self.cavity.get(k) {
            self.t[t as usize] = rec;
            t
        } else {
            self.alloc_rec(rec)
        }
    }

    /// Cavity slots left unused go to the free list; the walk starts next time from the
    /// last new tet.
    fn finish_insert(&mut self) {
        for k in self.boundary.len()..self.cavity.len() {
            let c = self.cavity[k];
            self.t[c as usize].v[0] = DEAD;
            self.free.push(c);
        }
        if let Some(&nt) = self.new_tets.last() {
            self.last = nt;
        }
        self.new_tets.clear();
    }

    fn finish(self) -> Delaunay {
        // Number the finite tets by their last-inserted vertex (a counting sort): the
        // insertion order follows a Hilbert curve, so tets close in space get close
        // indices and every later pass over tets and their neighbours (costs, labels,
        // max-flow, repair) stays in cache; the slot order of the builder is scattered.
        let finite = |rec: &Tet| rec.v[0] != DEAD && Self::ghost_index(&rec.v).is_none();
        let key = |rec: &Tet| *rec.v.iter().max().unwrap() as usize;
        let mut start = vec![0u32; self.pts.len() + 1];
        for rec in self.t.iter().filter(|r| finite(r)) {
            start[key(rec) + 1] += 1;
        }
        for k in 0..self.pts.len() {
            start[k + 1] += start[k];
        }
        let count = start[self.pts.len()] as usize;
        // the new numbering, and its inverse: the outputs are then written in order
        // (a scattered write per tet costs more than a scattered, prefetched read)
        let mut new_id = vec![NONE; self.t.len()];
        let mut slot_of = vec![0u32; count];
        for (t, rec) in self.t.iter().enumerate() {
            if finite(rec) {
                let slot = &mut start[key(rec)];
                new_id[t] = *slot;
                slot_of[*slot as usize] = t as u32;
                *slot += 1;
            }
        }
        let mut tets = Vec::with_capacity(count);
        let mut neighbors = Vec::with_capacity(count);
        // two-stage prefetch: the record AHEAD tets on, and the new ids of the neighbours
        // of the one half as far (its record has arrived by then)
        const AHEAD: usize = 32;
        for (k, &t) in slot_of.iter().enumerate() {
            if let Some(&ahead) = slot_of.get(k + AHEAD) {
                prefetch(&self.t, ahead as usize);
            }
            if let Some(&half) = slot_of.get(k + AHEAD / 2) {
                for l in self.t[half as usize].n {
                    prefetch(&new_id, (l >> 2) as usize);
                }
            }
            let rec = &self.t[t as usize];
            tets.push(rec.v);
            neighbors.push(rec.n.map(|n| new_id[(n >> 2) as usize]));
        }
        Delaunay {
            // the caller puts back the points in input order
            points: Vec::new(),
            tets,
            neighbors,
            representative: self.representative,
        }
    }
}
