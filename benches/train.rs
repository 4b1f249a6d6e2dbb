//! The VAE training step, as `qemesh train vae` runs it: `cargo bench --bench train`.
//!
//! On a small dataset it prepares itself (synthetic shapes at the config's resolution and
//! K, in a temp dir reused across runs), it runs warm-up steps, then `--steps` timed steps
//! of exactly the trainer's step (collate → upload → vae_loss → backward + loss readback →
//! accumulate_grads → AdamW step → zero_grad → grad-norm readback), and prints:
//! - shapes/s and ms per step of plain steps (no extra syncs, no profiler), with the
//!   process CPU seconds per step (user + system, all threads: on lavapipe the "GPU" is
//!   this process's threads, so this figure holds when other processes load the machine);
//! - the same number of profiled steps, each phase run to completion on its own
//!   (`Gpu::profile` per phase): wall ms and GPU ms per phase (host collation, upload,
//!   forward, backward, optimizer);
//! - one line per kernel family (ms per step, % of the profiled step's wall time, % of its
//!   GPU time, GFLOP/s where the bench knows the family's FLOPs), then the slowest entry
//!   points (15, 12 for the U-Net, or QEMESH_BENCH_TOP of them);
//! - GPU bytes in use after every step (`Gpu::pool_stats`), to show memory is flat.
//!
//! `-- --twin` then runs benches/vae_twin.py (the same network and step in PyTorch, CPU,
//! 2 threads) with the same batch and step counts right after, and prints the ratio
//! qemesh / PyTorch of shapes/s and of shapes per CPU-second. `-- --check` exports this
//! VAE's weights and one batch with qemesh's eval-mode outputs, and the twin loads them
//! and compares its own forward pass (implies `--twin`).
//!
//! `-- --unet` times the U-Net's training step instead (the config's target on random latents of
//! the VAE config's latent shape, as `qemesh train diffusion` steps: q_sample → forward in
//! train mode → L1 → backward + loss readback → accumulate_grads → AdamW with clipping →
//! zero_grad → grad-norm readback; `--config tiny` is `unet_tiny` on `tiny`'s 8 × 8³
//! latents) and prints latents/s, then the same number of profiled steps as a table by
//! kernel family and the slowest entry points; with `--twin` it then runs
//! benches/unet_twin.py (the same
//! U-Net and step in PyTorch, CPU, 2 threads), checks both count the same parameters, and
//! prints the ratio.
//!
//! Flags: --steps N (5), --warmup N (2), --batch B (the config's), --config NAME|FILE
//! (tiny), --shapes N (prepared shapes, default max(B, 8) + 2), --twin, --check, --unet,
//! --python PATH (python3).
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use qemesh::data::batch::{BatchOptions, HostBatch, Loader, LoaderPosition, SplitData};
use qemesh::data::prepare::{run, PrepareOptions, RunOptions};
use qemesh::data::synth::{generate, Category};
use qemesh::data::targets::TargetOptions;
use qemesh::geometry::io::save_mesh;
use qemesh::gpu::{Gpu, Profile};
use qemesh::model::losses::{vae_loss, VaeBatch, TERM_NAMES};
use qemesh::model::{Vae, VaeConfig};
use qemesh::nn::store::{AdamWConfig, StoreAdamW};
use qemesh::nn::Ctx;
use qemesh::tensor::{no_grad, Tensor};
use qemesh::{Error, Result};

struct Args {
    steps: usize,
    warmup: usize,
    batch: Option<usize>,
    config: String,
    shapes: Option<usize>,
    twin: bool,
    check: bool,
    unet: bool,
    python: String,
}

fn parse_args() -> Args {
    let mut a = Args {
        steps: 5,
        warmup: 2,
        batch: None,
        config: "tiny".into(),
        shapes: None,
        twin: false,
        check: false,
        unet: false,
        python: "python3".into(),
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = |name: &str| {
            it.next()
                .unwrap_or_else(|| panic!("{name} needs a value (see benches/train.rs)"))
        };
        let num = |name: &str, v: String| -> usize {
            v.parse()
                .unwrap_or_else(|_| panic!("{name} {v:?}: not a number"))
        };
        match flag.as_str() {
            "--steps" => a.steps = num("--steps", value("--steps")).max(1),
            "--warmup" => a.warmup = num("--warmup", value("--warmup")),
            "--batch" => a.batch = Some(num("--batch", value("--batch")).max(1)),
            "--config" => a.config = value("--config"),
            "--shapes" => a.shapes = Some(num("--shapes", value("--shapes"))),
            "--python" => a.python = value("--python"),
            "--twin" => a.twin = true,
            "--unet" => a.unet = true,
            "--check" => {
                a.check = true;
                a.twin = true;
            }
            // cargo bench passes --bench to harness = false targets
            "--bench" => {}
            other => panic!("unknown flag {other:?} (see benches/train.rs)"),
        }
    }
    a
}

/// utime + stime of this process from /proc/self/stat (Linux; clock ticks of 1/100 s).
fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let rest = stat.rsplit_once(')')?.1;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

