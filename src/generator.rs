//! Embedding qemesh in a graphics application: load a generation bundle on the host's own
//! wgpu [`Device`](wgpu::Device) and [`Queue`](wgpu::Queue), generate a watertight mesh
//! from a seed, and draw it from vertex and index buffers made on that device.
//!
//! ```no_run
//! # fn demo(device: &wgpu::Device, queue: &wgpu::Queue) -> qemesh::Result<()> {
//! use qemesh::{GenerateOptions, Generator, Weights};
//!
//! // the weights built into the library, or a bundle file: `Generator::load(device, queue, "x.safetensors")`
//! let generator = Generator::load(device, queue, Weights::Default)?;
//! println!("categories: {:?}", generator.categories());
//! let options = GenerateOptions::default().with_category(&generator.categories()[0]);
//! let mesh = generator.generate(7, &options)?;
//! assert!(mesh.valid);
//! let buffers = generator.upload(&mesh)?;
//! // in a render pass: pipeline with `MeshBuffers::vertex_layout()`, then
//! // pass.set_vertex_buffer(0, buffers.vertex.slice(..));
//! // pass.set_index_buffer(buffers.index.slice(..), qemesh::MeshBuffers::INDEX_FORMAT);
//! // pass.draw_indexed(0..buffers.index_count, 0, 0..1);
//! let freed = generator.release_memory()?; // between generations: hand pooled buffers back
//! # let _ = (buffers, freed); Ok(()) }
//! ```
//!
//! What a generation does: noise from the seed → the diffusion sampler → the VAE's
//! decoders → PoNQ points → the Delaunay min-cut extraction → a float32 mesh whose exact
//! check (closed, manifold, free of self-intersections, outward) is reported with it.
//! The same seed, options, weights and adapter give the same mesh; it is sample 0 of
//! `qemesh sample --seed SEED`.
//!
//! The generator records its compute work on the host's queue, in its own submissions;
//! it installs no uncaptured-error handler on a host device (allocation and pipeline
//! errors are caught with error scopes and returned as [`Error::Gpu`]). Every failure is
//! an [`Error`], never a panic.
//!
//! [`Generator::complete`] and [`Generator::edit`] run the same pipeline from a mesh: it
//! is encoded by the bundle's encoder, the latent cells a [`Keep`] rule selects are held to
//! that encoding while the sampler generates the rest (RePaint), and each result is the
//! same checked [`Mesh`] as a generated one (`qemesh complete` / `qemesh edit`).
//!
//! `examples/headless_render/` is a complete program: its own device, the generator on
//! it, and its own render pipeline drawing the buffers into a PNG.
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};

use crate::gpu::Gpu;
use crate::model::bundle::Bundle;
use crate::model::completion::{self, CompletionOptions};
pub use crate::model::completion::{Frame, Keep};
pub use crate::model::diffusion::{Guidance, Sampler, Spacing};
use crate::model::generate::{self, GeneratedShape};
// The pipeline's options are the API's: one type, so a field added there reaches both.
pub use crate::model::generate::{GenerateOptions, Progress, Stage};
pub use crate::model::inpaint::{FrameBox, Resample};
pub use crate::ponq::extract::ExtractOptions;
use crate::{Error, Result};

/// The shipped generation bundle (class-conditional over the procedural categories; see
/// weights/README.md), built into the library so an installed binary needs no files
/// (cargo feature `default-weights`, on by default).
#[cfg(feature = "default-weights")]
static DEFAULT_BUNDLE: &[u8] = include_bytes!("../weights/default.safetensors");

/// How the built-in bundle is named in errors and reports.
pub const DEFAULT_BUNDLE_NAME: &str = "weights/default.safetensors (built in)";

/// The bytes of the shipped bundle (a safetensors file; what [`Weights::Default`] loads).
#[cfg(feature = "default-weights")]
pub fn default_bundle_bytes() -> &'static [u8] {
    DEFAULT_BUNDLE
}

