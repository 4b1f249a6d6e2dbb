//! Mesh formats for engines and printers: glTF 2.0 (binary `.glb`, or `.gltf` JSON with the
//! buffer embedded as a base64 data URI) and binary STL. All three store float32
//! coordinates; a mesh whose positions are float32 values already (every mesh `sample`,
//! `remesh` and `reconstruct` write is snapped so; `ponq::snap`) is stored exactly, so the
//! file describes the same checked solid as the OBJ.
use glam::DVec3;

use super::Mesh;

/// glTF component types and buffer-view targets (glTF 2.0 spec, 5.1.2 and 5.11.4).
const FLOAT: u32 = 5126;
const UNSIGNED_INT: u32 = 5125;
const ARRAY_BUFFER: u32 = 34962;
const ELEMENT_ARRAY_BUFFER: u32 = 34963;
const TRIANGLES: u32 = 4;

/// The binary buffer (positions, normals, indices; each a multiple of 4 bytes) and the glTF
/// JSON that describes it, with `uri` on the buffer when given.
fn gltf_parts(mesh: &Mesh, uri: Option<&str>) -> (serde_json::Value, Vec<u8>) {
    let positions: Vec<[f32; 3]> = mesh
        .positions
        .iter()
        .map(|p| [p.x as f32, p.y as f32, p.z as f32])
        .collect();
    let normals: Vec<[f32; 3]> = match &mesh.normals {
        Some(n) => n
            .iter()
            .map(|v: &DVec3| v.normalize_or_zero().as_vec3().to_array())
            .collect(),
        None => mesh.vertex_normals_f32(),
    };
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in &positions {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let mut bin = Vec::with_capacity(24 * positions.len() + 12 * mesh.triangles.len());
    for p in &positions {
        bin.extend(p.iter().flat_map(|v| v.to_le_bytes()));
    }
    let pos_len = bin.len();
    for n in &normals {
        bin.extend(n.iter().flat_map(|v| v.to_le_bytes()));
    }
    let nrm_len = bin.len() - pos_len;
    for t in &mesh.triangles {
        bin.extend(t.iter().flat_map(|v| v.to_le_bytes()));
    }
    let idx_len = bin.len() - pos_len - nrm_len;
    let mut buffer = serde_json::json!({ "byteLength": bin.len() });
    if let Some(uri) = uri {
        buffer["uri"] = uri.into();
    }
    let nv = positions.len();
    let json = serde_json::json!({
        "asset": { "version": "2.0", "generator": concat!("qemesh ", env!("CARGO_PKG_VERSION")) },
        "scene": 0,
        "scenes": [{ "nodes": [0] }],
        "nodes": [{ "mesh": 0 }],
        "meshes": [{ "primitives": [{
            "attributes": { "POSITION": 0, "NORMAL": 1 },
            "indices": 2,
            "mode": TRIANGLES,
        }]}],
        "buffers": [buffer],
        "bufferViews": [
            { "buffer": 0, "byteOffset": 0, "byteLength": pos_len, "target": ARRAY_BUFFER },
            { "buffer": 0, "byteOffset": pos_len, "byteLength": nrm_len, "target": ARRAY_BUFFER },
            { "buffer": 0, "byteOffset": pos_len + nrm_len, "byteLength": idx_len,
              "target": ELEMENT_ARRAY_BUFFER },
        ],
        "accessors": [
            // The spec requires min and max on POSITION accessors.
            { "bufferView": 0, "componentType": FLOAT, "count": nv, "type": "VEC3",
              "min": lo, "max": hi },
            { "bufferView": 1, "componentType": FLOAT, "count": nv, "type": "VEC3" },
            { "bufferView": 2, "componentType": UNSIGNED_INT, "count": 3 * mesh.triangles.len(),
              "type": "SCALAR" },
        ],
    });
    (json, bin)
}

/// Binary glTF: the 12-byte header, a JSON chunk padded with spaces and a BIN chunk padded
/// with zeros to 4 bytes (glTF 2.0 spec, section 4.4).
pub fn glb_bytes(mesh: &Mesh) -> Vec<u8> {
    let (json, bin) = gltf_parts(mesh, None);
    let mut text = serde_json::to_vec(&json).expect("plain JSON");
    while text.len() % 4 != 0 {
        text.push(b' ');
    }
    let mut bin = bin;
    while bin.len() % 4 != 0 {
        bin.push(0);
    }
    let total = 12 + 8 + text.len() + 8 + bin.len();
    let mut out = Vec::with_capacity(total);
    out.extend(0x4654_6C67u32.to_le_bytes()); // "glTF"
    out.extend(2u32.to_le_bytes());
    out.extend((total as u32).to_le_bytes());
    out.extend((text.len() as u32).to_le_bytes());
    out.extend(0x4E4F_534Au32.to_le_bytes()); // "JSON"
    out.extend(text);
    out.extend((bin.len() as u32).to_le_bytes());
    out.extend(0x004E_4942u32.to_le_bytes()); // "BIN\0"
    out.extend(bin);
    out
}

/// glTF JSON with the buffer embedded as a base64 data URI (one self-contained file).
pub fn gltf_text(mesh: &Mesh) -> String {
    let (_, bin) = gltf_parts(mesh, None);
    let uri = format!("data:application/octet-stream;base64,{}", base64(&bin));
    let (json, _) = gltf_parts(mesh, Some(&uri));
    serde_json::to_string_pretty(&json).expect("plain JSON")
}

/// Standard base64 with padding (RFC 4648, section 4).
fn base64(bytes: &[u8]) -> String {
    const ALPHABET: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = [
            chunk[0],
            *chunk.get(1).unwrap_or(&0),
            *chunk.get(2).unwrap_or(&0),
        ];
        let v = (b[0] as u32) << 16 | (b[1] as u32) << 8 | b[2] as u32;
        for i in 0..4 {
            if i <= chunk.len() {
                out.push(ALPHABET[(v >> (18 - 6 * i) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

/// Binary STL: an 80-byte header, the triangle count, then per triangle its unit normal,
/// its three corners (float32) and a zero attribute word.
pub fn stl_bytes(mesh: &Mesh) -> Vec<u8> {
    let mut out = Vec::with_capacity(84 + 50 * mesh.triangles.len());
    let mut header = [0u8; 80];
    let tag = b"qemesh binary STL";
    header[..tag.len()].copy_from_slice(tag);
    out.extend(header);
    out.extend((mesh.triangles.len() as u32).to_le_bytes());
    for t in 0..mesh.triangles.len() {
        let n = mesh.face_cross(t).normalize_or_zero();
        for v in [n.x, n.y, n.z] {
            out.extend((v as f32).to_le_bytes());
        }
        for p in mesh.triangle(t) {
            for v in [p.x, p.y, p.z] {
                out.extend((v as f32).to_le_bytes());
            }
        }
        out.extend(0u16.to_le_bytes());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn base64_matches_rfc_4648_vectors() {
        let cases = [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ];
        for (plain, coded) in cases {
            assert_eq!(base64(plain.as_bytes()), coded, "{plain}");
        }
    }
}
