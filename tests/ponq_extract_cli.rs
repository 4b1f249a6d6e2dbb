//! `qemesh extract` on the published PoNQ code's tensors (.npz and safetensors, mean
//! normals, 4×4 quadrics, grid_scale as tensor or metadata) and on qemesh's own prepared
//! files; clear errors for bad files; the reasons given when nothing can be extracted.
use glam::DVec3;
use qemesh::data::prepare::{prepare_mesh, PrepareOptions};
use qemesh::data::targets::TargetOptions;
use qemesh::geometry::io::load_mesh;
use qemesh::geometry::npy::{npy_bytes_f32, npz_bytes};
use qemesh::geometry::primitives::{cuboid, ellipsoid};
use qemesh::geometry::sample::sample_surface;
use qemesh::geometry::{Mesh, Rng};
use qemesh::ponq::check::check_mesh;
use qemesh::ponq::diagnose::empty_remesh_reason;
use qemesh::ponq::extract::{extract_input, ExtractInput, ExtractOptions};
use qemesh::ponq::fit::{fit_ground_truth, FitOptions};
use qemesh::ponq::io::read_ponq_tensors;
use qemesh::ponq::qem::Quadric4;
use qemesh::ponq::Ponq;
use std::path::PathBuf;
use std::process::Command;

const N: usize = 16;

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("qemesh-extract-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn ellipsoid_ponq() -> Ponq {
    let mesh = ellipsoid(DVec3::ZERO, DVec3::new(0.8, 0.6, 0.5), 24, 32);
    let mut rng = Rng::new(5);
    let samples = sample_surface(&mesh, 30_000, &mut rng);
    fit_ground_truth(&samples, N, 2, &FitOptions::default(), &mut rng)
}

/// The published layout: vstars, mean normals (here of length 0.7: not unit), full 4×4
/// quadrics Q = [[A, -A v], [-(A v)ᵀ, vᵀ A v]].
fn published_tensors(ponq: &Ponq) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let input = ExtractInput::from_ponq(ponq);
    let v: Vec<f32> = input
        .points
        .iter()
        .flat_map(|p| p.as_vec3().to_array())
        .collect();
    let n: Vec<f32> = input
        .normals
        .iter()
        .flat_map(|p| (*p * 0.7).as_vec3().to_array())
        .collect();
    let q: Vec<f32> = input
        .quadrics
        .iter()
        .flat_map(|q: &Quadric4| {
            let a = q.a;
            let b = -q.b;
            [
                a[0], a[1], a[2], b.x, a[1], a[3], a[4], b.y, a[2], a[4], a[5], b.z, b.x, b.y, b.z,
                q.c,
            ]
            .map(|x| x as f32)
        })
        .collect();
    (v, n, q)
}

fn qemesh() -> Command {
    Command::new(env!("CARGO_BIN_EXE_qemesh"))
}

fn run_extract(input: &PathBuf, output: &PathBuf, extra: &[&str]) -> (i32, String, String) {
    let out = qemesh()
        .arg("extract")
        .arg("--input")
        .arg(input)
        .arg("--output")
        .arg(output)
        .args(extra)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).to_string(),
        String::from_utf8_lossy(&out.stderr).to_string(),
    )
}

#[test]
fn published_npz_and_safetensors_extract_like_the_library() {
    let ponq = ellipsoid_ponq();
    let (v, n, q) = published_tensors(&ponq);
    let m = ponq.points.len();
    // the library on the same float32 values, for the expected face count
    let path_npz = tmp("ponq.npz");
    let entries = [
        ("vstars", npy_bytes_f32(&[m, 3], &v)),
        ("normals", npy_bytes_f32(&[m, 3], &n)),
        ("quadrics", npy_bytes_f32(&[m, 4, 4], &q)),
        ("grid_scale", npy_bytes_f32(&[], &[N as f32])),
    ];
    std::fs::write(&path_npz, npz_bytes(&entries)).unwrap();
    let input = read_ponq_tensors(&path_npz, None).unwrap();
    assert_eq!(input.points.len(), m);
    assert_eq!(input.grid_scale, N as f64);
    assert!(input
        .normals
        .iter()
        .all(|n| *n == DVec3::ZERO || (n.length() - 1.0).abs() < 1e-6));
    let (want, _) = extract_input(&input, &ExtractOptions::default());
    assert!(check_mesh(&want).is_valid_solid());

    let out_obj = tmp("from_npz.obj");
    let (code, stdout, stderr) = run_extract(&path_npz, &out_obj, &[]);
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    assert!(
        stdout.contains("PoNQ tensors") && stdout.contains("valid solid: true"),
        "{stdout}"
    );
    let got = load_mesh(&out_obj).unwrap();
    assert_eq!(got.triangles.len(), want.triangles.len());
    assert!(check_mesh(&got).is_valid_solid());
    assert!(got.positions.iter().all(|p| p.as_vec3().as_dvec3() == *p));

    // safetensors, float64 values, grid_scale in the metadata
    let widen =
        |x: &[f32]| -> Vec<u8> { x.iter().flat_map(|&v| (v as f64).to_le_bytes()).collect() };
    let (vb, nb, qb) = (widen(&v), widen(&n), widen(&q));
    use safetensors::tensor::{Dtype, TensorView};
    let tensors = vec![
        (
            "vstars",
            TensorView::new(Dtype::F64, vec![m, 3], &vb).unwrap(),
        ),
        (
            "normals",
            TensorView::new(Dtype::F64, vec![m, 3], &nb).unwrap(),
        ),
        (
            "quadrics",
            TensorView::new(Dtype::F64, vec![m, 4, 4], &qb).unwrap(),
        ),
    ];
    let meta = std::collections::HashMap::from([("grid_scale".to_string(), N.to_string())]);
    let path_st = tmp("ponq.safetensors");
    std::fs::write(
        &path_st,
        safetensors::serialize(tensors, Some(meta)).unwrap(),
    )
    .unwrap();
    let out_ply = tmp("from_st.ply");
    let (code, stdout, stderr) = run_extract(&path_st, &out_ply, &[]);
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    let got = load_mesh(&out_ply).unwrap();
    assert_eq!(got.triangles.len(), want.triangles.len());
}

