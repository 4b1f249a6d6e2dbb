//! The VAE at CI scale: gradients of every network against finite differences, save →
//! load, exact resume, the error paths, and an overfitting run whose reconstructions are
//! valid solids. A micro config (16³ cells, 4 × 4³ latent) keeps each test to seconds.
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use qemesh::data::batch::{BatchOptions, LoaderPosition, SplitData};
use qemesh::data::synth::Category;
use qemesh::model::bridge;
use qemesh::model::losses::{vae_loss, VaeBatch};
use qemesh::model::{Vae, VaeConfig};
use qemesh::nn::Ctx;
use qemesh::tensor::no_grad;
use qemesh::testing::{gpu, prepare_synth_dataset, temp_dir};
use qemesh::train::vae::{load_vae, save_weights, train_vae, TrainVaeOptions};

const MICRO: &str = qemesh::testing::MICRO_VAE_CONFIG;

fn micro() -> VaeConfig {
    VaeConfig::from_json(MICRO).unwrap()
}

/// Four chairs and a table at 16³ with K = 2: three in train, two in test; made once.
fn dataset() -> &'static PathBuf {
    static DATA: OnceLock<PathBuf> = OnceLock::new();
    DATA.get_or_init(|| {
        prepare_synth_dataset(
            "model-vae",
            &[(Category::Chair, 4), (Category::Table, 1)],
            &["chair_0", "chair_1", "chair_2"],
            &["chair_3", "table_0"],
            16,
            4000,
            800,
        )
    })
}

fn train_split() -> Arc<SplitData> {
    Arc::new(SplitData::open(dataset(), "train").unwrap())
}

fn batch_opts(cfg: &VaeConfig) -> BatchOptions {
    BatchOptions {
        batch: cfg.train.batch,
        surface_samples: cfg.train.surface_samples,
        occupancy_points: cfg.train.occupancy_points,
        seed: 3,
        shuffle: false,
        drop_last: true,
        occupancy_at_centres: cfg.train.occupancy_at_centres,
    }
}

fn options(out: &Path, cfg: VaeConfig) -> TrainVaeOptions {
    TrainVaeOptions {
        data: dataset().clone(),
        config: cfg,
        out: out.to_path_buf(),
        resume: false,
        seed: 5,
        val_every: Some(1000),
        progress: false,
        prefetch: 0,
        stop_at: None,
        init: None,
        freeze: Vec::new(),
    }
}

/// Central differences of the total loss at the entry of `name` with the largest gradient
/// (among its first 64), against autograd; the failures as messages.
fn check_parameters(cfg: &VaeConfig, names: &[&str]) -> Vec<String> {
    let vae = Vae::new(gpu(), cfg, 11).unwrap();
    let data = train_split();
    let host = data
        .collate(&batch_opts(cfg), LoaderPosition::default())
        .unwrap();
    let batch = VaeBatch::upload(gpu(), &host, cfg).unwrap();
    let ctx = Ctx::train(7, 0);
    let loss_at = || vae_loss(&vae, &batch, &ctx).unwrap().total.item().unwrap() as f64;
    let loss = vae_loss(&vae, &batch, &ctx).unwrap();
    let grads = loss.total.backward().unwrap();
    qemesh::testing::check_parameter_gradients(
        &vae.store,
        &grads,
        names,
        (2e-3, 1e-5),
        (0.05, 1e-4),
        loss_at,
    )
}

