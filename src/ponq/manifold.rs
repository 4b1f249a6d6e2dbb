//! (ours) Manifold repair of an extraction's inside set. The boundary of a union of tets
//! is closed but can be pinched: two inside tets meeting only at an edge (a singular
//! edge, used by 4+ boundary faces) or only at a vertex (a vertex whose boundary faces
//! form several fans). Around each singular edge or vertex we flip one whole run /
//! component of tets (fill an outside one or empty an inside one), choosing the flip
//! that adds the least cut cost, and repeat until the boundary is a 2-manifold. Each tet
//! flips at most once, so a singularity can run out of allowed flips (every run or
//! component around it already flipped, or a corner tet); whatever is left then goes to
//! a last resort that only empties tets, which always ends on a 2-manifold.
use super::predicates::delaunay::{Delaunay, FACES_OUT, NONE};
use super::tet_graph::{FaceCosts, VertexTets};
use serde::Serialize;

#[derive(Clone, Debug, Default, Serialize)]
pub struct RepairStats {
    pub singular_edges_fixed: usize,
    pub singular_vertices_fixed: usize,
    pub rounds: usize,
    /// Cut cost added by the flips (can be negative: a flip can also lower it).
    pub extra_cost: f64,
    /// Tets emptied by the last-resort monotone pass (0 unless the cost-driven flips ran
    /// out: a singularity all of whose flips were disallowed, or the rounds used up).
    pub fallback_removals: usize,
}

const MAX_ROUNDS: usize = 50;

struct Repair<'a> {
    del: &'a Delaunay,
    inc: &'a VertexTets,
    cost: &'a FaceCosts<'a>,
    fixed: &'a [bool],
    /// Tets flipped once never flip again, so the repair terminates (at most one flip per
    /// tet) instead of cycling between fills and empties.
    frozen: Vec<bool>,
    mark: Vec<u32>,
    epoch: u32,
    /// Tets flipped since the last `take_flipped_elements`.
    flipped: Vec<u32>,
}

impl<'a> Repair<'a> {
    /// Change of the cut cost (arc b→a of weight cost[a][i] cut when b inside, a outside)
    /// if every tet of `set` (all with the same label) flips.
    fn flip_delta(&mut self, set: &[u32], inside: &[bool]) -> f64 {
        self.epoch += 1;
        for &t in set {
            self.mark[t as usize] = self.epoch;
        }
        let mut delta = 0.0;
        for &x in set {
            let x = x as usize;
            let xin = inside[x];
            for i in 0..4 {
                let y = self.del.neighbors[x][i];
                if y == NONE || self.mark[y as usize] == self.epoch {
                    continue;
                }
                let y = y as usize;
                let yin = inside[y];
                let back = self.del.neighbors[y]
                    .iter()
                    .position(|&n| n as usize == x)
                    .unwrap();
                let cut = |xin: bool| {
                    if yin && !xin {
                        self.cost.get(x, i)
                    } else if xin && !yin {
                        self.cost.get(y, back)
                    } else {
                        0.0
                    }
                };
                delta += cut(!xin) - cut(xin);
            }
        }
        delta
    }

    fn can_flip(&self, set: &[u32], inside: &[bool]) -> bool {
        // outside → inside is forbidden for corner tets (the output must not reach the hull)
        set.iter()
            .all(|&t| !self.frozen[t as usize] && (inside[t as usize] || !self.fixed[t as usize]))
    }

    /// The edges (with a tet on each) and the vertices of the tets flipped since the last
    /// call, each once: the only places where singularities can have appeared or gone.
    fn take_flipped_elements(&mut self) -> (Vec<(u64, u32)>, Vec<u32>) {
        let mut edges: Vec<(u64, u32)> = Vec::new();
        let mut verts: Vec<u32> = Vec::new();
        for t in std::mem::take(&mut self.flipped) {
            let tv = self.del.tets[t as usize];
            verts.extend_from_slice(&tv);
            for a in 0..4 {
                for b in a + 1..4 {
                    let (x, y) = (tv[a].min(tv[b]), tv[a].max(tv[b]));
                    edges.push(((x as u64) << 32 | y as u64, t));
                }
            }
        }
        edges.sort_unstable_by_key(|e| e.0);
        edges.dedup_by_key(|e| e.0);
        verts.sort_unstable();
        verts.dedup();
        (edges, verts)
    }

