//! qemesh in a windowed host: an eframe app (egui on wgpu 30) that generates watertight
//! meshes on the app's own wgpu device and draws them inside egui's render pass.
//!
//! - a category picker, a seed, Generate and Cancel buttons and a progress bar;
//! - generation runs as a [`qemesh::GenerationJob`]: the UI keeps redrawing meanwhile;
//! - the mesh is drawn by a paint callback with its own pipeline (Lambert shading, depth
//!   test in egui's depth buffer); drag to orbit, scroll to zoom.
//!
//! `cargo run --release` in examples/eframe_host. With `QEMESH_EFRAME_AUTOTEST=shot.png`
//! it drives itself as a person would: Generate, Cancel at the second denoising step,
//! Generate again, wait for the mesh, take a screenshot of the window into `shot.png`,
//! print what it saw (`autotest:` lines) and close. tests/example_eframe.rs runs that under
//! Xvfb on lavapipe.
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use eframe::egui;
use eframe::egui_wgpu::{self, wgpu};
use qemesh::{
    Error, GenerateOptions, GenerationJob, Generator, Mesh, MeshBuffers, Sampler, Spacing, Stage,
    Weights,
};

/// The mesh's colour (linear RGB), which the autotest looks for in the screenshot.
const MESH_COLOR: [f32; 3] = [0.95, 0.45, 0.08];

const SHADER: &str = r#"
struct View { mvp: mat4x4<f32>, rotation: mat4x4<f32>, color: vec4<f32> };
@group(0) @binding(0) var<uniform> view: View;
struct Out { @builtin(position) position: vec4<f32>, @location(0) normal: vec3<f32> };
@vertex fn vs(@location(0) p: vec3<f32>, @location(1) n: vec3<f32>) -> Out {
    var o: Out;
    o.position = view.mvp * vec4<f32>(p, 1.0);
    o.normal = (view.rotation * vec4<f32>(n, 0.0)).xyz;
    return o;
}
@fragment fn fs(i: Out) -> @location(0) vec4<f32> {
    // a light over the viewer's right shoulder, and some ambient
    let light = normalize(vec3<f32>(0.4, 0.6, 1.0));
    let lambert = max(dot(normalize(i.normal), light), 0.0);
    return vec4<f32>(view.color.rgb * (0.35 + 0.65 * lambert), 1.0);
}
"#;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ViewUniform {
    mvp: [[f32; 4]; 4],
    rotation: [[f32; 4]; 4],
    color: [f32; 4],
}

/// What the paint callback draws with; kept in egui-wgpu's callback resources.
struct MeshRenderer {
    pipeline: wgpu::RenderPipeline,
    uniform: wgpu::Buffer,
    bind_group: wgpu::BindGroup,
    mesh: Option<MeshBuffers>,
}

impl MeshRenderer {
    fn new(rs: &egui_wgpu::RenderState, depth: wgpu::TextureFormat) -> MeshRenderer {
        let device = &rs.device;
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("mesh"),
            source: wgpu::ShaderSource::Wgsl(SHADER.into()),
        });
        let uniform = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("mesh view"),
            size: std::mem::size_of::<ViewUniform>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("mesh view"),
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
        let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("mesh view"),
            layout: &layout,
            entries: &[wgpu::BindGroupEntry {
                binding: 0,
                resource: uniform.as_entire_binding(),
            }],
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("mesh"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("mesh"),
            layout: Some(&pipeline_layout),
            vertex: wgpu::VertexState {
                module: &module,
                entry_point: Some("vs"),
                compilation_options: Default::default(),
                buffers: &[Some(MeshBuffers::vertex_layout())],
            },
            fragment: Some(wgpu::FragmentState {
                module: &module,
                entry_point: Some("fs"),
                compilation_options: Default::default(),
                targets: &[Some(rs.target_format.into())],
            }),
            primitive: wgpu::PrimitiveState {
                cull_mode: Some(wgpu::Face::Back),
                ..Default::default()
            },
            depth_stencil: Some(wgpu::DepthStencilState {
                format: depth,
                depth_write_enabled: Some(true),
                depth_compare: Some(wgpu::CompareFunction::Less),
                stencil: Default::default(),
                bias: Default::default(),
            }),
            multisample: Default::default(),
            multiview_mask: None,
            cache: None,
        });
        MeshRenderer {
            pipeline,
            uniform,
            bind_group,
            mesh: None,
        }
    }
}

