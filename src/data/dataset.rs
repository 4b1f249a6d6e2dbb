//! The prepared-shape file: one safetensors file per shape.
//!
//! Tensors (all little endian; grid tensors in [x][y][z] order, z fastest; N = resolution,
//! S = surface samples, C = active cells, K = PoNQ points per cell, P = occupancy points):
//!
//! | name              | dtype | shape             | content                                         |
//! |-------------------|-------|-------------------|-------------------------------------------------|
//! | `sdf`             | F32   | [N+1, N+1, N+1]   | signed distance at the corners, < 0 inside, clamped to ±truncation_cells·h |
//! | `samples.points`  | F32   | [S, 3]            | outer-surface samples, sorted by cell           |
//! | `samples.normals` | F32   | [S, 3]            | unit face normal of each sample                 |
//! | `cells.active`    | U32   | [C]               | flat indices of cells holding samples, ascending |
//! | `cells.offsets`   | U32   | [C + 1]           | samples of cells.active[c] are rows offsets[c]..offsets[c+1] |
//! | `cells.occupancy` | U8    | [N, N, N]         | 1 where a cell holds samples                    |
//! | `occ.points`      | F32   | [P, 3]            | occupancy query points (σ = h, σ = 4h, uniform)  |
//! | `occ.targets`     | U8    | [P]               | occupancy of the cell containing each point     |
//! | `ponq.points`     | F32   | [C, K, 3]         | ground-truth v* per active cell (cells.active order) |
//! | `ponq.normals`    | F32   | [C, K, 3]         | unit normals (zero where normals cancelled)      |
//! | `ponq.quadric_a`  | F32   | [C, K, 6]         | A = [xx, xy, xz, yy, yz, zz]                     |
//!
//! Metadata: key `qemesh` holds a JSON [`ShapeMeta`] (format version, shape id, source
//! path, category, normalization, resolution, truncation, seed, K, orientation repair,
//! outer-surface filter, counts).
use crate::geometry::normalize::Normalization;
use crate::ponq::Ponq;
use crate::{Error, Result};
use glam::DVec3;
use safetensors::tensor::{Dtype, TensorView};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

/// Bumped whenever the targets of the same input change, so that a resumed `prepare`
/// redoes stale files instead of mixing them in. 2: the fit gives each side of a plate
/// thinner than a cell its own points (opposite normals no longer share a seed).
/// 3: one ground-truth path with `remesh` (`data::ground_truth`): the outer-surface filter
/// is now the whole mesh's winding number at 1e-4 and at CONTACT_GAP (4e-3) in front of
/// each sample, so walls where parts touch or face each other across a slit below the gap
/// are dropped too (`data::outer` probed each closed part at 1e-5 and kept them); the
/// VAE is trained on the PoNQ that `remesh` extracts.
pub const FORMAT_VERSION: u32 = 3;
pub const META_KEY: &str = "qemesh";

