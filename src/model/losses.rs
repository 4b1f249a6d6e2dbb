//! The VAE's training objective: the QEM terms of docs/representation.md on the cells that
//! hold samples (`ops::qem_loss`), BCE with logits of D_occ on the batch's occupancy
//! points, and the KL of q(z|x) to N(0, I) per element, weighted by the config.
use super::config::{LossWeights, VaeConfig};
use super::occupancy::OccupancyQuery;
use super::vae::Vae;
use crate::data::batch::HostBatch;
use crate::gpu::Gpu;
use crate::nn::Ctx;
use crate::ops::{self, qem_loss::QemSamples};
use crate::tensor::{no_grad, Tensor};
use crate::{Error, Result};

/// The logged loss columns, in order (`loss` is the weighted total).
pub const TERM_NAMES: [&str; 7] = [
    "loss",
    "point_plane",
    "normal",
    "quadric",
    "chamfer",
    "occupancy",
    "kl",
];

/// One batch on the GPU.
pub struct VaeBatch {
    pub batch: usize,
    pub sdf: Tensor,
    pub samples: QemSamples,
    pub occupancy: OccupancyQuery,
    /// `[B, P]` 0/1.
    pub occupancy_targets: Tensor,
    /// This batch's share of the batch its losses are normalised over (1: itself); the
    /// per-element means (occupancy, KL) are scaled by it, the QEM terms divide by the
    /// whole batch's counts ([`VaeBatch::as_part_of`]).
    pub fraction: f32,
}

impl VaeBatch {
    /// Upload a host batch, checking it against the config (resolution, K).
    pub fn upload(gpu: &Gpu, host: &HostBatch, cfg: &VaeConfig) -> Result<VaeBatch> {
        if host.grid_n != cfg.grid_n || host.k != cfg.k {
            return Err(Error::config(format!(
                "the data is at {}³ with K = {}, the config {} wants {}³ with K = {}",
                host.grid_n, host.k, cfg.name, cfg.grid_n, cfg.k
            )));
        }
        let b = host.batch;
        let m = cfg.grid_n + 1;
        let p = host.occ_targets.len() / b.max(1);
        Ok(VaeBatch {
            batch: b,
            sdf: Tensor::from_slice(gpu, &[b, 1, m, m, m], &host.sdf)?,
            samples: QemSamples::upload(
                gpu,
                b,
                cfg.grid_n,
                &host.cells,
                &host.sample_points,
                &host.sample_normals,
            )?,
            occupancy: OccupancyQuery::upload(gpu, &host.occ_points, b, cfg.latent_n)?,
            occupancy_targets: Tensor::from_slice(gpu, &[b, p], &host.occ_targets)?,
            fraction: 1.0,
        })
    }

    /// This batch as one part of `whole` (a data-parallel rank's rows of the global
    /// batch): every loss term becomes this part's share of the whole batch's term, so
    /// the parts' losses and gradients sum to those of the whole batch in one pass.
    pub fn as_part_of(self, whole: &HostBatch) -> Result<VaeBatch> {
        if whole.batch < self.batch || whole.batch == 0 {
            return Err(Error::input(format!(
                "a batch of {} shapes cannot be part of one of {}",
                self.batch, whole.batch
            )));
        }
        Ok(VaeBatch {
            samples: self
                .samples
                .as_part_of(whole.sample_points.len(), whole.cells.len())?,
            fraction: (self.batch as f64 / whole.batch as f64) as f32,
            ..self
        })
    }
}

/// The weighted total (a scalar with a graph) and all of [`TERM_NAMES`] as one `[7]`
/// tensor (no graph), so a step reads its losses back in one download.
pub struct VaeLoss {
    pub total: Tensor,
    pub terms: Tensor,
    /// The latent means (for the latent cache and diagnostics).
    pub mu: Tensor,
}

/// Term weights as a `[4]` tensor in `qem_loss`'s output order.
fn qem_weights(gpu: &Gpu, w: &LossWeights) -> Result<Tensor> {
    let mut v = [0f32; 4];
    v[ops::qem_loss::POINT_PLANE] = w.point_plane;
    v[ops::qem_loss::NORMAL] = w.normal;
    v[ops::qem_loss::QUADRIC] = w.quadric;
    v[ops::qem_loss::CHAMFER] = w.chamfer;
    Tensor::from_slice(gpu, &[4], &v)
}

/// Forward pass and objective of one batch.
pub fn vae_loss(vae: &Vae, batch: &VaeBatch, ctx: &Ctx) -> Result<VaeLoss> {
    let cfg = &vae.config;
    let gpu = batch.sdf.gpu();
    let (mu, logvar) = vae.encode(&batch.sdf, ctx)?;
    let z = vae.reparameterize(&mu, &logvar, ctx)?;
    let fields = vae.decode_fields(&z, ctx)?.to_ponq(cfg)?;
    let qem = ops::qem_loss::qem_loss(
        &fields.points,
        &fields.normals,
        &fields.quadrics,
        cfg.k,
        &batch.samples,
    )?;
    let logits = vae.occupancy.forward(&z, &batch.occupancy)?;
    let mut bce = ops::bce_with_logits(&logits, &batch.occupancy_targets)?;
    let mut kl = ops::kl_normal(&mu, &logvar)?;
    if batch.fraction != 1.0 {
        bce = bce.scale(batch.fraction)?;
        kl = kl.scale(batch.fraction)?;
    }
    let w = &cfg.loss;
    let total = qem
        .mul(&qem_weights(gpu, w)?)?
        .sum_all()?
        .add(&bce.scale(w.occupancy)?)?
        .add(&kl.scale(w.kl)?)?;
    let terms = {
        let _g = no_grad();
        let q = qem.detach();
        let one = |t: &Tensor| t.detach().reshape(&[1]);
        let pick = |i: usize| q.narrow(0, i, 1);
        ops::concat(
            &[
                &one(&total)?,
                &pick(ops::qem_loss::POINT_PLANE)?,
                &pick(ops::qem_loss::NORMAL)?,
                &pick(ops::qem_loss::QUADRIC)?,
                &pick(ops::qem_loss::CHAMFER)?,
                &one(&bce)?,
                &one(&kl)?,
            ],
            0,
        )?
    };
    Ok(VaeLoss {
        total,
        terms,
        mu: mu.detach(),
    })
}
