//! Helpers shared by every kernel test: the shared test [`gpu`], the one tolerance check
//! [`assert_close`], the finite-difference [`grad_check`], and seeded random data.
//!
//! Threading: the test harness runs the tests of one binary on several threads. [`Gpu`] is
//! `Send + Sync` (an `Arc` over mutex-guarded state), so all of them share one device
//! created on first use; recording is serialized by the GPU's internal lock. Tests that
//! assert on global pool counters must therefore live alone in their own test binary.
use std::sync::OnceLock;

use crate::geometry::rng::Rng;
use crate::gpu::Gpu;
use crate::tensor::{no_grad, Tensor};
use crate::Result;

/// The test binary's shared GPU (QEMESH_ADAPTER / WGPU_BACKEND apply). Panics with the
/// runtime's message (which names the driver to install) when there is no adapter: CI
/// always has lavapipe, so a missing adapter is a failure, never a skip.
pub fn gpu() -> &'static Gpu {
    static GPU: OnceLock<std::result::Result<Gpu, String>> = OnceLock::new();
    match GPU.get_or_init(|| Gpu::new().map_err(|e| e.to_string())) {
        Ok(g) => g,
        Err(e) => panic!("{e}"),
    }
}

/// Assert `|got - want| <= atol + rtol * |want|` elementwise; on failure report the worst
/// element (index, values, excess) and how many failed. NaN never passes.
#[track_caller]
pub fn assert_close(got: &[f32], want: &[f32], rtol: f32, atol: f32, what: &str) {
    assert_eq!(
        got.len(),
        want.len(),
        "{what}: got {} values, want {}",
        got.len(),
        want.len()
    );
    let mut worst: Option<(usize, f32)> = None;
    let mut failures = 0;
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let excess = (g - w).abs() - (atol + rtol * w.abs());
        // NaN in either value makes `excess` NaN, which must fail too.
        if excess > 0.0 || excess.is_nan() {
            failures += 1;
            let e = if excess.is_nan() {
                f32::INFINITY
            } else {
                excess
            };
            if worst.is_none_or(|(_, we)| e > we) {
                worst = Some((i, e));
            }
        }
    }
    if let Some((i, e)) = worst {
        panic!(
            "{what}: {failures} of {} elements differ; worst at index {i}: got {} want {} (excess {e:e} over atol {atol:e} + rtol {rtol:e})",
            got.len(),
            got[i],
            want[i]
        );
    }
}

/// `n` uniform values in `[lo, hi)` from `seed` (same seed, same values).
pub fn random_vec(seed: u64, n: usize, lo: f32, hi: f32) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    (0..n)
        .map(|_| rng.range(lo as f64, hi as f64) as f32)
        .collect()
}

/// Upload seeded uniform values in `[lo, hi)` as a tensor of `shape`.
pub fn random_tensor(seed: u64, shape: &[usize], lo: f32, hi: f32) -> Tensor {
    let n = shape.iter().product();
    Tensor::from_slice(gpu(), shape, &random_vec(seed, n, lo, hi)).expect("upload test data")
}

/// Step and tolerances of [`grad_check`]. The defaults suit f32 kernels with O(1) inputs.
#[derive(Clone, Copy, Debug)]
pub struct GradCheck {
    /// Central-difference step.
    pub eps: f32,
    pub rtol: f32,
    pub atol: f32,
    /// Seed of the random projection of the output to a scalar.
    pub seed: u64,
}

impl Default for GradCheck {
    fn default() -> Self {
        GradCheck {
            eps: 1e-2,
            rtol: 2e-2,
            atol: 2e-3,
            seed: 0x5eed,
        }
    }
}

