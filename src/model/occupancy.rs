//! D_occ, the point-wise occupancy decoder of docs/model.md: for a query point s,
//! trilinear samples of z at s and at s ± d·e_x, s ± d·e_y, s ± d·e_z (d = half a latent
//! cell), concatenated with s, through an MLP with LeakyReLU → the logit that the *cell*
//! containing s holds surface.
//!
//! Feature order (the PyTorch twin uses the same): taps in the order centre, +x, −x, +y,
//! −y, +z, −z, each tap's c channels, then (x, y, z). Grid convention: `ops::trilinear`'s
//! (values at latent cell centres, align-corners false, clamp to edge, point component 0
//! indexes the first spatial axis).
use super::config::VaeConfig;
use crate::nn::layers::Linear;
use crate::nn::VarPath;
use crate::ops;
use crate::tensor::Tensor;
use crate::{Error, Result};

/// Tap offsets in units of d.
pub const TAPS: [[f32; 3]; 7] = [
    [0.0, 0.0, 0.0],
    [1.0, 0.0, 0.0],
    [-1.0, 0.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, 0.0, 1.0],
    [0.0, 0.0, -1.0],
];

/// The 7 tap positions of `points` (`[B, P, 3]` row-major) as `[B, 7, P, 3]` (tap-major
/// within each shape), for a latent grid of `latent_n` cells per side. Host input
/// preparation, like building the query points themselves.
pub fn tap_points(points: &[f32], batch: usize, latent_n: usize) -> Vec<f32> {
    let per = points.len() / (3 * batch.max(1));
    let d = 1.0 / latent_n as f32;
    let mut out = Vec::with_capacity(points.len() * 7);
    for b in 0..batch {
        let shape = &points[b * per * 3..(b + 1) * per * 3];
        for t in TAPS {
            for p in shape.chunks_exact(3) {
                out.extend([p[0] + t[0] * d, p[1] + t[1] * d, p[2] + t[2] * d]);
            }
        }
    }
    out
}

/// Query points of one batch, uploaded: the points and their taps.
#[derive(Clone, Debug)]
pub struct OccupancyQuery {
    /// `[B, P, 3]`
    pub points: Tensor,
    /// `[B, 7P, 3]`
    pub taps: Tensor,
}

impl OccupancyQuery {
    pub fn upload(
        gpu: &crate::gpu::Gpu,
        points: &[f32],
        batch: usize,
        latent_n: usize,
    ) -> Result<OccupancyQuery> {
        if batch == 0 || points.len() % (3 * batch) != 0 {
            return Err(Error::shape(format!(
                "occupancy query: {} coordinates do not split into {batch} shapes of xyz points",
                points.len()
            )));
        }
        if let Some(v) = points.iter().find(|v| !v.is_finite()) {
            return Err(Error::input(format!(
                "occupancy query point coordinate {v}"
            )));
        }
        let p = points.len() / (3 * batch);
        Ok(OccupancyQuery {
            points: Tensor::from_slice(gpu, &[batch, p, 3], points)?,
            taps: Tensor::from_vec(gpu, &[batch, 7 * p, 3], tap_points(points, batch, latent_n))?,
        })
    }
}

#[derive(Debug)]
pub struct OccupancyDecoder {
    /// `layers.0 .. layers.{L-1}` hidden (LeakyReLU after each), `layers.L` the logit.
    pub layers: Vec<Linear>,
    pub slope: f32,
}

impl OccupancyDecoder {
    pub fn new(p: &VarPath, c: &VaeConfig) -> Result<OccupancyDecoder> {
        let o = &c.occupancy;
        let mut layers = Vec::new();
        let mut width = c.occupancy_inputs();
        for i in 0..o.layers {
            layers.push(Linear::new(&p.pp("layers").pp(i), width, o.hidden)?);
            width = o.hidden;
        }
        layers.push(Linear::new(&p.pp("layers").pp(o.layers), width, 1)?);
        Ok(OccupancyDecoder {
            layers,
            slope: o.slope,
        })
    }

    /// Logits `[B, P]` of the cells containing the query points, from z `[B, c, n, n, n]`.
    pub fn forward(&self, z: &Tensor, q: &OccupancyQuery) -> Result<Tensor> {
        let (b, c) = (z.shape()[0], z.shape()[1]);
        let p = q.points.shape()[1];
        if q.points.shape()[0] != b {
            return Err(Error::shape(format!(
                "occupancy: {} query shapes for a latent batch of {b}",
                q.points.shape()[0]
            )));
        }
        // [B, 7P, c] → [B, 7, P, c] → [B, P, 7, c] → [B·P, 7c], then xyz.
        let taps = ops::trilinear(z, &q.taps)?
            .reshape(&[b, 7, p, c])?
            .permute(&[0, 2, 1, 3])?
            .reshape(&[b * p, 7 * c])?;
        let xyz = q.points.reshape(&[b * p, 3])?;
        let mut h = ops::concat(&[&taps, &xyz], 1)?;
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            h = if i < last {
                l.forward_leaky_relu(&h, self.slope)?
            } else {
                l.forward(&h)?
            };
        }
        h.reshape(&[b, p])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn taps_are_tap_major_per_shape() {
        // two shapes, two points each, latent_n = 4: d = 0.25
        let pts = [0.0, 0.0, 0.0, 0.5, 0.5, 0.5, -0.5, 0.0, 0.0, 0.1, 0.2, 0.3];
        let t = tap_points(&pts, 2, 4);
        assert_eq!(t.len(), 2 * 7 * 2 * 3);
        assert_eq!(&t[0..6], &[0.0, 0.0, 0.0, 0.5, 0.5, 0.5]); // shape 0 centre tap
        assert_eq!(&t[6..9], &[0.25, 0.0, 0.0]); // shape 0 point 0, +x
        assert_eq!(&t[9..12], &[0.75, 0.5, 0.5]); // shape 0 point 1, +x
        assert_eq!(&t[12..15], &[-0.25, 0.0, 0.0]); // −x
        let s1 = &t[42..];
        assert_eq!(&s1[0..3], &[-0.5, 0.0, 0.0]);
        assert_eq!(&s1[39..42], &[0.1, 0.2, 0.3 - 0.25]); // shape 1 point 1, −z
    }
}
