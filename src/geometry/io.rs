//! Mesh files: OBJ (read with tobj as float64, written as text) and PLY (ASCII and binary
//! little or big endian read, also for point clouds: [`parse_ply_data`]; binary little
//! endian written).
//!
//! Import rules, the same for both formats:
//! - every object / group of an OBJ is kept and merged into one mesh (a ShapeNet model is
//!   a union of parts); [`load_obj_parts`] keeps them apart;
//! - polygons are fan-triangulated;
//! - material libraries are never opened (a missing or broken .mtl cannot fail a load);
//! - vertices with bit-identical positions are welded (after -0.0 -> +0.0), so parts that
//!   share a vertex share its index;
//! - faces that repeat a vertex after welding or have exactly zero area are dropped; a file
//!   left with no face is an error, as are non-finite coordinates, out-of-range indices,
//!   empty files and non-UTF-8 text. Every error names the file and the problem.
use super::Mesh;
use crate::{Error, Result};
use glam::DVec3;
use std::collections::HashMap;
use std::path::Path;

/// Load an OBJ or PLY mesh (by extension, case-insensitive; anything else is read as OBJ).
pub fn load_mesh(path: &Path) -> Result<Mesh> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let mesh = if has_extension(path, "ply") {
        parse_ply(&bytes).map_err(|e| e.in_file(path))?
    } else {
        let parts = parse_obj_parts(&bytes).map_err(|e| e.in_file(path))?;
        let mut all = Mesh::default();
        for p in &parts {
            all.append(p);
        }
        all
    };
    clean(mesh).map_err(|e| e.in_file(path))
}

/// Load an OBJ keeping each object / group (tobj model) as its own mesh, each welded and
/// cleaned like [`load_mesh`]; parts whose faces are all degenerate are dropped (an error
/// only if every part is).
pub fn load_obj_parts(path: &Path) -> Result<Vec<Mesh>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let parts = parse_obj_parts(&bytes).map_err(|e| e.in_file(path))?;
    let mut out = Vec::new();
    let mut last_err = None;
    for p in parts {
        match clean(p) {
            Ok(m) => out.push(m),
            Err(e) => last_err = Some(e),
        }
    }
    if out.is_empty() {
        return Err(last_err
            .unwrap_or_else(|| Error::input("no faces"))
            .in_file(path));
    }
    Ok(out)
}

/// Save a mesh atomically, the format by the extension: OBJ (`.obj`), binary
/// little-endian PLY (`.ply`), binary glTF (`.glb`), glTF with an embedded buffer
/// (`.gltf`) or binary STL (`.stl`); see [`super::export`].
pub fn save_mesh(path: &Path, mesh: &Mesh) -> Result<()> {
    let bytes = mesh_bytes(path, mesh)?;
    crate::error::write_atomic(path, &bytes)
}

/// The bytes [`save_mesh`] writes to `path` (the format by its extension).
pub fn mesh_bytes(path: &Path, mesh: &Mesh) -> Result<Vec<u8>> {
    mesh.validate().map_err(|e| e.in_file(path))?;
    if has_extension(path, "ply") {
        Ok(ply_bytes(mesh))
    } else if has_extension(path, "obj") {
        Ok(obj_bytes(mesh).into_bytes())
    } else if has_extension(path, "glb") {
        Ok(super::export::glb_bytes(mesh))
    } else if has_extension(path, "gltf") {
        Ok(super::export::gltf_text(mesh).into_bytes())
    } else if has_extension(path, "stl") {
        Ok(super::export::stl_bytes(mesh))
    } else {
        Err(Error::config(format!(
            "{}: unknown mesh extension (use .obj, .ply, .glb, .gltf or .stl)",
            path.display()
        )))
    }
}

fn has_extension(path: &Path, ext: &str) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case(ext))
}

/// OBJ text: `v x y z` lines (shortest round-trip formatting, so f64 values survive and a
/// float32 value parses to itself as float32 and as float64), `vn`
/// lines when the mesh has normals, 1-based `f` lines.
pub fn obj_bytes(mesh: &Mesh) -> String {
    obj_bytes_on(
        mesh,
        std::thread::available_parallelism().map_or(1, |t| t.get()),
    )
}

