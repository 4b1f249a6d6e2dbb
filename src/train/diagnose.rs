//! `qemesh diagnose`: where a trained VAE stands against its own representation's ceiling.
//!
//! For shapes of a prepared split it measures, per category:
//! - each QEM term at the prediction and at the ground-truth PoNQ of the same cells (the
//!   term's floor: a term that sits near it is done, one far above it is the lever);
//! - the points' offsets from their cell centres in units of h/2 (the tanh of the head: near
//!   1 means saturated), predicted against ground truth;
//! - the angle between each surface sample's normal and the normal of the point it is
//!   assigned to (the losses' nearest-point assignment), predicted against ground truth;
//! - occupancy at every cell centre (false positives and negatives, IoU);
//! - the reconstruction: Chamfer to the outer-surface samples, normal consistency, F-score,
//!   components, against the ground-truth PoNQ's own extraction;
//! - on one training-mode batch, each weighted term's share of the gradient, per parameter
//!   group (which head and trunk each term's gradient reaches).
use std::collections::BTreeMap;
use std::path::Path;

use glam::DVec3;
use serde::Serialize;

use crate::data::batch::{BatchOptions, HostBatch, LoaderPosition, SplitData};
use crate::data::dataset::ShapeRecord;
use crate::model::bridge;
use crate::model::losses::{VaeBatch, TERM_NAMES};
use crate::model::Vae;
use crate::nn::Ctx;
use crate::ops;
use crate::ponq::check::check_mesh;
use crate::ponq::extract::{extract, ExtractOptions};
use crate::ponq::metrics::{metrics_against, MetricOptions};
use crate::tensor::{no_grad, Tensor};
use crate::{Error, Result};

/// Edges of the |offset| histogram (units of h/2); the last bin is "outside the cell" (> 1).
pub const OFFSET_EDGES: [f64; 8] = [0.0, 0.1, 0.25, 0.5, 0.75, 0.9, 0.98, 1.0];

