//! The PoNQ VAE of docs/model.md: encoder E (SDF corners → μ, log σ² of the
//! latent grid z), the field decoders D_P, D_N, D_Q (z → per-cell raw head outputs, turned
//! into points, unit normals and quadrics by `ops::ponq_head`), and the occupancy decoder
//! D_occ ([`super::occupancy`]).
//!
//! Parameter names are PyTorch state-dict keys of the same module tree:
//! `encoder.stem.weight`, `encoder.levels.0.down.conv.weight`, `encoder.levels.0.res.0.norm1.weight`,
//! `decoder.trunk.stages.1.up.conv.weight`, `decoder.head_points.conv2.bias`, ...
//! (with separate decoders: `decoder_points.trunk...`, `decoder_points.head...`).
use super::config::{QuadricParam, VaeConfig};
use super::occupancy::OccupancyDecoder;
use crate::gpu::Gpu;
use crate::nn::layers::{Conv3d, ConvSpec, Down, GroupNorm, Head, ResBlock, Up};
use crate::nn::{Ctx, VarPath, VarStore};
use crate::ops;
use crate::tensor::Tensor;
use crate::{Error, Result};

/// E: SDF `[B, 1, N+1, N+1, N+1]` → `(μ, log σ²)`, each `[B, c, n, n, n]`.
#[derive(Debug)]
pub struct Encoder {
    pub stem: Conv3d,
    pub stem_norm: GroupNorm,
    pub levels: Vec<(Down, Vec<ResBlock>)>,
    pub norm_out: GroupNorm,
    pub conv_out: Conv3d,
    latent_channels: usize,
}

impl Encoder {
    pub fn new(p: &VarPath, c: &VaeConfig) -> Result<Encoder> {
        let e = &c.encoder;
        let stem = Conv3d::new(
            &p.pp("stem"),
            ConvSpec {
                c_in: 1,
                c_out: e.stem,
                kernel: 2,
                stride: 1,
                padding: 0,
            },
        )?;
        let stem_norm = GroupNorm::for_channels(&p.pp("stem_norm"), e.stem)?;
        let mut levels = Vec::new();
        let mut ch = e.stem;
        for (i, &[co, blocks]) in e.levels.iter().enumerate() {
            let lp = p.pp("levels").pp(i);
            let down = Down::new(&lp.pp("down"), ch, co)?;
            let res = (0..blocks)
                .map(|j| ResBlock::new(&lp.pp("res").pp(j), co))
                .collect::<Result<Vec<_>>>()?;
            levels.push((down, res));
            ch = co;
        }
        Ok(Encoder {
            stem,
            stem_norm,
            levels,
            norm_out: GroupNorm::for_channels(&p.pp("norm_out"), ch)?,
            conv_out: Conv3d::new(
                &p.pp("conv_out"),
                ConvSpec::pointwise(ch, 2 * c.latent_channels),
            )?,
            latent_channels: c.latent_channels,
        })
    }

    pub fn forward(&self, sdf: &Tensor, ctx: &Ctx) -> Result<(Tensor, Tensor)> {
        let mut h = self.stem_norm.forward_silu(&self.stem.forward(sdf)?)?;
        for (down, res) in &self.levels {
            h = down.forward(&h)?;
            for r in res {
                h = r.forward(&h, ctx)?;
            }
        }
        let out = self.conv_out.forward(&self.norm_out.forward_silu(&h)?)?;
        let c = self.latent_channels;
        Ok((out.narrow(1, 0, c)?, out.narrow(1, c, c)?))
    }
}

/// The upsampling trunk: `Conv3(c → ch0)` at n³, ResBlocks, then per stage `Up` + ResBlocks.
#[derive(Debug)]
pub struct Trunk {
    pub conv_in: Conv3d,
    /// Stage 0 has no Up.
    pub stages: Vec<(Option<Up>, Vec<ResBlock>)>,
}

