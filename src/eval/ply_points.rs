//! PLY files that hold only vertices (point clouds). A PLY with faces is a mesh and goes to
//! the mesh loader instead; [`read_ply_points`] says which one a file is.
use crate::{Error, Result};
use std::path::Path;

/// What a PLY file holds.
pub enum PlyContent {
    /// No faces (no `face` element, or zero of them): the vertex positions.
    Points(Vec<[f32; 3]>),
    /// The file has faces: load it as a mesh.
    Mesh,
}

#[derive(Clone, Copy, PartialEq)]
enum Format {
    Ascii,
    LittleEndian,
    BigEndian,
}

struct Element {
    name: String,
    count: usize,
    /// (name, scalar type) of scalar properties; lists are (name, None) with their types in `lists`.
    props: Vec<(String, Prop)>,
}

#[derive(Clone, Copy)]
enum Prop {
    Scalar(usize),
    List(usize, usize),
}

fn type_size(t: &str) -> Option<usize> {
    Some(match t {
        "char" | "uchar" | "int8" | "uint8" => 1,
        "short" | "ushort" | "int16" | "uint16" => 2,
        "int" | "uint" | "int32" | "uint32" | "float" | "float32" => 4,
        "double" | "float64" => 8,
        _ => return None,
    })
}

/// Read a PLY file; vertex-only files yield their points, files with faces yield `Mesh`.
pub fn read_ply_points(path: &Path) -> Result<PlyContent> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_ply_points(path, &bytes)
}

