//! VAE configs: `tiny`, `small`, `paper`, `high` ship as JSON files (src/model/configs/,
//! compiled in), and any other file of the same schema can be given by path. Every number
//! of the architecture in docs/model.md is a value here, not a constant in code.
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// The built-in configs, by name.
pub const BUILTIN: [(&str, &str); 4] = [
    ("tiny", include_str!("configs/tiny.json")),
    ("small", include_str!("configs/small.json")),
    ("paper", include_str!("configs/paper.json")),
    ("high", include_str!("configs/high.json")),
];

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderConfig {
    /// Channels of the k2 stem conv (SDF corners → cells).
    pub stem: usize,
    /// One entry per Down: `[channels after the Down, ResBlocks after it]`.
    pub levels: Vec<[usize; 2]>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DecoderConfig {
    /// One upsampling trunk with three heads (tiny) or three separate decoders (paper).
    pub shared_trunk: bool,
    /// Channels per stage: stage 0 is `Conv3(c → channels[0])` at the latent resolution,
    /// each later stage an `Up` to the next value.
    pub channels: Vec<usize>,
    /// ResBlocks after each stage (same length as `channels`).
    pub res_blocks: Vec<usize>,
    /// How D_Q's six channels per point become the PSD block A (absent: cholesky, the
    /// parameterization of every config before `square` existed).
    #[serde(default, skip_serializing_if = "QuadricParam::is_cholesky")]
    pub quadric: QuadricParam,
}

/// D_Q's output parameterization (`ops::ponq_head`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum QuadricParam {
    /// A = L Lᵀ, L lower-triangular with a softplus diagonal (docs/model.md).
    #[default]
    Cholesky,
    /// A = S S, S symmetric: continuous in A, where the Cholesky factor of a rank-1 block
    /// is not (docs/vae-diagnosis.md).
    Square,
}

