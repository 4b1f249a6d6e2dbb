//! The web build's JS API (wasm32 only; docs/web.md): `Qemesh`, exported by wasm-bindgen.
//!
//! ```js
//! const q = await Qemesh.load(bundleBytes);          // a WebGPU device and the weights
//! q.categories();                                     // ["airplane", "car", ...]
//! const mesh = await q.generate({category: "chair", seed: 7, steps: 20},
//!                               p => bar.value = p.fraction);
//! mesh.positions; mesh.normals; mesh.indices; mesh.glb; mesh.valid;
//! q.cancel();                                         // the running generate rejects
//! ```
//! Nothing here blocks: the GPU is awaited after every sampler move and at every download,
//! so the page keeps drawing while a mesh is made. Every failure rejects the promise with
//! an `Error` whose message says what went wrong (`name` is "CancelledError" after a
//! cancel); nothing panics on bad input.
mod options;
mod result;

use std::cell::Cell;
use std::rc::Rc;

use wasm_bindgen::prelude::*;

use crate::gpu::Gpu;
use crate::model::bundle::Bundle;
use crate::model::generate::Progress;
use crate::model::generate_async::generate_one;
use crate::Error;

/// How the bundle handed to `Qemesh.load` is named in errors.
const BUNDLE_NAME: &str = "the bundle given to Qemesh.load";

#[wasm_bindgen]
extern "C" {
    #[wasm_bindgen(js_namespace = console, js_name = error)]
    fn console_error(message: &str);
}

/// A loaded generation bundle on a WebGPU device of its own.
#[wasm_bindgen]
pub struct Qemesh {
    state: Rc<State>,
}

struct State {
    gpu: Gpu,
    bundle: Bundle,
    cancelled: Cell<bool>,
    busy: Cell<bool>,
}

/// A rejected promise's value: an `Error` with the message of `e`.
fn js_error(e: &Error) -> JsValue {
    let err = js_sys::Error::new(&e.to_string());
    if matches!(e, Error::Cancelled) {
        err.set_name("CancelledError");
    }
    err.into()
}

/// The message of a thrown JS value (an `Error`'s, a string, else its JSON).
fn message(thrown: &JsValue) -> String {
    if let Some(e) = thrown.dyn_ref::<js_sys::Error>() {
        return String::from(e.message());
    }
    thrown.as_string().unwrap_or_else(|| {
        js_sys::JSON::stringify(thrown)
            .ok()
            .and_then(|s| s.as_string())
            .unwrap_or_else(|| "a value that is not an Error".into())
    })
}

fn js_message(message: &str) -> JsValue {
    js_sys::Error::new(message).into()
}

#[wasm_bindgen]
impl Qemesh {
    /// `await Qemesh.load(bundleBytes, {limits})`: a WebGPU device (the adapter the browser
    /// prefers for high performance, with its own limits; `limits: "default"`: WebGPU's
    /// default limits and no optional feature instead) and the weights of a bundle file's
    /// bytes (`weights/default.safetensors`). Rejects without WebGPU or with a bad file.
    pub async fn load(bundle: Vec<u8>, options: JsValue) -> Result<Qemesh, JsValue> {
        std::panic::set_hook(Box::new(|info| {
            console_error(&format!("qemesh panicked: {info}"))
        }));
        let gpu = match options::limits(&options).map_err(|e| js_message(&e))? {
            options::Limits::Adapter => Gpu::new_async().await,
            options::Limits::WebGpuDefaults => Gpu::new_async_with_webgpu_defaults().await,
        }
        .map_err(|e| js_error(&e))?;
        let bundle = Bundle::from_bytes(&gpu, BUNDLE_NAME, &bundle).map_err(|e| js_error(&e))?;
        // the uploads and allocations ran: a device fault shows now, not at the first click
        gpu.sync_async().await.map_err(|e| js_error(&e))?;
        Ok(Qemesh {
            state: Rc::new(State {
                gpu,
                bundle,
                cancelled: Cell::new(false),
                busy: Cell::new(false),
            }),
        })
    }

