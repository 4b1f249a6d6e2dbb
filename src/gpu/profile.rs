//! Per-kernel GPU time: while [`super::Gpu::profile`] runs, every dispatch is bracketed by
//! two timestamps written inside its compute pass (`TIMESTAMP_QUERY_INSIDE_PASSES`), and
//! the differences are summed per `(family, entry)`. Without that feature every dispatch is
//! submitted on its own and waited for, and the wall time of that submit + wait is used
//! instead ([`ProfileMethod::WallClock`]: it adds a submit per dispatch, so it overstates
//! small kernels). When no profile is running, a launch pays one `Option` check.
use std::collections::HashMap;

/// Queries per query set (wgpu's cap); each dispatch uses two.
pub(crate) const QUERIES_PER_SET: u32 = wgpu::QUERY_SET_MAX_QUERIES;

/// How the times of a [`Profile`] were measured.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ProfileMethod {
    /// Timestamps written before and after each dispatch inside its pass.
    Timestamps,
    /// Each dispatch submitted alone and waited for; host wall clock around submit + wait.
    WallClock,
}

impl ProfileMethod {
    pub fn describe(self) -> &'static str {
        match self {
            ProfileMethod::Timestamps => "GPU timestamps around each dispatch inside its pass",
            ProfileMethod::WallClock => {
                "wall clock around a submit + wait per dispatch (no in-pass timestamps)"
            }
        }
    }
}

/// GPU time of one kernel entry point.
#[derive(Clone, Debug, PartialEq)]
pub struct KernelTime {
    pub family: &'static str,
    pub entry: &'static str,
    pub dispatches: u64,
    pub seconds: f64,
}

/// GPU time of one kernel family (all its entry points).
#[derive(Clone, Debug, PartialEq)]
pub struct FamilyTime {
    pub family: &'static str,
    pub dispatches: u64,
    pub seconds: f64,
}

/// What [`super::Gpu::profile`] measured: one row per `(family, entry)` that ran, the
/// slowest first.
#[derive(Clone, Debug)]
pub struct Profile {
    pub method: ProfileMethod,
    pub kernels: Vec<KernelTime>,
}

impl Profile {
    pub fn empty(method: ProfileMethod) -> Profile {
        Profile {
            method,
            kernels: Vec::new(),
        }
    }

    /// Sum of every dispatch's time.
    pub fn total_seconds(&self) -> f64 {
        self.kernels.iter().fold(0.0, |s, k| s + k.seconds)
    }

    pub fn dispatches(&self) -> u64 {
        self.kernels.iter().map(|k| k.dispatches).sum()
    }

    /// The time of one family (0 when it did not run).
    pub fn family_seconds(&self, family: &str) -> f64 {
        self.kernels
            .iter()
            .filter(|k| k.family == family)
            .fold(0.0, |s, k| s + k.seconds)
    }

    /// The time of one entry point (0 when it did not run).
    pub fn entry_seconds(&self, family: &str, entry: &str) -> f64 {
        self.kernels
            .iter()
            .filter(|k| k.family == family && k.entry == entry)
            .fold(0.0, |s, k| s + k.seconds)
    }

    /// Per family, the slowest first.
    pub fn families(&self) -> Vec<FamilyTime> {
        let mut out: Vec<FamilyTime> = Vec::new();
        for k in &self.kernels {
            match out.iter_mut().find(|f| f.family == k.family) {
                Some(f) => {
                    f.dispatches += k.dispatches;
                    f.seconds += k.seconds;
                }
                None => out.push(FamilyTime {
                    family: k.family,
                    dispatches: k.dispatches,
                    seconds: k.seconds,
                }),
            }
        }
        out.sort_by(|a, b| b.seconds.total_cmp(&a.seconds));
        out
    }

    /// Add another profile's times into this one (e.g. the phases of a step, or steps).
    pub fn merge(&mut self, other: &Profile) {
        if other.method != self.method && !other.kernels.is_empty() && self.kernels.is_empty() {
            self.method = other.method;
        }
        for k in &other.kernels {
            match self
                .kernels
                .iter_mut()
                .find(|m| m.family == k.family && m.entry == k.entry)
            {
                Some(m) => {
                    m.dispatches += k.dispatches;
                    m.seconds += k.seconds;
                }
                None => self.kernels.push(k.clone()),
            }
        }
        self.sort();
    }

