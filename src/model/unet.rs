//! The latent-diffusion 3D U-Net of docs/model.md (LAS-Diffusion style): ε̂ or v̂ (the
//! config's `diffusion.prediction`) of (z_t, t [, label]) on the VAE's latent grid
//! `[B, c, n, n, n]`.
//!
//! `conv_in` → per level: a [`TimeResBlock`] (+ [`AttentionBlock`] at sides ≤
//! `attention_max_side`), a skip, a stride-2 `Down` except at the last level → middle:
//! ResBlock, attention, ResBlock → per level back up: concat the skip, a ResBlock (+
//! attention), nearest `Up` + conv except at the top → GroupNorm, SiLU, zero-initialised
//! `conv_out`. The time embedding is sinusoidal → Linear → SiLU → Linear (`time_embed_mult`
//! × base); a label embedding (one row per category plus a last, null row) is added to it.
//!
//! Parameter names follow the module tree: `time_embed.0.weight`, `label_emb.weight`,
//! `down.0.res.conv1.weight`, `down.0.attn.qkv.weight`, `mid.res1.time_emb_proj.bias`,
//! `up.1.res.skip.weight`, `conv_out.bias`, ...
use std::sync::atomic::{AtomicU64, Ordering};

use crate::gpu::Gpu;
use crate::model::config::UnetConfig;
use crate::nn::layers::{Conv3d, ConvSpec, Down, GroupNorm, Linear, Up};
use crate::nn::{Ctx, Init, VarPath, VarStore};
use crate::ops;
use crate::tensor::Tensor;
use crate::{Error, Result};

/// A `Linear` whose weight and bias start at zero (the output projection of attention, so
/// a fresh block is the identity).
fn zero_linear(p: &VarPath, in_f: usize, out_f: usize) -> Result<Linear> {
    Ok(Linear {
        weight: p.var("weight", &[out_f, in_f], Init::ZEROS)?,
        bias: Some(p.var("bias", &[out_f], Init::ZEROS)?),
    })
}

/// ResBlock with time embedding: `h = Conv3(SiLU(GN(x))) + Linear(SiLU(temb))`,
/// `h = Conv3(Dropout(SiLU(GN(h))))` (zero-initialised), `skip(x) + h` (skip: a 1×1 conv
/// where the channels change).
#[derive(Debug)]
pub struct TimeResBlock {
    pub norm1: GroupNorm,
    pub conv1: Conv3d,
    pub time_emb_proj: Linear,
    pub norm2: GroupNorm,
    pub conv2: Conv3d,
    pub skip: Option<Conv3d>,
    pub dropout: f32,
    /// This block's random stream in a pass ([`Ctx::stream`]).
    pub stream: u64,
}

/// A [`TimeResBlock`]'s shape: `c_in → c_out` channels, a `temb`-wide time embedding, the
/// dropout rate and the block's random stream ([`Ctx::stream`]).
#[derive(Clone, Copy, Debug)]
pub struct TimeResSpec {
    pub c_in: usize,
    pub c_out: usize,
    pub temb: usize,
    pub dropout: f32,
    pub stream: u64,
}

impl TimeResBlock {
    pub fn new(p: &VarPath, spec: TimeResSpec) -> Result<TimeResBlock> {
        let TimeResSpec {
            c_in,
            c_out,
            temb,
            dropout,
            stream,
        } = spec;
        Ok(TimeResBlock {
            norm1: GroupNorm::for_channels(&p.pp("norm1"), c_in)?,
            conv1: Conv3d::new(&p.pp("conv1"), ConvSpec::same3(c_in, c_out))?,
            time_emb_proj: Linear::new(&p.pp("time_emb_proj"), temb, c_out)?,
            norm2: GroupNorm::for_channels(&p.pp("norm2"), c_out)?,
            conv2: Conv3d::zeros(&p.pp("conv2"), ConvSpec::same3(c_out, c_out))?,
            skip: if c_in == c_out {
                None
            } else {
                Some(Conv3d::new(
                    &p.pp("skip"),
                    ConvSpec::pointwise(c_in, c_out),
                )?)
            },
            dropout,
            stream,
        })
    }

