//! Compute-bound kernel throughput through the engine: `cargo bench --bench kernels`.
//!
//! Line 1 names the adapter and the timing method, line 2 the FMA ceiling measured in the
//! same run, line 3 the bandwidth ceiling (a vec4 axpy), then one line per case: `<op>
//! <shape>: X GFLOP/s (P% of ceiling) | Y GFLOP per CPU-s`, or for the memory-bound cases
//! `memory <op>: X GB/s (P% of the axpy) | Y GB per CPU-s`. Times are GPU timestamps around the compute passes where the adapter has
//! TIMESTAMP_QUERY (else wall clock around a sync), median of several repetitions after a
//! warm-up. GFLOP per CPU-second divides by this process's CPU time (user + system, all
//! threads: on a CPU adapter such as lavapipe the "GPU" is this process's threads), so it
//! stays interpretable when other processes load the machine.
//!
//! Options: QEMESH_BENCH_REPS (repetitions, default 3), QEMESH_BENCH_PAPER_BATCH (batch of
//! the paper-config conv cases; default 1 on CPU adapters to keep the run under ~3
//! minutes, 4 elsewhere, lowered to fit the storage-binding cap), QEMESH_BENCH_ONLY
//! (comma-separated substrings: only the cases whose line contains one of them run; the
//! FMA ceiling always runs), QEMESH_BENCH_AB=VAR=a|b[|c...] (interleaved comparison: every
//! repetition of every case runs once per value, with the environment variable VAR set to
//! it, and each case prints one line per value, `<case> [VAR=a]: ...`: for the device's
//! switches `QEMESH_SUBGROUPS=on|off` and `QEMESH_KERNELS=register|tiled`, or for a knob a
//! change under test reads at launch time while it is being measured. Alternating within
//! the repetitions, rather than whole runs, keeps this machine's drift out of the
//! comparison).
use std::cell::RefCell;
use std::time::Instant;

use qemesh::gpu::{workgroups_for, Arg, Gpu, Kernel, Launch};
use qemesh::ops::conv3d::{self, Conv3dShape, Conv3dVariant};
use qemesh::ops::conv3d_tiled;
use qemesh::ops::matmul::{gemm, BiasAxis, Gemm, MatmulVariant};
use qemesh::ops::policy::{kernel_variants_from_env, subgroups_from_env};
use qemesh::tensor::{no_grad, Tensor};
use qemesh::testing::random_vec;
use qemesh::Result;

static FMA: Kernel = Kernel {
    family: "fma_ceiling",
    source: include_str!("../shaders/fma_ceiling.wgsl"),
};

static BANDWIDTH: Kernel = Kernel {
    family: "bandwidth_ceiling",
    source: include_str!("../shaders/bandwidth_ceiling.wgsl"),
};

/// One measured case: seconds per run (median) and CPU seconds per run (mean).
#[derive(Clone, Copy)]
struct Measured {
    seconds: f64,
    cpu_seconds: Option<f64>,
}

struct Bench {
    gpu: Gpu,
    reps: usize,
    /// QEMESH_BENCH_AB: the variable and its values, and the last case's result per value.
    ab: Option<(String, Vec<String>)>,
    ab_results: RefCell<Vec<(String, Measured)>>,
    ceiling: f64,
    /// GB/s of the vec4 axpy in the same run (the memory-bound cases' reference).
    bandwidth: f64,
    only: Vec<String>,
}

/// utime + stime of this process from /proc/self/stat (Linux; clock ticks of 1/100 s).
fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = stat.rsplit_once(')')?.1;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

impl Bench {
    /// `warm` compiles the pipelines (same override constants as `run`, smaller data);
    /// then `reps` timed runs of `run`, interleaved per value under QEMESH_BENCH_AB.
    fn measure(
        &self,
        warm: impl FnOnce() -> Result<()>,
        run: impl FnMut() -> Result<()>,
    ) -> Result<Measured> {
        match &self.ab {
            Some((var, values)) => {
                warm()?;
                self.gpu.sync()?;
                self.measure_interleaved(var, values, run)
            }
            None => self.measure_plain(warm, run),
        }
    }

    /// `measure` without QEMESH_BENCH_AB (the ceilings are measured once this way).
    fn measure_plain(
        &self,
        warm: impl FnOnce() -> Result<()>,
        mut run: impl FnMut() -> Result<()>,
    ) -> Result<Measured> {
        warm()?;
        self.gpu.sync()?;
        let mut times = Vec::with_capacity(self.reps);
        let cpu_start = process_cpu_seconds();
        for _ in 0..self.reps {
            let wall = Instant::now();
            let gpu_time = self.gpu.gpu_seconds(&mut run)?;
            self.gpu.sync()?;
            times.push(gpu_time.unwrap_or_else(|| wall.elapsed().as_secs_f64()));
        }
        let cpu = cpu_start
            .zip(process_cpu_seconds())
            .map(|(a, b)| (b - a) / self.reps as f64)
            .filter(|&c| c > 0.0);
        times.sort_by(f64::total_cmp);
        Ok(Measured {
            seconds: times[times.len() / 2],
            cpu_seconds: cpu,
        })
    }

