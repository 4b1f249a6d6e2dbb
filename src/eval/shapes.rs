//! Shapes to evaluate: folders of meshes (OBJ / PLY with faces), sampled into point clouds,
//! or of point clouds (`.npy` N×3, PLY with vertices only), used as given.
use super::npy;
use super::ply_points::{read_ply_points, PlyContent};
use crate::data::ground_truth::outer_surface_samples;
use crate::geometry::io::load_mesh;
use crate::geometry::normalize::Normalization;
use crate::geometry::rng::fnv1a64;
use crate::geometry::sample::{sample_surface, SurfaceSamples};
use crate::geometry::{Mesh, Rng};
use crate::{Error, Result};
use glam::DVec3;
use std::path::{Path, PathBuf};

/// Per-shape normalization of the point clouds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Normalize {
    /// Bounding-box centre to 0, longest side 1: [-0.5, 0.5] (PointFlow's protocol).
    Unit,
    /// Bounding-box centre to 0, longest side 2: [-1, 1] (CD comes out 4× larger).
    MinusOneOne,
    /// Coordinates as stored.
    None,
}

impl Normalize {
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "unit" => Ok(Normalize::Unit),
            "minus-one-one" => Ok(Normalize::MinusOneOne),
            "none" => Ok(Normalize::None),
            other => Err(Error::config(format!(
                "--normalize {other}: expected unit, minus-one-one or none"
            ))),
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Normalize::Unit => "unit",
            Normalize::MinusOneOne => "minus-one-one",
            Normalize::None => "none",
        }
    }
    /// Half the longest side after normalization, or None for no normalization.
    fn half_extent(self) -> Option<f64> {
        match self {
            Normalize::Unit => Some(0.5),
            Normalize::MinusOneOne => Some(1.0),
            Normalize::None => None,
        }
    }
}

/// How point clouds are made from the files.
#[derive(Clone, Copy, Debug)]
pub struct CloudParams {
    /// Samples per mesh.
    pub points: usize,
    pub seed: u64,
    /// Normalization of sampled meshes (default `Unit`).
    pub mesh_normalize: Normalize,
    /// Normalization of stored point clouds (default `None`: used as given).
    pub cloud_normalize: Normalize,
    /// Sample meshes on their outer surface only: drop samples on faces buried inside
    /// another closed part or on walls in contact, with the filter `prepare` uses
    /// (`data::ground_truth::outer_surface_samples`).
    pub outer_surface: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ShapeKind {
    Mesh,
    PointCloud,
}

/// One loaded shape.
#[derive(Clone, Debug)]
pub struct Shape {
    /// File name (stable id in reports and the per-shape seed).
    pub name: String,
    pub path: PathBuf,
    pub kind: ShapeKind,
    pub points: Vec<[f32; 3]>,
    /// The mesh as loaded (original coordinates), kept when the caller asks (LFD, mesh checks).
    pub mesh: Option<Mesh>,
}

/// A file that could not be used, and why.
#[derive(Clone, Debug)]
pub struct LoadFailure {
    pub path: PathBuf,
    pub error: String,
}

fn extension(path: &Path) -> Option<String> {
    path.extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
}

/// The shape files of a folder (.obj, .ply, .npy; hidden files skipped), sorted by name.
pub fn list_shape_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let entries = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    let mut files = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        let path = entry.path();
        let hidden = path
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.starts_with('.'));
        if !hidden
            && path.is_file()
            && matches!(extension(&path).as_deref(), Some("obj" | "ply" | "npy"))
        {
            files.push(path);
        }
    }
    files.sort();
    Ok(files)
}

fn normalize_points(points: &mut [[f32; 3]], how: Normalize) {
    let Some(half) = how.half_extent() else {
        return;
    };
    if points.is_empty() {
        return;
    }
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points.iter() {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k] as f64);
            hi[k] = hi[k].max(p[k] as f64);
        }
    }
    let extent = (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max);
    let scale = if extent > 0.0 {
        2.0 * half / extent
    } else {
        1.0
    };
    for p in points.iter_mut() {
        for k in 0..3 {
            p[k] = ((p[k] as f64 - 0.5 * (lo[k] + hi[k])) * scale) as f32;
        }
    }
}

/// Sample a mesh the evaluation's way: `points` area-weighted samples seeded by
/// (seed, name), after normalizing the mesh's bounding box as asked.
pub fn sample_mesh(mesh: &Mesh, name: &str, params: &CloudParams) -> Result<Vec<[f32; 3]>> {
    let norm = match params.mesh_normalize.half_extent() {
        Some(half) => Normalization::fit(mesh, half),
        None => Normalization::identity(),
    };
    let mut rng = Rng::derive(params.seed, fnv1a64(name));
    let samples = if params.outer_surface {
        outer_samples(mesh, params.points, &mut rng)?
    } else {
        sample_surface(mesh, params.points, &mut rng)
    };
    if samples.points.len() != params.points {
        return Err(Error::input(
            "mesh has zero surface area, nothing to sample",
        ));
    }
    Ok(samples
        .points
        .iter()
        .map(|&p: &DVec3| {
            let q = norm.apply(p);
            [q.x as f32, q.y as f32, q.z as f32]
        })
        .collect())
}

