//! The JS options objects, checked: `Qemesh.load`'s `{limits}` and `Qemesh.generate`'s
//! `{category, seed, steps}`.
use js_sys::Reflect;
use wasm_bindgen::JsValue;

use crate::model::diffusion::{Sampler, Spacing};
use crate::model::generate::GenerateOptions;

/// Most DDIM steps a page may ask for (the schedule's own length is checked later too).
const MAX_STEPS: f64 = 1000.0;

/// `{category?: string, seed?: number, steps?: number}` → the pipeline's options for one
/// sample (batch 1, DDIM with η = 0, the shipped defaults otherwise). Errors name the field.
pub(super) fn parse(value: &JsValue, categories: &[String]) -> Result<GenerateOptions, String> {
    if !(value.is_object() || value.is_undefined() || value.is_null()) {
        return Err(
            "generate(options): options must be an object like {category, seed, steps}".into(),
        );
    }
    let field = |name: &str| -> JsValue {
        if value.is_object() {
            Reflect::get(value, &JsValue::from_str(name)).unwrap_or(JsValue::UNDEFINED)
        } else {
            JsValue::UNDEFINED
        }
    };
    let seed = integer(&field("seed"), "seed", 0.0, 9007199254740991.0)?.unwrap_or(0.0) as u64;
    let steps = integer(&field("steps"), "steps", 1.0, MAX_STEPS)?.unwrap_or(50.0) as usize;
    let category = match field("category") {
        v if v.is_undefined() || v.is_null() => None,
        v => {
            let name = v
                .as_string()
                .ok_or("generate(options): category must be a string")?;
            if !categories.is_empty() && !categories.contains(&name) {
                return Err(format!(
                    "generate(options): unknown category {name:?}; this bundle knows {}",
                    categories.join(", ")
                ));
            }
            Some(name)
        }
    };
    Ok(GenerateOptions {
        sampler: Sampler::Ddim {
            spacing: Spacing::Leading,
            steps,
            eta: 0.0,
        },
        seed,
        category,
        batch: 1,
        overlap: false,
        ..GenerateOptions::default()
    })
}

/// An optional integer field in `[lo, hi]`.
fn integer(v: &JsValue, name: &str, lo: f64, hi: f64) -> Result<Option<f64>, String> {
    if v.is_undefined() || v.is_null() {
        return Ok(None);
    }
    let x = v
        .as_f64()
        .ok_or_else(|| format!("generate(options): {name} must be a number"))?;
    if x.fract() != 0.0 || !(lo..=hi).contains(&x) {
        return Err(format!(
            "generate(options): {name} must be an integer from {lo} to {hi}, not {x}"
        ));
    }
    Ok(Some(x))
}

/// Which limits `Qemesh.load` asks the adapter for.
pub(super) enum Limits {
    /// The adapter's own (the default).
    Adapter,
    /// WebGPU's defaults and no optional feature.
    WebGpuDefaults,
}

/// `{limits?: "adapter" | "default"}` (or nothing).
pub(super) fn limits(value: &JsValue) -> Result<Limits, String> {
    if value.is_undefined() || value.is_null() {
        return Ok(Limits::Adapter);
    }
    if !value.is_object() {
        return Err(
            "Qemesh.load(bytes, options): options must be an object like {limits: \"default\"}"
                .into(),
        );
    }
    let v = Reflect::get(value, &JsValue::from_str("limits")).unwrap_or(JsValue::UNDEFINED);
    match v.as_string().as_deref() {
        _ if v.is_undefined() || v.is_null() => Ok(Limits::Adapter),
        Some("adapter") => Ok(Limits::Adapter),
        Some("default") => Ok(Limits::WebGpuDefaults),
        _ => Err(format!(
            "Qemesh.load(bytes, options): limits must be \"adapter\" or \"default\", not {}",
            js_sys::JSON::stringify(&v)
                .ok()
                .and_then(|s| s.as_string())
                .unwrap_or_default()
        )),
    }
}
