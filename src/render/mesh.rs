//! Shaded previews of a [`Mesh`] with a headless wgpu render pipeline on the project's
//! [`Gpu`] (shaders/render_mesh.wgsl): a shadow-map pass from the key light, then the
//! ground and the mesh with 4x MSAA into an sRGB target that is read back as an [`Image`].
//!
//! The camera looks at the mesh from a fixed elevation; view `k` of `n` turns around the
//! vertical (y) axis by `k / n` of a turn; the camera's target is moved until the mesh's
//! projection is centred, and its distance is the smallest that keeps every vertex inside
//! the frame. The lights move with the camera
//! (key from the upper left, fill from the right), so every view is lit from the front.
//! Faces are shaded flat; the mesh's own normals, if any, are not used.
use super::font::{fit_text, text_width};
use super::image::Image;
use crate::geometry::Mesh;
use crate::gpu::Gpu;
use crate::{Error, GpuError, Result};
use glam::{DMat4, DVec3};
use std::path::Path;

const SHADER: &str = include_str!("../../shaders/render_mesh.wgsl");
const COLOR_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8UnormSrgb;
const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;
/// MSAA samples of the colour and depth targets (4 is guaranteed by WebGPU).
const SAMPLES: u32 = 4;
const SHADOW_MAP_SIZE: u32 = 1024;
const FOV_Y_DEGREES: f64 = 30.0;
const ELEVATION_DEGREES: f64 = 25.0;
/// Azimuth of the first view, from +z towards +x: a three-quarter view of the shape's
/// side (z) and front (+x, the synthetic shapes' nose or front).
const FIRST_AZIMUTH_DEGREES: f64 = 35.0;
/// Room left around the fitted mesh (1 = vertices may touch the frame).
const FRAME_MARGIN: f64 = 1.08;
/// Linear RGB of the background (and of the ground, on which only the shadow shows).
const BACKGROUND: [f64; 3] = [0.80, 0.82, 0.86];
/// Linear RGB of the mesh surface.
const BASE_COLOR: [f32; 3] = [0.30, 0.45, 0.75];
/// Largest tile side and view count accepted.
pub const MAX_TILE: u32 = 4096;
pub const MAX_VIEWS: u32 = 64;
/// Height of the label strip under each contact-sheet tile.
const LABEL_HEIGHT: u32 = 14;

/// A camera and its lights, in the mesh's coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct View {
    pub eye: DVec3,
    pub target: DVec3,
    /// Vertical field of view in radians (square images).
    pub fov_y: f64,
    pub near: f64,
    pub far: f64,
    /// Unit vectors toward the key and the fill light.
    pub key_light: DVec3,
    pub fill_light: DVec3,
}

impl View {
    /// Projection times view (wgpu clip space: depth 0..1), y up.
    pub fn view_proj(&self) -> DMat4 {
        DMat4::perspective_rh(self.fov_y, 1.0, self.near, self.far)
            * DMat4::look_at_rh(self.eye, self.target, DVec3::Y)
    }

    /// Where `p` lands in a `size` x `size` image (pixels, y down); None behind the camera.
    pub fn project(&self, p: DVec3, size: u32) -> Option<(f64, f64)> {
        let c = self.view_proj() * p.extend(1.0);
        if c.w <= 0.0 {
            return None;
        }
        let (x, y) = (c.x / c.w, c.y / c.w);
        Some(((0.5 + 0.5 * x) * size as f64, (0.5 - 0.5 * y) * size as f64))
    }
}