    /// `temb_act` is SiLU(temb) `[B, temb]`, computed once per pass.
    pub fn forward(&self, x: &Tensor, temb_act: &Tensor, ctx: &Ctx) -> Result<Tensor> {
        let b = x.shape()[0];
        let co = self.conv1.c_out();
        let t = self
            .time_emb_proj
            .forward(temb_act)?
            .reshape(&[b, co, 1, 1, 1])?;
        let h = self.conv1.forward(&self.norm1.forward_silu(x)?)?.add(&t)?;
        let mut h = self.norm2.forward_silu(&h)?;
        if ctx.train && self.dropout > 0.0 {
            // ops::diffusion::dropout's mask, drawn for the pass's rows of the whole batch
            let u = ctx.uniform_rows(h.gpu(), h.shape(), self.stream)?;
            h = h.mul(&ops::diffusion::dropout_mask(&u, self.dropout)?)?;
        }
        let h = self.conv2.forward(&h)?;
        match &self.skip {
            Some(s) => s.forward(x)?.add(&h),
            None => x.add(&h),
        }
    }
}

/// Self-attention over the voxels of a `[B, C, X, Y, Z]` tensor, channels-first in and
/// out (the permutes are this block's): `x + proj_out(attn(qkv(GN(x))))`, `proj_out`
/// zero-initialised.
#[derive(Debug)]
pub struct AttentionBlock {
    pub norm: GroupNorm,
    pub qkv: Linear,
    pub proj_out: Linear,
    pub heads: usize,
}