/// Lines per thread below which [`obj_bytes_on`] formats on the calling thread only.
const OBJ_LINES_PER_THREAD: usize = 8192;

/// [`obj_bytes`] formatted on up to `threads` threads: each formats a contiguous range of
/// lines into its own buffer and the buffers are joined in order, so the text does not
/// depend on the thread count.
pub fn obj_bytes_on(mesh: &Mesh, threads: usize) -> String {
    use std::fmt::Write;
    let mut s = String::with_capacity(mesh.positions.len() * 40 + mesh.triangles.len() * 24);
    s.push_str("# written by qemesh\n");
    let p = &mesh.positions;
    format_lines(&mut s, p.len(), threads, 40, |i, s| {
        let _ = writeln!(s, "v {} {} {}", p[i].x, p[i].y, p[i].z);
    });
    let t = &mesh.triangles;
    if let Some(normals) = &mesh.normals {
        format_lines(&mut s, normals.len(), threads, 40, |i, s| {
            let n = normals[i];
            let _ = writeln!(s, "vn {} {} {}", n.x, n.y, n.z);
        });
        format_lines(&mut s, t.len(), threads, 40, |i, s| {
            s.push('f');
            for v in t[i] {
                s.push(' ');
                push_decimal(s, v as u64 + 1);
                s.push_str("//");
                push_decimal(s, v as u64 + 1);
            }
            s.push('\n');
        });
    } else {
        format_lines(&mut s, t.len(), threads, 24, |i, s| {
            s.push('f');
            for v in t[i] {
                s.push(' ');
                push_decimal(s, v as u64 + 1);
            }
            s.push('\n');
        });
    }
    s
}

/// Append `line(i, ..)` for i in 0..n to `out`, in order, the ranges split over up to
/// `threads` scoped threads (`bytes` per line is the buffers' capacity hint).
fn format_lines(
    out: &mut String,
    n: usize,
    threads: usize,
    bytes: usize,
    line: impl Fn(usize, &mut String) + Sync,
) {
    let threads = threads.clamp(1, n.div_ceil(OBJ_LINES_PER_THREAD).max(1));
    if threads == 1 {
        (0..n).for_each(|i| line(i, out));
        return;
    }
    let chunk = n.div_ceil(threads);
    let line = &line;
    let parts: Vec<String> = std::thread::scope(|scope| {
        let handles: Vec<_> = (1..threads)
            .map(|k| {
                scope.spawn(move || {
                    let range = k * chunk..((k + 1) * chunk).min(n);
                    let mut s = String::with_capacity(range.len() * bytes);
                    range.for_each(|i| line(i, &mut s));
                    s
                })
            })
            .collect();
        (0..chunk.min(n)).for_each(|i| line(i, out));
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
            .collect()
    });
    parts.iter().for_each(|p| out.push_str(p));
}

/// Append the decimal digits of `x` (what `{}` writes, without the formatting machinery).
fn push_decimal(s: &mut String, mut x: u64) {
    let mut digits = [0u8; 20];
    let mut k = digits.len();
    loop {
        k -= 1;
        digits[k] = b'0' + (x % 10) as u8;
        x /= 10;
        if x == 0 {
            break;
        }
    }
    // ASCII digits only
    s.push_str(std::str::from_utf8(&digits[k..]).unwrap_or_default());
}

/// Whether every value is a float32 value (so it can be written as one, losslessly).
fn all_f32(values: &[DVec3]) -> bool {
    values.iter().all(|p| p.as_vec3().as_dvec3() == *p)
}