/// View `index` of `views` around `mesh` (see the module doc).
pub fn fit_view(mesh: &Mesh, index: u32, views: u32) -> Result<View> {
    let (lo, hi) = mesh
        .bounds()
        .ok_or_else(|| Error::input("mesh has no vertices"))?;
    let center = 0.5 * (lo + hi);
    let azimuth = (FIRST_AZIMUTH_DEGREES + 360.0 * index as f64 / views.max(1) as f64).to_radians();
    let elevation = ELEVATION_DEGREES.to_radians();
    // unit vector from the target toward the eye, and the camera's right and up
    let back = DVec3::new(
        elevation.cos() * azimuth.sin(),
        elevation.sin(),
        elevation.cos() * azimuth.cos(),
    );
    let right = DVec3::Y.cross(back).normalize();
    let up = back.cross(right);
    let fov_y = FOV_Y_DEGREES.to_radians();
    let tan_half = (0.5 * fov_y).tan() / FRAME_MARGIN;
    let radius = mesh
        .positions
        .iter()
        .map(|&p| (p - center).length())
        .fold(0.0, f64::max);
    if !(radius > 0.0 && radius.is_finite()) {
        return Err(Error::input(format!(
            "mesh has no extent to frame (bounding box {lo} .. {hi})"
        )));
    }
    // The nearest eye distance that keeps every vertex in the frame, for a target that
    // is moved (across the view) until the projection is centred: the box centre alone
    // leaves a lopsided margin (an airplane's wings, a chair's back).
    let mut target = center;
    let (mut distance, mut nearest) = (0.0, 0.0);
    for step in 0..4 {
        (distance, nearest) = (0f64, f64::NEG_INFINITY);
        for &p in &mesh.positions {
            let q = p - target;
            let (x, y, z) = (q.dot(right), q.dot(up), q.dot(back));
            distance = distance.max(z + x.abs().max(y.abs()) / tan_half);
            nearest = nearest.max(z);
        }
        distance = distance.max(nearest + 1e-3 * radius);
        if step == 3 {
            break;
        }
        // the projected extent's middle, as a tangent of the view angle
        let (mut lo_x, mut hi_x) = (f64::INFINITY, f64::NEG_INFINITY);
        let (mut lo_y, mut hi_y) = (f64::INFINITY, f64::NEG_INFINITY);
        for &p in &mesh.positions {
            let q = p - target;
            let depth = distance - q.dot(back);
            let (u, v) = (q.dot(right) / depth, q.dot(up) / depth);
            (lo_x, hi_x, lo_y, hi_y) = (lo_x.min(u), hi_x.max(u), lo_y.min(v), hi_y.max(v));
        }
        target += distance * (0.5 * (lo_x + hi_x) * right + 0.5 * (lo_y + hi_y) * up);
    }
    let key_light = (-0.45 * right + 0.85 * DVec3::Y + 0.45 * back).normalize();
    let fill_light = (0.6 * right + 0.15 * DVec3::Y + 0.5 * back).normalize();
    Ok(View {
        eye: target + distance * back,
        target,
        fov_y,
        near: (0.5 * (distance - nearest)).max(1e-3 * distance),
        far: distance + 4.0 * radius,
        key_light,
        fill_light,
    })
}

/// Render `views` views of `mesh` (each `size` x `size` pixels) laid out in a grid of
/// ceil(sqrt(views)) columns, row by row.
pub fn render_views(gpu: &Gpu, mesh: &Mesh, size: u32, views: u32) -> Result<Image> {
    check_tile(size)?;
    if !(1..=MAX_VIEWS).contains(&views) {
        return Err(Error::config(format!(
            "views must be in 1..={MAX_VIEWS}, got {views}"
        )));
    }
    mesh.validate()?;
    let cols = (views as f64).sqrt().ceil() as u32;
    let rows = views.div_ceil(cols);
    let mut sheet = Image::new(cols * size, rows * size, background_srgb());
    let renderer = MeshRenderer::new(gpu, size)?;
    let uploaded = renderer.upload(mesh)?;
    for i in 0..views {
        let tile = renderer.render(&uploaded, &fit_view(mesh, i, views)?)?;
        sheet.blit(
            &tile,
            ((i % cols) * size) as i32,
            ((i / cols) * size) as i32,
        );
    }
    Ok(sheet)
}

/// Write a PNG with one `cell` x `cell` tile per mesh (the first view of each), labelled
/// with its name underneath, in a grid of ceil(sqrt(n)) columns.
pub fn contact_sheet(gpu: &Gpu, meshes: &[(String, Mesh)], cell: u32, path: &Path) -> Result<()> {
    let sheet = draw_contact_sheet(gpu, meshes, cell).map_err(|e| e.in_file(path))?;
    sheet.save_png(path)
}