    /// Tets around edge (u, v) in cyclic order, starting from `t0`.
    fn edge_ring(&self, u: u32, v: u32, t0: u32) -> Vec<u32> {
        let mut ring = Vec::new();
        let mut prev = NONE;
        let mut cur = t0;
        loop {
            ring.push(cur);
            let tv = self.del.tets[cur as usize];
            let others: Vec<usize> = (0..4).filter(|&k| tv[k] != u && tv[k] != v).collect();
            let (c1, c2) = (
                self.del.neighbors[cur as usize][others[0]],
                self.del.neighbors[cur as usize][others[1]],
            );
            let next = if c1 != prev { c1 } else { c2 };
            if next == NONE || next == t0 || ring.len() > 100_000 {
                return ring;
            }
            prev = cur;
            cur = next;
        }
    }

    /// Apply the cheapest allowed flip among `groups`; returns whether one was applied
    /// (false: every group has a frozen or a corner tet to fill).
    fn apply_cheapest(
        &mut self,
        groups: &[Vec<u32>],
        inside: &mut [bool],
        stats: &mut RepairStats,
    ) -> bool {
        let mut best: Option<(f64, usize)> = None;
        for (gi, g) in groups.iter().enumerate() {
            if !self.can_flip(g, inside) {
                continue;
            }
            let d = self.flip_delta(g, inside);
            if best.is_none_or(|(bd, _)| d < bd) {
                best = Some((d, gi));
            }
        }
        let Some((d, gi)) = best else { return false };
        for &t in &groups[gi] {
            inside[t as usize] = !inside[t as usize];
            self.frozen[t as usize] = true;
            self.flipped.push(t);
        }
        stats.extra_cost += d;
        true
    }

    /// Runs of equal labels around a ring (cyclic); None when the edge is not singular
    /// (fewer than two inside runs).
    fn singular_edge_runs(ring: &[u32], inside: &[bool]) -> Option<Vec<Vec<u32>>> {
        let n = ring.len();
        let lab = |k: usize| inside[ring[k % n] as usize];
        let start = (0..n).find(|&k| lab(k) != lab(k + n - 1))?;
        let mut runs: Vec<Vec<u32>> = Vec::new();
        for k in start..start + n {
            if k == start || lab(k) != lab(k - 1) {
                runs.push(Vec::new());
            }
            runs.last_mut().unwrap().push(ring[k % n]);
        }
        let inside_runs = runs.iter().filter(|r| inside[r[0] as usize]).count();
        (inside_runs >= 2).then_some(runs)
    }

    /// Components (through faces containing v) of the inside and the outside tets of v's
    /// star; None when v is regular (at most one of each).
    fn singular_vertex_components(&self, v: u32, inside: &[bool]) -> Option<Vec<Vec<u32>>> {
        let star = self.inc.star(v as usize);
        let mut comp = vec![usize::MAX; star.len()];
        let mut groups: Vec<Vec<u32>> = Vec::new();
        let mut stack = Vec::new();
        for s in 0..star.len() {
            if comp[s] != usize::MAX {
                continue;
            }
            let id = groups.len();
            groups.push(Vec::new());
            comp[s] = id;
            stack.push(s);
            while let Some(a) = stack.pop() {
                let t = star[a] as usize;
                groups[id].push(t as u32);
                for (k, &n) in self.del.neighbors[t].iter().enumerate() {
                    if self.del.tets[t][k] == v || n == NONE || inside[n as usize] != inside[t] {
                        continue;
                    }
                    if let Some(b) = star.iter().position(|&x| x == n) {
                        if comp[b] == usize::MAX {
                            comp[b] = id;
                            stack.push(b);
                        }
                    }
                }
            }
        }
        let ins = groups.iter().filter(|g| inside[g[0] as usize]).count();
        let outs = groups.len() - ins;
        (ins >= 1 && outs >= 1 && (ins > 1 || outs > 1)).then_some(groups)
    }
}

