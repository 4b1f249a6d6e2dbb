//! The on-disk pipeline cache: wgpu's `PipelineCache` (a `VkPipelineCache` on Vulkan),
//! loaded when a device is created and written back when new pipelines were compiled.
//!
//! Why: a training step needs some hundred compute pipelines. Drivers that keep compiled
//! pipelines in a `VkPipelineCache` (NVIDIA's, Mesa's RADV) can skip their compile in a
//! later process. lavapipe keeps nothing in it (the file holds only the headers); there,
//! Mesa's own shader cache on disk is what makes a warm start cheap (docs/benchmarks.md,
//! "Start-up").
//!
//! Where: `QEMESH_PIPELINE_CACHE=DIR` picks the folder, `QEMESH_PIPELINE_CACHE=off` turns it
//! off; the default is `$XDG_CACHE_HOME/qemesh`, else `$HOME/.cache/qemesh`. The file is
//! named by [`wgpu::util::pipeline_cache_key`] (vendor and device id), and wgpu and the
//! driver reject data written by another driver version; a rejected, truncated or
//! unreadable file only means an empty cache (the next save replaces it).
//!
//! Only devices qemesh creates itself use it: a host passing its own device
//! ([`super::Gpu::from_device`]) gets no files written on its behalf.
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

/// Files larger than this are not written (a cache that big is not worth the disk).
const MAX_CACHE_BYTES: usize = 256 << 20;

/// What the environment asks for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CacheSetting {
    Off,
    Dir(PathBuf),
}

/// The cache folder from `QEMESH_PIPELINE_CACHE`, `XDG_CACHE_HOME` and `HOME` (passed in so
/// that tests need not touch the process environment). `None` for the folder: nowhere to
/// put it (no variable set).
pub fn setting_from(
    qemesh: Option<&str>,
    xdg_cache_home: Option<&str>,
    home: Option<&str>,
) -> Option<CacheSetting> {
    match qemesh.map(str::trim).filter(|s| !s.is_empty()) {
        Some(v) if ["off", "0", "none", "false"].contains(&v.to_lowercase().as_str()) => {
            Some(CacheSetting::Off)
        }
        Some(dir) => Some(CacheSetting::Dir(PathBuf::from(dir))),
        None => match (
            xdg_cache_home.filter(|s| !s.is_empty()),
            home.filter(|s| !s.is_empty()),
        ) {
            (Some(x), _) => Some(CacheSetting::Dir(Path::new(x).join("qemesh"))),
            (None, Some(h)) => Some(CacheSetting::Dir(Path::new(h).join(".cache/qemesh"))),
            (None, None) => None,
        },
    }
}

/// The setting of this process's environment.
pub fn setting() -> Option<CacheSetting> {
    let var = |k: &str| std::env::var(k).ok();
    setting_from(
        var("QEMESH_PIPELINE_CACHE").as_deref(),
        var("XDG_CACHE_HOME").as_deref(),
        var("HOME").as_deref(),
    )
}

/// Where the cache of an adapter lives, or why there is none (for `qemesh devices`).
pub fn location(
    info: &wgpu::AdapterInfo,
    features: wgpu::Features,
) -> std::result::Result<PathBuf, String> {
    if !features.contains(wgpu::Features::PIPELINE_CACHE) {
        return Err("not supported by this adapter (no PIPELINE_CACHE feature)".into());
    }
    let key = wgpu::util::pipeline_cache_key(info)
        .ok_or_else(|| format!("not supported on the {:?} backend", info.backend))?;
    match setting() {
        Some(CacheSetting::Off) => Err("off (QEMESH_PIPELINE_CACHE=off)".into()),
        Some(CacheSetting::Dir(d)) => Ok(d.join(key)),
        None => Err("off (no QEMESH_PIPELINE_CACHE, XDG_CACHE_HOME or HOME to put it in)".into()),
    }
}

pub(crate) struct DiskCache {
    pub(super) cache: wgpu::PipelineCache,
    path: PathBuf,
    /// Bytes read from the file at start (0: none, or rejected).
    pub(super) loaded_bytes: usize,
    /// New pipelines were created since the last load or save.
    dirty: AtomicBool,
}

impl DiskCache {
    /// Open the cache of `device` (None where the adapter, backend or environment has none).
    /// On wasm32 there are no files (and WebGPU has no pipeline cache): always None.
    pub(super) fn open(device: &wgpu::Device, info: &wgpu::AdapterInfo) -> Option<DiskCache> {
        if cfg!(target_arch = "wasm32") {
            return None;
        }
        let path = location(info, device.features()).ok()?;
        Some(DiskCache::open_at(device, path))
    }

    /// The cache of a host's device in the folder `dir`, which the host chose (its file is
    /// named by the adapter's key as for qemesh's own devices); Err says why there is none.
    pub(super) fn open_in(
        device: &wgpu::Device,
        info: &wgpu::AdapterInfo,
        dir: &Path,
    ) -> std::result::Result<DiskCache, String> {
        if !device.features().contains(wgpu::Features::PIPELINE_CACHE) {
            return Err(
                "the device was created without Features::PIPELINE_CACHE (request it, where \
                 the adapter has it, to use a pipeline cache)"
                    .into(),
            );
        }
        let key = wgpu::util::pipeline_cache_key(info)
            .ok_or_else(|| format!("not supported on the {:?} backend", info.backend))?;
        Ok(DiskCache::open_at(device, dir.join(key)))
    }