/// [`contact_sheet`] without the file: the sheet as an image.
pub fn draw_contact_sheet(gpu: &Gpu, meshes: &[(String, Mesh)], cell: u32) -> Result<Image> {
    check_tile(cell)?;
    if meshes.is_empty() {
        return Err(Error::input("a contact sheet needs at least one mesh"));
    }
    for (name, mesh) in meshes {
        mesh.validate()
            .map_err(|e| Error::input(format!("mesh '{name}': {e}")))?;
    }
    let n = meshes.len() as u32;
    let cols = (n as f64).sqrt().ceil() as u32;
    let rows = n.div_ceil(cols);
    let pitch = cell + LABEL_HEIGHT;
    let mut sheet = Image::new(cols * cell, rows * pitch, background_srgb());
    let renderer = MeshRenderer::new(gpu, cell)?;
    for (i, (name, mesh)) in meshes.iter().enumerate() {
        let (x, y) = ((i as u32 % cols) * cell, (i as u32 / cols) * pitch);
        let uploaded = renderer.upload(mesh)?;
        let view = fit_view(mesh, 0, 1).map_err(|e| Error::input(format!("mesh '{name}': {e}")))?;
        sheet.blit(&renderer.render(&uploaded, &view)?, x as i32, y as i32);
        let label = fit_text(name, cell.saturating_sub(4), 1);
        let lx = x as i32 + (cell as i32 - text_width(&label, 1) as i32) / 2;
        sheet.draw_text(lx, (y + cell + 3) as i32, &label, [50, 52, 60, 255], 1);
    }
    Ok(sheet)
}

fn check_tile(size: u32) -> Result<()> {
    if !(16..=MAX_TILE).contains(&size) {
        return Err(Error::config(format!(
            "image size must be in 16..={MAX_TILE} pixels, got {size}"
        )));
    }
    Ok(())
}

/// The background as 8-bit sRGB, what the render target holds where nothing was drawn.
fn background_srgb() -> [u8; 4] {
    let encode = |c: f64| {
        let s = if c <= 0.0031308 {
            12.92 * c
        } else {
            1.055 * c.powf(1.0 / 2.4) - 0.055
        };
        (s * 255.0).round().clamp(0.0, 255.0) as u8
    };
    [
        encode(BACKGROUND[0]),
        encode(BACKGROUND[1]),
        encode(BACKGROUND[2]),
        255,
    ]
}

/// The uniform block of render_mesh.wgsl (`Scene`), in its layout.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct SceneUniform {
    view_proj: [[f32; 4]; 4],
    light_view_proj: [[f32; 4]; 4],
    eye: [f32; 4],
    key_dir: [f32; 4],
    fill_dir: [f32; 4],
    ground: [f32; 4],
    base_color: [f32; 4],
    background: [f32; 4],
    shadow: [f32; 4],
}

/// A mesh's buffers on the GPU, positions relative to its bounding-box centre.
struct Uploaded {
    vertices: wgpu::Buffer,
    indices: wgpu::Buffer,
    index_count: u32,
    center: DVec3,
    /// Bounding-sphere radius about `center`.
    radius: f64,
    /// Lowest y, relative to `center`.
    floor: f64,
}

/// Pipelines and targets for square tiles of one size; reused across meshes and views.
struct MeshRenderer<'g> {
    gpu: &'g Gpu,
    size: u32,
    shadow_pipeline: wgpu::RenderPipeline,
    mesh_pipeline: wgpu::RenderPipeline,
    ground_pipeline: wgpu::RenderPipeline,
    uniform: wgpu::Buffer,
    shadow_bind_group: wgpu::BindGroup,
    scene_bind_group: wgpu::BindGroup,
    shadow_view: wgpu::TextureView,
    color_view: wgpu::TextureView,
    depth_view: wgpu::TextureView,
    resolved: wgpu::Texture,
    resolved_view: wgpu::TextureView,
    readback: wgpu::Buffer,
    padded_row: u32,
}

