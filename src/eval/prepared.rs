//! Reading a folder made by `qemesh prepare` as the reference set: split files
//! (`train.txt`, `test.txt`, `val.txt`, one shape id a line) and one safetensors file per
//! shape whose metadata records the source mesh it was made from; `manifest.json` lists
//! every shape's id, file and source.
use crate::data::dataset::read_meta_checked;
use crate::data::prepare::Manifest;
use crate::{Error, Result};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Whether `dir` looks like prepared data (has a manifest or a split file).
pub fn is_prepared(dir: &Path) -> bool {
    ["manifest.json", "train.txt", "test.txt", "val.txt"]
        .iter()
        .any(|f| dir.join(f).is_file())
}

/// Resolve a recorded source path: absolute as is; relative first from the current
/// directory (where `prepare` was run), then from the dataset folder and its parent (the
/// usual layout when `--input` and `--out` were siblings).
fn resolve_source(dir: &Path, source: &str) -> Option<PathBuf> {
    let p = PathBuf::from(source);
    if p.is_absolute() {
        return p.is_file().then_some(p);
    }
    let parent = dir.parent().map(|d| d.join(&p));
    [Some(p.clone()), Some(dir.join(&p)), parent]
        .into_iter()
        .flatten()
        .find(|c| c.is_file())
}

/// The source meshes of the shapes listed in `<dir>/<split>.txt`, looked up in
/// `manifest.json` (or, for an id the manifest lacks, in the shape file's `qemesh` metadata).
/// A shape whose source cannot be found is an error entry (reported and counted by the caller).
pub fn split_sources(dir: &Path, split: &str) -> Result<Vec<Result<PathBuf, (PathBuf, String)>>> {
    let list = dir.join(format!("{split}.txt"));
    let text = std::fs::read_to_string(&list).map_err(|e| Error::io(&list, e))?;
    let manifest_path = dir.join("manifest.json");
    let mut sources: HashMap<String, String> = HashMap::new();
    if manifest_path.is_file() {
        let bytes = std::fs::read(&manifest_path).map_err(|e| Error::io(&manifest_path, e))?;
        let manifest: Manifest = serde_json::from_slice(&bytes)
            .map_err(|e| Error::bad_file(&manifest_path, format!("bad manifest: {e}")))?;
        sources.extend(manifest.shapes.into_iter().map(|e| (e.id, e.source)));
    }
    let mut out = Vec::new();
    for id in text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
    {
        let shape_file = dir.join(format!("{}.safetensors", id.replace('/', "__")));
        let source = match sources.get(id) {
            Some(s) => Ok(s.clone()),
            None => read_meta_checked(&shape_file)
                .map(|m| m.source)
                .map_err(|e| (shape_file.clone(), e.to_string())),
        };
        out.push(source.and_then(|s| {
            resolve_source(dir, &s).ok_or_else(|| {
                (
                    shape_file.clone(),
                    format!("source mesh {s} of shape {id} not found"),
                )
            })
        }));
    }
    if out.is_empty() {
        return Err(Error::bad_file(&list, "split lists no shapes"));
    }
    Ok(out)
}
