//! A small self-contained raw-wgpu harness for the conv3d / matmul / upsample / FMA
//! kernels: device creation, pipelines with specialization constants, buffers, and the
//! dispatch sequences (with their workgroup-count formulas) that the engine's launchers
//! will reproduce. Shared by tests/kernels_raw.rs and benches/kernels_raw.rs.

use super::reference::{Conv3dShape, MatmulShape};
use wgpu::util::DeviceExt;

pub const CONV3D_WGSL: &str =
    include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/shaders/conv3d.wgsl"));
pub const MATMUL_WGSL: &str =
    include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/shaders/matmul.wgsl"));
pub const UPSAMPLE_WGSL: &str = include_str!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/shaders/upsample.wgsl"
));
pub const FMA_WGSL: &str = include_str!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/shaders/fma_ceiling.wgsl"
));

/// Invocations per workgroup of the 1-D entry points (the `WG` override's default).
pub const WG: u32 = 64;
const MAX_GROUPS_PER_DIM: u32 = 65535;
/// Channel block of the conv3d GEMM-like entry points (CO_TILE in conv3d.wgsl).
pub const CO_TILE: usize = 8;
/// z positions per invocation of forward / backward-input (Z_TILE in conv3d.wgsl).
pub const Z_TILE: usize = 8;
/// Output-channel block of backward-weight (BWW_CO in conv3d.wgsl).
pub const BWW_CO: usize = 16;
/// Private z-window capacity (WIN_MAX in conv3d.wgsl).
const WIN_MAX: usize = 20;

pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub adapter_name: String,
    pub device_type: wgpu::DeviceType,
    timestamps: bool,
    pub conv3d: wgpu::ShaderModule,
    pub matmul: wgpu::ShaderModule,
    pub upsample: wgpu::ShaderModule,
    pub fma: wgpu::ShaderModule,
}

pub struct Dispatch {
    pub pipeline: wgpu::ComputePipeline,
    pub bind: wgpu::BindGroup,
    pub groups: [u32; 3],
}

/// Workgroup counts covering `invocations` flat invocations of a `wg`-wide entry point:
/// x = min(n, 65535), y = ceil(n / x) with n = ceil(invocations / wg). The shaders
/// rebuild the flat index as (wid.y * nwg.x + wid.x) * wg + local index.
pub fn groups_for(invocations: usize, wg: u32) -> [u32; 3] {
    let n = invocations.div_ceil(wg as usize).max(1) as u32;
    let x = n.min(MAX_GROUPS_PER_DIM);
    [x, n.div_ceil(x), 1]
}

