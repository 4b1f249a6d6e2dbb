//! `qemesh eval --shard I/N` and `--merge`: the distance matrices (the evaluation's cost,
//! quadratic in the set sizes) computed in N independent jobs, each taking the rows
//! i ≡ I (mod N) of every matrix, and merged back into the whole matrices, entry for entry
//! those one process computes. A partial file holds its rows' entries as the bits of each
//! f64 (JSON numbers would not round-trip every float), and the fingerprint of its
//! evaluation (metrics, protocol, the loaded shapes in order), which every shard and the
//! merge must share.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::matrix::{owns_row, DistMatrix};
use crate::{Error, Result};

/// The format tag of a partial file.
const FORMAT: &str = "qemesh eval partial matrices 1";

/// Whether the matrix of this name is one set against itself (symmetric, computed right
/// of the diagonal).
pub fn is_symmetric(name: &str) -> bool {
    name.ends_with("/gen_gen") || name.ends_with("/ref_ref")
}

/// The partial file of shard `(i, n)` in `dir`.
pub fn partial_path(dir: &Path, (i, n): (usize, usize)) -> PathBuf {
    dir.join(format!("eval.shard-{i}-of-{n}.json"))
}

/// Write the rows of shard `(i, n)` of `matrices` (the other rows are not read).
pub fn write_partial(
    dir: &Path,
    shard: (usize, usize),
    fingerprint: &serde_json::Value,
    matrices: &[(String, DistMatrix)],
) -> Result<PathBuf> {
    let mut out = serde_json::Map::new();
    for (name, m) in matrices {
        let sym = is_symmetric(name);
        let rows: Vec<serde_json::Value> = (0..m.rows)
            .filter(|&r| owns_row(Some(shard), r))
            .map(|r| {
                let from = if sym { r + 1 } else { 0 };
                let bits: Vec<u64> = (from..m.cols).map(|c| m.get(r, c).to_bits()).collect();
                serde_json::json!([r, bits])
            })
            .collect();
        out.insert(
            name.clone(),
            serde_json::json!({"rows": m.rows, "cols": m.cols, "entries": rows}),
        );
    }
    let doc = serde_json::json!({
        "format": FORMAT,
        "shard": {"index": shard.0, "of": shard.1},
        "fingerprint": fingerprint,
        "matrices": out,
    });
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let path = partial_path(dir, shard);
    let text = serde_json::to_string(&doc).expect("plain JSON");
    crate::error::write_atomic(&path, text.as_bytes())?;
    Ok(path)
}

/// Read every partial file of `dir` and assemble the whole matrices. Every file must carry
/// `fingerprint` (the merging run's own), the shards must be 0..N of one N, each once, and
/// together cover every entry.
pub fn merge_partials(
    dir: &Path,
    fingerprint: &serde_json::Value,
) -> Result<BTreeMap<String, DistMatrix>> {
    let files = partial_files(dir)?;
    let mut seen: Vec<Option<PathBuf>> = Vec::new();
    let mut merged: BTreeMap<String, DistMatrix> = BTreeMap::new();
    for path in &files {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let doc: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| Error::bad_file(path, format!("not a partial-matrix file: {e}")))?;
        if doc["format"] != FORMAT {
            return Err(Error::bad_file(
                path,
                "not a partial-matrix file of qemesh eval",
            ));
        }
        let (i, n) = match (doc["shard"]["index"].as_u64(), doc["shard"]["of"].as_u64()) {
            (Some(i), Some(n)) if i < n => (i as usize, n as usize),
            _ => return Err(Error::bad_file(path, "no valid shard index")),
        };
        if seen.is_empty() {
            seen = vec![None; n];
        } else if seen.len() != n {
            return Err(Error::config(format!(
                "{}: shard {i}/{n}, but other partials in {} are of {} shards",
                path.display(),
                dir.display(),
                seen.len()
            )));
        }
        if let Some(other) = &seen[i] {
            return Err(Error::config(format!(
                "shard {i}/{n} twice: {} and {}",
                other.display(),
                path.display()
            )));
        }
        seen[i] = Some(path.clone());
        if &doc["fingerprint"] != fingerprint {
            return Err(Error::config(format!(
                "{} was computed for another evaluation (its shapes, metrics or protocol \
                 differ from this command's): run every shard and the merge with the same \
                 --generated, --reference, --metrics, --points, --seed, --normalize, --emd \
                 and --reference-surface",
                path.display()
            )));
        }
        add_partial(path, &doc["matrices"], &mut merged)?;
    }
    if let Some(missing) = seen.iter().position(Option::is_none) {
        return Err(Error::config(format!(
            "{}: shard {missing}/{} is missing (run `qemesh eval --shard {missing}/{}` \
             with the same arguments)",
            dir.display(),
            seen.len(),
            seen.len()
        )));
    }
    for (name, m) in &merged {
        if let Some(k) = m.data.iter().position(|v| v.is_nan()) {
            return Err(Error::config(format!(
                "{}: matrix {name} has no entry ({}, {}) in any partial",
                dir.display(),
                k / m.cols,
                k % m.cols
            )));
        }
    }
    Ok(merged)
}

/// The partial files of `dir`, sorted; an error when there are none.
fn partial_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("eval.shard-") && n.ends_with(".json"))
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(Error::config(format!(
            "{}: no partial matrices (eval.shard-I-of-N.json, written by `qemesh eval \
             --shard I/N --partials {}`)",
            dir.display(),
            dir.display()
        )));
    }
    Ok(files)
}

/// Copy one partial file's rows into `merged` (each matrix made on first sight).
fn add_partial(
    path: &Path,
    matrices: &serde_json::Value,
    merged: &mut BTreeMap<String, DistMatrix>,
) -> Result<()> {
    let bad = |what: String| Error::bad_file(path, what);
    let list = matrices
        .as_object()
        .ok_or_else(|| bad("no matrices".into()))?;
    for (name, m) in list {
        let (rows, cols) = match (m["rows"].as_u64(), m["cols"].as_u64()) {
            (Some(r), Some(c)) => (r as usize, c as usize),
            _ => return Err(bad(format!("matrix {name} has no size"))),
        };
        let sym = is_symmetric(name);
        let target = merged.entry(name.clone()).or_insert_with(|| {
            let mut data = vec![f64::NAN; rows * cols];
            if sym {
                (0..rows.min(cols)).for_each(|d| data[d * cols + d] = 0.0);
            }
            DistMatrix::new(rows, cols, data)
        });
        if (target.rows, target.cols) != (rows, cols) {
            return Err(bad(format!(
                "matrix {name} is {rows}×{cols}, other partials' {}×{}",
                target.rows, target.cols
            )));
        }
        for entry in m["entries"].as_array().into_iter().flatten() {
            let r = entry[0].as_u64().map(|r| r as usize).filter(|&r| r < rows);
            let (Some(r), Some(bits)) = (r, entry[1].as_array()) else {
                return Err(bad(format!("matrix {name}: a malformed row")));
            };
            let from = if sym { r + 1 } else { 0 };
            if bits.len() != cols.saturating_sub(from) {
                return Err(bad(format!(
                    "matrix {name}: row {r} has {} entries",
                    bits.len()
                )));
            }
            for (c, b) in (from..cols).zip(bits) {
                let v = f64::from_bits(b.as_u64().ok_or_else(|| bad(format!("{name}: an entry")))?);
                target.data[r * cols + c] = v;
                if sym {
                    target.data[c * cols + r] = v;
                }
            }
        }
    }
    Ok(())
}
