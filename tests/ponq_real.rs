//! Remesh the shared real meshes (unions of overlapping convex parts) and check every
//! output: closed, manifold, self-intersection free, outward. All meshes at 32³, a few
//! at 64³ and 128³. Skips with a message when the shared folder is absent.
use qemesh::data::remesh::{remesh_normalized, RemeshOptions};
use qemesh::geometry::io::{load_mesh, save_mesh};
use qemesh::geometry::normalize::normalize_mesh;
use qemesh::ponq::check::check_mesh;
use qemesh::ponq::metrics::{metrics_against, points_chamfer, MetricOptions};
use std::path::PathBuf;

fn shared_meshes() -> Option<Vec<PathBuf>> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let dir = [
        std::env::var("QEMESH_SHARED_DATA").ok().map(PathBuf::from),
        Some(root.join("../shared/data/meshes")),
        Some(PathBuf::from("/work/shared/data/meshes")),
    ]
    .into_iter()
    .flatten()
    .find(|p| p.is_dir());
    let Some(dir) = dir else {
        println!("SKIPPED: shared meshes not found (../shared/data/meshes or QEMESH_SHARED_DATA)");
        return None;
    };
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "obj"))
        .collect();
    files.sort();
    Some(files)
}

fn remesh_file(path: &PathBuf, n: usize, write: bool) -> (f64, f64) {
    let mut mesh = load_mesh(path).unwrap_or_else(|e| panic!("{e}"));
    normalize_mesh(&mut mesh, 0.9);
    let opts = RemeshOptions {
        grid_n: n,
        ..Default::default()
    };
    let r = remesh_normalized(&mesh, &opts);
    let c = check_mesh(&r.mesh);
    assert!(
        c.faces > 0 && c.is_valid_solid(),
        "{} at {n}: {c:?}\n{:?}",
        path.display(),
        r.stats
    );
    if write {
        let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!(
            "ponq_{}_{n}.obj",
            path.file_stem().unwrap().to_string_lossy()
        ));
        save_mesh(&out, &r.mesh).unwrap();
        // the written file reads back as the same valid solid
        let back = check_mesh(&load_mesh(&out).unwrap());
        assert!(
            back.is_valid_solid() && back.faces == c.faces,
            "{}: {back:?}",
            out.display()
        );
    }
    let refs = r.reference(100_000);
    let m = metrics_against(&refs, &r.mesh, &MetricOptions::default(), 6);
    let own = points_chamfer(&r.ponq.points, &refs);
    println!(
        "{} n={n}: faces {} CD {:.3e} (PoNQ points {own:.3e}) F {:.3} extract {:.0} ms",
        path.display(),
        c.faces,
        m.chamfer,
        m.f_score,
        r.stats.ms_total()
    );
    (m.chamfer, own)
}

#[test]
fn every_shared_mesh_at_32() {
    let Some(files) = shared_meshes() else { return };
    assert!(!files.is_empty());
    let mut far = Vec::new();
    for (i, f) in files.iter().enumerate() {
        let (cd, own) = remesh_file(f, 32, i < 4);
        if cd > 2.0 * own {
            far.push(format!("{} ({cd:.2e} vs {own:.2e})", f.display()));
        }
    }
    // the extraction must not lose what the representation holds (sweep at 32³: the worst
    // shape is at 0.85x the PoNQ points' own)
    assert!(
        far.is_empty(),
        "CD above 2x the PoNQ points' own: {} of {}: {far:?}",
        far.len(),
        files.len()
    );
}

#[test]
fn a_few_shared_meshes_at_64_and_128() {
    let Some(files) = shared_meshes() else { return };
    let pick = |name: &str| {
        files
            .iter()
            .find(|f| f.file_stem().is_some_and(|s| s == name))
            .cloned()
    };
    for (name, n) in [
        ("duck_vhacd", 64),
        ("table", 64),
        ("random_007", 64),
        // parts facing each other across sub-cell slits (the contact tolerance)
        ("random_008", 64),
        ("random_012", 64),
        ("torus", 128),
    ] {
        match pick(name) {
            Some(f) => {
                let (cd, own) = remesh_file(&f, n, true);
                assert!(
                    cd <= 2.0 * own,
                    "{name} at {n}: CD {cd} vs PoNQ points {own}"
                );
            }
            None => println!("{name}.obj not in the shared folder; skipped"),
        }
    }
}
