//! Data-parallel training (docs/distributed.md). N processes ("ranks", started by `mpirun`
//! or Slurm's `srun`) train one model: every rank computes its share of each global batch
//! (the same shapes, at the same rows, as one process would), and the gradients and loss
//! terms are summed over ranks in one flat buffer per step before clipping and AdamW, so
//! every rank holds the same parameters and the run does not depend on how many ranks
//! share it.
//!
//! Exactness: each rank's losses are its part of the *whole* batch's losses (the QEM terms
//! divide by the whole batch's sample and cell counts, the per-element means are scaled by
//! the rank's share of the rows; `VaeBatch::as_part_of`), and its noise is the rows it holds
//! of the whole batch's draw (`Ctx::with_part`). Summing the parts gives the single-process
//! loss and gradient up to float reassociation, also when the batch does not divide evenly.
//!
//! The communication is behind [`Collective`]; the cargo feature `mpi` supplies the MPI
//! one ([`mpi_world`]). Without it a run is one process and nothing here is used.
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::data::batch::HostBatch;
use crate::nn::store::Var;
use crate::ops;
use crate::tensor::{no_grad, Tensor};
use crate::{Error, Result};

/// The ranks of a data-parallel run and their one collective.
pub trait Collective {
    fn rank(&self) -> usize;
    fn size(&self) -> usize;
    /// Element-wise sum of `values` over all ranks, in place; every rank gets the same sums.
    fn sum(&self, values: &mut [f32]) -> Result<()>;
}

/// A data-parallel group as the trainers hold it.
#[derive(Clone)]
pub struct Group {
    inner: Arc<dyn Collective>,
}

impl std::fmt::Debug for Group {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Group(rank {} of {})", self.rank(), self.size())
    }
}

impl Group {
    pub fn new(c: Arc<dyn Collective>) -> Group {
        Group { inner: c }
    }
    pub fn rank(&self) -> usize {
        self.inner.rank()
    }
    pub fn size(&self) -> usize {
        self.inner.size()
    }
    /// Rank 0 writes the run's files (logs, validation, checkpoints).
    pub fn is_writer(&self) -> bool {
        self.rank() == 0
    }
    pub fn sum(&self, values: &mut [f32]) -> Result<()> {
        self.inner.sum(values)
    }

    /// This rank's rows of a global batch of `batch`: `(first, count)`. The first
    /// `batch % size` ranks take one row more; every rank at least one.
    pub fn share(&self, batch: usize) -> Result<(usize, usize)> {
        share(self.rank(), self.size(), batch)
    }
}

/// Rows `(first, count)` of rank `rank` of `size` in a batch of `batch`.
pub fn share(rank: usize, size: usize, batch: usize) -> Result<(usize, usize)> {
    if batch < size {
        return Err(Error::config(format!(
            "--batch {batch} is smaller than the {size} ranks of this run: every rank needs \
             at least one shape of each batch (raise --batch or start fewer ranks)"
        )));
    }
    let (base, extra) = (batch / size, batch % size);
    let count = base + usize::from(rank < extra);
    let first = rank * base + rank.min(extra);
    Ok((first, count))
}

/// Rows `first .. first + count` of a collated batch, renumbered from 0 (the draws of a
/// shape do not depend on its row, so this is what collating those shapes alone gives).
pub fn rows_of(host: &HostBatch, first: usize, count: usize) -> Result<HostBatch> {
    if count == 0 || first + count > host.batch {
        return Err(Error::input(format!(
            "rows {first}..{} of a batch of {}",
            first + count,
            host.batch
        )));
    }
    let rows = first as u32..(first + count) as u32;
    let cells: Vec<[u32; 4]> = host
        .cells
        .iter()
        .filter(|c| rows.contains(&c[0]))
        .copied()
        .collect();
    let s0 = cells.first().map_or(0, |c| c[2]) as usize;
    let s1 = cells.last().map_or(0, |c| (c[2] + c[3]) as usize);
    let corners = (host.grid_n + 1).pow(3);
    let n3 = host.grid_n.pow(3);
    let p = host.occ_per_shape;
    let part = |v: &[f32], per: usize| v[first * per..(first + count) * per].to_vec();
    Ok(HostBatch {
        position: host.position,
        shape_ids: host.shape_ids[first..first + count].to_vec(),
        batch: count,
        grid_n: host.grid_n,
        k: host.k,
        occ_per_shape: p,
        sdf: part(&host.sdf, corners),
        cells: cells
            .iter()
            .map(|c| [c[0] - first as u32, c[1], c[2] - s0 as u32, c[3]])
            .collect(),
        sample_points: host.sample_points[s0..s1].to_vec(),
        sample_normals: host.sample_normals[s0..s1].to_vec(),
        occ_points: part(&host.occ_points, 3 * p),
        occ_targets: part(&host.occ_targets, p),
        occupancy: part(&host.occupancy, n3),
    })
}

