//! glTF 2.0 (.glb, .gltf) and STL written by `save_mesh`, read back by independent readers
//! (the `gltf` and `stl_io` crates): the same float32 positions and triangles, still a
//! closed, manifold, self-intersection-free solid.
use std::path::Path;

use glam::DVec3;
use qemesh::geometry::io::{load_mesh, save_mesh};
use qemesh::geometry::primitives::{cuboid, ellipsoid};
use qemesh::geometry::Mesh;
use qemesh::ponq::check::check_mesh;
use qemesh::testing::temp_dir;

/// A valid solid whose coordinates are float32 values (what every writer stores).
fn solids() -> Vec<(&'static str, Mesh)> {
    let f32_exact = |mut m: Mesh| {
        for p in &mut m.positions {
            *p = p.as_vec3().as_dvec3();
        }
        assert!(check_mesh(&m).is_valid_solid());
        m
    };
    vec![
        (
            "box",
            f32_exact(cuboid(
                DVec3::new(0.1, -0.2, 0.3),
                DVec3::new(0.7, 0.2, 0.45),
            )),
        ),
        (
            "ellipsoid",
            f32_exact(ellipsoid(DVec3::ZERO, DVec3::new(0.8, 0.5, 0.3), 8, 12)),
        ),
    ]
}

fn read_glb(path: &Path) -> Mesh {
    let g = gltf::Gltf::from_slice(&std::fs::read(path).unwrap()).unwrap();
    assert_eq!(g.meshes().count(), 1);
    let blob = g.blob.clone().expect("a GLB carries its BIN chunk");
    let prim = g.meshes().next().unwrap().primitives().next().unwrap();
    assert_eq!(prim.mode(), gltf::mesh::Mode::Triangles);
    let pos_accessor = prim.get(&gltf::Semantic::Positions).unwrap();
    let reader = prim.reader(|_| Some(&blob));
    let positions: Vec<DVec3> = reader
        .read_positions()
        .unwrap()
        .map(|p| DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64))
        .collect();
    // min / max on POSITION, as the spec requires, and equal to the positions' bounds
    let lo = pos_accessor.min().expect("min").as_array().unwrap().clone();
    let hi = pos_accessor.max().expect("max").as_array().unwrap().clone();
    for a in 0..3 {
        let vals = positions.iter().map(|p| p[a]);
        let (mn, mx) = vals.fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
            (l.min(v), h.max(v))
        });
        assert_eq!(lo[a].as_f64().unwrap(), mn);
        assert_eq!(hi[a].as_f64().unwrap(), mx);
    }
    let normals: Vec<[f32; 3]> = reader.read_normals().unwrap().collect();
    assert_eq!(normals.len(), positions.len());
    for n in &normals {
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        assert!((len - 1.0).abs() < 1e-5, "normal {n:?}");
    }
    let idx: Vec<u32> = reader.read_indices().unwrap().into_u32().collect();
    assert_eq!(idx.len() % 3, 0);
    let triangles = idx.chunks(3).map(|t| [t[0], t[1], t[2]]).collect();
    Mesh::new(positions, triangles)
}

#[test]
fn glb_reads_back_as_the_same_solid() {
    let dir = temp_dir("export-glb");
    for (name, m) in solids() {
        let path = dir.join(format!("{name}.glb"));
        save_mesh(&path, &m).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[..4], b"glTF");
        assert_eq!(bytes.len() % 4, 0, "GLB chunks are 4-byte aligned");
        let back = read_glb(&path);
        assert_eq!(
            back.positions, m.positions,
            "{name}: float32 positions kept exactly"
        );
        assert_eq!(back.triangles, m.triangles, "{name}");
        assert!(check_mesh(&back).is_valid_solid(), "{name}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn gltf_json_embeds_its_buffer() {
    let dir = temp_dir("export-gltf");
    let (_, m) = solids().remove(0);
    let path = dir.join("box.gltf");
    save_mesh(&path, &m).unwrap();
    let g = gltf::Gltf::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    assert!(g.blob.is_none());
    let buffer = g.buffers().next().unwrap();
    match buffer.source() {
        gltf::buffer::Source::Uri(uri) => {
            let b64 = uri
                .strip_prefix("data:application/octet-stream;base64,")
                .expect("a data URI");
            // 4 base64 characters per 3 bytes, padded
            assert_eq!(b64.len(), buffer.length().div_ceil(3) * 4);
        }
        gltf::buffer::Source::Bin => panic!("a .gltf names its buffer by URI"),
    }
    // 8 corners, 12 triangles: 8·12·2 bytes of positions and normals, 36 indices
    assert_eq!(buffer.length(), 8 * 12 * 2 + 36 * 4);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn stl_reads_back_as_the_same_solid() {
    let dir = temp_dir("export-stl");
    for (name, m) in solids() {
        let path = dir.join(format!("{name}.stl"));
        save_mesh(&path, &m).unwrap();
        let mut f = std::fs::File::open(&path).unwrap();
        let stl = stl_io::read_stl(&mut f).unwrap();
        assert_eq!(stl.faces.len(), m.triangles.len(), "{name}");
        let positions: Vec<DVec3> = stl
            .vertices
            .iter()
            .map(|v| DVec3::new(v[0] as f64, v[1] as f64, v[2] as f64))
            .collect();
        let triangles: Vec<[u32; 3]> = stl
            .faces
            .iter()
            .map(|f| f.vertices.map(|v| v as u32))
            .collect();
        let back = Mesh::new(positions, triangles);
        assert!(check_mesh(&back).is_valid_solid(), "{name}");
        // every face's corners are the original's float32 corners
        for (t, f) in stl.faces.iter().enumerate() {
            for (k, &v) in f.vertices.iter().enumerate() {
                assert_eq!(back.positions[v], m.positions[m.triangles[t][k] as usize]);
            }
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn unknown_extensions_name_the_formats() {
    let (_, m) = solids().remove(0);
    let e = save_mesh(Path::new("/tmp/qemesh-export.fbx"), &m)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(".glb") && e.contains(".stl") && e.contains("fbx"),
        "{e}"
    );
    // load_mesh still reads what it read before (OBJ, PLY), and says so for the others
    let dir = temp_dir("export-load");
    let p = dir.join("box.glb");
    save_mesh(&p, &m).unwrap();
    assert!(load_mesh(&p).is_err());
    std::fs::remove_dir_all(&dir).unwrap();
}