/// `write_ponq_tensors` writes what `read_ponq_tensors` reads back, value for value, so a
/// decoded PoNQ kept on disk extracts to the same mesh.
#[test]
fn written_ponq_files_read_back_exactly() {
    use qemesh::ponq::io::write_ponq_tensors;
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/ponq_repair_stuck.safetensors");
    let input = read_ponq_tensors(&path, None).unwrap();
    let out = tmp("written.safetensors");
    write_ponq_tensors(&out, &input).unwrap();
    let back = read_ponq_tensors(&out, None).unwrap();
    assert_eq!(back.points, input.points);
    assert_eq!(back.grid_scale, input.grid_scale);
    for (a, b) in back.quadrics.iter().zip(&input.quadrics) {
        assert_eq!((a.a, a.b, a.c), (b.a, b.b, b.c));
    }
    // the reader normalizes normals: an already unit normal moves by at most an ulp or so
    for (a, b) in back.normals.iter().zip(&input.normals) {
        assert!((*a - *b).length() < 1e-15, "{a} {b}");
    }
    let (want, _) = extract_input(&input, &ExtractOptions::default());
    let (got, _) = extract_input(&back, &ExtractOptions::default());
    assert_eq!(got.triangles.len(), want.triangles.len());
    // mismatched lengths are refused with the file named, not written
    let mut bad = input.clone();
    bad.normals.pop();
    let err = write_ponq_tensors(&tmp("bad.safetensors"), &bad)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("bad.safetensors") && err.contains("17 normals"),
        "{err}"
    );
}

#[test]
fn qemesh_prepared_files_extract_in_the_source_frame() {
    // a box 10 units wide, off the origin: the prepared file normalizes it
    let mesh = cuboid(DVec3::new(20.0, 0.0, 5.0), DVec3::new(5.0, 3.0, 2.0));
    let opts = PrepareOptions {
        resolution: N,
        samples: Some(20_000),
        targets: TargetOptions {
            k: 2,
            occupancy_points: 500,
            ..Default::default()
        },
        ..Default::default()
    };
    let (rec, _) = prepare_mesh(mesh, "box", "box", None, &opts).unwrap();
    let path = tmp("box.safetensors");
    rec.save(&path).unwrap();
    let out = tmp("box.obj");
    let (code, stdout, stderr) = run_extract(&path, &out, &[]);
    assert_eq!(code, 0, "{stdout}\n{stderr}");
    assert!(stdout.contains("qemesh prepared shape 'box'"), "{stdout}");
    let got = load_mesh(&out).unwrap();
    let (lo, hi) = got.bounds().unwrap();
    assert!(
        (lo.x - 15.0).abs() < 0.3 && (hi.x - 25.0).abs() < 0.3,
        "{lo} {hi}"
    );
    assert!(check_mesh(&got).is_valid_solid());
    let (code, _, stderr) = run_extract(&path, &tmp("box_lite.obj"), &["--lite", "--normalized"]);
    assert_eq!(code, 0, "{stderr}");
    let lite = load_mesh(&tmp("box_lite.obj")).unwrap();
    assert!(lite.bounds().unwrap().1.max_element() <= 1.0);
}