/// Run `f` inside validation and out-of-memory error scopes; an error caught becomes
/// Error::Gpu naming `what`.
fn scoped<T>(device: &wgpu::Device, what: &str, f: impl FnOnce() -> T) -> Result<T> {
    let oom = device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
    let validation = device.push_error_scope(wgpu::ErrorFilter::Validation);
    let out = f();
    let (invalid, out_of_memory) = (validation.pop(), oom.pop());
    // On wasm32 nothing may block; there the host's uncaptured-error handler sees them.
    #[cfg(target_arch = "wasm32")]
    {
        let _ = (what, invalid, out_of_memory);
        Ok(out)
    }
    #[cfg(not(target_arch = "wasm32"))]
    match pollster::block_on(invalid).or(pollster::block_on(out_of_memory)) {
        Some(e) => Err(Error::from_wgpu(what, &e)),
        None => Ok(out),
    }
}

/// A vertex and an index buffer on `device` holding `vertex_bytes` and `index_bytes`
/// (usages VERTEX / INDEX, COPY_DST and `extra`), named `label vertices` / `label
/// indices`. A size over the device's buffer limit, an allocation or a validation error
/// is an [`Error::Gpu`] that names the mesh by `vertices` and `triangles`. The
/// generator's [`crate::generator::Generator::upload`] and the renderer both upload
/// through it.
#[allow(clippy::too_many_arguments)]
pub(crate) fn upload_mesh_buffers(
    device: &wgpu::Device,
    queue: &wgpu::Queue,
    label: &str,
    vertex_bytes: &[u8],
    index_bytes: &[u8],
    extra: wgpu::BufferUsages,
    vertices: usize,
    triangles: usize,
) -> Result<(wgpu::Buffer, wgpu::Buffer)> {
    let max = device.limits().max_buffer_size;
    if vertex_bytes.len() as u64 > max || index_bytes.len() as u64 > max {
        return Err(Error::gpu_kind(
            GpuError::Limit,
            format!(
                "a mesh of {vertices} vertices and {triangles} triangles needs buffers over the \
             device's {max}-byte limit"
            ),
        ));
    }
    scoped(device, "uploading the mesh buffers", || {
        let buffer = |what: &str, bytes: &[u8], usage| {
            let b = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(&format!("{label} {what}")),
                size: bytes.len() as u64,
                usage: usage | wgpu::BufferUsages::COPY_DST | extra,
                mapped_at_creation: false,
            });
            queue.write_buffer(&b, 0, bytes);
            b
        };
        (
            buffer("vertices", vertex_bytes, wgpu::BufferUsages::VERTEX),
            buffer("indices", index_bytes, wgpu::BufferUsages::INDEX),
        )
    })
}

fn texture(
    device: &wgpu::Device,
    label: &str,
    size: u32,
    samples: u32,
    format: wgpu::TextureFormat,
    usage: wgpu::TextureUsages,
) -> wgpu::Texture {
    device.create_texture(&wgpu::TextureDescriptor {
        label: Some(label),
        size: wgpu::Extent3d {
            width: size,
            height: size,
            depth_or_array_layers: 1,
        },
        mip_level_count: 1,
        sample_count: samples,
        dimension: wgpu::TextureDimension::D2,
        format,
        usage,
        view_formats: &[],
    })
}

/// The three render pipelines (shadow depth pass, shaded mesh, shaded ground) and the
/// bind-group layouts they were made with.
struct Pipelines {
    shadow: wgpu::RenderPipeline,
    mesh: wgpu::RenderPipeline,
    ground: wgpu::RenderPipeline,
    shadow_layout: wgpu::BindGroupLayout,
    scene_layout: wgpu::BindGroupLayout,
}

