//! Sampling latency per shape (harness = false): the tiny VAE and `unet_tiny` with fresh
//! weights (latency does not depend on training; the extraction's does somewhat, through
//! the number of active cells, which is printed), DDIM-50 and optionally DDPM-1000, split
//! into denoising, decoding (D_P, D_N, D_Q + D_occ at every cell centre, download) and
//! extraction (+ float32 snap and exact check), at batch 1 and larger batches. Stages run
//! one after the other (no overlap of extraction with the next batch), so each figure is
//! that stage alone; the machine may be shared, so wall times are noisy.
//!
//! `--profile` then runs DDIM denoising steps at each batch under the profiler (GPU timestamps
//! around every dispatch) and prints, per denoising step and then for the decoding of the
//! batch, the time by kernel family and the slowest entry points (12, or QEMESH_BENCH_TOP),
//! with the dispatch counts: the data to choose the next optimisation of sampling from.
//!
//! `--startup` measures instead what a host's first click costs with the shipped bundle
//! (`Generator`, `Weights::Default`, DDIM-25, one shape): on a fresh device, the first
//! `generate` cold against `warm_up` and then the first `generate`, alternating twice, each
//! beside the second generation on the same device. Run it with the disk caches off so
//! that every device compiles afresh:
//! `QEMESH_PIPELINE_CACHE=off MESA_SHADER_CACHE_DISABLE=true cargo bench --bench sample -- --startup`.
//!
//! cargo bench --bench sample -- [--batches 1,4] [--count N] [--ddpm] [--vae tiny] [--unet tiny] [--profile] [--startup]
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use qemesh::gpu::Gpu;
use qemesh::model::bundle::Bundle;
use qemesh::model::config::UnetConfig;
use qemesh::model::diffusion::{sample_noise, Sampler};
use qemesh::model::generate::{denoise, generate, GenerateOptions};
use qemesh::model::latents::LatentStats;
use qemesh::model::unet::Unet;
use qemesh::model::{Vae, VaeConfig};

fn arg(name: &str) -> Option<String> {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
}

/// `--startup`: the first generation's time with and without `warm_up`.
fn startup() {
    use qemesh::{GenerateOptions, Generator, Spacing, Weights};
    let options = GenerateOptions::default()
        .with_category("chair")
        .with_sampler(Sampler::Ddim {
            steps: 25,
            eta: 0.0,
            spacing: Spacing::Leading,
        });
    for env in ["QEMESH_PIPELINE_CACHE", "MESA_SHADER_CACHE_DISABLE"] {
        println!(
            "{env}={}",
            std::env::var(env).unwrap_or_else(|_| "(unset)".into())
        );
    }
    let secs = |t: Instant| t.elapsed().as_secs_f64();
    for round in 0..2 {
        for warm in [false, true] {
            let t = Instant::now();
            let g = Generator::on_gpu(Gpu::new().unwrap(), Weights::Default).unwrap();
            let load = secs(t);
            let t = Instant::now();
            if warm {
                g.warm_up(&options).unwrap();
            }
            let warm_up = secs(t);
            let before = g.gpu().pipeline_stats().pipelines;
            let t = Instant::now();
            let first = g.generate(1, &options).unwrap();
            let first_s = secs(t);
            let compiled = g.gpu().pipeline_stats().pipelines - before;
            let t = Instant::now();
            let second = g.generate(1, &options).unwrap();
            let second_s = secs(t);
            assert_eq!(first, second);
            println!(
                "round {round} {}: load {load:.2} s, warm_up {warm_up:.2} s, first generate \
                 {first_s:.2} s ({compiled} pipelines compiled in it), second {second_s:.2} s, \
                 first/second {:.2}",
                if warm { "warm_up" } else { "cold   " },
                first_s / second_s
            );
        }
    }
}

