//! Throughput of the conv3d and matmul WGSL kernels through the raw wgpu harness, next
//! to the adapter's FMA ceiling measured in the same run. One line per case:
//! `conv3d forward 32->32 32^3 k3 b4: 7.9 GFLOP/s (54% of ceiling)`.
//! `cargo bench --bench kernels_raw [-- SUBSTRING]` runs only cases whose name contains it.

#[allow(dead_code)]
#[path = "../tests/kernels_raw_harness/mod.rs"]
mod harness;
#[allow(dead_code)]
#[path = "../src/ops/reference.rs"]
mod reference;

use harness::Gpu;
use reference::{Conv3dShape, MatmulShape};

fn filled(gpu: &Gpu, n: usize) -> wgpu::Buffer {
    gpu.upload(
        &(0..n)
            .map(|i| ((i * 7919) % 1000) as f32 * 1e-3 - 0.5)
            .collect::<Vec<_>>(),
    )
}

/// Prints the case's line; with QEMESH_BENCH_CPU_TIME set, also GFLOP per CPU-second
/// (a contention-insensitive figure for comparing variants on a CPU adapter).
fn measure(gpu: &Gpu, name: &str, flops: f64, dispatches: &[harness::Dispatch], ceiling: f64) {
    let reps = reps_for(flops, 4.0);
    let gflops = flops / gpu.time(dispatches, reps) * 1e-9;
    let mut line = format!(
        "{name}: {gflops:.1} GFLOP/s ({:.0}% of ceiling)",
        100.0 * gflops / ceiling
    );
    if std::env::var_os("QEMESH_BENCH_CPU_TIME").is_some() {
        if let Some(cpu) = gpu.cpu_time(dispatches, reps) {
            line += &format!(" [{:.2} GFLOP per CPU-second]", flops / cpu * 1e-9);
        }
    }
    println!("{line}");
    // Per-dispatch CPU time, to see which step of a sequence dominates.
    if std::env::var_os("QEMESH_BENCH_BREAKDOWN").is_some() && dispatches.len() > 1 {
        for (i, d) in dispatches.iter().enumerate() {
            if let Some(cpu) = gpu.cpu_time(std::slice::from_ref(d), reps) {
                println!("  step {i}: {:.2} ms CPU", cpu * 1e3);
            }
        }
    }
}

/// Repetitions so that one timed batch of dispatches costs about 0.3 s at `guess` GFLOP/s.
fn reps_for(flops: f64, guess: f64) -> usize {
    ((0.3 * guess * 1e9 / flops).round() as usize).clamp(1, 200)
}

fn conv_cases(gpu: &Gpu, ceiling: f64, filter: &str) {
    let cases = [
        (
            "32->32 32^3 k3 b4",
            Conv3dShape {
                batch: 4,
                c_in: 32,
                c_out: 32,
                in_dims: [32; 3],
                kernel: 3,
                stride: 1,
                pad: 1,
            },
        ),
        // tiny config: encoder Down(8->16) at 32^3, decoder ResBlock(16) at 16^3, batch 8
        (
            "8->16 32^3 k3 s2 b8",
            Conv3dShape {
                batch: 8,
                c_in: 8,
                c_out: 16,
                in_dims: [32; 3],
                kernel: 3,
                stride: 2,
                pad: 1,
            },
        ),
        (
            "16->16 16^3 k3 b8",
            Conv3dShape {
                batch: 8,
                c_in: 16,
                c_out: 16,
                in_dims: [16; 3],
                kernel: 3,
                stride: 1,
                pad: 1,
            },
        ),
    ];
    for (label, shape) in cases {
        let flops = 2.0 * shape.macs() as f64;
        let x = filled(gpu, shape.input_len());
        let w = filled(gpu, shape.weight_len());
        let bias = filled(gpu, shape.c_out);
        let gy = filled(gpu, shape.output_len());
        let y = gpu.zeros(shape.output_len());
        let gx = gpu.zeros(shape.input_len());
        let gw = gpu.zeros(shape.weight_len());
        let gb = gpu.zeros(shape.c_out);
        let passes = [
            (
                "forward",
                harness::conv3d_forward(gpu, &shape, &x, &w, &bias, &y),
            ),
            (
                "backward-input",
                harness::conv3d_backward_input(gpu, &shape, &gy, &w, &gx),
            ),
            (
                "backward-weight",
                harness::conv3d_backward_weight(gpu, &shape, &x, &gy, &gw, &gb),
            ),
        ];
        for (pass, dispatches) in passes {
            let name = format!("conv3d {pass} {label}");
            if name.contains(filter) {
                measure(gpu, &name, flops, &dispatches, ceiling);
            }
        }
    }
}

fn matmul_cases(gpu: &Gpu, ceiling: f64, filter: &str) {
    let vox = 32 * 32 * 32;
    let cases = [
        // tiny config heads: Conv1(8->16) and Conv1(16->12) at 32^3, batch 8 (as x W^T)
        (
            "262144x16x8 (conv1 8->16)",
            MatmulShape {
                b_batch_stride: 0,
                ..MatmulShape::dense(1, 8 * vox, 16, 8, false, true)
            },
        ),
        (
            "262144x12x16 (conv1 16->12)",
            MatmulShape {
                b_batch_stride: 0,
                ..MatmulShape::dense(1, 8 * vox, 12, 16, false, true)
            },
        ),
        // tiny D_occ: 128 -> 128 over 8 x 2048 query points
        (
            "16384x128x128 (linear 128->128)",
            MatmulShape {
                b_batch_stride: 0,
                ..MatmulShape::dense(1, 16384, 128, 128, false, true)
            },
        ),
        // attention scores Q K^T, 512 tokens, head dim 64, 4 heads
        (
            "512x512x64 b4 (attention QK^T)",
            MatmulShape::dense(4, 512, 512, 64, false, true),
        ),
        (
            "512x512x512",
            MatmulShape::dense(1, 512, 512, 512, false, false),
        ),
    ];
    for (label, shape) in cases {
        let flops = shape.flops() as f64;
        let a = filled(gpu, shape.batch * shape.m * shape.k);
        let b = filled(
            gpu,
            shape.k
                * shape.n
                * if shape.b_batch_stride == 0 {
                    1
                } else {
                    shape.batch
                },
        );
        let bias = filled(gpu, shape.n);
        let c = gpu.zeros(shape.batch * shape.m * shape.n);
        for (variant, tiled) in [("register", false), ("tiled", true)] {
            let name = format!("matmul {label} {variant}");
            if name.contains(filter) {
                let d = harness::matmul(gpu, &shape, tiled, &a, &b, Some(&bias), &c);
                measure(gpu, &name, flops, &d, ceiling);
            }
        }
    }
}

fn main() {
    let filter = std::env::args()
        .skip(1)
        .find(|a| !a.starts_with('-'))
        .unwrap_or_default();
    let gpu = Gpu::new();
    println!("adapter: {}", gpu.adapter_name);
    let ceiling = gpu.fma_ceiling_gflops();
    println!("fma ceiling: {ceiling:.1} GFLOP/s (100% of ceiling)");
    conv_cases(&gpu, ceiling, &filter);
    matmul_cases(&gpu, ceiling, &filter);
}
