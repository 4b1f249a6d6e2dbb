//! Checkpoints: named tensors in a safetensors file, with the model's config and free-form
//! string metadata (training step, latent statistics, ...) in its `__metadata__`.
//!
//! Layouts are PyTorch's, so files move between this crate and PyTorch unchanged: a tensor
//! carries exactly the shape its [`Parameter`] has, and layers store their weights in
//! PyTorch's order — Conv3d weight `[out, in, kd, kh, kw]`, Linear weight `[out, in]`,
//! biases and norm affines `[C]` — row-major, last axis fastest. Files are written as F32;
//! F16, BF16 and F64 tensors load too (converted to f32).
//!
//! The config is a JSON document stored as a string under the metadata key `"config"`;
//! every other key is the caller's. Writes are atomic ([`crate::error::write_atomic`]).
//! Every problem with a file is an [`Error::BadFile`] naming the file and, where there is
//! one, the tensor: too short or truncated, not a safetensors file, a missing tensor, a
//! shape that differs from the parameter's, an unsupported dtype, and (with `strict`)
//! tensors the model does not have.
use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensorError, SafeTensors, View};

use crate::error::write_atomic;
use crate::tensor::{Parameter, Tensor};
use crate::{Error, Result};

/// The metadata key holding the JSON config.
pub const CONFIG_KEY: &str = "config";
/// safetensors' own limit on the JSON header.
const MAX_HEADER_BYTES: u64 = 100_000_000;

/// One tensor read from a file, converted to f32.
#[derive(Clone, Debug, PartialEq)]
pub struct HostTensor {
    pub shape: Vec<usize>,
    /// The dtype it had in the file ("F32", "F16", "BF16", "F64").
    pub dtype: String,
    pub data: Vec<f32>,
}

/// A checkpoint's contents on the CPU.
#[derive(Clone, Debug)]
pub struct Checkpoint {
    /// The file it came from (named in every error).
    pub path: PathBuf,
    /// The JSON config (metadata key `"config"`), if the file has one.
    pub config: Option<String>,
    /// Every other metadata key.
    pub metadata: BTreeMap<String, String>,
    pub tensors: BTreeMap<String, HostTensor>,
}

struct F32View {
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

impl View for &F32View {
    fn dtype(&self) -> Dtype {
        Dtype::F32
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.bytes)
    }
    fn data_len(&self) -> usize {
        self.bytes.len()
    }
}

/// The bytes of a safetensors file holding `tensors` (name, shape, row-major values) as
/// F32, `config` (must be JSON) under `"config"` and `metadata` beside it.
pub fn to_bytes(
    tensors: &[(&str, &[usize], &[f32])],
    config: &str,
    metadata: &BTreeMap<String, String>,
) -> Result<Vec<u8>> {
    serde_json::from_str::<serde_json::Value>(config)
        .map_err(|e| Error::config(format!("checkpoint config is not valid JSON: {e}")))?;
    if metadata.contains_key(CONFIG_KEY) {
        return Err(Error::config(format!(
            "checkpoint metadata key {CONFIG_KEY:?} is reserved for the config"
        )));
    }
    let mut views: BTreeMap<String, F32View> = BTreeMap::new();
    for &(name, shape, data) in tensors {
        if name.is_empty() || name == "__metadata__" {
            return Err(Error::config(format!(
                "checkpoint tensor name {name:?} is not allowed"
            )));
        }
        let numel: usize = shape.iter().product();
        if numel != data.len() {
            return Err(Error::shape(format!(
                "checkpoint tensor {name}: {} values for shape {shape:?}",
                data.len()
            )));
        }
        let view = F32View {
            shape: shape.to_vec(),
            bytes: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        };
        if views.insert(name.to_string(), view).is_some() {
            return Err(Error::config(format!(
                "checkpoint tensor {name} is given twice"
            )));
        }
    }
    let mut info: HashMap<String, String> = metadata.clone().into_iter().collect();
    info.insert(CONFIG_KEY.to_string(), config.to_string());
    safetensors::tensor::serialize(views.iter().map(|(k, v)| (k.as_str(), v)), Some(info))
        .map_err(|e| Error::config(format!("serializing the checkpoint: {e}")))
}

