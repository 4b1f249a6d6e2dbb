//! Kernel launchers: one file per WGSL kernel family (elementwise.rs ↔ shaders/elementwise.wgsl),
//! each with its forward launchers, the backward of its ops and its CPU-reference tests.
pub mod elementwise;
pub mod reduce;
pub mod shape;

pub use elementwise::{add, div, mul, sub};
pub use reduce::{mean, mean_all, sum, sum_all};
pub use shape::{concat, expand, narrow, permute, reshape};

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
