//! How a generation bundle treats latents: the measurements behind weights/README.md's
//! "latent scale" section, for anyone whose samples come out as fragments.
//!
//! ```text
//! cargo run --release --example latent_diagnostics -- BUNDLE LATENT_CACHE [ROWS]
//! ```
//! `LATENT_CACHE`: the `latents/` folder of a `train diffusion` run (raw μ of the training
//! shapes). `ROWS` (default 8) rows spread evenly over the cache are used. Printed:
//! 1. the normalised latents' statistics (what the U-Net is trained on);
//! 2. decoder robustness: occupied cells and their IoU with the clean decode after adding
//!    Gaussian noise of σ in the normalised space;
//! 3. the U-Net's error by timestep: the mean |error| of ε̂ (for a v-model, the ε̂ its v̂
//!    implies) and of x̂_0, against the noise level √(1 - ᾱ_t) and the signal √ᾱ_t;
//! 4. SDEdit: the rows noised to t₀ and denoised (DDIM, 25 steps, clipped), then decoded;
//! 5. generation from noise (DDIM-50 with and without clipping x̂_0): the latents'
//!    statistics against the data's and the occupied cells.
//!
//! "hf" is the mean |difference| of neighbours along z: how rough a latent is.
use std::path::PathBuf;

use qemesh::gpu::Gpu;
use qemesh::model::bridge;
use qemesh::model::bundle::Bundle;
use qemesh::model::diffusion::{self, ClipRange, Sampler, Schedule};
use qemesh::model::latents::LatentCache;
use qemesh::nn::Ctx;
use qemesh::tensor::{no_grad, Tensor};

fn occupied(logits: &[f32]) -> Vec<bool> {
    logits.iter().map(|&v| v > 0.0).collect()
}

/// (occupied cells of `b`, IoU of `a` and `b`).
fn iou(a: &[bool], b: &[bool]) -> (usize, f64) {
    let both = a.iter().zip(b).filter(|(x, y)| **x && **y).count();
    let any = a.iter().zip(b).filter(|(x, y)| **x || **y).count();
    (
        b.iter().filter(|x| **x).count(),
        both as f64 / any.max(1) as f64,
    )
}

/// "mean std [lo, hi] hf".
fn describe(v: &[f32], n: usize) -> String {
    let len = v.len() as f64;
    let mean = v.iter().map(|&x| x as f64).sum::<f64>() / len;
    let std = (v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / len).sqrt();
    let lo = v.iter().cloned().fold(f32::INFINITY, f32::min);
    let hi = v.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
    let (mut rough, mut pairs) = (0.0, 0usize);
    for (i, w) in v.windows(2).enumerate() {
        if (i + 1) % n != 0 {
            rough += (w[1] - w[0]).abs() as f64;
            pairs += 1;
        }
    }
    format!(
        "mean {mean:.3} std {std:.3} range [{lo:.2}, {hi:.2}] hf {:.3}",
        rough / pairs.max(1) as f64
    )
}

/// Occupancy of each row's cells as the bundle's D_occ decodes normalised latents `x`.
fn decode(bundle: &Bundle, x: &Tensor) -> qemesh::Result<Vec<Vec<bool>>> {
    let logits = bridge::cell_logits(&bundle.vae, &bundle.stats.denormalize(x)?)?;
    Ok(logits.iter().map(|l| occupied(l)).collect())
}

/// "occupied/IoU" of each row of `got` against the clean decode.
fn compare(got: &[Vec<bool>], clean: &[Vec<bool>]) -> String {
    got.iter()
        .zip(clean)
        .map(|(g, cl)| {
            let (k, i) = iou(cl, g);
            format!("{k}/{i:.2}")
        })
        .collect::<Vec<_>>()
        .join(" ")
}

/// The rows of the cache under study, normalised, with their U-Net labels.
struct Rows {
    /// Cache rows used.
    rows: Vec<usize>,
    categories: Vec<Option<String>>,
    /// The rows' normalised latents, row after row.
    x0_host: Vec<f32>,
    /// Their U-Net labels (`None`: an unconditional bundle).
    labels: Option<Vec<usize>>,
}