/// Binary PLY; coordinates as `float` when every one is a float32 value (what
/// `ponq::snap` writes), else as `double`.
fn ply_bytes(mesh: &Mesh) -> Vec<u8> {
    let single = all_f32(&mesh.positions) && mesh.normals.as_deref().is_none_or(all_f32);
    let ty = if single { "float" } else { "double" };
    let mut header =
        String::from("ply\nformat binary_little_endian 1.0\ncomment written by qemesh\n");
    header.push_str(&format!("element vertex {}\n", mesh.positions.len()));
    header.push_str(&format!(
        "property {ty} x\nproperty {ty} y\nproperty {ty} z\n"
    ));
    if mesh.normals.is_some() {
        header.push_str(&format!(
            "property {ty} nx\nproperty {ty} ny\nproperty {ty} nz\n"
        ));
    }
    header.push_str(&format!(
        "element face {}\nproperty list uchar uint vertex_indices\nend_header\n",
        mesh.triangles.len()
    ));
    let mut out = header.into_bytes();
    let push = |out: &mut Vec<u8>, p: DVec3| {
        for c in p.to_array() {
            if single {
                out.extend_from_slice(&(c as f32).to_le_bytes());
            } else {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
    };
    for (i, p) in mesh.positions.iter().enumerate() {
        push(&mut out, *p);
        if let Some(normals) = &mesh.normals {
            push(&mut out, normals[i]);
        }
    }
    for t in &mesh.triangles {
        out.push(3);
        for &v in t {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

/// Parse OBJ bytes into one raw (unwelded, unvalidated) mesh per tobj model.
fn parse_obj_parts(bytes: &[u8]) -> Result<Vec<Mesh>> {
    if bytes.iter().all(|b| b.is_ascii_whitespace()) {
        return Err(Error::input("empty file"));
    }
    if let Err(e) = std::str::from_utf8(bytes) {
        return Err(Error::input(format!(
            "not a text OBJ file: invalid UTF-8 at byte {}",
            e.valid_up_to()
        )));
    }
    if bytes.contains(&0) {
        return Err(Error::input("not a text OBJ file: contains NUL bytes"));
    }
    // The update keeps this compiling if another crate turns on a tobj feature that adds
    // option fields (merging, reordering).
    #[allow(clippy::needless_update)]
    let opts = tobj::LoadOptions {
        triangulate: true,
        single_index: false,
        ignore_points: true,
        ignore_lines: true,
        ..Default::default()
    };
    let mut reader = std::io::BufReader::new(bytes);
    // Materials are irrelevant to geometry; never touching the file system for them is
    // what makes missing or broken .mtl files harmless.
    let loaded = tobj::load_obj_buf(&mut reader, &opts, |_| Err(tobj::LoadError::OpenFileFailed));
    let (models, _materials) = loaded.map_err(|e| Error::input(format!("OBJ parse error: {e}")))?;
    let mut parts = Vec::with_capacity(models.len());
    for model in models {
        let m = &model.mesh;
        if m.positions.len() % 3 != 0 || m.indices.len() % 3 != 0 {
            return Err(Error::input(format!(
                "object '{}': malformed vertex or face arrays",
                model.name
            )));
        }
        let positions: Vec<DVec3> = m
            .positions
            .chunks_exact(3)
            .map(|c| DVec3::new(c[0] as f64, c[1] as f64, c[2] as f64))
            .collect();
        let triangles: Vec<[u32; 3]> = m
            .indices
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        parts.push(Mesh::new(positions, triangles));
    }
    if parts.iter().all(|p| p.triangles.is_empty()) {
        return Err(Error::input("no faces"));
    }
    Ok(parts)
}

/// Validate, weld exact duplicates, drop degenerate faces and unused vertices.
fn clean(mut mesh: Mesh) -> Result<Mesh> {
    if mesh.triangles.is_empty() {
        return Err(Error::input("no faces"));
    }
    mesh.normals = None;
    mesh.validate()?;
    let mut index_of: HashMap<[u64; 3], u32> = HashMap::with_capacity(mesh.positions.len());
    let mut positions = Vec::with_capacity(mesh.positions.len());
    let remap: Vec<u32> = mesh
        .positions
        .iter()
        .map(|p| {
            let key = (*p + DVec3::ZERO).to_array().map(f64::to_bits); // -0.0 + 0.0 = +0.0
            *index_of.entry(key).or_insert_with(|| {
                positions.push(*p);
                (positions.len() - 1) as u32
            })
        })
        .collect();
    let total = mesh.triangles.len();
    let triangles: Vec<[u32; 3]> = mesh
        .triangles
        .iter()
        .map(|t| t.map(|v| remap[v as usize]))
        .filter(|&[a, b, c]| {
            if a == b || b == c || a == c {
                return false;
            }
            let (pa, pb, pc) = (
                positions[a as usize],
                positions[b as usize],
                positions[c as usize],
            );
            (pb - pa).cross(pc - pa) != DVec3::ZERO
        })
        .collect();
    if triangles.is_empty() {
        return Err(Error::input(format!(
            "all {total} faces are degenerate (repeated vertices or zero area)"
        )));
    }
    let mut out = Mesh::new(positions, triangles);
    out.remove_unused_vertices();
    Ok(out)
}

// ---------------------------------------------------------------------------------------
// PLY

#[derive(Clone, Copy, Debug, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(name: &str) -> Option<Scalar> {
        Some(match name {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }
    fn read(self, b: &[u8], big: bool) -> f64 {
        let mut le = [0u8; 8];
        le[..b.len()].copy_from_slice(b);
        if big {
            le[..b.len()].reverse();
        }
        let b = &le;
        match self {
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::U8 => b[0] as f64,
            Scalar::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
            Scalar::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
            Scalar::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::F64 => f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]),
        }
    }
}

#[derive(Debug)]
enum Property {
    Scalar {
        name: String,
        ty: Scalar,
    },
    List {
        name: String,
        count: Scalar,
        item: Scalar,
    },
}

#[derive(Debug)]
struct Element {
    name: String,
    count: usize,
    props: Vec<Property>,
}

/// A reader over the PLY body that yields scalars, either from whitespace-separated ASCII
/// tokens or from little- or big-endian binary.
enum Body<'a> {
    Ascii(std::str::SplitAsciiWhitespace<'a>),
    Binary {
        data: &'a [u8],
        pos: usize,
        big: bool,
    },
}

impl Body<'_> {
    fn next(&mut self, ty: Scalar) -> Result<f64> {
        match self {
            Body::Ascii(tokens) => {
                let tok = tokens
                    .next()
                    .ok_or_else(|| Error::input("PLY body ends early (truncated)"))?;
                tok.parse::<f64>()
                    .map_err(|_| Error::input(format!("PLY body: '{tok}' is not a number")))
            }
            Body::Binary { data, pos, big } => {
                let end = *pos + ty.size();
                if end > data.len() {
                    return Err(Error::input("PLY body ends early (truncated)"));
                }
                let v = ty.read(&data[*pos..end], *big);
                *pos = end;
                Ok(v)
            }
        }
    }
}

/// The vertex positions and the (fan-triangulated) faces of a PLY file, and how many
/// face entries it declares: the one PLY reader behind meshes and point clouds.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PlyData {
    pub positions: Vec<DVec3>,
    pub triangles: Vec<[u32; 3]>,
    pub face_entries: usize,
}

/// A PLY mesh (raw: not welded or validated; see [`load_mesh`]).
fn parse_ply(bytes: &[u8]) -> Result<Mesh> {
    let d = parse_ply_data(bytes)?;
    if d.triangles.is_empty() {
        return Err(Error::input("no faces"));
    }
    Ok(Mesh::new(d.positions, d.triangles))
}

/// Parse a PLY file (ASCII, binary little or big endian) into its vertices and faces.
pub fn parse_ply_data(bytes: &[u8]) -> Result<PlyData> {
    if bytes.iter().all(|b| b.is_ascii_whitespace()) {
        return Err(Error::input("empty file"));
    }
    let (header, body_start) = split_header(bytes)?;
    let (format, elements) = parse_header(header)?;
    let mut body = open_body(format.as_deref(), &bytes[body_start..])?;
    // A count larger than the file could hold is a corrupt header: refuse before allocating.
    let (positions, triangles) = read_elements(&elements, &mut body, bytes.len())?;
    let face_entries = elements
        .iter()
        .filter(|e| e.name == "face")
        .map(|e| e.count)
        .sum();
    Ok(PlyData {
        positions,
        triangles,
        face_entries,
    })
}

/// The header's text (up to `end_header`) and where the body starts (after that line's
/// `\n` or `\r\n`).
fn split_header(bytes: &[u8]) -> Result<(&str, usize)> {
    const END: &[u8] = b"end_header";
    let header_end = bytes
        .windows(END.len())
        .position(|w| w == END)
        .ok_or_else(|| Error::input("PLY: no end_header line"))?;
    let mut body_start = header_end + END.len();
    while body_start < bytes.len() && bytes[body_start] != b'\n' {
        body_start += 1;
    }
    body_start = (body_start + 1).min(bytes.len());
    let header = std::str::from_utf8(&bytes[..header_end])
        .map_err(|_| Error::input("PLY header is not text"))?;
    Ok((header, body_start))
}

/// The format line's value and the elements with their properties, in file order.
fn parse_header(header: &str) -> Result<(Option<String>, Vec<Element>)> {
    let mut lines = header.lines().map(str::trim);
    if lines.next() != Some("ply") {
        return Err(Error::input("not a PLY file (first line is not 'ply')"));
    }
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    for line in lines {
        let words: Vec<&str> = line.split_ascii_whitespace().collect();
        match words.as_slice() {
            [] | ["comment", ..] | ["obj_info", ..] => {}
            ["format", f, _version] => format = Some(f.to_string()),
            ["element", name, count] => {
                let count = count
                    .parse()
                    .map_err(|_| Error::input(format!("PLY: bad element count '{count}'")))?;
                elements.push(Element {
                    name: name.to_string(),
                    count,
                    props: Vec::new(),
                });
            }
            ["property", "list", count, item, name] => {
                let (Some(count), Some(item)) = (Scalar::parse(count), Scalar::parse(item)) else {
                    return Err(Error::input(format!("PLY: unknown list types in '{line}'")));
                };
                let el = elements
                    .last_mut()
                    .ok_or_else(|| Error::input("PLY: property before any element"))?;
                el.props.push(Property::List {
                    name: name.to_string(),
                    count,
                    item,
                });
            }
            ["property", ty, name] => {
                let ty = Scalar::parse(ty)
                    .ok_or_else(|| Error::input(format!("PLY: unknown type in '{line}'")))?;
                let el = elements
                    .last_mut()
                    .ok_or_else(|| Error::input("PLY: property before any element"))?;
                el.props.push(Property::Scalar {
                    name: name.to_string(),
                    ty,
                });
            }
            _ => {
                return Err(Error::input(format!(
                    "PLY: unexpected header line '{line}'"
                )))
            }
        }
    }
    Ok((format, elements))
}

fn open_body<'a>(format: Option<&str>, data: &'a [u8]) -> Result<Body<'a>> {
    Ok(match format {
        Some("ascii") => Body::Ascii(
            std::str::from_utf8(data)
                .map_err(|_| Error::input("PLY ascii body is not text"))?
                .split_ascii_whitespace(),
        ),
        Some("binary_little_endian") => Body::Binary {
            data,
            pos: 0,
            big: false,
        },
        Some("binary_big_endian") => Body::Binary {
            data,
            pos: 0,
            big: true,
        },
        Some(other) => {
            return Err(Error::input(format!(
                "PLY format '{other}' is not supported"
            )))
        }
        None => return Err(Error::input("PLY: no format line")),
    })
}

