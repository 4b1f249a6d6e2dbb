//! numpy files: `.npy` arrays (little-endian float / integer, C order) and `.npz`
//! archives of them (what `np.savez` writes: a zip whose entries are stored, not
//! compressed). Errors name the file (and the archive entry) and what was found.
use crate::{Error, Result};
use std::path::Path;

const MAGIC: &[u8] = b"\x93NUMPY";

/// A numpy array's shape and values, widened to f64 (exact for float32 / float64 and for
/// integers below 2^53).
#[derive(Clone, Debug, PartialEq)]
pub struct NpyArray {
    pub shape: Vec<usize>,
    /// The dtype as written in the header, e.g. `<f4`.
    pub descr: String,
    pub data: Vec<f64>,
}

impl NpyArray {
    /// Whether the dtype is a float (f4 / f8).
    pub fn is_float(&self) -> bool {
        self.descr.ends_with("f4") || self.descr.ends_with("f8")
    }
}

/// Parse `.npy` bytes; `what` names the file (or `archive:entry`) in errors.
pub fn parse_npy(what: &Path, bytes: &[u8]) -> Result<NpyArray> {
    let bad = |problem: String| Error::bad_file(what, problem);
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err(bad("not a .npy file (missing the \\x93NUMPY magic)".into()));
    }
    let (header_len, header_start) = match bytes[6] {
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
        .ok_or_else(|| bad(format!("no 'descr' in header {header:?}")))?
        .trim_matches(|c| c == '\'' || c == '"')
        .to_string();
    let elem_size = match descr.as_str() {
        "<f4" | "<i4" | "<u4" => 4,
        "<f8" | "<i8" | "<u8" => 8,
        "|u1" | "|i1" | "|b1" => 1,
        d if d.starts_with('>') => {
            return Err(bad(format!(
                "dtype {d} is big-endian; save it little-endian ('<f4' or '<f8')"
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
    let shape: Vec<usize> = shape_text
        .trim_matches(|c| c == '(' || c == ')')
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| bad(format!("bad shape {shape_text}")))
        })
        .collect::<Result<_>>()?;
    let count = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| bad(format!("shape {shape_text} is too large")))?;
    let data = &bytes[data_start..];
    let need = count.saturating_mul(elem_size);
    if data.len() < need {
        return Err(bad(format!(
            "truncated data: shape {shape_text} needs {need} bytes, found {}",
            data.len()
        )));
    }
    let values = data[..need]
        .chunks_exact(elem_size)
        .map(|c| match (descr.as_bytes()[1], elem_size) {
            (b'f', 4) => f32::from_le_bytes(c.try_into().unwrap()) as f64,
            (b'f', 8) => f64::from_le_bytes(c.try_into().unwrap()),
            (b'i', 4) => i32::from_le_bytes(c.try_into().unwrap()) as f64,
            (b'i', 8) => i64::from_le_bytes(c.try_into().unwrap()) as f64,
            (b'u', 4) => u32::from_le_bytes(c.try_into().unwrap()) as f64,
            (b'u', 8) => u64::from_le_bytes(c.try_into().unwrap()) as f64,
            (b'i', 1) => c[0] as i8 as f64,
            _ => c[0] as f64,
        })
        .collect();
    Ok(NpyArray {
        shape,
        descr,
        data: values,
    })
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

/// `.npy` header + data for a float32 array of the given shape (version 1.0, header
/// padded so the data starts on a 64-byte boundary, as numpy writes it).
pub fn npy_bytes_f32(shape: &[usize], values: &[f32]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_text = match dims.len() {
        1 => format!("({},)", dims[0]),
        _ => format!("({})", dims.join(", ")),
    };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape_text}, }}");
    let unpadded = MAGIC.len() + 4 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + values.len() * 4);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

fn u16_at(b: &[u8], at: usize) -> Option<u64> {
    Some(u16::from_le_bytes(b.get(at..at + 2)?.try_into().ok()?) as u64)
}
fn u32_at(b: &[u8], at: usize) -> Option<u64> {
    Some(u32::from_le_bytes(b.get(at..at + 4)?.try_into().ok()?) as u64)
}
fn u64_at(b: &[u8], at: usize) -> Option<u64> {
    Some(u64::from_le_bytes(b.get(at..at + 8)?.try_into().ok()?))
}