/// The boundary of the inside set: its singular edges (used by more than two boundary
/// faces; with one inside tet on each) and its vertices whose faces form several fans.
/// One pass over each vertex's boundary faces finds both: the faces' far edges form the
/// vertex's link, whose components are the fans, and a link vertex w seen by more than
/// two faces is a singular edge (v, w). (A global sort of all boundary edges was most of
/// the repair stage.)
fn singularities(del: &Delaunay, inside: &[bool]) -> (Vec<(u64, u32)>, Vec<u32>) {
    let mut faces: Vec<([u32; 3], u32)> = Vec::new();
    for t in 0..del.tets.len() {
        if !inside[t] {
            continue;
        }
        for i in 0..4 {
            let n = del.neighbors[t][i];
            if n != NONE && inside[n as usize] {
                continue;
            }
            let tv = del.tets[t];
            faces.push((FACES_OUT[i].map(|k| tv[k]), t as u32));
        }
    }
    // vertex → boundary faces (CSR)
    let nv = del.points.len();
    let mut start = vec![0u32; nv + 1];
    for (f, _) in &faces {
        for &v in f {
            start[v as usize + 1] += 1;
        }
    }
    for v in 0..nv {
        start[v + 1] += start[v];
    }
    // per vertex, its faces' far edges (the link) with the face's tet, stored in place so
    // that each vertex's pass reads one contiguous run
    let mut fill = start.clone();
    let mut link_of = vec![[0u32; 3]; faces.len() * 3];
    for (f, t) in &faces {
        for k in 0..3 {
            let v = f[k] as usize;
            link_of[fill[v] as usize] = [f[(k + 1) % 3], f[(k + 2) % 3], *t];
            fill[v] += 1;
        }
    }
    let mut edges = Vec::new();
    let mut verts = Vec::new();
    // per link vertex: id, union-find parent, faces seen, a tet of one of them
    let (mut ids, mut par, mut seen, mut tet) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    use crate::geometry::union_find::find_root as find;
    for v in 0..nv as u32 {
        let star = &link_of[start[v as usize] as usize..start[v as usize + 1] as usize];
        if star.is_empty() {
            continue;
        }
        ids.clear();
        par.clear();
        seen.clear();
        tet.clear();
        for &[w0, w1, t] in star {
            let mut link = [0u32; 2];
            for (slot, w) in [w0, w1].into_iter().enumerate() {
                let id = match ids.iter().position(|&y| y == w) {
                    Some(p) => p,
                    None => {
                        ids.push(w);
                        par.push(par.len() as u32);
                        seen.push(0u32);
                        tet.push(t);
                        ids.len() - 1
                    }
                };
                seen[id] += 1;
                link[slot] = id as u32;
            }
            let (ra, rb) = (find(&mut par, link[0]), find(&mut par, link[1]));
            par[ra as usize] = rb;
        }
        for (id, &w) in ids.iter().enumerate() {
            if seen[id] > 2 && v < w {
                edges.push(((v as u64) << 32 | w as u64, tet[id]));
            }
        }
        let fans = (0..par.len() as u32)
            .filter(|&x| find(&mut par, x) == x)
            .count();
        if fans > 1 {
            verts.push(v);
        }
    }
    edges.sort_unstable_by_key(|e| e.0);
    (edges, verts)
}

