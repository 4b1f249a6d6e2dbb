//! `qemesh eval` end to end on small folders: the JSON keys, bad files counted not fatal,
//! identical folders, the sample cache, point-cloud folders and prepared reference data.
use qemesh::data::synth::Category;
use qemesh::eval::matrix::DistanceBackend;
use qemesh::eval::npy::write_points;
use qemesh::eval::pipeline::{evaluate, EmdVariant, EvalConfig, MetricSet, NoProgress};
use qemesh::testing::{temp_dir, write_synth_meshes};
use std::path::{Path, PathBuf};

fn write_chairs(dir: &Path, seeds: std::ops::Range<u64>) {
    write_synth_meshes(dir, Category::Chair, "chair_", seeds);
}

fn config(generated: &Path, reference: &Path, metrics: &str) -> EvalConfig {
    EvalConfig {
        generated: generated.to_path_buf(),
        reference: reference.to_path_buf(),
        split: None,
        metrics: MetricSet::parse(metrics).unwrap(),
        points: 256,
        seed: 0,
        normalize: None,
        emd: EmdVariant::Approx,
        use_cache: false,
        backend: DistanceBackend::Cpu,
        reference_outer_surface: false,
    }
}

/// The shared real meshes: QEMESH_SHARED_DATA, else ../shared/data/meshes beside the crate,
/// else /work/shared/data/meshes.
fn shared_meshes() -> Option<PathBuf> {
    let candidates = [
        std::env::var_os("QEMESH_SHARED_DATA").map(PathBuf::from),
        Some(Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/meshes")),
        Some(PathBuf::from("/work/shared/data/meshes")),
    ];
    candidates.into_iter().flatten().find(|p| p.is_dir())
}

#[test]
fn full_table_on_two_folders_with_a_bad_file() {
    let root = temp_dir("full");
    let (gen, refs) = (root.join("gen"), root.join("ref"));
    std::fs::create_dir_all(&gen).unwrap();
    std::fs::create_dir_all(&refs).unwrap();
    write_chairs(&gen, 0..4);
    write_chairs(&refs, 10..14);
    std::fs::write(gen.join("broken.obj"), "v 0 0 0\nf 1 2 3\n").unwrap();
    let report = evaluate(&config(&gen, &refs, "cd,emd,lfd,jsd,mesh"), &NoProgress).unwrap();
    let json = report.to_json();
    let mut keys: Vec<&str> = json
        .as_object()
        .unwrap()
        .keys()
        .map(|k| k.as_str())
        .collect();
    keys.sort();
    let mut expected = vec![
        "mmd_cd",
        "cov_cd",
        "nna_cd",
        "mmd_emd",
        "cov_emd",
        "nna_emd",
        "mmd_lfd",
        "cov_lfd",
        "nna_lfd",
        "jsd",
        "watertight",
        "manifold",
        "self_intersecting",
        "protocol",
    ];
    expected.sort();
    assert_eq!(keys, expected);
    assert_eq!(json["protocol"]["generated"]["count"], 4);
    // the perfect generator's 1-NNA at the loaded set sizes, in closed form
    let (g, r) = (
        json["protocol"]["generated"]["count"].as_u64().unwrap() as usize,
        json["protocol"]["reference"]["count"].as_u64().unwrap() as usize,
    );
    let ideal = qemesh::eval::metrics::nna_ideal(g, r).unwrap();
    assert_eq!(json["protocol"]["nna_ideal"].as_f64().unwrap(), ideal);
    assert_eq!(json["protocol"]["generated"]["failed"], 1);
    assert!(json["protocol"]["generated"]["failures"][0]["file"]
        .as_str()
        .unwrap()
        .ends_with("broken.obj"));
    assert_eq!(json["protocol"]["points"], 256);
    assert_eq!(json["protocol"]["normalize_meshes"], "unit");
    for key in ["mmd_cd", "mmd_emd", "mmd_lfd", "jsd"] {
        assert!(json[key].as_f64().unwrap() > 0.0, "{key} = {}", json[key]);
    }
    for key in [
        "cov_cd", "nna_cd", "cov_emd", "nna_emd", "cov_lfd", "nna_lfd",
    ] {
        let v = json[key].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&v), "{key} = {v} is a fraction");
    }
    // shapes normalized to [-0.5, 0.5]: CD between different chairs is a few 1e-3, EMD ~0.1
    let cd = json["mmd_cd"].as_f64().unwrap();
    assert!(cd > 1e-4 && cd < 0.1, "{cd}");
    let table = report.table();
    assert!(
        table.contains("MMD")
            && table.contains("COV")
            && table.contains("1-NNA")
            && table.contains("JSD"),
        "{table}"
    );
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn outer_surface_references_drop_buried_faces() {
    // The reference is a box with a second box buried inside it (a source made of
    // overlapping parts); the generated shape is the outer box alone, a perfect solid.
    use glam::DVec3;
    use qemesh::geometry::io::save_mesh;
    use qemesh::geometry::primitives::cuboid;
    let root = temp_dir("outer-surface");
    let (gen, reference) = (root.join("gen"), root.join("ref"));
    std::fs::create_dir_all(&gen).unwrap();
    std::fs::create_dir_all(&reference).unwrap();
    let outer = cuboid(DVec3::ZERO, DVec3::new(1.0, 0.5, 0.5));
    let mut parts = outer.clone();
    parts.append(&cuboid(DVec3::ZERO, DVec3::new(0.3, 0.2, 0.2)));
    save_mesh(&gen.join("box.obj"), &outer).unwrap();
    save_mesh(&reference.join("box_with_buried_part.obj"), &parts).unwrap();
    let score = |outer_only: bool| {
        let mut c = config(&gen, &reference, "cd");
        c.points = 1024;
        c.reference_outer_surface = outer_only;
        let r = evaluate(&c, &NoProgress).unwrap();
        let surface = r.protocol["reference"]["surface"]
            .as_str()
            .unwrap()
            .to_string();
        (r.cd.unwrap().mmd, surface)
    };
    let (all, s_all) = score(false);
    let (outer_only, s_outer) = score(true);
    assert_eq!((s_all.as_str(), s_outer.as_str()), ("all", "outer"));
    // 11 % of the reference's area is buried 0.15 deep (unit frame): every face counts it.
    assert!(
        outer_only < 0.4 * all,
        "outer-surface CD {outer_only} against every-face CD {all}"
    );
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn identical_folders_give_zero_mmd_and_full_coverage() {
    let root = temp_dir("same");
    write_chairs(&root, 0..3);
    let report = evaluate(&config(&root, &root, "cd,emd,lfd"), &NoProgress).unwrap();
    let (cd, emd, lfd) = (report.cd.unwrap(), report.emd.unwrap(), report.lfd.unwrap());
    assert_eq!(cd.mmd, 0.0);
    assert_eq!(cd.cov, 1.0);
    assert_eq!(lfd.mmd, 0.0);
    assert_eq!(lfd.cov, 1.0);
    assert!(
        emd.mmd < 1e-3,
        "approxmatch of identical clouds is ~0: {}",
        emd.mmd
    );
    assert_eq!(emd.cov, 1.0);
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn cache_is_written_and_gives_the_same_clouds() {
    let root = temp_dir("cache");
    let (gen, refs) = (root.join("gen"), root.join("ref"));
    std::fs::create_dir_all(&gen).unwrap();
    std::fs::create_dir_all(&refs).unwrap();
    write_chairs(&gen, 0..2);
    write_chairs(&refs, 5..7);
    let mut c = config(&gen, &refs, "cd,jsd");
    c.use_cache = true;
    let first = evaluate(&c, &NoProgress).unwrap();
    let cached: Vec<_> = std::fs::read_dir(gen.join(".qemesh-eval-cache"))
        .unwrap()
        .collect();
    assert_eq!(cached.len(), 2);
    let second = evaluate(&c, &NoProgress).unwrap();
    assert_eq!(first.cd, second.cd);
    assert_eq!(first.jsd, second.jsd);
    // another seed is another cache entry and other samples
    c.seed = 1;
    let third = evaluate(&c, &NoProgress).unwrap();
    assert_eq!(
        std::fs::read_dir(gen.join(".qemesh-eval-cache"))
            .unwrap()
            .count(),
        4
    );
    assert_ne!(first.cd, third.cd);
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn point_cloud_folders_are_used_as_given() {
    let root = temp_dir("npy");
    let (a, b) = (root.join("a"), root.join("b"));
    std::fs::create_dir_all(&a).unwrap();
    std::fs::create_dir_all(&b).unwrap();
    // the same clouds, b at 10× the scale: without normalization CD grows 100×
    let mut rng = qemesh::geometry::Rng::new(4);
    for i in 0..3 {
        let pts: Vec<[f32; 3]> = (0..128)
            .map(|_| [rng.f32() - 0.5 + i as f32, rng.f32() - 0.5, rng.f32() - 0.5])
            .collect();
        write_points(&a.join(format!("{i}.npy")), &pts).unwrap();
        let big: Vec<[f32; 3]> = pts
            .iter()
            .map(|p| [p[0] * 10.0, p[1] * 10.0, p[2] * 10.0])
            .collect();
        write_points(&b.join(format!("{i}.npy")), &big).unwrap();
    }
    let same = evaluate(&config(&a, &a, "cd,lfd"), &NoProgress).unwrap();
    assert_eq!(same.cd.unwrap().mmd, 0.0);
    assert!(same.lfd.is_none(), "LFD needs meshes");
    let scaled = evaluate(&config(&a, &b, "cd"), &NoProgress).unwrap();
    assert!(scaled.cd.unwrap().mmd > 1.0, "{:?}", scaled.cd);
    // asked to normalize, both become the same clouds again
    let mut c = config(&a, &b, "cd");
    c.normalize = Some(qemesh::eval::shapes::Normalize::Unit);
    assert!(evaluate(&c, &NoProgress).unwrap().cd.unwrap().mmd < 1e-10);
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn prepared_reference_uses_the_split_sources() {
    use qemesh::data::prepare::{Manifest, ManifestEntry};
    let root = temp_dir("prepared");
    let (gen, meshes, prepared) = (root.join("gen"), root.join("meshes"), root.join("prepared"));
    for d in [&gen, &meshes, &prepared] {
        std::fs::create_dir_all(d).unwrap();
    }
    write_chairs(&gen, 0..2);
    write_chairs(&meshes, 0..4);
    std::fs::write(prepared.join("test.txt"), "a\nb\nmissing\n").unwrap();
    std::fs::write(prepared.join("train.txt"), "c\nd\n").unwrap();
    let shapes = [("a", 0), ("b", 1), ("c", 2), ("d", 3)]
        .iter()
        .map(|&(id, seed)| ManifestEntry {
            id: id.to_string(),
            file: format!("{id}.safetensors"),
            source: meshes
                .join(format!("chair_{seed}.obj"))
                .to_string_lossy()
                .into_owned(),
            category: Some("chair".into()),
            faces: 0,
            active_cells: 0,
        })
        .collect();
    let manifest = Manifest {
        format_version: qemesh::data::dataset::FORMAT_VERSION,
        resolution: 32,
        truncation_cells: 3.0,
        k: 4,
        seed: 0,
        shard: (0, 1),
        shapes,
        failures: vec![],
    };
    std::fs::write(
        prepared.join("manifest.json"),
        serde_json::to_vec(&manifest).unwrap(),
    )
    .unwrap();
    let mut c = config(&gen, &prepared, "cd");
    let test = evaluate(&c, &NoProgress).unwrap();
    // test split = chairs 0 and 1 = the generated folder: a perfect match
    assert_eq!(test.cd.unwrap().mmd, 0.0);
    assert_eq!(test.protocol["reference"]["count"], 2);
    assert_eq!(
        test.protocol["reference"]["failed"], 1,
        "the missing id is reported and counted"
    );
    c.split = Some("train".into());
    assert!(evaluate(&c, &NoProgress).unwrap().cd.unwrap().mmd > 0.0);
    // --split on a plain folder is a configuration error
    let mut plain = config(&gen, &meshes, "cd");
    plain.split = Some("test".into());
    assert!(evaluate(&plain, &NoProgress)
        .unwrap_err()
        .to_string()
        .contains("--split"));
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn shared_meshes_against_themselves() {
    let Some(dir) = shared_meshes() else {
        println!("skipped: shared meshes not found (set QEMESH_SHARED_DATA or put them at ../shared/data/meshes)");
        return;
    };
    let root = temp_dir("shared");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "obj"))
        .collect();
    files.sort();
    for f in files.iter().take(4) {
        std::fs::copy(f, root.join(f.file_name().unwrap())).unwrap();
    }
    let report = evaluate(&config(&root, &root, "cd,lfd,jsd"), &NoProgress).unwrap();
    assert_eq!(report.cd.unwrap().mmd, 0.0);
    assert_eq!(report.lfd.unwrap().mmd, 0.0);
    assert_eq!(report.jsd.unwrap(), 0.0);
    std::fs::remove_dir_all(&root).unwrap();
}