    /// Every time divided by `n` (per-step figures from `n` merged steps); dispatch counts
    /// are divided and rounded.
    pub fn scaled(&self, n: usize) -> Profile {
        let n = n.max(1);
        Profile {
            method: self.method,
            kernels: self
                .kernels
                .iter()
                .map(|k| KernelTime {
                    dispatches: (k.dispatches as f64 / n as f64).round() as u64,
                    seconds: k.seconds / n as f64,
                    ..k.clone()
                })
                .collect(),
        }
    }

    fn sort(&mut self) {
        self.kernels.sort_by(|a, b| {
            b.seconds
                .total_cmp(&a.seconds)
                .then(a.family.cmp(b.family))
                .then(a.entry.cmp(b.entry))
        });
    }
}

/// Live state of a running profile, inside the recording lock.
pub(crate) struct ProfileState {
    pub(crate) method: ProfileMethod,
    keys: Vec<(&'static str, &'static str)>,
    index: HashMap<(&'static str, &'static str), usize>,
    /// Timestamps: the key of dispatch d, whose queries are 2d and 2d + 1.
    pub(crate) order: Vec<u32>,
    pub(crate) sets: Vec<wgpu::QuerySet>,
    /// Wall clock: seconds and dispatches per key.
    wall: Vec<(u64, f64)>,
}

impl ProfileState {
    pub(crate) fn new(method: ProfileMethod) -> ProfileState {
        ProfileState {
            method,
            keys: Vec::new(),
            index: HashMap::new(),
            order: Vec::new(),
            sets: Vec::new(),
            wall: Vec::new(),
        }
    }

    pub(crate) fn key(&mut self, family: &'static str, entry: &'static str) -> usize {
        if let Some(&i) = self.index.get(&(family, entry)) {
            return i;
        }
        let i = self.keys.len();
        self.keys.push((family, entry));
        self.index.insert((family, entry), i);
        self.wall.push((0, 0.0));
        i
    }

    /// The query set and first query index of the next timestamped dispatch, creating a
    /// set when the last one is full. Records the dispatch's key.
    pub(crate) fn next_queries(
        &mut self,
        device: &wgpu::Device,
        key: usize,
    ) -> (&wgpu::QuerySet, u32) {
        let d = self.order.len() as u32;
        let per_set = QUERIES_PER_SET / 2;
        let (set, within) = ((d / per_set) as usize, 2 * (d % per_set));
        if set == self.sets.len() {
            self.sets
                .push(device.create_query_set(&wgpu::QuerySetDescriptor {
                    label: Some("profile"),
                    ty: wgpu::QueryType::Timestamp,
                    count: QUERIES_PER_SET,
                }));
        }
        self.order.push(key as u32);
        (&self.sets[set], within)
    }

    pub(crate) fn add_wall(&mut self, key: usize, seconds: f64) {
        let w = &mut self.wall[key];
        w.0 += 1;
        w.1 += seconds;
    }

    /// The table, from the wall-clock sums or from the resolved timestamps (two per
    /// dispatch, in dispatch order) times the timestamp period in ns.
    pub(crate) fn finish(self, stamps: &[u64], period_ns: f64) -> Profile {
        let mut per_key = match self.method {
            ProfileMethod::WallClock => self.wall.clone(),
            ProfileMethod::Timestamps => {
                let mut v = vec![(0u64, 0.0f64); self.keys.len()];
                for (d, &k) in self.order.iter().enumerate() {
                    let ticks = stamps[2 * d + 1].saturating_sub(stamps[2 * d]);
                    v[k as usize].0 += 1;
                    v[k as usize].1 += ticks as f64 * period_ns * 1e-9;
                }
                v
            }
        };
        let mut p = Profile {
            method: self.method,
            kernels: self
                .keys
                .iter()
                .zip(per_key.drain(..))
                .filter(|(_, (n, _))| *n > 0)
                .map(|(&(family, entry), (dispatches, seconds))| KernelTime {
                    family,
                    entry,
                    dispatches,
                    seconds,
                })
                .collect(),
        };
        p.sort();
        p
    }
}