/// Every element's entries: the vertex element's x, y, z and the face element's index
/// lists (fanned into triangles); other elements and properties are read and dropped.
fn read_elements(
    elements: &[Element],
    body: &mut Body,
    limit: usize,
) -> Result<(Vec<DVec3>, Vec<[u32; 3]>)> {
    let mut positions = Vec::new();
    let mut triangles = Vec::new();
    for el in elements {
        if el.count > limit {
            return Err(Error::input(format!(
                "PLY: element '{}' claims {} entries",
                el.name, el.count
            )));
        }
        let is_vertex = el.name == "vertex";
        let is_face = el.name == "face";
        let xyz: Vec<Option<usize>> = ["x", "y", "z"]
            .iter()
            .map(|axis| {
                el.props
                    .iter()
                    .position(|p| matches!(p, Property::Scalar { name, .. } if name == axis))
            })
            .collect();
        if is_vertex && xyz.iter().any(Option::is_none) {
            return Err(Error::input("PLY: vertex element lacks x, y or z"));
        }
        for _ in 0..el.count {
            let mut p = [0.0; 3];
            for (pi, prop) in el.props.iter().enumerate() {
                match prop {
                    Property::Scalar { ty, .. } => {
                        let v = body.next(*ty)?;
                        if let Some(axis) = xyz.iter().position(|&a| a == Some(pi)) {
                            p[axis] = v;
                        }
                    }
                    Property::List { name, count, item } => {
                        let n = body.next(*count)?;
                        if !(0.0..=1024.0).contains(&n) || n.fract() != 0.0 {
                            return Err(Error::input(format!("PLY: bad list length {n}")));
                        }
                        let mut idx = Vec::with_capacity(n as usize);
                        for _ in 0..n as usize {
                            let v = body.next(*item)?;
                            if !(0.0..=u32::MAX as f64).contains(&v) || v.fract() != 0.0 {
                                return Err(Error::input(format!("PLY: bad vertex index {v}")));
                            }
                            idx.push(v as u32);
                        }
                        if is_face && (name == "vertex_indices" || name == "vertex_index") {
                            for i in 1..idx.len().saturating_sub(1) {
                                triangles.push([idx[0], idx[i], idx[i + 1]]);
                            }
                        }
                    }
                }
            }
            if is_vertex {
                positions.push(DVec3::from_array(p));
            }
        }
    }
    Ok((positions, triangles))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The OBJ text is the same on any thread count (ranges joined in order) and is what
    /// plain `{}` formatting of every value gives, with and without normals.
    #[test]
    fn obj_text_is_the_same_on_any_thread_count() {
        let mut rng = crate::geometry::Rng::new(7);
        let n = 3 * OBJ_LINES_PER_THREAD + 17;
        let positions: Vec<DVec3> = (0..n)
            .map(|i| {
                let v = DVec3::new(rng.normal(), rng.normal(), rng.normal())
                    * 10f64.powi(i as i32 % 9 - 4);
                if i % 3 == 0 {
                    v.as_vec3().as_dvec3()
                } else {
                    v
                }
            })
            .collect();
        let triangles: Vec<[u32; 3]> = (0..n as u32 - 2).map(|i| [i, i + 1, i + 2]).collect();
        let mut mesh = Mesh::new(positions, triangles);
        for with_normals in [false, true] {
            if with_normals {
                mesh.normals = Some(mesh.positions.iter().map(|p| p.normalize()).collect());
            }
            let mut plain = String::from("# written by qemesh\n");
            for p in &mesh.positions {
                plain.push_str(&format!("v {} {} {}\n", p.x, p.y, p.z));
            }
            for q in mesh.normals.iter().flatten() {
                plain.push_str(&format!("vn {} {} {}\n", q.x, q.y, q.z));
            }
            for t in &mesh.triangles {
                let [a, b, c] = t.map(|v| v + 1);
                plain.push_str(&if with_normals {
                    format!("f {a}//{a} {b}//{b} {c}//{c}\n")
                } else {
                    format!("f {a} {b} {c}\n")
                });
            }
            for threads in [1, 2, 3, 8] {
                assert!(obj_bytes_on(&mesh, threads) == plain, "{threads} threads");
            }
        }
        let mut s = String::new();
        for x in [0u64, 9, 10, 4294967296, u64::MAX] {
            s.clear();
            push_decimal(&mut s, x);
            assert_eq!(s, x.to_string());
        }
    }

    #[test]
    fn ply_round_trip_and_ascii() {
        let m = Mesh::new(
            vec![DVec3::ZERO, DVec3::X, DVec3::Y, DVec3::Z],
            vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
        );
        let back = parse_ply(&ply_bytes(&m)).unwrap();
        assert_eq!(clean(back).unwrap(), m);
        let ascii = "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n\
                     element face 1\nproperty list uchar int vertex_indices\nend_header\n\
                     0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n";
        let q = clean(parse_ply(ascii.as_bytes()).unwrap()).unwrap();
        assert_eq!(q.triangles, vec![[0, 1, 2], [0, 2, 3]]);
    }

    #[test]
    fn obj_groups_are_merged_and_welded() {
        let obj = "mtllib missing.mtl\no a\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\no b\nv 0 0 0\nv 1 0 0\nv 0 0 1\nf 4 5 6\n";
        let parts = parse_obj_parts(obj.as_bytes()).unwrap();
        assert_eq!(parts.len(), 2);
        let mut all = Mesh::default();
        parts.iter().for_each(|p| all.append(p));
        let m = clean(all).unwrap();
        assert_eq!(m.num_vertices(), 4);
        assert_eq!(m.num_triangles(), 2);
    }
}