/// What one step's exchange cost, for `dist.csv`.
#[derive(Clone, Copy, Debug, Default)]
pub struct Exchange {
    /// Bytes each rank contributes to the sum (gradients, flags, terms).
    pub bytes: usize,
    /// Reading the gradients back into one host buffer (waits for the step's GPU work).
    pub gather_s: f64,
    /// The collective itself.
    pub reduce_s: f64,
    /// Uploading the sums and setting them as the gradients.
    pub scatter_s: f64,
}

/// Sum the accumulated gradients of `vars`, and `extra` (the step's loss terms and
/// flags), over the group in one buffer; the sums replace the gradients. A parameter that
/// has a gradient on any rank has one everywhere after this (zeros where a rank had none).
pub fn sum_gradients(group: &Group, vars: &[Arc<Var>], extra: &mut [f32]) -> Result<Exchange> {
    let _g = no_grad();
    let Some(gpu) = vars.first().map(|v| v.tensor().gpu().clone()) else {
        return Err(Error::config(
            "data-parallel training of a model without parameters",
        ));
    };
    let started = Instant::now();
    let mut flat: Vec<Tensor> = Vec::with_capacity(vars.len());
    let mut present = Vec::with_capacity(vars.len());
    for v in vars {
        let n = v.tensor().numel();
        match v.parameter().grad() {
            Some(g) => {
                flat.push(g.reshape(&[n])?);
                present.push(1.0f32);
            }
            None => {
                flat.push(Tensor::zeros(&gpu, &[n])?);
                present.push(0.0);
            }
        }
    }
    let refs: Vec<&Tensor> = flat.iter().collect();
    let mut buf = ops::concat(&refs, 0)?.to_vec()?;
    drop(flat);
    let values = buf.len();
    buf.extend_from_slice(&present);
    buf.extend_from_slice(extra);
    let gathered = Instant::now();
    group.sum(&mut buf)?;
    let reduced = Instant::now();
    let (values_part, rest) = buf.split_at(values);
    let (present, sums) = rest.split_at(vars.len());
    extra.copy_from_slice(sums);
    let all = Tensor::from_slice(&gpu, &[values], values_part)?;
    let mut at = 0;
    for (v, &p) in vars.iter().zip(present) {
        let n = v.tensor().numel();
        if p > 0.0 {
            let g = all.narrow(0, at, n)?.reshape(v.shape())?;
            v.parameter().set_grad(g)?;
        }
        at += n;
    }
    Ok(Exchange {
        bytes: buf.len() * 4,
        gather_s: (gathered - started).as_secs_f64(),
        reduce_s: (reduced - gathered).as_secs_f64(),
        scatter_s: reduced.elapsed().as_secs_f64(),
    })
}

/// Header of `dist.csv`, rank 0's record of every step's exchange.
const DIST_HEADER: [&str; 7] = [
    "step",
    "ranks",
    "bytes",
    "compute_s",
    "gather_s",
    "allreduce_s",
    "scatter_s",
];

/// A trainer's data-parallel state: the group, rank 0's `dist.csv`, and whether the ranks
/// agreed to stop (Ctrl-C on any rank, carried in the step's sum so that all of them stop
/// after the same step).
pub struct Ranks {
    pub group: Group,
    csv: Option<super::CsvLog>,
    stop: bool,
}

impl Ranks {
    /// `None` for a one-process run. Checks that every rank gets a share of `batch`.
    pub fn open(
        group: Option<&Group>,
        run: &super::RunDir,
        batch: usize,
        first_step: u64,
    ) -> Result<Option<Ranks>> {
        let Some(group) = group else {
            return Ok(None);
        };
        group.share(batch)?;
        let csv = match group.is_writer() {
            true => Some(super::CsvLog::open(
                &run.dir.join("dist.csv"),
                &DIST_HEADER,
                Some(first_step),
            )?),
            false => None,
        };
        Ok(Some(Ranks {
            group: group.clone(),
            csv,
            stop: false,
        }))
    }

