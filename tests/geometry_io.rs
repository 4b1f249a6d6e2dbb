//! Mesh import: several objects, polygons, missing materials, welding, writers, and bad
//! input that must give an error naming the file and the problem, never a panic. The
//! crashing (or once-crashing) inputs found by fuzzing are kept in tests/fuzz_corpus/.
use glam::DVec3;
use qemesh::geometry::io::{load_mesh, load_obj_parts, save_mesh};
use qemesh::geometry::primitives::cylinder;
use qemesh::geometry::Rng;
use std::path::{Path, PathBuf};

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("qemesh-geometry-io-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn write(name: &str, bytes: &[u8]) -> PathBuf {
    let p = scratch(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

fn err_of(path: &Path) -> String {
    let e = load_mesh(path)
        .expect_err("bad input must be an error")
        .to_string();
    assert!(
        e.contains(&path.display().to_string()),
        "error does not name the file: {e}"
    );
    e
}

#[test]
fn objects_polygons_missing_materials_and_welding() {
    let obj =
        "mtllib nowhere.mtl\nusemtl red\no first\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n\
               g second\nv 0 0 0\nv 1 0 0\nv 0.5 0.5 1\nf -3 -2 -1\n";
    let p = write("multi.obj", obj.as_bytes());
    let m = load_mesh(&p).unwrap();
    assert_eq!(m.num_triangles(), 3); // quad fan-triangulated + one triangle
    assert_eq!(m.num_vertices(), 5); // (0,0,0) and (1,0,0) welded across the objects
    assert_eq!(load_obj_parts(&p).unwrap().len(), 2);
}

fn canonical(m: &qemesh::geometry::Mesh) -> Vec<[[i64; 3]; 3]> {
    let q = |p: DVec3| {
        [
            (p.x * 1e5).round() as i64,
            (p.y * 1e5).round() as i64,
            (p.z * 1e5).round() as i64,
        ]
    };
    let mut tris: Vec<[[i64; 3]; 3]> = (0..m.num_triangles())
        .map(|t| {
            let mut c = m.triangle(t).map(q);
            let first = (0..3).min_by_key(|&i| c[i]).unwrap();
            c.rotate_left(first);
            c
        })
        .collect();
    tris.sort();
    tris
}

#[test]
fn obj_and_ply_writers_round_trip() {
    let mesh = cylinder(
        DVec3::new(0.1, -0.2, 0.3),
        DVec3::new(0.4, 0.5, -0.6),
        0.25,
        9,
    );
    for ext in ["obj", "ply"] {
        let p = scratch(&format!("round.{ext}"));
        save_mesh(&p, &mesh).unwrap();
        let back = load_mesh(&p).unwrap();
        // tobj may renumber vertices: compare the oriented triangles as position triples
        // (rotated to start at their smallest corner), to f32 precision
        assert_eq!(canonical(&back), canonical(&mesh), "{ext}");
    }
    assert!(save_mesh(&scratch("x.fbx"), &mesh).is_err());
}

#[test]
fn bad_inputs_name_the_file_and_the_problem() {
    let cases: &[(&str, &[u8], &str)] = &[
        ("empty.obj", b"", "empty"),
        ("blank.obj", b"  \n\n\t\n", "empty"),
        ("nofaces.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no faces"),
        ("nan.obj", b"v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n", "non-finite"),
        ("inf.obj", b"v 0 0 0\nv 1e309 0 0\nv 0 1 0\nf 1 2 3\n", "non-finite"),
        ("range.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n", "OBJ parse error"),
        ("degenerate.obj", b"v 0 0 0\nv 1 0 0\nv 2 0 0\nv 0 0 0\nf 1 2 3\nf 1 4 2\n", "degenerate"),
        ("junk.obj", b"\xff\xfe\x00garbage\x80\x81", "UTF-8"),
        ("text.obj", b"hello world\nthis is not a mesh\n", "no faces"),
        ("empty.ply", b"", "empty"),
        ("trunc.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n\x00\x00", "ends early"),
        ("huge.ply", b"ply\nformat ascii 1.0\nelement vertex 99999999999\nproperty float x\nproperty float y\nproperty float z\nend_header\n", "claims"),
        ("bigendian.ply", b"ply\nformat binary_big_endian 1.0\nelement vertex 0\nend_header\n", "lacks x, y or z"),
        ("middle.ply", b"ply\nformat binary_middle_endian 1.0\nelement vertex 0\nend_header\n", "not supported"),
        ("plyrange.ply", b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n", "references vertex"),
    ];
    for (name, bytes, needle) in cases {
        let e = err_of(&write(name, bytes));
        assert!(e.contains(needle), "{name}: '{e}' lacks '{needle}'");
    }
    let missing = scratch("does-not-exist.obj");
    assert!(load_mesh(&missing)
        .unwrap_err()
        .to_string()
        .contains("does-not-exist.obj"));
}

fn corpus_files() -> Vec<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz_corpus");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .map(|d| d.flatten().map(|e| e.path()).collect())
        .unwrap_or_default();
    files.sort();
    files
}

#[test]
fn fuzz_corpus_loads_without_panicking() {
    let files = corpus_files();
    assert!(!files.is_empty(), "tests/fuzz_corpus is empty");
    for f in files {
        // Ok or a clean error; a panic fails the test
        if let Err(e) = load_mesh(&f) {
            assert!(e.to_string().contains(&f.display().to_string()), "{e}");
        }
    }
}

/// Mutate valid OBJ/PLY files (byte flips, insertions, truncations, token swaps) and load
/// them, catching panics; crashing inputs are written to tests/fuzz_corpus/. Run for a
/// while with `QEMESH_FUZZ_ITERS=200000 cargo test --release --test geometry_io fuzz -- --ignored`.
#[test]
#[ignore = "fuzzing session (minutes); the corpus it leaves is checked by fuzz_corpus_loads_without_panicking"]
fn fuzz_loader() {
    let iters: usize = std::env::var("QEMESH_FUZZ_ITERS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20_000);
    let mesh = cylinder(DVec3::ZERO, DVec3::Y, 0.5, 5);
    let seeds: Vec<(String, Vec<u8>)> = ["obj", "ply"]
        .iter()
        .map(|ext| {
            let p = scratch(&format!("seed.{ext}"));
            save_mesh(&p, &mesh).unwrap();
            (ext.to_string(), std::fs::read(&p).unwrap())
        })
        .chain(std::iter::once((
            "ply".to_string(),
            b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n".to_vec(),
        )))
        .chain(std::iter::once(("obj".to_string(), b"o a\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvn 0 0 1\nf 1/1/1 2/1/1 3/1/1\ng b\nf -1 -2 -3\nl 1 2\np 1\n".to_vec())))
        .collect();
    let tokens: [&[u8]; 14] = [
        b"f ",
        b"v ",
        b"-",
        b"/",
        b"//",
        b"0",
        b"-9999999999",
        b"nan",
        b"\n",
        b"o ",
        b"element face 4294967295\n",
        b" 255",
        b"end_header\n",
        b"vt ",
    ];
    let corpus = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz_corpus");
    std::fs::create_dir_all(&corpus).unwrap();
    let mut rng = Rng::new(0xF022);
    let mut crashes = 0;
    std::panic::set_hook(Box::new(|_| {}));
    for it in 0..iters {
        let (ext, base) = &seeds[rng.below(seeds.len())];
        let mut bytes = base.clone();
        for _ in 0..1 + rng.below(4) {
            let pos = rng.below(bytes.len() + 1);
            match rng.below(4) {
                0 if pos < bytes.len() => bytes[pos] = rng.below(256) as u8,
                1 => {
                    let t = tokens[rng.below(tokens.len())];
                    bytes.splice(pos..pos, t.iter().copied());
                }
                2 => bytes.truncate(pos),
                _ if pos < bytes.len() => {
                    let end = (pos + 1 + rng.below(8)).min(bytes.len());
                    bytes.drain(pos..end);
                }
                _ => {}
            }
        }
        let p = scratch(&format!("fuzz.{ext}"));
        std::fs::write(&p, &bytes).unwrap();
        if std::panic::catch_unwind(|| load_mesh(&p)).is_err() {
            crashes += 1;
            std::fs::write(corpus.join(format!("crash_{it:07}.{ext}")), &bytes).unwrap();
        }
    }
    let _ = std::panic::take_hook();
    println!(
        "fuzzed {iters} inputs, {crashes} panics kept in {}",
        corpus.display()
    );
}

#[test]
fn big_endian_ply_meshes_and_float64_obj_coordinates_load_exactly() {
    let mut bin = b"ply\nformat binary_big_endian 1.0\nelement vertex 4\nproperty double x\nproperty double y\nproperty double z\nelement face 4\nproperty list uchar int vertex_indices\nend_header\n".to_vec();
    let p = [
        [0.0f64, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, 0.1 + 1e-12],
    ];
    for v in p {
        for c in v {
            bin.extend_from_slice(&c.to_be_bytes());
        }
    }
    for f in [[0i32, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]] {
        bin.push(3);
        for i in f {
            bin.extend_from_slice(&i.to_be_bytes());
        }
    }
    let m = load_mesh(&write("be.ply", &bin)).unwrap();
    assert_eq!(m.triangles.len(), 4);
    assert!(m.positions.contains(&qemesh_dvec(p[3])));
    // OBJ text is parsed as float64: 0.1 + 1e-12 is not rounded to float32
    let obj = format!(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 {}\nf 1 3 2\nf 1 2 4\nf 2 3 4\nf 1 4 3\n",
        p[3][2]
    );
    let m = load_mesh(&write("f64.obj", obj.as_bytes())).unwrap();
    assert!(
        m.positions.contains(&qemesh_dvec(p[3])),
        "{:?}",
        m.positions
    );
}

fn qemesh_dvec(p: [f64; 3]) -> glam::DVec3 {
    glam::DVec3::from_array(p)
}