#[test]
fn gradients_of_every_network_match_finite_differences() {
    // The point-to-plane, normal and quadric terms jump where a sample's nearest point
    // changes (the assigned point's normal and quadric switch), and a perturbation of a
    // weight that moves the points moves every cell's points, so central differences of
    // the full loss cross such jumps. The Chamfer term (a min of distances), the BCE and
    // the KL are continuous: check the encoder, the trunk, the point head and D_occ
    // through those. The normal and quadric heads do not move the points, so they are
    // checked on the full loss. (tests/ops_qem_loss.rs checks the QEM kernel's own
    // gradients away from assignment changes.)
    let mut smooth = micro();
    smooth.loss.point_plane = 0.0;
    smooth.loss.normal = 0.0;
    smooth.loss.quadric = 0.0;
    smooth.loss.kl = 0.5;
    let mut failures = check_parameters(
        &smooth,
        &[
            "encoder.stem.weight",
            "encoder.levels.0.down.conv.weight",
            "encoder.levels.1.res.0.conv2.weight",
            "encoder.conv_out.weight",
            "decoder.trunk.conv_in.weight",
            "decoder.trunk.stages.1.up.conv.bias",
            "decoder.head_points.conv2.weight",
            "occupancy.layers.0.weight",
            "occupancy.layers.2.bias",
        ],
    );
    failures.extend(check_parameters(
        &micro(),
        &[
            "decoder.head_normals.conv1.weight",
            "decoder.head_normals.conv2.bias",
            "decoder.head_quadrics.conv1.bias",
            "decoder.head_quadrics.conv2.weight",
        ],
    ));
    assert!(failures.is_empty(), "{}", failures.join("; "));
}

/// The GPU code path on lavapipe: a second device forced onto the workgroup-tiled conv3d
/// and matmul kernels (what discrete GPUs run) gives the register kernels' loss terms and
/// every parameter gradient of a training step.
#[test]
fn tiled_gpu_kernels_give_the_same_training_step() {
    use qemesh::gpu::{Gpu, KernelVariants};
    let cfg = micro();
    let tiled = Gpu::new().unwrap();
    tiled.set_kernel_variants(KernelVariants::Tiled);
    assert!(tiled.tiled_kernels() && !gpu().tiled_kernels());
    let data = train_split();
    let host = data
        .collate(&batch_opts(&cfg), LoaderPosition::default())
        .unwrap();
    let step = |g: &Gpu| {
        let vae = Vae::new(g, &cfg, 31).unwrap();
        let batch = VaeBatch::upload(g, &host, &cfg).unwrap();
        let loss = vae_loss(&vae, &batch, &Ctx::train(7, 0)).unwrap();
        let terms = loss.terms.to_vec().unwrap();
        let grads = loss.total.backward().unwrap();
        let per_var = qemesh::testing::gradients_by_name(&vae.store, &grads);
        (terms, per_var)
    };
    let (want_terms, want_grads) = step(gpu());
    let (terms, grads) = step(&tiled);
    qemesh::testing::assert_close(&terms, &want_terms, 1e-3, 1e-5, "loss terms");
    qemesh::testing::assert_same_gradients(&grads, &want_grads, 2e-3);
}

#[test]
fn save_then_load_gives_the_same_outputs() {
    let cfg = micro();
    let vae = Vae::new(gpu(), &cfg, 21).unwrap();
    let dir = temp_dir("model-vae-save");
    let path = dir.join("vae.safetensors");
    save_weights(&vae, &path, 0).unwrap();
    let loaded = load_vae(gpu(), &path).unwrap();
    assert_eq!(loaded.config, cfg);
    let data = train_split();
    let host = data
        .collate(&batch_opts(&cfg), LoaderPosition::default())
        .unwrap();
    let batch = VaeBatch::upload(gpu(), &host, &cfg).unwrap();
    let _g = no_grad();
    let a = vae_loss(&vae, &batch, &Ctx::eval()).unwrap();
    let b = vae_loss(&loaded, &batch, &Ctx::eval()).unwrap();
    assert_eq!(a.terms.to_vec().unwrap(), b.terms.to_vec().unwrap());
    let da = bridge::decode(&vae, &a.mu).unwrap();
    let db = bridge::decode(&loaded, &b.mu).unwrap();
    assert_eq!(da[0].cell_logits, db[0].cell_logits);
    assert_eq!(da[1].ponq, db[1].ponq);
    // a different seed gives different weights: the comparison above can fail
    let other = Vae::new(gpu(), &cfg, 22).unwrap();
    let c = vae_loss(&other, &batch, &Ctx::eval()).unwrap();
    assert_ne!(a.terms.to_vec().unwrap(), c.terms.to_vec().unwrap());
}