/// Save GPU tensors under the given names (downloads each; writes atomically).
pub fn save(
    path: impl AsRef<Path>,
    tensors: &[(&str, &Tensor)],
    config: &str,
    metadata: &BTreeMap<String, String>,
) -> Result<()> {
    let path = path.as_ref();
    let host: Vec<(&str, Vec<usize>, Vec<f32>)> = tensors
        .iter()
        .map(|(name, t)| Ok((*name, t.shape().to_vec(), t.to_vec()?)))
        .collect::<Result<_>>()?;
    let refs: Vec<(&str, &[usize], &[f32])> = host
        .iter()
        .map(|(n, s, d)| (*n, s.as_slice(), d.as_slice()))
        .collect();
    let bytes = to_bytes(&refs, config, metadata).map_err(|e| e.in_file(path))?;
    write_atomic(path, &bytes)
}

/// Save parameters under their own names.
pub fn save_parameters(
    path: impl AsRef<Path>,
    params: &[&Parameter],
    config: &str,
    metadata: &BTreeMap<String, String>,
) -> Result<()> {
    let values: Vec<Tensor> = params.iter().map(|p| p.tensor()).collect();
    let named: Vec<(&str, &Tensor)> = params.iter().map(|p| p.name()).zip(&values).collect();
    save(path, &named, config, metadata)
}

/// Read a checkpoint and load it into `params` (see [`Checkpoint::load_parameters`]).
pub fn load_parameters(
    path: impl AsRef<Path>,
    params: &[&Parameter],
    strict: bool,
) -> Result<Checkpoint> {
    let ck = Checkpoint::read(path)?;
    ck.load_parameters(params, strict)?;
    Ok(ck)
}

fn f16_to_f32(h: u16) -> f32 {
    let sign = if h & 0x8000 != 0 { -1.0 } else { 1.0 };
    let exp = u32::from((h >> 10) & 0x1f);
    let mant = u32::from(h & 0x3ff);
    match exp {
        0 => sign * mant as f32 * (1.0 / 16_777_216.0), // subnormal: mant · 2^-24
        31 => f32::from_bits((u32::from(h & 0x8000) << 16) | 0x7f80_0000 | (mant << 13)),
        _ => f32::from_bits((u32::from(h & 0x8000) << 16) | ((exp + 112) << 23) | (mant << 13)),
    }
}

fn convert(dtype: Dtype, bytes: &[u8]) -> Option<Vec<f32>> {
    Some(match dtype {
        Dtype::F32 => bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
        Dtype::F64 => bytes
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().expect("8-byte chunk")) as f32)
            .collect(),
        Dtype::F16 => bytes
            .chunks_exact(2)
            .map(|b| f16_to_f32(u16::from_le_bytes([b[0], b[1]])))
            .collect(),
        Dtype::BF16 => bytes
            .chunks_exact(2)
            .map(|b| f32::from_bits(u32::from(u16::from_le_bytes([b[0], b[1]])) << 16))
            .collect(),
        _ => return None,
    })
}