/// `count` synthetic shapes (all five categories in turn), prepared at the config's
/// resolution and K, all in the train split. Reused when the folder already holds them
/// (prepare skips files made with the same settings).
fn dataset(cfg: &VaeConfig, count: usize) -> Result<PathBuf> {
    let root = std::env::temp_dir().join(format!(
        "qemesh-bench-train-{}-k{}-{count}",
        cfg.grid_n, cfg.k
    ));
    let (input, lists, out) = (root.join("shapes"), root.join("lists"), root.join("data"));
    for d in [&input, &lists] {
        std::fs::create_dir_all(d).map_err(|e| Error::io(d, e))?;
    }
    let cats = [
        Category::Chair,
        Category::Table,
        Category::Car,
        Category::Airplane,
        Category::Rifle,
    ];
    let mut ids = Vec::new();
    for s in 0..count {
        let cat = cats[s % cats.len()];
        let id = format!("{cat}_{s}");
        let path = input.join(format!("{id}.obj"));
        if !path.exists() {
            save_mesh(&path, &generate(cat, s as u64))?;
        }
        ids.push(id);
    }
    let train = lists.join("train.txt");
    std::fs::write(&train, ids.join("\n")).map_err(|e| Error::io(&train, e))?;
    for split in ["test.txt", "val.txt"] {
        let p = lists.join(split);
        std::fs::write(&p, "").map_err(|e| Error::io(&p, e))?;
    }
    let t = Instant::now();
    let summary = run(&RunOptions {
        input,
        out: out.clone(),
        category: None,
        shard: (0, 1),
        jobs: 2,
        prepare: PrepareOptions {
            resolution: cfg.grid_n,
            // enough samples that every step draws a fresh subset
            samples: Some((4 * cfg.train.surface_samples).max(20_000)),
            targets: TargetOptions {
                k: cfg.k,
                occupancy_points: 2 * cfg.train.occupancy_points,
                ..Default::default()
            },
            ..Default::default()
        },
        split_lists: Some(lists),
        progress: false,
    })?;
    if summary.prepared + summary.skipped < count {
        return Err(Error::input(format!(
            "bench dataset: {} of {count} shapes prepared: {:?}",
            summary.prepared + summary.skipped,
            summary.failures
        )));
    }
    eprintln!(
        "dataset: {count} synthetic shapes at {}³, K = {} in {} ({} prepared now, {:.1} s)",
        cfg.grid_n,
        cfg.k,
        out.display(),
        summary.prepared,
        t.elapsed().as_secs_f64()
    );
    Ok(out)
}

/// Forward FLOPs of one batch split by the kernel family that runs them, and the FLOPs of
/// the backward pass per conv3d entry point. Mirrors the network of `model::vae` for the
/// config (as `model::info` does); 1×1×1 convs run on the matmul kernel
/// (`ops::conv3d::POINTWISE_VIA_MATMUL`), as do D_occ's Linear layers.
#[derive(Default, Debug)]
struct Flops {
    /// Shapes per step.
    batch: usize,
    /// Forward passes whose input's z extent is a multiple of 4 (the vec4-window twin).
    conv_forward: f64,
    /// Forward passes of the other convs (the first conv, on 33 corners).
    conv_forward_unaligned: f64,
    /// Input gradients of stride-1 convs: they run on the forward kernel.
    conv_backward_input_on_forward: f64,
    /// Input gradients of stride-2 convs (the backward-input kernel).
    conv_backward_input: f64,
    conv_backward_weight: f64,
    conv_backward_weight_lanes: f64,
    matmul: f64,
}

impl Flops {
    /// A conv with padding (k - 1) / 2, as every conv of the VAE has, on an input of
    /// `in_side`^3 voxels.
    fn conv(
        &mut self,
        c_in: usize,
        c_out: usize,
        k: usize,
        stride: usize,
        in_side: usize,
        grad_in: bool,
    ) {
        let side = (in_side + 2 * ((k - 1) / 2) - k) / stride + 1;
        let f = 2.0 * (c_in * c_out * k * k * k) as f64 * (side as f64).powi(3) * self.batch as f64;
        if k == 1 && qemesh::ops::conv3d::POINTWISE_VIA_MATMUL {
            self.matmul += f * if grad_in { 3.0 } else { 2.0 };
            return;
        }
        if in_side.is_multiple_of(4) {
            self.conv_forward += f;
        } else {
            self.conv_forward_unaligned += f;
        }
        // at most 8 (ci, tap) pairs: the few-pair weight gradient (the first conv)
        if c_in * k.pow(3) <= 8 {
            self.conv_backward_weight_lanes += f;
        } else {
            self.conv_backward_weight += f;
        }
        if grad_in && stride == 1 {
            self.conv_backward_input_on_forward += f;
        } else if grad_in {
            self.conv_backward_input += f;
        }
    }

    fn of(cfg: &VaeConfig, batch: usize) -> Flops {
        let mut fl = Flops {
            batch,
            ..Default::default()
        };
        // the stem's input is the SDF on the grid's corners: no input gradient
        fl.conv(1, cfg.encoder.stem, 2, 1, cfg.grid_n + 1, false);
        let mut side = cfg.grid_n;
        let mut ch = cfg.encoder.stem;
        for &[co, blocks] in &cfg.encoder.levels {
            // the Down conv
            fl.conv(ch, co, 3, 2, side, true);
            side /= 2;
            for _ in 0..2 * blocks {
                fl.conv(co, co, 3, 1, side, true);
            }
            ch = co;
        }
        fl.conv(ch, 2 * cfg.latent_channels, 1, 1, side, true);
        let d = &cfg.decoder;
        let trunks = if d.shared_trunk { 1 } else { 3 };
        for _ in 0..trunks {
            let mut side = cfg.latent_n;
            fl.conv(cfg.latent_channels, d.channels[0], 3, 1, side, true);
            for (i, (&c, &blocks)) in d.channels.iter().zip(&d.res_blocks).enumerate() {
                if i > 0 {
                    side *= 2;
                    fl.conv(d.channels[i - 1], c, 3, 1, side, true);
                }
                for _ in 0..2 * blocks {
                    fl.conv(c, c, 3, 1, side, true);
                }
            }
        }
        let last = *d.channels.last().expect("validated");
        for co in [3 * cfg.k, 3 * cfg.k, 6 * cfg.k] {
            fl.conv(last, 2 * last, 1, 1, cfg.grid_n, true);
            fl.conv(2 * last, co, 1, 1, cfg.grid_n, true);
        }
        let o = &cfg.occupancy;
        let rows = (batch * cfg.train.occupancy_points) as f64;
        let mut width = cfg.occupancy_inputs();
        for _ in 0..o.layers {
            fl.matmul += 3.0 * 2.0 * rows * (width * o.hidden) as f64;
            width = o.hidden;
        }
        fl.matmul += 3.0 * 2.0 * rows * width as f64;
        fl
    }