/// `count` rows spread evenly over the cache.
fn pick_rows(bundle: &Bundle, cache: &LatentCache, count: usize) -> qemesh::Result<Rows> {
    let n = cache.side;
    let (per, plane) = (cache.per_row(), n * n * n);
    let rows: Vec<usize> = (0..count).map(|i| i * cache.len() / count).collect();
    let mut x0_host = Vec::with_capacity(rows.len() * per);
    for &r in &rows {
        x0_host.extend(
            bundle
                .stats
                .normalize_host(&cache.data[r * per..(r + 1) * per], plane),
        );
    }
    let categories: Vec<Option<String>> =
        rows.iter().map(|&r| cache.categories[r].clone()).collect();
    let labels: Option<Vec<usize>> = if bundle.labels.is_empty() {
        None
    } else {
        Some(
            categories
                .iter()
                .map(|c| {
                    Ok(bundle
                        .label(c.as_deref())?
                        .unwrap_or(bundle.unet.null_label()))
                })
                .collect::<qemesh::Result<_>>()?,
        )
    };
    Ok(Rows {
        rows,
        categories,
        x0_host,
        labels,
    })
}

/// What every section below works on: the bundle, the rows' latents on the GPU, their
/// labels, the clean decode, and the shape and noise ids of the batch.
struct Study<'a> {
    gpu: &'a Gpu,
    bundle: &'a Bundle,
    x0: Tensor,
    labels: Option<&'a [usize]>,
    clean: Vec<Vec<bool>>,
    shape: [usize; 5],
    ids: Vec<u64>,
    sched: Schedule,
}

fn main() -> qemesh::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 3 {
        eprintln!("usage: latent_diagnostics BUNDLE LATENT_CACHE [ROWS]");
        std::process::exit(2);
    }
    let _g = no_grad();
    let gpu = Gpu::new()?;
    let bundle = Bundle::load(&gpu, &args[1])?;
    let cache = LatentCache::load(&PathBuf::from(&args[2]))?;
    let count: usize = args
        .get(3)
        .map_or(Ok(8), |s| s.parse())
        .map_err(|_| qemesh::Error::input(format!("ROWS {:?} is not a count", args.get(3))))?;
    let (c, n) = (cache.channels, cache.side);
    if (c, n) != (bundle.unet.latent_channels, bundle.unet.latent_n) {
        return Err(qemesh::Error::input(format!(
            "{}: {c}×{n}³ latents, the bundle's U-Net takes {}×{}³",
            args[2], bundle.unet.latent_channels, bundle.unet.latent_n
        )));
    }
    let picked = pick_rows(&bundle, &cache, count)?;
    let b = picked.rows.len();
    println!(
        "bundle {} ({:?} normalisation, {:?} prediction); rows {:?} of {} ({:?})",
        args[1],
        bundle.stats.norm,
        bundle.unet.config.diffusion.prediction,
        picked.rows,
        cache.len(),
        picked.categories
    );
    let all = bundle.stats.normalize_host(&cache.data, n * n * n);
    println!("1. all training latents, normalised: {}", describe(&all, n));
    println!(
        "   these rows:                       {}",
        describe(&picked.x0_host, n)
    );
    let shape = [b, c, n, n, n];
    let x0 = Tensor::from_vec(&gpu, &shape, picked.x0_host.clone())?;
    let clean = decode(&bundle, &x0)?;
    let study = Study {
        gpu: &gpu,
        bundle: &bundle,
        x0,
        labels: picked.labels.as_deref(),
        clean,
        shape,
        ids: (0..b as u64).collect(),
        sched: Schedule::from_config(&bundle.unet.config.diffusion),
    };
    decoder_robustness(&study)?;
    let clip = ClipRange::of_latents(&gpu, &bundle.stats)?;
    unet_error_by_timestep(&study)?;
    sdedit(&study, &clip)?;
    from_noise(&study, &clip)
}

/// 2. the clean decode's occupied cells, and how noise in the normalised space changes them.
fn decoder_robustness(s: &Study) -> qemesh::Result<()> {
    println!(
        "2. clean decode, occupied cells: {:?}",
        s.clean
            .iter()
            .map(|a| a.iter().filter(|x| **x).count())
            .collect::<Vec<_>>()
    );
    for sigma in [0.03f32, 0.1, 0.3] {
        let noise = diffusion::sample_noise(s.gpu, &s.shape, 99, &s.ids, 0)?;
        let got = decode(s.bundle, &s.x0.add(&noise.scale(sigma)?)?)?;
        println!(
            "   + noise σ {sigma}: occupied/IoU {}",
            compare(&got, &s.clean)
        );
    }
    Ok(())
}