/// Which generation bundle to load. A path converts into it: `Generator::load(d, q, "x")`.
#[derive(Clone, Copy, Debug)]
#[non_exhaustive]
pub enum Weights<'a> {
    /// The bundle built into the library (`default_bundle_bytes`; a build without the
    /// cargo feature `default-weights` has none and says so).
    Default,
    /// A bundle file made by `qemesh bundle`.
    Path(&'a Path),
    /// The bytes of a bundle file held in memory.
    Bytes {
        /// What stands for the bytes in errors and reports.
        name: &'a str,
        /// The safetensors file's bytes.
        bytes: &'a [u8],
    },
}

impl<'a, P: AsRef<Path> + ?Sized> From<&'a P> for Weights<'a> {
    fn from(path: &'a P) -> Self {
        Weights::Path(path.as_ref())
    }
}

/// A generated mesh, ready to draw: float32 positions in the [-1, 1] frame (y up),
/// unit area-weighted vertex normals, and triangles wound counter-clockwise seen from
/// outside (so back-face culling of clockwise faces works). (The engine's own mesh, in
/// float64, is [`crate::geometry::Mesh`].)
#[derive(Clone, Debug, PartialEq)]
#[non_exhaustive]
pub struct Mesh {
    /// Vertex positions, float32, in [-1, 1].
    pub positions: Vec<[f32; 3]>,
    /// Per vertex, unit length: the normalized sum of the incident faces' normals
    /// weighted by their areas.
    pub normals: Vec<[f32; 3]>,
    /// Three per triangle, each `< positions.len()`.
    pub indices: Vec<u32>,
    /// The seed it was generated with.
    pub seed: u64,
    /// The category it was generated with (`None`: unconditional).
    pub category: Option<String>,
    /// Every edge shared by exactly two faces in opposite directions.
    pub closed: bool,
    /// Edge- and vertex-manifold.
    pub manifold: bool,
    /// Two faces cross (an exact test); false for every valid solid.
    pub self_intersecting: bool,
    /// Closed, manifold, free of self-intersections and degenerate faces, outward: a
    /// valid solid, checked exactly on these float32 coordinates.
    pub valid: bool,
}

impl Mesh {
    /// Vertices.
    pub fn vertex_count(&self) -> usize {
        self.positions.len()
    }
    /// Triangles.
    pub fn triangle_count(&self) -> usize {
        self.indices.len() / 3
    }
    /// Positions and normals interleaved, the layout of [`MeshBuffers::vertex`].
    pub fn vertices(&self) -> Vec<Vertex> {
        self.positions
            .iter()
            .zip(&self.normals)
            .map(|(&position, &normal)| Vertex { position, normal })
            .collect()
    }
}

/// One vertex of [`MeshBuffers::vertex`]: 24 bytes.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Vertex {
    /// Shader location 0.
    pub position: [f32; 3],
    /// Shader location 1, unit length.
    pub normal: [f32; 3],
}

/// A mesh's buffers on the generator's device, for a render pass: bind `vertex` with
/// [`MeshBuffers::vertex_layout`] (position at shader location 0, normal at location 1,
/// both `vec3<f32>`), `index` with [`MeshBuffers::INDEX_FORMAT`], and draw
/// `0..index_count`. Both also allow COPY_SRC and COPY_DST.
#[derive(Debug)]
#[non_exhaustive]
pub struct MeshBuffers {
    /// [`Vertex`] after vertex.
    pub vertex: wgpu::Buffer,
    /// Three `u32` per triangle.
    pub index: wgpu::Buffer,
    /// Vertices in `vertex`.
    pub vertex_count: u32,
    /// Indices in `index` (three per triangle): the count to draw.
    pub index_count: u32,
}

