//! One generation without blocking, for the web build (nothing may block on wasm32): the
//! launches of [`generate::generate`] for sample 0 of a seed at batch 1, with the GPU
//! awaited after every sampler move (so the progress it reports is the GPU's, and a
//! cancel stops it within one move) and every download awaited. Natively the awaits
//! poll the device, which is how the tests compare it with the blocking pipeline.
use super::bridge;
use super::bundle::Bundle;
use super::diffusion::{sample_noise, ClipRange, Denoiser};
use super::generate::{
    self, check_batch, check_cycle, empty_stats, sample_label, GenerateOptions, GeneratedShape,
    Progress, Stage,
};
use crate::tensor::no_grad;
use crate::time::Instant;
use crate::Result;

/// Sample 0 of `opts.seed` (what `generate::generate` gives for id 0 at batch 1).
/// `progress` is called at each stage and after each sampler move once the GPU has run
/// it; an error it returns (`Error::Cancelled`) stops the generation there.
pub async fn generate_one(
    bundle: &Bundle,
    opts: &GenerateOptions,
    progress: &mut dyn FnMut(Progress) -> Result<()>,
) -> Result<GeneratedShape> {
    check_batch(opts)?;
    check_cycle(bundle, opts)?;
    let label = bundle.label(opts.category.as_deref())?;
    let steps = bundle.sampler_steps(&opts.sampler)?;
    let mut report = |stage: Stage, step: usize, finished: usize| {
        progress(Progress {
            stage,
            step,
            steps,
            finished,
            total: 1,
        })
    };
    let (c, n) = (bundle.unet.latent_channels, bundle.unet.latent_n);
    let gpu = bundle.unet.store.gpu().clone();
    let ids = [0u64];
    let (row_label, name) = sample_label(bundle, opts, label, 0);
    let labels = row_label.map(|l| vec![l]);
    report(Stage::Denoising, 0, 0)?;
    let t = Instant::now();
    let clip = match opts.clip_x0 {
        true => Some(ClipRange::of_latents(&gpu, &bundle.stats)?),
        false => None,
    };
    let x_t = sample_noise(&gpu, &[1, c, n, n, n], opts.seed, &ids, 0)?;
    let mut run = Denoiser::new(
        &bundle.unet,
        &opts.sampler,
        x_t,
        labels.as_deref(),
        clip.as_ref(),
        opts.guidance,
        opts.seed,
        &ids,
    )?;
    while guarded(|| run.step())? {
        gpu.sync_async().await?;
        report(Stage::Denoising, run.done(), 0)?;
    }
    let z = guarded(|| bundle.stats.denormalize(&run.into_latent()))?;
    let ms_denoise = t.elapsed().as_secs_f64() * 1e3;
    report(Stage::Decoding, 0, 0)?;
    let t = Instant::now();
    let decoded = bridge::decode_async(&bundle.vae, &z)
        .await?
        .pop()
        .ok_or_else(|| crate::Error::gpu("the decoders returned no shape"))?;
    let mut stats = empty_stats(name, opts.seed, 0, None);
    stats.ms_denoise = ms_denoise;
    stats.ms_decode = t.elapsed().as_secs_f64() * 1e3;
    report(Stage::Extracting, 0, 0)?;
    let shape = generate::finish_sample(stats, &decoded, &opts.extract)?;
    // the work is finished: a cancel that arrives now does not throw it away
    let _ = report(Stage::Done, 0, 1);
    Ok(shape)
}

/// `f` under `no_grad`; the guard is thread-local state and must not live across an await.
fn guarded<T>(f: impl FnOnce() -> T) -> T {
    let _g = no_grad();
    f()
}