impl Trunk {
    pub fn new(p: &VarPath, c: &VaeConfig) -> Result<Trunk> {
        let d = &c.decoder;
        let conv_in = Conv3d::new(
            &p.pp("conv_in"),
            ConvSpec::same3(c.latent_channels, d.channels[0]),
        )?;
        let mut stages = Vec::new();
        for (i, (&ch, &blocks)) in d.channels.iter().zip(&d.res_blocks).enumerate() {
            let sp = p.pp("stages").pp(i);
            let up = if i == 0 {
                None
            } else {
                Some(Up::new(&sp.pp("up"), d.channels[i - 1], ch)?)
            };
            let res = (0..blocks)
                .map(|j| ResBlock::new(&sp.pp("res").pp(j), ch))
                .collect::<Result<Vec<_>>>()?;
            stages.push((up, res));
        }
        Ok(Trunk { conv_in, stages })
    }

    pub fn forward(&self, z: &Tensor, ctx: &Ctx) -> Result<Tensor> {
        let mut h = self.conv_in.forward(z)?;
        for (up, res) in &self.stages {
            if let Some(up) = up {
                h = up.forward(&h)?;
            }
            for r in res {
                h = r.forward(&h, ctx)?;
            }
        }
        Ok(h)
    }
}

/// Raw per-cell outputs of the three heads, `[B, 3K | 3K | 6K, N, N, N]`.
#[derive(Clone, Debug)]
pub struct RawFields {
    pub points: Tensor,
    pub normals: Tensor,
    pub quadrics: Tensor,
}

/// D_P, D_N, D_Q: one shared trunk with three heads, or three trunks.
#[derive(Debug)]
pub enum FieldDecoder {
    Shared { trunk: Trunk, heads: [Head; 3] },
    Separate { decoders: [(Trunk, Head); 3] },
}

/// Output channels of the three heads for K points per cell.
fn head_channels(k: usize) -> [usize; 3] {
    [3 * k, 3 * k, 6 * k]
}

impl FieldDecoder {
    pub fn new(root: &VarPath, c: &VaeConfig) -> Result<FieldDecoder> {
        let last = *c
            .decoder
            .channels
            .last()
            .expect("validated: one stage at least");
        let out = head_channels(c.k);
        let names = ["points", "normals", "quadrics"];
        if c.decoder.shared_trunk {
            let p = root.pp("decoder");
            let trunk = Trunk::new(&p.pp("trunk"), c)?;
            let mk = |i: usize| Head::new(&p.pp(format!("head_{}", names[i])), last, out[i]);
            Ok(FieldDecoder::Shared {
                trunk,
                heads: [mk(0)?, mk(1)?, mk(2)?],
            })
        } else {
            let mk = |i: usize| -> Result<(Trunk, Head)> {
                let p = root.pp(format!("decoder_{}", names[i]));
                Ok((
                    Trunk::new(&p.pp("trunk"), c)?,
                    Head::new(&p.pp("head"), last, out[i])?,
                ))
            };
            Ok(FieldDecoder::Separate {
                decoders: [mk(0)?, mk(1)?, mk(2)?],
            })
        }
    }

    /// The parameter-name prefixes of this decoder (for bundles and freezing).
    pub fn prefixes(&self) -> Vec<&'static str> {
        match self {
            FieldDecoder::Shared { .. } => vec!["decoder."],
            FieldDecoder::Separate { .. } => {
                vec!["decoder_points.", "decoder_normals.", "decoder_quadrics."]
            }
        }
    }

    pub fn forward(&self, z: &Tensor, ctx: &Ctx) -> Result<RawFields> {
        let [p, n, q] = match self {
            FieldDecoder::Shared { trunk, heads } => {
                let h = trunk.forward(z, ctx)?;
                [
                    heads[0].forward(&h)?,
                    heads[1].forward(&h)?,
                    heads[2].forward(&h)?,
                ]
            }
            FieldDecoder::Separate { decoders } => {
                let run = |(t, hd): &(Trunk, Head)| hd.forward(&t.forward(z, ctx)?);
                [run(&decoders[0])?, run(&decoders[1])?, run(&decoders[2])?]
            }
        };
        Ok(RawFields {
            points: p,
            normals: n,
            quadrics: q,
        })
    }
}