/// Tensor names, in file order, for `inspect` and the docs above.
pub const TENSOR_NAMES: [&str; 11] = [
    "sdf",
    "samples.points",
    "samples.normals",
    "cells.active",
    "cells.offsets",
    "cells.occupancy",
    "occ.points",
    "occ.targets",
    "ponq.points",
    "ponq.normals",
    "ponq.quadric_a",
];

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Counts {
    pub vertices: usize,
    pub faces: usize,
    /// Samples stored (after the outer-surface filter).
    pub samples: usize,
    /// Samples drawn, and how many of them the outer-surface filter dropped.
    pub samples_requested: usize,
    pub inner_samples_removed: usize,
    pub active_cells: usize,
    pub occupancy_points: usize,
    /// Orientation repair: faces turned and exact duplicate faces dropped.
    #[serde(default)]
    pub faces_flipped: usize,
    #[serde(default)]
    pub duplicate_faces_removed: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShapeMeta {
    pub format_version: u32,
    pub shape_id: String,
    pub source: String,
    pub category: Option<String>,
    /// Maps the source file's coordinates to the [-1, 1] frame: (x - center) * scale.
    pub normalization: Normalization,
    pub margin: f64,
    pub resolution: usize,
    pub truncation_cells: f64,
    pub seed: u64,
    pub k: usize,
    /// Whether face orientation was repaired before the SDF.
    pub oriented: bool,
    /// Whether the outer-surface filter of `data::ground_truth` was applied (samples
    /// buried inside other parts or on walls in contact dropped).
    pub outer_surface_only: bool,
    pub counts: Counts,
}

/// One prepared shape, every tensor as a Rust vector (layouts as in the table above).
#[derive(Clone, Debug, PartialEq)]
pub struct ShapeRecord {
    pub meta: ShapeMeta,
    pub sdf: Vec<f32>,
    pub sample_points: Vec<[f32; 3]>,
    pub sample_normals: Vec<[f32; 3]>,
    pub cells: Vec<u32>,
    pub cell_offsets: Vec<u32>,
    pub occupancy: Vec<u8>,
    pub occ_points: Vec<[f32; 3]>,
    pub occ_targets: Vec<u8>,
    /// C * K rows each.
    pub ponq_points: Vec<[f32; 3]>,
    pub ponq_normals: Vec<[f32; 3]>,
    pub ponq_quadric_a: Vec<[f32; 6]>,
}

pub fn to_f32x3(v: &[DVec3]) -> Vec<[f32; 3]> {
    v.iter().map(|p| p.as_vec3().to_array()).collect()
}

fn bytes_of<T: bytemuck::Pod>(v: &[T]) -> &[u8] {
    bytemuck::cast_slice(v)
}

impl ShapeRecord {
    /// The ground-truth PoNQ in the crate's type (f32 values widened).
    pub fn ponq(&self) -> Ponq {
        let w3 = |v: &[[f32; 3]]| {
            v.iter()
                .map(|p| DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64))
                .collect()
        };
        Ponq {
            grid_n: self.meta.resolution,
            k: self.meta.k,
            cells: self.cells.clone(),
            points: w3(&self.ponq_points),
            normals: w3(&self.ponq_normals),
            quadric_a: self
                .ponq_quadric_a
                .iter()
                .map(|a| a.map(|x| x as f64))
                .collect(),
        }
    }

    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let n = self.meta.resolution;
        let (c, k) = (self.cells.len(), self.meta.k);
        fn view(dtype: Dtype, shape: Vec<usize>, data: &[u8]) -> Result<TensorView<'_>> {
            TensorView::new(dtype, shape, data)
                .map_err(|e| Error::shape(format!("building tensor: {e}")))
        }
        let tensors: Vec<(&str, TensorView)> = vec![
            (
                "sdf",
                view(Dtype::F32, vec![n + 1, n + 1, n + 1], bytes_of(&self.sdf))?,
            ),
            (
                "samples.points",
                view(
                    Dtype::F32,
                    vec![self.sample_points.len(), 3],
                    bytes_of(&self.sample_points),
                )?,
            ),
            (
                "samples.normals",
                view(
                    Dtype::F32,
                    vec![self.sample_normals.len(), 3],
                    bytes_of(&self.sample_normals),
                )?,
            ),
            (
                "cells.active",
                view(Dtype::U32, vec![c], bytes_of(&self.cells))?,
            ),
            (
                "cells.offsets",
                view(
                    Dtype::U32,
                    vec![self.cell_offsets.len()],
                    bytes_of(&self.cell_offsets),
                )?,
            ),
            (
                "cells.occupancy",
                view(Dtype::U8, vec![n, n, n], &self.occupancy)?,
            ),
            (
                "occ.points",
                view(
                    Dtype::F32,
                    vec![self.occ_points.len(), 3],
                    bytes_of(&self.occ_points),
                )?,
            ),
            (
                "occ.targets",
                view(Dtype::U8, vec![self.occ_targets.len()], &self.occ_targets)?,
            ),
            (
                "ponq.points",
                view(Dtype::F32, vec![c, k, 3], bytes_of(&self.ponq_points))?,
            ),
            (
                "ponq.normals",
                view(Dtype::F32, vec![c, k, 3], bytes_of(&self.ponq_normals))?,
            ),
            (
                "ponq.quadric_a",
                view(Dtype::F32, vec![c, k, 6], bytes_of(&self.ponq_quadric_a))?,
            ),
        ];
        let meta = serde_json::to_string(&self.meta)
            .map_err(|e| Error::input(format!("metadata: {e}")))?;
        let info = HashMap::from([(META_KEY.to_string(), meta)]);
        safetensors::serialize(tensors, Some(info))
            .map_err(|e| Error::input(format!("serializing: {e}")))
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        crate::error::write_atomic(path, &self.to_bytes().map_err(|e| e.in_file(path))?)
    }

    pub fn load(path: &Path) -> Result<ShapeRecord> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::from_bytes(&bytes).map_err(|e| e.in_file(path))
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<ShapeRecord> {
        let st = safetensors::SafeTensors::deserialize(bytes)
            .map_err(|e| Error::input(format!("not a valid safetensors file: {e}")))?;
        let (_, header) = safetensors::SafeTensors::read_metadata(bytes)
            .map_err(|e| Error::input(format!("not a valid safetensors file: {e}")))?;
        let meta = parse_meta(header.metadata())?;
        let n = meta.resolution;
        let k = meta.k;
        let get = |name: &str, dtype: Dtype, shape: &dyn Fn(&[usize]) -> bool| -> Result<Vec<u8>> {
            let t = st
                .tensor(name)
                .map_err(|_| Error::input(format!("missing tensor '{name}'")))?;
            if t.dtype() != dtype || !shape(t.shape()) {
                return Err(Error::shape(format!(
                    "tensor '{name}' is {:?} {:?}, expected {dtype:?} of the documented shape",
                    t.dtype(),
                    t.shape()
                )));
            }
            Ok(t.data().to_vec())
        };
        fn cast<T: bytemuck::Pod>(b: Vec<u8>) -> Vec<T> {
            // data may be unaligned inside the file buffer; pod_collect copies safely
            bytemuck::pod_collect_to_vec(&b)
        }
        let rows = |cols: usize| move |s: &[usize]| s.len() == 2 && s[1] == cols;
        let sdf = cast(get("sdf", Dtype::F32, &|s| s == [n + 1, n + 1, n + 1])?);
        let sample_points: Vec<[f32; 3]> = cast(get("samples.points", Dtype::F32, &rows(3))?);
        let sample_normals: Vec<[f32; 3]> = cast(get("samples.normals", Dtype::F32, &rows(3))?);
        let cells: Vec<u32> = cast(get("cells.active", Dtype::U32, &|s| s.len() == 1)?);
        let c = cells.len();
        let cell_offsets: Vec<u32> = cast(get("cells.offsets", Dtype::U32, &|s| s == [c + 1])?);
        let occupancy = get("cells.occupancy", Dtype::U8, &|s| s == [n, n, n])?;
        let occ_points: Vec<[f32; 3]> = cast(get("occ.points", Dtype::F32, &rows(3))?);
        let occ_targets = get("occ.targets", Dtype::U8, &|s| s == [occ_points.len()])?;
        let ponq_points = cast(get("ponq.points", Dtype::F32, &|s| s == [c, k, 3])?);
        let ponq_normals = cast(get("ponq.normals", Dtype::F32, &|s| s == [c, k, 3])?);
        let ponq_quadric_a = cast(get("ponq.quadric_a", Dtype::F32, &|s| s == [c, k, 6])?);
        if sample_normals.len() != sample_points.len() {
            return Err(Error::shape(
                "samples.normals and samples.points differ in length",
            ));
        }
        if cell_offsets.last().map(|&o| o as usize) != Some(sample_points.len())
            || cell_offsets.windows(2).any(|w| w[0] > w[1])
            || cells.iter().any(|&x| x as usize >= n * n * n)
        {
            return Err(Error::shape(
                "cells.offsets / cells.active are inconsistent with the samples or the grid",
            ));
        }
        Ok(ShapeRecord {
            meta,
            sdf,
            sample_points,
            sample_normals,
            cells,
            cell_offsets,
            occupancy,
            occ_points,
            occ_targets,
            ponq_points,
            ponq_normals,
            ponq_quadric_a,
        })
    }
}