/// Finite-difference check of a network's parameter gradients: for each named parameter
/// of `store`, the entry with the largest autograd gradient among its first 64 (which must
/// exceed `min_grad`, or the check would compare noise) is moved by ±`eps` and
/// `(loss(+) - loss(-)) / 2 eps` (from `loss`, run under no-grad) is compared with the
/// gradient in `grads` to `rtol · |g| + atol`. Returns one line per mismatch (empty: all
/// agree); panics on a missing parameter or gradient, as a test should.
pub fn check_parameter_gradients(
    store: &crate::nn::store::VarStore,
    grads: &crate::tensor::Grads,
    names: &[&str],
    (eps, min_grad): (f32, f32),
    (rtol, atol): (f64, f64),
    mut loss: impl FnMut() -> f64,
) -> Vec<String> {
    let mut failures = Vec::new();
    for name in names {
        let var = store
            .get(name)
            .unwrap_or_else(|| panic!("no parameter {name}"));
        let p = var.parameter();
        let g = grads
            .get(&p.tensor())
            .unwrap_or_else(|| panic!("{name}: no gradient"))
            .to_vec()
            .unwrap();
        let (i, &gi) = g
            .iter()
            .take(64)
            .enumerate()
            .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
            .unwrap();
        assert!(
            gi.abs() > min_grad,
            "{name}: gradient {gi} too small to check"
        );
        let mut w = p.tensor().to_vec().unwrap();
        let w0 = w[i];
        let mut at = |v: f32| {
            w[i] = v;
            p.load(&w).unwrap();
            let _g = no_grad();
            loss()
        };
        let numeric = (at(w0 + eps) - at(w0 - eps)) / (2.0 * eps as f64);
        at(w0);
        if (numeric - gi as f64).abs() > rtol * gi.abs() as f64 + atol {
            failures.push(format!(
                "{name}[{i}]: autograd {gi:e}, finite differences {numeric:e}"
            ));
        }
    }
    failures
}

/// Compare autograd gradients of `f` against central finite differences.
///
/// `inputs` are `(shape, values)`; `f` builds the op's output from GPU tensors (any shape).
/// The output is projected to a scalar `L = Σ w ⊙ f(x)` with seeded random weights `w`, so
/// every output element matters; `dL/dx` from `backward()` is checked, for each input
/// element, against `(L(x + eps) - L(x - eps)) / 2 eps`, with `L` summed on the CPU in f64.
/// Keep inputs small (tens of elements): it runs two forwards per element.
#[track_caller]
pub fn grad_check(
    inputs: &[(&[usize], &[f32])],
    opts: GradCheck,
    what: &str,
    f: impl Fn(&[Tensor]) -> Result<Tensor>,
) {
    let gpu = gpu();
    let leaves: Vec<Tensor> = inputs
        .iter()
        .map(|(s, v)| {
            Tensor::from_slice(gpu, s, v)
                .expect("upload")
                .requires_grad_leaf()
        })
        .collect();
    let out = f(&leaves).unwrap_or_else(|e| panic!("{what}: forward failed: {e}"));
    let w = random_vec(opts.seed, out.numel(), -1.0, 1.0);
    let w_t = Tensor::from_slice(gpu, out.shape(), &w).expect("upload weights");
    let loss =
        crate::ops::elementwise::mul(&out, &w_t).and_then(|p| crate::ops::reduce::sum_all(&p));
    let grads = loss
        .and_then(|l| l.backward())
        .unwrap_or_else(|e| panic!("{what}: backward failed: {e}"));
    let projected = |vals: &[Vec<f32>]| -> f64 {
        let _g = no_grad();
        let ts: Vec<Tensor> = inputs
            .iter()
            .zip(vals)
            .map(|((s, _), v)| Tensor::from_slice(gpu, s, v).expect("upload"))
            .collect();
        let y = f(&ts)
            .and_then(|y| y.to_vec())
            .unwrap_or_else(|e| panic!("{what}: forward failed: {e}"));
        y.iter().zip(&w).map(|(&a, &b)| a as f64 * b as f64).sum()
    };
    for (k, ((shape, vals), leaf)) in inputs.iter().zip(&leaves).enumerate() {
        let auto = match grads.get(leaf) {
            Some(g) => g.to_vec().expect("download grad"),
            None => vec![0.0; vals.len()],
        };
        let mut current: Vec<Vec<f32>> = inputs.iter().map(|(_, v)| v.to_vec()).collect();
        let mut numeric = Vec::with_capacity(vals.len());
        for i in 0..vals.len() {
            let x0 = vals[i];
            current[k][i] = x0 + opts.eps;
            let up = projected(&current);
            current[k][i] = x0 - opts.eps;
            let down = projected(&current);
            current[k][i] = x0;
            numeric.push(((up - down) / (2.0 * opts.eps as f64)) as f32);
        }
        assert_close(
            &auto,
            &numeric,
            opts.rtol,
            opts.atol,
            &format!("{what}: d/d input {k} {shape:?} (autograd vs finite differences)"),
        );
    }
}

