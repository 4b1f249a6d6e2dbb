//! Adapter enumeration and device creation.
use super::{Gpu, WANTED_FEATURES};
use crate::{Error, GpuError, Result};

const NO_ADAPTER_HELP: &str = "no GPU adapter found. qemesh needs a Vulkan driver; on a CPU-only \
Debian/Ubuntu machine install Mesa's lavapipe, package `mesa-vulkan-drivers` version 25 or newer \
(on Debian 12: `apt-get install -t bookworm-backports mesa-vulkan-drivers`). Check with \
`vulkaninfo --summary` or `qemesh devices`";

/// The no-adapter error text; it names WGPU_BACKEND when that variable narrowed the search.
pub fn no_adapter_message() -> String {
    match std::env::var("WGPU_BACKEND") {
        Ok(b) if !b.is_empty() => {
            format!("{NO_ADAPTER_HELP} (WGPU_BACKEND={b:?} restricts the backends searched)")
        }
        _ => NO_ADAPTER_HELP.to_string(),
    }
}

fn instance() -> wgpu::Instance {
    // Honours WGPU_BACKEND (and the other WGPU_* variables).
    wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env())
}

/// What `qemesh devices` prints for one adapter.
#[derive(Debug, Clone)]
pub struct AdapterSummary {
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    pub features: wgpu::Features,
}

/// All adapters the instance sees (after WGPU_BACKEND filtering). None on wasm32, where
/// the browser hands out one adapter per request ([`super::Gpu::new_async`]).
pub fn list_adapters() -> Vec<AdapterSummary> {
    #[cfg(not(target_arch = "wasm32"))]
    {
        let instance = instance();
        pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()))
            .iter()
            .map(adapter_summary)
            .collect()
    }
    #[cfg(target_arch = "wasm32")]
    Vec::new()
}

pub fn adapter_summary(adapter: &wgpu::Adapter) -> AdapterSummary {
    AdapterSummary {
        info: adapter.get_info(),
        limits: adapter.limits(),
        features: adapter.features(),
    }
}

/// On wasm32 a device comes only from an awaited request: [`super::Gpu::new_async`].
#[cfg(target_arch = "wasm32")]
pub(super) fn create(_filter: Option<&str>) -> Result<Gpu> {
    Err(Error::gpu_kind(
        GpuError::Unavailable,
        "Gpu::new blocks, which wasm32 cannot: create the device with Gpu::new_async",
    ))
}

/// A device on the adapter a WebGPU implementation (a browser, Deno) prefers for high
/// performance, with that adapter's own limits and the features of [`WANTED_FEATURES`]
/// it has (on the web usually none but `shader-f16` and `timestamp-query`); with
/// `webgpu_defaults`, WebGPU's default limits and no optional feature instead (what
/// every WebGPU implementation must offer, to measure what they cost).
pub(super) async fn create_async(webgpu_defaults: bool) -> Result<Gpu> {
    let instance = instance();
    let adapter = instance
        .request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: None,
            apply_limit_buckets: false,
        })
        .await
        .map_err(|e| {
            Error::gpu_kind(
                GpuError::Unavailable,
                format!("no WebGPU adapter: {e} (this browser or runtime has no WebGPU)"),
            )
        })?;
    let info = adapter.get_info();
    let mut descriptor = device_descriptor(&adapter);
    if webgpu_defaults {
        descriptor.required_limits = wgpu::Limits::default();
        descriptor.required_features = wgpu::Features::empty();
    }
    let (device, queue) = adapter.request_device(&descriptor).await.map_err(|e| {
        Error::gpu_kind(
            GpuError::Unavailable,
            format!("creating a device on {}: {e}", info.name),
        )
    })?;
    Ok(Gpu::assemble(device, queue, info, true, None))
}

/// What qemesh asks of an adapter: its own limits and the wanted features it has.
fn device_descriptor(adapter: &wgpu::Adapter) -> wgpu::DeviceDescriptor<'static> {
    wgpu::DeviceDescriptor {
        label: Some("qemesh"),
        required_features: adapter.features() & WANTED_FEATURES,
        // The defaults are far lower than what adapters offer (e.g. the 128 MiB binding cap).
        required_limits: adapter.limits(),
        experimental_features: wgpu::ExperimentalFeatures::disabled(),
        memory_hints: wgpu::MemoryHints::Performance,
        trace: wgpu::Trace::Off,
    }
}

#[cfg(not(target_arch = "wasm32"))]
pub(super) fn create(filter: Option<&str>) -> Result<Gpu> {
    let instance = instance();
    let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
    if adapters.is_empty() {
        return Err(Error::gpu_kind(GpuError::Unavailable, no_adapter_message()));
    }
    let names: Vec<String> = adapters.iter().map(|a| a.get_info().name).collect();
    let index = filter.and_then(|f| f.strip_prefix('#'));
    let adapter = match filter {
        // `#N`: the N-th adapter as `qemesh devices` lists them (identical GPUs of one
        // node share a name; data-parallel ranks pick theirs by index)
        Some(f) if index.is_some() => {
            let i = index.and_then(|i| i.trim().parse::<usize>().ok());
            match i.filter(|&i| i < adapters.len()) {
                Some(i) => adapters.into_iter().nth(i).ok_or_else(|| {
                    Error::gpu_kind(GpuError::Unavailable, "adapter list changed".to_string())
                })?,
                None => {
                    return Err(Error::gpu_kind(
                        GpuError::Unavailable,
                        format!(
                            "QEMESH_ADAPTER={f:?}: #N must name one of the {} adapters found \
                             (#0..#{}: {})",
                            names.len(),
                            names.len().saturating_sub(1),
                            names.join(", ")
                        ),
                    ))
                }
            }
        }
        Some(f) => {
            let f_low = f.to_lowercase();
            adapters
                .into_iter()
                .find(|a| a.get_info().name.to_lowercase().contains(&f_low))
                .ok_or_else(|| {
                    Error::gpu_kind(
                        GpuError::Unavailable,
                        format!(
                        "QEMESH_ADAPTER={f:?} matches none of the adapters found ({}); unset it or \
                         use a substring of one of these names",
                        names.join(", ")
                    ),
                    )
                })?
        }
        // Prefer a real GPU over a CPU implementation, and a native backend over GL.
        None => {
            let rank = |a: &wgpu::Adapter| {
                let info = a.get_info();
                let kind = match info.device_type {
                    wgpu::DeviceType::DiscreteGpu => 0,
                    wgpu::DeviceType::IntegratedGpu => 1,
                    wgpu::DeviceType::VirtualGpu => 2,
                    wgpu::DeviceType::Other => 3,
                    wgpu::DeviceType::Cpu => 4,
                };
                (kind, info.backend == wgpu::Backend::Gl)
            };
            adapters
                .into_iter()
                .min_by_key(rank)
                .expect("adapters is not empty")
        }
    };
    let info = adapter.get_info();
    let (device, queue) = pollster::block_on(adapter.request_device(&device_descriptor(&adapter)))
        .map_err(|e| {
            Error::gpu_kind(
                GpuError::Unavailable,
                format!("creating a device on {}: {e}", info.name),
            )
        })?;
    Ok(Gpu::assemble(device, queue, info, true, None))
}