#[derive(Clone, Debug, Default, Serialize)]
pub struct ShapeDiagnosis {
    pub shape_id: String,
    pub category: String,
    /// QEM terms at the prediction and at the ground-truth PoNQ (same samples, same cells).
    pub predicted_terms: [f64; 4],
    pub gt_terms: [f64; 4],
    /// Occupancy BCE of D_occ on the shape's prepared query points.
    pub occupancy_bce: f64,
    /// Cell centres: false positives, false negatives, true positives.
    pub occ_fp: usize,
    pub occ_fn: usize,
    pub occ_tp: usize,
    pub chamfer: f64,
    pub gt_chamfer: f64,
    pub normal_consistency: f64,
    pub gt_normal_consistency: f64,
    pub f_score: f64,
    pub gt_f_score: f64,
    pub components: usize,
    pub gt_components: usize,
    pub valid_solid: bool,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct CategoryDiagnosis {
    pub category: String,
    pub shapes: usize,
    /// Medians over the shapes.
    pub predicted_terms: [f64; 4],
    pub gt_terms: [f64; 4],
    pub occupancy_bce: f64,
    pub occupancy_iou: f64,
    pub chamfer: f64,
    pub gt_chamfer: f64,
    pub chamfer_ratio: f64,
    pub normal_consistency: f64,
    pub gt_normal_consistency: f64,
    pub f_score: f64,
    pub gt_f_score: f64,
    /// Shapes whose reconstruction has more components than their GT PoNQ's extraction.
    pub extra_components: usize,
    pub valid_solids: usize,
    /// Per-sample normal angle to the assigned point's normal, degrees: median, p90.
    pub predicted_angle: [f64; 2],
    pub gt_angle: [f64; 2],
    /// Fractions of point offset coordinates per |offset| bin ([`OFFSET_EDGES`], then > 1).
    pub predicted_offsets: Vec<f64>,
    pub gt_offsets: Vec<f64>,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct GradientShare {
    pub term: String,
    /// The weighted term's value and its gradient's L2 norm over all parameters.
    pub weighted_value: f64,
    pub norm: f64,
    /// The norm within each parameter group.
    pub groups: BTreeMap<String, f64>,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct Diagnosis {
    pub weights: String,
    pub split: String,
    pub categories: Vec<CategoryDiagnosis>,
    pub all: CategoryDiagnosis,
    pub gradients: Vec<GradientShare>,
    pub shapes: Vec<ShapeDiagnosis>,
}

#[derive(Clone, Debug)]
pub struct DiagnoseOptions {
    /// Shapes per category (in split order).
    pub per_category: usize,
    /// Shapes in the gradient-share batch (0: skip).
    pub gradient_batch: usize,
    /// Reference samples for the reconstruction metrics.
    pub metric_samples: usize,
    pub seed: u64,
}

fn median(v: &[f64]) -> f64 {
    quantile(v, 0.5)
}

fn quantile(v: &[f64], q: f64) -> f64 {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| !x.is_nan()).collect();
    if s.is_empty() {
        return f64::NAN;
    }
    s.sort_by(|a, b| a.total_cmp(b));
    let i = ((s.len() - 1) as f64 * q).round() as usize;
    s[i]
}

fn category_of(rec: &ShapeRecord) -> String {
    rec.meta
        .category
        .clone()
        .unwrap_or_else(|| "(none)".to_string())
}

/// The ground-truth PoNQ of the batch's shapes as dense head-layout grids (`[B, 3K, N³]`
/// points and normals, `[B, 6K, N³]` quadrics), zero outside the active cells.
fn gt_fields(
    gpu: &crate::gpu::Gpu,
    recs: &[&ShapeRecord],
    n: usize,
    k: usize,
) -> Result<[Tensor; 3]> {
    let n3 = n * n * n;
    let b = recs.len();
    let mut p = vec![0f32; b * 3 * k * n3];
    let mut nn = vec![0f32; b * 3 * k * n3];
    let mut q = vec![0f32; b * 6 * k * n3];
    for (bi, r) in recs.iter().enumerate() {
        for (ci, &cell) in r.cells.iter().enumerate() {
            let cell = cell as usize;
            for j in 0..k {
                let row = ci * k + j;
                for a in 0..3 {
                    let at = (3 * (bi * k + j) + a) * n3 + cell;
                    p[at] = r.ponq_points[row][a];
                    nn[at] = r.ponq_normals[row][a];
                }
                for e in 0..6 {
                    q[(6 * (bi * k + j) + e) * n3 + cell] = r.ponq_quadric_a[row][e];
                }
            }
        }
    }
    let d = [b, 3 * k, n, n, n];
    Ok([
        Tensor::from_slice(gpu, &d, &p)?,
        Tensor::from_slice(gpu, &d, &nn)?,
        Tensor::from_slice(gpu, &[b, 6 * k, n, n, n], &q)?,
    ])
}

/// Per-sample angles (degrees) between each sample's normal and its assigned point's normal
/// (nearest of the cell's K points, ties to the lowest k, as the loss kernel assigns), and
/// the |offset| of every point coordinate of the batch's active cells, for shape `bi`.
fn angles_and_offsets(
    host: &HostBatch,
    bi: usize,
    n: usize,
    k: usize,
    points: &[f32],
    normals: &[f32],
) -> (Vec<f64>, Vec<f64>) {
    let n3 = n * n * n;
    let h = 2.0 / n as f64;
    let mut angles = Vec::new();
    let mut offsets = Vec::new();
    for c in host.cells.iter().filter(|c| c[0] as usize == bi) {
        let cell = c[1] as usize;
        let (x, y, z) = (cell / (n * n), (cell / n) % n, cell % n);
        let centre = DVec3::new(
            -1.0 + (x as f64 + 0.5) * h,
            -1.0 + (y as f64 + 0.5) * h,
            -1.0 + (z as f64 + 0.5) * h,
        );
        let get = |src: &[f32], j: usize| {
            let at = |a: usize| src[(3 * (bi * k + j) + a) * n3 + cell] as f64;
            DVec3::new(at(0), at(1), at(2))
        };
        let pts: Vec<DVec3> = (0..k).map(|j| get(points, j)).collect();
        let nrm: Vec<DVec3> = (0..k).map(|j| get(normals, j)).collect();
        for p in &pts {
            let o = (*p - centre) / (h / 2.0);
            offsets.extend([o.x.abs(), o.y.abs(), o.z.abs()]);
        }
        for s in c[2] as usize..(c[2] + c[3]) as usize {
            let sp = host.sample_points[s];
            let sp = DVec3::new(sp[0] as f64, sp[1] as f64, sp[2] as f64);
            let sn = host.sample_normals[s];
            let sn = DVec3::new(sn[0] as f64, sn[1] as f64, sn[2] as f64);
            let mut a = 0;
            let mut best = f64::INFINITY;
            for (j, p) in pts.iter().enumerate() {
                let d = (*p - sp).length_squared();
                if d < best {
                    best = d;
                    a = j;
                }
            }
            let m = nrm[a];
            let cos = if m.length_squared() > 0.0 {
                (m.normalize().dot(sn)).clamp(-1.0, 1.0)
            } else {
                0.0
            };
            angles.push(cos.acos().to_degrees());
        }
    }
    (angles, offsets)
}

fn histogram(offsets: &[f64]) -> Vec<f64> {
    let mut bins = vec![0usize; OFFSET_EDGES.len()];
    for &o in offsets {
        let i = OFFSET_EDGES[1..]
            .iter()
            .position(|&e| o < e)
            .unwrap_or(OFFSET_EDGES.len() - 1);
        bins[i] += 1;
    }
    let t = offsets.len().max(1) as f64;
    bins.into_iter().map(|c| c as f64 / t).collect()
}

/// Each weighted term's gradient norm per parameter group, on one training-mode batch.
fn gradient_shares(vae: &Vae, batch: &VaeBatch, seed: u64) -> Result<Vec<GradientShare>> {
    let cfg = &vae.config;
    let ctx = Ctx::train(seed, 0);
    let w = &cfg.loss;
    let weights = [w.point_plane, w.normal, w.quadric, w.chamfer];
    // The logged terms after the total: the four QEM terms, occupancy, KL.
    let names = &TERM_NAMES[1..];
    let mut out = Vec::new();
    for (ti, name) in names.iter().enumerate() {
        // A fresh forward per term, so that each backward walks one term's graph alone.
        let (mu, logvar) = vae.encode(&batch.sdf, &ctx)?;
        let z = vae.reparameterize(&mu, &logvar, &ctx)?;
        let term = if ti < 4 {
            let f = vae.decode_fields(&z, &ctx)?.to_ponq(cfg)?;
            let qem =
                ops::qem_loss::qem_loss(&f.points, &f.normals, &f.quadrics, cfg.k, &batch.samples)?;
            qem.narrow(0, ti, 1)?.scale(weights[ti])?.sum_all()?
        } else if ti == 4 {
            let logits = vae.occupancy.forward(&z, &batch.occupancy)?;
            ops::bce_with_logits(&logits, &batch.occupancy_targets)?.scale(w.occupancy)?
        } else {
            ops::kl_normal(&mu, &logvar)?.scale(w.kl)?
        };
        let value = term.to_vec()?[0] as f64;
        let grads = term.backward()?;
        let mut groups: BTreeMap<String, f64> = BTreeMap::new();
        for var in vae.store.vars() {
            let Some(g) = grads.get(&var.tensor()) else {
                continue;
            };
            let _ng = no_grad();
            let sq = g.mul(g)?.sum_all()?.to_vec()?[0] as f64;
            *groups.entry(param_group(var.name())).or_default() += sq;
        }
        let norm = groups.values().sum::<f64>().sqrt();
        for v in groups.values_mut() {
            *v = v.sqrt();
        }
        out.push(GradientShare {
            term: name.to_string(),
            weighted_value: value,
            norm,
            groups,
        });
    }
    Ok(out)
}

/// `encoder`, `occupancy`, `decoder.trunk`, `decoder.head_points`, `decoder_points.trunk`...
fn param_group(name: &str) -> String {
    let mut parts = name.split('.');
    let first = parts.next().unwrap_or("");
    if first.starts_with("decoder") {
        match parts.next() {
            Some(second) => format!("{first}.{second}"),
            None => first.to_string(),
        }
    } else {
        first.to_string()
    }
}

/// Run the diagnosis on `split` of the prepared dataset `data`.
pub fn diagnose(vae: &Vae, data: &Path, split: &str, opts: &DiagnoseOptions) -> Result<Diagnosis> {
    let cfg = &vae.config;
    let gpu = vae.store.gpu().clone();
    let set = open_split(vae, data, split)?;
    let picked = pick_shapes(&set, opts.per_category);
    let bopts = BatchOptions {
        batch: 1,
        surface_samples: cfg.train.surface_samples,
        occupancy_points: cfg.train.occupancy_points,
        seed: opts.seed,
        shuffle: false,
        drop_last: false,
        occupancy_at_centres: cfg.train.occupancy_at_centres,
    };
    let run = ShapeRun {
        vae,
        set: &set,
        bopts: &bopts,
        metric: MetricOptions {
            samples: opts.metric_samples,
            ..Default::default()
        },
        metric_samples: opts.metric_samples,
        data,
        split,
    };
    let mut per_cat: BTreeMap<String, (Vec<ShapeDiagnosis>, [Vec<f64>; 4])> = BTreeMap::new();
    for (cat, idx) in &picked {
        for &i in idx {
            let (s, extra) = run.diagnose_shape(i, cat)?;
            let e = per_cat.entry(cat.clone()).or_default();
            for (all, more) in e.1.iter_mut().zip(extra) {
                all.extend(more);
            }
            e.0.push(s);
        }
    }
    let mut report = Diagnosis {
        split: split.to_string(),
        ..Default::default()
    };
    summarize_categories(&per_cat, &mut report);
    if opts.gradient_batch > 0 {
        let gb = BatchOptions {
            batch: opts.gradient_batch.min(set.len()),
            shuffle: true,
            ..bopts
        };
        let host = set.collate(&gb, LoaderPosition::default())?;
        let batch = VaeBatch::upload(&gpu, &host, cfg)?;
        report.gradients = gradient_shares(vae, &batch, opts.seed)?;
    }
    Ok(report)
}

/// `split` of `data`, refused when it was prepared at another resolution or K than the
/// VAE's.
fn open_split(vae: &Vae, data: &Path, split: &str) -> Result<SplitData> {
    let cfg = &vae.config;
    let set = SplitData::open(data, split)?;
    if set.grid_n() != cfg.grid_n || set.k() != cfg.k {
        return Err(Error::config(format!(
            "{}: the data is at {}³ with K = {}, the VAE ({}) wants {}³ with K = {}",
            data.display(),
            set.grid_n(),
            set.k(),
            cfg.name,
            cfg.grid_n,
            cfg.k
        )));
    }
    Ok(set)
}

/// The first `per_category` shapes of each category, in split order.
fn pick_shapes(set: &SplitData, per_category: usize) -> BTreeMap<String, Vec<usize>> {
    let mut picked: BTreeMap<String, Vec<usize>> = BTreeMap::new();
    for (i, r) in set.records().iter().enumerate() {
        let v = picked.entry(category_of(r)).or_default();
        if v.len() < per_category {
            v.push(i);
        }
    }
    picked
}

/// What the diagnosis of every shape shares.
struct ShapeRun<'a> {
    vae: &'a Vae,
    set: &'a SplitData,
    /// Batches of one shape, in split order.
    bopts: &'a BatchOptions,
    metric: MetricOptions,
    metric_samples: usize,
    data: &'a Path,
    split: &'a str,
}

impl ShapeRun<'_> {
    /// Shape `i` of the split (category `cat`): its figures, and its per-sample normal
    /// angles and offset coordinates, predicted and ground truth (pa, ga, po, go).
    fn diagnose_shape(&self, i: usize, cat: &str) -> Result<(ShapeDiagnosis, [Vec<f64>; 4])> {
        let (vae, cfg) = (self.vae, &self.vae.config);
        let (n, k) = (cfg.grid_n, cfg.k);
        let gpu = vae.store.gpu();
        let _g = no_grad();
        let rec = &self.set.records()[i];
        // The loader's batch order over the split is its sorted order with batch 1.
        let host = self.set.collate(
            self.bopts,
            LoaderPosition {
                epoch: 0,
                batch_in_epoch: i as u64,
            },
        )?;
        if host.shape_ids.first() != Some(&rec.meta.shape_id) {
            return Err(Error::input(format!(
                "{}: batch {i} of the {} split is not its record {i}",
                self.data.display(),
                self.split
            )));
        }
        let batch = VaeBatch::upload(gpu, &host, cfg)?;
        let (mu, _) = vae.encode(&batch.sdf, &Ctx::eval())?;
        let f = vae.decode_fields(&mu, &Ctx::eval())?.to_ponq(cfg)?;
        let pred = ops::qem_loss::qem_loss(&f.points, &f.normals, &f.quadrics, k, &batch.samples)?
            .to_vec()?;
        let [gp, gn, gq] = gt_fields(gpu, &[rec], n, k)?;
        let gt = ops::qem_loss::qem_loss(&gp, &gn, &gq, k, &batch.samples)?.to_vec()?;
        let logits = vae.occupancy.forward(&mu, &batch.occupancy)?;
        let bce = ops::bce_with_logits(&logits, &batch.occupancy_targets)?.to_vec()?[0] as f64;
        let (pa, po) =
            angles_and_offsets(&host, 0, n, k, &f.points.to_vec()?, &f.normals.to_vec()?);
        let (ga, go) = angles_and_offsets(&host, 0, n, k, &gp.to_vec()?, &gn.to_vec()?);
        let decoded = bridge::decode(vae, &mu)?;
        let d = &decoded[0];
        let (fp, fneg, tp) = occupancy_counts(&d.cell_logits, &host.occupancy);
        let reference = super::vae::reference_samples(rec, self.metric_samples);
        let (gt_mesh, _) = extract(&rec.ponq(), &ExtractOptions::default());
        let gm = metrics_against(&reference, &gt_mesh, &self.metric, 0);
        let mut s = ShapeDiagnosis {
            shape_id: rec.meta.shape_id.clone(),
            category: cat.to_string(),
            predicted_terms: [0, 1, 2, 3].map(|t| pred[t] as f64),
            gt_terms: [0, 1, 2, 3].map(|t| gt[t] as f64),
            occupancy_bce: bce,
            occ_fp: fp,
            occ_fn: fneg,
            occ_tp: tp,
            gt_chamfer: gm.chamfer,
            gt_normal_consistency: gm.normal_consistency,
            gt_f_score: gm.f_score,
            gt_components: check_mesh(&gt_mesh).components,
            chamfer: f64::INFINITY,
            ..Default::default()
        };
        // no active cell or an empty extraction: no reconstruction (Chamfer stays ∞)
        if !d.ponq.cells.is_empty() {
            let (mesh, _) = extract(&d.ponq, &ExtractOptions::default());
            if mesh.num_triangles() > 0 {
                let c = check_mesh(&mesh);
                let m = metrics_against(&reference, &mesh, &self.metric, 0);
                s.chamfer = m.chamfer;
                s.normal_consistency = m.normal_consistency;
                s.f_score = m.f_score;
                s.components = c.components;
                s.valid_solid = c.is_valid_solid();
            }
        }
        Ok((s, [pa, ga, po, go]))
    }
}