/// One frame's draw of the mesh: the camera of this frame.
struct MeshCallback {
    view: ViewUniform,
}

impl egui_wgpu::CallbackTrait for MeshCallback {
    fn prepare(
        &self,
        _device: &wgpu::Device,
        queue: &wgpu::Queue,
        _screen: &egui_wgpu::ScreenDescriptor,
        _encoder: &mut wgpu::CommandEncoder,
        resources: &mut egui_wgpu::CallbackResources,
    ) -> Vec<wgpu::CommandBuffer> {
        if let Some(r) = resources.get::<MeshRenderer>() {
            queue.write_buffer(&r.uniform, 0, bytemuck::bytes_of(&self.view));
        }
        Vec::new()
    }

    fn paint(
        &self,
        _info: egui::PaintCallbackInfo,
        pass: &mut wgpu::RenderPass<'static>,
        resources: &egui_wgpu::CallbackResources,
    ) {
        let Some(r) = resources.get::<MeshRenderer>() else {
            return;
        };
        let Some(mesh) = &r.mesh else { return };
        pass.set_pipeline(&r.pipeline);
        pass.set_bind_group(0, &r.bind_group, &[]);
        pass.set_vertex_buffer(0, mesh.vertex.slice(..));
        pass.set_index_buffer(mesh.index.slice(..), MeshBuffers::INDEX_FORMAT);
        pass.draw_indexed(0..mesh.index_count, 0, 0..1);
    }
}

/// The self-driving mode of `QEMESH_EFRAME_AUTOTEST`.
#[derive(Debug, PartialEq)]
enum Auto {
    Start,
    /// A job to cancel once it reaches its second denoising step.
    CancelMidway,
    /// The real generation.
    Generating,
    /// The mesh has been drawn this many frames.
    Drawn(u32),
    Screenshot,
    Done,
    /// The window was asked to close.
    Closing,
}

struct App {
    generator: Generator,
    render_state: egui_wgpu::RenderState,
    categories: Vec<String>,
    category: usize,
    seed: u64,
    steps: usize,
    job: Option<GenerationJob<Mesh>>,
    started: Instant,
    status: String,
    mesh_summary: Option<String>,
    yaw: f32,
    pitch: f32,
    distance: f32,
    frames: u64,
    frames_while_generating: u64,
    auto: Option<(PathBuf, Auto)>,
    cancel_sent: bool,
    shot: Arc<Mutex<Option<Arc<egui::ColorImage>>>>,
}

impl App {
    fn new(cc: &eframe::CreationContext<'_>) -> Result<App, DynError> {
        let rs = cc
            .wgpu_render_state
            .clone()
            .ok_or("eframe started without its wgpu renderer")?;
        let info = rs.adapter.get_info();
        eprintln!("host device: {} ({:?})", info.name, info.backend);
        // qemesh on the host's own device and queue
        let generator = Generator::load(&rs.device, &rs.queue, Weights::Default)?;
        let depth = wgpu::TextureFormat::Depth24Plus;
        let renderer = MeshRenderer::new(&rs, depth);
        rs.renderer.write().callback_resources.insert(renderer);
        let auto = std::env::var_os("QEMESH_EFRAME_AUTOTEST")
            .filter(|v| !v.is_empty())
            .map(|p| (PathBuf::from(p), Auto::Start));
        let steps = std::env::var("QEMESH_EFRAME_STEPS")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(25);
        Ok(App {
            categories: generator.categories().to_vec(),
            generator,
            render_state: rs,
            category: 0,
            seed: 7,
            steps,
            job: None,
            started: Instant::now(),
            status: "ready".into(),
            mesh_summary: None,
            yaw: 0.6,
            pitch: 0.35,
            distance: 3.2,
            frames: 0,
            frames_while_generating: 0,
            auto,
            cancel_sent: false,
            shot: Arc::default(),
        })
    }

    fn options(&self) -> GenerateOptions {
        let o = GenerateOptions::default().with_sampler(Sampler::Ddim {
            steps: self.steps,
            eta: 0.0,
            spacing: Spacing::Leading,
        });
        match self.categories.get(self.category) {
            Some(c) => o.with_category(c.clone()),
            None => o,
        }
    }

