//! wgpu runtime: adapter selection, device features/limits, the pipeline cache, the buffer
//! pool and command batching. Kernels (src/ops) talk to the GPU only through [`Gpu::launch`].
//!
//! Threading: [`Gpu`] is a cheap `Clone` handle (`Arc`) and is `Send + Sync`; all mutable
//! state sits behind mutexes, so test threads may share one `Gpu`. Recording order is the
//! order in which threads take the recording lock.
mod device;
#[cfg(test)]
pub(crate) mod params_layout;
mod pipeline_cache;
mod pool;
mod profile;
mod readback;
mod scope;

pub use device::{adapter_summary, list_adapters, no_adapter_message, AdapterSummary};
pub use pipeline_cache::location as pipeline_cache_location;
pub use pool::{DerivedKey, PoolStats, Storage};
pub use profile::{FamilyTime, KernelTime, Profile, ProfileMethod};

use std::collections::HashMap;
use std::num::NonZeroU64;
use std::sync::{Arc, Mutex};

use crate::{Error, GpuError, Result};
use pool::Pool;
use profile::ProfileState;

/// Dispatches queued in one command encoder before it is submitted automatically.
pub const DISPATCHES_PER_SUBMIT: usize = 64;
/// Bytes reserved per params uniform (the `Params` struct of one launch must fit).
pub const PARAMS_SLOT_BYTES: u64 = 256;

/// One kernel family: one WGSL file, loaded with `include_str!`.
pub struct Kernel {
    /// Family name, the key of the shader-module cache ("elementwise", "conv3d", ...).
    pub family: &'static str,
    /// The WGSL source: `include_str!("../../shaders/<family>.wgsl")`.
    pub source: &'static str,
}

/// A storage buffer bound to a launch, at bindings 1, 2, ... in the order given.
pub struct Arg<'a> {
    storage: &'a Storage,
    read_only: bool,
}

impl<'a> Arg<'a> {
    /// Bound as `var<storage, read>`.
    pub fn read(storage: &'a Storage) -> Self {
        Arg {
            storage,
            read_only: true,
        }
    }
    /// Bound as `var<storage, read_write>`.
    pub fn write(storage: &'a Storage) -> Self {
        Arg {
            storage,
            read_only: false,
        }
    }
}

/// How many workgroups to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Workgroups {
    /// A linear count of workgroups; folded into x, y, z when it exceeds the per-dimension
    /// limit (65535). The kernel must recompute the linear workgroup index as
    /// `wid.x + wid.y * nwg.x + wid.z * nwg.x * nwg.y` and bounds-check against its own count,
    /// because the folded grid can be a little larger than asked.
    Linear(u32),
    /// An explicit grid (each dimension must be within the limit).
    Grid([u32; 3]),
}

/// Which kernel variants conv3d and matmul are told to run: `Auto` lets the policy pick
/// by adapter type (the register-blocked kernels on CPU adapters such as lavapipe, the
/// workgroup-tiled ones on GPUs); the others force one family everywhere, to compare them
/// on one device or to run the GPU code path in CPU-only CI. The device only stores the
/// setting ([`Gpu::set_kernel_variants`]); `crate::ops::policy` reads it, and
/// `QEMESH_KERNELS` where none was set.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KernelVariants {
    Auto,
    Register,
    Tiled,
}

/// Workgroups for `items` work items when each workgroup covers `per_workgroup` of them.
pub fn workgroups_for(items: usize, per_workgroup: usize) -> Workgroups {
    Workgroups::Linear(items.div_ceil(per_workgroup.max(1)).max(1) as u32)
}

/// Everything one dispatch needs. See docs/architecture.md, "Adding a kernel".
pub struct Launch<'a> {
    pub kernel: &'a Kernel,
    /// The `@compute` entry point in the kernel's WGSL.
    pub entry: &'static str,
    /// Values of WGSL `override` constants (workgroup sizes, variant switches). Part of the
    /// pipeline cache key.
    pub constants: &'a [(&'static str, f64)],
    /// Bytes of the `params` uniform at binding 0 (`bytemuck::bytes_of(&params)`), at most
    /// [`PARAMS_SLOT_BYTES`].
    pub params: &'a [u8],
    /// Storage buffers from binding 1 on.
    pub args: &'a [Arg<'a>],
    pub workgroups: Workgroups,
}

/// Optional device features the kernels may use; kernels pick variants with [`Gpu::has`].
pub const WANTED_FEATURES: wgpu::Features = wgpu::Features::SHADER_FLOAT32_ATOMIC
    .union(wgpu::Features::TIMESTAMP_QUERY)
    .union(wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES)
    .union(wgpu::Features::SUBGROUP)
    .union(wgpu::Features::SHADER_F16)
    .union(wgpu::Features::PIPELINE_CACHE);