/// The PoNQ parameters of every cell: points and unit normals `[B, 3K, N, N, N]` (channel
/// 3k + axis), quadric blocks A `[B, 6K, N, N, N]` (channel 6k + xx, xy, xz, yy, yz, zz).
#[derive(Clone, Debug)]
pub struct PonqFields {
    pub points: Tensor,
    pub normals: Tensor,
    pub quadrics: Tensor,
}

impl RawFields {
    /// docs/model.md's output parameterisation: v̂ = centre + (h/2)·tanh, unit normals, A = L Lᵀ
    /// (or A = S S, as the config's `decoder.quadric` says).
    pub fn to_ponq(&self, cfg: &VaeConfig) -> Result<PonqFields> {
        let k = cfg.k;
        let quadrics = match cfg.decoder.quadric {
            QuadricParam::Cholesky => ops::ponq_head::cholesky_quadric(&self.quadrics, k)?,
            QuadricParam::Square => ops::ponq_head::square_quadric(&self.quadrics, k)?,
        };
        Ok(PonqFields {
            points: ops::ponq_head::cell_points(&self.points, k)?,
            normals: ops::ponq_head::unit_normals(&self.normals, k)?,
            quadrics,
        })
    }
}

/// The whole VAE on one parameter store.
#[derive(Debug)]
pub struct Vae {
    pub config: VaeConfig,
    pub store: VarStore,
    pub encoder: Encoder,
    pub fields: FieldDecoder,
    pub occupancy: OccupancyDecoder,
}

/// Parameter-name prefix of the encoder (left out of generation bundles).
pub const ENCODER_PREFIX: &str = "encoder.";

impl Vae {
    /// A freshly initialised VAE (initial values from `seed` and each parameter's name).
    pub fn new(gpu: &Gpu, config: &VaeConfig, seed: u64) -> Result<Vae> {
        config.validate()?;
        let store = VarStore::new(gpu, seed);
        let root = store.root();
        let encoder = Encoder::new(&root.pp("encoder"), config)?;
        let fields = FieldDecoder::new(&root, config)?;
        let occupancy = OccupancyDecoder::new(&root.pp("occupancy"), config)?;
        Ok(Vae {
            config: config.clone(),
            store,
            encoder,
            fields,
            occupancy,
        })
    }

    /// Check an SDF batch's shape against the config.
    fn check_sdf(&self, sdf: &Tensor) -> Result<()> {
        let m = self.config.grid_n + 1;
        let s = sdf.shape();
        if s.len() != 5 || s[1] != 1 || s[2..] != [m, m, m] {
            return Err(Error::shape(format!(
                "VAE {}: SDF input of shape {s:?}, expected [B, 1, {m}, {m}, {m}]",
                self.config.name
            )));
        }
        Ok(())
    }

    /// `(μ, log σ²)` of z.
    pub fn encode(&self, sdf: &Tensor, ctx: &Ctx) -> Result<(Tensor, Tensor)> {
        self.check_sdf(sdf)?;
        self.encoder.forward(sdf, ctx)
    }

    /// z = μ + σ·ε in training (ε from the context's noise stream), μ in eval.
    pub fn reparameterize(&self, mu: &Tensor, logvar: &Tensor, ctx: &Ctx) -> Result<Tensor> {
        if !ctx.train {
            return Ok(mu.clone());
        }
        let eps = ctx.normal_rows(
            mu.gpu(),
            mu.shape(),
            crate::nn::streams::VAE_POSTERIOR_NOISE,
        )?;
        logvar.scale(0.5)?.exp()?.mul(&eps)?.add(mu)
    }

    /// z → raw head outputs.
    pub fn decode_fields(&self, z: &Tensor, ctx: &Ctx) -> Result<RawFields> {
        let c = &self.config;
        let n = c.latent_n;
        let s = z.shape();
        if s.len() != 5 || s[1] != c.latent_channels || s[2..] != [n, n, n] {
            return Err(Error::shape(format!(
                "VAE {}: latent of shape {s:?}, expected [B, {}, {n}, {n}, {n}]",
                c.name, c.latent_channels
            )));
        }
        self.fields.forward(z, ctx)
    }
}
