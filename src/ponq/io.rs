//! PoNQ files in the published PoNQ code's layout, for `qemesh extract`: a safetensors
//! file or an `.npz` archive with
//! - `vstars` [M, 3]: the points (any number per cell; leading dimensions are flattened,
//!   so [C, K, 3] works too), in PoNQ's [-1, 1]^3 frame;
//! - `normals` [M, 3]: mean normals (any length; normalized here, zero = cancelled);
//! - `quadrics` [M, 4, 4]: Q with [x, 1] Q [x, 1]ᵀ the quadric error (normalized here by
//!   σ₁ of its 3×3 block, as `MeshFromPoNQ` does with `eigs[:, 0]`);
//! - `grid_scale`: a scalar tensor, or (safetensors) the metadata key `grid_scale`.
//!
//! float32 or float64 values; `eigs`, if present, is not needed (σ₁ is recomputed).
use super::extract::ExtractInput;
use super::qem::Quadric4;
use crate::geometry::npy::{parse_npz, NpyArray};
use crate::{Error, Result};
use glam::DVec3;
use std::collections::HashMap;
use std::path::Path;

/// One named array: shape and values widened to f64.
struct Array {
    shape: Vec<usize>,
    data: Vec<f64>,
}

/// Read a PoNQ file (by extension: `.npz`, else safetensors) into an extraction input.
/// `grid_scale` overrides the file's value (and is required when the file has none).
pub fn read_ponq_tensors(path: &Path, grid_scale: Option<f64>) -> Result<ExtractInput> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_ponq_tensors(path, &bytes, grid_scale)
}

/// [`read_ponq_tensors`] on the file's bytes (`path` names it and picks the format).
pub fn parse_ponq_tensors(
    path: &Path,
    bytes: &[u8],
    grid_scale: Option<f64>,
) -> Result<ExtractInput> {
    let is_npz = path
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("npz"));
    let (arrays, meta_scale) = if is_npz {
        let arrays = parse_npz(path, bytes)?
            .into_iter()
            .map(|(k, NpyArray { shape, data, .. })| (k, Array { shape, data }))
            .collect();
        (arrays, None)
    } else {
        read_safetensors(path, bytes)?
    };
    ponq_from_arrays(path, &arrays, meta_scale, grid_scale)
}

/// Write an extraction input as a float64 safetensors PoNQ file (`vstars`, `normals`,
/// `quadrics` [M, 4, 4] rebuilt as [[A, -b], [-bᵀ, c]], `grid_scale` in the metadata),
/// atomically: what [`read_ponq_tensors`] reads back, so a network's decoded PoNQ can be
/// kept and extracted again on the CPU alone.
pub fn write_ponq_tensors(path: &Path, input: &ExtractInput) -> Result<()> {
    use safetensors::tensor::{Dtype, TensorView};
    let m = input.points.len();
    if input.normals.len() != m || input.quadrics.len() != m {
        return Err(Error::input(format!(
            "{}: {m} points but {} normals and {} quadrics; a PoNQ file needs one of each per point",
            path.display(),
            input.normals.len(),
            input.quadrics.len()
        )));
    }
    let bytes =
        |v: &mut dyn Iterator<Item = f64>| -> Vec<u8> { v.flat_map(|x| x.to_le_bytes()).collect() };
    let v = bytes(&mut input.points.iter().flat_map(|p| p.to_array()));
    let n = bytes(&mut input.normals.iter().flat_map(|p| p.to_array()));
    let q = bytes(&mut input.quadrics.iter().flat_map(|q| {
        let (a, b) = (q.a, q.b);
        [
            a[0], a[1], a[2], -b.x, a[1], a[3], a[4], -b.y, a[2], a[4], a[5], -b.z, -b.x, -b.y,
            -b.z, q.c,
        ]
    }));
    let bad = |e: safetensors::SafeTensorError| {
        Error::input(format!("{}: serializing the PoNQ: {e}", path.display()))
    };
    let views = [
        (
            "vstars",
            TensorView::new(Dtype::F64, vec![m, 3], &v).map_err(bad)?,
        ),
        (
            "normals",
            TensorView::new(Dtype::F64, vec![m, 3], &n).map_err(bad)?,
        ),
        (
            "quadrics",
            TensorView::new(Dtype::F64, vec![m, 4, 4], &q).map_err(bad)?,
        ),
    ];
    // `{:?}` of an f64 is its shortest round-trip form: the scale reads back exactly
    let meta = HashMap::from([("grid_scale".to_string(), format!("{:?}", input.grid_scale))]);
    let out = safetensors::tensor::serialize(views, Some(meta)).map_err(bad)?;
    crate::error::write_atomic(path, &out)
}