#[derive(Hash, PartialEq, Eq, Clone)]
struct PipelineKey {
    family: &'static str,
    entry: &'static str,
    constants: Vec<(&'static str, u64)>,
    read_only: Vec<bool>,
}

struct Recording {
    encoder: Option<wgpu::CommandEncoder>,
    // The open pass, kept across dispatches so consecutive launches share one pass.
    pass: Option<wgpu::ComputePass<'static>>,
    queued: usize,
    // One params uniform per dispatch of the current batch; slot i is rewritten only after
    // the batch that used it was submitted (queue.write_buffer runs at the next submit,
    // i.e. after every earlier submitted command), so no dispatch sees another's params.
    params_slots: Vec<wgpu::Buffer>,
    params_bytes: Vec<u8>,
    // The last command buffer this Gpu submitted: waits are for it, never for the whole
    // device, so a host's own submissions made later keep flowing (its earlier ones finish
    // first anyway: a queue runs in order).
    last_submitted: Option<wgpu::SubmissionIndex>,
    // While `Gpu::gpu_seconds` runs: timestamps at the start and end of every pass.
    timing: Option<PassTiming>,
    // While `Gpu::profile` runs: per-dispatch timestamps or wall times.
    profile: Option<ProfileState>,
}

/// Timestamp pairs of the passes recorded inside one [`Gpu::gpu_seconds`] call.
struct PassTiming {
    query_set: wgpu::QuerySet,
    passes: u32,
    capacity: u32,
}

/// Passes one [`Gpu::gpu_seconds`] call can time (two queries each).
const TIMED_PASSES: u32 = 512;

pub(crate) struct Shared {
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    features: wgpu::Features,
    limits: wgpu::Limits,
    modules: Mutex<HashMap<&'static str, wgpu::ShaderModule>>,
    // Families compiled without bounds checks (see `Gpu::trust_kernel_family`).
    trusted: Mutex<std::collections::HashSet<&'static str>>,
    // Which kernel variants the GEMM-like ops pick (`Gpu::set_kernel_variants`); None:
    // not set, the policy reads the environment (a `Gpu::new` device).
    variants: Mutex<Option<KernelVariants>>,
    // Whether subgroup kernels may run (`Gpu::set_subgroup_kernels`); None as above.
    subgroups: Mutex<Option<bool>>,
    layouts: Mutex<HashMap<Vec<bool>, (wgpu::BindGroupLayout, wgpu::PipelineLayout)>>,
    pipelines: Mutex<HashMap<PipelineKey, wgpu::ComputePipeline>>,
    // Pipelines compiled by this device and the wall seconds they took.
    compiled: Mutex<(usize, f64)>,
    // What each compiled pipeline was made of (`Gpu::compiled_pipelines`).
    specs: Mutex<Vec<PipelineSpec>>,
    // wgpu's pipeline cache backed by a file (devices qemesh created itself only).
    disk_cache: Option<pipeline_cache::DiskCache>,
    recording: Mutex<Recording>,
    pool: Arc<Mutex<Pool>>,
    // Uncaptured errors and device loss, reported as Error::Gpu at the next flush/readback.
    fault: scope::FaultSlot,
}

impl Drop for Shared {
    fn drop(&mut self) {
        // Best effort: a cache that cannot be written only costs the next start-up time.
        if let Some(c) = &self.disk_cache {
            let _ = c.save();
        }
    }
}

/// One compute pipeline a [`Gpu`] compiled: the module's WGSL, the entry point and the
/// override constants, exactly as handed to wgpu (what the portability test translates to
/// MSL and HLSL).
#[derive(Clone, Debug, PartialEq)]
pub struct PipelineSpec {
    /// The kernel family.
    pub family: &'static str,
    /// Its WGSL module as compiled.
    pub source: &'static str,
    /// The entry point.
    pub entry: &'static str,
    /// The override constants set for it.
    pub constants: Vec<(&'static str, f64)>,
}

/// Compile counters of [`Gpu::pipeline_stats`].
#[derive(Debug, Clone)]
pub struct PipelineStats {
    /// Compute pipelines created by this device.
    pub pipelines: usize,
    /// Wall seconds spent creating them (WGSL → SPIR-V, the driver's compile or cache hit;
    /// lavapipe compiles on its own threads, so on a loaded machine this waits for them).
    pub compile_seconds: f64,
    /// The pipeline cache file, when one is used.
    pub disk_cache: Option<std::path::PathBuf>,
    /// Bytes read from it at start (0 when absent or rejected).
    pub disk_cache_loaded_bytes: usize,
}

/// The GPU handle. Cheap to clone; `Send + Sync`.
#[derive(Clone)]
pub struct Gpu(Arc<Shared>);

impl std::fmt::Debug for Gpu {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Gpu({} on {:?})", self.0.info.name, self.0.info.backend)
    }
}

impl Gpu {
    /// Create a device on the adapter chosen by `QEMESH_ADAPTER` (case-insensitive substring of
    /// the adapter name; the first adapter when unset) among those `WGPU_BACKEND` allows,
    /// requesting the adapter's own limits and every feature of [`WANTED_FEATURES`] it has.
    /// Its kernel variants and subgroup switch follow `QEMESH_KERNELS` and
    /// `QEMESH_SUBGROUPS` (read by `crate::ops::policy` at its first plan) unless set.
    pub fn new() -> Result<Gpu> {
        let filter = std::env::var("QEMESH_ADAPTER")
            .ok()
            .filter(|s| !s.is_empty());
        let gpu = device::create(filter.as_deref())?;
        *lock(&gpu.0.variants) = None;
        *lock(&gpu.0.subgroups) = None;
        Ok(gpu)
    }