impl MeshBuffers {
    /// The format of [`MeshBuffers::index`].
    pub const INDEX_FORMAT: wgpu::IndexFormat = wgpu::IndexFormat::Uint32;
    /// Location 0: position, location 1: normal.
    pub const ATTRIBUTES: [wgpu::VertexAttribute; 2] =
        wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3];

    /// The vertex buffer's layout, for `wgpu::VertexState::buffers`.
    pub fn vertex_layout() -> wgpu::VertexBufferLayout<'static> {
        wgpu::VertexBufferLayout {
            array_stride: std::mem::size_of::<Vertex>() as u64,
            step_mode: wgpu::VertexStepMode::Vertex,
            attributes: &Self::ATTRIBUTES,
        }
    }
}

/// How [`Generator::load_with`] sets up on a host's device.
#[derive(Clone, Debug, Default)]
#[non_exhaustive]
pub struct LoadOptions {
    /// A folder for a pipeline cache file (the host's choice; `None`: no cache, qemesh
    /// writes no files on a host's behalf). It needs a device created with
    /// `wgpu::Features::PIPELINE_CACHE`; drivers that keep compiled pipelines in it
    /// (NVIDIA's, RADV) then skip their compile in the next process.
    pub pipeline_cache: Option<PathBuf>,
}

impl LoadOptions {
    /// Keep a pipeline cache file in `dir`.
    pub fn with_pipeline_cache(mut self, dir: impl Into<PathBuf>) -> Self {
        self.pipeline_cache = Some(dir.into());
        self
    }
}

/// A loaded generation bundle on a device. Cheap to clone (clones share the weights);
/// `Send + Sync`: one generator may serve several threads, and their generations run one
/// at a time, in the order they were started.
///
/// Without a device of your own, [`Generator::new`] makes one:
///
/// ```no_run
/// use qemesh::{GenerateOptions, Generator, Sampler, Spacing, Weights};
///
/// let generator = Generator::new(Weights::Default)?;
/// let options = GenerateOptions::default()
///     .with_category("chair")
///     .with_sampler(Sampler::Ddim { steps: 25, eta: 0.0, spacing: Spacing::Leading });
/// for (i, mesh) in generator.generate_many(1, 4, &options)?.into_iter().enumerate() {
///     match mesh {
///         Ok(m) => println!("sample {i}: {} triangles, valid {}", m.triangle_count(), m.valid),
///         Err(qemesh::Error::NoSurface { reason, .. }) => println!("sample {i}: {reason}"),
///         Err(e) => return Err(e),
///     }
/// }
/// # Ok::<(), qemesh::Error>(())
/// ```
#[derive(Clone)]
pub struct Generator {
    inner: Arc<Inner>,
}

struct Inner {
    gpu: Gpu,
    bundle: Bundle,
    // Held by the generation that runs; the others wait for it (Stage::Queued).
    turn: Mutex<()>,
}

impl std::fmt::Debug for Generator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Generator")
            .field("weights", &self.inner.bundle.path)
            .field("categories", &self.inner.bundle.labels)
            .field("gpu", &self.inner.gpu)
            .finish()
    }
}