/// Cell centres' false positives, false negatives and true positives of D_occ's logits
/// against the occupancy targets.
fn occupancy_counts(logits: &[f32], targets: &[f32]) -> (usize, usize, usize) {
    let (mut fp, mut fneg, mut tp) = (0, 0, 0);
    for (l, t) in logits.iter().zip(targets) {
        match (*l > 0.0, *t > 0.5) {
            (true, false) => fp += 1,
            (false, true) => fneg += 1,
            (true, true) => tp += 1,
            _ => {}
        }
    }
    (fp, fneg, tp)
}

/// One category's row (or the row of all shapes): medians of the shapes' figures, the
/// occupancy IoU over all their cells, and the angle quantiles and offset histograms of
/// `extra` (pa, ga, po, go).
fn summarize(name: &str, shapes: &[&ShapeDiagnosis], extra: [&[f64]; 4]) -> CategoryDiagnosis {
    let col =
        |f: &dyn Fn(&ShapeDiagnosis) -> f64| -> Vec<f64> { shapes.iter().map(|s| f(s)).collect() };
    let terms = |gt: bool| {
        [0, 1, 2, 3].map(|t| {
            median(&col(&|s| {
                if gt {
                    s.gt_terms[t]
                } else {
                    s.predicted_terms[t]
                }
            }))
        })
    };
    let ch = median(&col(&|s| s.chamfer));
    let gch = median(&col(&|s| s.gt_chamfer));
    let ratios = col(&|s| s.chamfer / s.gt_chamfer);
    let (tp, fp, fneg) = shapes.iter().fold((0, 0, 0), |a, s| {
        (a.0 + s.occ_tp, a.1 + s.occ_fp, a.2 + s.occ_fn)
    });
    CategoryDiagnosis {
        category: name.to_string(),
        shapes: shapes.len(),
        predicted_terms: terms(false),
        gt_terms: terms(true),
        occupancy_bce: median(&col(&|s| s.occupancy_bce)),
        occupancy_iou: tp as f64 / (tp + fp + fneg).max(1) as f64,
        chamfer: ch,
        gt_chamfer: gch,
        chamfer_ratio: median(&ratios),
        normal_consistency: median(&col(&|s| s.normal_consistency)),
        gt_normal_consistency: median(&col(&|s| s.gt_normal_consistency)),
        f_score: median(&col(&|s| s.f_score)),
        gt_f_score: median(&col(&|s| s.gt_f_score)),
        extra_components: shapes
            .iter()
            .filter(|s| s.components > s.gt_components)
            .count(),
        valid_solids: shapes.iter().filter(|s| s.valid_solid).count(),
        predicted_angle: [quantile(extra[0], 0.5), quantile(extra[0], 0.9)],
        gt_angle: [quantile(extra[1], 0.5), quantile(extra[1], 0.9)],
        predicted_offsets: histogram(extra[2]),
        gt_offsets: histogram(extra[3]),
    }
}