/// 3. the U-Net's mean |error| of ε̂ and x̂_0 at timesteps from nearly clean to pure noise.
fn unet_error_by_timestep(s: &Study) -> qemesh::Result<()> {
    let (sched, x0, b) = (&s.sched, &s.x0, s.shape[0]);
    let prediction = s.bundle.unet.config.diffusion.prediction;
    println!("3. U-Net error by timestep (mean |error|)");
    for t in [10usize, 50, 100, 200, 400, 600, 800, 999] {
        let ab = sched.alphas_cumprod[t];
        let eps = diffusion::sample_noise(s.gpu, &s.shape, 7, &s.ids, 0)?;
        let xt = diffusion::q_sample(sched, x0, &eps, &vec![t; b])?;
        let out = s
            .bundle
            .unet
            .forward(&xt, &vec![t; b], s.labels, &Ctx::eval())?;
        // A v-model's output is v̂, not ε̂: compare the ε̂ it implies.
        let e = diffusion::predicted_eps(sched, prediction, t, &xt, &out)?;
        let mean_abs = |a: &Tensor, b: &Tensor| -> qemesh::Result<f64> {
            Ok(qemesh::ops::elementwise::abs(&a.sub(b)?)?
                .sum_all()?
                .item()? as f64
                / a.numel() as f64)
        };
        let x0_hat = xt
            .sub(&e.scale((1.0 - ab).sqrt() as f32)?)?
            .scale((1.0 / ab.sqrt()) as f32)?;
        println!(
            "   t {t:4}: signal √ᾱ {:.3}, noise √(1-ᾱ) {:.3}; ε̂ {:.4}, x̂_0 {:.4}",
            ab.sqrt(),
            (1.0 - ab).sqrt(),
            mean_abs(&e, &eps)?,
            mean_abs(&x0_hat, x0)?
        );
    }
    Ok(())
}

/// 4. SDEdit: the rows noised to t₀ and denoised by 25 clipped DDIM steps, then decoded.
fn sdedit(s: &Study, clip: &ClipRange) -> qemesh::Result<()> {
    let (sched, b, n) = (&s.sched, s.shape[0], s.shape[2]);
    let prediction = s.bundle.unet.config.diffusion.prediction;
    println!(
        "4. SDEdit (noise to t₀, DDIM-25 back, clipped): occupied/IoU against the clean decode"
    );
    for t0 in [100usize, 300, 600] {
        let eps = diffusion::sample_noise(s.gpu, &s.shape, 11, &s.ids, 0)?;
        let mut x = diffusion::q_sample(sched, &s.x0, &eps, &vec![t0; b])?;
        let mut ts: Vec<usize> = (0..=t0).rev().step_by((t0 / 25).max(1)).collect();
        if ts.last() != Some(&0) {
            ts.push(0);
        }
        for (i, &t) in ts.iter().enumerate() {
            let out = s
                .bundle
                .unet
                .forward(&x, &vec![t; b], s.labels, &Ctx::eval())?;
            let e = diffusion::predicted_eps(sched, prediction, t, &x, &out)?;
            let e = diffusion::clipped_eps(sched, t, &x, &e, clip)?;
            let step = diffusion::ddim_coefs(sched, t, ts.get(i + 1).copied(), 0.0);
            x = diffusion::apply_step(&x, &e, &step, None)?;
        }
        println!(
            "   t₀ {t0}: {}; {}",
            compare(&decode(s.bundle, &x)?, &s.clean),
            describe(&x.to_vec()?, n)
        );
    }
    Ok(())
}

/// 5. DDIM-50 from noise, with and without clipping x̂_0: the latents and occupied cells.
fn from_noise(s: &Study, clip: &ClipRange) -> qemesh::Result<()> {
    let n = s.shape[2];
    println!("5. DDIM-50 from noise (seed 0, the rows' labels)");
    let ddim = Sampler::Ddim {
        spacing: qemesh::model::diffusion::Spacing::Leading,
        steps: 50,
        eta: 0.0,
    };
    for (name, clip) in [("plain", None), ("clipped", Some(clip))] {
        let x = diffusion::sample(&s.bundle.unet, &ddim, s.labels, clip, 0, &s.ids, |_, _| {})?;
        let cells: Vec<usize> = decode(s.bundle, &x)?
            .iter()
            .map(|a| a.iter().filter(|x| **x).count())
            .collect();
        println!(
            "   {name:7}: {}; occupied cells {cells:?}",
            describe(&x.to_vec()?, n)
        );
    }
    Ok(())
}