    fn generate(&mut self) {
        self.job = Some(self.generator.spawn(self.seed, &self.options()));
        self.started = Instant::now();
        self.status = "generating".into();
    }

    /// Take a finished job's mesh into the renderer.
    fn poll_job(&mut self) {
        let Some(job) = &mut self.job else { return };
        let Some(result) = job.try_take() else {
            self.frames_while_generating += 1;
            return;
        };
        self.job = None;
        let seconds = self.started.elapsed().as_secs_f64();
        match result.and_then(|mesh| Ok((self.generator.upload(&mesh)?, mesh))) {
            Ok((buffers, mesh)) => {
                let summary = format!(
                    "{} vertices, {} triangles, valid solid {}",
                    mesh.vertex_count(),
                    mesh.triangle_count(),
                    mesh.valid
                );
                self.status = format!("done in {seconds:.1} s");
                if self.auto.is_some() {
                    println!("autotest: mesh {summary}");
                }
                self.mesh_summary = Some(summary);
                let mut r = self.render_state.renderer.write();
                if let Some(renderer) = r.callback_resources.get_mut::<MeshRenderer>() {
                    renderer.mesh = Some(buffers);
                }
            }
            Err(Error::Cancelled) => {
                self.status = "cancelled".into();
                if self.auto.is_some() {
                    println!("autotest: cancelled after {seconds:.1} s");
                }
            }
            Err(e) => self.status = format!("error: {e}"),
        }
    }

    /// One step of the self-driving mode, once per frame.
    fn drive(&mut self, ctx: &egui::Context) {
        let Some((path, state)) = &self.auto else {
            return;
        };
        let path = path.clone();
        let next = match state {
            Auto::Start => {
                self.generate();
                Some(Auto::CancelMidway)
            }
            Auto::CancelMidway => match &self.job {
                Some(job) => {
                    let p = job.progress();
                    if p.stage == Stage::Denoising && p.step >= 2 && !self.cancel_sent {
                        println!("autotest: cancel at step {} of {}", p.step, p.steps);
                        job.cancel();
                        self.cancel_sent = true;
                    }
                    None
                }
                // the cancelled job has been taken: the generator must still work
                None if self.status == "cancelled" => {
                    self.generate();
                    Some(Auto::Generating)
                }
                None => {
                    println!("autotest: the first job ended with {:?}", self.status);
                    Some(Auto::Done)
                }
            },
            Auto::Generating if self.job.is_none() => Some(match self.mesh_summary {
                Some(_) => Auto::Drawn(0),
                None => {
                    println!("autotest: no mesh: {}", self.status);
                    Auto::Done
                }
            }),
            Auto::Generating => None,
            Auto::Drawn(n) if *n >= 3 => {
                let slot = self.shot.clone();
                let ctx2 = ctx.clone();
                ctx.request_screenshot(move |image| {
                    *slot.lock().unwrap() = Some(image);
                    ctx2.request_repaint();
                });
                Some(Auto::Screenshot)
            }
            Auto::Drawn(n) => Some(Auto::Drawn(n + 1)),
            Auto::Screenshot => match self.shot.lock().unwrap().take() {
                Some(image) => {
                    let rgba: Vec<u8> = image.pixels().iter().flat_map(|c| c.to_array()).collect();
                    let [w, h] = image.resolution();
                    let saved = save_png(&path, w as u32, h as u32, &rgba);
                    match saved {
                        Ok(()) => println!("autotest: screenshot {} ({w}x{h})", path.display()),
                        Err(e) => println!("autotest: screenshot failed: {e}"),
                    }
                    Some(Auto::Done)
                }
                None => None,
            },
            Auto::Done => {
                println!(
                    "autotest: frames {}, frames while generating {}",
                    self.frames, self.frames_while_generating
                );
                ctx.send_viewport_cmd(egui::ViewportCommand::Close);
                Some(Auto::Closing)
            }
            Auto::Closing => None,
        };
        if let Some(n) = next {
            self.auto.as_mut().expect("checked above").1 = n;
        }
    }

