//! A headless wgpu program that embeds qemesh the way a graphics application would: it
//! makes its own device (any wgpu backend), loads the generator on that device, generates a mesh,
//! takes the vertex and index buffers qemesh made for it, and draws them with its own
//! render pipeline (shader.wgsl: Lambert shading, a depth buffer) into an offscreen
//! texture that it copies back and writes as a PNG.
//!
//! ```text
//! cargo run --release --example headless_render -- [OUTPUT.png] [--weights BUNDLE]
//!     [--seed N] [--category NAME] [--steps N] [--size PIXELS]
//! ```
//!
//! Without `--weights` it uses the weights built into qemesh; OUTPUT defaults to
//! headless.png. tests/example_headless.rs runs this file's [`run`] on lavapipe.
use std::path::PathBuf;

use clap::Parser;
use glam::{Mat4, Vec3};
use qemesh::{GenerateOptions, Generator, MeshBuffers, Sampler, Weights};

/// The mesh shader of this program (not one of qemesh's).
const SHADER: &str = include_str!("shader.wgsl");
const COLOR_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8UnormSrgb;
const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;
/// The clear colour (linear RGB) and its 8-bit sRGB value in the PNG.
pub const BACKGROUND: wgpu::Color = wgpu::Color {
    r: 0.02,
    g: 0.02,
    b: 0.03,
    a: 1.0,
};
const SURFACE: [f32; 3] = [0.85, 0.55, 0.25];
const AMBIENT: f32 = 0.15;

#[derive(Parser, Debug, Clone)]
#[command(about = "Generate a mesh with qemesh and render it to a PNG with wgpu")]
pub struct Args {
    /// Where to write the PNG.
    #[arg(default_value = "headless.png")]
    pub output: PathBuf,
    /// A generation bundle (default: the weights built into qemesh).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// A category of a conditional bundle (default: the first one).
    #[arg(long)]
    pub category: Option<String>,
    /// DDIM steps.
    #[arg(long, default_value_t = 50)]
    pub steps: usize,
    /// Image side in pixels.
    #[arg(long, default_value_t = 512)]
    pub size: u32,
}

/// What [`run`] made.
#[derive(Debug)]
pub struct Report {
    pub adapter: String,
    pub category: Option<String>,
    pub vertices: usize,
    pub triangles: usize,
    pub valid: bool,
    /// Pixels the mesh covers (where the depth test let a fragment through).
    pub covered_pixels: usize,
}

type BoxError = Box<dyn std::error::Error>;

/// The uniform block `Scene` of shader.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Scene {
    view_proj: [[f32; 4]; 4],
    light: [f32; 4],
    color: [f32; 4],
}

/// The application's device: its own instance and adapter, on whatever backend wgpu
/// offers (Vulkan, Metal, DX12, GL; `WGPU_BACKEND` narrows it).
fn device() -> Result<(wgpu::Device, wgpu::Queue, String), BoxError> {
    let instance =
        wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
        power_preference: wgpu::PowerPreference::HighPerformance,
        ..Default::default()
    }))
    .map_err(|e| format!("{e}: {}", qemesh::gpu::no_adapter_message()))?;
    let name = adapter.get_info().name;
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("headless_render"),
        // optional features qemesh's kernels use when the device has them
        required_features: adapter.features() & qemesh::gpu::WANTED_FEATURES,
        // qemesh runs with the WebGPU defaults too; the adapter's limits are faster
        required_limits: adapter.limits(),
        ..Default::default()
    }))?;
    Ok((device, queue, name))
}

/// A camera looking at the mesh's bounding sphere from above and to the front-right.
fn view_proj(positions: &[[f32; 3]]) -> Mat4 {
    let (lo, hi) = positions.iter().fold(
        (Vec3::splat(f32::MAX), Vec3::splat(f32::MIN)),
        |(lo, hi), p| (lo.min(Vec3::from(*p)), hi.max(Vec3::from(*p))),
    );
    let center = 0.5 * (lo + hi);
    let radius = positions
        .iter()
        .map(|p| (Vec3::from(*p) - center).length())
        .fold(1e-3, f32::max);
    let fov = 35f32.to_radians();
    let distance = 1.1 * radius / (0.5 * fov).sin();
    let eye = center + distance * Vec3::new(0.55, 0.45, 0.7).normalize();
    Mat4::perspective_rh(fov, 1.0, 0.1 * distance, distance + 2.0 * radius)
        * Mat4::look_at_rh(eye, center, Vec3::Y)
}