impl Pipelines {
    fn new(device: &wgpu::Device) -> Pipelines {
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("render_mesh"),
            source: wgpu::ShaderSource::Wgsl(SHADER.into()),
        });
        let uniform_entry = |visibility| wgpu::BindGroupLayoutEntry {
            binding: 0,
            visibility,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        };
        // the shadow pass binds only the uniform: the shadow map is its attachment
        let shadow_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("render_mesh shadow"),
            entries: &[uniform_entry(wgpu::ShaderStages::VERTEX)],
        });
        let scene_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("render_mesh scene"),
            entries: &[
                uniform_entry(wgpu::ShaderStages::VERTEX_FRAGMENT),
                wgpu::BindGroupLayoutEntry {
                    binding: 1,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Depth,
                        view_dimension: wgpu::TextureViewDimension::D2,
                        multisampled: false,
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 2,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Comparison),
                    count: None,
                },
            ],
        });
        let pipeline_layout = |bgl: &wgpu::BindGroupLayout| {
            device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: None,
                bind_group_layouts: &[Some(bgl)],
                immediate_size: 0,
            })
        };
        let shadow_pl = pipeline_layout(&shadow_layout);
        let scene_pl = pipeline_layout(&scene_layout);
        let positions = [Some(wgpu::VertexBufferLayout {
            array_stride: 12,
            step_mode: wgpu::VertexStepMode::Vertex,
            attributes: &[wgpu::VertexAttribute {
                format: wgpu::VertexFormat::Float32x3,
                offset: 0,
                shader_location: 0,
            }],
        })];
        let depth = |bias: wgpu::DepthBiasState| wgpu::DepthStencilState {
            format: DEPTH_FORMAT,
            depth_write_enabled: Some(true),
            depth_compare: Some(wgpu::CompareFunction::Less),
            stencil: Default::default(),
            bias,
        };
        let primitive = wgpu::PrimitiveState {
            topology: wgpu::PrimitiveTopology::TriangleList,
            cull_mode: None, // meshes may be open or wound either way
            ..Default::default()
        };
        let shadow_pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("render_mesh shadow"),
            layout: Some(&shadow_pl),
            vertex: wgpu::VertexState {
                module: &module,
                entry_point: Some("vs_shadow"),
                compilation_options: Default::default(),
                buffers: &positions,
            },
            primitive,
            // slope-scaled bias against shadow acne on the lit faces
            depth_stencil: Some(depth(wgpu::DepthBiasState {
                constant: 2,
                slope_scale: 2.0,
                clamp: 0.0,
            })),
            multisample: Default::default(),
            fragment: None,
            multiview_mask: None,
            cache: None,
        });
        let shaded = |label, vs, fs, buffers: &[Option<wgpu::VertexBufferLayout>]| {
            device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
                label: Some(label),
                layout: Some(&scene_pl),
                vertex: wgpu::VertexState {
                    module: &module,
                    entry_point: Some(vs),
                    compilation_options: Default::default(),
                    buffers,
                },
                primitive,
                depth_stencil: Some(depth(Default::default())),
                multisample: wgpu::MultisampleState {
                    count: SAMPLES,
                    ..Default::default()
                },
                fragment: Some(wgpu::FragmentState {
                    module: &module,
                    entry_point: Some(fs),
                    compilation_options: Default::default(),
                    targets: &[Some(wgpu::ColorTargetState {
                        format: COLOR_FORMAT,
                        blend: None,
                        write_mask: wgpu::ColorWrites::ALL,
                    })],
                }),
                multiview_mask: None,
                cache: None,
            })
        };
        let mesh_pipeline = shaded("render_mesh mesh", "vs_mesh", "fs_mesh", &positions);
        let ground_pipeline = shaded("render_mesh ground", "vs_ground", "fs_ground", &[]);

        Pipelines {
            shadow: shadow_pipeline,
            mesh: mesh_pipeline,
            ground: ground_pipeline,
            shadow_layout,
            scene_layout,
        }
    }
}

/// The scene uniform and the shadow map with its comparison sampler, bound for the shadow
/// pass (the uniform only: the map is that pass's attachment) and the shaded passes.
struct Bindings {
    uniform: wgpu::Buffer,
    shadow_view: wgpu::TextureView,
    shadow_bind_group: wgpu::BindGroup,
    scene_bind_group: wgpu::BindGroup,
}