/// Make the boundary of `inside` 2-manifold (see the module doc). `fixed` tets (those
/// touching the domain corners) never become inside.
pub fn repair_manifold(
    del: &Delaunay,
    inc: &VertexTets,
    cost: &FaceCosts,
    fixed: &[bool],
    inside: &mut [bool],
) -> RepairStats {
    let mut stats = RepairStats::default();
    let mut r = Repair {
        del,
        inc,
        cost,
        fixed,
        frozen: vec![false; del.tets.len()],
        mark: vec![0; del.tets.len()],
        epoch: 0,
        flipped: Vec::new(),
    };
    // Round 1 scans the whole boundary. A flip changes the singularity of an edge or a
    // vertex only if one of its tets flipped, so later rounds recheck just the edges and
    // vertices of the tets flipped since (a full rescan per round dominated the stage).
    let (mut dirty_edges, mut dirty_verts) = singularities(del, inside);
    // A singular edge or vertex none of whose flips is allowed stays singular (and leaves
    // the dirty lists) until the last resort below fixes it.
    let mut stuck = false;
    let mut converged = false;
    for round in 0..MAX_ROUNDS {
        stats.rounds = round + 1;
        let mut changed = false;
        for (key, t0) in std::mem::take(&mut dirty_edges) {
            let (u, v) = ((key >> 32) as u32, key as u32);
            // an earlier flip may have changed this edge's tets: recheck from a tet on it
            let ring = r.edge_ring(u, v, t0);
            if let Some(runs) = Repair::singular_edge_runs(&ring, inside) {
                if r.apply_cheapest(&runs, inside, &mut stats) {
                    stats.singular_edges_fixed += 1;
                    changed = true;
                } else {
                    stuck = true;
                }
            }
        }
        if !changed {
            for v in std::mem::take(&mut dirty_verts) {
                if let Some(groups) = r.singular_vertex_components(v, inside) {
                    if r.apply_cheapest(&groups, inside, &mut stats) {
                        stats.singular_vertices_fixed += 1;
                        changed = true;
                    } else {
                        stuck = true;
                    }
                }
            }
        }
        if !changed {
            converged = true;
            break;
        }
        // vertices not yet tried this round stay dirty; add those of the flipped tets
        let (edges, verts) = r.take_flipped_elements();
        dirty_edges = edges;
        dirty_verts.extend(verts);
        dirty_verts.sort_unstable();
        dirty_verts.dedup();
    }
    // Every flip put its edges and vertices back on the dirty lists, and the last round
    // rechecked all of them: unless one was stuck or the rounds ran out, nothing is left.
    if converged && !stuck {
        return stats;
    }
    // last resort: empty every inside tet around what is still singular (the edges, then
    // the vertices once no edge is left); the inside set only shrinks, and a singular edge
    // or vertex always has an inside tet to empty, so this ends, and only when the full
    // rescan finds no singularity
    loop {
        let (singular, verts) = singularities(del, inside);
        let mut removed = 0;
        for &(key, t0) in &singular {
            let ring = r.edge_ring((key >> 32) as u32, key as u32, t0);
            for t in ring {
                if inside[t as usize] {
                    inside[t as usize] = false;
                    removed += 1;
                }
            }
        }
        if singular.is_empty() {
            let empty_star = |v: u32, inside: &mut [bool]| {
                let star = inc.star(v as usize);
                let n = star.iter().filter(|&&t| inside[t as usize]).count();
                for &t in star {
                    inside[t as usize] = false;
                }
                n
            };
            for &v in &verts {
                // an earlier vertex's star may have covered this one's pinch
                if r.singular_vertex_components(v, inside).is_some() {
                    removed += empty_star(v, inside);
                }
            }
            // the fan count is what the mesh check tests: it has the last word
            if let (0, Some(&v)) = (removed, verts.first()) {
                removed += empty_star(v, inside);
            }
        }
        stats.fallback_removals += removed;
        if removed == 0 {
            return stats;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{repair_manifold, singularities};
    use crate::geometry::Rng;
    use crate::ponq::check::non_manifold_vertices;
    use crate::ponq::predicates::delaunay::{Delaunay, FACES_OUT, NONE};
    use crate::ponq::qem::{sym3_outer, Quadric4};
    use crate::ponq::tet_graph::{FaceCosts, VertexTets};
    use glam::DVec3;

    /// The definition, directly: every boundary edge counted over a sorted list, and the
    /// mesh check's fan test on the boundary faces.
    fn reference(del: &Delaunay, inside: &[bool]) -> (Vec<u64>, Vec<u32>) {
        let mut edges = Vec::new();
        let mut faces = Vec::new();
        for t in 0..del.tets.len() {
            for i in 0..4 {
                let n = del.neighbors[t][i];
                if inside[t] && (n == NONE || !inside[n as usize]) {
                    let f = FACES_OUT[i].map(|k| del.tets[t][k]);
                    for (a, b) in [(f[0], f[1]), (f[1], f[2]), (f[0], f[2])] {
                        edges.push((a.min(b) as u64) << 32 | a.max(b) as u64);
                    }
                    faces.push(f);
                }
            }
        }
        edges.sort_unstable();
        let mut singular: Vec<u64> = edges
            .chunk_by(|a, b| a == b)
            .filter(|run| run.len() > 2)
            .map(|run| run[0])
            .collect();
        singular.dedup();
        (singular, non_manifold_vertices(del.points.len(), &faces))
    }

    #[test]
    fn one_pass_singularities_match_the_definition() {
        let mut rng = Rng::new(11);
        let pts: Vec<DVec3> = (0..400)
            .map(|_| DVec3::new(rng.f64(), rng.f64(), rng.f64()))
            .collect();
        let del = Delaunay::build(&pts, 1);
        let (mut total_edges, mut total_verts) = (0, 0);
        for density in [0.1, 0.3, 0.5, 0.8] {
            for _ in 0..5 {
                let inside: Vec<bool> = (0..del.tets.len()).map(|_| rng.f64() < density).collect();
                let (edges, verts) = singularities(&del, &inside);
                let (want_edges, want_verts) = reference(&del, &inside);
                let keys: Vec<u64> = edges.iter().map(|e| e.0).collect();
                assert_eq!(keys, want_edges, "density {density}");
                assert_eq!(verts, want_verts, "density {density}");
                for &(key, t) in &edges {
                    let (u, v) = ((key >> 32) as u32, key as u32);
                    assert!(inside[t as usize] && del.tets[t as usize].contains(&u));
                    assert!(del.tets[t as usize].contains(&v));
                }
                total_edges += keys.len();
                total_verts += verts.len();
            }
        }
        // random sets are full of singularities: the comparison is not vacuous
        assert!(
            total_edges > 100 && total_verts > 100,
            "{total_edges} {total_verts}"
        );
    }

    /// Random inside sets are far more pinched than a min-cut's: the cost-driven flips
    /// run out around some singularities (every run or component there already flipped
    /// once, or a corner tet), and whatever is left must still end 2-manifold.
    #[test]
    fn repair_leaves_no_singularity_even_when_the_flips_run_out() {
        let mut rng = Rng::new(5);
        let mut pts: Vec<DVec3> = (0..300)
            .map(|_| {
                DVec3::new(
                    rng.range(-1.0, 1.0),
                    rng.range(-1.0, 1.0),
                    rng.range(-1.0, 1.0),
                )
            })
            .collect();
        let n_in = pts.len();
        for i in 0..8 {
            let c = |bit: usize| if i & bit != 0 { 1.05 } else { -1.05 };
            pts.push(DVec3::new(c(4), c(2), c(1)));
        }
        let normals: Vec<DVec3> = (0..pts.len())
            .map(|_| DVec3::new(rng.normal(), rng.normal(), rng.normal()).normalize())
            .collect();
        let quad: Vec<Quadric4> = (0..pts.len())
            .map(|i| Quadric4::from_a_and_vertex(&sym3_outer(normals[i]), pts[i]))
            .collect();
        let del = Delaunay::build(&pts, 1);
        let inc = VertexTets::new(&del.tets, pts.len());
        let costs = FaceCosts::new(&del, &pts, &normals, &quad, 16.0 * 16.0);
        let fixed: Vec<bool> = del
            .tets
            .iter()
            .map(|t| t.iter().any(|&v| v as usize >= n_in))
            .collect();
        let (mut fallbacks, mut fixes) = (0, 0);
        for density in [0.2, 0.4, 0.6, 0.8] {
            for _ in 0..5 {
                let mut inside: Vec<bool> =
                    fixed.iter().map(|&f| !f && rng.f64() < density).collect();
                let stats = repair_manifold(&del, &inc, &costs, &fixed, &mut inside);
                let (edges, verts) = singularities(&del, &inside);
                assert!(
                    edges.is_empty() && verts.is_empty(),
                    "density {density}: {} singular edges, vertices {verts:?} left; {stats:?}",
                    edges.len()
                );
                assert!(inside.iter().zip(&fixed).all(|(&i, &f)| !(i && f)));
                fallbacks += (stats.fallback_removals > 0) as usize;
                fixes += stats.singular_edges_fixed + stats.singular_vertices_fixed;
            }
        }
        // both the cost-driven flips and the last resort were exercised
        assert!(fixes > 100 && fallbacks > 0, "{fixes} {fallbacks}");
    }
}