    /// Sum step `step`'s gradients (accumulated in `vars`) and loss `terms` over the
    /// ranks; `started` is when the step's compute began (for dist.csv).
    pub fn sum_step(
        &mut self,
        step: u64,
        vars: &[Arc<Var>],
        terms: &mut Vec<f32>,
        started: Instant,
    ) -> Result<()> {
        let compute_s = started.elapsed().as_secs_f64();
        let stop = super::stop_requested().load(Ordering::SeqCst);
        terms.push(f32::from(u8::from(stop)));
        let x = sum_gradients(&self.group, vars, terms)?;
        self.stop = terms.pop().is_some_and(|s| s > 0.0);
        if let Some(csv) = &mut self.csv {
            csv.row(&[
                step.to_string(),
                self.group.size().to_string(),
                x.bytes.to_string(),
                format!("{compute_s:.6}"),
                format!("{:.6}", x.gather_s),
                format!("{:.6}", x.reduce_s),
                format!("{:.6}", x.scatter_s),
            ])?;
        }
        Ok(())
    }

    /// Whether the ranks agreed, in the last step's sum, to stop.
    pub fn stop(&self) -> bool {
        self.stop
    }
}

/// A checkpoint's note of the world size it was written at (the data order and noise do
/// not depend on it, and uneven shares are weighted exactly, so a run may resume at any
/// size up to its batch).
pub fn note_world(meta: &mut std::collections::BTreeMap<String, String>, r: Option<&Ranks>) {
    let size = r.map_or(1, |r| r.group.size());
    meta.insert("world_size".into(), size.to_string());
}

/// Stops the job when a collective waits longer than its timeout (a dead or stuck
/// rank): the launcher then ends the other ranks. `QEMESH_MPI_TIMEOUT` seconds (default
/// 1800; 0: no watchdog). The timeout must exceed rank 0's longest validation and
/// checkpoint, during which the other ranks wait in the next step's sum.
pub struct Watchdog {
    /// Milliseconds since `epoch` when the current wait began (0: not waiting).
    since: Arc<AtomicU64>,
    epoch: Instant,
}

/// The watchdog's timeout from `QEMESH_MPI_TIMEOUT`.
pub fn watchdog_timeout() -> Result<Option<Duration>> {
    match std::env::var("QEMESH_MPI_TIMEOUT") {
        Err(_) => Ok(Some(Duration::from_secs(1800))),
        Ok(v) => match v.trim().parse::<f64>() {
            Ok(0.0) => Ok(None),
            Ok(s) if s.is_finite() && s > 0.0 => Ok(Some(Duration::from_secs_f64(s))),
            _ => Err(Error::config(format!(
                "QEMESH_MPI_TIMEOUT={v:?}: give seconds (> 0), or 0 for no timeout"
            ))),
        },
    }
}

impl Watchdog {
    /// Start the watchdog thread of rank `rank`; `None` timeout: a watchdog that never fires.
    pub fn start(rank: usize, timeout: Option<Duration>) -> Watchdog {
        let since = Arc::new(AtomicU64::new(0));
        let epoch = Instant::now();
        if let Some(limit) = timeout {
            let watched = since.clone();
            let _ = std::thread::Builder::new()
                .name("qemesh-mpi-watchdog".into())
                .spawn(move || loop {
                    std::thread::sleep(Duration::from_millis(200).min(limit));
                    let began = watched.load(Ordering::SeqCst);
                    if began == 0 {
                        continue;
                    }
                    let waited = (epoch.elapsed().as_millis() as u64).saturating_sub(began);
                    if waited as f64 > limit.as_secs_f64() * 1000.0 {
                        eprintln!(
                            "rank {rank}: the other ranks did not join the gradient sum within \
                             {:.0} s: one of them has died or hangs; stopping this rank so \
                             that the launcher ends the job (QEMESH_MPI_TIMEOUT sets the limit)",
                            limit.as_secs_f64()
                        );
                        std::process::exit(3);
                    }
                });
        }
        Watchdog { since, epoch }
    }

    /// Run `f` (a collective) under the watchdog.
    pub fn guard<T>(&self, f: impl FnOnce() -> T) -> T {
        let now = (self.epoch.elapsed().as_millis() as u64).max(1);
        self.since.store(now, Ordering::SeqCst);
        let out = f();
        self.since.store(0, Ordering::SeqCst);
        out
    }
}