impl Bindings {
    fn new(device: &wgpu::Device, pipelines: &Pipelines) -> Bindings {
        let (shadow_layout, scene_layout) = (&pipelines.shadow_layout, &pipelines.scene_layout);
        let uniform = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("render_mesh scene"),
            size: std::mem::size_of::<SceneUniform>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let shadow_map = texture(
            device,
            "render_mesh shadow map",
            SHADOW_MAP_SIZE,
            1,
            DEPTH_FORMAT,
            wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::TEXTURE_BINDING,
        );
        let shadow_view = shadow_map.create_view(&Default::default());
        let sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("render_mesh shadow"),
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            compare: Some(wgpu::CompareFunction::LessEqual),
            ..Default::default()
        });
        let shadow_bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("render_mesh shadow"),
            layout: shadow_layout,
            entries: &[wgpu::BindGroupEntry {
                binding: 0,
                resource: uniform.as_entire_binding(),
            }],
        });
        let scene_bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("render_mesh scene"),
            layout: scene_layout,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: uniform.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: wgpu::BindingResource::TextureView(&shadow_view),
                },
                wgpu::BindGroupEntry {
                    binding: 2,
                    resource: wgpu::BindingResource::Sampler(&sampler),
                },
            ],
        });
        Bindings {
            uniform,
            shadow_view,
            shadow_bind_group,
            scene_bind_group,
        }
    }
}

/// One tile size's targets: multisampled colour and depth, the resolved colour and the
/// buffer it is copied to for reading (rows padded to wgpu's copy alignment).
struct Targets {
    color_view: wgpu::TextureView,
    depth_view: wgpu::TextureView,
    resolved: wgpu::Texture,
    resolved_view: wgpu::TextureView,
    readback: wgpu::Buffer,
    padded_row: u32,
}

impl Targets {
    fn new(device: &wgpu::Device, size: u32) -> Targets {
        let attachment = wgpu::TextureUsages::RENDER_ATTACHMENT;
        let color = texture(
            device,
            "render_mesh colour",
            size,
            SAMPLES,
            COLOR_FORMAT,
            attachment,
        );
        let depth_target = texture(
            device,
            "render_mesh depth",
            size,
            SAMPLES,
            DEPTH_FORMAT,
            attachment,
        );
        let resolved = texture(
            device,
            "render_mesh resolved",
            size,
            1,
            COLOR_FORMAT,
            attachment | wgpu::TextureUsages::COPY_SRC,
        );
        let padded_row = (4 * size).next_multiple_of(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT);
        let readback = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("render_mesh readback"),
            size: padded_row as u64 * size as u64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        Targets {
            color_view: color.create_view(&Default::default()),
            depth_view: depth_target.create_view(&Default::default()),
            resolved_view: resolved.create_view(&Default::default()),
            resolved,
            readback,
            padded_row,
        }
    }
}

impl<'g> MeshRenderer<'g> {
    fn new(gpu: &'g Gpu, size: u32) -> Result<Self> {
        let device = gpu.device();
        let max = gpu.limits().max_texture_dimension_2d;
        if size > max || SHADOW_MAP_SIZE > max {
            return Err(Error::gpu_kind(
                GpuError::Limit,
                format!(
                    "a {size}-pixel tile (and a {SHADOW_MAP_SIZE}-pixel shadow map) exceeds the \
                 device's {max}-pixel texture limit"
                ),
            ));
        }
        scoped(device, "creating the mesh render pipelines", || {
            let pipelines = Pipelines::new(device);
            let bindings = Bindings::new(device, &pipelines);
            let targets = Targets::new(device, size);
            MeshRenderer {
                gpu,
                size,
                shadow_pipeline: pipelines.shadow,
                mesh_pipeline: pipelines.mesh,
                ground_pipeline: pipelines.ground,
                uniform: bindings.uniform,
                shadow_bind_group: bindings.shadow_bind_group,
                scene_bind_group: bindings.scene_bind_group,
                shadow_view: bindings.shadow_view,
                color_view: targets.color_view,
                depth_view: targets.depth_view,
                resolved_view: targets.resolved_view,
                resolved: targets.resolved,
                readback: targets.readback,
                padded_row: targets.padded_row,
            }
        })
    }