    fn conv_total(&self) -> f64 {
        self.conv_forward
            + self.conv_forward_unaligned
            + self.conv_backward_input_on_forward
            + self.conv_backward_input
            + self.conv_backward_weight
            + self.conv_backward_weight_lanes
    }

    /// FLOPs a family (or, with `Some(entry)`, one entry point) does per step, if known.
    fn for_family(&self, family: &str) -> Option<f64> {
        match family {
            "conv3d" => Some(self.conv_total()),
            "matmul" => Some(self.matmul),
            _ => None,
        }
    }

    /// FLOPs of one entry point per step, if known. A `_subgroup` twin does its plain
    /// entry's FLOPs; the forward's two twins split them by the input's alignment.
    fn for_entry(&self, entry: &str) -> Option<f64> {
        let on_forward = self.conv_backward_input_on_forward;
        match entry {
            "conv3d_forward" => Some(self.conv_forward + self.conv_forward_unaligned + on_forward),
            "conv3d_forward_subgroup_x4" => Some(self.conv_forward + on_forward),
            "conv3d_forward_subgroup" => Some(self.conv_forward_unaligned),
            "conv3d_backward_input" | "conv3d_backward_input_subgroup" => {
                Some(self.conv_backward_input)
            }
            "conv3d_backward_weight" | "conv3d_backward_weight_subgroup" => {
                Some(self.conv_backward_weight)
            }
            "conv3d_backward_weight_lanes" => Some(self.conv_backward_weight_lanes),
            _ => None,
        }
    }
}

