//! Exact s-t max-flow / min-cut by Boykov–Kolmogorov (search trees grown from both
//! terminals, reused between augmentations, with the timestamp/distance heuristics of
//! their paper). The graph of a PoNQ extraction is a 3D mesh graph with most of its
//! terminal links near the surface, the case this algorithm was designed for.
use std::collections::VecDeque;

const NO_PARENT: u32 = u32::MAX;
const TERMINAL: u32 = u32::MAX - 1;
const ORPHAN: u32 = u32::MAX - 2;
const NO_ARC: u32 = u32::MAX;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Segment {
    Source,
    Sink,
}

pub struct MaxFlow {
    first: Vec<u32>,
    next: Vec<u32>,
    head: Vec<u32>,
    rcap: Vec<f64>,
    /// Residual terminal capacity: > 0 from the source, < 0 to the sink.
    tr_cap: Vec<f64>,
    parent: Vec<u32>,
    is_sink: Vec<bool>,
    ts: Vec<u64>,
    dist: Vec<u32>,
    in_active: Vec<bool>,
    active: VecDeque<u32>,
    orphans: VecDeque<u32>,
    time: u64,
    flow: f64,
}

impl MaxFlow {
    pub fn new(num_nodes: usize) -> Self {
        MaxFlow {
            first: vec![NO_ARC; num_nodes],
            next: Vec::new(),
            head: Vec::new(),
            rcap: Vec::new(),
            tr_cap: vec![0.0; num_nodes],
            parent: vec![NO_PARENT; num_nodes],
            is_sink: vec![false; num_nodes],
            ts: vec![0; num_nodes],
            dist: vec![0; num_nodes],
            in_active: vec![false; num_nodes],
            active: VecDeque::new(),
            orphans: VecDeque::new(),
            time: 0,
            flow: 0.0,
        }
    }

    pub fn num_nodes(&self) -> usize {
        self.first.len()
    }

    /// Arc i→j with capacity `cap` and j→i with `rev_cap` (both ≥ 0).
    pub fn add_edge(&mut self, i: usize, j: usize, cap: f64, rev_cap: f64) {
        debug_assert!(cap >= 0.0 && rev_cap >= 0.0);
        for (from, to, c) in [(i, j, cap), (j, i, rev_cap)] {
            self.head.push(to as u32);
            self.rcap.push(c);
            self.next.push(self.first[from]);
            self.first[from] = (self.head.len() - 1) as u32;
        }
    }

    /// Add capacities source→i and i→sink (both ≥ 0); the common part is flow already.
    pub fn add_terminal(&mut self, i: usize, to_source: f64, to_sink: f64) {
        let (mut s, mut t) = (to_source, to_sink);
        let d = self.tr_cap[i];
        if d > 0.0 {
            s += d;
        } else {
            t -= d;
        }
        self.flow += s.min(t);
        self.tr_cap[i] = s - t;
    }

    #[inline]
    fn sister(a: u32) -> u32 {
        a ^ 1
    }

    fn set_active(&mut self, i: u32) {
        if !self.in_active[i as usize] {
            self.in_active[i as usize] = true;
            self.active.push_back(i);
        }
    }

    /// Run to completion; returns the max-flow value (= the min-cut capacity).
    pub fn solve(&mut self) -> f64 {
        for i in 0..self.num_nodes() {
            if self.tr_cap[i] != 0.0 {
                self.is_sink[i] = self.tr_cap[i] < 0.0;
                self.parent[i] = TERMINAL;
                self.ts[i] = 0;
                self.dist[i] = 1;
                self.set_active(i as u32);
            }
        }
        let mut current: Option<u32> = None;
        loop {
            let i = match current.take() {
                Some(i) if self.parent[i as usize] != NO_PARENT => i,
                _ => loop {
                    match self.active.pop_front() {
                        None => return self.flow,
                        Some(i) => {
                            self.in_active[i as usize] = false;
                            if self.parent[i as usize] != NO_PARENT {
                                break i;
                            }
                        }
                    }
                },
            };
            let iu = i as usize;
            let mut bridge = NO_ARC;
            let mut a = self.first[iu];
            while a != NO_ARC {
                let j = self.head[a as usize] as usize;
                let usable = if self.is_sink[iu] {
                    self.rcap[Self::sister(a) as usize] > 0.0
                } else {
                    self.rcap[a as usize] > 0.0
                };
                if usable {
                    if self.parent[j] == NO_PARENT {
                        self.is_sink[j] = self.is_sink[iu];
                        self.parent[j] = Self::sister(a);
                        self.ts[j] = self.ts[iu];
                        self.dist[j] = self.dist[iu] + 1;
                        self.set_active(j as u32);
                    } else if self.is_sink[j] != self.is_sink[iu] {
                        bridge = if self.is_sink[iu] { Self::sister(a) } else { a };
                        break;
                    } else if self.ts[j] <= self.ts[iu] && self.dist[j] > self.dist[iu] {
                        self.parent[j] = Self::sister(a);
                        self.ts[j] = self.ts[iu];
                        self.dist[j] = self.dist[iu] + 1;
                    }
                }
                a = self.next[a as usize];
            }
            self.time += 1;
            if bridge != NO_ARC {
                current = Some(i);
                self.augment(bridge);
                self.adopt_orphans();
            }
        }
    }