#[test]
fn resume_reproduces_the_uninterrupted_loss_sequence() {
    let cfg = micro();
    let straight = temp_dir("model-vae-straight");
    let s = train_vae(gpu(), &options(&straight, cfg.clone())).unwrap();
    assert_eq!(s.losses.len(), 6);
    let split = temp_dir("model-vae-split");
    let mut o = options(&split, cfg.clone());
    o.stop_at = Some(4);
    let first = train_vae(gpu(), &o).unwrap();
    assert_eq!(first.steps, 4);
    o.stop_at = None;
    o.resume = true;
    let second = train_vae(gpu(), &o).unwrap();
    assert_eq!(second.first_step, 4);
    let joined: Vec<f32> = first.losses.iter().chain(&second.losses).copied().collect();
    // Equal to float-atomic noise: D_occ's gradient wrt the latent grid is an atomicAdd
    // scatter whose summation order lavapipe's threads may change from run to run (a clean
    // CI run saw step 2 differ by 3e-7 between two uninterrupted legs). A resume that lost
    // the optimizer state or the data position is off by orders of magnitude more.
    assert_eq!(joined.len(), s.losses.len());
    for (i, (a, b)) in joined.iter().zip(&s.losses).enumerate() {
        assert!(
            (a - b).abs() <= 2e-5 * b.abs(),
            "resumed run diverged from the uninterrupted one at step {}: {joined:?} vs {:?}",
            i + 1,
            s.losses
        );
    }
    // the log has each step once
    let log = std::fs::read_to_string(split.join("log.csv")).unwrap();
    assert_eq!(log.lines().count(), 7, "{log}");
    // a run folder with a run in it is not silently overwritten
    let e = train_vae(gpu(), &options(&split, cfg))
        .unwrap_err()
        .to_string();
    assert!(e.contains("--resume"), "{e}");
}

