//! .npy and vertex-only PLY point clouds: round trips and clear errors for what is not supported.
use qemesh::eval::npy::{parse_points, points_bytes, read_points, write_points};
use qemesh::eval::ply_points::{parse_ply_points, PlyContent};
use std::path::Path;

fn npy_with_header(header: &str, data: &[u8]) -> Vec<u8> {
    let mut h = header.to_string();
    let unpadded = 10 + h.len() + 1;
    h.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    h.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(h.len() as u16).to_le_bytes());
    out.extend_from_slice(h.as_bytes());
    out.extend_from_slice(data);
    out
}

#[test]
fn npy_round_trip_float32_and_reads_float64() {
    let dir = std::env::temp_dir().join(format!("qemesh-eval-io-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let points = vec![[0.0f32, 1.5, -2.25], [1e-7, -0.0, 3.0], [7.0, 8.0, 9.0]];
    let path = dir.join("cloud.npy");
    write_points(&path, &points).unwrap();
    assert_eq!(read_points(&path).unwrap(), points);
    let bytes = points_bytes(&points);
    assert_eq!(
        (bytes.len() - points.len() * 12) % 64,
        0,
        "data starts on a 64-byte boundary"
    );

    let f64_data: Vec<u8> = [0.5f64, -1.0, 2.0, 3.0, 4.0, 5.0]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let b = npy_with_header(
        "{'descr': '<f8', 'fortran_order': False, 'shape': (2, 3), }",
        &f64_data,
    );
    assert_eq!(
        parse_points(Path::new("x.npy"), &b).unwrap(),
        vec![[0.5, -1.0, 2.0], [3.0, 4.0, 5.0]]
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_npy_files_get_clear_errors() {
    let p = Path::new("bad.npy");
    let data = vec![0u8; 48];
    let cases = [
        (
            "{'descr': '<i4', 'fortran_order': False, 'shape': (2, 3), }",
            "dtype <i4",
        ),
        (
            "{'descr': '>f4', 'fortran_order': False, 'shape': (2, 3), }",
            "big-endian",
        ),
        (
            "{'descr': '<f4', 'fortran_order': True, 'shape': (2, 3), }",
            "Fortran order",
        ),
        (
            "{'descr': '<f4', 'fortran_order': False, 'shape': (3, 2), }",
            "not N×3",
        ),
        (
            "{'descr': '<f4', 'fortran_order': False, 'shape': (6,), }",
            "not N×3",
        ),
        (
            "{'descr': '<f4', 'fortran_order': False, 'shape': (5, 3), }",
            "truncated",
        ),
    ];
    for (header, expected) in cases {
        let err = parse_points(p, &npy_with_header(header, &data))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("bad.npy") && err.contains(expected),
            "{header}: {err}"
        );
    }
    let err = parse_points(p, b"PK\x03\x04 not numpy")
        .unwrap_err()
        .to_string();
    assert!(err.contains("magic"), "{err}");
    let nan: Vec<u8> = [f32::NAN, 0.0, 0.0]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let err = parse_points(
        p,
        &npy_with_header(
            "{'descr': '<f4', 'fortran_order': False, 'shape': (1, 3), }",
            &nan,
        ),
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("non-finite"), "{err}");
    assert!(read_points(Path::new("/nonexistent/q.npy"))
        .unwrap_err()
        .to_string()
        .contains("/nonexistent/q.npy"));
}

#[test]
fn ply_point_clouds_ascii_and_binary() {
    let ascii = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nend_header\n0 1 2 255\n3.5 4 5 0\n";
    match parse_ply_points(Path::new("a.ply"), ascii).unwrap() {
        PlyContent::Points(p) => assert_eq!(p, vec![[0.0, 1.0, 2.0], [3.5, 4.0, 5.0]]),
        PlyContent::Mesh => panic!("no faces here"),
    }
    let mut bin = b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty double x\nproperty double y\nproperty double z\nproperty float nx\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n".to_vec();
    for v in [[1.0f64, 2.0, 3.0], [-1.0, -2.0, -3.0]] {
        for c in v {
            bin.extend_from_slice(&c.to_le_bytes());
        }
        bin.extend_from_slice(&0.5f32.to_le_bytes());
    }
    match parse_ply_points(Path::new("b.ply"), &bin).unwrap() {
        PlyContent::Points(p) => assert_eq!(p, vec![[1.0, 2.0, 3.0], [-1.0, -2.0, -3.0]]),
        PlyContent::Mesh => panic!("zero faces is a point cloud"),
    }
    let mesh = b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n";
    assert!(matches!(
        parse_ply_points(Path::new("m.ply"), mesh).unwrap(),
        PlyContent::Mesh
    ));
    let short = &bin[..bin.len() - 4];
    let err = parse_ply_points(Path::new("short.ply"), short)
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(
        err.contains("short.ply") && err.contains("truncated"),
        "{err}"
    );
}
