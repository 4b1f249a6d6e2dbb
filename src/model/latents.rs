//! The latent cache: μ of z for every shape of a prepared split, encoded once by a trained
//! VAE, with the per-channel min / max over the training split (the paper's normalisation
//! to [-1, 1]; the statistics travel in every later checkpoint and in the bundle).
//!
//! On disk: `DIR/latents.safetensors` with the tensor `latents [N, c, n, n, n]` (raw μ),
//! `stats.min` / `stats.max` `[c]`, and metadata `shape_ids` and `categories` (JSON lists,
//! one per row), `vae` (the VAE file's FNV-1a hash, so a cache is reused only for the VAE
//! that wrote it).
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::data::batch::{BatchOptions, LoaderPosition, SplitData};
use crate::model::config::LatentNorm;
use crate::model::Vae;
use crate::nn::{Checkpoint, Ctx};
use crate::tensor::{no_grad, Tensor};
use crate::{Error, Result};

pub const CACHE_FILE: &str = "latents.safetensors";
pub const KIND_LATENTS: &str = "latents";

/// Per-channel statistics of the training latents and the normalisation they define.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LatentStats {
    pub min: Vec<f32>,
    pub max: Vec<f32>,
    /// Files written before the field existed are min / max (and min / max files are
    /// written as they were).
    #[serde(default, skip_serializing_if = "LatentNorm::is_min_max")]
    pub norm: LatentNorm,
    /// Per-channel mean and standard deviation (only with [`LatentNorm::Standard`]).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub mean: Vec<f32>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub std: Vec<f32>,
}

impl LatentStats {
    /// Min / max over `data [N, c, rest]` (flat, channel-major per row).
    pub fn of(data: &[f32], rows: usize, channels: usize) -> Result<LatentStats> {
        if rows == 0 || channels == 0 || data.len() % (rows * channels) != 0 {
            return Err(Error::input(
                "latent statistics of an empty or ragged cache",
            ));
        }
        let per = data.len() / (rows * channels);
        let mut min = vec![f32::INFINITY; channels];
        let mut max = vec![f32::NEG_INFINITY; channels];
        for (i, v) in data.iter().enumerate() {
            let ch = (i / per) % channels;
            min[ch] = min[ch].min(*v);
            max[ch] = max[ch].max(*v);
        }
        Ok(LatentStats {
            min,
            max,
            norm: LatentNorm::MinMax,
            mean: Vec::new(),
            std: Vec::new(),
        })
    }

    /// The statistics of `data` for normalisation `norm` (mean and standard deviation in
    /// f64, only for [`LatentNorm::Standard`]).
    pub fn of_with(
        data: &[f32],
        rows: usize,
        channels: usize,
        norm: LatentNorm,
    ) -> Result<LatentStats> {
        let mut s = LatentStats::of(data, rows, channels)?;
        s.norm = norm;
        if norm == LatentNorm::Standard {
            let per = data.len() / (rows * channels);
            let mut sum = vec![0f64; channels];
            let mut sq = vec![0f64; channels];
            for (i, &v) in data.iter().enumerate() {
                let ch = (i / per) % channels;
                sum[ch] += v as f64;
                sq[ch] += v as f64 * v as f64;
            }
            let count = (rows * per) as f64;
            s.mean = sum.iter().map(|t| (t / count) as f32).collect();
            s.std = sum
                .iter()
                .zip(&sq)
                .map(|(t, q)| {
                    let m = t / count;
                    ((q / count - m * m).max(0.0).sqrt()) as f32
                })
                .collect();
        }
        Ok(s)
    }

    /// Per channel `(offset, scale)`: normalised = (z - offset) · scale. Min / max:
    /// scale 2 / (max - min), offset the midpoint (a constant channel gets scale 1 and
    /// offset min + 1, so it maps to -1 and back); standard: offset the mean, scale
    /// 1 / std (1 for a constant channel).
    fn affine(&self) -> (Vec<f32>, Vec<f32>) {
        match self.norm {
            LatentNorm::MinMax => {
                let scale: Vec<f32> = self
                    .min
                    .iter()
                    .zip(&self.max)
                    .map(|(lo, hi)| if hi > lo { 2.0 / (hi - lo) } else { 1.0 })
                    .collect();
                let offset = self
                    .min
                    .iter()
                    .zip(&scale)
                    .map(|(lo, s)| lo + 1.0 / s)
                    .collect();
                (offset, scale)
            }
            LatentNorm::Standard => {
                let scale = self
                    .std
                    .iter()
                    .map(|&s| if s > 0.0 { 1.0 / s } else { 1.0 })
                    .collect();
                (self.mean.clone(), scale)
            }
        }
    }