    /// A device of its own without blocking: the adapter the WebGPU implementation
    /// prefers for high performance (natively: wgpu's choice among `WGPU_BACKEND`'s), its
    /// own limits and the features of [`WANTED_FEATURES`] it has. The web build's way to a
    /// device ([`Gpu::new`] blocks).
    pub async fn new_async() -> Result<Gpu> {
        device::create_async(false).await
    }

    /// [`Gpu::new_async`] with WebGPU's default limits and no optional feature: the
    /// least any WebGPU implementation offers (to measure what the defaults cost).
    pub async fn new_async_with_webgpu_defaults() -> Result<Gpu> {
        device::create_async(true).await
    }

    /// Like [`Gpu::new`] with an explicit adapter-name filter (None: first adapter).
    pub fn with_adapter_filter(filter: Option<&str>) -> Result<Gpu> {
        device::create(filter)
    }

    /// Embedded use: run on a host application's device and queue. Features and limits are
    /// read from the device. The host's uncaptured-error handler is left alone; allocation
    /// and pipeline errors are still caught with error scopes.
    pub fn from_device(device: wgpu::Device, queue: wgpu::Queue, info: wgpu::AdapterInfo) -> Gpu {
        Gpu::assemble(device, queue, info, false, None)
    }

    /// [`Gpu::from_device`] with a pipeline cache file in the folder `dir`, which the host
    /// chose: loaded now, written back when new pipelines were compiled (on
    /// [`Gpu::save_pipeline_cache`] and when the last handle drops). Needs a device created
    /// with `Features::PIPELINE_CACHE` (Vulkan adapters have it); [`GpuError::Unavailable`]
    /// says so otherwise.
    pub fn from_device_with_cache(
        device: wgpu::Device,
        queue: wgpu::Queue,
        info: wgpu::AdapterInfo,
        dir: &std::path::Path,
    ) -> Result<Gpu> {
        let cache = pipeline_cache::DiskCache::open_in(&device, &info, dir).map_err(|why| {
            Error::gpu_kind(
                GpuError::Unavailable,
                format!("pipeline cache in {}: {why}", dir.display()),
            )
        })?;
        Ok(Gpu::assemble(device, queue, info, false, Some(cache)))
    }

