//! The model configs, in one place: the VAE's (`tiny`, `small`, `paper`, `high`) and the
//! U-Net's with its diffusion schedule (`unet_tiny`, `unet_paper`, `unet_high`). They ship
//! as JSON files (src/model/configs/, compiled in), and any other file of the same schema
//! can be given by path; [`resolve`] reads either for every config type. Every number of
//! the architecture in docs/model.md is a value here, not a constant in code.
//!
//! A config file holds the architecture and the `train` section that the trainers read
//! (batch, learning rate, schedule): one file per run, so the section's types are declared
//! here with the rest of the schema, as plain data; what they mean is train/'s business.
use std::path::Path;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::ops;
use crate::{Error, Result};

/// A config type that ships built-ins and parses from JSON.
pub trait ModelConfig: Sized + DeserializeOwned + Serialize {
    /// What the config configures, for messages ("VAE", "U-Net").
    const WHAT: &'static str;
    /// The built-in configs: (name, JSON text).
    const BUILTIN: &'static [(&'static str, &'static str)];
    /// Another spelling accepted for a built-in name (the U-Net's `tiny` for `unet_tiny`).
    fn alias(name: &str) -> Option<String> {
        let _ = name;
        None
    }
    /// Every relation the networks rely on, with a message naming the field.
    fn validate(&self) -> Result<()>;
}

/// A built-in config by name (or one of its aliases) or a JSON file by path.
pub fn resolve<C: ModelConfig>(name_or_path: &str) -> Result<C> {
    let builtin = |n: &str| C::BUILTIN.iter().find(|(b, _)| *b == n).map(|(_, t)| *t);
    let text = builtin(name_or_path).or_else(|| C::alias(name_or_path).and_then(|a| builtin(&a)));
    if let Some(text) = text {
        return from_json::<C>(text)
            .map_err(|e| Error::config(format!("built-in config {name_or_path}: {e}")));
    }
    let path = Path::new(name_or_path);
    if !path.exists() {
        let names: Vec<&str> = C::BUILTIN.iter().map(|(n, _)| *n).collect();
        return Err(Error::config(format!(
            "{} config {name_or_path:?} is neither a built-in ({}) nor an existing file",
            C::WHAT,
            names.join(", ")
        )));
    }
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    from_json::<C>(&text).map_err(|e| Error::bad_file(path, e.to_string()))
}

/// Parse and validate.
pub fn from_json<C: ModelConfig>(text: &str) -> Result<C> {
    let c: C = serde_json::from_str(text)
        .map_err(|e| Error::config(format!("not a {} config: {e}", C::WHAT)))?;
    c.validate()?;
    Ok(c)
}

fn to_json<C: ModelConfig>(c: &C) -> String {
    serde_json::to_string(c).expect("plain JSON")
}

/// The built-in VAE configs, by name.
pub const VAE_BUILTIN: [(&str, &str); 4] = [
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
        resolve(name_or_path)
    }

    /// Parse and validate.
    pub fn from_json(text: &str) -> Result<VaeConfig> {
        from_json(text)
    }

    pub fn to_json(&self) -> String {
        to_json(self)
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

impl ModelConfig for VaeConfig {
    const WHAT: &'static str = "VAE";
    const BUILTIN: &'static [(&'static str, &'static str)] = &VAE_BUILTIN;
    fn validate(&self) -> Result<()> {
        VaeConfig::validate(self)
    }
}

/// How latents are mapped to the space the diffusion model works in (a field of the U-Net
/// config's `diffusion` section, `latent_norm`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LatentNorm {
    /// The paper's: each channel's training min / max to [-1, 1].
    #[default]
    MinMax,
    /// Each channel to zero mean and unit standard deviation over the training latents
    /// (as latent-diffusion models scale theirs). Min / max squeezes latents with long
    /// tails into a small standard deviation (0.26 on the shipped VAE's), which the
    /// linear β schedule drowns by t ≈ 100 of 1000; unit variance is what the schedule
    /// was made for.
    Standard,
}

impl LatentNorm {
    pub fn is_min_max(&self) -> bool {
        *self == LatentNorm::MinMax
    }
}

/// The built-in U-Net configs, by name (`unet_tiny` pairs with the VAE's `tiny`, ...).
pub const UNET_BUILTIN: [(&str, &str); 3] = [
    ("unet_tiny", include_str!("configs/unet_tiny.json")),
    ("unet_paper", include_str!("configs/unet_paper.json")),
    ("unet_high", include_str!("configs/unet_high.json")),
];

/// The noise schedule: linear β from `beta_start` to `beta_end` over `timesteps`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DiffusionConfig {
    pub timesteps: usize,
    pub beta_start: f64,
    pub beta_end: f64,
    /// How the latents are normalised before diffusion (`"min_max"`, the paper's and the
    /// default, or `"standard"`).
    #[serde(default)]
    pub latent_norm: LatentNorm,
    /// What the U-Net predicts (`"epsilon"`, the paper's and the default, or `"v"`).
    #[serde(default)]
    pub prediction: Prediction,
}