    /// QEMESH_BENCH_AB: `reps` rounds, each running `run` once per value of `var`; the
    /// per-value medians go to `ab_results`, the first value's is returned.
    fn measure_interleaved(
        &self,
        var: &str,
        values: &[String],
        mut run: impl FnMut() -> Result<()>,
    ) -> Result<Measured> {
        let before = std::env::var(var).ok();
        let mut times = vec![Vec::with_capacity(self.reps); values.len()];
        let mut cpu = vec![0.0; values.len()];
        // One untimed run per value compiles its pipelines.
        for v in values {
            self.set_knob(var, v)?;
            run()?;
            self.gpu.sync()?;
        }
        for _ in 0..self.reps {
            for (i, v) in values.iter().enumerate() {
                self.set_knob(var, v)?;
                let cpu_start = process_cpu_seconds();
                let wall = Instant::now();
                let gpu_time = self.gpu.gpu_seconds(&mut run)?;
                self.gpu.sync()?;
                times[i].push(gpu_time.unwrap_or_else(|| wall.elapsed().as_secs_f64()));
                if let Some((a, b)) = cpu_start.zip(process_cpu_seconds()) {
                    cpu[i] += b - a;
                }
            }
        }
        // Back to the value the run started with (and the device switches with it).
        match &before {
            Some(v) => self.set_knob(var, v)?,
            None => {
                std::env::remove_var(var);
                self.set_knob_on_device(var)?;
            }
        }
        let results: Vec<(String, Measured)> = values
            .iter()
            .zip(times.iter_mut().zip(cpu))
            .map(|(v, (t, c))| {
                t.sort_by(f64::total_cmp);
                let m = Measured {
                    seconds: t[t.len() / 2],
                    cpu_seconds: Some(c / self.reps as f64).filter(|&c| c > 0.0),
                };
                (format!("{var}={v}"), m)
            })
            .collect();
        let first = results[0].1;
        *self.ab_results.borrow_mut() = results;
        Ok(first)
    }

    /// Sets `var` to `value` for QEMESH_BENCH_AB; the device's own switches,
    /// QEMESH_KERNELS and QEMESH_SUBGROUPS (read once by `Gpu::new`), are applied to it.
    fn set_knob(&self, var: &str, value: &str) -> Result<()> {
        std::env::set_var(var, value);
        self.set_knob_on_device(var)
    }

    /// Applies the environment's `var` to the device where it is one of its switches.
    fn set_knob_on_device(&self, var: &str) -> Result<()> {
        match var {
            "QEMESH_KERNELS" => self.gpu.set_kernel_variants(kernel_variants_from_env()?),
            "QEMESH_SUBGROUPS" => self.gpu.set_subgroup_kernels(subgroups_from_env()?),
            _ => {}
        }
        Ok(())
    }

    /// Whether the case labelled `what` runs under QEMESH_BENCH_ONLY.
    fn selected(&self, what: &str) -> bool {
        self.only.is_empty() || self.only.iter().any(|o| what.contains(o.as_str()))
    }

    fn report(&self, what: &str, flops: f64, m: &Measured) {
        let ab = std::mem::take(&mut *self.ab_results.borrow_mut());
        if !ab.is_empty() {
            for (label, m) in &ab {
                self.report(&format!("{what} [{label}]"), flops, m);
            }
            return;
        }
        let gflops = flops / m.seconds * 1e-9;
        let cpu = m
            .cpu_seconds
            .map_or("n/a".to_string(), |c| format!("{:.1}", flops / c * 1e-9));
        println!(
            "{what}: {gflops:.1} GFLOP/s ({:.0}% of ceiling) | {cpu} GFLOP per CPU-s",
            100.0 * gflops / self.ceiling
        );
    }

    fn report_bytes(&self, what: &str, bytes: f64, m: &Measured) {
        let ab = std::mem::take(&mut *self.ab_results.borrow_mut());
        if !ab.is_empty() {
            for (label, m) in &ab {
                self.report_bytes(&format!("{what} [{label}]"), bytes, m);
            }
            return;
        }
        let gbs = bytes / m.seconds * 1e-9;
        let cpu = m
            .cpu_seconds
            .map_or("n/a".to_string(), |c| format!("{:.2}", bytes / c * 1e-9));
        println!(
            "{what}: {gbs:.2} GB/s ({:.0}% of the axpy's) | {cpu} GB per CPU-s",
            100.0 * gbs / self.bandwidth
        );
    }