/// The arrays of an `.npz` archive, by entry name without `.npy`, in archive order.
/// Reads the zip's central directory (zip64 included: numpy writes its entries with
/// zip64 sizes); compressed entries (`np.savez_compressed`) are refused with a message.
pub fn parse_npz(path: &Path, bytes: &[u8]) -> Result<Vec<(String, NpyArray)>> {
    let bad = |problem: String| Error::bad_file(path, problem);
    let corrupt = || bad("corrupt .npz (zip) structure".into());
    // end of central directory: the last "PK\x05\x06" within the final 64 KiB + 22 bytes
    let tail = bytes.len().saturating_sub(65_557);
    let eocd = (tail..bytes.len().saturating_sub(21))
        .rev()
        .find(|&i| bytes[i..i + 4] == *b"PK\x05\x06")
        .ok_or_else(|| bad("not an .npz file (no zip end-of-central-directory record)".into()))?;
    let mut entries = u16_at(bytes, eocd + 10).ok_or_else(corrupt)?;
    let mut cd = u32_at(bytes, eocd + 16).ok_or_else(corrupt)?;
    if (entries == 0xffff || cd == 0xffff_ffff) && eocd >= 20 {
        // zip64 end-of-central-directory locator right before the record
        let loc = eocd - 20;
        if bytes[loc..loc + 4] == *b"PK\x06\x07" {
            let rec = u64_at(bytes, loc + 8).ok_or_else(corrupt)? as usize;
            if bytes.get(rec..rec + 4) != Some(b"PK\x06\x06") {
                return Err(corrupt());
            }
            entries = u64_at(bytes, rec + 32).ok_or_else(corrupt)?;
            cd = u64_at(bytes, rec + 48).ok_or_else(corrupt)?;
        }
    }
    let mut out = Vec::new();
    let mut at = cd as usize;
    for _ in 0..entries {
        if bytes.get(at..at + 4) != Some(b"PK\x01\x02") {
            return Err(corrupt());
        }
        let method = u16_at(bytes, at + 10).ok_or_else(corrupt)?;
        let mut size = u32_at(bytes, at + 20).ok_or_else(corrupt)?;
        let mut usize_ = u32_at(bytes, at + 24).ok_or_else(corrupt)?;
        let name_len = u16_at(bytes, at + 28).ok_or_else(corrupt)? as usize;
        let extra_len = u16_at(bytes, at + 30).ok_or_else(corrupt)? as usize;
        let comment_len = u16_at(bytes, at + 32).ok_or_else(corrupt)? as usize;
        let mut local = u32_at(bytes, at + 42).ok_or_else(corrupt)?;
        let name_bytes = bytes.get(at + 46..at + 46 + name_len).ok_or_else(corrupt)?;
        let name = String::from_utf8_lossy(name_bytes).to_string();
        // zip64 extended information: the fields saturated in the record, in order
        let extra = bytes
            .get(at + 46 + name_len..at + 46 + name_len + extra_len)
            .ok_or_else(corrupt)?;
        let mut e = 0;
        while e + 4 <= extra.len() {
            let (id, len) = (
                u16_at(extra, e).unwrap(),
                u16_at(extra, e + 2).unwrap() as usize,
            );
            if id == 1 {
                let mut f = e + 4;
                for field in [&mut usize_, &mut size, &mut local] {
                    if *field == 0xffff_ffff {
                        *field = u64_at(extra, f).ok_or_else(corrupt)?;
                        f += 8;
                    }
                }
            }
            e += 4 + len;
        }
        at += 46 + name_len + extra_len + comment_len;
        if method != 0 {
            return Err(bad(format!(
                "entry '{name}' is compressed (np.savez_compressed); save with np.savez instead"
            )));
        }
        let l = local as usize;
        if bytes.get(l..l + 4) != Some(b"PK\x03\x04") {
            return Err(corrupt());
        }
        let ln = u16_at(bytes, l + 26).ok_or_else(corrupt)? as usize;
        let le = u16_at(bytes, l + 28).ok_or_else(corrupt)? as usize;
        let start = l + 30 + ln + le;
        let data = bytes
            .get(start..start.saturating_add(size as usize))
            .ok_or_else(|| bad(format!("entry '{name}' is truncated")))?;
        let key = name.strip_suffix(".npy").unwrap_or(&name).to_string();
        let what = format!("{}:{name}", path.display());
        out.push((key, parse_npy(Path::new(&what), data)?));
    }
    Ok(out)
}

/// A stored (uncompressed) zip of `.npy` entries, like `np.savez` (for tests and tools).
pub fn npz_bytes(entries: &[(&str, Vec<u8>)]) -> Vec<u8> {
    fn crc32(data: &[u8]) -> u32 {
        let mut c = 0xffff_ffffu32;
        for &b in data {
            c ^= b as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    (c >> 1) ^ 0xedb8_8320
                } else {
                    c >> 1
                };
            }
        }
        !c
    }
    let (mut out, mut central) = (Vec::new(), Vec::new());
    for (name, data) in entries {
        let name = format!("{name}.npy");
        let offset = out.len() as u32;
        let crc = crc32(data);
        let fixed = |sig: &[u8], out: &mut Vec<u8>, central: bool| {
            out.extend_from_slice(sig);
            if central {
                out.extend_from_slice(&20u16.to_le_bytes()); // made by
            }
            out.extend_from_slice(&20u16.to_le_bytes()); // version needed
            out.extend_from_slice(&0u16.to_le_bytes()); // flags
            out.extend_from_slice(&0u16.to_le_bytes()); // stored
            out.extend_from_slice(&0u32.to_le_bytes()); // time, date
            out.extend_from_slice(&crc.to_le_bytes());
            out.extend_from_slice(&(data.len() as u32).to_le_bytes());
            out.extend_from_slice(&(data.len() as u32).to_le_bytes());
            out.extend_from_slice(&(name.len() as u16).to_le_bytes());
            out.extend_from_slice(&0u16.to_le_bytes()); // extra
        };
        fixed(b"PK\x03\x04", &mut out, false);
        out.extend_from_slice(name.as_bytes());
        out.extend_from_slice(data);
        fixed(b"PK\x01\x02", &mut central, true);
        central.extend_from_slice(&[0u8; 6]); // comment len, disk, internal attrs
        central.extend_from_slice(&0u32.to_le_bytes()); // external attrs
        central.extend_from_slice(&offset.to_le_bytes());
        central.extend_from_slice(name.as_bytes());
    }
    let cd_offset = out.len() as u32;
    out.extend_from_slice(&central);
    out.extend_from_slice(b"PK\x05\x06");
    out.extend_from_slice(&[0u8; 4]);
    out.extend_from_slice(&(entries.len() as u16).to_le_bytes());
    out.extend_from_slice(&(entries.len() as u16).to_le_bytes());
    out.extend_from_slice(&(central.len() as u32).to_le_bytes());
    out.extend_from_slice(&cd_offset.to_le_bytes());
    out.extend_from_slice(&0u16.to_le_bytes());
    out
}