impl Gpu {
    /// The first adapter wgpu offers (honours WGPU_BACKEND), with its own limits and the
    /// timestamp feature when present.
    pub fn new() -> Gpu {
        let instance =
            wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions::default()))
            .expect("no wgpu adapter: install a Vulkan driver (on CPU-only Debian/Ubuntu: mesa-vulkan-drivers, Mesa 25+)");
        let info = adapter.get_info();
        let wanted =
            wgpu::Features::TIMESTAMP_QUERY | wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES;
        let features = adapter.features() & wanted;
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("kernels_raw"),
            required_features: features,
            required_limits: adapter.limits(),
            ..Default::default()
        }))
        .expect("request_device failed");
        let checked = std::env::var_os("QEMESH_UNCHECKED_SHADERS").is_none();
        let module = |label: &str, src: &str| {
            let desc = wgpu::ShaderModuleDescriptor {
                label: Some(label),
                source: wgpu::ShaderSource::Wgsl(src.into()),
            };
            if checked {
                device.create_shader_module(desc)
            } else {
                // SAFETY: every index in these kernels is clamped or guarded in WGSL (the
                // tests cover odd sizes on every entry point), so dropping wgpu's injected
                // bounds checks cannot read or write out of bounds; Measured on Mesa 25 lavapipe it did not help (forward
                // slower), so checked modules are the default; QEMESH_UNCHECKED_SHADERS=1 opts in.
                unsafe {
                    device
                        .create_shader_module_trusted(desc, wgpu::ShaderRuntimeChecks::unchecked())
                }
            }
        };
        Gpu {
            conv3d: module("conv3d", CONV3D_WGSL),
            matmul: module("matmul", MATMUL_WGSL),
            upsample: module("upsample", UPSAMPLE_WGSL),
            fma: module("fma_ceiling", FMA_WGSL),
            adapter_name: format!(
                "{} ({:?}, {:?}, {})",
                info.name, info.device_type, info.backend, info.driver_info
            ),
            device_type: info.device_type,
            timestamps: features.contains(wgpu::Features::TIMESTAMP_QUERY),
            device,
            queue,
        }
    }

    pub fn pipeline(
        &self,
        module: &wgpu::ShaderModule,
        entry: &str,
        constants: &[(&str, f64)],
    ) -> wgpu::ComputePipeline {
        self.device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(entry),
                layout: None,
                module,
                entry_point: Some(entry),
                compilation_options: wgpu::PipelineCompilationOptions {
                    constants,
                    zero_initialize_workgroup_memory: false,
                },
                cache: None,
            })
    }

    pub fn upload(&self, data: &[f32]) -> wgpu::Buffer {
        let bytes: &[u8] = if data.is_empty() {
            &[0; 4]
        } else {
            bytemuck::cast_slice(data)
        };
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: None,
                contents: bytes,
                usage: wgpu::BufferUsages::STORAGE
                    | wgpu::BufferUsages::COPY_SRC
                    | wgpu::BufferUsages::COPY_DST,
            })
    }

    pub fn zeros(&self, len: usize) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: None,
            size: (len.max(1) * 4) as u64,
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_SRC
                | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    pub fn uniform<T: bytemuck::Pod>(&self, value: &T) -> wgpu::Buffer {
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: None,
                contents: bytemuck::bytes_of(value),
                usage: wgpu::BufferUsages::UNIFORM,
            })
    }

    /// Bind group 0 with `buffers[i]` at binding i.
    pub fn dispatch(
        &self,
        pipeline: wgpu::ComputePipeline,
        buffers: &[&wgpu::Buffer],
        groups: [u32; 3],
    ) -> Dispatch {
        let entries: Vec<wgpu::BindGroupEntry> = buffers
            .iter()
            .enumerate()
            .map(|(i, b)| wgpu::BindGroupEntry {
                binding: i as u32,
                resource: b.as_entire_binding(),
            })
            .collect();
        let bind = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout: &pipeline.get_bind_group_layout(0),
            entries: &entries,
        });
        Dispatch {
            pipeline,
            bind,
            groups,
        }
    }

    pub fn download(&self, buffer: &wgpu::Buffer, len: usize) -> Vec<f32> {
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: None,
            size: (len.max(1) * 4) as u64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(buffer, 0, &staging, 0, (len.max(1) * 4) as u64);
        self.queue.submit([enc.finish()]);
        staging.map_async(wgpu::MapMode::Read, .., |r| r.expect("map failed"));
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .expect("poll failed");
        let view = staging.get_mapped_range(..).expect("mapped range");
        bytemuck::cast_slice::<u8, f32>(&view)[..len].to_vec()
    }

    fn encode(
        &self,
        dispatches: &[Dispatch],
        reps: usize,
        ts: Option<&wgpu::QuerySet>,
    ) -> wgpu::CommandBuffer {
        let mut enc = self.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: None,
                timestamp_writes: ts.map(|q| wgpu::ComputePassTimestampWrites {
                    query_set: q,
                    beginning_of_pass_write_index: Some(0),
                    end_of_pass_write_index: Some(1),
                }),
            });
            for _ in 0..reps {
                for d in dispatches {
                    pass.set_pipeline(&d.pipeline);
                    pass.set_bind_group(0, &d.bind, &[]);
                    pass.dispatch_workgroups(d.groups[0], d.groups[1], d.groups[2]);
                }
            }
        }
        enc.finish()
    }

    /// Records the dispatches into one pass, submits and waits.
    pub fn run(&self, dispatches: &[Dispatch]) {
        self.queue.submit([self.encode(dispatches, 1, None)]);
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .expect("poll failed");
    }

    /// Seconds per repetition of the sequence, `reps` repetitions in one pass after a
    /// warm-up run; GPU timestamps around the pass when the adapter has them, otherwise
    /// wall clock around submit + wait.
    /// The best of three such batches is returned: the machine is shared, and the
    /// fastest batch is the one least disturbed by other processes.
    pub fn time(&self, dispatches: &[Dispatch], reps: usize) -> f64 {
        self.run(dispatches);
        (0..3)
            .map(|_| self.time_once(dispatches, reps))
            .fold(f64::INFINITY, f64::min)
    }

    /// Process CPU seconds (user + system, all threads) per repetition of the sequence:
    /// on a CPU adapter such as lavapipe this is insensitive to other processes sharing
    /// the cores, which makes it the better signal for comparing kernel variants.
    pub fn cpu_time(&self, dispatches: &[Dispatch], reps: usize) -> Option<f64> {
        self.run(dispatches);
        let before = process_cpu_seconds()?;
        self.queue.submit([self.encode(dispatches, reps, None)]);
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .expect("poll failed");
        Some((process_cpu_seconds()? - before) / reps as f64)
    }

    fn time_once(&self, dispatches: &[Dispatch], reps: usize) -> f64 {
        if self.timestamps {
            let qs = self.device.create_query_set(&wgpu::QuerySetDescriptor {
                label: None,
                ty: wgpu::QueryType::Timestamp,
                count: 2,
            });
            let resolve = self.device.create_buffer(&wgpu::BufferDescriptor {
                label: None,
                size: 16,
                usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            });
            let read = self.device.create_buffer(&wgpu::BufferDescriptor {
                label: None,
                size: 16,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            let pass = self.encode(dispatches, reps, Some(&qs));
            let mut enc = self.device.create_command_encoder(&Default::default());
            enc.resolve_query_set(&qs, 0..2, &resolve, 0);
            enc.copy_buffer_to_buffer(&resolve, 0, &read, 0, 16);
            self.queue.submit([pass, enc.finish()]);
            read.map_async(wgpu::MapMode::Read, .., |r| r.expect("map failed"));
            self.device
                .poll(wgpu::PollType::wait_indefinitely())
                .expect("poll failed");
            let view = read.get_mapped_range(..).expect("mapped range");
            let t: &[u64] = bytemuck::cast_slice(&view);
            let ns = t[1].saturating_sub(t[0]) as f64 * self.queue.get_timestamp_period() as f64;
            if ns > 0.0 {
                return ns * 1e-9 / reps as f64;
            }
        }
        let start = std::time::Instant::now();
        self.queue.submit([self.encode(dispatches, reps, None)]);
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .expect("poll failed");
        start.elapsed().as_secs_f64() / reps as f64
    }

    /// FMA ceiling in GFLOP/s: 8 independent vec4 FMA chains per invocation.
    pub fn fma_ceiling_gflops(&self) -> f64 {
        #[repr(C)]
        #[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
        struct FmaParams {
            iterations: u32,
            invocations: u32,
            pad: [u32; 2],
        }
        let invocations = 16384usize;
        let iterations = 2048u32;
        let params = self.uniform(&FmaParams {
            iterations,
            invocations: invocations as u32,
            pad: [0; 2],
        });
        let sink = self.zeros(invocations);
        let d = self.dispatch(
            self.pipeline(&self.fma, "fma_ceiling", &[]),
            &[&params, &sink],
            groups_for(invocations, WG),
        );
        let secs = self.time(&[d], 1);
        (invocations as f64 * iterations as f64 * 64.0) / secs * 1e-9
    }
}

/// Conv3dParams of conv3d.wgsl (16 u32, 64 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Conv3dParams {
    pub batch: u32,
    pub c_in: u32,
    pub c_out: u32,
    pub c_out_padded: u32,
    pub in_x: u32,
    pub in_y: u32,
    pub in_z: u32,
    pub c_in_padded: u32,
    pub out_x: u32,
    pub out_y: u32,
    pub out_z: u32,
    pub rows_per_split: u32,
    pub splits: u32,
    pub count: u32,
    pub pad: [u32; 2],
}