    pub(crate) fn assemble(
        device: wgpu::Device,
        queue: wgpu::Queue,
        info: wgpu::AdapterInfo,
        own_device: bool,
        host_cache: Option<pipeline_cache::DiskCache>,
    ) -> Gpu {
        let fault = Arc::new(Mutex::new(None::<(GpuError, String)>));
        if own_device {
            let f = fault.clone();
            device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
                let mut slot = f.lock().unwrap_or_else(|p| p.into_inner());
                slot.get_or_insert_with(|| (GpuError::of(&e), e.to_string()));
            }));
            let f = fault.clone();
            device.set_device_lost_callback(move |reason, msg| {
                if reason != wgpu::DeviceLostReason::Destroyed {
                    let mut slot = f.lock().unwrap_or_else(|p| p.into_inner());
                    slot.get_or_insert_with(|| {
                        (
                            GpuError::DeviceLost,
                            format!("device lost ({reason:?}): {msg}"),
                        )
                    });
                }
            });
        }
        let features = device.features();
        let limits = device.limits();
        let disk_cache = if own_device {
            pipeline_cache::DiskCache::open(&device, &info)
        } else {
            host_cache
        };
        Gpu(Arc::new(Shared {
            device,
            queue,
            info,
            features,
            limits,
            modules: Mutex::new(HashMap::new()),
            trusted: Mutex::new(Default::default()),
            variants: Mutex::new(Some(KernelVariants::Auto)),
            subgroups: Mutex::new(Some(true)),
            layouts: Mutex::new(HashMap::new()),
            pipelines: Mutex::new(HashMap::new()),
            compiled: Mutex::new((0, 0.0)),
            specs: Mutex::new(Vec::new()),
            disk_cache,
            recording: Mutex::new(Recording {
                encoder: None,
                pass: None,
                queued: 0,
                params_slots: Vec::new(),
                params_bytes: Vec::new(),
                last_submitted: None,
                timing: None,
                profile: None,
            }),
            pool: Arc::new(Mutex::new(Pool::default())),
            fault,
        }))
    }

    pub fn device(&self) -> &wgpu::Device {
        &self.0.device
    }
    /// The kernel variants conv3d and matmul pick from now on (Auto by default; a
    /// `Gpu::new` device follows `QEMESH_KERNELS` until this is called).
    pub fn set_kernel_variants(&self, variants: KernelVariants) {
        *lock(&self.0.variants) = Some(variants);
    }
    /// The variants set on this device; None where the environment decides
    /// (`Gpu::kernel_variants` in `crate::ops::policy` gives the answer).
    pub fn kernel_variants_setting(&self) -> Option<KernelVariants> {
        *lock(&self.0.variants)
    }
    /// Allow or forbid the kernels that share loads across a subgroup (allowed by default;
    /// a `Gpu::new` device follows `QEMESH_SUBGROUPS` until this is called).
    pub fn set_subgroup_kernels(&self, on: bool) {
        *lock(&self.0.subgroups) = Some(on);
    }
    /// The subgroup switch set on this device; None where the environment decides
    /// (`Gpu::subgroup_lanes` in `crate::ops::policy` gives the answer).
    pub fn subgroup_setting(&self) -> Option<bool> {
        *lock(&self.0.subgroups)
    }
    pub fn queue(&self) -> &wgpu::Queue {
        &self.0.queue
    }
    pub fn info(&self) -> &wgpu::AdapterInfo {
        &self.0.info
    }
    /// Features enabled on the device.
    pub fn features(&self) -> wgpu::Features {
        self.0.features
    }
    /// True when `feature` is enabled (e.g. `Features::SHADER_FLOAT32_ATOMIC`).
    pub fn has(&self, feature: wgpu::Features) -> bool {
        self.0.features.contains(feature)
    }
    pub fn limits(&self) -> &wgpu::Limits {
        &self.0.limits
    }
    /// Largest tensor in bytes: the storage-binding cap (128 MiB on lavapipe).
    pub fn max_tensor_bytes(&self) -> u64 {
        self.0
            .limits
            .max_storage_buffer_binding_size
            .min(self.0.limits.max_buffer_size)
    }
    /// Every compute pipeline compiled on this handle's device so far, in order (a
    /// pipeline compiled for two bind layouts appears twice).
    pub fn compiled_pipelines(&self) -> Vec<PipelineSpec> {
        lock(&self.0.specs).clone()
    }

    /// Pipelines compiled so far and the time they took, and the disk cache in use.
    pub fn pipeline_stats(&self) -> PipelineStats {
        let (pipelines, compile_seconds) = *lock(&self.0.compiled);
        PipelineStats {
            pipelines,
            compile_seconds,
            disk_cache: self.0.disk_cache.as_ref().map(|c| c.path().to_path_buf()),
            disk_cache_loaded_bytes: self.0.disk_cache.as_ref().map_or(0, |c| c.loaded_bytes),
        }
    }

    /// Write the pipeline cache file now if pipelines were compiled since it was read (it is
    /// also written when the last handle is dropped). Ok(false): nothing new, or no cache.
    pub fn save_pipeline_cache(&self) -> Result<bool> {
        match &self.0.disk_cache {
            Some(c) => c.save(),
            None => Ok(false),
        }
    }

    /// Buffer-pool counters.
    pub fn pool_stats(&self) -> PoolStats {
        lock(&self.0.pool).stats
    }

    /// Hand the pool's free buffers back to wgpu and return their bytes, so that a
    /// long-running host does not keep the peak memory of its largest batch. Buffers of
    /// live tensors (the weights) stay; the next work allocates afresh what it needs.
    /// Recorded work is submitted first; wgpu frees a buffer only once no submitted
    /// command uses it.
    pub fn release_cached(&self) -> Result<u64> {
        self.flush()?;
        Ok(lock(&self.0.pool).release_free())
    }

    /// Report (once) an uncaptured error or a device loss recorded by the callbacks.
    fn check_fault(&self) -> Result<()> {
        match lock(&self.0.fault).take() {
            Some((kind, msg)) => Err(Error::gpu_kind(kind, msg)),
            None => Ok(()),
        }
    }

    /// Compile `family` without wgpu's runtime bounds checks (15–30 % faster on lavapipe).
    /// Call before the family's first launch (modules are cached).
    ///
    /// # Safety
    /// Every entry point of the family must index only in bounds for every launch its
    /// launchers make (proven by its tests on odd sizes); out-of-bounds access is undefined
    /// behaviour on the device.
    pub unsafe fn trust_kernel_family(&self, family: &'static str) {
        lock(&self.0.trusted).insert(family);
    }

    /// A storage buffer of at least `bytes` bytes from the pool; `what` names the tensor in
    /// the error when it is larger than the binding cap.
    pub fn alloc(&self, bytes: u64, what: &str) -> Result<Storage> {
        let cap = self.max_tensor_bytes();
        if bytes > cap {
            return Err(Error::gpu_kind(
                GpuError::Limit,
                format!(
                "{what}: {bytes} bytes exceeds this adapter's storage-binding limit of {cap} bytes \
                 (maxStorageBufferBindingSize on {}); split it into smaller tensors",
                self.0.info.name
            ),
            ));
        }
        pool::take(
            &self.0.pool,
            &self.0.device,
            &self.0.fault,
            bytes.max(4),
            cap,
        )
    }

    /// Upload `data` into `storage` (from offset 0).
    pub fn write(&self, storage: &Storage, data: &[u8]) -> Result<()> {
        // queue.write_buffer is executed at the start of the next submit, i.e. before the
        // dispatches still waiting in the encoder. Those may still read this (recycled)
        // buffer's previous contents, so submit them first.
        self.flush()?;
        storage.mark_written();
        if !data.is_empty() {
            self.0.queue.write_buffer(storage.buffer(), 0, data);
        }
        Ok(())
    }

    /// Record one dispatch. It runs when the batch is submitted (every
    /// [`DISPATCHES_PER_SUBMIT`] launches, on readback, or on [`Gpu::flush`]).
    pub fn launch(&self, launch: &Launch<'_>) -> Result<()> {
        if launch.params.len() as u64 > PARAMS_SLOT_BYTES {
            return Err(Error::gpu(format!(
                "{}::{}: params are {} bytes, more than the {PARAMS_SLOT_BYTES}-byte slot",
                launch.kernel.family,
                launch.entry,
                launch.params.len()
            )));
        }
        let read_only: Vec<bool> = launch.args.iter().map(|a| a.read_only).collect();
        let pipeline = self.pipeline(launch, &read_only)?;
        // Values derived from what this dispatch may write are stale from here on.
        for arg in launch.args.iter().filter(|a| !a.read_only) {
            arg.storage.mark_written();
        }
        let (wx, wy, wz) = self.fold(launch)?;
        let mut rec = lock(&self.0.recording);
        let wall_profile = matches!(
            rec.profile.as_ref().map(|p| p.method),
            Some(ProfileMethod::WallClock)
        );
        if wall_profile {
            // Start from an idle queue, so the wait below times this dispatch alone.
            let own = self.submit_locked(&mut rec);
            self.wait_for(own)?;
        }
        let slot = rec.queued;
        if slot == rec.params_slots.len() {
            let buffer = self.0.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("params"),
                size: PARAMS_SLOT_BYTES,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            lock(&self.0.pool).count_fixed(PARAMS_SLOT_BYTES);
            rec.params_slots.push(buffer);
        }
        let start = slot * PARAMS_SLOT_BYTES as usize;
        rec.params_bytes
            .resize(start + PARAMS_SLOT_BYTES as usize, 0);
        rec.params_bytes[start..start + launch.params.len()].copy_from_slice(launch.params);
        let layout = &lock(&self.0.layouts)[&read_only].0.clone();
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: rec.params_slots[slot].as_entire_binding(),
        }];
        for (i, arg) in launch.args.iter().enumerate() {
            entries.push(wgpu::BindGroupEntry {
                binding: i as u32 + 1,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: arg.storage.buffer(),
                    offset: 0,
                    size: NonZeroU64::new(arg.storage.binding_bytes()),
                }),
            });
        }
        let bind_group = self.0.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(launch.entry),
            layout,
            entries: &entries,
        });
        if rec.encoder.is_none() {
            rec.encoder = Some(self.0.device.create_command_encoder(&Default::default()));
        }
        if rec.pass.is_none() {
            let rec = &mut *rec;
            let timestamp_writes = rec.timing.as_mut().and_then(|t| {
                let i = t.passes;
                t.passes += 1;
                (i < t.capacity).then(|| wgpu::ComputePassTimestampWrites {
                    query_set: &t.query_set,
                    beginning_of_pass_write_index: Some(2 * i),
                    end_of_pass_write_index: Some(2 * i + 1),
                })
            });
            let pass = rec
                .encoder
                .as_mut()
                .expect("encoder created above")
                .begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: None,
                    timestamp_writes,
                })
                .forget_lifetime();
            rec.pass = Some(pass);
        }
        let rec = &mut *rec;
        let pass = rec.pass.as_mut().expect("pass opened above");
        pass.set_pipeline(&pipeline);
        pass.set_bind_group(0, &bind_group, &[]);
        match rec.profile.as_mut() {
            None => pass.dispatch_workgroups(wx, wy, wz),
            Some(p) => {
                let key = p.key(launch.kernel.family, launch.entry);
                if wall_profile {
                    pass.dispatch_workgroups(wx, wy, wz);
                    rec.queued += 1;
                    let started = crate::time::Instant::now();
                    let own = self.submit_locked(rec);
                    self.wait_for(own)?;
                    let seconds = started.elapsed().as_secs_f64();
                    if let Some(p) = rec.profile.as_mut() {
                        p.add_wall(key, seconds);
                    }
                    return Ok(());
                }
                let (set, q) = p.next_queries(&self.0.device, key);
                pass.write_timestamp(set, q);
                pass.dispatch_workgroups(wx, wy, wz);
                pass.write_timestamp(set, q + 1);
            }
        }
        rec.queued += 1;
        if rec.queued >= DISPATCHES_PER_SUBMIT {
            self.submit_locked(rec);
        }
        Ok(())
    }

    fn fold(&self, launch: &Launch<'_>) -> Result<(u32, u32, u32)> {
        let max = self.0.limits.max_compute_workgroups_per_dimension.max(1);
        match launch.workgroups {
            Workgroups::Grid([x, y, z]) => {
                if x > max || y > max || z > max {
                    return Err(Error::gpu_kind(
                        GpuError::Limit,
                        format!(
                            "{}::{}: workgroup grid {x}x{y}x{z} exceeds {max} per dimension",
                            launch.kernel.family, launch.entry
                        ),
                    ));
                }
                Ok((x, y, z))
            }
            Workgroups::Linear(n) => {
                let n = n.max(1);
                let x = n.min(max);
                let rest = n.div_ceil(x);
                let y = rest.min(max);
                let z = rest.div_ceil(y);
                if z > max {
                    return Err(Error::gpu_kind(
                        GpuError::Limit,
                        format!(
                            "{}::{}: {n} workgroups is more than can be dispatched",
                            launch.kernel.family, launch.entry
                        ),
                    ));
                }
                Ok((x, y, z))
            }
        }
    }

    fn pipeline(&self, launch: &Launch<'_>, read_only: &[bool]) -> Result<wgpu::ComputePipeline> {
        let key = PipelineKey {
            family: launch.kernel.family,
            entry: launch.entry,
            constants: launch
                .constants
                .iter()
                .map(|(k, v)| (*k, v.to_bits()))
                .collect(),
            read_only: read_only.to_vec(),
        };
        if let Some(p) = lock(&self.0.pipelines).get(&key) {
            return Ok(p.clone());
        }
        let device = &self.0.device;
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = lock(&self.0.modules)
            .entry(launch.kernel.family)
            .or_insert_with(|| {
                let desc = wgpu::ShaderModuleDescriptor {
                    label: Some(launch.kernel.family),
                    source: wgpu::ShaderSource::Wgsl(launch.kernel.source.into()),
                };
                if lock(&self.0.trusted).contains(launch.kernel.family) {
                    // SAFETY: the caller of `trust_kernel_family` vouched for its indexing.
                    unsafe {
                        device.create_shader_module_trusted(
                            desc,
                            wgpu::ShaderRuntimeChecks::unchecked(),
                        )
                    }
                } else {
                    device.create_shader_module(desc)
                }
            })
            .clone();
        let pipeline_layout = {
            let mut layouts = lock(&self.0.layouts);
            layouts
                .entry(read_only.to_vec())
                .or_insert_with(|| make_layout(device, read_only))
                .1
                .clone()
        };
        let started = crate::time::Instant::now();
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(launch.entry),
            layout: Some(&pipeline_layout),
            module: &module,
            entry_point: Some(launch.entry),
            compilation_options: wgpu::PipelineCompilationOptions {
                constants: launch.constants,
                zero_initialize_workgroup_memory: false,
            },
            cache: self.0.disk_cache.as_ref().map(|c| &c.cache),
        });
        let what = format!("pipeline {}::{} failed", launch.kernel.family, launch.entry);
        if let Err(e) = scope::settle(scope.pop(), &self.0.fault, &what) {
            // Forget the module too: a broken source must not stay cached.
            lock(&self.0.modules).remove(launch.kernel.family);
            return Err(e);
        }
        {
            let mut c = lock(&self.0.compiled);
            c.0 += 1;
            c.1 += started.elapsed().as_secs_f64();
        }
        if let Some(c) = &self.0.disk_cache {
            c.mark_dirty();
        }
        lock(&self.0.pipelines).insert(key, pipeline.clone());
        lock(&self.0.specs).push(PipelineSpec {
            family: launch.kernel.family,
            source: launch.kernel.source,
            entry: launch.entry,
            constants: launch.constants.to_vec(),
        });
        Ok(pipeline)
    }

    /// Submit the open encoder (if any); returns this Gpu's latest submission, the one a
    /// wait for "everything recorded so far" waits on.
    fn submit_locked(&self, rec: &mut Recording) -> Option<wgpu::SubmissionIndex> {
        rec.pass = None; // ends the pass
        if let Some(encoder) = rec.encoder.take() {
            let used = rec.queued * PARAMS_SLOT_BYTES as usize;
            for (i, buf) in rec.params_slots.iter().enumerate().take(rec.queued) {
                let s = i * PARAMS_SLOT_BYTES as usize;
                self.0.queue.write_buffer(
                    buf,
                    0,
                    &rec.params_bytes[s..s + PARAMS_SLOT_BYTES as usize],
                );
            }
            debug_assert!(used <= rec.params_bytes.len());
            rec.last_submitted = Some(self.0.queue.submit([encoder.finish()]));
        }
        rec.queued = 0;
        rec.last_submitted.clone()
    }

    /// Submit a command buffer of this Gpu's own outside the recording (readbacks of
    /// queries), remembered as its latest submission.
    fn submit_own(&self, command: wgpu::CommandBuffer) -> wgpu::SubmissionIndex {
        let index = self.0.queue.submit([command]);
        lock(&self.0.recording).last_submitted = Some(index.clone());
        index
    }

    /// Submit everything recorded so far (does not wait for it).
    pub fn flush(&self) -> Result<()> {
        let mut rec = lock(&self.0.recording);
        self.submit_locked(&mut rec);
        drop(rec);
        self.check_fault()
    }

    /// Wait until the GPU has finished the work this Gpu submitted. On a host's device this
    /// waits for qemesh's own submissions (and, the queue being in order, the host's that
    /// came before them), never for what the host submits meanwhile.
    pub fn sync(&self) -> Result<()> {
        let own = {
            let mut rec = lock(&self.0.recording);
            self.submit_locked(&mut rec)
        };
        self.check_fault()?;
        self.wait_for(own)?;
        self.check_fault()
    }

    /// Block until submission `index` has finished (`None`: nothing was submitted yet).
    /// On wasm32 a wait that is needed is an error (nothing may block there; the async
    /// calls of `readback.rs` are the way).
    fn wait_for(&self, index: Option<wgpu::SubmissionIndex>) -> Result<()> {
        let Some(index) = index else {
            return Ok(());
        };
        if cfg!(target_arch = "wasm32") {
            return Err(Error::gpu(
                "a blocking GPU wait (Gpu::read, Gpu::sync, a profile) is not possible on \
                 wasm32: use the async calls (Gpu::read_async, Gpu::sync_async, qemesh::web)",
            ));
        }
        self.0
            .device
            .poll(wgpu::PollType::Wait {
                submission_index: Some(index),
                timeout: None,
            })
            .map(|_| ())
            .map_err(|e| Error::gpu(format!("waiting for the GPU: {e}")))
    }

    /// How [`Gpu::profile`] measures on this device: timestamps inside passes where the
    /// device has `TIMESTAMP_QUERY` and `TIMESTAMP_QUERY_INSIDE_PASSES`, else wall clock.
    pub fn profile_method(&self) -> ProfileMethod {
        let needed =
            wgpu::Features::TIMESTAMP_QUERY.union(wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES);
        if self.has(needed) {
            ProfileMethod::Timestamps
        } else {
            ProfileMethod::WallClock
        }
    }

    /// Run `work` and attribute the GPU time of every dispatch recorded meanwhile (by any
    /// thread using this `Gpu`) to its `(family, entry)`, by [`Gpu::profile_method`].
    /// Waits for the work to finish. The sum is dispatch time only: pass starts, barriers
    /// between passes, uploads and readbacks are not in it. Profiles do not nest.
    pub fn profile<T>(&self, work: impl FnOnce() -> Result<T>) -> Result<(T, Profile)> {
        self.profile_with(self.profile_method(), work)
    }

    /// [`Gpu::profile`] with an explicit method (`Timestamps` needs the two timestamp
    /// features; `WallClock` works everywhere and adds a submit + wait per dispatch).
    pub fn profile_with<T>(
        &self,
        method: ProfileMethod,
        work: impl FnOnce() -> Result<T>,
    ) -> Result<(T, Profile)> {
        if method == ProfileMethod::Timestamps && self.profile_method() != method {
            return Err(Error::gpu(format!(
                "profiling with timestamps needs TIMESTAMP_QUERY and \
                 TIMESTAMP_QUERY_INSIDE_PASSES, which {} lacks; use ProfileMethod::WallClock",
                self.0.info.name
            )));
        }
        self.flush()?;
        {
            let mut rec = lock(&self.0.recording);
            if rec.profile.is_some() {
                return Err(Error::gpu("Gpu::profile: a profile is already running"));
            }
            rec.profile = Some(ProfileState::new(method));
        }
        let result = work();
        let flushed = self.flush();
        let state = lock(&self.0.recording)
            .profile
            .take()
            .expect("set above; only this call clears it");
        let value = result?;
        flushed?;
        let profile = self.resolve_profile(state)?;
        Ok((value, profile))
    }

    /// Read back a finished profile's timestamps and build its table.
    fn resolve_profile(&self, state: ProfileState) -> Result<Profile> {
        if state.method == ProfileMethod::WallClock || state.order.is_empty() {
            self.sync()?;
            return Ok(state.finish(&[], 0.0));
        }
        let queries = 2 * state.order.len() as u64;
        let per_set = profile::QUERIES_PER_SET as u64;
        let bytes = state.sets.len() as u64 * per_set * 8;
        let resolve = self.0.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("profile resolve"),
            size: bytes,
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let staging = self.0.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("profile staging"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut encoder = self.0.device.create_command_encoder(&Default::default());
        for (i, set) in state.sets.iter().enumerate() {
            let first = i as u64 * per_set;
            let used = (queries - first).min(per_set) as u32;
            encoder.resolve_query_set(set, 0..used, &resolve, first * 8);
        }
        encoder.copy_buffer_to_buffer(&resolve, 0, &staging, 0, bytes);
        let index = self.submit_own(encoder.finish());
        self.map_for_reading(&staging, 0..bytes, "profile timestamp", index)?;
        let stamps: Vec<u64> = {
            let view = staging
                .get_mapped_range(..)
                .map_err(|e| Error::gpu(format!("reading the profile timestamps: {e}")))?;
            bytemuck::cast_slice::<u8, u64>(&view)[..queries as usize].to_vec()
        };
        staging.unmap();
        let period = self.0.queue.get_timestamp_period() as f64;
        Ok(state.finish(&stamps, period))
    }

    /// GPU seconds spent in the compute passes that `work` records, from timestamps
    /// written at the start and end of each pass (gaps between passes are not counted).
    /// `Ok(None)` when the device lacks `TIMESTAMP_QUERY` or `work` records more than 512
    /// passes (a pass ends at every 64 dispatches and at each readback); time it on the
    /// wall clock then. For benches: `work` runs to completion (this waits for the GPU).
    pub fn gpu_seconds(&self, work: impl FnOnce() -> Result<()>) -> Result<Option<f64>> {
        if !self.has(wgpu::Features::TIMESTAMP_QUERY) {
            work()?;
            self.sync()?;
            return Ok(None);
        }
        self.flush()?;
        let query_set = self.0.device.create_query_set(&wgpu::QuerySetDescriptor {
            label: Some("gpu_seconds"),
            ty: wgpu::QueryType::Timestamp,
            count: 2 * TIMED_PASSES,
        });
        lock(&self.0.recording).timing = Some(PassTiming {
            query_set,
            passes: 0,
            capacity: TIMED_PASSES,
        });
        let result = work();
        let flushed = self.flush();
        let timing = lock(&self.0.recording)
            .timing
            .take()
            .expect("set above; only this call clears it");
        result?;
        flushed?;
        let passes = timing.passes;
        if passes == 0 || passes > timing.capacity {
            self.sync()?;
            return Ok(None);
        }
        let bytes = 16 * passes as u64;
        let resolve = self.0.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("gpu_seconds resolve"),
            size: bytes,
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let staging = self.0.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("gpu_seconds staging"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut encoder = self.0.device.create_command_encoder(&Default::default());
        encoder.resolve_query_set(&timing.query_set, 0..2 * passes, &resolve, 0);
        encoder.copy_buffer_to_buffer(&resolve, 0, &staging, 0, bytes);
        let index = self.submit_own(encoder.finish());
        self.map_for_reading(&staging, 0..bytes, "timestamp", index)?;
        let ticks: u64 = {
            let view = staging
                .get_mapped_range(..)
                .map_err(|e| Error::gpu(format!("reading the timestamp buffer: {e}")))?;
            let stamps: &[u64] = bytemuck::cast_slice(&view);
            stamps
                .chunks_exact(2)
                .map(|p| p[1].saturating_sub(p[0]))
                .sum()
        };
        staging.unmap();
        let seconds = ticks as f64 * self.0.queue.get_timestamp_period() as f64 * 1e-9;
        Ok((seconds > 0.0).then_some(seconds))
    }

    /// Map `range` of a staging buffer filled by submission `filled_by` for reading and
    /// wait for it; `what` names the buffer in errors. A device fault seen while waiting is
    /// reported first.
    fn map_for_reading(
        &self,
        buffer: &wgpu::Buffer,
        range: std::ops::Range<u64>,
        what: &str,
        filled_by: wgpu::SubmissionIndex,
    ) -> Result<()> {
        let (tx, rx) = std::sync::mpsc::channel();
        buffer.map_async(wgpu::MapMode::Read, range, move |r| {
            let _ = tx.send(r);
        });
        self.wait_for(Some(filled_by))?;
        self.check_fault()?;
        rx.recv()
            .map_err(|_| Error::gpu(format!("{what} callback never ran")))?
            .map_err(|e| Error::gpu(format!("mapping the {what} buffer: {e}")))
    }

    /// Copy the first `bytes` bytes of `storage` back to the CPU (flushes and waits).
    /// Blocks; on wasm32, where nothing may block, it is an error: use
    /// [`Gpu::read_async`] there.
    pub fn read(&self, storage: &Storage, bytes: u64) -> Result<Vec<u8>> {
        let (staging, padded, copied_by) = self.copy_to_staging(storage, bytes)?;
        self.map_for_reading(staging.buffer(), 0..padded, "readback", copied_by)?;
        self.copy_out(&staging, padded, bytes)
    }

    /// Record a copy of `storage`'s first `bytes` bytes into a staging buffer after the
    /// recorded work and submit it all: the staging buffer, the padded size copied and the
    /// submission.
    fn copy_to_staging(
        &self,
        storage: &Storage,
        bytes: u64,
    ) -> Result<(Storage, u64, wgpu::SubmissionIndex)> {
        let padded = bytes.max(4).next_multiple_of(4);
        let staging = pool::take_staging(&self.0.pool, &self.0.device, &self.0.fault, padded)?;
        let copied_by = {
            let mut rec = lock(&self.0.recording);
            rec.pass = None;
            let mut encoder = rec
                .encoder
                .take()
                .unwrap_or_else(|| self.0.device.create_command_encoder(&Default::default()));
            encoder.copy_buffer_to_buffer(storage.buffer(), 0, staging.buffer(), 0, padded);
            rec.encoder = Some(encoder);
            self.submit_locked(&mut rec)
                .expect("an encoder with the copy was just submitted")
        };
        Ok((staging, padded, copied_by))
    }

    /// The first `bytes` bytes of a mapped staging buffer of `padded` bytes; unmaps it.
    fn copy_out(&self, staging: &Storage, padded: u64, bytes: u64) -> Result<Vec<u8>> {
        let out = {
            let view = staging
                .buffer()
                .get_mapped_range(0..padded)
                .map_err(|e| Error::gpu(format!("reading the readback buffer: {e}")))?;
            view[..bytes as usize].to_vec()
        };
        staging.buffer().unmap();
        Ok(out)
    }
}

fn make_layout(
    device: &wgpu::Device,
    read_only: &[bool],
) -> (wgpu::BindGroupLayout, wgpu::PipelineLayout) {
    let mut entries = vec![wgpu::BindGroupLayoutEntry {
        binding: 0,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Uniform,
            has_dynamic_offset: false,
            min_binding_size: None,
        },
        count: None,
    }];
    for (i, &ro) in read_only.iter().enumerate() {
        entries.push(wgpu::BindGroupLayoutEntry {
            binding: i as u32 + 1,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Storage { read_only: ro },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        });
    }
    let bgl = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: None,
        entries: &entries,
    });
    let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: None,
        bind_group_layouts: &[Some(&bgl)],
        immediate_size: 0,
    });
    (bgl, pl)
}

/// Lock a mutex, ignoring poisoning (a panicking test thread must not wedge the others).
pub(crate) fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}