impl Generator {
    /// Load `weights` on the host application's device and queue (wgpu handles are
    /// shared, not copied). The device's own features and limits are used: the WebGPU
    /// defaults are enough; the adapter's limits allow larger batches, and the optional
    /// features of [`crate::gpu::WANTED_FEATURES`] select faster kernels where present.
    pub fn load<'a>(
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        weights: impl Into<Weights<'a>>,
    ) -> Result<Generator> {
        Generator::load_with(device, queue, weights, &LoadOptions::default())
    }

    /// [`Generator::load`] with options (a pipeline cache file in a folder of the host's).
    pub fn load_with<'a>(
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        weights: impl Into<Weights<'a>>,
        options: &LoadOptions,
    ) -> Result<Generator> {
        let (device, queue, info) = (device.clone(), queue.clone(), device.adapter_info());
        let gpu = match &options.pipeline_cache {
            None => Gpu::from_device(device, queue, info),
            Some(dir) => Gpu::from_device_with_cache(device, queue, info, dir)?,
        };
        Generator::on_gpu(gpu, weights.into())
    }

    /// Load `weights` on a device of its own: the first adapter, preferring a real GPU
    /// (the environment variable `QEMESH_ADAPTER` picks one by name, `WGPU_BACKEND` the
    /// backends). An error says how to install a Vulkan driver where none is found.
    pub fn new<'a>(weights: impl Into<Weights<'a>>) -> Result<Generator> {
        Generator::on_gpu(Gpu::new()?, weights.into())
    }

    /// Load `weights` on an existing [`Gpu`] handle (the crate's own runtime).
    pub fn on_gpu(gpu: Gpu, weights: Weights<'_>) -> Result<Generator> {
        let bundle = match weights {
            Weights::Default => default_bundle(&gpu)?,
            Weights::Path(path) => Bundle::load(&gpu, path)?,
            Weights::Bytes { name, bytes } => Bundle::from_bytes(&gpu, name, bytes)?,
        };
        Ok(Generator {
            inner: Arc::new(Inner {
                gpu,
                bundle,
                turn: Mutex::new(()),
            }),
        })
    }

    /// The categories a conditional bundle knows (empty for an unconditional one).
    pub fn categories(&self) -> &[String] {
        &self.inner.bundle.labels
    }

    /// The runtime it runs on (the host's device and queue for [`Generator::load`]): its
    /// pipeline and memory statistics.
    pub fn gpu(&self) -> &Gpu {
        &self.inner.gpu
    }

    /// Where the weights came from (a file, or a name for in-memory bytes).
    pub fn weights_name(&self) -> &Path {
        &self.inner.bundle.path
    }

    /// Start generating one mesh from `seed` on a worker thread and return at once: the
    /// [`GenerationJob`] reports its progress, can be cancelled, and hands the mesh over
    /// when it is done. The GPU work goes on the generator's queue in submissions of its
    /// own and waits only for them, so a host's frames keep being drawn meanwhile.
    ///
    /// ```no_run
    /// # fn frame_loop(generator: &qemesh::Generator) -> qemesh::Result<()> {
    /// let mut job = generator.spawn(7, &qemesh::GenerateOptions::default());
    /// loop {
    ///     // ... draw a frame ...
    ///     println!("{:.0} %", 100.0 * job.progress().fraction());
    ///     if let Some(mesh) = job.try_take() {
    ///         let mesh = mesh?; // or Err(Error::Cancelled) after job.cancel()
    ///         break;
    ///     }
    /// }
    /// # Ok(()) }
    /// ```
    pub fn spawn(&self, seed: u64, options: &GenerateOptions) -> GenerationJob<Mesh> {
        // one sample: one batch of one, nothing to extract beside it
        let opts = run_options(seed, options, 1, false);
        self.start(opts, vec![0], |mut shapes| {
            let shape = shapes
                .pop()
                .ok_or_else(|| Error::gpu("the generator returned no sample"))?;
            to_mesh(shape)
        })
    }

    /// Start generating `count` meshes (see [`Generator::generate_many`]) on a worker
    /// thread; the job's [`Progress`] counts them.
    pub fn spawn_many(
        &self,
        seed: u64,
        count: usize,
        options: &GenerateOptions,
    ) -> GenerationJob<Vec<Result<Mesh>>> {
        let opts = run_options(seed, options, options.batch, options.overlap);
        let ids: Vec<u64> = (0..count as u64).collect();
        self.start(opts, ids, |shapes| {
            Ok(shapes.into_iter().map(to_mesh).collect())
        })
    }

    /// Generate one mesh from `seed`, blocking until it is done ([`Generator::spawn`] and
    /// wait). [`Error::NoSurface`] when the model produced no surface for this seed (try
    /// another one); a mesh that is not a valid solid is returned with its flags (`valid`
    /// false).
    pub fn generate(&self, seed: u64, options: &GenerateOptions) -> Result<Mesh> {
        self.spawn(seed, options).wait()
    }

    /// Generate `count` meshes: samples `0..count` of `seed` (sample 0 is
    /// [`Generator::generate`]'s), denoised `options.batch` at a time while the previous
    /// batch is extracted on a second thread. The outer error is one that stops the run
    /// (a GPU error, an unknown category); the inner ones are per sample
    /// ([`Error::NoSurface`]). Blocks; [`Generator::spawn_many`] does not.
    pub fn generate_many(
        &self,
        seed: u64,
        count: usize,
        options: &GenerateOptions,
    ) -> Result<Vec<Result<Mesh>>> {
        self.spawn_many(seed, count, options).wait()
    }

    /// Compile every GPU pipeline that [`Generator::generate`] and
    /// [`Generator::generate_many`] with `options` need (batch sizes 1 and
    /// `options.batch`), so that the first generation a user asks for is not the slow one:
    /// it runs a two-step sampler and the decoders, and keeps the compiled pipelines.
    /// Blocks; call it on a worker thread, or at load time.
    pub fn warm_up(&self, options: &GenerateOptions) -> Result<()> {
        let _turn = crate::gpu::lock(&self.inner.turn);
        generate::warm_up(&self.inner.bundle, options, &[1, options.batch])
    }

    /// Make vertex and index buffers of `mesh` on the generator's device (the host's, for
    /// [`Generator::load`]) and queue their contents for upload.
    pub fn upload(&self, mesh: &Mesh) -> Result<MeshBuffers> {
        upload(self.inner.gpu.device(), self.inner.gpu.queue(), mesh)
    }

    /// Hand the buffers the generator keeps for reuse back to wgpu and return their bytes:
    /// its memory goes down to the weights until the next generation allocates its
    /// working buffers again (and repacks the conv weights again, once). Call it when
    /// generation is over for a while.
    pub fn release_memory(&self) -> Result<u64> {
        let _turn = crate::gpu::lock(&self.inner.turn);
        for store in [&self.inner.bundle.vae.store, &self.inner.bundle.unet.store] {
            for var in store.vars() {
                var.tensor().storage().clear_derived();
            }
        }
        self.inner.gpu.release_cached()
    }

    /// Bytes of free buffers kept for the next generation (0 after
    /// [`Generator::release_memory`]).
    pub fn cached_bytes(&self) -> u64 {
        self.inner.gpu.pool_stats().bytes_cached
    }

    /// Bytes of buffers in use: the weights, the repacked copies of the conv weights that a
    /// generation keeps for the next one (until [`Generator::release_memory`]), and a
    /// generation's tensors while it runs.
    pub fn bytes_in_use(&self) -> u64 {
        self.inner.gpu.pool_stats().bytes_in_use
    }

    /// Run the generation of `ids` on a worker thread and turn its shapes into `T`.
    fn start<T: Send + 'static>(
        &self,
        opts: GenerateOptions,
        ids: Vec<u64>,
        finish: impl FnOnce(Vec<GeneratedShape>) -> Result<T> + Send + 'static,
    ) -> GenerationJob<T> {
        // a sampler the schedule refuses fails in the job, which reports that error
        let steps = self.inner.bundle.sampler_steps(&opts.sampler).unwrap_or(0);
        let total = ids.len();
        self.start_work(
            total,
            steps,
            move |b, p| generate::generate(b, &ids, &opts, p),
            finish,
        )
    }

    /// Start completing `mesh` on a worker thread: `options.count` completions that keep
    /// the latent cells `keep` selects and generate the rest (see `qemesh complete`). The
    /// mesh is put in the training frame by `options.frame`; the results are in that frame
    /// (like [`Generator::generate`]'s), each checked. Needs a bundle with the encoder.
    pub fn spawn_complete(
        &self,
        mesh: &crate::geometry::Mesh,
        keep: Keep,
        options: &CompleteOptions,
    ) -> GenerationJob<Vec<Result<Mesh>>> {
        let opts = completion_options(options);
        let steps = completion::completion_steps(&self.inner.bundle, &opts).unwrap_or(0);
        let (mesh, frame, count) = (mesh.clone(), options.frame, options.count);
        let ids: Vec<u64> = (0..count as u64).collect();
        self.start_work(
            count,
            steps,
            move |b, p| {
                b.require_encoder("completion")?;
                if count == 0 {
                    return Err(Error::input("a completion needs a count of at least 1"));
                }
                mesh.validate()?;
                let mut m = mesh;
                frame.normalization(&m)?.apply_mesh(&mut m);
                let mask = keep.mask(&m, b.unet.latent_n, opts.generate.seed)?;
                let known = completion::encode_mesh(b, &m)?;
                completion::complete(b, &known, &mask, &ids, &opts, p)
            },
            |shapes| Ok(shapes.into_iter().map(to_mesh).collect()),
        )
    }

    /// [`Generator::spawn_complete`] and wait.
    pub fn complete(
        &self,
        mesh: &crate::geometry::Mesh,
        keep: Keep,
        options: &CompleteOptions,
    ) -> Result<Vec<Result<Mesh>>> {
        self.spawn_complete(mesh, keep, options).wait()
    }

    /// Start regenerating `region` (training frame) of `mesh`: every latent cell that does
    /// not overlap it is kept, `options.count` variants of the region are generated.
    pub fn spawn_edit(
        &self,
        mesh: &crate::geometry::Mesh,
        region: FrameBox,
        options: &CompleteOptions,
    ) -> GenerationJob<Vec<Result<Mesh>>> {
        self.spawn_complete(mesh, Keep::AllBut(region), options)
    }

    /// [`Generator::spawn_edit`] and wait.
    pub fn edit(
        &self,
        mesh: &crate::geometry::Mesh,
        region: FrameBox,
        options: &CompleteOptions,
    ) -> Result<Vec<Result<Mesh>>> {
        self.spawn_edit(mesh, region, options).wait()
    }

    /// Run `work` on a worker thread (in its turn, with progress and cancel) and turn its
    /// shapes into `T`.
    fn start_work<T: Send + 'static>(
        &self,
        total: usize,
        steps: usize,
        work: impl FnOnce(&Bundle, generate::OnProgress) -> Result<Vec<GeneratedShape>> + Send + 'static,
        finish: impl FnOnce(Vec<GeneratedShape>) -> Result<T> + Send + 'static,
    ) -> GenerationJob<T> {
        let shared = Arc::new(JobShared {
            progress: Mutex::new(Progress::queued(total, steps)),
            cancelled: AtomicBool::new(false),
            result: Mutex::new(None),
            finished: Condvar::new(),
        });
        let inner = self.inner.clone();
        let job = shared.clone();
        let run = move || -> Result<T> {
            let _turn = crate::gpu::lock(&inner.turn);
            let mut on_progress = |p: Progress| {
                *crate::gpu::lock(&job.progress) = p;
                match job.cancelled.load(Ordering::Relaxed) {
                    true => Err(Error::Cancelled),
                    false => Ok(()),
                }
            };
            // a job cancelled while it queued does not start
            on_progress(Progress::queued(total, steps))?;
            let shapes = work(&inner.bundle, &mut on_progress);
            // what a stopped run recorded goes to the GPU now, so the buffers it used are
            // free for the next one
            let flushed = inner.gpu.flush();
            let out = finish(shapes?)?;
            flushed?;
            Ok(out)
        };
        let body = shared.clone();
        let spawned = std::thread::Builder::new()
            .name("qemesh-generate".into())
            .spawn(move || {
                let out = std::panic::catch_unwind(std::panic::AssertUnwindSafe(run))
                    .unwrap_or_else(|_| {
                        Err(Error::gpu(
                            "the generation thread panicked (a bug in qemesh; please report it)",
                        ))
                    });
                *crate::gpu::lock(&body.result) = Some(out);
                body.finished.notify_all();
            });
        if let Err(e) = spawned {
            *crate::gpu::lock(&shared.result) = Some(Err(Error::gpu(format!(
                "starting the generation thread: {e}"
            ))));
        }
        GenerationJob {
            shared,
            taken: false,
        }
    }
}