impl AttentionBlock {
    pub fn new(p: &VarPath, channels: usize, heads: usize) -> Result<AttentionBlock> {
        Ok(AttentionBlock {
            norm: GroupNorm::for_channels(&p.pp("norm"), channels)?,
            qkv: Linear::new(&p.pp("qkv"), channels, 3 * channels)?,
            proj_out: zero_linear(&p.pp("proj_out"), channels, channels)?,
            heads,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let s = x.shape().to_vec();
        let (b, c) = (s[0], s[1]);
        let n: usize = s[2..].iter().product();
        let tokens = self
            .norm
            .forward(x)?
            .reshape(&[b, c, n])?
            .permute(&[0, 2, 1])?;
        let qkv = self.qkv.forward(&tokens)?;
        let (q, k, v) = (
            qkv.narrow(2, 0, c)?,
            qkv.narrow(2, c, c)?,
            qkv.narrow(2, 2 * c, c)?,
        );
        let a = ops::attention(&q, &k, &v, self.heads)?;
        let h = self
            .proj_out
            .forward(&a)?
            .permute(&[0, 2, 1])?
            .reshape(&s)?;
        x.add(&h)
    }
}

/// One level on the way down.
#[derive(Debug)]
pub struct DownLevel {
    pub res: Vec<TimeResBlock>,
    pub attn: Option<AttentionBlock>,
    pub down: Option<Down>,
}

/// One level on the way up.
#[derive(Debug)]
pub struct UpLevel {
    pub res: TimeResBlock,
    pub attn: Option<AttentionBlock>,
    pub up: Option<Up>,
}

#[derive(Debug)]
pub struct Middle {
    pub res1: TimeResBlock,
    pub attn: AttentionBlock,
    pub res2: TimeResBlock,
}

/// The denoising network (ε- or v-prediction, as its config says) on one parameter store.
#[derive(Debug)]
pub struct Unet {
    pub config: UnetConfig,
    pub store: VarStore,
    pub latent_channels: usize,
    pub latent_n: usize,
    /// Categories of the label embedding (0: unconditional, no label embedding).
    pub classes: usize,
    pub time_embed: (Linear, Linear),
    pub label_emb: Option<std::sync::Arc<crate::nn::Var>>,
    pub conv_in: Conv3d,
    pub down: Vec<DownLevel>,
    pub mid: Middle,
    /// In forward order (deepest level first); `up[i]` is level `levels - 1 - i`.
    pub up: Vec<UpLevel>,
    pub norm_out: GroupNorm,
    pub conv_out: Conv3d,
}

impl Unet {
    /// A freshly initialised U-Net for `latent_channels × latent_n³` latents with `classes`
    /// categories (0: unconditional).
    pub fn new(
        gpu: &Gpu,
        config: &UnetConfig,
        latent_channels: usize,
        latent_n: usize,
        classes: usize,
        seed: u64,
    ) -> Result<Unet> {
        config.validate()?;
        config.check_latent(latent_channels, latent_n)?;
        let store = VarStore::new(gpu, seed);
        let root = store.root();
        let base = config.base_channels;
        let temb = config.time_embed_dim();
        let chans = config.level_channels();
        let levels = chans.len();
        let streams = AtomicU64::new(0);
        let stream = || crate::nn::streams::unet_dropout(streams.fetch_add(1, Ordering::Relaxed));
        // Every block of this U-Net shares the time embedding and the dropout; each gets
        // the next random stream, in construction order.
        let res_spec = |c_in: usize, c_out: usize| TimeResSpec {
            c_in,
            c_out,
            temb,
            dropout: config.dropout,
            stream: stream(),
        };
        let te = root.pp("time_embed");
        let time_embed = (
            Linear::new(&te.pp(0), base, temb)?,
            Linear::new(&te.pp(2), temb, temb)?,
        );
        let label_emb = if classes > 0 {
            Some(root.pp("label_emb").var(
                "weight",
                &[classes + 1, temb],
                Init::Uniform { lo: -1.0, hi: 1.0 },
            )?)
        } else {
            None
        };
        let conv_in = Conv3d::new(&root.pp("conv_in"), ConvSpec::same3(latent_channels, base))?;
        let attn_at = |level: usize| (latent_n >> level) <= config.attention_max_side;
        let mut down = Vec::new();
        let mut ch = base;
        for (i, &co) in chans.iter().enumerate() {
            let p = root.pp("down").pp(i);
            let res = (0..config.res_blocks)
                .map(|j| {
                    let ci = if j == 0 { ch } else { co };
                    TimeResBlock::new(&p.pp("res").pp(j), res_spec(ci, co))
                })
                .collect::<Result<Vec<_>>>()?;
            let attn = if attn_at(i) {
                Some(AttentionBlock::new(&p.pp("attn"), co, config.heads)?)
            } else {
                None
            };
            let dn = if i + 1 < levels {
                Some(Down::new(&p.pp("down"), co, co)?)
            } else {
                None
            };
            down.push(DownLevel {
                res,
                attn,
                down: dn,
            });
            ch = co;
        }
        let mp = root.pp("mid");
        let mid = Middle {
            res1: TimeResBlock::new(&mp.pp("res1"), res_spec(ch, ch))?,
            attn: AttentionBlock::new(&mp.pp("attn"), ch, config.heads)?,
            res2: TimeResBlock::new(&mp.pp("res2"), res_spec(ch, ch))?,
        };
        let mut up = Vec::new();
        for i in (0..levels).rev() {
            let p = root.pp("up").pp(i);
            let co = chans[i];
            let res = TimeResBlock::new(&p.pp("res"), res_spec(ch + co, co))?;
            let attn = if attn_at(i) {
                Some(AttentionBlock::new(&p.pp("attn"), co, config.heads)?)
            } else {
                None
            };
            let (upl, next) = if i > 0 {
                (Some(Up::new(&p.pp("up"), co, chans[i - 1])?), chans[i - 1])
            } else {
                (None, co)
            };
            up.push(UpLevel { res, attn, up: upl });
            ch = next;
        }
        let norm_out = GroupNorm::for_channels(&root.pp("norm_out"), ch)?;
        let conv_out = Conv3d::zeros(&root.pp("conv_out"), ConvSpec::same3(ch, latent_channels))?;
        Ok(Unet {
            config: config.clone(),
            store,
            latent_channels,
            latent_n,
            classes,
            time_embed,
            label_emb,
            conv_in,
            down,
            mid,
            up,
            norm_out,
            conv_out,
        })
    }

    /// The index of the null label (unconditional) of a conditional model.
    pub fn null_label(&self) -> usize {
        self.classes
    }

    /// ε̂ for `x [B, c, n, n, n]` at integer timesteps `t` (one per row); `labels` (one per
    /// row, `classes` = the null label) for a conditional model, `None` for an
    /// unconditional one (a conditional model then uses the null label).
    pub fn forward(
        &self,
        x: &Tensor,
        t: &[usize],
        labels: Option<&[usize]>,
        ctx: &Ctx,
    ) -> Result<Tensor> {
        let (c, n) = (self.latent_channels, self.latent_n);
        let s = x.shape();
        if s.len() != 5 || s[1] != c || s[2..] != [n, n, n] || s[0] != t.len() {
            return Err(Error::shape(format!(
                "U-Net {}: input {s:?} with {} timesteps, expected [{}, {c}, {n}, {n}, {n}]",
                self.config.name,
                t.len(),
                t.len()
            )));
        }
        let b = s[0];
        let steps = self.config.diffusion.timesteps;
        if let Some(&bad) = t.iter().find(|&&v| v >= steps) {
            return Err(Error::input(format!(
                "U-Net {}: timestep {bad} is outside 0..{steps}",
                self.config.name
            )));
        }
        let gpu = x.gpu();
        let tf: Vec<f32> = t.iter().map(|&v| v as f32).collect();
        let tt = Tensor::from_vec(gpu, &[b], tf)?;
        let emb = ops::diffusion::timestep_embedding(&tt, self.config.base_channels)?;
        let mut temb = self
            .time_embed
            .1
            .forward(&self.time_embed.0.forward(&emb)?.silu()?)?;
        if let Some(w) = &self.label_emb {
            let rows = self.classes + 1;
            let mut onehot = vec![0.0f32; b * rows];
            for i in 0..b {
                let l = labels.map_or(self.null_label(), |l| l.get(i).copied().unwrap_or(rows));
                if l >= rows {
                    return Err(Error::input(format!(
                        "U-Net {}: label {l} of row {i} is outside 0..={} (the last is the null label)",
                        self.config.name, self.classes
                    )));
                }
                onehot[i * rows + l] = 1.0;
            }
            let oh = Tensor::from_vec(gpu, &[b, rows], onehot)?;
            temb = temb.add(&ops::matmul(&oh, &w.tensor())?)?;
        } else if labels.is_some() {
            return Err(Error::input(format!(
                "U-Net {}: labels given to an unconditional model",
                self.config.name
            )));
        }
        let temb = temb.silu()?;
        let mut h = self.conv_in.forward(x)?;
        let mut skips = Vec::with_capacity(self.down.len());
        for level in &self.down {
            for r in &level.res {
                h = r.forward(&h, &temb, ctx)?;
            }
            if let Some(a) = &level.attn {
                h = a.forward(&h)?;
            }
            skips.push(h.clone());
            if let Some(d) = &level.down {
                h = d.forward(&h)?;
            }
        }
        h = self.mid.res1.forward(&h, &temb, ctx)?;
        h = self.mid.attn.forward(&h)?;
        h = self.mid.res2.forward(&h, &temb, ctx)?;
        for level in &self.up {
            let skip = skips.pop().expect("one skip per level");
            h = level
                .res
                .forward(&ops::concat(&[&h, &skip], 1)?, &temb, ctx)?;
            if let Some(a) = &level.attn {
                h = a.forward(&h)?;
            }
            if let Some(u) = &level.up {
                h = u.forward(&h)?;
            }
        }
        self.conv_out.forward(&self.norm_out.forward_silu(&h)?)
    }
}