/// A readable account of why `bytes` is not a complete safetensors file, checked before
/// the safetensors parser so that the common cases get a precise message.
fn precheck(bytes: &[u8]) -> std::result::Result<(), String> {
    if bytes.len() < 8 {
        return Err(format!(
            "not a safetensors file: {} bytes, shorter than the 8-byte header length",
            bytes.len()
        ));
    }
    let header_len = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes"));
    let rest = (bytes.len() - 8) as u64;
    if !(2..=MAX_HEADER_BYTES).contains(&header_len) {
        return Err(format!(
            "not a safetensors file: its first 8 bytes give a header length of {header_len}"
        ));
    }
    if header_len > rest {
        return Err(format!(
            "truncated: the header is {header_len} bytes but only {rest} bytes follow the length"
        ));
    }
    let header = &bytes[8..8 + header_len as usize];
    let text = std::str::from_utf8(header)
        .map_err(|e| format!("not a safetensors file: the header is not UTF-8 ({e})"))?;
    let json: serde_json::Value = serde_json::from_str(text)
        .map_err(|e| format!("not a safetensors file: the header is not JSON ({e})"))?;
    let obj = json
        .as_object()
        .ok_or("not a safetensors file: the header is not a JSON object")?;
    // The data section must end exactly where the largest data offset says.
    let mut data_len = 0u64;
    for (name, entry) in obj {
        if name == "__metadata__" {
            continue;
        }
        let offset = |k: usize| {
            entry
                .get("data_offsets")
                .and_then(|o| o.get(k))
                .and_then(|v| v.as_u64())
                .ok_or_else(|| format!("tensor {name}: the header entry has no data_offsets"))
        };
        let (start, end) = (offset(0)?, offset(1)?);
        // Name the tensor whose size disagrees (the parser would only say "some tensor").
        let dims = entry.get("shape").and_then(|s| s.as_array());
        let bytes_per = entry
            .get("dtype")
            .and_then(|d| d.as_str())
            .and_then(dtype_bytes);
        if let (Some(dims), Some(bytes_per)) = (dims, bytes_per) {
            let numel = dims
                .iter()
                .try_fold(1u64, |acc, d| d.as_u64().and_then(|d| acc.checked_mul(d)));
            if let Some(need) = numel.and_then(|n| n.checked_mul(bytes_per)) {
                if end.checked_sub(start) != Some(need) {
                    return Err(format!(
                        "tensor {name}: its shape and dtype need {need} bytes but its data_offsets \
                         are [{start}, {end}]"
                    ));
                }
            }
        }
        data_len = data_len.max(end);
    }
    let have = rest - header_len;
    if have < data_len {
        return Err(format!(
            "truncated: the tensors need {data_len} data bytes but the file holds {have}"
        ));
    }
    if have > data_len {
        return Err(format!(
            "{} unexpected bytes after the tensor data (corrupted or not a safetensors file)",
            have - data_len
        ));
    }
    Ok(())
}

/// Bytes per element of the safetensors dtypes whose elements are whole bytes.
fn dtype_bytes(dtype: &str) -> Option<u64> {
    Some(match dtype {
        "BOOL" | "U8" | "I8" | "F8_E5M2" | "F8_E4M3" | "F8_E8M0" => 1,
        "I16" | "U16" | "F16" | "BF16" => 2,
        "I32" | "U32" | "F32" => 4,
        "I64" | "U64" | "F64" => 8,
        _ => return None,
    })
}

fn describe(e: SafeTensorError) -> String {
    match e {
        SafeTensorError::InvalidOffset(name) => {
            format!("tensor {name}: its data offsets overlap, leave gaps or run past the data")
        }
        SafeTensorError::TensorInvalidInfo => {
            "a tensor's data size disagrees with its shape and dtype".to_string()
        }
        SafeTensorError::InvalidHeaderDeserialization(e) => {
            format!("the header is not valid safetensors JSON ({e})")
        }
        SafeTensorError::ValidationOverflow => "a tensor's shape overflows".to_string(),
        other => format!("invalid safetensors file ({other})"),
    }
}