    fn camera(&self, aspect: f32) -> ViewUniform {
        use glam::{Mat4, Vec3};
        let rotation = Mat4::from_rotation_x(self.pitch) * Mat4::from_rotation_y(self.yaw);
        let view = Mat4::from_translation(Vec3::new(0.0, 0.0, -self.distance)) * rotation;
        let projection = Mat4::perspective_rh(0.7, aspect.max(1e-3), 0.1, 20.0);
        ViewUniform {
            mvp: (projection * view).to_cols_array_2d(),
            rotation: rotation.to_cols_array_2d(),
            color: [MESH_COLOR[0], MESH_COLOR[1], MESH_COLOR[2], 1.0],
        }
    }
}

impl eframe::App for App {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        self.frames += 1;
        let ctx = ui.ctx().clone();
        self.poll_job();
        self.drive(&ctx);
        egui::Panel::top("controls").show(ui, |ui| {
            ui.horizontal(|ui| {
                let running = self.job.is_some();
                ui.add_enabled_ui(!running, |ui| {
                    egui::ComboBox::from_label("category")
                        .selected_text(
                            self.categories
                                .get(self.category)
                                .map_or("any", String::as_str),
                        )
                        .show_ui(ui, |ui| {
                            for (i, c) in self.categories.iter().enumerate() {
                                ui.selectable_value(&mut self.category, i, c);
                            }
                        });
                    ui.label("seed");
                    ui.add(egui::DragValue::new(&mut self.seed));
                    ui.label("steps");
                    ui.add(egui::DragValue::new(&mut self.steps).range(1..=200));
                });
                if ui
                    .add_enabled(!running, egui::Button::new("Generate"))
                    .clicked()
                {
                    self.generate();
                }
                if ui
                    .add_enabled(running, egui::Button::new("Cancel"))
                    .clicked()
                {
                    if let Some(job) = &self.job {
                        job.cancel();
                    }
                }
                match &self.job {
                    Some(job) => {
                        let p = job.progress();
                        let text = match p.stage {
                            Stage::Denoising => format!("denoising {}/{}", p.step, p.steps),
                            other => format!("{other:?}").to_lowercase(),
                        };
                        ui.add(egui::ProgressBar::new(p.fraction() as f32).text(text));
                    }
                    None => {
                        ui.label(&self.status);
                    }
                }
            });
            if let Some(s) = &self.mesh_summary {
                ui.label(s);
            }
            ui.label(format!("frames drawn: {}", self.frames));
        });
        egui::CentralPanel::default().show(ui, |ui| {
            let (rect, response) = ui.allocate_exact_size(ui.available_size(), egui::Sense::drag());
            let drag = response.drag_delta();
            self.yaw += drag.x * 0.01;
            self.pitch = (self.pitch + drag.y * 0.01).clamp(-1.5, 1.5);
            if response.hovered() {
                let scroll = ui.input(|i| i.smooth_scroll_delta.y);
                self.distance = (self.distance * (1.0 - scroll * 0.002)).clamp(1.2, 10.0);
            }
            let view = self.camera(rect.width() / rect.height());
            ui.painter().add(egui_wgpu::Callback::new_paint_callback(
                rect,
                MeshCallback { view },
            ));
        });
        // keep drawing while a job runs (the progress bar) and while the autotest drives
        if self.job.is_some() || self.auto.is_some() {
            ctx.request_repaint();
        }
    }
}

type DynError = Box<dyn std::error::Error + Send + Sync>;

/// Write an RGBA image as a PNG, through a temporary file renamed into place.
fn save_png(path: &std::path::Path, w: u32, h: u32, rgba: &[u8]) -> Result<(), DynError> {
    let tmp = path.with_extension("png.tmp");
    {
        let file = std::io::BufWriter::new(std::fs::File::create(&tmp)?);
        let mut encoder = png::Encoder::new(file, w, h);
        encoder.set_color(png::ColorType::Rgba);
        encoder.set_depth(png::BitDepth::Eight);
        encoder.write_header()?.write_image_data(rgba)?;
    }
    std::fs::rename(&tmp, path)?;
    Ok(())
}

fn main() -> Result<(), DynError> {
    let options = eframe::NativeOptions {
        viewport: egui::ViewportBuilder::default()
            .with_inner_size([720.0, 560.0])
            .with_title("qemesh"),
        depth_buffer: 24,
        renderer: eframe::Renderer::Wgpu,
        ..Default::default()
    };
    eframe::run_native(
        "qemesh",
        options,
        Box::new(|cc| Ok(Box::new(App::new(cc)?) as Box<dyn eframe::App>)),
    )?;
    Ok(())
}