/// A fresh, empty temporary folder for one test (`qemesh-<tag>-<pid>`), removed first if a
/// previous run left it behind.
pub fn temp_dir(tag: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("qemesh-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("creating a temporary test folder");
    dir
}

/// Write procedural shapes `<prefix><seed>.obj` of one category into `dir` (created if
/// needed): the shared fixture of the tests that need folders of meshes.
pub fn write_synth_meshes(
    dir: &std::path::Path,
    category: crate::data::synth::Category,
    prefix: &str,
    seeds: std::ops::Range<u64>,
) {
    std::fs::create_dir_all(dir).expect("creating a test mesh folder");
    for seed in seeds {
        let mesh = crate::data::synth::generate(category, seed);
        crate::geometry::io::save_mesh(&dir.join(format!("{prefix}{seed}.obj")), &mesh)
            .expect("writing a test mesh");
    }
}

/// A small prepared dataset of procedural shapes for the model tests (K = 2): `shapes` are
/// `(category, count)`, written as `<category>_<seed>.obj` with seeds `0..count`; `train`
/// and `test` are the split lists (shape ids). Returns the dataset folder (`qemesh-<tag>-*`).
pub fn prepare_synth_dataset(
    tag: &str,
    shapes: &[(crate::data::synth::Category, u64)],
    train: &[&str],
    test: &[&str],
    resolution: usize,
    samples: usize,
    occupancy_points: usize,
) -> std::path::PathBuf {
    use crate::data::prepare::{run, PrepareOptions, RunOptions};
    let input = temp_dir(&format!("{tag}-shapes"));
    for &(category, count) in shapes {
        write_synth_meshes(&input, category, &format!("{category}_"), 0..count);
    }
    let lists = temp_dir(&format!("{tag}-lists"));
    std::fs::write(lists.join("train.txt"), train.join("\n")).expect("writing train.txt");
    std::fs::write(lists.join("test.txt"), test.join("\n")).expect("writing test.txt");
    let out = temp_dir(&format!("{tag}-ds{resolution}"));
    let summary = run(&RunOptions {
        input,
        out: out.clone(),
        category: None,
        shard: (0, 1),
        jobs: 2,
        prepare: PrepareOptions {
            resolution,
            samples: Some(samples),
            targets: crate::data::targets::TargetOptions {
                k: 2,
                occupancy_points,
                ..Default::default()
            },
            ..Default::default()
        },
        split_lists: Some(lists),
        progress: false,
    })
    .expect("preparing the test dataset");
    let total: u64 = shapes.iter().map(|s| s.1).sum();
    assert_eq!(
        summary.prepared as u64, total,
        "test dataset: {:?}",
        summary.failures
    );
    out
}

/// The micro VAE of the model tests and [`micro_bundle`] (16³ cells, K = 2, a 4 × 4³ latent).
pub const MICRO_VAE_CONFIG: &str = r#"{
  "name": "micro", "grid_n": 16, "k": 2, "latent_channels": 4, "latent_n": 4,
  "encoder": { "stem": 4, "levels": [[8, 1], [8, 1]] },
  "decoder": { "shared_trunk": true, "channels": [8, 8, 4], "res_blocks": [1, 1, 0] },
  "occupancy": { "hidden": 32, "layers": 2, "slope": 0.02 },
  "loss": { "point_plane": 100.0, "chamfer": 100.0, "normal": 0.1, "quadric": 0.1, "occupancy": 1.0, "kl": 1e-6 },
  "train": { "batch": 2, "lr": 3e-3, "min_lr": 3e-4, "weight_decay": 0.0, "warmup_steps": 5,
    "max_steps": 6, "clip": 1.0, "surface_samples": 1500, "occupancy_points": 400,
    "checkpoint_every": 3, "keep_checkpoints": 2, "validate_shapes": 2 }
}"#;

/// The micro U-Net of the model tests (tests/model_diffusion.rs sets its own training
/// steps), trained for four steps by [`micro_bundle`].
pub const MICRO_UNET_CONFIG: &str = r#"{
  "name": "unet_micro", "base_channels": 8, "channel_mult": [1, 2], "res_blocks": 1,
  "attention_max_side": 4, "heads": 4, "dropout": 0.1, "time_embed_mult": 2,
  "diffusion": { "timesteps": 1000, "beta_start": 1e-4, "beta_end": 2e-2 },
  "train": { "batch": 2, "lr": 2e-3, "weight_decay": 0.0, "warmup_steps": 2, "max_steps": 4,
    "clip": 1.0, "ema_decay": 0.5, "checkpoint_every": 4, "keep_checkpoints": 1,
    "sample_every": 0, "sample_count": 2, "sample_steps": 10 }
}"#;

