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
//! let options = GenerateOptions {
//!     category: generator.categories().first().cloned(),
//!     ..Default::default()
//! };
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
//! `examples/headless_render/` is a complete program: its own device, the generator on
//! it, and its own render pipeline drawing the buffers into a PNG.
use std::path::Path;

use crate::gpu::Gpu;
use crate::model::bundle::{self, Bundle, GeneratedShape};
pub use crate::model::diffusion::{Guidance, Sampler, Spacing};
pub use crate::ponq::extract::ExtractOptions;
use crate::{Error, Result};

/// The shipped generation bundle (class-conditional over the procedural categories; see
/// weights/README.md), built into the library so an installed binary needs no files.
static DEFAULT_BUNDLE: &[u8] = include_bytes!("../weights/default.safetensors");

/// How the built-in bundle is named in errors and reports.
pub const DEFAULT_BUNDLE_NAME: &str = "weights/default.safetensors (built in)";

/// The bytes of the shipped bundle (a safetensors file; what [`Weights::Default`] loads).
pub fn default_bundle_bytes() -> &'static [u8] {
    DEFAULT_BUNDLE
}

/// Which generation bundle to load. A path converts into it: `Generator::load(d, q, "x")`.
#[derive(Clone, Copy, Debug)]
pub enum Weights<'a> {
    /// The bundle built into the library ([`default_bundle_bytes`]).
    Default,
    /// A bundle file made by `qemesh bundle`.
    Path(&'a Path),
    /// The bytes of a bundle file held in memory; `name` stands for it in errors.
    Bytes { name: &'a str, bytes: &'a [u8] },
}

impl<'a, P: AsRef<Path> + ?Sized> From<&'a P> for Weights<'a> {
    fn from(path: &'a P) -> Self {
        Weights::Path(path.as_ref())
    }
}

/// How to generate.
#[derive(Clone, Debug)]
pub struct GenerateOptions {
    /// A category of a conditional bundle, one of [`Generator::categories`]; `None`: no
    /// category (the unconditional or "any category" model).
    pub category: Option<String>,
    /// The sampler: DDIM with 50 steps and η = 0 by default (fewer steps are faster and
    /// coarser; η > 0 adds noise per step).
    pub sampler: Sampler,
    /// Options of the mesh extraction (the defaults give watertight manifold meshes).
    pub extract: ExtractOptions,
    /// Samples denoised together by [`Generator::generate_many`] (more use more memory).
    pub batch: usize,
    /// Clip the sampler's estimate of the clean latent to the training latents' range at
    /// every step (on by default: without it a weakly trained model drifts far outside
    /// what the decoders know).
    pub clip_x0: bool,
    /// Classifier-free guidance with a conditional bundle and a category (`None`: off).
    pub guidance: Option<Guidance>,
}

impl Default for GenerateOptions {
    fn default() -> Self {
        GenerateOptions {
            category: None,
            sampler: Sampler::Ddim {
                spacing: Spacing::Leading,
                steps: 50,
                eta: 0.0,
            },
            extract: ExtractOptions::default(),
            batch: 4,
            clip_x0: true,
            guidance: None,
        }
    }
}

/// A generated mesh, ready to draw: float32 positions in the [-1, 1] frame (y up),
/// unit area-weighted vertex normals, and triangles wound counter-clockwise seen from
/// outside (so back-face culling of clockwise faces works). (The engine's own mesh, in
/// float64, is [`crate::geometry::Mesh`].)
#[derive(Clone, Debug, PartialEq)]
pub struct Mesh {
    pub positions: Vec<[f32; 3]>,
    /// Per vertex, unit length: the normalized sum of the incident faces' normals
    /// weighted by their areas.
    pub normals: Vec<[f32; 3]>,
    /// Three per triangle, each `< positions.len()`.
    pub indices: Vec<u32>,
    /// The seed and the category it was generated with.
    pub seed: u64,
    pub category: Option<String>,
    /// Every edge shared by exactly two faces in opposite directions.
    pub closed: bool,
    /// Edge- and vertex-manifold.
    pub manifold: bool,
    pub self_intersecting: bool,
    /// Closed, manifold, free of self-intersections and degenerate faces, outward: a
    /// valid solid, checked exactly on these float32 coordinates.
    pub valid: bool,
}

impl Mesh {
    pub fn vertex_count(&self) -> usize {
        self.positions.len()
    }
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
    pub position: [f32; 3],
    pub normal: [f32; 3],
}

/// A mesh's buffers on the generator's device, for a render pass: bind `vertex` with
/// [`MeshBuffers::vertex_layout`] (position at shader location 0, normal at location 1,
/// both `vec3<f32>`), `index` with [`MeshBuffers::INDEX_FORMAT`], and draw
/// `0..index_count`. Both also allow COPY_SRC and COPY_DST.
#[derive(Debug)]
pub struct MeshBuffers {
    pub vertex: wgpu::Buffer,
    pub index: wgpu::Buffer,
    pub vertex_count: u32,
    pub index_count: u32,
}