    /// The per-channel range of the training latents in the normalised space (`[-1, 1]`
    /// for min / max): what a sampler may clip its estimate of x_0 to.
    pub fn normalized_range(&self) -> (Vec<f32>, Vec<f32>) {
        let (offset, scale) = self.affine();
        let lo = (0..self.min.len())
            .map(|c| (self.min[c] - offset[c]) * scale[c])
            .collect();
        let hi = (0..self.min.len())
            .map(|c| (self.max[c] - offset[c]) * scale[c])
            .collect();
        (lo, hi)
    }

    /// Host rows `[.., c, plane]` → the normalised space (the training data, prepared
    /// once like the VAE's SDF band).
    pub fn normalize_host(&self, data: &[f32], plane: usize) -> Vec<f32> {
        let c = self.min.len();
        let (offset, scale) = self.affine();
        data.iter()
            .enumerate()
            .map(|(i, &v)| {
                let ch = (i / plane.max(1)) % c;
                (v - offset[ch]) * scale[ch]
            })
            .collect()
    }

    /// GPU `[B, c, ...]` in the normalised space → latents: `x / scale + offset`.
    pub fn denormalize(&self, x: &Tensor) -> Result<Tensor> {
        let c = self.min.len();
        if x.rank() < 2 || x.shape()[1] != c {
            return Err(Error::shape(format!(
                "latent statistics of {c} channels for a tensor {:?}",
                x.shape()
            )));
        }
        let mut bshape = vec![1usize; x.rank()];
        bshape[1] = c;
        let (offset, scale) = self.affine();
        let inv: Vec<f32> = scale.iter().map(|s| 1.0 / s).collect();
        let inv = Tensor::from_vec(x.gpu(), &bshape, inv)?;
        let offset = Tensor::from_vec(x.gpu(), &bshape, offset)?;
        x.mul(&inv)?.add(&offset)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("plain JSON")
    }

    pub fn from_json(text: &str, file: &Path) -> Result<LatentStats> {
        let s: LatentStats = serde_json::from_str(text)
            .map_err(|e| Error::bad_file(file, format!("latent statistics: {e}")))?;
        let c = s.min.len();
        let standard_ok = s.mean.len() == c && s.std.len() == c;
        if s.norm == LatentNorm::Standard && !standard_ok {
            return Err(Error::bad_file(
                file,
                "standard latent normalisation without a mean and std per channel",
            ));
        }
        if s.max.len() != c || c == 0 {
            return Err(Error::bad_file(
                file,
                "latent statistics of mismatched length",
            ));
        }
        Ok(s)
    }
}

/// The latents of one split, raw, with their statistics and labels.
#[derive(Clone, Debug)]
pub struct LatentCache {
    pub path: PathBuf,
    pub channels: usize,
    pub side: usize,
    /// `[N, c, n, n, n]` raw μ.
    pub data: Vec<f32>,
    pub shape_ids: Vec<String>,
    /// Category per row (`None`: the manifest has none).
    pub categories: Vec<Option<String>>,
    pub stats: LatentStats,
    /// FNV-1a of the VAE file that encoded them.
    pub vae_hash: String,
}

impl LatentCache {
    pub fn len(&self) -> usize {
        self.shape_ids.len()
    }
    pub fn is_empty(&self) -> bool {
        self.shape_ids.is_empty()
    }
    pub fn per_row(&self) -> usize {
        self.channels * self.side.pow(3)
    }
    /// The sorted distinct categories (the label vocabulary; empty when any row has none).
    pub fn labels(&self) -> Vec<String> {
        if self.categories.iter().any(Option::is_none) {
            return Vec::new();
        }
        let mut l: Vec<String> = self.categories.iter().flatten().cloned().collect();
        l.sort();
        l.dedup();
        l
    }

    /// Encode every shape of `data` (μ, eval mode) with `vae`, batches of `batch`.
    pub fn encode(
        vae: &Vae,
        data: &SplitData,
        vae_hash: &str,
        batch: usize,
    ) -> Result<LatentCache> {
        let _g = no_grad();
        let cfg = &vae.config;
        if data.grid_n() != cfg.grid_n || data.k() != cfg.k {
            return Err(Error::config(format!(
                "{}: the data is prepared at {}³ with K = {}, the VAE {} needs {}³ with K = {}",
                data.dir().display(),
                data.grid_n(),
                data.k(),
                cfg.name,
                cfg.grid_n,
                cfg.k
            )));
        }
        let opts = BatchOptions {
            batch: batch.max(1),
            surface_samples: 1,
            occupancy_points: 1,
            seed: 0,
            shuffle: false,
            drop_last: false,
            occupancy_at_centres: false,
        };
        let gpu = vae.store.gpu();
        let m = cfg.grid_n + 1;
        let mut out = LatentCache {
            path: PathBuf::new(),
            channels: cfg.latent_channels,
            side: cfg.latent_n,
            data: Vec::new(),
            shape_ids: Vec::new(),
            categories: Vec::new(),
            stats: LatentStats::default(),
            vae_hash: vae_hash.to_string(),
        };
        let batches = data.batches_per_epoch(&opts);
        for i in 0..batches {
            let host = data.collate(
                &opts,
                LoaderPosition {
                    epoch: 0,
                    batch_in_epoch: i,
                },
            )?;
            let sdf = Tensor::from_slice(gpu, &[host.batch, 1, m, m, m], &host.sdf)?;
            let (mu, _) = vae.encode(&sdf, &Ctx::eval())?;
            let v = mu.to_vec()?;
            if let Some(bad) = v.iter().find(|x| !x.is_finite()) {
                return Err(Error::input(format!(
                    "the VAE encoder produced {bad} on {}: the weights are broken",
                    host.shape_ids.join(", ")
                )));
            }
            out.data.extend(v);
            for id in &host.shape_ids {
                let rec = data
                    .records()
                    .iter()
                    .find(|r| &r.meta.shape_id == id)
                    .ok_or_else(|| Error::input(format!("batch names unknown shape {id}")))?;
                out.categories.push(rec.meta.category.clone());
                out.shape_ids.push(id.clone());
            }
        }
        out.stats = LatentStats::of(&out.data, out.len(), out.channels)?;
        Ok(out)
    }

