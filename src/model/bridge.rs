//! The one bridge from dense network outputs to the sparse [`Ponq`] the extraction takes:
//! D_occ evaluated at every cell centre decides the active cells (logit > 0), and the K
//! points, normals and quadric blocks of those cells are gathered from the field tensors.
//! Everything here after the download is indexing, not model math.
use glam::DVec3;

use super::occupancy::OccupancyQuery;
use super::vae::{PonqFields, Vae};
use crate::ponq::Ponq;
use crate::tensor::{no_grad, Tensor};
use crate::{Error, Result};

/// Query points per D_occ launch at inference (keeps each activation under the
/// storage-binding cap at every config).
const OCC_CHUNK: usize = 32768;

/// The centres of the N³ cells over [-1, 1]³ in flat order ([x][y][z], z fastest), xyz.
pub fn cell_centres(n: usize) -> Vec<f32> {
    let h = 2.0 / n as f64;
    let mut out = Vec::with_capacity(n * n * n * 3);
    for x in 0..n {
        for y in 0..n {
            for z in 0..n {
                for i in [x, y, z] {
                    out.push((-1.0 + (i as f64 + 0.5) * h) as f32);
                }
            }
        }
    }
    out
}

/// One decoded shape: its PoNQ and the occupancy logit of every cell.
#[derive(Clone, Debug)]
pub struct DecodedShape {
    pub ponq: Ponq,
    /// N³ logits in flat cell order.
    pub cell_logits: Vec<f32>,
}

/// D_occ at every cell centre of each latent in `z` `[B, c, n, n, n]`: `[B][N³]` logits.
pub fn cell_logits(vae: &Vae, z: &Tensor) -> Result<Vec<Vec<f32>>> {
    let _g = no_grad();
    let cfg = &vae.config;
    let centres = cell_centres(cfg.grid_n);
    let cells = cfg.grid_n.pow(3);
    let mut out = Vec::with_capacity(z.shape()[0]);
    for b in 0..z.shape()[0] {
        let zb = z.narrow(0, b, 1)?;
        let mut logits = Vec::with_capacity(cells);
        for start in (0..cells).step_by(OCC_CHUNK) {
            let end = (start + OCC_CHUNK).min(cells);
            let q = OccupancyQuery::upload(z.gpu(), &centres[start * 3..end * 3], 1, cfg.latent_n)?;
            logits.extend(vae.occupancy.forward(&zb, &q)?.to_vec()?);
        }
        out.push(logits);
    }
    Ok(out)
}

/// [`cell_logits`] without blocking: the same launches, each chunk's logits awaited.
pub async fn cell_logits_async(vae: &Vae, z: &Tensor) -> Result<Vec<Vec<f32>>> {
    let cfg = &vae.config;
    let centres = cell_centres(cfg.grid_n);
    let cells = cfg.grid_n.pow(3);
    let mut out = Vec::with_capacity(z.shape()[0]);
    for b in 0..z.shape()[0] {
        let zb = z.narrow(0, b, 1)?;
        let mut logits = Vec::with_capacity(cells);
        for start in (0..cells).step_by(OCC_CHUNK) {
            let end = (start + OCC_CHUNK).min(cells);
            let q = OccupancyQuery::upload(z.gpu(), &centres[start * 3..end * 3], 1, cfg.latent_n)?;
            let chunk = no_grad_scope(|| vae.occupancy.forward(&zb, &q))?;
            logits.extend(chunk.to_vec_async().await?);
        }
        out.push(logits);
    }
    Ok(out)
}

/// `f` under `no_grad` (a guard that must not live across an await).
fn no_grad_scope<T>(f: impl FnOnce() -> T) -> T {
    let _g = no_grad();
    f()
}