/// `points` area-weighted samples of the mesh's outer surface: draw more than needed,
/// filter, keep the first `points` (the draw is uniform, so a prefix of the kept samples
/// is uniform on the outer surface); draw again with 4x as many when too few survive.
fn outer_samples(mesh: &Mesh, points: usize, rng: &mut Rng) -> Result<SurfaceSamples> {
    let mut want = 2 * points;
    for _ in 0..4 {
        let drawn = sample_surface(mesh, want, rng);
        if drawn.points.is_empty() {
            break;
        }
        let mut kept = outer_surface_samples(mesh, drawn);
        if kept.points.len() >= points {
            kept.points.truncate(points);
            kept.normals.truncate(points);
            kept.faces.truncate(points);
            return Ok(kept);
        }
        want *= 4;
    }
    Err(Error::input(
        "no outer surface to sample: the filter dropped (nearly) every sample",
    ))
}

/// Cache file of a mesh's samples: keyed by the file's size and mtime and every parameter
/// that changes the samples.
fn cache_path(path: &Path, name: &str, params: &CloudParams) -> Option<PathBuf> {
    let meta = std::fs::metadata(path).ok()?;
    let mtime = meta
        .modified()
        .ok()?
        .duration_since(std::time::UNIX_EPOCH)
        .ok()?;
    let key = format!(
        "v1;size={};mtime={}.{};points={};seed={};normalize={}{}",
        meta.len(),
        mtime.as_secs(),
        mtime.subsec_nanos(),
        params.points,
        params.seed,
        params.mesh_normalize.name(),
        if params.outer_surface { ";outer" } else { "" }
    );
    let dir = path.parent()?.join(".qemesh-eval-cache");
    Some(dir.join(format!("{name}.{:016x}.npy", fnv1a64(&key))))
}

/// Load one shape file. Meshes are sampled (reading the cache when `use_cache` and the mesh
/// is not needed); point clouds are normalized only if `params.cloud_normalize` says so.
pub fn load_shape(
    path: &Path,
    params: &CloudParams,
    use_cache: bool,
    keep_mesh: bool,
) -> Result<Shape> {
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("shape")
        .to_string();
    let ext = extension(path);
    let stored_points = match ext.as_deref() {
        Some("npy") => Some(npy::read_points(path)?),
        Some("ply") => match read_ply_points(path)? {
            PlyContent::Points(p) => Some(p),
            PlyContent::Mesh => None,
        },
        _ => None,
    };
    if let Some(mut points) = stored_points {
        if points.is_empty() {
            return Err(Error::bad_file(path, "point cloud has no points"));
        }
        normalize_points(&mut points, params.cloud_normalize);
        return Ok(Shape {
            name,
            path: path.to_path_buf(),
            kind: ShapeKind::PointCloud,
            points,
            mesh: None,
        });
    }
    let cache = if use_cache {
        cache_path(path, &name, params)
    } else {
        None
    };
    if let (Some(cache), false) = (&cache, keep_mesh) {
        if let Ok(points) = npy::read_points(cache) {
            if points.len() == params.points {
                return Ok(Shape {
                    name,
                    path: path.to_path_buf(),
                    kind: ShapeKind::Mesh,
                    points,
                    mesh: None,
                });
            }
        }
    }
    let mesh = load_mesh(path)?;
    let points = sample_mesh(&mesh, &name, params).map_err(|e| e.in_file(path))?;
    if let Some(cache) = &cache {
        // The cache is an optimization: a read-only folder just means no cache.
        if let Some(dir) = cache.parent() {
            if std::fs::create_dir_all(dir).is_ok() {
                let _ = npy::write_points(cache, &points);
            }
        }
    }
    Ok(Shape {
        name,
        path: path.to_path_buf(),
        kind: ShapeKind::Mesh,
        points,
        mesh: keep_mesh.then_some(mesh),
    })
}

/// Load many shapes in parallel; files that fail are collected, not fatal.
pub fn load_shapes(
    paths: &[PathBuf],
    params: &CloudParams,
    use_cache: bool,
    keep_mesh: bool,
    progress: &(dyn Fn(u64) + Sync),
) -> (Vec<Shape>, Vec<LoadFailure>) {
    let results = super::matrix::parallel_map(
        paths,
        |p| load_shape(p, params, use_cache, keep_mesh),
        progress,
    );
    let mut shapes = Vec::new();
    let mut failures = Vec::new();
    for (k, r) in results.into_iter().enumerate() {
        match r {
            Ok(s) => shapes.push(s),
            Err(e) => failures.push(LoadFailure {
                path: paths[k].clone(),
                error: e.to_string(),
            }),
        }
    }
    (shapes, failures)
}