    /// The vec4 axpy over `n` floats: (bytes moved, time).
    fn axpy(&self, n: usize) -> Result<(f64, Measured)> {
        #[repr(C)]
        #[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
        struct AxpyParams {
            n4: u32,
            a: f32,
            pad: [u32; 2],
        }
        let y = self.random(11, &[n])?;
        let x = self.random(12, &[n])?;
        let launch = |n4: usize| {
            let p = AxpyParams {
                n4: n4 as u32,
                a: 1e-3,
                pad: [0; 2],
            };
            self.gpu.launch(&Launch {
                kernel: &BANDWIDTH,
                entry: "axpy_vec4",
                constants: &[("WG", 256.0)],
                params: bytemuck::bytes_of(&p),
                args: &[Arg::write(y.storage()), Arg::read(x.storage())],
                workgroups: workgroups_for(n4, 256),
            })
        };
        let m = self.measure_plain(|| launch(1024), || launch(n / 4))?;
        Ok((12.0 * n as f64, m))
    }

    /// The memory-bound kernels of a training step on one tiny-config activation
    /// (`[8, 16, 32³]`, 4 Mi floats): bytes are what each op must read and write at least.
    fn memory_bound(&self) -> Result<()> {
        use qemesh::ops::{self, elementwise as ew, norm, optim};
        let shape = [8usize, 16, 32, 32, 32];
        let n: usize = shape.iter().product();
        let f = 4.0 * n as f64;
        let x = self.random(21, &shape)?;
        let y = self.random(22, &shape)?;
        let bias = self.random(23, &[1, 16, 1, 1, 1])?;
        let act = ew::silu(&x)?;
        let coarse = self.random(27, &[8, 16, 16, 16, 16])?;
        // unet_tiny's attention at its 8^3 level: batch 16, 512 tokens, 4 heads of 16
        let heads = self.random(28, &[16, 512, 4, 16])?;
        let hf = 4.0 * heads.numel() as f64;
        // its attention logits: 64 (batch, head) pairs x 512 queries, rows of 512 keys
        let logits = self.random(29, &[64 * 512, 512])?;
        let lf = 4.0 * logits.numel() as f64;
        // a conv whose output gradient is x (16 -> 16, k3, pad 1 on 32^3)
        let bias_conv = ops::conv3d::Conv3dShape {
            batch: 8,
            c_in: 16,
            c_out: 16,
            in_dims: [32; 3],
            kernel: 3,
            stride: 1,
            pad: 1,
        };
        let cases: Vec<(&str, f64, Box<dyn Fn() -> Result<()> + '_>)> = vec![
            (
                "add [8,16,32^3] + same",
                3.0 * f,
                Box::new(|| ops::add(&x, &y).map(drop)),
            ),
            (
                "add [8,16,32^3] + bias [1,16,1,1,1]",
                2.0 * f,
                Box::new(|| ops::add(&x, &bias).map(drop)),
            ),
            (
                "mul_scalar [8,16,32^3]",
                2.0 * f,
                Box::new(|| x.scale(0.5).map(drop)),
            ),
            (
                "silu forward [8,16,32^3]",
                2.0 * f,
                Box::new(|| ew::silu(&x).map(drop)),
            ),
            (
                "silu backward [8,16,32^3]",
                3.0 * f,
                Box::new(|| ew::unary_backward(ew::Unary::Silu, &x, &act, &y).map(drop)),
            ),
            (
                "group_norm+silu forward [8,16,32^3] 4 groups",
                2.0 * f,
                Box::new(|| norm::group_norm_silu(&x, 4, None, None, 1e-5).map(drop)),
            ),
            (
                "upsample2 forward [8,16,16^3] -> 32^3",
                f + f / 8.0,
                Box::new(|| ops::upsample_nearest2(&coarse).map(drop)),
            ),
            (
                "upsample2 backward [8,16,32^3] -> 16^3",
                f + f / 8.0,
                Box::new(|| {
                    qemesh::ops::upsample::upsample2_backward_raw(&x, &[8, 16, 16, 16, 16])
                        .map(drop)
                }),
            ),
            (
                "sum over 32^3 [8,16,32^3]",
                f,
                Box::new(|| ops::reduce::sum(&x, &[2, 3, 4], false).map(drop)),
            ),
            (
                "permute [16,512,4,16] -> [16,4,512,16] (attention heads)",
                2.0 * hf,
                Box::new(|| ops::permute(&heads, &[0, 2, 1, 3]).map(drop)),
            ),
            (
                "softmax forward [32768, 512] (attention logits)",
                2.0 * lf,
                Box::new(|| ops::softmax::softmax(&logits).map(drop)),
            ),
            (
                "fill [8,16,32^3]",
                f,
                Box::new(|| qemesh::ops::elementwise::fill_into(&y, 0.0)),
            ),
            (
                "conv3d bias gradient [8,16,32^3]",
                f,
                Box::new(|| ops::conv3d::backward_bias_raw(&x, &bias_conv).map(drop)),
            ),
        ];
        for (what, bytes, run) in cases {
            let what = format!("memory {what}");
            if !self.selected(&what) {
                continue;
            }
            let m = self.measure(&run, &run)?;
            self.report_bytes(&what, bytes, &m);
        }
        let what = "memory adamw update 4Mi parameters";
        if self.selected(what) {
            let (p, m1, m2) = (
                self.random(24, &[n])?,
                self.random(25, &[n])?,
                self.random(26, &[n])?,
            );
            let m2 = ew::abs(&m2)?;
            let clip = Tensor::from_slice(&self.gpu, &[2], &[0.0, 1.0])?;
            let step = optim::AdamWStep {
                lr: 1e-4,
                beta1: 0.9,
                beta2: 0.999,
                eps: 1e-8,
                weight_decay: 0.0,
                step: 10,
            };
            let run = || optim::adamw_update(&p, &m1, &m2, &y.reshape(&[n])?, &clip, &step);
            let m = self.measure(run, run)?;
            // reads p, m, v, g; writes p, m, v
            self.report_bytes(what, 7.0 * f, &m);
        }
        Ok(())
    }