impl Checkpoint {
    /// Read and parse `path` (every tensor converted to f32 on the CPU).
    pub fn read(path: impl AsRef<Path>) -> Result<Checkpoint> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Checkpoint::from_bytes(path, &bytes)
    }

    /// Parse the bytes of a safetensors file; `path` names it in errors.
    pub fn from_bytes(path: impl AsRef<Path>, bytes: &[u8]) -> Result<Checkpoint> {
        let path = path.as_ref();
        precheck(bytes).map_err(|p| Error::bad_file(path, p))?;
        let st = SafeTensors::deserialize(bytes).map_err(|e| Error::bad_file(path, describe(e)))?;
        let (_, header) =
            SafeTensors::read_metadata(bytes).map_err(|e| Error::bad_file(path, describe(e)))?;
        let mut metadata: BTreeMap<String, String> = header
            .metadata()
            .clone()
            .unwrap_or_default()
            .into_iter()
            .collect();
        let config = metadata.remove(CONFIG_KEY);
        let mut tensors = BTreeMap::new();
        for (name, view) in st.iter() {
            let data = convert(view.dtype(), view.data()).ok_or_else(|| {
                Error::bad_file(
                    path,
                    format!(
                        "tensor {name} has dtype {:?}; checkpoints hold F32 (or F16, BF16, F64) tensors",
                        view.dtype()
                    ),
                )
            })?;
            tensors.insert(
                name.to_string(),
                HostTensor {
                    shape: view.shape().to_vec(),
                    dtype: format!("{:?}", view.dtype()),
                    data,
                },
            );
        }
        Ok(Checkpoint {
            path: path.to_path_buf(),
            config,
            metadata,
            tensors,
        })
    }

    /// The config parsed as JSON (an error naming the file when absent or malformed).
    pub fn config_json(&self) -> Result<serde_json::Value> {
        let text = self.config.as_deref().ok_or_else(|| {
            Error::bad_file(&self.path, format!("no {CONFIG_KEY:?} metadata entry"))
        })?;
        serde_json::from_str(text)
            .map_err(|e| Error::bad_file(&self.path, format!("the config is not JSON: {e}")))
    }

    /// The values of tensor `name`, which must have exactly `shape`.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<&[f32]> {
        let t = self
            .tensors
            .get(name)
            .ok_or_else(|| Error::bad_file(&self.path, format!("missing tensor {name}")))?;
        if t.shape != shape {
            return Err(Error::bad_file(
                &self.path,
                format!("tensor {name} has shape {:?}, expected {shape:?}", t.shape),
            ));
        }
        Ok(&t.data)
    }

    /// Names in the file that `used` does not contain, sorted.
    fn unused(&self, used: &[&str]) -> Vec<String> {
        self.tensors
            .keys()
            .filter(|k| !used.contains(&k.as_str()))
            .cloned()
            .collect()
    }

    /// Write the file's tensors into `targets` (name, tensor) on the GPU. Every name must
    /// be present with the target's shape; all are checked before anything is written.
    /// Returns the file's tensors that no target asked for; with `strict` those are an
    /// error instead.
    pub fn load_tensors(&self, targets: &[(&str, &Tensor)], strict: bool) -> Result<Vec<String>> {
        let names: Vec<&str> = targets.iter().map(|(n, _)| *n).collect();
        let values: Vec<&[f32]> = targets
            .iter()
            .map(|(name, t)| self.get(name, t.shape()))
            .collect::<Result<_>>()?;
        let unused = self.unused(&names);
        if strict && !unused.is_empty() {
            return Err(Error::bad_file(
                &self.path,
                format!(
                    "{} tensors the model does not have: {}",
                    unused.len(),
                    unused.join(", ")
                ),
            ));
        }
        for ((_, t), data) in targets.iter().zip(values) {
            t.gpu().write(t.storage(), bytemuck::cast_slice(data))?;
        }
        Ok(unused)
    }

    /// [`Checkpoint::load_tensors`] into parameters, by their names.
    pub fn load_parameters(&self, params: &[&Parameter], strict: bool) -> Result<Vec<String>> {
        let values: Vec<Tensor> = params.iter().map(|p| p.tensor()).collect();
        let named: Vec<(&str, &Tensor)> = params.iter().map(|p| p.name()).zip(&values).collect();
        self.load_tensors(&named, strict)
    }
}

#[cfg(test)]
mod tests {
    use super::f16_to_f32;

    #[test]
    fn f16_conversion_covers_every_class() {
        assert_eq!(f16_to_f32(0x3c00), 1.0);
        assert_eq!(f16_to_f32(0xc000), -2.0);
        assert_eq!(f16_to_f32(0x7bff), 65504.0);
        assert_eq!(f16_to_f32(0x0001), 2f32.powi(-24));
        assert_eq!(f16_to_f32(0x8000).to_bits(), (-0.0f32).to_bits());
        assert_eq!(f16_to_f32(0x7c00), f32::INFINITY);
        assert!(f16_to_f32(0x7e00).is_nan());
        assert_eq!(f16_to_f32(0x3555), 0.333_251_95);
    }
}