impl QuadricParam {
    fn is_cholesky(&self) -> bool {
        *self == QuadricParam::Cholesky
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OccupancyConfig {
    /// Width of the hidden layers.
    pub hidden: usize,
    /// Hidden layers (each Linear → LeakyReLU); a last Linear gives the logit.
    pub layers: usize,
    /// LeakyReLU slope.
    pub slope: f32,
}

/// Loss weights (docs/representation.md: L_cd 100, L_v̂ 100, L_n 0.1, L_Q 0.1;
/// docs/model.md: KL 1e-6).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossWeights {
    pub point_plane: f32,
    pub chamfer: f32,
    pub normal: f32,
    pub quadric: f32,
    pub occupancy: f32,
    pub kl: f32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub batch: usize,
    pub lr: f32,
    /// The cosine schedule ends here.
    pub min_lr: f32,
    pub weight_decay: f32,
    pub warmup_steps: u64,
    pub max_steps: u64,
    pub clip: f32,
    /// Surface samples and occupancy points per shape per step.
    pub surface_samples: usize,
    pub occupancy_points: usize,
    pub checkpoint_every: u64,
    /// Rolling checkpoints kept besides `best` and `last`.
    pub keep_checkpoints: usize,
    /// Test shapes decoded and extracted per validation.
    pub validate_shapes: usize,
    /// Ask D_occ at the centre of each query point's cell in training, where inference
    /// asks it (`data::batch::BatchOptions::occupancy_at_centres`). Absent: false.
    #[serde(default)]
    pub occupancy_at_centres: bool,
    /// Decay of an exponential moving average of the weights, updated after every step;
    /// validation, `best` and `RUN_DIR/vae.safetensors` then use the averaged weights,
    /// which do not jump with the last few batches. Absent or 0: no average.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub ema_decay: f32,
}

fn is_zero(v: &f32) -> bool {
    *v == 0.0
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VaeConfig {
    pub name: String,
    /// Cells per side N (the SDF input has N + 1 corners per side).
    pub grid_n: usize,
    /// PoNQ points per cell.
    pub k: usize,
    /// Latent grid z: `latent_channels × latent_n³`.
    pub latent_channels: usize,
    pub latent_n: usize,
    pub encoder: EncoderConfig,
    pub decoder: DecoderConfig,
    pub occupancy: OccupancyConfig,
    pub loss: LossWeights,
    pub train: TrainConfig,
}

impl VaeConfig {
    /// A built-in config by name (`tiny`, `small`, `paper`, `high`) or a JSON file by path.
    pub fn resolve(name_or_path: &str) -> Result<VaeConfig> {
        if let Some((_, text)) = BUILTIN.iter().find(|(n, _)| *n == name_or_path) {
            return VaeConfig::from_json(text)
                .map_err(|e| Error::config(format!("built-in config {name_or_path}: {e}")));
        }
        let path = Path::new(name_or_path);
        if !path.exists() {
            let names: Vec<&str> = BUILTIN.iter().map(|(n, _)| *n).collect();
            return Err(Error::config(format!(
                "config {name_or_path:?} is neither a built-in ({}) nor an existing file",
                names.join(", ")
            )));
        }
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        VaeConfig::from_json(&text).map_err(|e| Error::bad_file(path, e.to_string()))
    }

    /// Parse and validate.
    pub fn from_json(text: &str) -> Result<VaeConfig> {
        let c: VaeConfig = serde_json::from_str(text)
            .map_err(|e| Error::config(format!("not a VAE config: {e}")))?;
        c.validate()?;
        Ok(c)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("plain JSON")
    }

    /// Every relation the networks rely on, with a message naming the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::config(format!("config {}: {m}", self.name)));
        if !(1..=8).contains(&self.k) {
            return bad(format!("k = {} must be in 1..=8", self.k));
        }
        if self.latent_channels == 0 || self.latent_n == 0 || self.grid_n == 0 {
            return bad("grid_n, latent_n and latent_channels must be positive".into());
        }
        let downs = self.encoder.levels.len();
        if self.latent_n << downs != self.grid_n {
            return bad(format!(
                "grid_n {} must be latent_n {} × 2^{} (one halving per encoder level)",
                self.grid_n, self.latent_n, downs
            ));
        }
        if self.decoder.channels.len() != downs + 1 {
            return bad(format!(
                "decoder.channels has {} stages; {} encoder levels need {} (one Up per level)",
                self.decoder.channels.len(),
                downs,
                downs + 1
            ));
        }
        if self.decoder.res_blocks.len() != self.decoder.channels.len() {
            return bad("decoder.res_blocks must have one entry per decoder stage".into());
        }
        let chans = std::iter::once(self.encoder.stem)
            .chain(self.encoder.levels.iter().map(|l| l[0]))
            .chain(self.decoder.channels.iter().copied());
        for c in chans {
            if c == 0 || (c >= 4 && c % crate::nn::layers::groups_for(c) != 0) {
                return bad(format!(
                    "channel count {c} does not split into GroupNorm groups"
                ));
            }
        }
        if self.occupancy.hidden == 0 || self.occupancy.layers == 0 {
            return bad("occupancy.hidden and occupancy.layers must be positive".into());
        }
        let t = &self.train;
        if t.batch == 0 || t.surface_samples == 0 || t.occupancy_points == 0 {
            return bad(
                "train.batch, surface_samples and occupancy_points must be positive".into(),
            );
        }
        if !(t.lr > 0.0 && t.min_lr >= 0.0 && t.min_lr <= t.lr && t.clip > 0.0) {
            return bad("train: need lr > 0, 0 <= min_lr <= lr, clip > 0".into());
        }
        if !(0.0..1.0).contains(&t.ema_decay) {
            return bad(format!(
                "train.ema_decay = {} must lie in [0, 1) (0: no weight average)",
                t.ema_decay
            ));
        }
        let w = &self.loss;
        for (n, v) in [
            ("point_plane", w.point_plane),
            ("chamfer", w.chamfer),
            ("normal", w.normal),
            ("quadric", w.quadric),
            ("occupancy", w.occupancy),
            ("kl", w.kl),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(format!("loss.{n} = {v} must be finite and >= 0"));
            }
        }
        Ok(())
    }

    /// Occupancy decoder inputs: 7 trilinear taps of z plus xyz.
    pub fn occupancy_inputs(&self) -> usize {
        7 * self.latent_channels + 3
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn builtins_parse_and_validate() {
        for (name, _) in BUILTIN {
            let c = VaeConfig::resolve(name).unwrap();
            assert_eq!(c.name, name);
        }
        let tiny = VaeConfig::resolve("tiny").unwrap();
        assert_eq!((tiny.grid_n, tiny.k, tiny.latent_n), (32, 2, 8));
        assert_eq!(tiny.occupancy_inputs(), 59);
    }
    #[test]
    fn wrong_configs_are_named() {
        let mut c = VaeConfig::resolve("tiny").unwrap();
        c.latent_n = 4;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("grid_n 32 must be latent_n 4"), "{e}");
        let e = VaeConfig::resolve("no-such-config")
            .unwrap_err()
            .to_string();
        assert!(e.contains("neither a built-in"), "{e}");
        let e = VaeConfig::from_json("{\"name\": 3}")
            .unwrap_err()
            .to_string();
        assert!(e.contains("not a VAE config"), "{e}");
    }
}