    fn fma(&self, entry: &'static str, flops_per_iteration: f64) -> Result<(f64, Measured)> {
        #[repr(C)]
        #[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
        struct FmaParams {
            iterations: u32,
            invocations: u32,
            pad: [u32; 2],
        }
        let invocations = 65536usize;
        let iterations = 4096u32;
        let sink = Tensor::empty(&self.gpu, &[invocations])?;
        let launch = |iterations: u32| {
            let p = FmaParams {
                iterations,
                invocations: invocations as u32,
                pad: [0; 2],
            };
            self.gpu.launch(&Launch {
                kernel: &FMA,
                entry,
                constants: &[("WG", 64.0)],
                params: bytemuck::bytes_of(&p),
                args: &[Arg::write(sink.storage())],
                workgroups: workgroups_for(invocations, 64),
            })
        };
        let m = self.measure_plain(|| launch(16), || launch(iterations))?;
        let flops = flops_per_iteration * iterations as f64 * invocations as f64;
        Ok((flops, m))
    }

    fn random(&self, seed: u64, shape: &[usize]) -> Result<Tensor> {
        let n = shape.iter().product();
        Tensor::from_slice(&self.gpu, shape, &random_vec(seed, n, -1.0, 1.0))
    }

    /// Forward, backward-input and backward-weight of one conv shape on the conv kernels of
    /// `variant` (the tiled lines say "on tiled").
    fn conv(&self, s: Conv3dShape, label: &str, variant: Conv3dVariant) -> Result<()> {
        let label = match variant {
            Conv3dVariant::Register => label.to_string(),
            Conv3dVariant::Tiled => format!("{label} on tiled"),
        };
        if !self.selected(&format!("conv3d forward {label}")) {
            return Ok(());
        }
        let tiled = variant == Conv3dVariant::Tiled;
        // The register kernels keep a weight's repacks until it is written: sampling's
        // passes reuse them, training's repack once per step (AdamW writes the weights).
        // The sampling lines time the first, the others the second.
        let keep_repacks = label.contains("sampling");
        let forget = |w: &Tensor| {
            if !keep_repacks {
                w.storage().clear_derived();
            }
        };
        let forward = |x: &Tensor, w: &Tensor, b: &Tensor, s: &Conv3dShape| {
            forget(w);
            if tiled {
                conv3d_tiled::forward_raw(x, w, Some(b), s)
            } else {
                conv3d::forward_raw(x, w, Some(b), s)
            }
            .map(drop)
        };
        let backward_input = |gy: &Tensor, w: &Tensor, s: &Conv3dShape| {
            forget(w);
            if tiled {
                conv3d_tiled::backward_input_raw(gy, w, s)
            } else {
                conv3d::backward_input_raw(gy, w, s)
            }
            .map(drop)
        };
        let backward_weight = |x: &Tensor, gy: &Tensor, s: &Conv3dShape| {
            if tiled {
                conv3d_tiled::backward_weight_raw(x, gy, s)
            } else {
                conv3d::backward_weight_raw(x, gy, s)
            }
            .map(drop)
        };
        let o = s.out_dims();
        let x = self.random(
            1,
            &[s.batch, s.c_in, s.in_dims[0], s.in_dims[1], s.in_dims[2]],
        )?;
        let k = s.kernel;
        let w = self.random(2, &[s.c_out, s.c_in, k, k, k])?;
        let b = self.random(3, &[s.c_out])?;
        let gy = self.random(4, &[s.batch, s.c_out, o[0], o[1], o[2]])?;
        // Warm-up shape: the same pipelines (constants, and the z extent, which picks the
        // z block), little data. Batch-1 shapes warm up on themselves: their dispatches are
        // small enough to run in smaller workgroups (`Gpu::workgroup_size_for`), a pipeline
        // of its own that the 8 x 8 warm-up would not compile.
        let small = if s.batch == 1 {
            s
        } else {
            Conv3dShape {
                batch: 1,
                in_dims: [8, 8, s.in_dims[2]],
                ..s
            }
        };
        let so = small.out_dims();
        let xs = self.random(
            5,
            &[1, s.c_in, small.in_dims[0], small.in_dims[1], s.in_dims[2]],
        )?;
        let gys = self.random(6, &[1, s.c_out, so[0], so[1], so[2]])?;
        let flops = 2.0 * s.macs() as f64;
        let m = self.measure(|| forward(&xs, &w, &b, &small), || forward(&x, &w, &b, &s))?;
        self.report(&format!("conv3d forward {label}"), flops, &m);
        let m = self.measure(
            || backward_input(&gys, &w, &small),
            || backward_input(&gy, &w, &s),
        )?;
        self.report(&format!("conv3d backward-input {label}"), flops, &m);
        let m = self.measure(
            || backward_weight(&xs, &gys, &small),
            || backward_weight(&x, &gy, &s),
        )?;
        self.report(&format!("conv3d backward-weight {label}"), flops, &m);
        Ok(())
    }

