//! A minimal reader/writer for `.npy` point clouds: N×3 float32 or float64, little-endian,
//! C order (what numpy writes by default for `np.save(path, points)`). Anything else gets an
//! error that names the file and what was found, so users know how to re-save it. The
//! format itself is read and written by `geometry::npy`.
use crate::geometry::npy::{npy_bytes_f32, parse_npy};
use crate::{Error, Result};
use std::path::Path;

/// Parse `.npy` bytes holding an N×3 float array; `path` only names the file in errors.
pub fn parse_points(path: &Path, bytes: &[u8]) -> Result<Vec<[f32; 3]>> {
    let bad = |problem: String| Error::bad_file(path, problem);
    let a = parse_npy(path, bytes)?;
    if !a.is_float() {
        return Err(bad(format!(
            "dtype {} is not supported; expected float32 '<f4' or float64 '<f8'",
            a.descr
        )));
    }
    if a.shape.len() != 2 || a.shape[1] != 3 {
        return Err(bad(format!(
            "shape {:?} is not N×3 (a point cloud must be an (N, 3) array)",
            a.shape
        )));
    }
    let mut points = Vec::with_capacity(a.shape[0]);
    for (i, c) in a.data.chunks_exact(3).enumerate() {
        let p = [c[0] as f32, c[1] as f32, c[2] as f32];
        if !p.iter().all(|v| v.is_finite()) {
            return Err(bad(format!("point {i} has a non-finite coordinate {p:?}")));
        }
        points.push(p);
    }
    Ok(points)
}

/// Read an N×3 point cloud from a `.npy` file.
pub fn read_points(path: &Path) -> Result<Vec<[f32; 3]>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_points(path, &bytes)
}

/// Serialize points as a version-1.0 `.npy` file: float32, little-endian, C order.
pub fn points_bytes(points: &[[f32; 3]]) -> Vec<u8> {
    npy_bytes_f32(&[points.len(), 3], points.as_flattened())
}

/// Write points to `path` as `.npy`, atomically.
pub fn write_points(path: &Path, points: &[[f32; 3]]) -> Result<()> {
    crate::error::write_atomic(path, &points_bytes(points))
}