    /// Upload `mesh` (validated by the caller) relative to its bounding-box centre.
    fn upload(&self, mesh: &Mesh) -> Result<Uploaded> {
        let (lo, hi) = mesh
            .bounds()
            .ok_or_else(|| Error::input("mesh has no vertices"))?;
        let center = 0.5 * (lo + hi);
        let radius = mesh
            .positions
            .iter()
            .map(|&p| (p - center).length())
            .fold(0.0, f64::max);
        let vertices: Vec<[f32; 3]> = mesh
            .positions
            .iter()
            .map(|&p| (p - center).as_vec3().to_array())
            .collect();
        let indices: Vec<u32> = mesh.triangles.iter().flatten().copied().collect();
        let vertex_bytes: &[u8] = bytemuck::cast_slice(&vertices);
        let index_bytes: &[u8] = bytemuck::cast_slice(&indices);
        let (vertices, indices) = upload_mesh_buffers(
            self.gpu.device(),
            self.gpu.queue(),
            "render_mesh",
            vertex_bytes,
            index_bytes,
            wgpu::BufferUsages::empty(),
            mesh.num_vertices(),
            mesh.num_triangles(),
        )?;
        Ok(Uploaded {
            vertices,
            indices,
            index_count: mesh.triangles.len() as u32 * 3,
            center,
            radius,
            floor: lo.y - center.y,
        })
    }

    /// The scene uniform for `view` of `mesh`, in the mesh's centred frame.
    fn scene(&self, mesh: &Uploaded, view: &View) -> SceneUniform {
        let r = mesh.radius;
        let to_centred = DMat4::from_translation(mesh.center);
        let view_proj = view.view_proj() * to_centred;
        // an orthographic light covering the bounding sphere
        let light_up = if view.key_light.y.abs() > 0.99 {
            DVec3::Z
        } else {
            DVec3::Y
        };
        let half = 1.02 * r;
        let light_view_proj = DMat4::orthographic_rh(-half, half, -half, half, r, 5.0 * r)
            * DMat4::look_at_rh(3.0 * r * view.key_light, DVec3::ZERO, light_up);
        let v4 = |v: DVec3, w: f32| [v.x as f32, v.y as f32, v.z as f32, w];
        let bg = BACKGROUND.map(|c| c as f32);
        SceneUniform {
            view_proj: view_proj.as_mat4().to_cols_array_2d(),
            light_view_proj: light_view_proj.as_mat4().to_cols_array_2d(),
            eye: v4(view.eye - mesh.center, 1.0),
            key_dir: v4(view.key_light, 0.0),
            fill_dir: v4(view.fill_light, 0.0),
            // just under the lowest point, so a flat bottom does not fight the ground
            ground: [
                (mesh.floor - 2e-3 * r) as f32,
                (3.0 * r) as f32,
                (1.5 * r) as f32,
                (3.0 * r) as f32,
            ],
            base_color: [BASE_COLOR[0], BASE_COLOR[1], BASE_COLOR[2], 1.0],
            background: [bg[0], bg[1], bg[2], 1.0],
            shadow: [
                1.0 / SHADOW_MAP_SIZE as f32,
                (4.0 * half / SHADOW_MAP_SIZE as f64) as f32,
                0.45,
                0.0,
            ],
        }
    }