    /// The 1x1x1 conv's three passes on the matmul kernel (the path `conv3d` may route to).
    fn pointwise_on_matmul(&self, s: Conv3dShape, label: &str) -> Result<()> {
        if !self.selected(&format!("conv3d forward {label}")) {
            return Ok(());
        }
        let variant = MatmulVariant::for_gpu(&self.gpu);
        let dims = [s.batch, s.c_in, s.in_dims[0], s.in_dims[1], s.in_dims[2]];
        let x = self.random(1, &dims)?;
        let w = self.random(2, &[s.c_out, s.c_in, 1, 1, 1])?;
        let b = self.random(3, &[s.c_out])?;
        let gy = self.random(
            4,
            &[s.batch, s.c_out, s.in_dims[0], s.in_dims[1], s.in_dims[2]],
        )?;
        let flops = 2.0 * s.macs() as f64;
        let run = || conv3d::pointwise_forward_raw(&x, &w, Some(&b), &s, variant).map(drop);
        let m = self.measure(run, run)?;
        self.report(&format!("conv3d forward {label}"), flops, &m);
        let run = || conv3d::pointwise_backward_input_raw(&gy, &w, &s, variant).map(drop);
        let m = self.measure(run, run)?;
        self.report(&format!("conv3d backward-input {label}"), flops, &m);
        let run = || conv3d::pointwise_backward_weight_raw(&x, &gy, &s, variant).map(drop);
        let m = self.measure(run, run)?;
        self.report(&format!("conv3d backward-weight {label}"), flops, &m);
        Ok(())
    }

    fn matmul(&self, label: &str, g: Gemm, with_bias: bool) -> Result<()> {
        if !self.selected(&format!("matmul {label} [{:?}]", g.variant)) {
            return Ok(());
        }
        let a_len = g.m * g.k * if g.a_broadcast { 1 } else { g.batch };
        let b_len = g.k * g.n * if g.b_broadcast { 1 } else { g.batch };
        let a = self.random(7, &[a_len])?;
        let b = self.random(8, &[b_len])?;
        let bias = self.random(9, &[g.n])?;
        let bias = with_bias.then_some((&bias, BiasAxis::Columns));
        let out = [g.batch, g.m, g.n];
        let run = || gemm(&a, &b, bias, &g, &out).map(drop);
        let m = self.measure(run, run)?;
        self.report(
            &format!("matmul {label} [{:?}]", g.variant),
            g.flops() as f64,
            &m,
        );
        Ok(())
    }
}

fn env_usize(name: &str) -> Option<usize> {
    std::env::var(name).ok().and_then(|v| v.parse().ok())
}

/// `s` with the batch lowered until its largest buffer fits the binding cap.
fn fit_batch(gpu: &Gpu, mut s: Conv3dShape) -> Conv3dShape {
    let largest = |s: &Conv3dShape| {
        let voxels_out: usize = s.out_dims().iter().product();
        let channels_last = s.batch * voxels_out * s.c_out.next_multiple_of(16);
        (s.input_len().max(s.output_len()).max(channels_last) * 4) as u64
    };
    while s.batch > 1 && largest(&s) > gpu.max_tensor_bytes() {
        s.batch -= 1;
    }
    s
}

fn conv_shape(batch: usize, c_in: usize, c_out: usize, n: usize, stride: usize) -> Conv3dShape {
    Conv3dShape {
        batch,
        c_in,
        c_out,
        in_dims: [n; 3],
        kernel: 3,
        stride,
        pad: 1,
    }
}