/// The bundle built into the library (feature `default-weights`).
#[cfg(feature = "default-weights")]
fn default_bundle(gpu: &Gpu) -> Result<Bundle> {
    Bundle::from_bytes(gpu, DEFAULT_BUNDLE_NAME, DEFAULT_BUNDLE)
}

#[cfg(not(feature = "default-weights"))]
fn default_bundle(_gpu: &Gpu) -> Result<Bundle> {
    Err(Error::config(
        "Weights::Default: this build of qemesh has no built-in weights (it was built without \
         the cargo feature `default-weights`); load a bundle file with Weights::Path",
    ))
}

struct JobShared<T> {
    progress: Mutex<Progress>,
    cancelled: AtomicBool,
    result: Mutex<Option<Result<T>>>,
    finished: Condvar,
}

/// A generation running on a worker thread ([`Generator::spawn`]). Poll it from a frame
/// loop with [`GenerationJob::progress`] and [`GenerationJob::try_take`], or block on
/// [`GenerationJob::wait`]. Dropping a job that has not finished cancels it.
pub struct GenerationJob<T> {
    shared: Arc<JobShared<T>>,
    taken: bool,
}

impl<T> std::fmt::Debug for GenerationJob<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GenerationJob")
            .field("progress", &self.progress())
            .field("finished", &self.is_finished())
            .finish()
    }
}