    /// The categories of a conditional bundle (empty for an unconditional one).
    pub fn categories(&self) -> js_sys::Array {
        self.state
            .bundle
            .labels
            .iter()
            .map(|s| JsValue::from_str(s))
            .collect()
    }

    /// The adapter, its limits and features, and the kernel variants they select, as JSON
    /// (what the page and the measurements print).
    #[wasm_bindgen(js_name = adapterInfo)]
    pub fn adapter_info(&self) -> String {
        let gpu = &self.state.gpu;
        let caps = crate::ops::policy::Capabilities::of(gpu);
        let l = gpu.limits();
        serde_json::json!({
            "name": gpu.info().name,
            "backend": format!("{:?}", gpu.info().backend),
            "deviceType": format!("{:?}", gpu.info().device_type),
            "features": format!("{:?}", gpu.features()),
            "maxStorageBufferBindingSize": l.max_storage_buffer_binding_size,
            "maxBufferSize": l.max_buffer_size,
            "maxComputeWorkgroupStorageSize": l.max_compute_workgroup_storage_size,
            "maxComputeInvocationsPerWorkgroup": l.max_compute_invocations_per_workgroup,
            "kernels": format!("{caps:?}"),
            "bytesAllocated": gpu.pool_stats().bytes_allocated,
        })
        .to_string()
    }

    /// `await q.generate({category, seed, steps}, onProgress)`: one watertight mesh (sample
    /// 0 of the seed, DDIM with `steps` moves, 50 by default). `onProgress({stage, step,
    /// steps, fraction})` is called after each move the GPU finished and at each stage.
    /// One generation at a time: a second call while one runs rejects.
    pub fn generate(
        &self,
        options: JsValue,
        on_progress: Option<js_sys::Function>,
    ) -> js_sys::Promise {
        let state = self.state.clone();
        let parsed = options::parse(&options, &state.bundle.labels);
        let started = match parsed {
            Err(e) => Err(js_message(&e)),
            Ok(_) if state.busy.get() => Err(js_message(
                "generate: a generation is already running; await it or cancel() it first",
            )),
            Ok(opts) => {
                state.busy.set(true);
                state.cancelled.set(false);
                Ok(opts)
            }
        };
        wasm_bindgen_futures::future_to_promise(async move {
            let opts = started?;
            let out = run(&state, &opts, on_progress.as_ref()).await;
            // what a stopped run recorded goes to the GPU, so its buffers are free again
            let flushed = state.gpu.flush();
            state.busy.set(false);
            let out = out.map_err(|e| js_error(&e))?;
            flushed.map_err(|e| js_error(&e))?;
            Ok(out)
        })
    }

    /// Stop the running generation at its next sampler move or stage (its promise rejects
    /// with a `CancelledError`); nothing happens when none runs.
    pub fn cancel(&self) {
        if self.state.busy.get() {
            self.state.cancelled.set(true);
        }
    }
}

/// One generation: progress to `on_progress`, the cancel flag checked at every report.
async fn run(
    state: &State,
    opts: &crate::model::generate::GenerateOptions,
    on_progress: Option<&js_sys::Function>,
) -> crate::Result<JsValue> {
    let mut report = |p: Progress| -> crate::Result<()> {
        if let Some(f) = on_progress {
            f.call1(&JsValue::NULL, &result::progress(&p))
                .map_err(|e| {
                    Error::input(format!("the onProgress callback threw: {}", message(&e)))
                })?;
        }
        match state.cancelled.get() {
            true => Err(Error::Cancelled),
            false => Ok(()),
        }
    };
    let shape = generate_one(&state.bundle, opts, &mut report).await?;
    let stats = shape.stats.clone();
    let glb = shape.mesh.as_ref().map(crate::geometry::export::glb_bytes);
    let mesh = crate::generator::to_mesh(shape)?;
    Ok(result::mesh(
        &mesh,
        glb.as_deref().unwrap_or_default(),
        &stats,
    ))
}