fn main() {
    if std::env::args().any(|a| a == "--startup") {
        return startup();
    }
    let gpu = Gpu::new().unwrap_or_else(|e| panic!("{e}"));
    println!(
        "adapter: {} ({:?}, {:?})",
        gpu.info().name,
        gpu.info().backend,
        gpu.info().device_type
    );
    let vcfg = VaeConfig::resolve(&arg("--vae").unwrap_or("tiny".into())).unwrap();
    let ucfg = UnetConfig::resolve(&arg("--unet").unwrap_or("tiny".into())).unwrap();
    let batches: Vec<usize> = arg("--batches")
        .unwrap_or("1,4".into())
        .split(',')
        .map(|s| s.parse().expect("--batches 1,4"))
        .collect();
    let ddpm = std::env::args().any(|a| a == "--ddpm");
    let (c, n) = (vcfg.latent_channels, vcfg.latent_n);
    let bundle = Bundle {
        path: PathBuf::from("<fresh weights>"),
        vae: Vae::new(&gpu, &vcfg, 1).unwrap(),
        has_encoder: true,
        unet: Unet::new(&gpu, &ucfg, c, n, 0, 2).unwrap(),
        stats: LatentStats {
            min: vec![-1.0; c],
            max: vec![1.0; c],
            ..Default::default()
        },
        labels: Vec::new(),
        metadata: BTreeMap::new(),
    };
    println!(
        "VAE {} ({}³ cells, K {}, latent {c}×{n}³), U-Net {} ({} parameters)",
        vcfg.name,
        vcfg.grid_n,
        vcfg.k,
        ucfg.name,
        bundle.unet.store.num_values()
    );
    let mut cases = vec![(
        "DDIM-50",
        Sampler::Ddim {
            spacing: qemesh::model::diffusion::Spacing::Leading,
            steps: 50,
            eta: 0.0,
        },
        batches.clone(),
    )];
    if ddpm {
        cases.push(("DDPM-1000", Sampler::Ddpm, vec![1]));
    }
    // warm-up: pipelines compiled, buffers pooled
    let warm = GenerateOptions::default()
        .with_sampler(Sampler::Ddim {
            steps: 2,
            eta: 0.0,
            spacing: qemesh::model::diffusion::Spacing::Leading,
        })
        .with_batch(*batches.iter().max().unwrap())
        .with_overlap(false);
    let ids: Vec<u64> = (0..warm.batch as u64).collect();
    generate(&bundle, &ids, &warm, &mut |_| Ok(())).unwrap();
    println!(
        "| sampler | batch | samples | denoise ms/shape | decode ms/shape | extract ms/shape | total s/shape | active cells (mean) | valid |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for (name, sampler, bs) in cases {
        for b in bs {
            let count: usize = arg("--count").map(|s| s.parse().unwrap()).unwrap_or(2 * b);
            let opts = GenerateOptions::default()
                .with_sampler(sampler)
                .with_seed(11)
                .with_batch(b)
                .with_overlap(false);
            let ids: Vec<u64> = (0..count as u64).collect();
            let t = Instant::now();
            let out = generate(&bundle, &ids, &opts, &mut |_| Ok(())).unwrap();
            let wall = t.elapsed().as_secs_f64();
            let k = out.len() as f64;
            let mean = |f: &dyn Fn(&qemesh::model::generate::SampleStats) -> f64| {
                out.iter().map(|s| f(&s.stats)).sum::<f64>() / k
            };
            println!(
                "| {name} | {b} | {count} | {:.0} | {:.0} | {:.0} | {:.2} | {:.0} | {}/{} |",
                mean(&|s| s.ms_denoise),
                mean(&|s| s.ms_decode),
                mean(&|s| s.ms_extract),
                wall / k,
                mean(&|s| s.active_cells as f64),
                out.iter().filter(|s| s.stats.valid).count(),
                out.len()
            );
            // an invalid sample is a finding: keep its mesh for `qemesh check`
            for g in out.iter().filter(|g| !g.stats.valid) {
                let path = std::env::temp_dir().join(format!(
                    "qemesh-sample-bench-invalid-{}-b{b}-{}.obj",
                    name, g.stats.id
                ));
                if let Some(m) = &g.mesh {
                    qemesh::geometry::io::save_mesh(&path, m).unwrap();
                }
                println!(
                    "  invalid: sample {} {:?}{}",
                    g.stats.id,
                    g.stats,
                    if g.mesh.is_some() {
                        format!(" -> {}", path.display())
                    } else {
                        String::new()
                    }
                );
            }
        }
    }
    if std::env::args().any(|a| a == "--profile") {
        for &b in &batches {
            profile_denoising(&gpu, &bundle, b);
        }
    }
}

/// DDIM steps at batch `b` under the profiler, reported per denoising step, then the decoding
/// of their latents.
fn profile_denoising(gpu: &Gpu, bundle: &Bundle, b: usize) {
    const STEPS: usize = 10;
    let (c, n) = (bundle.unet.latent_channels, bundle.unet.latent_n);
    let ids: Vec<u64> = (0..b as u64).collect();
    let sampler = Sampler::Ddim {
        spacing: qemesh::model::diffusion::Spacing::Leading,
        steps: STEPS,
        eta: 0.0,
    };
    let x_t = sample_noise(gpu, &[b, c, n, n, n], 5, &ids, 0).unwrap();
    let _g = qemesh::tensor::no_grad();
    let t = Instant::now();
    let (x, p) = gpu
        .profile(|| {
            denoise(bundle, &sampler, None, true, None, 5, x_t, &ids, |_, _| {
                Ok(())
            })
        })
        .unwrap();
    x.to_vec().unwrap();
    let wall = t.elapsed().as_secs_f64() / STEPS as f64;
    print_profile(
        gpu,
        &format!("DDIM step at batch {b}"),
        wall,
        &p.scaled(STEPS),
    );
    // The decoders on the denoised latents, as `generate` runs them after the sampler.
    let t = Instant::now();
    let (_, p) = gpu
        .profile(|| qemesh::model::bridge::decode(&bundle.vae, &x))
        .unwrap();
    let wall = t.elapsed().as_secs_f64();
    print_profile(gpu, &format!("decoding of a batch of {b}"), wall, &p);
}

/// One profiled stage (`per_step`: its dispatches, already divided by the steps) by kernel
/// family and by entry point.
fn print_profile(gpu: &Gpu, what: &str, wall: f64, per_step: &qemesh::gpu::Profile) {
    let gpu_total = per_step.total_seconds();
    println!(
        "profiled {what} ({}): {:.1} ms wall, {:.1} ms of it in dispatches ({} dispatches, \
         {:.0} us of dispatch time each on average)",
        gpu.profile_method().describe(),
        1e3 * wall,
        1e3 * gpu_total,
        per_step.dispatches(),
        1e6 * gpu_total / per_step.dispatches().max(1) as f64
    );
    println!("kernel family | dispatches | ms | % of wall | % of GPU");
    for f in per_step.families() {
        println!(
            "  {}: {} | {:.2} ms | {:.1} % | {:.1} %",
            f.family,
            f.dispatches,
            1e3 * f.seconds,
            100.0 * f.seconds / wall,
            100.0 * f.seconds / gpu_total
        );
    }
    let top = std::env::var("QEMESH_BENCH_TOP")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(12);
    println!("slowest entry points | dispatches | ms | % of GPU");
    for k in per_step.kernels.iter().take(top) {
        println!(
            "  {}::{}: {} | {:.2} ms | {:.1} %",
            k.family,
            k.entry,
            k.dispatches,
            1e3 * k.seconds,
            100.0 * k.seconds / gpu_total
        );
    }
}