pub fn parse_ply_points(path: &Path, bytes: &[u8]) -> Result<PlyContent> {
    let bad = |p: String| Error::bad_file(path, p);
    let end_marker = b"end_header";
    let header_end = bytes
        .windows(end_marker.len())
        .position(|w| w == end_marker)
        .ok_or_else(|| bad("not a PLY file (no end_header)".into()))?;
    let mut body_start = header_end + end_marker.len();
    while body_start < bytes.len() && bytes[body_start] != b'\n' {
        body_start += 1;
    }
    body_start += 1;
    let header = std::str::from_utf8(&bytes[..header_end])
        .map_err(|_| bad("PLY header is not text".into()))?;
    let mut lines = header.lines();
    if lines.next().map(str::trim) != Some("ply") {
        return Err(bad("not a PLY file (first line is not 'ply')".into()));
    }
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    for line in lines {
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            ["format", f, ..] => {
                format = Some(match *f {
                    "ascii" => Format::Ascii,
                    "binary_little_endian" => Format::LittleEndian,
                    "binary_big_endian" => Format::BigEndian,
                    other => return Err(bad(format!("unknown PLY format {other}"))),
                })
            }
            ["element", name, count] => elements.push(Element {
                name: name.to_string(),
                count: count
                    .parse()
                    .map_err(|_| bad(format!("bad element count in {line:?}")))?,
                props: Vec::new(),
            }),
            ["property", "list", ct, it, name] => {
                let el = elements
                    .last_mut()
                    .ok_or_else(|| bad("property before any element".into()))?;
                let (c, i) = (type_size(ct), type_size(it));
                let (Some(c), Some(i)) = (c, i) else {
                    return Err(bad(format!("unknown type in {line:?}")));
                };
                el.props.push((name.to_string(), Prop::List(c, i)));
            }
            ["property", t, name] => {
                let el = elements
                    .last_mut()
                    .ok_or_else(|| bad("property before any element".into()))?;
                let size = type_size(t).ok_or_else(|| bad(format!("unknown type in {line:?}")))?;
                el.props.push((format!("{name}:{t}"), Prop::Scalar(size)));
            }
            _ => {}
        }
    }
    let format = format.ok_or_else(|| bad("PLY header has no format line".into()))?;
    if elements.iter().any(|e| e.name == "face" && e.count > 0) {
        return Ok(PlyContent::Mesh);
    }
    let vertex_index = elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or_else(|| bad("PLY has no vertex element".into()))?;
    let vertex = &elements[vertex_index];
    let find = |axis: &str| {
        vertex
            .props
            .iter()
            .position(|(n, _)| n.split(':').next() == Some(axis))
            .ok_or_else(|| bad(format!("vertex element has no '{axis}' property")))
    };
    let (ix, iy, iz) = (find("x")?, find("y")?, find("z")?);
    let body = &bytes[body_start.min(bytes.len())..];
    let mut points = Vec::with_capacity(vertex.count);
    if format == Format::Ascii {
        let text =
            std::str::from_utf8(body).map_err(|_| bad("ASCII PLY body is not text".into()))?;
        let mut rows = text.lines().filter(|l| !l.trim().is_empty());
        // Elements before `vertex` are skipped row by row (one row per item).
        for e in &elements[..vertex_index] {
            for _ in 0..e.count {
                rows.next();
            }
        }
        for i in 0..vertex.count {
            let row = rows
                .next()
                .ok_or_else(|| bad(format!("file ends at vertex {i} of {}", vertex.count)))?;
            let values: Vec<&str> = row.split_whitespace().collect();
            let get = |k: usize| -> Result<f32> {
                values
                    .get(k)
                    .and_then(|s| s.parse::<f64>().ok())
                    .map(|v| v as f32)
                    .ok_or_else(|| bad(format!("vertex {i}: bad row {row:?}")))
            };
            points.push([get(ix)?, get(iy)?, get(iz)?]);
        }
    } else {
        let mut at = 0usize;
        let little = format == Format::LittleEndian;
        let read_uint = |at: usize, size: usize| -> Option<u64> {
            let s = body.get(at..at + size)?;
            let mut v = 0u64;
            for k in 0..size {
                let b = if little { s[size - 1 - k] } else { s[k] };
                v = (v << 8) | b as u64;
            }
            Some(v)
        };
        let truncated = || bad("binary PLY body is truncated".into());
        let skip_item = |e: &Element, at: &mut usize| -> Result<()> {
            for (_, p) in &e.props {
                match *p {
                    Prop::Scalar(s) => *at += s,
                    Prop::List(c, i) => {
                        let n = read_uint(*at, c).ok_or_else(truncated)? as usize;
                        *at += c + n * i;
                    }
                }
            }
            Ok(())
        };
        for e in &elements[..vertex_index] {
            for _ in 0..e.count {
                skip_item(e, &mut at)?;
            }
        }
        for i in 0..vertex.count {
            let mut p = [0f32; 3];
            for (k, (name, prop)) in vertex.props.iter().enumerate() {
                let Prop::Scalar(size) = *prop else {
                    let Prop::List(c, isz) = *prop else {
                        unreachable!()
                    };
                    let n = read_uint(at, c).ok_or_else(truncated)? as usize;
                    at += c + n * isz;
                    continue;
                };
                let slot = if k == ix {
                    Some(0)
                } else if k == iy {
                    Some(1)
                } else if k == iz {
                    Some(2)
                } else {
                    None
                };
                if let Some(slot) = slot {
                    let raw = read_uint(at, size).ok_or_else(truncated)?;
                    let ty = name.split(':').nth(1).unwrap_or("float");
                    p[slot] = match (ty, size) {
                        ("float" | "float32", 4) => f32::from_bits(raw as u32),
                        (_, 8) if ty.starts_with('d') || ty == "float64" => {
                            f64::from_bits(raw) as f32
                        }
                        _ => {
                            return Err(bad(format!(
                                "vertex {i}: coordinate type {ty} is not a float"
                            )))
                        }
                    };
                }
                at += size;
            }
            if at > body.len() {
                return Err(truncated());
            }
            points.push(p);
        }
    }
    if let Some(i) = points.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        return Err(bad(format!(
            "vertex {i} has a non-finite coordinate {:?}",
            points[i]
        )));
    }
    if points.is_empty() {
        return Err(bad("PLY has neither faces nor vertices".into()));
    }
    Ok(PlyContent::Points(points))
}