    /// Push the bottleneck along source-root → ... → tail(bridge) → head(bridge) → ... → sink-root.
    fn augment(&mut self, bridge: u32) {
        let mut b = self.rcap[bridge as usize];
        let mut i = self.head[Self::sister(bridge) as usize] as usize;
        loop {
            let a = self.parent[i];
            if a == TERMINAL {
                b = b.min(self.tr_cap[i]);
                break;
            }
            b = b.min(self.rcap[Self::sister(a) as usize]);
            i = self.head[a as usize] as usize;
        }
        let mut j = self.head[bridge as usize] as usize;
        loop {
            let a = self.parent[j];
            if a == TERMINAL {
                b = b.min(-self.tr_cap[j]);
                break;
            }
            b = b.min(self.rcap[a as usize]);
            j = self.head[a as usize] as usize;
        }
        self.rcap[Self::sister(bridge) as usize] += b;
        self.rcap[bridge as usize] -= b;
        let mut i = self.head[Self::sister(bridge) as usize] as usize;
        loop {
            let a = self.parent[i];
            if a == TERMINAL {
                self.tr_cap[i] -= b;
                if self.tr_cap[i] <= 0.0 {
                    self.tr_cap[i] = 0.0;
                    self.make_orphan_front(i);
                }
                break;
            }
            self.rcap[a as usize] += b;
            self.rcap[Self::sister(a) as usize] -= b;
            let next = self.head[a as usize] as usize;
            if self.rcap[Self::sister(a) as usize] <= 0.0 {
                self.make_orphan_front(i);
            }
            i = next;
        }
        let mut j = self.head[bridge as usize] as usize;
        loop {
            let a = self.parent[j];
            if a == TERMINAL {
                self.tr_cap[j] += b;
                if self.tr_cap[j] >= 0.0 {
                    self.tr_cap[j] = 0.0;
                    self.make_orphan_front(j);
                }
                break;
            }
            self.rcap[Self::sister(a) as usize] += b;
            self.rcap[a as usize] -= b;
            let next = self.head[a as usize] as usize;
            if self.rcap[a as usize] <= 0.0 {
                self.make_orphan_front(j);
            }
            j = next;
        }
        self.flow += b;
    }

    fn make_orphan_front(&mut self, i: usize) {
        self.parent[i] = ORPHAN;
        self.orphans.push_front(i as u32);
    }

    fn adopt_orphans(&mut self) {
        while let Some(i) = self.orphans.pop_front() {
            self.process_orphan(i as usize);
        }
    }

    /// Distance of j to its tree's terminal through valid parents, or None when the
    /// chain ends at an orphan (so j is no longer rooted).
    fn rooted_distance(&mut self, start: usize) -> Option<u32> {
        let mut j = start;
        let mut d = 0u32;
        loop {
            if self.ts[j] == self.time {
                d += self.dist[j];
                break;
            }
            let a = self.parent[j];
            d += 1;
            if a == TERMINAL {
                self.ts[j] = self.time;
                self.dist[j] = 1;
                break;
            }
            if a == ORPHAN || a == NO_PARENT {
                return None;
            }
            j = self.head[a as usize] as usize;
        }
        // cache the distances along the path for the next queries
        let mut j = start;
        let mut dd = d;
        while self.ts[j] != self.time {
            self.ts[j] = self.time;
            self.dist[j] = dd;
            dd -= 1;
            j = self.head[self.parent[j] as usize] as usize;
        }
        Some(d)
    }