/// The U-Net's target. ε: the noise (the paper's). v = √ᾱ ε - √(1 - ᾱ) x_0 (Salimans &
/// Ho's v-prediction): x̂_0 = √ᾱ x_t - √(1 - ᾱ) v̂ has the error of v̂ times at most 1 at
/// every t, where ε-prediction's x̂_0 multiplies the error of ε̂ by √(1 - ᾱ)/√ᾱ (165 at
/// t = 999 of the default schedule); a network that has seen few steps gets the
/// noisiest steps of sampling far more right with v.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Prediction {
    #[default]
    Epsilon,
    V,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UnetTrainConfig {
    pub batch: usize,
    pub lr: f32,
    pub weight_decay: f32,
    pub warmup_steps: u64,
    pub max_steps: u64,
    pub clip: f32,
    pub ema_decay: f32,
    pub checkpoint_every: u64,
    pub keep_checkpoints: usize,
    /// Every this many steps, sample `sample_count` latents (DDIM, `sample_steps` steps,
    /// EMA weights), decode and extract them, and log the fraction of valid solids
    /// (0: never).
    pub sample_every: u64,
    pub sample_count: usize,
    pub sample_steps: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UnetConfig {
    pub name: String,
    pub base_channels: usize,
    /// Channels of level i = base × channel_mult[i]; each level after the first halves the
    /// side.
    pub channel_mult: Vec<usize>,
    /// ResBlocks per level on the way down (the way up has one per level plus the skip).
    pub res_blocks: usize,
    /// Self-attention at levels whose side is at most this, and in the middle.
    pub attention_max_side: usize,
    pub heads: usize,
    pub dropout: f32,
    /// The time embedding is `time_embed_mult × base_channels` wide.
    pub time_embed_mult: usize,
    pub diffusion: DiffusionConfig,
    pub train: UnetTrainConfig,
}

impl UnetConfig {
    /// A built-in config by name (`unet_tiny`, `unet_paper`, `unet_high`; `tiny`, `paper`,
    /// `high` are accepted for them) or a JSON file by path.
    pub fn resolve(name_or_path: &str) -> Result<UnetConfig> {
        resolve(name_or_path)
    }

    pub fn from_json(text: &str) -> Result<UnetConfig> {
        from_json(text)
    }

    pub fn to_json(&self) -> String {
        to_json(self)
    }

    pub fn time_embed_dim(&self) -> usize {
        self.time_embed_mult * self.base_channels
    }

    pub fn level_channels(&self) -> Vec<usize> {
        self.channel_mult
            .iter()
            .map(|m| m * self.base_channels)
            .collect()
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::config(format!("U-Net config {}: {m}", self.name)));
        if self.channel_mult.is_empty() || self.channel_mult.contains(&0) {
            return bad("channel_mult needs one positive entry per level".into());
        }
        if self.base_channels < 2 || self.base_channels % 2 != 0 {
            return bad(format!(
                "base_channels {} must be even (the sinusoidal embedding has base_channels entries)",
                self.base_channels
            ));
        }
        if self.res_blocks == 0 || self.heads == 0 || self.time_embed_mult == 0 {
            return bad("res_blocks, heads and time_embed_mult must be positive".into());
        }
        for c in self.level_channels() {
            if c % crate::nn::layers::groups_for(c) != 0 {
                return bad(format!("{c} channels do not split into GroupNorm groups"));
            }
            if c % self.heads != 0 || c / self.heads > ops::attention::MAX_HEAD_DIM {
                return bad(format!(
                    "{c} channels in {} heads: the heads must divide the channels with at most {} each",
                    self.heads,
                    ops::attention::MAX_HEAD_DIM
                ));
            }
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad(format!("dropout {} must be in [0, 1)", self.dropout));
        }
        let d = &self.diffusion;
        if d.timesteps < 2
            || !(0.0 < d.beta_start && d.beta_start <= d.beta_end && d.beta_end < 1.0)
        {
            return bad("diffusion: need timesteps >= 2 and 0 < beta_start <= beta_end < 1".into());
        }
        let t = &self.train;
        if t.batch == 0 || !(t.lr > 0.0) || !(t.clip > 0.0) || !(0.0..1.0).contains(&t.ema_decay) {
            return bad("train: need batch > 0, lr > 0, clip > 0, 0 <= ema_decay < 1".into());
        }
        if t.sample_every > 0 && (t.sample_count == 0 || t.sample_steps == 0) {
            return bad("train: sample_every needs sample_count and sample_steps > 0".into());
        }
        Ok(())
    }

    /// Check that a latent grid `channels × side³` fits this U-Net (one halving per level).
    pub fn check_latent(&self, channels: usize, side: usize) -> Result<()> {
        let halvings = self.channel_mult.len() - 1;
        if channels == 0 || side == 0 || side % (1 << halvings) != 0 {
            return Err(Error::config(format!(
                "U-Net config {}: a {channels} × {side}³ latent does not halve {halvings} times \
                 (pick a config with fewer levels)",
                self.name
            )));
        }
        Ok(())
    }

    /// The architecture part (what must match to load weights).
    pub fn architecture(&self) -> serde_json::Value {
        let mut v = serde_json::to_value(self).expect("plain JSON");
        if let Some(o) = v.as_object_mut() {
            o.remove("train");
            o.remove("name");
            o.remove("diffusion");
        }
        v
    }
}

impl ModelConfig for UnetConfig {
    const WHAT: &'static str = "U-Net";
    const BUILTIN: &'static [(&'static str, &'static str)] = &UNET_BUILTIN;
    fn alias(name: &str) -> Option<String> {
        Some(format!("unet_{name}"))
    }
    fn validate(&self) -> Result<()> {
        UnetConfig::validate(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn builtins_parse_and_validate() {
        for (name, _) in VAE_BUILTIN {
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