#[test]
fn bad_ponq_files_get_clear_errors() {
    let v = vec![0.1f32; 12];
    let n = vec![0.0f32; 12];
    let q = vec![0.0f32; 64];
    let cases: Vec<(Vec<(&str, Vec<u8>)>, &str)> = vec![
        (
            vec![("vstars", npy_bytes_f32(&[4, 3], &v))],
            "no tensor 'normals'",
        ),
        (
            vec![
                ("vstars", npy_bytes_f32(&[4, 3], &v)),
                ("normals", npy_bytes_f32(&[3, 3], &n[..9])),
                ("quadrics", npy_bytes_f32(&[4, 4, 4], &q)),
            ],
            "one row per point",
        ),
        (
            vec![
                ("vstars", npy_bytes_f32(&[4, 3], &v)),
                ("normals", npy_bytes_f32(&[4, 3], &n)),
                ("quadrics", npy_bytes_f32(&[4, 3, 3], &q[..36])),
            ],
            "expected [M, 4, 4]",
        ),
        (
            vec![
                ("vstars", npy_bytes_f32(&[4, 3], &v)),
                ("normals", npy_bytes_f32(&[4, 3], &n)),
                ("quadrics", npy_bytes_f32(&[4, 4, 4], &q)),
            ],
            "no grid_scale",
        ),
        (
            vec![
                ("vstars", npy_bytes_f32(&[4, 3], &[3.0; 12])),
                ("normals", npy_bytes_f32(&[4, 3], &n)),
                ("quadrics", npy_bytes_f32(&[4, 4, 4], &q)),
                ("grid_scale", npy_bytes_f32(&[1], &[32.0])),
            ],
            "outside [-1, 1]^3",
        ),
    ];
    for (i, (entries, want)) in cases.into_iter().enumerate() {
        let path = tmp(&format!("bad{i}.npz"));
        std::fs::write(&path, npz_bytes(&entries)).unwrap();
        let err = read_ponq_tensors(&path, None).unwrap_err().to_string();
        assert!(
            err.contains(&format!("bad{i}.npz")) && err.contains(want),
            "{want}: {err}"
        );
    }
    // a compressed archive (np.savez_compressed): method 8 in the central directory
    let mut z = npz_bytes(&[("vstars", npy_bytes_f32(&[4, 3], &v))]);
    let cd = z.windows(4).position(|w| w == b"PK\x01\x02").unwrap();
    z[cd + 10] = 8;
    let path = tmp("compressed.npz");
    std::fs::write(&path, z).unwrap();
    let err = read_ponq_tensors(&path, None).unwrap_err().to_string();
    assert!(err.contains("np.savez_compressed"), "{err}");
    let path = tmp("junk.safetensors");
    std::fs::write(&path, b"junk").unwrap();
    let (code, _, stderr) = run_extract(&path, &tmp("junk.obj"), &[]);
    assert_eq!(code, 1);
    assert!(stderr.contains("junk.safetensors"), "{stderr}");
}

#[test]
fn empty_results_say_why() {
    // a flat PoNQ: every point in the plane z = 0.1
    let m = 40;
    let v: Vec<f32> = (0..m)
        .flat_map(|i| [(i % 7) as f32 * 0.1 - 0.3, (i / 7) as f32 * 0.1 - 0.3, 0.1])
        .collect();
    let n: Vec<f32> = (0..m).flat_map(|_| [0.0, 0.0, 1.0]).collect();
    let q: Vec<f32> = (0..m)
        .flat_map(|_| {
            let mut e = [0.0f32; 16];
            e[10] = 1.0;
            e[11] = -0.1;
            e[14] = -0.1;
            e[15] = 0.01;
            e
        })
        .collect();
    let path = tmp("flat.npz");
    let entries = [
        ("vstars", npy_bytes_f32(&[m, 3], &v)),
        ("normals", npy_bytes_f32(&[m, 3], &n)),
        ("quadrics", npy_bytes_f32(&[m, 4, 4], &q)),
    ];
    std::fs::write(&path, npz_bytes(&entries)).unwrap();
    let (code, _, stderr) = run_extract(&path, &tmp("flat.obj"), &["--grid-scale", "32"]);
    assert_eq!(code, 1);
    assert!(stderr.contains("encloses no volume"), "{stderr}");

    // remesh inputs: a single triangle, a flat sheet, a stray 1e30 coordinate
    let norm = |m: &Mesh| {
        let mut n = m.clone();
        qemesh::geometry::normalize::normalize_mesh(&mut n, 0.9);
        n
    };
    let tri = Mesh::new(vec![DVec3::ZERO, DVec3::X, DVec3::Y], vec![[0, 1, 2]]);
    let why = empty_remesh_reason(&tri, &norm(&tri));
    assert!(
        why.contains("encloses no volume") && why.contains("one plane"),
        "{why}"
    );
    let sheet = Mesh::new(
        vec![DVec3::ZERO, DVec3::X, DVec3::Y, DVec3::new(1.0, 1.0, 0.0)],
        vec![[0, 1, 2], [1, 3, 2]],
    );
    assert!(empty_remesh_reason(&sheet, &norm(&sheet)).contains("encloses no volume"));
    let mut huge = cuboid(DVec3::ZERO, DVec3::ONE);
    let far = huge.positions.len() as u32;
    huge.positions.push(DVec3::new(1e30, 0.0, 0.0));
    huge.triangles.push([0, 1, far]);
    let why = empty_remesh_reason(&huge, &norm(&huge));
    assert!(
        why.contains("collapses under normalisation") && why.contains("1e30"),
        "{why}"
    );
}