impl<T> GenerationJob<T> {
    /// Where the generation stands now.
    pub fn progress(&self) -> Progress {
        *crate::gpu::lock(&self.shared.progress)
    }

    /// Ask the generation to stop. It stops at its next denoising step or stage change
    /// (one step of the sampler, or the extraction of one mesh, at most), frees the
    /// tensors it held and finishes with [`Error::Cancelled`]; the generator stays
    /// usable. A job that already finished keeps its result.
    pub fn cancel(&self) {
        self.shared.cancelled.store(true, Ordering::Relaxed);
    }

    /// True once the result is ready (or was taken).
    pub fn is_finished(&self) -> bool {
        self.taken || crate::gpu::lock(&self.shared.result).is_some()
    }

    /// The result if the generation has finished, without blocking; `None` while it runs
    /// and after the result was taken once.
    pub fn try_take(&mut self) -> Option<Result<T>> {
        let out = crate::gpu::lock(&self.shared.result).take();
        self.taken |= out.is_some();
        out
    }

    /// Block until the generation has finished and return its result.
    pub fn wait(mut self) -> Result<T> {
        if self.taken {
            return Err(Error::input(
                "GenerationJob::wait: the result was already taken with try_take",
            ));
        }
        let mut slot = crate::gpu::lock(&self.shared.result);
        loop {
            if let Some(out) = slot.take() {
                self.taken = true;
                return out;
            }
            slot = self
                .shared
                .finished
                .wait(slot)
                .unwrap_or_else(|p| p.into_inner());
        }
    }
}