/// Generate, render and write the PNG.
pub fn run(args: &Args) -> Result<Report, BoxError> {
    if !(16..=4096).contains(&args.size) {
        return Err(format!("--size {}: use 16..=4096 pixels", args.size).into());
    }
    let (device, queue, adapter) = device()?;
    let (mesh, buffers) = generate(&device, &queue, args)?;
    let (pipeline, layout) = mesh_pipeline(&device);
    let (bind_group, _uniform) = scene_bind_group(&device, &queue, &layout, &mesh.positions);
    let targets = Targets::new(&device, args.size);
    draw(&device, &queue, &pipeline, &bind_group, &buffers, &targets);
    let rgba = read_image(&device, &targets)?;

    // 4. the PNG
    let background = rgba[..4].to_vec();
    let covered_pixels = rgba.chunks_exact(4).filter(|p| *p != background).count();
    write_png(&args.output, args.size, &rgba)?;
    Ok(Report {
        adapter,
        category: mesh.category.clone(),
        vertices: mesh.vertex_count(),
        triangles: mesh.triangle_count(),
        valid: mesh.valid,
        covered_pixels,
    })
}

/// 1. qemesh on the application's device and queue: the mesh and its buffers.
fn generate(
    device: &wgpu::Device,
    queue: &wgpu::Queue,
    args: &Args,
) -> Result<(qemesh::Mesh, MeshBuffers), BoxError> {
    let weights = match &args.weights {
        Some(path) => Weights::from(path),
        None => Weights::Default,
    };
    let generator = Generator::load(device, queue, weights)?;
    let mut options = GenerateOptions::default().with_sampler(Sampler::Ddim {
        spacing: qemesh::model::diffusion::Spacing::Leading,
        steps: args.steps,
        eta: 0.0,
    });
    options.category = args
        .category
        .clone()
        .or_else(|| generator.categories().first().cloned());
    let mesh = generator.generate(args.seed, &options)?;
    let buffers = generator.upload(&mesh)?;
    // generation is over: give its pooled working memory back to wgpu
    generator.release_memory()?;
    Ok((mesh, buffers))
}

/// 2. the application's own pipeline (shader.wgsl over qemesh's vertex layout) and the
/// layout of its scene uniform.
fn mesh_pipeline(device: &wgpu::Device) -> (wgpu::RenderPipeline, wgpu::BindGroupLayout) {
    let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some("headless_render"),
        source: wgpu::ShaderSource::Wgsl(SHADER.into()),
    });
    let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: Some("scene"),
        entries: &[wgpu::BindGroupLayoutEntry {
            binding: 0,
            visibility: wgpu::ShaderStages::VERTEX_FRAGMENT,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        }],
    });
    let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some("headless_render"),
        bind_group_layouts: &[Some(&layout)],
        immediate_size: 0,
    });
    let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
        label: Some("headless_render"),
        layout: Some(&pipeline_layout),
        vertex: wgpu::VertexState {
            module: &module,
            entry_point: Some("vs_main"),
            compilation_options: Default::default(),
            buffers: &[Some(MeshBuffers::vertex_layout())],
        },
        primitive: wgpu::PrimitiveState {
            topology: wgpu::PrimitiveTopology::TriangleList,
            front_face: wgpu::FrontFace::Ccw,
            // qemesh's meshes are closed and wound counter-clockwise seen from outside
            cull_mode: Some(wgpu::Face::Back),
            ..Default::default()
        },
        depth_stencil: Some(wgpu::DepthStencilState {
            format: DEPTH_FORMAT,
            depth_write_enabled: Some(true),
            depth_compare: Some(wgpu::CompareFunction::Less),
            stencil: Default::default(),
            bias: Default::default(),
        }),
        multisample: Default::default(),
        fragment: Some(wgpu::FragmentState {
            module: &module,
            entry_point: Some("fs_main"),
            compilation_options: Default::default(),
            targets: &[Some(wgpu::ColorTargetState {
                format: COLOR_FORMAT,
                blend: None,
                write_mask: wgpu::ColorWrites::ALL,
            })],
        }),
        multiview_mask: None,
        cache: None,
    });
    (pipeline, layout)
}

/// The scene uniform (camera on the mesh, light, colour) and its bind group; the buffer is
/// returned so that it lives as long as the frame that reads it.
fn scene_bind_group(
    device: &wgpu::Device,
    queue: &wgpu::Queue,
    layout: &wgpu::BindGroupLayout,
    positions: &[[f32; 3]],
) -> (wgpu::BindGroup, wgpu::Buffer) {
    let light = Vec3::new(-0.4, 0.8, 0.6).normalize();
    let scene = Scene {
        view_proj: view_proj(positions).to_cols_array_2d(),
        light: [light.x, light.y, light.z, 0.0],
        color: [SURFACE[0], SURFACE[1], SURFACE[2], AMBIENT],
    };
    let uniform = device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("scene"),
        size: std::mem::size_of::<Scene>() as u64,
        usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    queue.write_buffer(&uniform, 0, bytemuck::bytes_of(&scene));
    let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some("scene"),
        layout,
        entries: &[wgpu::BindGroupEntry {
            binding: 0,
            resource: uniform.as_entire_binding(),
        }],
    });
    (bind_group, uniform)
}