fn label(s: &Conv3dShape, note: &str) -> String {
    let stride = if s.stride == 1 {
        String::new()
    } else {
        format!(" s{}", s.stride)
    };
    format!(
        "{}->{} {}^3 k{}{stride} b{}{note}",
        s.c_in, s.c_out, s.in_dims[0], s.kernel, s.batch
    )
}

fn main() -> Result<()> {
    let gpu = Gpu::new()?;
    let info = gpu.info().clone();
    let timestamps = gpu.has(wgpu::Features::TIMESTAMP_QUERY);
    let reps = env_usize("QEMESH_BENCH_REPS").unwrap_or(3).max(1);
    println!(
        "adapter: {} | driver: {} {} | type: {:?} | backend: {:?} | timing: {}, median of {reps} after warm-up",
        info.name,
        info.driver,
        info.driver_info,
        info.device_type,
        info.backend,
        if timestamps {
            "GPU timestamps around each compute pass"
        } else {
            "wall clock around submit + wait"
        }
    );
    let _no_graph = no_grad();
    let mut bench = Bench {
        gpu: gpu.clone(),
        reps,
        ab: std::env::var("QEMESH_BENCH_AB").ok().map(|spec| {
            let (var, values) = spec.split_once('=').unwrap_or((spec.as_str(), ""));
            (
                var.to_string(),
                values.split('|').map(str::to_string).collect(),
            )
        }),
        ab_results: RefCell::new(Vec::new()),
        ceiling: 1.0,
        bandwidth: 1.0,
        only: std::env::var("QEMESH_BENCH_ONLY")
            .map(|v| {
                v.split(',')
                    .filter(|o| !o.is_empty())
                    .map(str::to_string)
                    .collect()
            })
            .unwrap_or_default(),
    };
    ceilings(&mut bench)?;
    let cpu_adapter = info.device_type == wgpu::DeviceType::Cpu;
    conv_cases(&bench, cpu_adapter)?;
    pointwise_cases(&bench)?;
    matmul_cases(&bench)?;
    Ok(())
}

/// The FMA and bandwidth ceilings every later figure is a fraction of, then the
/// memory-bound kernels against the bandwidth.
fn ceilings(bench: &mut Bench) -> Result<()> {
    // 8 independent chains per invocation either way; vec4 chains give the compiler 4-wide
    // SIMD inside an invocation, scalar chains only across invocations.
    let (vf, vm) = bench.fma("fma_ceiling", 64.0)?;
    let (sf, sm) = bench.fma("fma_ceiling_scalar", 16.0)?;
    let (vec4, scalar) = (vf / vm.seconds * 1e-9, sf / sm.seconds * 1e-9);
    bench.ceiling = vec4.max(scalar);
    let per_cpu = |f: f64, m: &Measured| {
        m.cpu_seconds
            .map_or("n/a".to_string(), |c| format!("{:.1}", f / c * 1e-9))
    };
    println!(
        "FMA ceiling: {:.1} GFLOP/s (the larger of: vec4 chains {vec4:.1} | {} GFLOP per CPU-s; scalar chains {scalar:.1} | {} GFLOP per CPU-s)",
        bench.ceiling,
        per_cpu(vf, &vm),
        per_cpu(sf, &sm)
    );

    let (bytes, m) = bench.axpy(1 << 24)?;
    bench.bandwidth = bytes / m.seconds * 1e-9;
    println!(
        "bandwidth ceiling: axpy on vec4, 16 Mi floats: {:.2} GB/s | {} GB per CPU-s",
        bench.bandwidth,
        m.cpu_seconds
            .map_or("n/a".to_string(), |c| format!("{:.2}", bytes / c * 1e-9))
    );
    bench.memory_bound()?;

    Ok(())
}

