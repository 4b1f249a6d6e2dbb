//! Meshes valid as written: float32 snapping, its repair, the written files read back
//! bit-exactly as float64 and as float32, `qemesh check --precision`.
use glam::DVec3;
use qemesh::geometry::io::{load_mesh, mesh_bytes};
use qemesh::geometry::Mesh;
use qemesh::ponq::check::check_mesh;
use qemesh::ponq::snap::{snap_to_f32, solid_f32, write_solid};
use std::path::PathBuf;
use std::process::{Command, Stdio};

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("qemesh-ponq-snap-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// Outward tetrahedron on a, b, c (counter-clockwise seen from d's side) and apex d.
fn tet(a: DVec3, b: DVec3, c: DVec3, d: DVec3) -> Mesh {
    // base seen from outside (away from d) is a, c, b
    Mesh::new(
        vec![a, b, c, d],
        vec![[0, 2, 1], [0, 1, 3], [1, 2, 3], [2, 0, 3]],
    )
}

fn rounded(mesh: &Mesh) -> Mesh {
    let mut m = mesh.clone();
    m.map_positions(|p| p.as_vec3().as_dvec3());
    m
}

fn is_f32(p: DVec3) -> bool {
    p.as_vec3().as_dvec3() == p
}

/// Two tets whose apexes are 1e-9 apart: distinct in float64, one point in float32.
fn touching_apexes() -> Mesh {
    let up = DVec3::new(0.25, 0.3, 1.0);
    let mut m = tet(
        DVec3::new(0.0, 0.0, 0.0),
        DVec3::new(1.0, 0.0, 0.0),
        DVec3::new(0.0, 1.0, 0.0),
        up,
    );
    // an upside-down tet standing on the first one's apex
    let top = up + DVec3::new(0.0, 0.0, 1e-9);
    let b = tet(
        DVec3::new(0.0, 0.0, 2.0),
        DVec3::new(0.0, 1.0, 2.0),
        DVec3::new(1.0, 0.0, 2.0),
        top,
    );
    m.append(&b);
    m
}

#[test]
fn snapping_separates_vertices_that_float32_merges() {
    let m = touching_apexes();
    assert!(check_mesh(&m).is_valid_solid(), "{:?}", check_mesh(&m));
    // plain rounding makes the apexes one point: a non-shared touching = intersection
    let plain = check_mesh(&rounded(&m));
    assert!(plain.self_intersecting, "{plain:?}");
    let s = snap_to_f32(&m).unwrap();
    assert!(s.check.is_valid_solid(), "{:?} {:?}", s.check, s.snap);
    assert_eq!(
        s.check,
        check_mesh(&s.mesh),
        "the check is of the snapped mesh"
    );
    assert!(s.mesh.positions.iter().all(|&p| is_f32(p)));
    assert_eq!(s.snap.vertices_moved, 1, "{:?}", s.snap);
    assert!(s.snap.max_displacement < 3e-7, "{:?}", s.snap);
    assert_eq!(s.mesh.triangles, m.triangles, "topology is kept");
}

#[test]
fn snapping_repairs_a_face_that_rounding_makes_degenerate() {
    // c is 1e-9 off the line ab: a sliver in float64, collinear in float32
    let m = tet(
        DVec3::new(0.0, 1.0, 0.5),
        DVec3::new(2.0, 1.0, 0.5),
        DVec3::new(1.0, 1.0 + 1e-9, 0.5),
        DVec3::new(1.0, 0.5, 1.5),
    );
    let c64 = check_mesh(&m);
    assert!(c64.is_valid_solid(), "{c64:?}");
    assert!(check_mesh(&rounded(&m)).degenerate_faces > 0);
    let s = snap_to_f32(&m).unwrap();
    assert!(s.check.is_valid_solid(), "{:?} {:?}", s.check, s.snap);
    assert!(s.snap.problem_vertices > 0 && s.snap.vertices_moved >= 1);
    // the moved vertex stays on its float64 side of the line (the tet stays outward)
    assert!(s.check.outward && s.check.signed_volume > 0.0);
}

#[test]
fn a_mesh_valid_after_rounding_is_rounded_to_nearest_and_unmoved() {
    let m = tet(
        DVec3::new(0.1, 0.2, 0.3),
        DVec3::new(1.0 / 3.0, 0.0, 0.0),
        DVec3::new(0.0, 2.0 / 3.0, 0.0),
        DVec3::new(0.1, 0.1, std::f64::consts::PI),
    );
    let s = snap_to_f32(&m).unwrap();
    assert_eq!(s.snap.vertices_moved, 0);
    assert_eq!(s.snap.rounds, 0);
    assert_eq!(s.mesh, rounded(&m));
    let (f, check) = solid_f32(&m).unwrap();
    assert!(check.is_valid_solid());
    assert_eq!(f.indices.len(), 12);
    for (p, q) in f.positions.iter().zip(&s.mesh.positions) {
        assert_eq!(DVec3::from_array(p.map(|x| x as f64)), *q);
    }
    for n in &f.normals {
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        assert!((len - 1.0).abs() < 1e-6, "{n:?}");
    }
    // a coordinate beyond float32's range is an error, not an infinite vertex
    let mut huge = m.clone();
    huge.positions[0].x = 1e39;
    let err = snap_to_f32(&huge).unwrap_err().to_string();
    assert!(err.contains("float32"), "{err}");
}

/// A mesh valid as rounded is written as formatted beside the check: the bytes of the
/// rounded mesh.
#[test]
fn a_mesh_valid_after_rounding_is_written_rounded() {
    let m = tet(
        DVec3::new(0.1, 0.2, 0.3),
        DVec3::new(1.0 / 3.0, 0.0, 0.0),
        DVec3::new(0.0, 2.0 / 3.0, 0.0),
        DVec3::new(0.1, 0.1, std::f64::consts::PI),
    );
    for name in ["r.obj", "r.ply"] {
        let path = tmp(name);
        let s = write_solid(&path, &m).unwrap();
        assert_eq!(s.snap.vertices_moved, 0);
        assert!(std::fs::read(&path).unwrap() == mesh_bytes(&path, &rounded(&m)).unwrap());
    }
}

#[test]
fn written_files_read_back_exactly_as_float64_and_float32() {
    let m = touching_apexes();
    for name in ["w.obj", "w.ply"] {
        let path = tmp(name);
        let s = write_solid(&path, &m).unwrap();
        assert!(s.check.is_valid_solid());
        // the bytes formatted beside the check were of the rounded mesh; the repair moved
        // a vertex, so the file holds those of the repaired one
        assert_eq!(s.snap.vertices_moved, 1, "{:?}", s.snap);
        let written = std::fs::read(&path).unwrap();
        assert!(written == mesh_bytes(&path, &s.mesh).unwrap(), "{name}");
        assert!(
            written != mesh_bytes(&path, &rounded(&m)).unwrap(),
            "{name}"
        );
        let back = load_mesh(&path).unwrap();
        // f64 parse: bit-identical to the snapped values (no further rounding); the OBJ
        // loader may renumber vertices, so faces are compared by their corners
        assert_eq!(back.triangles.len(), s.mesh.triangles.len(), "{name}");
        for t in 0..back.triangles.len() {
            assert_eq!(back.triangle(t), s.mesh.triangle(t), "{name} face {t}");
        }
        // an f32 parse of the text gives the same values
        if name.ends_with(".obj") {
            let text = std::fs::read_to_string(&path).unwrap();
            let vs: Vec<DVec3> = text
                .lines()
                .filter_map(|l| l.strip_prefix("v "))
                .map(|l| {
                    let c: Vec<f64> = l
                        .split_whitespace()
                        .map(|x| x.parse::<f32>().unwrap() as f64)
                        .collect();
                    DVec3::new(c[0], c[1], c[2])
                })
                .collect();
            assert_eq!(vs, s.mesh.positions);
        } else {
            let bytes = std::fs::read(&path).unwrap();
            let head = String::from_utf8_lossy(&bytes[..200.min(bytes.len())]).to_string();
            assert!(head.contains("property float x"), "{head}");
        }
    }
}

fn qemesh() -> Command {
    Command::new(env!("CARGO_BIN_EXE_qemesh"))
}

#[test]
fn check_judges_both_readings_and_says_which() {
    // the float64 file of the touching apexes: valid as float64, not as float32
    let path = tmp("apexes64.obj");
    let m = touching_apexes();
    std::fs::write(&path, qemesh::geometry::io::obj_bytes(&m)).unwrap();
    let run = |extra: &[&str]| {
        let out = qemesh()
            .arg("check")
            .arg(&path)
            .args(extra)
            .stderr(Stdio::inherit())
            .output()
            .unwrap();
        (out.status.code(), String::from_utf8(out.stdout).unwrap())
    };
    let (code, text) = run(&[]);
    assert_eq!(code, Some(3), "{text}");
    assert!(
        text.contains("judged as float64 and float32") && text.contains("(as float32)"),
        "{text}"
    );
    assert_eq!(run(&["--precision", "f64"]).0, Some(0));
    assert_eq!(run(&["--precision", "f32"]).0, Some(3));
    let (code, json) = run(&["--json"]);
    assert_eq!(code, Some(3));
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(v["coordinates"], "float64");
    assert_eq!(v["valid_solid"], false);
    assert_eq!(
        v["self_intersecting"], false,
        "top level: the float64 reading"
    );
    assert_eq!(v["float32"]["self_intersecting"], true);
    // the snapped file reads the same both ways and is valid
    let snapped = tmp("apexes32.obj");
    write_solid(&snapped, &m).unwrap();
    let out = qemesh().arg("check").arg(&snapped).output().unwrap();
    let text = String::from_utf8(out.stdout).unwrap();
    assert_eq!(out.status.code(), Some(0), "{text}");
    assert!(text.contains("coordinates: float32 values"), "{text}");
}