/// The report's rows per category and over all shapes, and its shapes.
fn summarize_categories(
    per_cat: &BTreeMap<String, (Vec<ShapeDiagnosis>, [Vec<f64>; 4])>,
    report: &mut Diagnosis,
) {
    let mut all_extra: [Vec<f64>; 4] = Default::default();
    for (cat, (shapes, extra)) in per_cat {
        let refs: Vec<&ShapeDiagnosis> = shapes.iter().collect();
        report.categories.push(summarize(
            cat,
            &refs,
            [&extra[0], &extra[1], &extra[2], &extra[3]],
        ));
        for j in 0..4 {
            all_extra[j].extend_from_slice(&extra[j]);
        }
    }
    let all: Vec<ShapeDiagnosis> = per_cat.values().flat_map(|(s, _)| s.clone()).collect();
    let refs: Vec<&ShapeDiagnosis> = all.iter().collect();
    report.all = summarize(
        "all",
        &refs,
        [&all_extra[0], &all_extra[1], &all_extra[2], &all_extra[3]],
    );
    report.shapes = all;
}

/// The report as text tables.
pub fn format_report(d: &Diagnosis) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(s, "VAE diagnosis: {} on the {} split", d.weights, d.split);
    let _ = writeln!(
        s,
        "\nQEM terms at the prediction / at the ground-truth PoNQ (medians over shapes; the GT is each term's floor)"
    );
    let _ = writeln!(
        s,
        "{:<10} {:>6} {:>21} {:>19} {:>19} {:>21}",
        "category", "shapes", "point_plane", "normal", "quadric", "chamfer"
    );
    let rows: Vec<&CategoryDiagnosis> = d.categories.iter().chain([&d.all]).collect();
    for c in &rows {
        let _ = write!(s, "{:<10} {:>6}", c.category, c.shapes);
        for t in 0..4 {
            let _ = write!(
                s,
                "  {:.2e}/{:.2e} ({:>5.1}x)",
                c.predicted_terms[t],
                c.gt_terms[t],
                c.predicted_terms[t] / c.gt_terms[t]
            );
        }
        let _ = writeln!(s);
    }
    let _ = writeln!(s, "\nreconstruction against the outer-surface samples (medians), GT PoNQ's extraction in brackets");
    let _ = writeln!(
        s,
        "{:<10} {:>20} {:>7} {:>14} {:>14} {:>9} {:>12} {:>7} {:>8}",
        "category",
        "Chamfer² [GT]",
        "ratio",
        "normal cons.",
        "F@0.02",
        "occ IoU",
        "occ BCE",
        "valid",
        "extra cc"
    );
    for c in &rows {
        let _ = writeln!(
            s,
            "{:<10} {:>9.2e} [{:.2e}] {:>7.2} {:>5.3} [{:.3}] {:>5.3} [{:.3}] {:>9.4} {:>12.4} {:>3}/{:<3} {:>8}",
            c.category,
            c.chamfer,
            c.gt_chamfer,
            c.chamfer_ratio,
            c.normal_consistency,
            c.gt_normal_consistency,
            c.f_score,
            c.gt_f_score,
            c.occupancy_iou,
            c.occupancy_bce,
            c.valid_solids,
            c.shapes,
            c.extra_components
        );
    }
    let _ = writeln!(
        s,
        "\nsample normal to its assigned point's normal, degrees (median / p90), predicted [GT]"
    );
    for c in &rows {
        let _ = writeln!(
            s,
            "{:<10} {:>6.1} / {:>5.1}   [{:>5.1} / {:>5.1}]",
            c.category, c.predicted_angle[0], c.predicted_angle[1], c.gt_angle[0], c.gt_angle[1]
        );
    }
    let _ = writeln!(s, "\npoint offsets from the cell centre, |coordinate| in units of h/2 (fraction per bin), predicted / GT");
    let mut head = String::new();
    for w in OFFSET_EDGES.windows(2) {
        let _ = write!(head, " {:>11}", format!("{}-{}", w[0], w[1]));
    }
    let _ = writeln!(s, "{:<10}{head} {:>11}", "category", ">1");
    for c in &rows {
        let _ = write!(s, "{:<10}", c.category);
        for (p, g) in c.predicted_offsets.iter().zip(&c.gt_offsets) {
            let _ = write!(s, " {:>5.3}/{:<5.3}", p, g);
        }
        let _ = writeln!(s);
    }
    if !d.gradients.is_empty() {
        let groups: Vec<String> = {
            let mut g: Vec<String> = d
                .gradients
                .iter()
                .flat_map(|t| t.groups.keys().cloned())
                .collect();
            g.sort();
            g.dedup();
            g
        };
        let _ = writeln!(
            s,
            "\ngradient L2 norm of each weighted term (one training-mode batch), by parameter group"
        );
        let _ = write!(s, "{:<12} {:>10} {:>10}", "term", "value", "norm");
        for g in &groups {
            let _ = write!(s, " {:>20}", g);
        }
        let _ = writeln!(s);
        for t in &d.gradients {
            let _ = write!(
                s,
                "{:<12} {:>10.3e} {:>10.3e}",
                t.term, t.weighted_value, t.norm
            );
            for g in &groups {
                let _ = write!(s, " {:>20.3e}", t.groups.get(g).copied().unwrap_or(0.0));
            }
            let _ = writeln!(s);
        }
    }
    s
}
