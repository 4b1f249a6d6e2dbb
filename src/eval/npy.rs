//! A minimal reader/writer for `.npy` point clouds: N×3 float32 or float64, little-endian,
//! C order (what numpy writes by default for `np.save(path, points)`). Anything else gets an
//! error that names the file and what was found, so users know how to re-save it.
use crate::{Error, Result};
use std::path::Path;

const MAGIC: &[u8] = b"\x93NUMPY";

/// Parse `.npy` bytes holding an N×3 float array; `path` only names the file in errors.
pub fn parse_points(path: &Path, bytes: &[u8]) -> Result<Vec<[f32; 3]>> {
    let bad = |problem: String| Error::bad_file(path, problem);
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err(bad("not a .npy file (missing the \\x93NUMPY magic)".into()));
    }
    let major = bytes[6];
    let (header_len, header_start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err(bad("truncated .npy header".into()));
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        v => return Err(bad(format!("unsupported .npy format version {v}"))),
    };
    let data_start = header_start + header_len;
    if bytes.len() < data_start {
        return Err(bad("truncated .npy header".into()));
    }
    let header = std::str::from_utf8(&bytes[header_start..data_start])
        .map_err(|_| bad("the .npy header is not text".into()))?;
    let descr = dict_value(header, "descr")
        .ok_or_else(|| bad(format!("no 'descr' in header {header:?}")))?;
    let descr = descr.trim_matches(|c| c == '\'' || c == '"');
    let elem_size = match descr {
        "<f4" => 4,
        "<f8" => 8,
        ">f4" | ">f8" => {
            return Err(bad(format!(
                "dtype {descr} is big-endian; save it little-endian ('<f4' or '<f8')"
            )))
        }
        other => {
            return Err(bad(format!(
                "dtype {other} is not supported; expected float32 '<f4' or float64 '<f8'"
            )))
        }
    };
    let fortran = dict_value(header, "fortran_order")
        .ok_or_else(|| bad(format!("no 'fortran_order' in header {header:?}")))?;
    if fortran.trim() != "False" {
        return Err(bad(
            "array is in Fortran order; save a C-ordered array (np.ascontiguousarray)".into(),
        ));
    }
    let shape_text = dict_value(header, "shape")
        .ok_or_else(|| bad(format!("no 'shape' in header {header:?}")))?;
    let dims: Vec<usize> = shape_text
        .trim_matches(|c| c == '(' || c == ')')
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| bad(format!("bad shape {shape_text}")))
        })
        .collect::<Result<_>>()?;
    if dims.len() != 2 || dims[1] != 3 {
        return Err(bad(format!(
            "shape {shape_text} is not N×3 (a point cloud must be an (N, 3) array)"
        )));
    }
    let n = dims[0];
    let need = n * 3 * elem_size;
    let data = &bytes[data_start..];
    if data.len() < need {
        return Err(bad(format!(
            "truncated data: shape ({n}, 3) needs {need} bytes, found {}",
            data.len()
        )));
    }
    let mut points = Vec::with_capacity(n);
    for i in 0..n {
        let mut p = [0f32; 3];
        for (c, v) in p.iter_mut().enumerate() {
            let o = (i * 3 + c) * elem_size;
            *v = if elem_size == 4 {
                f32::from_le_bytes(data[o..o + 4].try_into().unwrap())
            } else {
                f64::from_le_bytes(data[o..o + 8].try_into().unwrap()) as f32
            };
        }
        if !p.iter().all(|v| v.is_finite()) {
            return Err(bad(format!("point {i} has a non-finite coordinate {p:?}")));
        }
        points.push(p);
    }
    Ok(points)
}

/// The text after `'key':` up to the next top-level comma (a tuple counts as one value).
fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let pattern_sq = format!("'{key}'");
    let pattern_dq = format!("\"{key}\"");
    let at = header
        .find(&pattern_sq)
        .map(|i| i + pattern_sq.len())
        .or_else(|| header.find(&pattern_dq).map(|i| i + pattern_dq.len()))?;
    let rest = header[at..].trim_start().strip_prefix(':')?.trim_start();
    let mut depth = 0;
    for (i, c) in rest.char_indices() {
        match c {
            '(' => depth += 1,
            ')' => {
                depth -= 1;
                if depth == 0 {
                    return Some(&rest[..=i]);
                }
            }
            ',' | '}' if depth == 0 => return Some(rest[..i].trim()),
            _ => {}
        }
    }
    None
}

/// Read an N×3 point cloud from a `.npy` file.
pub fn read_points(path: &Path) -> Result<Vec<[f32; 3]>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_points(path, &bytes)
}

/// Serialize points as a version-1.0 `.npy` file: float32, little-endian, C order.
pub fn points_bytes(points: &[[f32; 3]]) -> Vec<u8> {
    let mut header = format!(
        "{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, 3), }}",
        points.len()
    );
    // numpy pads the header with spaces so the data starts on a 64-byte boundary.
    let unpadded = MAGIC.len() + 4 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + points.len() * 12);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for p in points {
        for v in p {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

/// Write points to `path` as `.npy`, atomically.
pub fn write_points(path: &Path, points: &[[f32; 3]]) -> Result<()> {
    crate::error::write_atomic(path, &points_bytes(points))
}
