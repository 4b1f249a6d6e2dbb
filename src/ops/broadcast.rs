//! numpy broadcasting as shape arithmetic, with no kernels: the shape two operands
//! broadcast to, the strides an operand is read with, and the axes a gradient is summed
//! over to undo a broadcast. The binary elementwise ops, `expand` and the reductions'
//! `sum_to_shape` build on these.
use crate::{Error, Result};

/// numpy broadcasting: align shapes on the right; each pair of dims must be equal or 1.
pub fn broadcast_shapes(a: &[usize], b: &[usize]) -> Result<Vec<usize>> {
    let rank = a.len().max(b.len());
    let mut out = vec![0; rank];
    for i in 0..rank {
        let da = if i < rank - a.len() {
            1
        } else {
            a[i - (rank - a.len())]
        };
        let db = if i < rank - b.len() {
            1
        } else {
            b[i - (rank - b.len())]
        };
        out[i] = match (da, db) {
            (x, y) if x == y => x,
            (1, y) => y,
            (x, 1) => x,
            _ => {
                return Err(Error::shape(format!(
                    "shapes {a:?} and {b:?} do not broadcast (dim {i}: {da} vs {db})"
                )))
            }
        };
    }
    Ok(out)
}

/// Strides of `shape` read as an operand of `out_shape` (0 on broadcast dims).
pub fn broadcast_strides(shape: &[usize], out_shape: &[usize]) -> Vec<usize> {
    let lead = out_shape.len() - shape.len();
    let own = super::contiguous_strides(shape);
    (0..out_shape.len())
        .map(|d| {
            if d < lead || shape[d - lead] == 1 {
                0
            } else {
                own[d - lead]
            }
        })
        .collect()
}

/// The axes of `from` along which a tensor of `shape` was broadcast to it (numpy rules:
/// the leading axes `shape` lacks, and those where it has 1 and `from` does not): what
/// summing a gradient of `from` back to `shape` reduces. Err where `from` is no broadcast
/// of `shape`.
pub fn broadcast_axes(from: &[usize], shape: &[usize]) -> Result<Vec<usize>> {
    let lead = from.len().checked_sub(shape.len()).ok_or_else(|| {
        Error::shape(format!(
            "sum_to_shape: {from:?} has lower rank than {shape:?}"
        ))
    })?;
    let mut axes = Vec::new();
    for d in 0..from.len() {
        if d < lead || (shape[d - lead] == 1 && from[d] != 1) {
            axes.push(d);
        } else if shape[d - lead] != from[d] {
            return Err(Error::shape(format!(
                "sum_to_shape: {from:?} is not a broadcast of {shape:?}"
            )));
        }
    }
    Ok(axes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn broadcast_shapes_strides_and_axes_agree() {
        assert_eq!(
            broadcast_shapes(&[3, 1, 5], &[4, 1]).unwrap(),
            vec![3, 4, 5]
        );
        assert!(broadcast_shapes(&[3], &[4]).is_err());
        assert_eq!(broadcast_strides(&[4, 1], &[3, 4, 5]), vec![0, 1, 0]);
        assert_eq!(broadcast_axes(&[3, 4, 5], &[4, 1]).unwrap(), vec![0, 2]);
        assert_eq!(
            broadcast_axes(&[3, 4], &[3, 4]).unwrap(),
            Vec::<usize>::new()
        );
        assert!(broadcast_axes(&[3, 4], &[2, 4]).is_err());
        assert!(broadcast_axes(&[4], &[3, 4]).is_err());
    }
}