/// Gather the PoNQ of shape `b` from downloaded fields at the cells whose logit is > 0.
pub fn gather_ponq(
    grid_n: usize,
    k: usize,
    b: usize,
    points: &[f32],
    normals: &[f32],
    quadrics: &[f32],
    logits: &[f32],
) -> Ponq {
    let cells = grid_n.pow(3);
    let (p_off, q_off) = (b * 3 * k * cells, b * 6 * k * cells);
    let active: Vec<u32> = (0..cells as u32)
        .filter(|&c| logits[c as usize] > 0.0)
        .collect();
    let mut ponq = Ponq {
        grid_n,
        k,
        cells: active.clone(),
        ..Default::default()
    };
    for &c in &active {
        let c = c as usize;
        for j in 0..k {
            let at3 = |t: &[f32], axis: usize| t[p_off + (3 * j + axis) * cells + c] as f64;
            ponq.points
                .push(DVec3::new(at3(points, 0), at3(points, 1), at3(points, 2)));
            ponq.normals.push(DVec3::new(
                at3(normals, 0),
                at3(normals, 1),
                at3(normals, 2),
            ));
            let mut a = [0.0; 6];
            for (e, v) in a.iter_mut().enumerate() {
                *v = quadrics[q_off + (6 * j + e) * cells + c] as f64;
            }
            ponq.quadric_a.push(a);
        }
    }
    ponq
}

/// z `[B, c, n, n, n]` → one [`DecodedShape`] per latent (eval mode, no graph).
pub fn decode(vae: &Vae, z: &Tensor) -> Result<Vec<DecodedShape>> {
    let _g = no_grad();
    let cfg = &vae.config;
    let fields: PonqFields = vae
        .decode_fields(z, &crate::nn::Ctx::eval())?
        .to_ponq(cfg)?;
    let logits = cell_logits(vae, z)?;
    let (p, n, q) = (
        fields.points.to_vec()?,
        fields.normals.to_vec()?,
        fields.quadrics.to_vec()?,
    );
    assemble(vae, logits, &p, &n, &q)
}

/// [`decode`] without blocking: the same launches, every download awaited.
pub async fn decode_async(vae: &Vae, z: &Tensor) -> Result<Vec<DecodedShape>> {
    let cfg = &vae.config;
    let fields: PonqFields =
        no_grad_scope(|| vae.decode_fields(z, &crate::nn::Ctx::eval())?.to_ponq(cfg))?;
    let logits = cell_logits_async(vae, z).await?;
    let p = fields.points.to_vec_async().await?;
    let n = fields.normals.to_vec_async().await?;
    let q = fields.quadrics.to_vec_async().await?;
    assemble(vae, logits, &p, &n, &q)
}

/// The decoded shapes from the downloaded fields and logits (refused when not finite).
fn assemble(
    vae: &Vae,
    logits: Vec<Vec<f32>>,
    p: &[f32],
    n: &[f32],
    q: &[f32],
) -> Result<Vec<DecodedShape>> {
    let cfg = &vae.config;
    if let Some(v) = p.iter().chain(n).chain(q).find(|v| !v.is_finite()) {
        return Err(Error::input(format!(
            "the decoders produced a non-finite value ({v}): the weights are broken"
        )));
    }
    Ok(logits
        .into_iter()
        .enumerate()
        .map(|(b, l)| DecodedShape {
            ponq: gather_ponq(cfg.grid_n, cfg.k, b, p, n, q, &l),
            cell_logits: l,
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn centres_follow_the_grid_convention() {
        let c = cell_centres(4);
        assert_eq!(c.len(), 64 * 3);
        assert_eq!(&c[0..3], &[-0.75, -0.75, -0.75]);
        // flat index 1 = (0, 0, 1): z fastest
        assert_eq!(&c[3..6], &[-0.75, -0.75, -0.25]);
        // flat index 16 = (1, 0, 0)
        assert_eq!(&c[48..51], &[-0.25, -0.75, -0.75]);
    }
    #[test]
    fn gather_picks_channels_and_cells() {
        // N = 2 (8 cells), K = 1, one shape; point channel a holds 100a + cell
        let cells = 8;
        let p: Vec<f32> = (0..3 * cells)
            .map(|i| (100 * (i / cells) + i % cells) as f32)
            .collect();
        let q: Vec<f32> = (0..6 * cells).map(|i| (i / cells) as f32).collect();
        let mut logits = vec![-1.0; cells];
        logits[5] = 2.0;
        let ponq = gather_ponq(2, 1, 0, &p, &p, &q, &logits);
        assert_eq!(ponq.cells, vec![5]);
        assert_eq!(ponq.points[0], DVec3::new(5.0, 105.0, 205.0));
        assert_eq!(ponq.quadric_a[0], [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
    }
}