/// A tiny generation bundle, `qemesh-<tag>-*/micro_bundle.safetensors`, for the tests of
/// sampling and embedding: the untrained micro VAE (seed 3) and the micro U-Net trained
/// four steps (the label embedding gets gradients from the second step on, once the
/// zero-initialised output layer has moved) on a cache of seeded random latents,
/// conditional on `labels` (the rows cycle through them; empty: unconditional). Made by
/// the real `write_bundle` path in a few seconds, with no dataset to prepare. Its meshes
/// are blobs, but every one goes through the decoders, the extraction and the exact check.
pub fn micro_bundle(tag: &str, labels: &[&str]) -> std::path::PathBuf {
    use crate::model::config::UnetConfig;
    use crate::model::latents::{LatentCache, LatentStats};
    use crate::model::{Vae, VaeConfig};
    use crate::train::diffusion::{train_diffusion, LatentSource, TrainDiffusionOptions};
    let dir = temp_dir(tag);
    let g = gpu();
    let vae_path = dir.join("vae.safetensors");
    let vae = Vae::new(
        g,
        &VaeConfig::from_json(MICRO_VAE_CONFIG).expect("micro VAE"),
        3,
    )
    .expect("the micro VAE");
    crate::train::vae::save_weights(&vae, &vae_path, 0).expect("writing the micro VAE");
    let (c, n, rows) = (4usize, 4usize, 6usize);
    let data = random_vec(17, rows * c * n * n * n, -1.0, 1.0);
    let mut cache = LatentCache {
        path: Default::default(),
        channels: c,
        side: n,
        stats: LatentStats::of(&data, rows, c).expect("latent statistics"),
        data,
        shape_ids: (0..rows).map(|i| format!("shape_{i}")).collect(),
        categories: (0..rows)
            .map(|i| (!labels.is_empty()).then(|| labels[i % labels.len()].to_string()))
            .collect(),
        vae_hash: crate::model::latents::file_hash(&vae_path).expect("hashing the VAE"),
    };
    cache
        .save(&dir.join("latents"))
        .expect("writing the latents");
    let run = dir.join("run");
    train_diffusion(
        g,
        &TrainDiffusionOptions {
            latents: LatentSource::Cache(dir.join("latents")),
            vae: None,
            config: UnetConfig::from_json(MICRO_UNET_CONFIG).expect("micro U-Net"),
            out: run.clone(),
            resume: false,
            seed: 4,
            conditional: !labels.is_empty(),
            progress: false,
            stop_at: None,
        },
    )
    .expect("training the micro U-Net");
    let out = dir.join("micro_bundle.safetensors");
    crate::model::bundle::write_bundle(g, &vae_path, &run.join("diffusion.safetensors"), &out)
        .expect("writing the micro bundle");
    out
}

/// Every trainable parameter's gradient in `grads` as (name, values), in the store's
/// order (empty for one without a gradient): for comparing two runs of a model.
pub fn gradients_by_name(
    store: &crate::nn::store::VarStore,
    grads: &crate::tensor::Grads,
) -> Vec<(String, Vec<f32>)> {
    store
        .trainable()
        .iter()
        .map(|v| {
            let g = grads.get(&v.tensor()).map(|t| t.to_vec().unwrap());
            (v.name().to_string(), g.unwrap_or_default())
        })
        .collect()
}

/// Two [`gradients_by_name`] lists agree parameter by parameter within `rtol`, and within
/// `rtol` times each parameter's largest gradient absolutely (summation orders differ
/// between kernel variants, so small entries are compared against their tensor's scale).
pub fn assert_same_gradients(got: &[(String, Vec<f32>)], want: &[(String, Vec<f32>)], rtol: f32) {
    assert_eq!(got.len(), want.len(), "parameter count");
    for ((name, g), (want_name, w)) in got.iter().zip(want) {
        assert_eq!(name, want_name);
        assert_eq!(g.len(), w.len(), "{name}");
        let scale = w.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
        assert_close(g, w, rtol, rtol * scale, name);
    }
}
