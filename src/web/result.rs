//! The JS objects `Qemesh.generate` resolves to and its progress callback receives.
use js_sys::{Float32Array, Object, Reflect, Uint32Array, Uint8Array};
use wasm_bindgen::JsValue;

use crate::generator::Mesh;
use crate::model::generate::{Progress, SampleStats, Stage};

fn set(o: &Object, key: &str, value: impl Into<JsValue>) {
    // Reflect.set on a plain object cannot fail.
    let _ = Reflect::set(o, &JsValue::from_str(key), &value.into());
}

/// The stage as the page shows it.
pub(super) fn stage_name(stage: Stage) -> &'static str {
    match stage {
        Stage::Queued => "queued",
        Stage::Denoising => "denoising",
        Stage::Decoding => "decoding",
        Stage::Extracting => "extracting",
        Stage::Done => "done",
    }
}

/// `{stage, step, steps, fraction}`.
pub(super) fn progress(p: &Progress) -> JsValue {
    let o = Object::new();
    set(&o, "stage", stage_name(p.stage));
    set(&o, "step", p.step as f64);
    set(&o, "steps", p.steps as f64);
    set(&o, "fraction", p.fraction());
    o.into()
}

/// `{positions: Float32Array, normals: Float32Array, indices: Uint32Array, glb:
/// Uint8Array, vertices, triangles, valid, closed, manifold, selfIntersecting, seed,
/// category, timings: {denoiseMs, decodeMs, extractMs}}`.
pub(super) fn mesh(mesh: &Mesh, glb: &[u8], stats: &SampleStats) -> JsValue {
    let o = Object::new();
    let flat = |v: &[[f32; 3]]| Float32Array::from(v.as_flattened());
    set(&o, "positions", flat(&mesh.positions));
    set(&o, "normals", flat(&mesh.normals));
    set(&o, "indices", Uint32Array::from(mesh.indices.as_slice()));
    set(&o, "glb", Uint8Array::from(glb));
    set(&o, "vertices", mesh.vertex_count() as f64);
    set(&o, "triangles", mesh.triangle_count() as f64);
    set(&o, "valid", mesh.valid);
    set(&o, "closed", mesh.closed);
    set(&o, "manifold", mesh.manifold);
    set(&o, "selfIntersecting", mesh.self_intersecting);
    set(&o, "seed", mesh.seed as f64);
    set(
        &o,
        "category",
        mesh.category
            .as_deref()
            .map_or(JsValue::NULL, JsValue::from_str),
    );
    let t = Object::new();
    set(&t, "denoiseMs", stats.ms_denoise);
    set(&t, "decodeMs", stats.ms_decode);
    set(&t, "extractMs", stats.ms_extract);
    set(&o, "timings", t);
    o.into()
}