pub fn round_up(n: usize, m: usize) -> usize {
    n.div_ceil(m) * m
}

/// Largest z window (WIN_MAX in conv3d.wgsl) the forward and backward-input need.
pub fn conv_window_problem(shape: &Conv3dShape) -> Option<String> {
    let (k, s, p) = (shape.kernel, shape.stride, shape.pad);
    let forward = (Z_TILE - 1) * s + k;
    let lo = (p + s * k + 1 - k) as isize / s as isize - k as isize;
    let hi = ((Z_TILE - 1 + p) / s) as isize;
    let backward = (hi - lo + 1) as usize;
    if !(1..=4).contains(&k) || !(1..=2).contains(&s) || forward > WIN_MAX || backward > WIN_MAX {
        return Some(format!(
            "conv3d kernel {k} stride {s} pad {p} is outside the supported set"
        ));
    }
    None
}

impl Conv3dParams {
    pub fn new(shape: &Conv3dShape) -> Self {
        let o = shape.out_dims();
        Conv3dParams {
            batch: shape.batch as u32,
            c_in: shape.c_in as u32,
            c_out: shape.c_out as u32,
            c_out_padded: round_up(shape.c_out, CO_TILE) as u32,
            in_x: shape.in_dims[0] as u32,
            in_y: shape.in_dims[1] as u32,
            in_z: shape.in_dims[2] as u32,
            c_in_padded: round_up(shape.c_in, CO_TILE) as u32,
            out_x: o[0] as u32,
            out_y: o[1] as u32,
            out_z: o[2] as u32,
            ..Default::default()
        }
    }
}