impl MeshBuffers {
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

/// A loaded generation bundle on a device. `Send + Sync`: one generator may serve several
/// threads (their GPU work is serialized).
///
/// Without a device of your own, [`Generator::new`] makes one:
///
/// ```no_run
/// use qemesh::{GenerateOptions, Generator, Sampler, Spacing, Weights};
///
/// let generator = Generator::new(Weights::Default)?;
/// let options = GenerateOptions {
///     category: Some("chair".into()),
///     sampler: Sampler::Ddim { steps: 25, eta: 0.0, spacing: Spacing::Leading },
///     ..Default::default()
/// };
/// for (i, mesh) in generator.generate_many(1, 4, &options)?.into_iter().enumerate() {
///     match mesh {
///         Ok(m) => println!("sample {i}: {} triangles, valid {}", m.triangle_count(), m.valid),
///         Err(qemesh::Error::NoSurface { reason, .. }) => println!("sample {i}: {reason}"),
///         Err(e) => return Err(e),
///     }
/// }
/// # Ok::<(), qemesh::Error>(())
/// ```
pub struct Generator {
    gpu: Gpu,
    bundle: Bundle,
}

impl std::fmt::Debug for Generator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Generator")
            .field("weights", &self.bundle.path)
            .field("categories", &self.bundle.labels)
            .field("gpu", &self.gpu)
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
        let gpu = Gpu::from_device(device.clone(), queue.clone(), device.adapter_info());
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
            Weights::Default => Bundle::from_bytes(&gpu, DEFAULT_BUNDLE_NAME, DEFAULT_BUNDLE)?,
            Weights::Path(path) => Bundle::load(&gpu, path)?,
            Weights::Bytes { name, bytes } => Bundle::from_bytes(&gpu, name, bytes)?,
        };
        Ok(Generator { gpu, bundle })
    }

    /// The categories a conditional bundle knows (empty for an unconditional one).
    pub fn categories(&self) -> &[String] {
        &self.bundle.labels
    }

    /// Where the weights came from (a file, or a name for in-memory bytes).
    pub fn weights_name(&self) -> &Path {
        &self.bundle.path
    }

    /// Generate one mesh from `seed`. [`Error::NoSurface`] when the model produced no
    /// surface for this seed (try another one); a mesh that is not a valid solid is
    /// returned with its flags (`valid` false).
    pub fn generate(&self, seed: u64, options: &GenerateOptions) -> Result<Mesh> {
        let opts = bundle_options(seed, options, 1, false);
        let mut out = bundle::generate(&self.bundle, &[0], &opts, &mut |_, _, _, _| {})?;
        let shape = out
            .pop()
            .ok_or_else(|| Error::gpu("the generator returned no sample"))?;
        to_mesh(shape)
    }

    /// Generate `count` meshes: samples `0..count` of `seed` (sample 0 is
    /// [`Generator::generate`]'s), denoised `options.batch` at a time while the previous
    /// batch is extracted on a second thread. The outer error is one that stops the run
    /// (a GPU error, an unknown category); the inner ones are per sample
    /// ([`Error::NoSurface`]).
    pub fn generate_many(
        &self,
        seed: u64,
        count: usize,
        options: &GenerateOptions,
    ) -> Result<Vec<Result<Mesh>>> {
        let opts = bundle_options(seed, options, options.batch, true);
        let ids: Vec<u64> = (0..count as u64).collect();
        let out = bundle::generate(&self.bundle, &ids, &opts, &mut |_, _, _, _| {})?;
        Ok(out.into_iter().map(to_mesh).collect())
    }

    /// Make vertex and index buffers of `mesh` on the generator's device (the host's, for
    /// [`Generator::load`]) and queue their contents for upload.
    pub fn upload(&self, mesh: &Mesh) -> Result<MeshBuffers> {
        upload(self.gpu.device(), self.gpu.queue(), mesh)
    }

    /// Hand the buffers the generator keeps for reuse back to wgpu and return their bytes:
    /// its memory goes down to the weights until the next generation allocates its
    /// working buffers again (and repacks the conv weights again, once). Call it when
    /// generation is over for a while.
    pub fn release_memory(&self) -> Result<u64> {
        for store in [&self.bundle.vae.store, &self.bundle.unet.store] {
            for var in store.vars() {
                var.tensor().storage().clear_derived();
            }
        }
        self.gpu.release_cached()
    }

    /// Bytes of free buffers kept for the next generation (0 after
    /// [`Generator::release_memory`]).
    pub fn cached_bytes(&self) -> u64 {
        self.gpu.pool_stats().bytes_cached
    }

    /// Bytes of buffers in use: the weights, the repacked copies of the conv weights that a
    /// generation keeps for the next one (until [`Generator::release_memory`]), and a
    /// generation's tensors while it runs.
    pub fn bytes_in_use(&self) -> u64 {
        self.gpu.pool_stats().bytes_in_use
    }
}

fn bundle_options(
    seed: u64,
    o: &GenerateOptions,
    batch: usize,
    overlap: bool,
) -> bundle::GenerateOptions {
    bundle::GenerateOptions {
        sampler: o.sampler,
        seed,
        category: o.category.clone(),
        cycle_categories: false,
        batch,
        extract: o.extract.clone(),
        overlap,
        clip_x0: o.clip_x0,
        guidance: o.guidance,
    }
}

/// The drawable mesh of one generated sample.
fn to_mesh(shape: GeneratedShape) -> Result<Mesh> {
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