    /// Write `dir/latents.safetensors` (atomic).
    pub fn save(&mut self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let path = dir.join(CACHE_FILE);
        let mut meta = BTreeMap::new();
        meta.insert("kind".into(), KIND_LATENTS.into());
        meta.insert(
            "shape_ids".into(),
            serde_json::to_string(&self.shape_ids).expect("plain JSON"),
        );
        meta.insert(
            "categories".into(),
            serde_json::to_string(&self.categories).expect("plain JSON"),
        );
        meta.insert("vae".into(), self.vae_hash.clone());
        let c = self.channels;
        let n = self.side;
        let rows = self.len();
        let shape = [rows, c, n, n, n];
        let tensors: Vec<(&str, &[usize], &[f32])> = vec![
            ("latents", &shape, &self.data),
            ("stats.min", &shape[1..2], &self.stats.min),
            ("stats.max", &shape[1..2], &self.stats.max),
        ];
        let bytes = crate::nn::checkpoint::to_bytes(&tensors, &self.stats.to_json(), &meta)
            .map_err(|e| e.in_file(&path))?;
        crate::error::write_atomic(&path, &bytes)?;
        self.path = path;
        Ok(())
    }

    /// Read `dir/latents.safetensors` (or the file itself when given a file).
    pub fn load(dir_or_file: &Path) -> Result<LatentCache> {
        let path = if dir_or_file.is_dir() {
            dir_or_file.join(CACHE_FILE)
        } else {
            dir_or_file.to_path_buf()
        };
        let ck = Checkpoint::read(&path)?;
        if ck.metadata.get("kind").map(String::as_str) != Some(KIND_LATENTS) {
            return Err(Error::bad_file(&path, "not a qemesh latent cache"));
        }
        let t = ck
            .tensors
            .get("latents")
            .ok_or_else(|| Error::bad_file(&path, "no tensor 'latents'"))?;
        if t.shape.len() != 5 || t.shape[2] != t.shape[3] || t.shape[3] != t.shape[4] {
            return Err(Error::bad_file(
                &path,
                format!("latents of shape {:?}, expected [N, c, n, n, n]", t.shape),
            ));
        }
        let (rows, c, n) = (t.shape[0], t.shape[1], t.shape[2]);
        let json = |k: &str| -> Result<&String> {
            ck.metadata
                .get(k)
                .ok_or_else(|| Error::bad_file(&path, format!("metadata key {k:?} is missing")))
        };
        let shape_ids: Vec<String> = serde_json::from_str(json("shape_ids")?)
            .map_err(|e| Error::bad_file(&path, format!("shape_ids: {e}")))?;
        let categories: Vec<Option<String>> = serde_json::from_str(json("categories")?)
            .map_err(|e| Error::bad_file(&path, format!("categories: {e}")))?;
        if shape_ids.len() != rows || categories.len() != rows || rows == 0 {
            return Err(Error::bad_file(
                &path,
                format!(
                    "{rows} latents but {} shape ids and {} categories",
                    shape_ids.len(),
                    categories.len()
                ),
            ));
        }
        let stats = LatentStats {
            min: ck.get("stats.min", &[c])?.to_vec(),
            max: ck.get("stats.max", &[c])?.to_vec(),
            ..Default::default()
        };
        Ok(LatentCache {
            path: path.clone(),
            channels: c,
            side: n,
            data: t.data.clone(),
            shape_ids,
            categories,
            stats,
            vae_hash: json("vae")?.clone(),
        })
    }
}

/// FNV-1a of a file's bytes, as hex (which VAE a cache or a run belongs to).
pub fn file_hash(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    Ok(format!("{:016x}", crate::geometry::rng::fnv1a64(&bytes)))
}