    fn process_orphan(&mut self, i: usize) {
        let sink = self.is_sink[i];
        let mut best_arc = NO_ARC;
        let mut best_d = u32::MAX;
        let mut a = self.first[i];
        while a != NO_ARC {
            let j = self.head[a as usize] as usize;
            // a source-tree parent j must reach i (arc j→i), a sink-tree parent be reached (i→j)
            let cap = if sink {
                self.rcap[a as usize]
            } else {
                self.rcap[Self::sister(a) as usize]
            };
            if cap > 0.0 && self.is_sink[j] == sink && self.parent[j] != NO_PARENT {
                if let Some(d) = self.rooted_distance(j) {
                    if d < best_d {
                        best_d = d;
                        best_arc = a;
                    }
                }
            }
            a = self.next[a as usize];
        }
        if best_arc != NO_ARC {
            self.parent[i] = best_arc;
            self.ts[i] = self.time;
            self.dist[i] = best_d + 1;
            return;
        }
        self.parent[i] = NO_PARENT;
        let mut a = self.first[i];
        while a != NO_ARC {
            let j = self.head[a as usize] as usize;
            if self.is_sink[j] == sink {
                let pa = self.parent[j];
                if pa != NO_PARENT {
                    let cap = if sink {
                        self.rcap[a as usize]
                    } else {
                        self.rcap[Self::sister(a) as usize]
                    };
                    if cap > 0.0 {
                        self.set_active(j as u32);
                    }
                    if pa != TERMINAL && pa != ORPHAN && self.head[pa as usize] as usize == i {
                        self.parent[j] = ORPHAN;
                        self.orphans.push_back(j as u32);
                    }
                }
            }
            a = self.next[a as usize];
        }
    }

    /// After `solve`: Source for the nodes reachable from the source in the residual
    /// graph (the minimal source side), Sink for the rest.
    pub fn segment(&self, i: usize) -> Segment {
        if self.parent[i] != NO_PARENT && !self.is_sink[i] {
            Segment::Source
        } else {
            Segment::Sink
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Rng;

    #[test]
    fn matches_brute_force_min_cut_on_random_graphs() {
        let mut rng = Rng::new(42);
        for case in 0..300 {
            let n = 1 + rng.below(9);
            let mut g = MaxFlow::new(n);
            let mut edges = Vec::new();
            let mut term = vec![(0.0, 0.0); n];
            for i in 0..n {
                let (s, t) = (
                    if rng.bool(0.4) {
                        rng.below(10) as f64
                    } else {
                        0.0
                    },
                    if rng.bool(0.4) {
                        rng.below(10) as f64
                    } else {
                        0.0
                    },
                );
                g.add_terminal(i, s, t);
                term[i].0 += s;
                term[i].1 += t;
            }
            for _ in 0..rng.below(3 * n + 1) {
                let (i, j) = (rng.below(n), rng.below(n));
                if i == j {
                    continue;
                }
                let (c, r) = (
                    rng.below(8) as f64 + if case % 3 == 0 { rng.f64() } else { 0.0 },
                    rng.below(8) as f64,
                );
                g.add_edge(i, j, c, r);
                edges.push((i, j, c, r));
            }
            let cut_of = |in_source: &dyn Fn(usize) -> bool| {
                let mut c = 0.0;
                for i in 0..n {
                    c += if in_source(i) { term[i].1 } else { term[i].0 };
                }
                for &(i, j, cap, rev) in &edges {
                    if in_source(i) && !in_source(j) {
                        c += cap;
                    }
                    if in_source(j) && !in_source(i) {
                        c += rev;
                    }
                }
                c
            };
            let mut best = f64::INFINITY;
            for mask in 0..(1usize << n) {
                best = best.min(cut_of(&|i| mask >> i & 1 == 1));
            }
            let flow = g.solve();
            assert!(
                (flow - best).abs() < 1e-9,
                "case {case}: flow {flow} vs brute min cut {best}"
            );
            let seg = cut_of(&|i| g.segment(i) == Segment::Source);
            assert!(
                (seg - best).abs() < 1e-9,
                "case {case}: segmentation cut {seg} vs {best}"
            );
        }
    }

    #[test]
    fn chain_with_bottleneck() {
        let mut g = MaxFlow::new(4);
        g.add_terminal(0, 10.0, 0.0);
        g.add_terminal(3, 0.0, 10.0);
        g.add_edge(0, 1, 5.0, 0.0);
        g.add_edge(1, 2, 2.0, 0.0);
        g.add_edge(2, 3, 5.0, 0.0);
        assert_eq!(g.solve(), 2.0);
        assert_eq!(g.segment(1), Segment::Source);
        assert_eq!(g.segment(2), Segment::Sink);
    }
}
