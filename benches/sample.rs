//! Sampling latency per shape (harness = false): the tiny VAE and `unet_tiny` with fresh
//! weights (latency does not depend on training; the extraction's does somewhat, through
//! the number of active cells, which is printed), DDIM-50 and optionally DDPM-1000, split
//! into denoising, decoding (D_P, D_N, D_Q + D_occ at every cell centre, download) and
//! extraction (+ float32 snap and exact check), at batch 1 and larger batches. Stages run
//! one after the other (no overlap of extraction with the next batch), so each figure is
//! that stage alone; the machine may be shared, so wall times are noisy.
//!
//! cargo bench --bench sample -- [--batches 1,4] [--count N] [--ddpm] [--vae tiny] [--unet tiny]
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use qemesh::gpu::Gpu;
use qemesh::model::bundle::{generate, Bundle, GenerateOptions};
use qemesh::model::diffusion::Sampler;
use qemesh::model::latents::LatentStats;
use qemesh::model::unet::{Unet, UnetConfig};
use qemesh::model::{Vae, VaeConfig};

fn arg(name: &str) -> Option<String> {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
}

fn main() {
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
            steps: 50,
            eta: 0.0,
        },
        batches.clone(),
    )];
    if ddpm {
        cases.push(("DDPM-1000", Sampler::Ddpm, vec![1]));
    }
    // warm-up: pipelines compiled, buffers pooled
    let warm = GenerateOptions {
        sampler: Sampler::Ddim { steps: 2, eta: 0.0 },
        batch: *batches.iter().max().unwrap(),
        overlap: false,
        ..Default::default()
    };
    let ids: Vec<u64> = (0..warm.batch as u64).collect();
    generate(&bundle, &ids, &warm, &mut |_, _, _, _| {}).unwrap();
    println!(
        "| sampler | batch | samples | denoise ms/shape | decode ms/shape | extract ms/shape | total s/shape | active cells (mean) | valid |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for (name, sampler, bs) in cases {
        for b in bs {
            let count: usize = arg("--count").map(|s| s.parse().unwrap()).unwrap_or(2 * b);
            let opts = GenerateOptions {
                sampler,
                seed: 11,
                batch: b,
                overlap: false,
                ..Default::default()
            };
            let ids: Vec<u64> = (0..count as u64).collect();
            let t = Instant::now();
            let out = generate(&bundle, &ids, &opts, &mut |_, _, _, _| {}).unwrap();
            let wall = t.elapsed().as_secs_f64();
            let k = out.len() as f64;
            let mean = |f: &dyn Fn(&qemesh::model::bundle::SampleStats) -> f64| {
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
}