fn parse_meta(map: &Option<HashMap<String, String>>) -> Result<ShapeMeta> {
    let json = map.as_ref().and_then(|m| m.get(META_KEY)).ok_or_else(|| {
        Error::input(format!(
            "no '{META_KEY}' metadata (not a qemesh dataset file)"
        ))
    })?;
    let meta: ShapeMeta = serde_json::from_str(json)
        .map_err(|e| Error::input(format!("bad '{META_KEY}' metadata: {e}")))?;
    if meta.format_version != FORMAT_VERSION {
        return Err(Error::input(format!(
            "dataset format version {} (this build reads {FORMAT_VERSION})",
            meta.format_version
        )));
    }
    Ok(meta)
}

/// Read only the header of a prepared file and check that the file is complete: the
/// header parses, the metadata is ours, and the file is as long as the tensors' offsets
/// say. Used to skip finished shapes when resuming without reading whole files.
pub fn read_meta_checked(path: &Path) -> Result<ShapeMeta> {
    use std::io::Read;
    let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let file_len = f.metadata().map_err(|e| Error::io(path, e))?.len();
    let mut len_bytes = [0u8; 8];
    f.read_exact(&mut len_bytes)
        .map_err(|e| Error::io(path, e))?;
    let header_len = u64::from_le_bytes(len_bytes);
    if header_len > 100_000_000 || 8 + header_len > file_len {
        return Err(Error::bad_file(
            path,
            "truncated or invalid safetensors header",
        ));
    }
    let mut header = vec![0u8; header_len as usize];
    f.read_exact(&mut header).map_err(|e| Error::io(path, e))?;
    let value: serde_json::Value = serde_json::from_slice(&header)
        .map_err(|e| Error::bad_file(path, format!("bad safetensors header: {e}")))?;
    let obj = value
        .as_object()
        .ok_or_else(|| Error::bad_file(path, "safetensors header is not an object"))?;
    let mut data_end = 0u64;
    let mut names = 0;
    for (name, entry) in obj {
        if name == "__metadata__" {
            continue;
        }
        names += 1;
        let end = entry
            .get("data_offsets")
            .and_then(|o| o.get(1))
            .and_then(|v| v.as_u64());
        data_end = data_end.max(
            end.ok_or_else(|| Error::bad_file(path, format!("tensor '{name}' has no offsets")))?,
        );
    }
    if names != TENSOR_NAMES.len() || 8 + header_len + data_end != file_len {
        return Err(Error::bad_file(path, "incomplete dataset file"));
    }
    let meta_map: Option<HashMap<String, String>> = obj
        .get("__metadata__")
        .and_then(|m| serde_json::from_value(m.clone()).ok());
    parse_meta(&meta_map).map_err(|e| e.in_file(path))
}