    /// The cache backed by `path` (the device must have `Features::PIPELINE_CACHE`).
    fn open_at(device: &wgpu::Device, path: PathBuf) -> DiskCache {
        let data = std::fs::read(&path).ok();
        // SAFETY: wgpu validates its own header (magic, version, adapter key, length) and
        // the driver validates the Vulkan header; `fallback: true` turns rejected data into
        // an empty cache instead of an error. The file is ours, written by `save`.
        let cache = unsafe {
            device.create_pipeline_cache(&wgpu::PipelineCacheDescriptor {
                label: Some("qemesh pipeline cache"),
                data: data.as_deref(),
                fallback: true,
            })
        };
        DiskCache {
            cache,
            path,
            loaded_bytes: data.map_or(0, |d| d.len()),
            dirty: AtomicBool::new(false),
        }
    }

    pub(super) fn path(&self) -> &Path {
        &self.path
    }

    pub(super) fn mark_dirty(&self) {
        self.dirty.store(true, Ordering::Relaxed);
    }

    /// Write the cache when pipelines were added; Ok(false) when there was nothing new.
    pub(super) fn save(&self) -> crate::Result<bool> {
        if !self.dirty.swap(false, Ordering::Relaxed) {
            return Ok(false);
        }
        let Some(data) = self.cache.get_data() else {
            return Ok(false);
        };
        if data.len() > MAX_CACHE_BYTES {
            return Ok(false);
        }
        if let Some(dir) = self.path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| crate::Error::io(dir, e))?;
        }
        crate::error::write_atomic(&self.path, &data)?;
        Ok(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SHADER: &str = "@group(0) @binding(0) var<storage, read_write> x: array<f32>;
        @compute @workgroup_size(8) fn main(@builtin(global_invocation_id) i: vec3<u32>) {
            if i.x < arrayLength(&x) { x[i.x] = x[i.x] * 2.0 + 1.0; }
        }";

    fn compile_through(device: &wgpu::Device, cache: &DiskCache) {
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: None,
            source: wgpu::ShaderSource::Wgsl(SHADER.into()),
        });
        let _pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: None,
            layout: None,
            module: &module,
            entry_point: Some("main"),
            compilation_options: Default::default(),
            cache: Some(&cache.cache),
        });
        cache.mark_dirty();
    }

    #[test]
    fn a_cache_file_is_written_read_back_and_survives_corruption() {
        let gpu = crate::testing::gpu();
        if !gpu.has(wgpu::Features::PIPELINE_CACHE) {
            eprintln!("skipped: this adapter has no pipeline cache");
            return;
        }
        let device = gpu.device();
        let dir = std::env::temp_dir().join(format!("qemesh-pc-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let path = dir.join("nested").join("cache.bin");
        // Nothing compiled yet: nothing to write, and no folder made.
        let fresh = DiskCache::open_at(device, path.clone());
        assert_eq!(fresh.loaded_bytes, 0);
        assert!(!fresh.save().unwrap());
        assert!(!path.exists());
        compile_through(device, &fresh);
        assert!(fresh.save().unwrap(), "a new pipeline must be written");
        let written = std::fs::read(&path).unwrap();
        assert!(!written.is_empty());
        assert!(!fresh.save().unwrap(), "nothing new since the last save");
        // Read back: the same bytes are accepted.
        let again = DiskCache::open_at(device, path.clone());
        assert_eq!(again.loaded_bytes, written.len());
        compile_through(device, &again);
        // Truncated and garbage files give an empty cache, not an error, and are replaced.
        for bad in [
            &written[..written.len() / 2],
            &b"not a pipeline cache at all"[..],
        ] {
            std::fs::write(&path, bad).unwrap();
            let c = DiskCache::open_at(device, path.clone());
            compile_through(device, &c);
            assert!(c.save().unwrap());
            let replaced = std::fs::read(&path).unwrap();
            assert_ne!(replaced.as_slice(), bad);
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_folder_follows_the_variables_in_order() {
        let dir = |s: &str| Some(CacheSetting::Dir(PathBuf::from(s)));
        assert_eq!(
            setting_from(Some("/tmp/c"), Some("/x"), Some("/h")),
            dir("/tmp/c")
        );
        assert_eq!(
            setting_from(Some("OFF"), Some("/x"), Some("/h")),
            Some(CacheSetting::Off)
        );
        assert_eq!(setting_from(Some("0"), None, None), Some(CacheSetting::Off));
        assert_eq!(setting_from(None, Some("/x"), Some("/h")), dir("/x/qemesh"));
        assert_eq!(
            setting_from(Some(" "), Some(""), Some("/h")),
            dir("/h/.cache/qemesh")
        );
        assert_eq!(setting_from(None, None, None), None);
    }
}