fn read_safetensors(path: &Path, bytes: &[u8]) -> Result<(HashMap<String, Array>, Option<String>)> {
    use safetensors::tensor::Dtype;
    let bad = |p: String| Error::bad_file(path, p);
    let st = safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| bad(format!("neither .npz nor a valid safetensors file: {e}")))?;
    let (_, header) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| bad(format!("not a valid safetensors file: {e}")))?;
    let meta_scale = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get("grid_scale").cloned());
    let mut out = HashMap::new();
    for (name, t) in st.tensors() {
        let data: Vec<f64> = match t.dtype() {
            Dtype::F32 => t
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64)
                .collect(),
            Dtype::F64 => t
                .data()
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                .collect(),
            Dtype::I64 => t
                .data()
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap()) as f64)
                .collect(),
            Dtype::I32 => t
                .data()
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes(c.try_into().unwrap()) as f64)
                .collect(),
            // tensors the extraction does not read may have any dtype
            _ if !["vstars", "normals", "quadrics", "grid_scale"].contains(&name.as_str()) => {
                continue
            }
            other => {
                return Err(bad(format!(
                    "tensor '{name}' is {other:?}; expected F32 or F64"
                )))
            }
        };
        out.insert(
            name,
            Array {
                shape: t.shape().to_vec(),
                data,
            },
        );
    }
    Ok((out, meta_scale))
}

fn ponq_from_arrays(
    path: &Path,
    arrays: &HashMap<String, Array>,
    meta_scale: Option<String>,
    grid_scale: Option<f64>,
) -> Result<ExtractInput> {
    let bad = |p: String| Error::bad_file(path, p);
    let get = |name: &str, tail: &[usize]| -> Result<(usize, &[f64])> {
        let a = arrays.get(name).ok_or_else(|| {
            let mut names: Vec<&String> = arrays.keys().collect();
            names.sort();
            bad(format!(
                "no tensor '{name}' (a PoNQ file holds vstars, normals, quadrics and grid_scale; found {names:?})"
            ))
        })?;
        let k = a.shape.len();
        if k < tail.len() + 1 || a.shape[k - tail.len()..] != *tail {
            return Err(bad(format!(
                "tensor '{name}' has shape {:?}; expected [M{}]",
                a.shape,
                tail.iter().map(|d| format!(", {d}")).collect::<String>()
            )));
        }
        let m = a.shape[..k - tail.len()].iter().product();
        Ok((m, &a.data))
    };
    let (m, v) = get("vstars", &[3])?;
    let (mn, n) = get("normals", &[3])?;
    let (mq, q) = get("quadrics", &[4, 4])?;
    if mn != m || mq != m {
        return Err(bad(format!(
            "vstars has {m} points but normals {mn} and quadrics {mq}; all three need one row per point"
        )));
    }
    if m == 0 {
        return Err(bad("the PoNQ has no points (vstars is empty)".into()));
    }
    let g = match (grid_scale, arrays.get("grid_scale"), meta_scale) {
        (Some(g), _, _) => g,
        (None, Some(a), _) if a.data.len() == 1 => a.data[0],
        (None, Some(a), _) => {
            return Err(bad(format!(
                "tensor 'grid_scale' has shape {:?}; expected a scalar",
                a.shape
            )))
        }
        (None, None, Some(s)) => s
            .trim()
            .parse()
            .map_err(|_| bad(format!("metadata grid_scale '{s}' is not a number")))?,
        (None, None, None) => return Err(bad(
            "no grid_scale (tensor or metadata); give it with --grid-scale (PoNQ's default is 32)"
                .into(),
        )),
    };
    if !(g.is_finite() && g > 0.0) {
        return Err(bad(format!("grid_scale {g} is not a positive number")));
    }
    let mut input = ExtractInput {
        points: Vec::with_capacity(m),
        normals: Vec::with_capacity(m),
        quadrics: Vec::with_capacity(m),
        grid_scale: g,
    };
    for i in 0..m {
        let p = DVec3::new(v[3 * i], v[3 * i + 1], v[3 * i + 2]);
        if !p.is_finite() {
            return Err(bad(format!("vstars row {i} is not finite: {p}")));
        }
        if p.abs().max_element() > 1.0 {
            return Err(bad(format!(
                "vstars row {i} = {p} lies outside [-1, 1]^3, PoNQ's frame (its domain corners are at ±1); normalize the shape into it first"
            )));
        }
        let nv = DVec3::new(n[3 * i], n[3 * i + 1], n[3 * i + 2]);
        let len = nv.length();
        input.normals.push(if len.is_finite() && len > 0.0 {
            nv / len
        } else {
            DVec3::ZERO
        });
        let e = |r: usize, c: usize| q[16 * i + 4 * r + c];
        let sym = |r: usize, c: usize| 0.5 * (e(r, c) + e(c, r));
        let quad = Quadric4 {
            a: [
                sym(0, 0),
                sym(0, 1),
                sym(0, 2),
                sym(1, 1),
                sym(1, 2),
                sym(2, 2),
            ],
            b: -DVec3::new(sym(0, 3), sym(1, 3), sym(2, 3)),
            c: e(3, 3),
        };
        if !(quad.a.iter().all(|x| x.is_finite()) && quad.b.is_finite() && quad.c.is_finite()) {
            return Err(bad(format!("quadrics row {i} is not finite")));
        }
        input.points.push(p);
        input.quadrics.push(quad);
    }
    Ok(input)
}