/// How many of the slowest entry points to list: QEMESH_BENCH_TOP, else `default`.
fn top_entries(default: usize) -> usize {
    std::env::var("QEMESH_BENCH_TOP")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// Seconds of each phase of one step.
#[derive(Clone, Copy, Default)]
struct Phases {
    collate: f64,
    upload: f64,
    forward: f64,
    backward: f64,
    optimizer: f64,
}

impl Phases {
    fn total(&self) -> f64 {
        self.collate + self.upload + self.forward + self.backward + self.optimizer
    }
    fn add(&mut self, o: &Phases) {
        self.collate += o.collate;
        self.upload += o.upload;
        self.forward += o.forward;
        self.backward += o.backward;
        self.optimizer += o.optimizer;
    }
    fn rows(&self) -> [(&'static str, f64); 5] {
        [
            ("host collation", self.collate),
            ("upload", self.upload),
            ("forward (vae_loss)", self.forward),
            ("backward + loss readback", self.backward),
            ("optimizer (accumulate, AdamW, zero, norm)", self.optimizer),
        ]
    }
}

struct Trainer {
    gpu: Gpu,
    cfg: VaeConfig,
    vae: Vae,
    opt: StoreAdamW,
    loader: Loader,
    split: Arc<SplitData>,
    bopts: BatchOptions,
    step: u64,
    /// Pool bytes in use and bytes allocated from wgpu after each step.
    memory: Vec<(u64, u64)>,
    /// GPU time per family in each profiled phase (upload, forward, backward, optimizer).
    by_phase: [Profile; 4],
}

/// Profile `work` when `profile` holds a table to add to, else run it plainly.
fn phase<T>(
    gpu: &Gpu,
    profile: &mut Option<Profile>,
    seconds: &mut f64,
    work: impl FnOnce() -> Result<T>,
) -> Result<T> {
    let t = Instant::now();
    let out = match profile {
        Some(p) => {
            let (v, q) = gpu.profile(work)?;
            p.merge(&q);
            v
        }
        None => work()?,
    };
    *seconds = t.elapsed().as_secs_f64();
    Ok(out)
}

impl Trainer {
    /// One training step, exactly as `train::vae::train_vae` runs it. With `profile`,
    /// each phase runs to completion under `Gpu::profile` and its table is merged in.
    fn step(&mut self, mut profile: Option<&mut Profile>) -> Result<Phases> {
        let mut ph = Phases::default();
        let method = profile.as_deref().map(|p| p.method);
        let mut tables: [Option<Profile>; 4] = std::array::from_fn(|_| method.map(Profile::empty));
        let gpu = self.gpu.clone();
        let host: HostBatch = phase(&gpu, &mut None, &mut ph.collate, || self.loader.next())?;
        let [t_up, t_fw, t_bw, t_opt] = &mut tables;
        let batch = phase(&gpu, t_up, &mut ph.upload, || {
            VaeBatch::upload(&gpu, &host, &self.cfg)
        })?;
        let ctx = Ctx::train(0, self.step);
        let loss = phase(&gpu, t_fw, &mut ph.forward, || {
            vae_loss(&self.vae, &batch, &ctx)
        })?;
        let (grads, terms) = phase(&gpu, t_bw, &mut ph.backward, || {
            let grads = loss.total.backward()?;
            let terms = loss.terms.to_vec()?;
            Ok((grads, terms))
        })?;
        if let Some((name, v)) = TERM_NAMES.iter().zip(&terms).find(|(_, v)| !v.is_finite()) {
            return Err(Error::input(format!(
                "bench step {}: loss term {name} is {v}",
                self.step + 1
            )));
        }
        let opt = &mut self.opt;
        let store = &self.vae.store;
        phase(&gpu, t_opt, &mut ph.optimizer, || {
            store.accumulate_grads(&grads)?;
            drop(grads);
            drop(loss);
            opt.step()?;
            opt.zero_grad();
            opt.inner.last_grad_norm()?;
            Ok(())
        })?;
        drop(batch);
        self.step += 1;
        let stats = gpu.pool_stats();
        self.memory
            .push((stats.bytes_in_use, stats.bytes_allocated));
        if let Some(p) = profile.as_deref_mut() {
            for (i, t) in tables.iter().enumerate() {
                if let Some(t) = t {
                    p.merge(t);
                    self.by_phase[i].merge(t);
                }
            }
        }
        Ok(ph)
    }
}

/// The first step's cost: its wall time and the pipelines it compiled (what a cache saves).
/// The process CPU seconds of that step are the steadier figure on a loaded machine: compare
/// them with the CPU-s per step of the timed steps below.
fn print_startup(gpu: &Gpu, first_step_s: f64, first_step_cpu: Option<f64>) {
    let p = gpu.pipeline_stats();
    println!(
        "startup: first step {first_step_s:.2} s wall, {} CPU-s; {} pipelines compiled in {:.2} s \
         wall; pipeline cache {}",
        first_step_cpu.map_or("?".into(), |c| format!("{c:.2}")),
        p.pipelines,
        p.compile_seconds,
        match &p.disk_cache {
            Some(path) => format!(
                "{} ({} KiB read)",
                path.display(),
                p.disk_cache_loaded_bytes.div_ceil(1024)
            ),
            None => "off".into(),
        }
    );
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// What benches/vae_twin.py reports on its last line (`twin: {json}`).
#[derive(serde::Deserialize, Debug)]
struct TwinReport {
    shapes_per_s: f64,
    ms_per_step: f64,
    cpu_s_per_step: f64,
    threads: usize,
    torch: String,
    check: Option<String>,
}

fn run_twin(args: &Args, batch: usize, cfg_name: &str, check: Option<&Path>) -> Result<TwinReport> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/vae_twin.py");
    let mut cmd = std::process::Command::new(&args.python);
    cmd.arg(&script)
        .args(["--steps", &args.steps.to_string()])
        .args(["--warmup", &args.warmup.to_string()])
        .args(["--batch", &batch.to_string()])
        .args(["--config", cfg_name]);
    if let Some(dir) = check {
        cmd.arg("--check").arg(dir);
    }
    eprintln!("running the PyTorch twin: {cmd:?}");
    let out = cmd
        .stderr(std::process::Stdio::inherit())
        .output()
        .map_err(|e| Error::io(&script, e))?;
    let text = String::from_utf8_lossy(&out.stdout);
    print!("{text}");
    if !out.status.success() {
        return Err(Error::input(format!(
            "{}: exited with {}",
            script.display(),
            out.status
        )));
    }
    let line = text
        .lines()
        .rev()
        .find_map(|l| l.strip_prefix("twin: "))
        .ok_or_else(|| Error::input(format!("{}: no `twin:` line", script.display())))?;
    serde_json::from_str(line).map_err(|e| Error::input(format!("twin report {line:?}: {e}")))
}

/// The weights, one eval-mode batch and qemesh's outputs on it, for the twin's check:
/// `weights.safetensors` (the state dict) and `batch.safetensors` (inputs, `mu`,
/// `logvar`, the raw head outputs, the occupancy logits and the seven loss terms).
fn export_check(t: &Trainer, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    t.vae.store.save(
        dir.join("weights.safetensors"),
        &t.cfg.to_json(),
        &BTreeMap::new(),
    )?;
    let _g = no_grad();
    let host = t.loader_peek()?;
    let gpu = &t.gpu;
    let batch = VaeBatch::upload(gpu, &host, &t.cfg)?;
    let ctx = Ctx::eval();
    let loss = vae_loss(&t.vae, &batch, &ctx)?;
    let (mu, logvar) = t.vae.encode(&batch.sdf, &ctx)?;
    let raw = t.vae.decode_fields(&mu, &ctx)?;
    let logits = t.vae.occupancy.forward(&mu, &batch.occupancy)?;
    let cells: Vec<f32> = host.cells.iter().flatten().map(|&v| v as f32).collect();
    let flat = |v: &[[f32; 3]]| v.iter().flatten().copied().collect::<Vec<f32>>();
    let b = host.batch;
    let p = host.occ_per_shape;
    let m = t.cfg.grid_n + 1;
    let mk = |shape: &[usize], v: Vec<f32>| Tensor::from_vec(gpu, shape, v);
    let named: Vec<(String, Tensor)> = vec![
        ("sdf".into(), mk(&[b, 1, m, m, m], host.sdf.clone())?),
        ("cells".into(), mk(&[host.cells.len(), 4], cells)?),
        (
            "sample_points".into(),
            mk(&[host.sample_points.len(), 3], flat(&host.sample_points))?,
        ),
        (
            "sample_normals".into(),
            mk(&[host.sample_normals.len(), 3], flat(&host.sample_normals))?,
        ),
        (
            "occ_points".into(),
            mk(&[b, p, 3], host.occ_points.clone())?,
        ),
        ("occ_targets".into(), mk(&[b, p], host.occ_targets.clone())?),
        ("mu".into(), mu),
        ("logvar".into(), logvar),
        ("raw_points".into(), raw.points),
        ("raw_normals".into(), raw.normals),
        ("raw_quadrics".into(), raw.quadrics),
        ("logits".into(), logits),
        ("terms".into(), loss.terms),
    ];
    let refs: Vec<(&str, &Tensor)> = named.iter().map(|(n, t)| (n.as_str(), t)).collect();
    qemesh::nn::checkpoint::save(dir.join("batch.safetensors"), &refs, "{}", &BTreeMap::new())?;
    Ok(())
}

impl Trainer {
    /// The next batch without advancing the loader (a fresh collation at its position).
    fn loader_peek(&self) -> Result<HostBatch> {
        self.split.collate(&self.bopts, self.loader.position())
    }
}

/// What benches/unet_twin.py reports on its last line (`twin: {json}`).
#[derive(serde::Deserialize, Debug)]
struct UnetTwinReport {
    latents_per_s: f64,
    ms_per_step: f64,
    cpu_s_per_step: f64,
    threads: usize,
    parameters: usize,
    torch: String,
}

/// The U-Net's training setup of `--unet`: the network, its optimizer and schedule, and two
/// batches of random latents of the paired VAE config's shape.
struct UnetTrainer {
    gpu: Gpu,
    cfg: qemesh::model::config::UnetConfig,
    unet: qemesh::model::unet::Unet,
    opt: StoreAdamW,
    sched: qemesh::model::diffusion::Schedule,
    latents: [Tensor; 2],
    /// Latent channels, latent side, batch.
    c: usize,
    n: usize,
    b: usize,
    /// Parameter values of the U-Net (the twin must count the same).
    params: usize,
}

impl UnetTrainer {
    fn new(args: &Args) -> Result<UnetTrainer> {
        use qemesh::model::config::UnetConfig;
        use qemesh::model::diffusion::Schedule;
        let name = args.config.strip_prefix("unet_").unwrap_or(&args.config);
        let mut cfg = UnetConfig::resolve(name)?;
        if let Some(b) = args.batch {
            cfg.train.batch = b;
        }
        // the latent shape of the paired VAE config (tiny: 8 × 8³)
        let vae = VaeConfig::resolve(name)?;
        let (c, n, b) = (vae.latent_channels, vae.latent_n, cfg.train.batch);
        let gpu = Gpu::new()?;
        let info = gpu.info();
        println!(
            "adapter: {} ({:?}, {})",
            info.name, info.backend, info.driver_info
        );
        let unet = qemesh::model::unet::Unet::new(&gpu, &cfg, c, n, 0, 1)?;
        let params: usize = unet
            .store
            .vars()
            .iter()
            .map(|v| v.parameter().tensor().numel())
            .sum();
        let sched = Schedule::from_config(&cfg.diffusion);
        let opt: StoreAdamW = unet.store.adamw(&AdamWConfig {
            lr: cfg.train.lr,
            weight_decay: cfg.train.weight_decay,
            max_grad_norm: Some(cfg.train.clip),
            ..Default::default()
        })?;
        let shape = [b, c, n, n, n];
        let latents = [
            qemesh::ops::random::normal(&gpu, &shape, 7, 0)?,
            qemesh::ops::random::normal(&gpu, &shape, 7, 1)?,
        ];
        Ok(UnetTrainer {
            gpu,
            cfg,
            unet,
            opt,
            sched,
            latents,
            c,
            n,
            b,
            params,
        })
    }

    /// Training step `i`, as `qemesh train diffusion` steps.
    fn step(&mut self, i: usize) -> Result<()> {
        use qemesh::model::diffusion::{q_sample, target};
        let (b, steps_t) = (self.b, self.cfg.diffusion.timesteps);
        let ts: Vec<usize> = qemesh::testing::random_vec(100 + i as u64, b, 0.0, 1.0)
            .iter()
            .map(|&u| ((u * steps_t as f32) as usize).min(steps_t - 1))
            .collect();
        let ctx = Ctx::train(3, i as u64);
        let x0 = &self.latents[i % 2];
        let eps = qemesh::ops::random::normal(&self.gpu, x0.shape(), 3, ctx.stream(1 << 15))?;
        let x_t = q_sample(&self.sched, x0, &eps, &ts)?;
        let pred = self.unet.forward(&x_t, &ts, None, &ctx)?;
        let goal = target(&self.sched, self.cfg.diffusion.prediction, x0, &eps, &ts)?;
        let loss = qemesh::ops::l1(&pred, &goal)?;
        let grads = loss.backward()?;
        let lv = loss.item()?;
        if !lv.is_finite() {
            return Err(Error::input(format!(
                "U-Net step {i}: non-finite loss {lv}"
            )));
        }
        self.unet.store.accumulate_grads(&grads)?;
        drop(grads);
        self.opt.step()?;
        self.opt.zero_grad();
        self.opt.inner.last_grad_norm()?;
        Ok(())
    }
}

/// Run `warmup` steps; after the first, print what starting up cost. Returns when the
/// warm-up began.
fn warm_up(gpu: &Gpu, warmup: usize, mut step: impl FnMut(usize) -> Result<()>) -> Result<Instant> {
    let (warm, warm_cpu) = (Instant::now(), process_cpu_seconds());
    for i in 0..warmup {
        step(i)?;
        if i == 0 {
            gpu.sync()?;
            let cpu = process_cpu_seconds().zip(warm_cpu).map(|(a, b)| a - b);
            print_startup(gpu, warm.elapsed().as_secs_f64(), cpu);
        }
    }
    Ok(warm)
}

/// The plain timed steps' figures: wall seconds of them all, process CPU seconds per step,
/// and items (shapes or latents) per second.
struct Timing {
    wall: f64,
    cpu: Option<f64>,
    rate: f64,
}

/// `--unet`: the diffusion trainer's step on the U-Net, then (with `--twin`) the PyTorch twin.
fn run_unet(args: &Args) -> Result<()> {
    let mut t = UnetTrainer::new(args)?;
    let gpu = t.gpu.clone();
    warm_up(&gpu, args.warmup, |i| t.step(i))?;
    let (c0, w0) = (process_cpu_seconds(), Instant::now());
    for i in 0..args.steps {
        t.step(args.warmup + i)?;
    }
    let wall = w0.elapsed().as_secs_f64();
    let cpu = process_cpu_seconds()
        .zip(c0)
        .map(|(a, b)| (a - b) / args.steps as f64);
    let timing = Timing {
        wall,
        cpu,
        rate: (args.steps * t.b) as f64 / wall,
    };
    println!(
        "qemesh U-Net ({}, {} parameters, {}x{}^3 latents, batch {}, {} steps): \
         {:.2} latents/s, {:.0} ms per step, {} CPU-s per step",
        t.cfg.name,
        t.params,
        t.c,
        t.n,
        t.b,
        args.steps,
        timing.rate,
        1e3 * wall / args.steps as f64,
        cpu.map_or("?".into(), |v| format!("{v:.2}"))
    );
    // Attention as matmuls keeps its T x T logits and probabilities for the backward: the
    // pool shows what a step's peak costs.
    let pool = gpu.pool_stats();
    println!(
        "GPU MiB after the timed steps: {:.1} in use (parameters, AdamW moments), {:.1} \
         allocated from wgpu (the pool, incl. a step's peak)",
        pool.bytes_in_use as f64 / (1 << 20) as f64,
        pool.bytes_allocated as f64 / (1 << 20) as f64
    );
    profile_unet(&mut t, args)?;
    if !args.twin {
        return Ok(());
    }
    unet_twin(&t, args, &timing)
}

/// The same number of U-Net steps again under the profiler, every dispatch timed: a table
/// by kernel family and the slowest entry points.
fn profile_unet(t: &mut UnetTrainer, args: &Args) -> Result<()> {
    let gpu = t.gpu.clone();
    let mut profile = qemesh::gpu::Profile::empty(gpu.profile_method());
    let w1 = Instant::now();
    for i in 0..args.steps {
        let ((), p) = gpu.profile(|| t.step(args.warmup + args.steps + i))?;
        profile.merge(&p);
    }
    let step_wall = w1.elapsed().as_secs_f64() / args.steps as f64;
    let per_step = profile.scaled(args.steps);
    let gpu_total = per_step.total_seconds();
    println!(
        "profiled U-Net step ({}): {:.0} ms wall, {:.0} ms of it in dispatches ({} dispatches \
         per step)",
        gpu.profile_method().describe(),
        1e3 * step_wall,
        1e3 * gpu_total,
        per_step.dispatches()
    );
    println!("kernel family | dispatches per step | ms per step | % of step wall | % of GPU");
    for f in per_step.families() {
        println!(
            "  {}: {} | {:.1} ms | {:.1} % | {:.1} %",
            f.family,
            f.dispatches,
            1e3 * f.seconds,
            100.0 * f.seconds / step_wall,
            100.0 * f.seconds / gpu_total
        );
    }
    println!("slowest entry points | dispatches per step | ms per step | % of GPU");
    for k in per_step.kernels.iter().take(top_entries(12)) {
        println!(
            "  {}::{}: {} | {:.1} ms | {:.1} %",
            k.family,
            k.entry,
            k.dispatches,
            1e3 * k.seconds,
            100.0 * k.seconds / gpu_total
        );
    }
    Ok(())
}

/// `--unet --twin`: benches/unet_twin.py on the same U-Net and step, its parameter count
/// checked against ours, and the ratio of the two.
fn unet_twin(t: &UnetTrainer, args: &Args, timing: &Timing) -> Result<()> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/unet_twin.py");
    let mut cmd = std::process::Command::new(&args.python);
    cmd.arg(&script)
        .args(["--steps", &args.steps.to_string()])
        .args(["--warmup", &args.warmup.to_string()])
        .args(["--batch", &t.b.to_string()])
        .args(["--config", &t.cfg.name])
        .args(["--latent-channels", &t.c.to_string()])
        .args(["--latent-n", &t.n.to_string()]);
    eprintln!("running the PyTorch twin: {cmd:?}");
    let out = cmd
        .stderr(std::process::Stdio::inherit())
        .output()
        .map_err(|e| Error::io(&script, e))?;
    let text = String::from_utf8_lossy(&out.stdout);
    print!("{text}");
    if !out.status.success() {
        return Err(Error::input(format!(
            "{}: exited with {}",
            script.display(),
            out.status
        )));
    }
    let line = text
        .lines()
        .rev()
        .find_map(|l| l.strip_prefix("twin: "))
        .ok_or_else(|| Error::input(format!("{}: no `twin:` line", script.display())))?;
    let twin: UnetTwinReport = serde_json::from_str(line)
        .map_err(|e| Error::input(format!("twin report {line:?}: {e}")))?;
    let params = t.params;
    if twin.parameters != params {
        return Err(Error::input(format!(
            "the twin has {} parameters, qemesh's U-Net {params}: not the same network",
            twin.parameters
        )));
    }
    let ours = timing.rate;
    println!(
        "U-Net step, qemesh / PyTorch {} ({} threads): {:.3}x latents/s ({ours:.2} vs {:.2}; \
         {:.0} vs {:.0} ms per step){}",
        twin.torch,
        twin.threads,
        ours / twin.latents_per_s,
        twin.latents_per_s,
        1e3 * timing.wall / args.steps as f64,
        twin.ms_per_step,
        timing.cpu.map_or(String::new(), |v| format!(
            ", {:.3}x latents per CPU-second",
            twin.cpu_s_per_step / v
        ))
    );
    Ok(())
}

fn main() -> Result<()> {
    let args = parse_args();
    if args.unet {
        return run_unet(&args);
    }
    let (mut t, flops) = vae_trainer(&args)?;
    let gpu = t.gpu.clone();
    let warm = warm_up(&gpu, args.warmup, |_| t.step(None).map(drop))?;
    gpu.sync()?;
    println!(
        "warm-up: {} steps in {:.1} s (pipeline compilation included)",
        args.warmup,
        warm.elapsed().as_secs_f64()
    );
    let timing = plain_steps(&mut t, &args)?;
    profiled_steps(&mut t, &args, &flops)?;
    print_memory(&t, &args);
    if args.twin {
        vae_twin(&t, &args, &timing)?;
    }
    Ok(())
}

/// The VAE trainer of the config (`--batch` in place of its batch) on a prepared synthetic
/// dataset, after printing the adapter, the config and the FLOPs of a step.
fn vae_trainer(args: &Args) -> Result<(Trainer, Flops)> {
    let mut cfg = VaeConfig::resolve(&args.config)?;
    if let Some(b) = args.batch {
        cfg.train.batch = b;
    }
    let batch = cfg.train.batch;
    let gpu = Gpu::new()?;
    let info = gpu.info();
    println!(
        "adapter: {} ({:?}, {}); per-kernel times: {}",
        info.name,
        info.backend,
        info.driver_info,
        gpu.profile_method().describe()
    );
    if info.backend != wgpu::Backend::Vulkan {
        eprintln!(
            "note: this is not the Vulkan backend; CI and users run Vulkan (WGPU_BACKEND=vulkan)"
        );
    }
    let shapes = args.shapes.unwrap_or(batch.max(8) + 2).max(batch);
    let dir = dataset(&cfg, shapes)?;
    let split = Arc::new(SplitData::open(&dir, "train")?);
    let bopts = BatchOptions {
        batch,
        surface_samples: cfg.train.surface_samples,
        occupancy_points: cfg.train.occupancy_points,
        seed: 0,
        shuffle: true,
        drop_last: true,
        occupancy_at_centres: false,
    };
    let loader = Loader::new(split.clone(), bopts.clone(), LoaderPosition::default(), 0);
    let vae = Vae::new(&gpu, &cfg, 0)?;
    let opt = vae.store.adamw(&AdamWConfig {
        lr: cfg.train.lr,
        weight_decay: cfg.train.weight_decay,
        max_grad_norm: Some(cfg.train.clip),
        ..Default::default()
    })?;
    let flops = Flops::of(&cfg, batch);
    println!(
        "config {}: batch {batch}, {} surface samples and {} occupancy points per shape, \
         {} parameters; {:.2} GFLOP per step in conv3d (k > 1), {:.2} in matmul \
         (1×1×1 convs, D_occ), forward + backward",
        cfg.name,
        cfg.train.surface_samples,
        cfg.train.occupancy_points,
        vae.store.num_values(),
        flops.conv_total() * 1e-9,
        flops.matmul * 1e-9
    );
    let trainer = Trainer {
        gpu: gpu.clone(),
        cfg,
        vae,
        opt,
        loader,
        split,
        bopts,
        step: 0,
        memory: Vec::new(),
        by_phase: std::array::from_fn(|_| Profile::empty(gpu.profile_method())),
    };
    Ok((trainer, flops))
}

/// Plain steps: the trainer's loop as it runs.
fn plain_steps(t: &mut Trainer, args: &Args) -> Result<Timing> {
    let gpu = t.gpu.clone();
    let batch = t.cfg.train.batch;
    let mut walls = Vec::new();
    let mut plain = Phases::default();
    let cpu0 = process_cpu_seconds();
    let started = Instant::now();
    for _ in 0..args.steps {
        let s = Instant::now();
        plain.add(&t.step(None)?);
        walls.push(s.elapsed().as_secs_f64());
    }
    gpu.sync()?;
    let wall = started.elapsed().as_secs_f64();
    let cpu = cpu0
        .zip(process_cpu_seconds())
        .map(|(a, b)| (b - a) / args.steps as f64);
    let ours_rate = (args.steps * batch) as f64 / wall;
    let cpu_text = cpu.map_or("n/a".into(), |c| format!("{c:.2}"));
    println!(
        "qemesh train step (batch {batch}, {} steps): {ours_rate:.2} shapes/s, {:.0} ms per \
         step (median {:.0}), {cpu_text} CPU-s per step",
        args.steps,
        1e3 * wall / args.steps as f64,
        1e3 * median(walls)
    );
    Ok(Timing {
        wall,
        cpu,
        rate: ours_rate,
    })
}

/// Profiled steps: every phase to completion, every dispatch timed; tables by phase, by
/// kernel family (with GFLOP/s and the split over the phases) and the slowest entry points.
fn profiled_steps(t: &mut Trainer, args: &Args, flops: &Flops) -> Result<()> {
    let mut profile = Profile::empty(t.gpu.profile_method());
    let mut phases = Phases::default();
    for _ in 0..args.steps {
        phases.add(&t.step(Some(&mut profile))?);
    }
    let n = args.steps as f64;
    let step_wall = phases.total() / n;
    let per_step = profile.scaled(args.steps);
    let gpu_total = per_step.total_seconds();
    println!(
        "profiled step: {:.0} ms wall, {:.0} ms of it in dispatches ({} dispatches per step)",
        1e3 * step_wall,
        1e3 * gpu_total,
        per_step.dispatches()
    );
    println!("phase | wall ms per step | % of step");
    for (name, s) in phases.rows() {
        println!(
            "  {name}: {:.1} ms | {:.1} %",
            1e3 * s / n,
            100.0 * s / n / step_wall
        );
    }
    let phase_tables: Vec<Profile> = t.by_phase.iter().map(|p| p.scaled(args.steps)).collect();
    print_families(&per_step, &phase_tables, flops, step_wall);
    println!("slowest entry points | dispatches per step | ms per step | % of GPU | GFLOP/s");
    for k in per_step.kernels.iter().take(top_entries(15)) {
        let gf = flops
            .for_entry(k.entry)
            .map_or("-".into(), |fl| format!("{:.2}", fl / k.seconds * 1e-9));
        println!(
            "  {}::{}: {} | {:.1} ms | {:.1} % | {gf}",
            k.family,
            k.entry,
            k.dispatches,
            1e3 * k.seconds,
            100.0 * k.seconds / gpu_total
        );
    }
    Ok(())
}

/// The profiled step by kernel family: dispatches, time, shares, GFLOP/s where the bench
/// knows the family's FLOPs, and the family's time in each phase.
fn print_families(per_step: &Profile, phase_tables: &[Profile], flops: &Flops, step_wall: f64) {
    let gpu_total = per_step.total_seconds();
    println!(
        "kernel family | dispatches per step | ms per step | % of step wall | % of GPU | GFLOP/s \
         | ms in upload / forward / backward / optimizer"
    );
    // Where the device has subgroups, conv3d's and matmul's FLOPs run partly on their
    // `_subgroup` twins: the GFLOP/s on the base family's line is over both.
    let base = |family: &str| family.trim_end_matches("_subgroup").to_string();
    let families = per_step.families();
    let base_seconds = |family: &str| -> f64 {
        families
            .iter()
            .filter(|f| base(f.family) == family)
            .map(|f| f.seconds)
            .sum()
    };
    for f in &families {
        let gf = if base(f.family) != f.family {
            format!("(in {}'s)", base(f.family))
        } else {
            flops.for_family(f.family).map_or("-".into(), |fl| {
                let seconds = base_seconds(f.family);
                let both = if seconds > f.seconds {
                    format!(" (with {}_subgroup)", f.family)
                } else {
                    String::new()
                };
                format!("{:.2}{both}", fl / seconds * 1e-9)
            })
        };
        let split: Vec<String> = phase_tables
            .iter()
            .map(|p| format!("{:.1}", 1e3 * p.family_seconds(f.family)))
            .collect();
        println!(
            "  {}: {} | {:.1} ms | {:.1} % | {:.1} % | {gf} | {}",
            f.family,
            f.dispatches,
            1e3 * f.seconds,
            100.0 * f.seconds / step_wall,
            100.0 * f.seconds / gpu_total,
            split.join(" / ")
        );
    }
}

/// GPU memory after every step, and whether it stayed flat after the warm-up.
fn print_memory(t: &Trainer, args: &Args) {
    let mib = |b: u64| format!("{:.1}", b as f64 / 1048576.0);
    let in_use: Vec<String> = t.memory.iter().map(|m| mib(m.0)).collect();
    let pooled: Vec<String> = t.memory.iter().map(|m| mib(m.1)).collect();
    let after_warm = &t.memory[args.warmup.min(t.memory.len().saturating_sub(1))..];
    let flat = |f: fn(&(u64, u64)) -> u64| {
        after_warm.iter().map(f).min() == after_warm.iter().map(f).max()
    };
    println!(
        "GPU MiB in use after each step (live tensors: parameters, AdamW moments): {} ({})",
        in_use.join(" "),
        if flat(|m| m.0) { "flat" } else { "NOT flat" }
    );
    println!(
        "GPU MiB allocated from wgpu (the pool, incl. a step's peak) after each step: {} ({} \
         after warm-up; {} buffers created in all)",
        pooled.join(" "),
        if flat(|m| m.1) { "flat" } else { "NOT flat" },
        t.gpu.pool_stats().allocations
    );
}

/// `--twin` (and `--check`): benches/vae_twin.py with the same batch and steps, and the
/// ratio of the two.
fn vae_twin(t: &Trainer, args: &Args, timing: &Timing) -> Result<()> {
    let check_dir = args.check.then(|| {
        std::env::temp_dir().join(format!("qemesh-bench-train-check-{}", std::process::id()))
    });
    if let Some(d) = &check_dir {
        export_check(t, d)?;
    }
    let twin = run_twin(args, t.cfg.train.batch, &t.cfg.name, check_dir.as_deref())?;
    if let Some(d) = &check_dir {
        let _ = std::fs::remove_dir_all(d);
    }
    let cpu_ratio = timing.cpu.map(|c| twin.cpu_s_per_step / c);
    let cpu_text = timing.cpu.map_or("n/a".into(), |c| format!("{c:.2}"));
    let ours_rate = timing.rate;
    println!(
        "ratio qemesh / PyTorch {} ({} threads): {:.3}x shapes/s ({ours_rate:.2} vs {:.2}; \
         {:.0} vs {:.0} ms per step), {} shapes per CPU-second ({cpu_text} vs {:.2} CPU-s \
         per step); issue 9's floor 0.1x, issue 12's target 0.3x{}",
        twin.torch,
        twin.threads,
        ours_rate / twin.shapes_per_s,
        twin.shapes_per_s,
        1e3 * timing.wall / args.steps as f64,
        twin.ms_per_step,
        cpu_ratio.map_or("n/a".into(), |r| format!("{r:.3}x")),
        twin.cpu_s_per_step,
        twin.check
            .map_or(String::new(), |c| format!("; forward check: {c}"))
    );
    Ok(())
}
