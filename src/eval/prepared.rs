//! Reading a folder made by `qemesh prepare` as the reference set: split files
//! (`train.txt`, `test.txt`, `val.txt`, one shape id a line) and one safetensors file per
//! shape whose metadata records the source mesh it was made from.
use crate::{Error, Result};
use std::path::{Path, PathBuf};

/// Metadata keys that may hold the source mesh path, in the order they are tried.
pub const SOURCE_KEYS: [&str; 5] = ["source_path", "source", "source_mesh", "mesh", "path"];

/// Whether `dir` looks like prepared data (has a manifest or a split file).
pub fn is_prepared(dir: &Path) -> bool {
    ["manifest.json", "train.txt", "test.txt", "val.txt"]
        .iter()
        .any(|f| dir.join(f).is_file())
}

/// The `__metadata__` map of a safetensors file, reading only its header.
pub fn safetensors_metadata(path: &Path) -> Result<serde_json::Map<String, serde_json::Value>> {
    use std::io::Read;
    let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut len = [0u8; 8];
    f.read_exact(&mut len).map_err(|e| Error::io(path, e))?;
    let len = u64::from_le_bytes(len);
    if len > 100 << 20 {
        return Err(Error::bad_file(
            path,
            format!("safetensors header of {len} bytes is implausible"),
        ));
    }
    let mut header = vec![0u8; len as usize];
    f.read_exact(&mut header).map_err(|e| Error::io(path, e))?;
    let json: serde_json::Value = serde_json::from_slice(&header)
        .map_err(|e| Error::bad_file(path, format!("bad safetensors header: {e}")))?;
    Ok(json
        .get("__metadata__")
        .and_then(|m| m.as_object())
        .cloned()
        .unwrap_or_default())
}

/// The source meshes of the shapes listed in `<dir>/<split>.txt`. A shape whose file or
/// source cannot be found is returned as an error entry (reported and counted by the caller).
pub fn split_sources(dir: &Path, split: &str) -> Result<Vec<Result<PathBuf, (PathBuf, String)>>> {
    let list = dir.join(format!("{split}.txt"));
    let text = std::fs::read_to_string(&list).map_err(|e| Error::io(&list, e))?;
    let mut out = Vec::new();
    for id in text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
    {
        let st = dir.join(format!("{id}.safetensors"));
        let resolved = safetensors_metadata(&st)
            .map_err(|e| (st.clone(), e.to_string()))
            .and_then(|meta| {
                let source = SOURCE_KEYS
                    .iter()
                    .find_map(|k| meta.get(*k).and_then(|v| v.as_str()))
                    .ok_or_else(|| {
                        (
                            st.clone(),
                            format!("metadata has none of the keys {SOURCE_KEYS:?}"),
                        )
                    })?;
                let p = PathBuf::from(source);
                let p = if p.is_relative() { dir.join(p) } else { p };
                if p.is_file() {
                    Ok(p)
                } else {
                    Err((st.clone(), format!("source mesh {} not found", p.display())))
                }
            });
        out.push(resolved);
    }
    if out.is_empty() {
        return Err(Error::bad_file(&list, "split lists no shapes"));
    }
    Ok(out)
}