/// Tensor values of a safetensors file by name.
fn tensors_of(path: &Path) -> std::collections::BTreeMap<String, Vec<f32>> {
    let ck = qemesh::nn::Checkpoint::read(path).unwrap();
    ck.tensors.into_iter().map(|(n, t)| (n, t.data)).collect()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn the_weight_average_resumes_exactly_and_is_what_the_weights_file_holds() {
    let plain = micro();
    let mut cfg = micro();
    cfg.train.ema_decay = 0.5;
    // Averaging does not change training: the live weights follow the same losses.
    let straight = temp_dir("model-vae-ema-straight");
    let s = train_vae(gpu(), &options(&straight, cfg.clone())).unwrap();
    let p = train_vae(
        gpu(),
        &options(&temp_dir("model-vae-ema-plain"), plain.clone()),
    )
    .unwrap();
    for (a, b) in s.losses.iter().zip(&p.losses) {
        assert!(
            (a - b).abs() <= 2e-5 * b.abs(),
            "{:?} vs {:?}",
            s.losses,
            p.losses
        );
    }
    // The weights file holds the average, not the live weights of the last checkpoint.
    let avg = tensors_of(&straight.join("vae.safetensors"));
    let last = tensors_of(&straight.join("checkpoints/last.safetensors"));
    let mut moved = 0.0f32;
    for (name, v) in &avg {
        moved = moved.max(max_abs_diff(v, &last[name]));
        assert!(
            last.contains_key(&format!("ema.{name}")),
            "no shadow of {name}"
        );
        assert_eq!(
            v,
            &last[&format!("ema.{name}")],
            "{name}: file and shadow differ"
        );
    }
    assert!(
        moved > 1e-4,
        "the average equals the live weights ({moved})"
    );
    // load_vae on the training checkpoint gives the averaged network
    let from_ck = load_vae(gpu(), &straight.join("checkpoints/last.safetensors")).unwrap();
    for (name, t) in from_ck.store.named_tensors() {
        assert_eq!(t.to_vec().unwrap(), avg[&name], "{name}");
    }
    // Stopped and resumed, the average continues where it was.
    let split = temp_dir("model-vae-ema-split");
    let mut o = options(&split, cfg.clone());
    o.stop_at = Some(4);
    train_vae(gpu(), &o).unwrap();
    o.stop_at = None;
    o.resume = true;
    train_vae(gpu(), &o).unwrap();
    let resumed = tensors_of(&split.join("vae.safetensors"));
    for (name, v) in &avg {
        let d = max_abs_diff(v, &resumed[name]);
        assert!(d <= 1e-4, "{name}: the resumed average is {d} off");
    }
    // The average starts from the weights the run starts from: those of --init, and those
    // of the checkpoint when a run without an average turns one on at --resume. Weights of
    // another seed are far from this seed's initialisation, so starting from the latter
    // (the shadows made before the weights were loaded) would show.
    let other = temp_dir("model-vae-ema-other");
    let init = other.join("init.safetensors");
    save_weights(&Vae::new(gpu(), &plain, 99).unwrap(), &init, 0).unwrap();
    let fresh = tensors_of(&init);
    let seed5 = temp_dir("model-vae-ema-seed5").join("w.safetensors");
    save_weights(&Vae::new(gpu(), &plain, 5).unwrap(), &seed5, 0).unwrap();
    let seed5 = tensors_of(&seed5);
    let far = fresh
        .iter()
        .map(|(n, v)| max_abs_diff(v, &seed5[n]))
        .fold(0.0, f32::max);
    assert!(far > 0.2, "two seeds' initialisations are only {far} apart");
    let near = |dir: &Path| {
        let avg = tensors_of(&dir.join("vae.safetensors"));
        let live = tensors_of(&dir.join("checkpoints/last.safetensors"));
        avg.iter()
            .map(|(n, v)| max_abs_diff(v, &live[n]))
            .fold(0.0, f32::max)
    };
    let mut o = options(&temp_dir("model-vae-ema-init"), cfg.clone());
    o.init = Some(init.clone());
    train_vae(gpu(), &o).unwrap();
    let d = near(&o.out);
    assert!(
        d < 0.1 * far,
        "after --init the average is {d} from the weights"
    );
    let late = temp_dir("model-vae-ema-late");
    let mut o = options(&late, plain);
    o.init = Some(init);
    o.stop_at = Some(4);
    train_vae(gpu(), &o).unwrap();
    let mut o = options(&late, cfg);
    o.resume = true;
    train_vae(gpu(), &o).unwrap();
    let ck = qemesh::nn::Checkpoint::read(late.join("checkpoints/last.safetensors")).unwrap();
    assert_eq!(ck.metadata["ema_updates"], "2");
    let d = near(&late);
    assert!(
        d < 0.1 * far,
        "an average begun at --resume is {d} from the weights"
    );
}

#[test]
fn frozen_parameters_stay_as_they_started_and_a_resume_must_freeze_the_same() {
    let mut cfg = micro();
    cfg.train.ema_decay = 0.5;
    let start = temp_dir("model-vae-freeze-init").join("w.safetensors");
    save_weights(&Vae::new(gpu(), &cfg, 5).unwrap(), &start, 0).unwrap();
    let start = tensors_of(&start);
    let dir = temp_dir("model-vae-freeze");
    let mut o = options(&dir, cfg.clone());
    o.freeze = vec!["encoder".into()];
    o.stop_at = Some(4);
    train_vae(gpu(), &o).unwrap();
    // the averaged weights file too: its frozen part is the network's, not a fresh one's
    for file in ["vae.safetensors", "checkpoints/last.safetensors"] {
        let after = tensors_of(&dir.join(file));
        let (mut same, mut moved) = (0, 0);
        for (name, v) in &start {
            if name.starts_with("encoder.") {
                assert_eq!(v, &after[name], "{file}: frozen {name} changed");
                same += 1;
            } else if max_abs_diff(v, &after[name]) > 0.0 {
                moved += 1;
            }
        }
        assert!(
            same > 0 && moved > 0,
            "{file}: {same} frozen, {moved} trained"
        );
    }
    // resuming with another set of frozen parameters is refused, naming both
    let mut r = options(&dir, cfg.clone());
    r.resume = true;
    let e = train_vae(gpu(), &r).unwrap_err().to_string();
    assert!(
        e.contains("--freeze encoder") && e.contains("nothing frozen"),
        "{e}"
    );
    r.freeze = vec!["encoder".into()];
    assert_eq!(train_vae(gpu(), &r).unwrap().steps, 6);
    // a prefix that names no parameter
    let mut b = options(&temp_dir("model-vae-freeze-bad"), cfg);
    b.freeze = vec!["encodr".into()];
    let e = train_vae(gpu(), &b).unwrap_err().to_string();
    assert!(
        e.contains("--freeze encodr") && e.contains("encoder"),
        "{e}"
    );
}

#[test]
fn truncated_checkpoint_and_mismatched_config_give_named_errors() {
    let cfg = micro();
    let dir = temp_dir("model-vae-errors");
    let mut o = options(&dir, cfg.clone());
    o.stop_at = Some(1);
    train_vae(gpu(), &o).unwrap();
    let last = dir.join("checkpoints").join("last.safetensors");
    let bytes = std::fs::read(&last).unwrap();
    // another architecture: wider occupancy decoder
    let mut wide = cfg.clone();
    wide.occupancy.hidden = 48;
    let mut ow = options(&dir, wide);
    ow.resume = true;
    let e = train_vae(gpu(), &ow).unwrap_err().to_string();
    assert!(
        e.contains("last.safetensors") && e.contains("differs"),
        "{e}"
    );
    // a config at another resolution than the data
    let mut big = cfg.clone();
    big.grid_n = 32;
    big.latent_n = 8;
    let e = train_vae(gpu(), &options(&temp_dir("model-vae-res"), big))
        .unwrap_err()
        .to_string();
    assert!(e.contains("16³") && e.contains("32³"), "{e}");
    // truncated
    std::fs::write(&last, &bytes[..bytes.len() / 2]).unwrap();
    let mut o = options(&dir, cfg);
    o.resume = true;
    let e = train_vae(gpu(), &o).unwrap_err().to_string();
    assert!(e.contains("last.safetensors"), "{e}");
    let e = load_vae(gpu(), &last).unwrap_err().to_string();
    assert!(e.contains("last.safetensors"), "{e}");
}

#[test]
fn overfitting_a_few_shapes_drops_the_loss_and_reconstructs_valid_solids() {
    let mut cfg = micro();
    cfg.train.max_steps = 250;
    cfg.train.lr = 1e-2;
    cfg.train.min_lr = 1e-3;
    cfg.train.warmup_steps = 10;
    cfg.train.checkpoint_every = 1000;
    let dir = temp_dir("model-vae-overfit");
    let mut o = options(&dir, cfg);
    o.val_every = Some(250);
    let s = train_vae(gpu(), &o).unwrap();
    let head: f32 = s.losses[..5].iter().sum::<f32>() / 5.0;
    let tail: f32 = s.losses[s.losses.len() - 5..].iter().sum::<f32>() / 5.0;
    assert!(
        tail < head / 2.0,
        "loss fell only from {head} to {tail} in 250 steps"
    );
    let v = s.last_val.expect("validated at the last step");
    assert_eq!(v.shapes, 2);
    assert!(v.occupancy_accuracy > 0.9, "{v:?}");
    assert_eq!(
        v.valid_fraction, 1.0,
        "reconstructions not all valid solids: {v:?}"
    );
    assert!(dir.join("loss.png").exists() && dir.join("val.csv").exists());

    // `reconstruct` on a real mesh nobody here made, through the CLI, with these weights
    let Some(shared) = shared_meshes() else {
        println!("skipped reconstruct: shared meshes not found (set QEMESH_SHARED_DATA)");
        return;
    };
    let out = dir.join("recon.obj");
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_qemesh"))
        .args(["reconstruct", "--weights"])
        .arg(dir.join("vae.safetensors"))
        .arg("--input")
        .arg(shared.join("table.obj"))
        .arg("--output")
        .arg(&out)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(text.contains("valid solid: yes"), "{text}");
    let check = std::process::Command::new(env!("CARGO_BIN_EXE_qemesh"))
        .arg("check")
        .arg(&out)
        .status()
        .unwrap();
    assert_eq!(
        check.code(),
        Some(0),
        "qemesh check rejects the reconstruction"
    );

    // a folder in one run: the good mesh is written under its relative path, the
    // malformed one is named and makes the run fail after the others are done
    let input = dir.join("recon-in");
    std::fs::create_dir_all(input.join("sub")).unwrap();
    std::fs::copy(shared.join("table.obj"), input.join("sub/table.obj")).unwrap();
    std::fs::write(input.join("bad.obj"), "v 0 0 0\nf 1 2 9\n").unwrap();
    let outdir = dir.join("recon-out");
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_qemesh"))
        .args(["reconstruct", "--weights"])
        .arg(dir.join("vae.safetensors"))
        .arg("--input")
        .arg(&input)
        .arg("--output")
        .arg(&outdir)
        .output()
        .unwrap();
    let (text, err) = (
        String::from_utf8_lossy(&run.stdout),
        String::from_utf8_lossy(&run.stderr),
    );
    assert!(!run.status.success(), "{text}{err}");
    assert!(
        err.contains("bad.obj") && err.contains("1 of 2 inputs failed"),
        "{err}"
    );
    assert!(text.contains("reconstructed 1 of 2 meshes"), "{text}");
    assert!(outdir.join("sub/table.obj").exists(), "{text}");
}

/// The shared real meshes: QEMESH_SHARED_DATA, else ../shared/data/meshes beside the crate.
fn shared_meshes() -> Option<PathBuf> {
    let candidates = [
        std::env::var_os("QEMESH_SHARED_DATA").map(PathBuf::from),
        Some(Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/meshes")),
    ];
    candidates.into_iter().flatten().find(|p| p.is_dir())
}

#[test]
fn diagnose_puts_each_term_against_its_ground_truth_floor() {
    use qemesh::model::config::QuadricParam;
    use qemesh::train::diagnose::{diagnose, format_report, DiagnoseOptions};
    // The square quadric parameterization and centre queries, so that both are routed.
    let mut cfg = micro();
    cfg.decoder.quadric = QuadricParam::Square;
    cfg.train.occupancy_at_centres = true;
    let vae = Vae::new(gpu(), &cfg, 5).unwrap();
    let opts = DiagnoseOptions {
        per_category: 2,
        gradient_batch: 2,
        metric_samples: 2000,
        seed: 0,
    };
    let d = diagnose(&vae, dataset(), "test", &opts).unwrap();
    // The test split holds one chair and one table: one shape of each category.
    assert_eq!(d.shapes.len(), 2);
    assert_eq!(d.all.shapes, 2);
    for s in &d.shapes {
        // An untrained network sits above the floor of every term; the floors are finite
        // and the ground truth's point-to-plane error is tiny (its points are QEM optima).
        for t in 0..4 {
            assert!(s.gt_terms[t].is_finite() && s.gt_terms[t] >= 0.0, "{s:?}");
            assert!(s.predicted_terms[t] > s.gt_terms[t], "term {t}: {s:?}");
        }
        assert!(s.gt_terms[0] < 1e-4, "{s:?}");
        assert!(s.gt_chamfer.is_finite() && s.gt_components >= 1, "{s:?}");
    }
    for h in [&d.all.predicted_offsets, &d.all.gt_offsets] {
        let total: f64 = h.iter().sum();
        assert!((total - 1.0).abs() < 1e-9, "{h:?}");
    }
    assert!(d.all.gt_angle[0] < d.all.predicted_angle[0], "{:?}", d.all);
    // Which parameters each term's gradient reaches.
    let group = |term: &str, g: &str| {
        let t = d.gradients.iter().find(|x| x.term == term).unwrap();
        t.groups.get(g).copied().unwrap_or(0.0)
    };
    assert!(group("occupancy", "encoder") > 0.0 && group("occupancy", "occupancy") > 0.0);
    assert_eq!(group("occupancy", "decoder.trunk"), 0.0);
    assert!(group("quadric", "decoder.head_quadrics") > 0.0);
    assert_eq!(group("quadric", "decoder.head_points"), 0.0);
    assert!(group("point_plane", "decoder.head_points") > 0.0);
    assert_eq!(group("normal", "occupancy"), 0.0);
    let text = format_report(&d);
    let cats: Vec<&str> = d.categories.iter().map(|c| c.category.as_str()).collect();
    assert_eq!(cats, ["chair", "table"]);
    for want in [
        "point_plane",
        "Chamfer",
        "degrees",
        "gradient L2 norm",
        "table ",
    ] {
        assert!(text.contains(want), "{want} missing from:\n{text}");
    }
    // A VAE of another resolution is refused, naming both.
    let mut other = micro();
    other.grid_n = 32;
    other.latent_n = 8;
    let vae = Vae::new(gpu(), &other, 5).unwrap();
    let e = diagnose(&vae, dataset(), "test", &opts)
        .unwrap_err()
        .to_string();
    assert!(e.contains("16³") && e.contains("32³"), "{e}");
}