/// The local rank (index among the ranks on this node) the launcher announces, if any.
pub fn local_rank_from_env() -> Option<usize> {
    [
        "MPI_LOCALRANKID",            // MPICH (hydra)
        "OMPI_COMM_WORLD_LOCAL_RANK", // Open MPI
        "SLURM_LOCALID",              // srun
        "MV2_COMM_WORLD_LOCAL_RANK",  // MVAPICH
    ]
    .iter()
    .find_map(|k| std::env::var(k).ok()?.trim().parse().ok())
}

/// The adapter filter of rank `local` on its node: `QEMESH_ADAPTER` when set (every rank
/// uses it), else GPU `local mod G` of the node's G GPUs (`#index` among the adapters wgpu
/// lists) when it has more than one, else `None` (the default choice). A GPU counts once:
/// only the adapters of the first GPU's backend are counted, since wgpu lists the same
/// card under Vulkan and again under GL, and CPU adapters are left out.
pub fn adapter_filter(local: usize) -> Option<String> {
    if let Ok(f) = std::env::var("QEMESH_ADAPTER") {
        return Some(f);
    }
    let adapters = crate::gpu::list_adapters();
    let is_gpu = |a: &crate::gpu::AdapterSummary| a.info.device_type != wgpu::DeviceType::Cpu;
    let backend = adapters.iter().find(|a| is_gpu(a)).map(|a| a.info.backend);
    let gpus: Vec<usize> = adapters
        .iter()
        .enumerate()
        .filter(|(_, a)| is_gpu(a) && Some(a.info.backend) == backend)
        .map(|(i, _)| i)
        .collect();
    (gpus.len() > 1).then(|| format!("#{}", gpus[local % gpus.len()]))
}

#[cfg(feature = "mpi")]
pub use self::mpi_impl::mpi_world;

#[cfg(feature = "mpi")]
mod mpi_impl {
    use super::{Collective, Watchdog};
    use crate::Result;
    use mpi::collective::{CommunicatorCollectives, SystemOperation};
    use mpi::topology::{Communicator, SimpleCommunicator};

    /// MPI_COMM_WORLD with its watchdog. Dropping the last handle finalises MPI.
    struct MpiWorld {
        world: SimpleCommunicator,
        watchdog: Watchdog,
        _universe: mpi::environment::Universe,
    }

    impl Collective for MpiWorld {
        fn rank(&self) -> usize {
            self.world.rank() as usize
        }
        fn size(&self) -> usize {
            self.world.size() as usize
        }
        fn sum(&self, values: &mut [f32]) -> Result<()> {
            let send = values.to_vec();
            // MPI's default handler (errors are fatal) ends the job with MPI's own message
            // on a failed collective; a missing rank is the watchdog's.
            self.watchdog.guard(|| {
                self.world
                    .all_reduce_into(&send[..], values, SystemOperation::sum())
            });
            Ok(())
        }
    }

    /// Join the MPI job this process was started in (a process started without a
    /// launcher is a world of one). Returns the group and this rank's local rank.
    pub fn mpi_world() -> Result<(super::Group, usize)> {
        let timeout = super::watchdog_timeout()?;
        let universe = mpi::initialize().ok_or_else(|| {
            crate::Error::config("MPI was initialised twice in this process (please report)")
        })?;
        let world = universe.world();
        let rank = world.rank() as usize;
        let local = match super::local_rank_from_env() {
            Some(l) => l,
            None => world.split_shared(world.rank()).rank() as usize,
        };
        let w = MpiWorld {
            world,
            watchdog: Watchdog::start(rank, timeout),
            _universe: universe,
        };
        Ok((super::Group::new(std::sync::Arc::new(w)), local))
    }

    /// End every rank of the job with `code` after this rank failed.
    pub fn abort(code: i32) -> ! {
        SimpleCommunicator::world().abort(code)
    }
}

#[cfg(feature = "mpi")]
pub use self::mpi_impl::abort;

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn shares_tile_the_batch_and_refuse_empty_ranks() {
        for (size, batch) in [(1, 4), (2, 4), (3, 4), (4, 4), (3, 10), (8, 9)] {
            let mut next = 0;
            for r in 0..size {
                let (first, count) = share(r, size, batch).unwrap();
                assert_eq!(first, next, "size {size} batch {batch} rank {r}");
                assert!(count >= 1);
                next = first + count;
            }
            assert_eq!(next, batch);
        }
        let e = share(0, 4, 3).unwrap_err().to_string();
        assert!(e.contains("--batch 3") && e.contains("4 ranks"), "{e}");
    }
}