fn conv_constants(shape: &Conv3dShape) -> [(&'static str, f64); 3] {
    [
        ("KSIZE", shape.kernel as f64),
        ("STRIDE", shape.stride as f64),
        ("PAD", shape.pad as f64),
    ]
}

/// Dispatches of conv3d forward: repack the weight, then the register-blocked conv.
/// y must hold shape.output_len() floats.
pub fn conv3d_forward(
    gpu: &Gpu,
    shape: &Conv3dShape,
    x: &wgpu::Buffer,
    w: &wgpu::Buffer,
    bias: &wgpu::Buffer,
    y: &wgpu::Buffer,
) -> Vec<Dispatch> {
    let c = conv_constants(shape);
    let p = Conv3dParams::new(shape);
    let params = gpu.uniform(&p);
    let taps = shape.kernel.pow(3);
    let packed_len = shape.c_in * taps * p.c_out_padded as usize;
    let packed = gpu.zeros(packed_len);
    let repack = gpu.dispatch(
        gpu.pipeline(&gpu.conv3d, "conv3d_repack_weight_forward", &c),
        &[&params, w, &packed],
        groups_for(packed_len, WG),
    );
    let o = shape.out_dims();
    // one invocation per (b, co block of 8, ox, oy, z block of Z_TILE)
    let inv =
        shape.batch * (p.c_out_padded as usize / CO_TILE) * o[0] * o[1] * o[2].div_ceil(Z_TILE);
    let fwd = gpu.dispatch(
        gpu.pipeline(&gpu.conv3d, "conv3d_forward", &c),
        &[&params, x, &packed, bias, y],
        groups_for(inv, WG),
    );
    vec![repack, fwd]
}

/// Dispatches of conv3d backward-input (gx gets shape.input_len() floats).
pub fn conv3d_backward_input(
    gpu: &Gpu,
    shape: &Conv3dShape,
    gy: &wgpu::Buffer,
    w: &wgpu::Buffer,
    gx: &wgpu::Buffer,
) -> Vec<Dispatch> {
    let c = conv_constants(shape);
    let p = Conv3dParams::new(shape);
    let params = gpu.uniform(&p);
    let taps = shape.kernel.pow(3);
    let packed_len = shape.c_out * taps * p.c_in_padded as usize;
    let packed = gpu.zeros(packed_len);
    let repack = gpu.dispatch(
        gpu.pipeline(&gpu.conv3d, "conv3d_repack_weight_backward_input", &c),
        &[&params, w, &packed],
        groups_for(packed_len, WG),
    );
    let i = shape.in_dims;
    // one invocation per (b, ci block of 8, ix, iy, z block of Z_TILE)
    let inv =
        shape.batch * (p.c_in_padded as usize / CO_TILE) * i[0] * i[1] * i[2].div_ceil(Z_TILE);
    let bwi = gpu.dispatch(
        gpu.pipeline(&gpu.conv3d, "conv3d_backward_input", &c),
        &[&params, gy, &packed, gx],
        groups_for(inv, WG),
    );
    vec![repack, bwi]
}

/// Split count of backward-weight: enough invocations to fill the device (about 16K),
/// at most one split per output row.
pub fn weight_grad_splits(shape: &Conv3dShape) -> (usize, usize) {
    let o = shape.out_dims();
    let rows = shape.batch * o[0] * o[1];
    let per_split =
        round_up(shape.c_out, CO_TILE) / CO_TILE * shape.c_in * shape.kernel * shape.kernel;
    let wanted = 16384usize.div_ceil(per_split).clamp(1, rows);
    let rows_per_split = rows.div_ceil(wanted);
    (rows.div_ceil(rows_per_split), rows_per_split)
}

/// Dispatches of conv3d backward-weight and bias gradient: pack gy channels-last, the
/// split-K weight-gradient GEMM, the reduce over splits, and the bias reduction.
pub fn conv3d_backward_weight(
    gpu: &Gpu,
    shape: &Conv3dShape,
    x: &wgpu::Buffer,
    gy: &wgpu::Buffer,
    gw: &wgpu::Buffer,
    gb: &wgpu::Buffer,
) -> Vec<Dispatch> {
    let c = conv_constants(shape);
    let mut p = Conv3dParams::new(shape);
    let (splits, rows_per_split) = weight_grad_splits(shape);
    p.splits = splits as u32;
    p.rows_per_split = rows_per_split as u32;
    p.count = shape.weight_len() as u32;
    p.c_out_padded = round_up(shape.c_out, BWW_CO) as u32;
    let params = gpu.uniform(&p);
    let o = shape.out_dims();
    let cop = p.c_out_padded as usize;
    let packed_len = shape.batch * o.iter().product::<usize>() * cop;
    let packed = gpu.zeros(packed_len);
    let pack = gpu.dispatch(
        gpu.pipeline(&gpu.conv3d, "conv3d_pack_channels_last", &c),
        &[&params, gy, &packed],
        groups_for(packed_len, WG),
    );
    let taps = shape.kernel.pow(3);
    let partial = gpu.zeros(splits * cop * shape.c_in * taps);
    // one invocation per (split, co block, ci, kd, kh)
    let inv = splits * (cop / BWW_CO) * shape.c_in * shape.kernel * shape.kernel;
    let bww = gpu.dispatch(
        gpu.pipeline(&gpu.conv3d, "conv3d_backward_weight", &c),
        &[&params, x, &packed, &partial],
        groups_for(inv, WG),
    );
    let reduce = gpu.dispatch(
        gpu.pipeline(&gpu.conv3d, "conv3d_backward_weight_reduce", &c),
        &[&params, &partial, gw],
        groups_for(shape.weight_len(), WG),
    );
    // one workgroup per output channel
    let bias = gpu.dispatch(
        gpu.pipeline(&gpu.conv3d, "conv3d_backward_bias", &c),
        &[&params, gy, gb],
        [shape.c_out as u32, 1, 1],
    );
    vec![pack, bww, reduce, bias]
}

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct UpsampleParams {
    pub planes: u32,
    pub in_x: u32,
    pub in_y: u32,
    pub in_z: u32,
}

/// Nearest x2 upsampling, forward (`backward` false: src coarse, dst fine) or adjoint.
pub fn upsample2(
    gpu: &Gpu,
    planes: usize,
    dims: [usize; 3],
    backward: bool,
    src: &wgpu::Buffer,
    dst: &wgpu::Buffer,
) -> Vec<Dispatch> {
    let params = gpu.uniform(&UpsampleParams {
        planes: planes as u32,
        in_x: dims[0] as u32,
        in_y: dims[1] as u32,
        in_z: dims[2] as u32,
    });
    let coarse = planes * dims.iter().product::<usize>();
    let (entry, inv) = if backward {
        ("upsample2_backward", coarse)
    } else {
        ("upsample2_forward", coarse * 8)
    };
    vec![gpu.dispatch(
        gpu.pipeline(&gpu.upsample, entry, &[]),
        &[&params, src, dst],
        groups_for(inv, WG),
    )]
}

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct MatmulParams {
    pub m: u32,
    pub n: u32,
    pub k: u32,
    pub batch: u32,
    pub a_batch_stride: u32,
    pub b_batch_stride: u32,
    pub c_batch_stride: u32,
    pub pad: u32,
}

/// The matmul variant per adapter type: the workgroup-memory tiles only pay off on real
/// GPUs; on CPU adapters (lavapipe) the register-blocked `matmul` is 3-20x faster.
pub fn matmul_prefers_tiled(device_type: wgpu::DeviceType) -> bool {
    !matches!(device_type, wgpu::DeviceType::Cpu)
}

/// Batched matmul; `tiled` picks the workgroup-memory variant (real GPUs).
/// `bias` is None or Some(buffer of n floats).
pub fn matmul(
    gpu: &Gpu,
    shape: &MatmulShape,
    tiled: bool,
    a: &wgpu::Buffer,
    b: &wgpu::Buffer,
    bias: Option<&wgpu::Buffer>,
    c: &wgpu::Buffer,
) -> Vec<Dispatch> {
    let params = gpu.uniform(&MatmulParams {
        m: shape.m as u32,
        n: shape.n as u32,
        k: shape.k as u32,
        batch: shape.batch as u32,
        a_batch_stride: shape.a_batch_stride as u32,
        b_batch_stride: shape.b_batch_stride as u32,
        c_batch_stride: (shape.m * shape.n) as u32,
        pad: 0,
    });
    let dummy;
    let bias_buf = match bias {
        Some(b) => b,
        None => {
            dummy = gpu.zeros(1);
            &dummy
        }
    };
    let flag = |b: bool| if b { 1.0 } else { 0.0 };
    let constants = [
        ("TRANS_A", flag(shape.trans_a)),
        ("TRANS_B", flag(shape.trans_b)),
        ("HAS_BIAS", flag(bias.is_some())),
    ];
    let (entry, groups) = if tiled {
        // workgroups (ceil(n/64), ceil(m/64), batch)
        (
            "matmul_tiled",
            [
                shape.n.div_ceil(64) as u32,
                shape.m.div_ceil(64) as u32,
                shape.batch as u32,
            ],
        )
    } else {
        // one invocation per (batch, 8-row block, 8-column block)
        (
            "matmul",
            groups_for(shape.batch * shape.m.div_ceil(8) * shape.n.div_ceil(8), WG),
        )
    };
    vec![gpu.dispatch(
        gpu.pipeline(&gpu.matmul, entry, &constants),
        &[&params, a, b, bias_buf, c],
        groups,
    )]
}

/// utime + stime of this process from /proc/self/stat (Linux; 100 Hz ticks).
fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = stat.rsplit_once(')')?.1;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}
