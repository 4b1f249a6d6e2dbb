//! Parameter counts (from the built store) and forward FLOPs per shape (from the config)
//! of each network, for `qemesh model-info` and the benches.
use serde::Serialize;

use super::vae::Vae;

#[derive(Clone, Debug, Serialize)]
pub struct NetworkCost {
    pub network: String,
    pub parameters: usize,
    pub gflop_per_shape: f64,
}

/// 2·c_in·c_out·k³ per output voxel.
fn conv(c_in: usize, c_out: usize, k: usize, out_side: usize) -> f64 {
    2.0 * (c_in * c_out * k * k * k) as f64 * (out_side as f64).powi(3)
}

fn res_block(c: usize, side: usize) -> f64 {
    2.0 * conv(c, c, 3, side)
}

/// Encoder, field decoders (trunk + heads), D_occ at training (the config's query points)
/// and at inference (every cell centre).
pub fn vae_costs(vae: &Vae) -> Vec<NetworkCost> {
    let c = &vae.config;
    let s = &vae.store;
    let mut side = c.grid_n;
    let mut enc = conv(1, c.encoder.stem, 2, side);
    let mut ch = c.encoder.stem;
    for &[co, blocks] in &c.encoder.levels {
        side /= 2;
        enc += conv(ch, co, 3, side) + blocks as f64 * res_block(co, side);
        ch = co;
    }
    enc += conv(ch, 2 * c.latent_channels, 1, side);
    let d = &c.decoder;
    let mut side = c.latent_n;
    let mut trunk = conv(c.latent_channels, d.channels[0], 3, side);
    for (i, (&ch, &blocks)) in d.channels.iter().zip(&d.res_blocks).enumerate() {
        if i > 0 {
            side *= 2;
            trunk += conv(d.channels[i - 1], ch, 3, side);
        }
        trunk += blocks as f64 * res_block(ch, side);
    }
    let last = *d.channels.last().expect("validated");
    let head = |co: usize| conv(last, 2 * last, 1, c.grid_n) + conv(2 * last, co, 1, c.grid_n);
    let heads = head(3 * c.k) + head(3 * c.k) + head(6 * c.k);
    let trunks = if d.shared_trunk { trunk } else { 3.0 * trunk };
    let o = &c.occupancy;
    let per_point = 2.0
        * (c.occupancy_inputs() * o.hidden + o.hidden * o.hidden * (o.layers - 1) + o.hidden)
            as f64;
    let enc_params = s.num_values_under("encoder.");
    let occ_params = s.num_values_under("occupancy.");
    let g = 1e-9;
    vec![
        NetworkCost {
            network: "encoder E".into(),
            parameters: enc_params,
            gflop_per_shape: enc * g,
        },
        NetworkCost {
            network: if d.shared_trunk {
                "decoders D_P, D_N, D_Q (shared trunk)".into()
            } else {
                "decoders D_P, D_N, D_Q (separate)".into()
            },
            parameters: s.num_values() - enc_params - occ_params,
            gflop_per_shape: (trunks + heads) * g,
        },
        NetworkCost {
            network: format!("D_occ, {} training points", c.train.occupancy_points),
            parameters: occ_params,
            gflop_per_shape: per_point * c.train.occupancy_points as f64 * g,
        },
        NetworkCost {
            network: format!("D_occ, all {}³ cell centres", c.grid_n),
            parameters: occ_params,
            gflop_per_shape: per_point * (c.grid_n as f64).powi(3) * g,
        },
    ]
}

/// Self-attention over `side³` tokens of `c` channels: qkv and output projections plus
/// the two `T × T` products.
fn attention_block(c: usize, side: usize) -> f64 {
    let t = (side as f64).powi(3);
    2.0 * t * (4 * c * c) as f64 + 4.0 * t * t * c as f64
}

/// The diffusion U-Net: parameters and GFLOP of one denoising step per latent.
pub fn unet_cost(unet: &super::unet::Unet) -> NetworkCost {
    let c = &unet.config;
    let chans = c.level_channels();
    let n = unet.latent_n;
    let res = |ci: usize, co: usize, side: usize| {
        conv(ci, co, 3, side)
            + conv(co, co, 3, side)
            + if ci != co { conv(ci, co, 1, side) } else { 0.0 }
    };
    let attn_at = |level: usize| (n >> level) <= c.attention_max_side;
    let mut f = conv(unet.latent_channels, c.base_channels, 3, n);
    let mut ch = c.base_channels;
    for (i, &co) in chans.iter().enumerate() {
        let side = n >> i;
        f += res(ch, co, side) + (c.res_blocks - 1) as f64 * res(co, co, side);
        if attn_at(i) {
            f += attention_block(co, side);
        }
        if i + 1 < chans.len() {
            f += conv(co, co, 3, side / 2);
        }
        ch = co;
    }
    let deep = n >> (chans.len() - 1);
    f += 2.0 * res(ch, ch, deep) + attention_block(ch, deep);
    for i in (0..chans.len()).rev() {
        let side = n >> i;
        f += res(ch + chans[i], chans[i], side);
        if attn_at(i) {
            f += attention_block(chans[i], side);
        }
        if i > 0 {
            f += conv(chans[i], chans[i - 1], 3, 2 * side);
            ch = chans[i - 1];
        } else {
            ch = chans[i];
        }
    }
    f += conv(ch, unet.latent_channels, 3, n);
    NetworkCost {
        network: format!(
            "U-Net {} ({}×{}³ latent), per step",
            c.name, unet.latent_channels, n
        ),
        parameters: unet.store.num_values(),
        gflop_per_shape: f * 1e-9,
    }
}
