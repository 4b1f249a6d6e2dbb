//! Kernel launchers: one file per WGSL kernel family (elementwise.rs ↔ shaders/elementwise.wgsl),
//! each with its forward launchers, the backward of its ops and its CPU-reference tests.
pub mod attention;
mod autograd;
pub mod broadcast;
mod chain;
pub mod conv3d;
pub mod conv3d_plan;
pub mod conv3d_tiled;
pub mod diffusion;
pub mod elementwise;
pub mod loss;
pub mod matmul;
pub mod matmul_plan;
pub mod norm;
pub mod optim;
#[cfg(test)]
pub(crate) mod params_layout;
pub mod policy;
pub mod ponq_head;
pub mod qem_loss;
pub mod random;
pub mod reduce;
pub mod reference;
pub mod shape;
pub mod softmax;
pub mod trilinear;
pub mod upsample;

pub use attention::attention;
pub use conv3d::conv3d;
pub use elementwise::{add, div, greater_equal, maximum, minimum, mul, sub};
pub use loss::{bce_with_logits, kl_normal, l1, mse, weighted_loss, Loss};
pub use matmul::{linear, matmul};
pub use norm::group_norm;
pub use norm::group_norm_silu;
pub use reduce::{mean, mean_all, sum, sum_all};
pub use shape::{concat, expand, narrow, permute, reshape};
pub use softmax::softmax;
pub use trilinear::trilinear;
pub use upsample::upsample_nearest2;

use crate::{Error, Result};

/// Largest rank the shape-generic kernels take (their params carry 8 dims).
pub const MAX_RANK: usize = 8;

/// Row-major strides (in elements) of a contiguous tensor of `shape`.
pub fn contiguous_strides(shape: &[usize]) -> Vec<usize> {
    let mut strides = vec![1; shape.len()];
    for d in (0..shape.len().saturating_sub(1)).rev() {
        strides[d] = strides[d + 1] * shape[d + 1];
    }
    strides
}

/// Override-constant names of the shape-specialized kernels (dims innermost first).
const DIM_CONSTANTS: [&str; MAX_RANK] = ["E0", "E1", "E2", "E3", "E4", "E5", "E6", "E7"];

/// `RANK` and `E0..` override constants for `dims` (outermost first), innermost first.
pub(crate) fn dim_constants(dims: &[usize]) -> Vec<(&'static str, f64)> {
    let mut c = vec![("RANK", dims.len() as f64)];
    c.extend(
        dims.iter()
            .rev()
            .zip(DIM_CONSTANTS)
            .map(|(&d, name)| (name, d as f64)),
    );
    c
}

/// `v` innermost first, packed for params.
pub(crate) fn pack_reversed(v: &[usize], what: &str) -> Result<[u32; MAX_RANK]> {
    let r: Vec<usize> = v.iter().rev().copied().collect();
    pack_dims(&r, what)
}

/// Pack up to [`MAX_RANK`] dims into a params array (`array<vec4<u32>, 2>` in WGSL).
pub(crate) fn pack_dims(dims: &[usize], what: &str) -> Result<[u32; MAX_RANK]> {
    if dims.len() > MAX_RANK {
        return Err(Error::shape(format!(
            "{what}: rank {} exceeds the supported {MAX_RANK}",
            dims.len()
        )));
    }
    let mut out = [0u32; MAX_RANK];
    for (o, &d) in out.iter_mut().zip(dims) {
        *o = u32::try_from(d)
            .map_err(|_| Error::shape(format!("{what}: dimension {d} too large")))?;
    }
    Ok(out)
}

/// Merge neighbouring dims that every operand walks as one (stride[d] == stride[d+1] *
/// shape[d+1] for each strided operand and for the contiguous side) and drop size-1 dims.
/// Fewer dims means fewer integer divisions per element in the shape-generic kernels, which
/// is most of their cost on CPU adapters.
pub(crate) fn collapse_dims(
    shape: &[usize],
    strided: &[Vec<usize>],
) -> (Vec<usize>, Vec<Vec<usize>>) {
    let mut out_shape: Vec<usize> = Vec::new();
    let mut out_strides: Vec<Vec<usize>> = vec![Vec::new(); strided.len()];
    for d in 0..shape.len() {
        if shape[d] == 1 {
            continue;
        }
        let mergeable = !out_shape.is_empty()
            && strided
                .iter()
                .zip(&out_strides)
                .all(|(s, o)| *o.last().expect("same length as out_shape") == s[d] * shape[d]);
        if mergeable {
            *out_shape.last_mut().expect("not empty") *= shape[d];
            for (o, s) in out_strides.iter_mut().zip(strided) {
                *o.last_mut().expect("not empty") = s[d];
            }
        } else {
            out_shape.push(shape[d]);
            for (o, s) in out_strides.iter_mut().zip(strided) {
                o.push(s[d]);
            }
        }
    }
    (out_shape, out_strides)
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn collapse_merges_only_jointly_contiguous_dims() {
        // [2048, 2048] + [2048]: the row operand has stride 0 on dim 0, so nothing merges.
        let (s, st) = collapse_dims(&[2048, 2048], &[vec![2048, 1], vec![0, 1]]);
        assert_eq!((s, st), (vec![2048, 2048], vec![vec![2048, 1], vec![0, 1]]));
        // [3, 4, 5] + [3, 4, 5] broadcast-free with a size-1 dim inside: one dim.
        let (s, st) = collapse_dims(&[3, 1, 4, 5], &[vec![20, 20, 5, 1], vec![20, 20, 5, 1]]);
        assert_eq!((s, st), (vec![60], vec![vec![1], vec![1]]));
        // [6, 2, 7] broadcast of [6, 1, 7]... leading dims merge where both are contiguous.
        let (s, st) = collapse_dims(&[5, 6, 2, 7], &[vec![84, 14, 7, 1], vec![42, 7, 0, 1]]);
        assert_eq!(
            (s, st),
            (vec![30, 2, 7], vec![vec![14, 7, 1], vec![7, 0, 1]])
        );
    }
}