/// The k3 / k2 convolutions of the tiny, unet_tiny and paper configs, on the adapter's
/// variant and (on a GPU, or the first case on a CPU adapter) the other one.
fn conv_cases(bench: &Bench, cpu_adapter: bool) -> Result<()> {
    let gpu = &bench.gpu;
    let paper_batch = env_usize("QEMESH_BENCH_PAPER_BATCH")
        .unwrap_or(if cpu_adapter { 1 } else { 4 })
        .max(1);
    let mut cases: Vec<(Conv3dShape, &str)> = vec![
        // the representative case
        (conv_shape(4, 32, 32, 32, 1), ""),
        // tiny config (docs/model.md): Down(8->16), ResBlock(16) at 16^3, ResBlock(32) at 8^3,
        // the conv of Up(32->16) at 16^3
        (conv_shape(8, 8, 16, 32, 2), " (tiny Down)"),
        (conv_shape(8, 16, 16, 16, 1), " (tiny ResBlock)"),
        (conv_shape(8, 32, 32, 8, 1), " (tiny ResBlock)"),
        (conv_shape(8, 32, 16, 16, 1), " (tiny up-conv)"),
        // the rest of the tiny config's k3 / k2 layers: the first conv Conv3d(1->8, k2)
        // on 33^3 corners, Down(16->32), the decoder's Conv3(8->32) and Up(16->8)
        (
            Conv3dShape {
                kernel: 2,
                pad: 0,
                ..conv_shape(8, 1, 8, 33, 1)
            },
            " (tiny first conv)",
        ),
        (conv_shape(8, 16, 32, 16, 2), " (tiny Down)"),
        (conv_shape(8, 8, 32, 8, 1), " (tiny decoder Conv3)"),
        (conv_shape(8, 16, 8, 32, 1), " (tiny up-conv)"),
        // unet_tiny at batch 16 on tiny's 8 x 8^3 latents: its 4^3 level (64 channels; six
        // of these per step), the 8^3 level, and the Down between them
        (conv_shape(16, 64, 64, 4, 1), " (unet_tiny ResBlock)"),
        (conv_shape(16, 128, 64, 4, 1), " (unet_tiny up ResBlock)"),
        (conv_shape(16, 32, 32, 8, 1), " (unet_tiny ResBlock)"),
        (conv_shape(16, 32, 32, 8, 2), " (unet_tiny Down)"),
        // the same layers at batch 1, as `qemesh sample --batch 1` runs them: a few
        // workgroups per dispatch, and the weights' repacks kept from pass to pass
        (
            conv_shape(1, 64, 64, 4, 1),
            " (unet_tiny ResBlock, sampling at batch 1)",
        ),
        (
            conv_shape(1, 32, 32, 8, 1),
            " (unet_tiny ResBlock, sampling at batch 1)",
        ),
    ];
    let paper_note = if env_usize("QEMESH_BENCH_PAPER_BATCH").is_none() && cpu_adapter {
        " (paper ResBlock; b4: QEMESH_BENCH_PAPER_BATCH=4)"
    } else {
        " (paper ResBlock)"
    };
    for (c, n) in [(32, 64), (64, 32), (128, 16)] {
        cases.push((conv_shape(paper_batch, c, c, n, 1), paper_note));
    }
    // The adapter's variant on every case, then the other one: on every case on a GPU
    // (the register kernels for comparison), on the representative case only on a CPU
    // adapter, where the tiled GEMMs are not what runs and would double the bench's time.
    let own = Conv3dVariant::for_gpu(gpu);
    let other = match own {
        Conv3dVariant::Register => Conv3dVariant::Tiled,
        Conv3dVariant::Tiled => Conv3dVariant::Register,
    };
    for (i, (s, note)) in cases.into_iter().enumerate() {
        let fitted = fit_batch(gpu, s);
        let note = if fitted.batch != s.batch {
            format!("{note} (b{} exceeds the binding cap)", s.batch)
        } else {
            note.to_string()
        };
        let label = label(&fitted, &note);
        bench.conv(fitted, &label, own)?;
        if !cpu_adapter || i == 0 {
            bench.conv(fitted, &label, other)?;
        }
    }
    Ok(())
}

/// The 1x1x1 convolutions, on the conv kernel and as a matmul.
fn pointwise_cases(bench: &Bench) -> Result<()> {
    // The 1x1x1 conv (the heads' Conv1, tiny: 16->32 over 32^3) on both kernels.
    let head = Conv3dShape {
        batch: 8,
        c_in: 16,
        c_out: 32,
        in_dims: [32; 3],
        kernel: 1,
        stride: 1,
        pad: 0,
    };
    bench.conv(
        head,
        &label(&head, " (head Conv1) on conv"),
        Conv3dVariant::Register,
    )?;
    bench.pointwise_on_matmul(head, &label(&head, " (head Conv1) on matmul"))?;
    // The tiny config's other 1x1x1 convs: the encoder's Conv1(32->16) at 8^3 and the
    // heads' Conv1(8->16), Conv1(16->12) at 32^3.
    for (c_in, c_out, n, note) in [
        (32, 16, 8, " (tiny encoder Conv1)"),
        (8, 16, 32, " (tiny head Conv1)"),
        (16, 12, 32, " (tiny head Conv1)"),
    ] {
        let s = Conv3dShape {
            c_in,
            c_out,
            in_dims: [n; 3],
            ..head
        };
        bench.conv(
            s,
            &label(&s, &format!("{note} on conv")),
            Conv3dVariant::Register,
        )?;
        bench.pointwise_on_matmul(s, &label(&s, &format!("{note} on matmul")))?;
    }

    Ok(())
}