/// The offscreen colour and depth targets of one `size`² frame, and the buffer the image
/// is copied into (rows padded to wgpu's copy alignment).
struct Targets {
    color: wgpu::Texture,
    depth: wgpu::Texture,
    readback: wgpu::Buffer,
    extent: wgpu::Extent3d,
    padded_row: u32,
}

impl Targets {
    fn new(device: &wgpu::Device, size: u32) -> Targets {
        let extent = wgpu::Extent3d {
            width: size,
            height: size,
            depth_or_array_layers: 1,
        };
        let target = |label, format, usage| {
            device.create_texture(&wgpu::TextureDescriptor {
                label: Some(label),
                size: extent,
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format,
                usage,
                view_formats: &[],
            })
        };
        let color = target(
            "colour",
            COLOR_FORMAT,
            wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
        );
        let depth = target(
            "depth",
            DEPTH_FORMAT,
            wgpu::TextureUsages::RENDER_ATTACHMENT,
        );
        let padded_row = (4 * size).next_multiple_of(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT);
        let readback = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: padded_row as u64 * size as u64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        Targets {
            color,
            depth,
            readback,
            extent,
            padded_row,
        }
    }
}

/// 3. one frame: draw qemesh's buffers, copy the image out.
fn draw(
    device: &wgpu::Device,
    queue: &wgpu::Queue,
    pipeline: &wgpu::RenderPipeline,
    bind_group: &wgpu::BindGroup,
    buffers: &MeshBuffers,
    targets: &Targets,
) {
    let color_view = targets.color.create_view(&Default::default());
    let depth_view = targets.depth.create_view(&Default::default());
    let mut encoder = device.create_command_encoder(&Default::default());
    {
        let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
            label: Some("mesh"),
            color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                view: &color_view,
                depth_slice: None,
                resolve_target: None,
                ops: wgpu::Operations {
                    load: wgpu::LoadOp::Clear(BACKGROUND),
                    store: wgpu::StoreOp::Store,
                },
            })],
            depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                view: &depth_view,
                depth_ops: Some(wgpu::Operations {
                    load: wgpu::LoadOp::Clear(1.0),
                    store: wgpu::StoreOp::Discard,
                }),
                stencil_ops: None,
            }),
            ..Default::default()
        });
        pass.set_pipeline(pipeline);
        pass.set_bind_group(0, bind_group, &[]);
        pass.set_vertex_buffer(0, buffers.vertex.slice(..));
        pass.set_index_buffer(buffers.index.slice(..), MeshBuffers::INDEX_FORMAT);
        pass.draw_indexed(0..buffers.index_count, 0, 0..1);
    }
    encoder.copy_texture_to_buffer(
        wgpu::TexelCopyTextureInfo {
            texture: &targets.color,
            mip_level: 0,
            origin: wgpu::Origin3d::ZERO,
            aspect: wgpu::TextureAspect::All,
        },
        wgpu::TexelCopyBufferInfo {
            buffer: &targets.readback,
            layout: wgpu::TexelCopyBufferLayout {
                offset: 0,
                bytes_per_row: Some(targets.padded_row),
                rows_per_image: Some(targets.extent.height),
            },
        },
        targets.extent,
    );
    queue.submit([encoder.finish()]);
}

/// Wait for the frame's copy and take its rows out of the padded readback buffer: RGBA,
/// 8 bits per channel, top row first.
fn read_image(device: &wgpu::Device, targets: &Targets) -> Result<Vec<u8>, BoxError> {
    let readback = &targets.readback;
    let (tx, rx) = std::sync::mpsc::channel();
    readback.slice(..).map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    device.poll(wgpu::PollType::wait_indefinitely())?;
    rx.recv()??;
    let size = targets.extent.width as usize;
    let padded_row = targets.padded_row as usize;
    let row = 4 * size;
    let mut rgba = Vec::with_capacity(row * size);
    {
        let mapped = readback.get_mapped_range(..)?;
        for y in 0..size {
            let start = y * padded_row;
            rgba.extend_from_slice(&mapped[start..start + row]);
        }
    }
    readback.unmap();
    Ok(rgba)
}

fn write_png(path: &std::path::Path, size: u32, rgba: &[u8]) -> Result<(), BoxError> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    let file = std::fs::File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), size, size);
    encoder.set_color(png::ColorType::Rgba);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.set_source_srgb(png::SrgbRenderingIntent::Perceptual);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(rgba)?;
    writer.finish()?;
    Ok(())
}

fn main() {
    let args = Args::parse();
    match run(&args) {
        Ok(r) => println!(
            "{}: {} vertices, {} triangles (valid solid: {}, category {:?}), {} pixels covered, \
             on {}",
            args.output.display(),
            r.vertices,
            r.triangles,
            r.valid,
            r.category,
            r.covered_pixels,
            r.adapter
        ),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    }
}