impl<T> Drop for GenerationJob<T> {
    fn drop(&mut self) {
        if !self.taken {
            self.cancel();
        }
    }
}

/// The pipeline's options for a run of the generator: its `seed` argument in place of
/// `options.seed`, and the batching the method asks for.
fn run_options(
    seed: u64,
    options: &GenerateOptions,
    batch: usize,
    overlap: bool,
) -> GenerateOptions {
    GenerateOptions {
        seed,
        batch,
        overlap,
        ..options.clone()
    }
}

/// How to complete or edit: the generation options (their `batch` is the completions
/// denoised together), the seed, how many results, where the input sits relative to the
/// training frame, and RePaint's resampling.
#[derive(Clone, Debug)]
#[non_exhaustive]
pub struct CompleteOptions {
    /// Category, sampler, batch, guidance, clipping and extraction (its `seed` is
    /// replaced by [`CompleteOptions::seed`]).
    pub generate: GenerateOptions,
    /// The seed: the same seed, input, options, weights and adapter give the same meshes.
    pub seed: u64,
    /// Results to generate (ids 0..count of the seed).
    pub count: usize,
    /// The input mesh's frame: [`Frame::OwnBounds`] (the default) is right for a whole
    /// shape; give [`Frame::Bounds`] or [`Frame::Normalized`] for a partial one.
    pub frame: Frame,
    /// RePaint's resampling (none by default).
    pub resample: Resample,
}