/// D_occ's Linears, every GEMM of one tiny VAE step and unet_tiny's products, attention's.
fn matmul_cases(bench: &Bench) -> Result<()> {
    let variant = MatmulVariant::for_gpu(&bench.gpu);
    let linear = |rows, inf, outf| Gemm {
        batch: 1,
        m: rows,
        n: outf,
        k: inf,
        trans_a: false,
        trans_b: true,
        a_broadcast: false,
        b_broadcast: false,
        variant,
    };
    bench.matmul(
        "Linear 59->128 x16384 rows (D_occ)",
        linear(16384, 59, 128),
        true,
    )?;
    bench.matmul(
        "Linear 128->128 x16384 rows (D_occ)",
        linear(16384, 128, 128),
        true,
    )?;
    let other = match variant {
        MatmulVariant::Register => MatmulVariant::Tiled,
        MatmulVariant::Tiled => MatmulVariant::Register,
    };
    bench.matmul(
        "Linear 128->128 x16384 rows (D_occ)",
        Gemm {
            variant: other,
            ..linear(16384, 128, 128)
        },
        true,
    )?;
    // Every GEMM of one tiny VAE training step (QEMESH_LOG_GEMM=1 cargo bench --bench train
    // prints them as the step runs), with how many times it runs per step: the 1x1x1 convs'
    // three passes and D_occ.
    for (count, batch, m, n, k, trans_a, trans_b, a_broadcast) in [
        (3, 8, 16, 32768, 8, false, false, true),
        (3, 8, 8, 32768, 16, true, false, true),
        (3, 8, 16, 8, 32768, false, true, false),
        (2, 8, 6, 32768, 16, false, false, true),
        (2, 8, 16, 32768, 6, true, false, true),
        (2, 8, 6, 16, 32768, false, true, false),
        (1, 8, 12, 32768, 16, false, false, true),
        (1, 8, 16, 32768, 12, true, false, true),
        (1, 8, 12, 16, 32768, false, true, false),
        (1, 8, 16, 512, 32, false, false, true),
        (1, 8, 32, 512, 16, true, false, true),
        (1, 8, 16, 32, 512, false, true, false),
        (1, 1, 16384, 128, 59, false, true, false),
        (2, 1, 16384, 128, 128, false, true, false),
        (1, 1, 16384, 1, 128, false, true, false),
        (1, 1, 16384, 59, 128, false, false, false),
        (2, 1, 16384, 128, 128, false, false, false),
        (1, 1, 16384, 128, 1, false, false, false),
        (1, 1, 128, 59, 16384, true, false, false),
        (2, 1, 128, 128, 16384, true, false, false),
        (1, 1, 1, 128, 16384, true, false, false),
    ] {
        let g = Gemm {
            batch,
            m,
            n,
            k,
            trans_a,
            trans_b,
            a_broadcast,
            b_broadcast: false,
            variant,
        };
        let t = |on: bool| if on { "T" } else { "" };
        bench.matmul(
            &format!(
                "VAE step b{batch} m{m} n{n} k{k} A{}{} B{} x{count}",
                t(trans_a),
                if a_broadcast { " shared" } else { "" },
                t(trans_b)
            ),
            g,
            false,
        )?;
    }
    // unet_tiny's products at batch 16 that run on the subgroup kernels with few rows or B
    // transposed: attention at 8^3 (512 tokens, 4 heads of 8: P V and the gradients, as
    // 8-row products over k = 512) and the 1024-row projections at 4^3 (QEMESH_LOG_GEMM).
    for (count, batch, m, n, k, trans_a, trans_b) in [
        (4, 64, 8, 512, 512, true, false),
        (2, 64, 8, 512, 512, true, true),
        (2, 64, 8, 512, 512, false, true),
        (3, 1, 1024, 192, 64, false, true),
        (3, 1, 1024, 64, 64, false, true),
    ] {
        let g = Gemm {
            batch,
            m,
            n,
            k,
            trans_a,
            trans_b,
            a_broadcast: false,
            b_broadcast: false,
            variant,
        };
        let t = |on: bool| if on { "T" } else { "" };
        bench.matmul(
            &format!(
                "U-Net step b{batch} m{m} n{n} k{k} A{} B{} x{count}",
                t(trans_a),
                t(trans_b)
            ),
            g,
            false,
        )?;
    }
    attention_cases(bench, variant)
}

/// Attention's two products at unet_tiny's 8^3 level (512 tokens, 4 heads of 64).
fn attention_cases(bench: &Bench, variant: MatmulVariant) -> Result<()> {
    let heads = 4;
    // scores Q K^T: [512, 64] x [512, 64]^T per head
    bench.matmul(
        "attention QK^T 512x512x64 b4",
        Gemm {
            batch: heads,
            m: 512,
            n: 512,
            k: 64,
            trans_a: false,
            trans_b: true,
            a_broadcast: false,
            b_broadcast: false,
            variant,
        },
        false,
    )?;
    // P V: [512, 512] x [512, 64] per head
    bench.matmul(
        "attention PV 512x64x512 b4",
        Gemm {
            batch: heads,
            m: 512,
            n: 64,
            k: 512,
            trans_a: false,
            trans_b: false,
            a_broadcast: false,
            b_broadcast: false,
            variant,
        },
        false,
    )?;
    Ok(())
}