    /// Render one view of an uploaded mesh and read it back.
    fn render(&self, mesh: &Uploaded, view: &View) -> Result<Image> {
        let device = self.gpu.device();
        let queue = self.gpu.queue();
        let scene = self.scene(mesh, view);
        let rendered = scoped(device, "rendering the mesh", || {
            queue.write_buffer(&self.uniform, 0, bytemuck::bytes_of(&scene));
            let mut encoder = device.create_command_encoder(&Default::default());
            {
                let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                    label: Some("render_mesh shadow"),
                    depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                        view: &self.shadow_view,
                        depth_ops: Some(wgpu::Operations {
                            load: wgpu::LoadOp::Clear(1.0),
                            store: wgpu::StoreOp::Store,
                        }),
                        stencil_ops: None,
                    }),
                    ..Default::default()
                });
                pass.set_pipeline(&self.shadow_pipeline);
                pass.set_bind_group(0, &self.shadow_bind_group, &[]);
                pass.set_vertex_buffer(0, mesh.vertices.slice(..));
                pass.set_index_buffer(mesh.indices.slice(..), wgpu::IndexFormat::Uint32);
                pass.draw_indexed(0..mesh.index_count, 0, 0..1);
            }
            {
                let [r, g, b] = BACKGROUND;
                let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                    label: Some("render_mesh scene"),
                    color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                        view: &self.color_view,
                        depth_slice: None,
                        resolve_target: Some(&self.resolved_view),
                        ops: wgpu::Operations {
                            load: wgpu::LoadOp::Clear(wgpu::Color { r, g, b, a: 1.0 }),
                            store: wgpu::StoreOp::Discard,
                        },
                    })],
                    depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                        view: &self.depth_view,
                        depth_ops: Some(wgpu::Operations {
                            load: wgpu::LoadOp::Clear(1.0),
                            store: wgpu::StoreOp::Discard,
                        }),
                        stencil_ops: None,
                    }),
                    ..Default::default()
                });
                pass.set_bind_group(0, &self.scene_bind_group, &[]);
                pass.set_pipeline(&self.ground_pipeline);
                pass.draw(0..6, 0..1);
                pass.set_pipeline(&self.mesh_pipeline);
                pass.set_vertex_buffer(0, mesh.vertices.slice(..));
                pass.set_index_buffer(mesh.indices.slice(..), wgpu::IndexFormat::Uint32);
                pass.draw_indexed(0..mesh.index_count, 0, 0..1);
            }
            encoder.copy_texture_to_buffer(
                wgpu::TexelCopyTextureInfo {
                    texture: &self.resolved,
                    mip_level: 0,
                    origin: wgpu::Origin3d::ZERO,
                    aspect: wgpu::TextureAspect::All,
                },
                wgpu::TexelCopyBufferInfo {
                    buffer: &self.readback,
                    layout: wgpu::TexelCopyBufferLayout {
                        offset: 0,
                        bytes_per_row: Some(self.padded_row),
                        rows_per_image: Some(self.size),
                    },
                },
                wgpu::Extent3d {
                    width: self.size,
                    height: self.size,
                    depth_or_array_layers: 1,
                },
            );
            queue.submit([encoder.finish()])
        })?;
        self.read_back(rendered)
    }

    /// Wait for the submitted frame and copy its rows out of the padded readback buffer.
    fn read_back(&self, rendered: wgpu::SubmissionIndex) -> Result<Image> {
        let (tx, rx) = std::sync::mpsc::channel();
        self.readback
            .slice(..)
            .map_async(wgpu::MapMode::Read, move |r| {
                let _ = tx.send(r);
            });
        self.gpu
            .device()
            .poll(wgpu::PollType::Wait {
                submission_index: Some(rendered),
                timeout: None,
            })
            .map_err(|e| Error::gpu(format!("waiting for the mesh render: {e}")))?;
        rx.recv()
            .map_err(|_| Error::gpu("the render readback callback never ran"))?
            .map_err(|e| Error::gpu(format!("mapping the render readback buffer: {e}")))?;
        let row = 4 * self.size as usize;
        let mut rgba = Vec::with_capacity(row * self.size as usize);
        {
            let view = self
                .readback
                .get_mapped_range(..)
                .map_err(|e| Error::gpu(format!("reading the render readback buffer: {e}")))?;
            for y in 0..self.size as usize {
                let start = y * self.padded_row as usize;
                rgba.extend_from_slice(&view[start..start + row]);
            }
        }
        self.readback.unmap();
        Image::from_rgba(self.size, self.size, rgba)
    }
}