impl Default for CompleteOptions {
    fn default() -> Self {
        CompleteOptions {
            generate: GenerateOptions::default(),
            seed: 0,
            count: 4,
            frame: Frame::OwnBounds,
            resample: Resample::default(),
        }
    }
}

impl CompleteOptions {
    /// `count` results.
    pub fn with_count(mut self, count: usize) -> Self {
        self.count = count;
        self
    }
    /// From seed `seed`.
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }
    /// The input's frame.
    pub fn with_frame(mut self, frame: Frame) -> Self {
        self.frame = frame;
        self
    }
    /// These generation options.
    pub fn with_generate(mut self, generate: GenerateOptions) -> Self {
        self.generate = generate;
        self
    }
    /// RePaint resampling.
    pub fn with_resample(mut self, resample: Resample) -> Self {
        self.resample = resample;
        self
    }
}

fn completion_options(o: &CompleteOptions) -> CompletionOptions {
    CompletionOptions {
        generate: run_options(o.seed, &o.generate, o.generate.batch, o.generate.overlap),
        resample: o.resample,
    }
}

/// The drawable mesh of one generated sample.
pub(crate) fn to_mesh(shape: GeneratedShape) -> Result<Mesh> {
    let s = shape.stats;
    let Some(mesh) = shape.mesh else {
        return Err(Error::NoSurface {
            seed: s.seed,
            reason: s.note.unwrap_or_else(|| "no mesh".into()),
        });
    };
    Ok(Mesh {
        positions: mesh
            .positions
            .iter()
            .map(|p| p.as_vec3().to_array())
            .collect(),
        normals: mesh.vertex_normals_f32(),
        indices: mesh.triangles.iter().flatten().copied().collect(),
        seed: s.seed,
        category: s.category,
        closed: s.closed,
        manifold: s.manifold,
        self_intersecting: s.self_intersecting,
        valid: s.valid,
    })
}

fn upload(device: &wgpu::Device, queue: &wgpu::Queue, mesh: &Mesh) -> Result<MeshBuffers> {
    if mesh.normals.len() != mesh.positions.len() || mesh.indices.len() % 3 != 0 {
        return Err(Error::input(format!(
            "mesh of {} positions, {} normals and {} indices: needs one normal per position \
             and three indices per triangle",
            mesh.positions.len(),
            mesh.normals.len(),
            mesh.indices.len()
        )));
    }
    if let Some(&i) = mesh
        .indices
        .iter()
        .find(|&&i| i as usize >= mesh.positions.len())
    {
        return Err(Error::input(format!(
            "mesh index {i} is out of range for {} vertices",
            mesh.positions.len()
        )));
    }
    if mesh.indices.is_empty() {
        return Err(Error::input("mesh has no triangles to upload"));
    }
    let vertices = mesh.vertices();
    let vertex_bytes: &[u8] = bytemuck::cast_slice(&vertices);
    let index_bytes: &[u8] = bytemuck::cast_slice(&mesh.indices);
    let (vertex, index) = crate::render::mesh::upload_mesh_buffers(
        device,
        queue,
        "qemesh",
        vertex_bytes,
        index_bytes,
        wgpu::BufferUsages::COPY_SRC,
        mesh.vertex_count(),
        mesh.triangle_count(),
    )?;
    Ok(MeshBuffers {
        vertex,
        index,
        vertex_count: mesh.positions.len() as u32,
        index_count: mesh.indices.len() as u32,
    })
}
