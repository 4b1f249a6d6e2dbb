//! Where shapes come from: any folder of OBJ/PLY files (recursive), or a ShapeNet Core v1
//! root (`<root>/<synset>/<model_id>/model.obj`; the v2 layout
//! `<model_id>/models/model_normalized.obj` is accepted too).
use super::synth::Category;
use crate::{Error, Result};
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ShapeSource {
    /// Stable id: the path relative to the input without extension, '/'-separated; for
    /// ShapeNet `<synset>/<model_id>`.
    pub id: String,
    pub path: PathBuf,
    pub category: Option<Category>,
}

impl ShapeSource {
    /// Output file name for this shape ('/' in the id becomes "__").
    pub fn file_name(&self) -> String {
        format!("{}.safetensors", self.id.replace('/', "__"))
    }
}

fn is_synset_dir(name: &str) -> bool {
    name.len() == 8 && name.bytes().all(|b| b.is_ascii_digit())
}

/// The category a path suggests: a component equal to a synset id, or a component (file
/// stem included) that is or starts with a category word ("chair_000012").
fn category_of(rel: &str) -> Option<Category> {
    rel.split('/').find_map(|comp| {
        let lower = comp.to_ascii_lowercase();
        Category::ALL
            .into_iter()
            .find(|c| lower == c.synset_id() || lower.starts_with(c.name()))
    })
}

fn walk(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    let entries = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        let path = entry.path();
        let ty = entry.file_type().map_err(|e| Error::io(&path, e))?;
        if ty.is_dir() {
            walk(&path, out)?;
        } else if path
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| e.eq_ignore_ascii_case("obj") || e.eq_ignore_ascii_case("ply"))
        {
            out.push(path);
        }
    }
    Ok(())
}

/// The mesh of a ShapeNet model folder: `model.obj` (Core v1) or
/// `models/model_normalized.obj` (Core v2).
fn model_file(model_dir: &Path) -> Option<PathBuf> {
    [
        model_dir.join("model.obj"),
        model_dir.join("models").join("model_normalized.obj"),
    ]
    .into_iter()
    .find(|p| p.is_file())
}

/// True when `root` has at least one `<8-digit synset>/<model>/` holding a model file.
pub fn looks_like_shapenet(root: &Path) -> bool {
    let Ok(entries) = std::fs::read_dir(root) else {
        return false;
    };
    entries.flatten().any(|e| {
        let name = e.file_name();
        is_synset_dir(&name.to_string_lossy())
            && std::fs::read_dir(e.path())
                .map(|models| models.flatten().any(|m| model_file(&m.path()).is_some()))
                .unwrap_or(false)
    })
}

/// All shapes under `input`, sorted by id (the stable order sharding relies on). With
/// `category`, only that category: for ShapeNet its synset folder; for a plain folder the
/// files whose path names the category (see `category_of`).
pub fn discover(input: &Path, category: Option<Category>) -> Result<Vec<ShapeSource>> {
    if !input.is_dir() {
        return Err(Error::config(format!(
            "{}: input is not a folder",
            input.display()
        )));
    }
    let mut shapes = Vec::new();
    if looks_like_shapenet(input) {
        let synsets: Vec<PathBuf> = match category {
            Some(c) => vec![input.join(c.synset_id())],
            None => {
                let entries = std::fs::read_dir(input).map_err(|e| Error::io(input, e))?;
                entries
                    .flatten()
                    .filter(|e| is_synset_dir(&e.file_name().to_string_lossy()))
                    .map(|e| e.path())
                    .collect()
            }
        };
        for dir in synsets {
            if !dir.is_dir() {
                return Err(Error::config(format!(
                    "{}: no such synset folder in the ShapeNet root",
                    dir.display()
                )));
            }
            let synset = dir
                .file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            let cat = synset.parse::<Category>().ok();
            for model in std::fs::read_dir(&dir)
                .map_err(|e| Error::io(&dir, e))?
                .flatten()
            {
                if let Some(obj) = model_file(&model.path()) {
                    let id = format!("{synset}/{}", model.file_name().to_string_lossy());
                    shapes.push(ShapeSource {
                        id,
                        path: obj,
                        category: cat,
                    });
                }
            }
        }
    } else {
        let mut files = Vec::new();
        walk(input, &mut files)?;
        for path in files {
            let rel = path.strip_prefix(input).unwrap_or(&path).with_extension("");
            let id = rel
                .components()
                .map(|c| c.as_os_str().to_string_lossy())
                .collect::<Vec<_>>()
                .join("/");
            let cat = category_of(&id);
            if category.is_some() && cat != category {
                continue;
            }
            shapes.push(ShapeSource {
                id,
                path,
                category: cat,
            });
        }
    }
    shapes.sort_by(|a, b| a.id.cmp(&b.id));
    shapes.dedup_by(|a, b| a.id == b.id);
    Ok(shapes)
}

/// The one FNV-1a 64 (splits and per-shape seeds), defined in `geometry::rng`.
pub use crate::geometry::rng::fnv1a64;

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn fnv_reference_values_and_categories() {
        // published FNV-1a 64 test vectors
        assert_eq!(fnv1a64(""), 0xcbf29ce484222325);
        assert_eq!(fnv1a64("a"), 0xaf63dc4c8601ec8c);
        assert_eq!(fnv1a64("foobar"), 0x85944171f73967e8);
        assert_eq!(category_of("synth/chair_000003"), Some(Category::Chair));
        assert_eq!(category_of("03001627/abc"), Some(Category::Chair));
        assert_eq!(category_of("misc/teapot"), None);
    }
}
