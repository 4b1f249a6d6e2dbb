//! Shape completion and region editing at the micro config: the masked sampler keeps the
//! known latent cells exactly, with DDIM, DDPM and resampling; completions are the same
//! for the same seed whatever the batch; the bundle holds the encoder (and an old bundle
//! gets it back with `bundle --from`); `complete` / `edit` write checked meshes in the
//! input's frame; and every input that makes no sense is a clear error with nothing written.
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use clap::Parser;
use glam::DVec3;
use qemesh::cli::{Cli, Command};
use qemesh::data::synth::{generate, Category};
use qemesh::geometry::cut::clip_by_plane;
use qemesh::geometry::Mesh;
use qemesh::model::bundle::Bundle;
use qemesh::model::completion::{complete, encode_mesh, CompletionOptions, Frame, Keep};
use qemesh::model::diffusion::{sample_noise, Sampler, Spacing};
use qemesh::model::inpaint::{sample_inpaint, FrameBox, Inpaint, LatentMask, Resample};
use qemesh::nn::Checkpoint;
use qemesh::testing::{gpu, micro_bundle, temp_dir};

/// A conditional micro bundle (with the encoder) and the VAE file beside it, made once.
fn bundle_path() -> &'static PathBuf {
    static B: OnceLock<PathBuf> = OnceLock::new();
    B.get_or_init(|| micro_bundle("completion", &["chair", "table"]))
}

fn ddim(steps: usize) -> Sampler {
    Sampler::Ddim {
        steps,
        eta: 0.0,
        spacing: Spacing::Leading,
    }
}

/// The micro grid's 4³ latent, lower half (y < 0) kept.
fn lower_half(n: usize) -> LatentMask {
    LatentMask::from_cells(n, |_, hi| hi[1] <= 0.0)
}

/// The values of `x` (`[B, c, n³]` flat) in the cells `mask` keeps.
fn kept_values(x: &[f32], mask: &LatentMask) -> Vec<f32> {
    let plane = mask.flags().len();
    (0..x.len())
        .filter(|i| mask.flags()[i % plane])
        .map(|i| x[i])
        .collect()
}

#[test]
fn kept_cells_are_the_known_latent_at_t0_with_ddim_ddpm_and_resampling() {
    let b = Bundle::load(gpu(), bundle_path()).unwrap();
    assert!(b.has_encoder);
    let (c, n) = (b.unet.latent_channels, b.unet.latent_n);
    let shape = [2, c, n, n, n];
    let known = sample_noise(gpu(), &shape, 99, &[0, 1], 0).unwrap();
    let mask = lower_half(n);
    let want = kept_values(&known.to_vec().unwrap(), &mask);
    let labels = [0usize, 1];
    let r2 = Resample {
        resample: 2,
        jump: 2,
    };
    for (sampler, resample) in [
        (ddim(4), Resample::default()),
        (ddim(6), r2),
        (Sampler::Ddpm, Resample::default()),
    ] {
        let x_t = sample_noise(gpu(), &shape, 5, &[0, 1], 0).unwrap();
        let inpaint = Inpaint {
            known: &known,
            mask: &mask,
            resample,
        };
        let mut moves = 0;
        let x0 = sample_inpaint(
            &b.unet,
            &sampler,
            x_t,
            &inpaint,
            Some(&labels),
            None,
            None,
            5,
            &[0, 1],
            |k, _| {
                moves = k;
                Ok(())
            },
        )
        .unwrap()
        .to_vec()
        .unwrap();
        // bit for bit: the last replacement is the known latent itself
        let got = kept_values(&x0, &mask);
        assert!(
            got.iter()
                .zip(&want)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "{sampler:?} {resample:?}: a kept cell moved"
        );
        // the regenerated half is the model's, not the known latent
        let inv = LatentMask::new(n, mask.flags().iter().map(|k| !k).collect()).unwrap();
        let free = kept_values(&x0, &inv);
        let free_known = kept_values(&known.to_vec().unwrap(), &inv);
        assert!(
            free.iter().zip(&free_known).any(|(a, b)| a != b),
            "{sampler:?}"
        );
        let plan = match sampler {
            Sampler::Ddpm => 1000,
            Sampler::Ddim { steps, .. } => steps,
        };
        // resampling 2 × jump 2 over 6 steps: 6 down + 2 up + 4 repeated down
        let expected = if resample == r2 { plan + 2 + 4 } else { plan };
        assert_eq!(moves, expected, "{sampler:?}");
    }
}

/// The synth chair cut at y = 0 (top kept), in the training frame.
fn cut_chair() -> (Mesh, Mesh) {
    let mut whole = generate(Category::Chair, 3);
    qemesh::geometry::normalize::normalize_mesh(&mut whole, 0.9);
    let part = clip_by_plane(&whole, 1, 0.0, true);
    (whole, part)
}

#[test]
fn completions_decode_to_what_was_kept_and_are_deterministic_per_seed() {
    let b = Bundle::load(gpu(), bundle_path()).unwrap();
    let (_, part) = cut_chair();
    let known = encode_mesh(&b, &part).unwrap();
    let n = b.unet.latent_n;
    let mask = Keep::Side {
        axis: 1,
        above: true,
        value: 0.0,
    }
    .mask(&part, n, 0)
    .unwrap();
    assert_eq!(mask.kept(), n * n * n / 2);
    let mut opts = CompletionOptions::default();
    opts.generate.sampler = ddim(4);
    opts.generate.batch = 3;
    opts.generate.category = Some("chair".into());
    let run = |o: &CompletionOptions, ids: &[u64]| {
        complete(&b, &known, &mask, ids, o, &mut |_| Ok(())).unwrap()
    };
    let a = run(&opts, &[0, 1, 2]);
    let mut one = opts.clone();
    one.generate.batch = 1;
    let again = run(&one, &[0, 1, 2]);
    for (x, y) in a.iter().zip(&again) {
        assert_eq!(
            x.mesh, y.mesh,
            "completion {} differs with the batch",
            x.stats.id
        );
        assert_eq!(x.stats.category.as_deref(), Some("chair"));
    }
    assert!(
        a.iter().all(|s| s.mesh.is_some() && s.stats.valid),
        "{:?}",
        a.iter().map(|s| &s.stats).collect::<Vec<_>>()
    );
    let mut other = opts.clone();
    other.generate.seed = 1;
    assert_ne!(
        run(&other, &[0])[0].mesh,
        a[0].mesh,
        "another seed, the same completion"
    );
    // up to the decoder: the kept cells decode as the encoded input does (D_occ's
    // logits at the cell centres of kept latent cells, far from the seam, agree)
    let z = qemesh::model::generate::denoise_masked(
        &b,
        &opts.generate,
        Some(&[0]),
        &known,
        &mask,
        Resample::default(),
        sample_noise(gpu(), known.shape(), 0, &[0], 0).unwrap(),
        &[0],
        |_, _| Ok(()),
    )
    .unwrap();
    let got = kept_values(&z.to_vec().unwrap(), &mask);
    let want = kept_values(&known.to_vec().unwrap(), &mask);
    for (g, w) in got.iter().zip(&want) {
        assert!((g - w).abs() <= 1e-5 * (1.0 + w.abs()), "{g} vs {w}");
    }
}

fn args(cmd: &str, extra: &[&str]) -> Command {
    let mut argv = vec![
        "qemesh".to_string(),
        cmd.into(),
        "--weights".into(),
        bundle_path().display().to_string(),
        "--no-progress".into(),
        "--sheet-cell".into(),
        "48".into(),
        "--steps".into(),
        "3".into(),
    ];
    argv.extend(extra.iter().map(|s| s.to_string()));
    Cli::try_parse_from(argv).unwrap().command
}

fn run(cmd: Command) -> qemesh::Result<qemesh::cli::complete::CompletionRun> {
    use qemesh::cli::complete::{keep_of, run_with};
    match cmd {
        Command::Complete(a) => run_with(gpu(), &a.input, &a.common, keep_of(&a)?, false),
        Command::Edit(a) => run_with(
            gpu(),
            &a.input,
            &a.common,
            Keep::AllBut(FrameBox::new(&a.region)?),
            true,
        ),
        other => panic!("parsed as {other:?}"),
    }
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

#[test]
fn complete_and_edit_write_checked_meshes_in_the_inputs_frame() {
    let dir = temp_dir("completion-cli");
    let (whole, part) = cut_chair();
    // the input in its own units: ten times larger, moved
    let to_input = |m: &Mesh| {
        let mut m = m.clone();
        m.map_positions(|p| p * 10.0 + DVec3::new(100.0, 0.0, -5.0));
        m
    };
    let input = dir.join("half_chair.obj");
    qemesh::geometry::io::save_mesh(&input, &to_input(&part)).unwrap();
    let (lo, hi) = to_input(&whole).bounds().unwrap();
    let bounds: Vec<String> = [lo.x, lo.y, lo.z, hi.x, hi.y, hi.z]
        .iter()
        .map(|v| v.to_string())
        .collect();
    let out = dir.join("out");
    let mut extra = vec![
        "--input".to_string(),
        s(&input),
        "--out".into(),
        s(&out),
        "--count".into(),
        "2".into(),
        "--keep-side".into(),
        "y>0".into(),
        "--bounds".into(),
    ];
    extra.extend(bounds.clone());
    let extra: Vec<&str> = extra.iter().map(String::as_str).collect();
    let r = run(args("complete", &extra)).unwrap();
    assert_eq!(r.results.len(), 2);
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(&r.json).unwrap()).unwrap();
    assert_eq!(json["mask"]["kept_cells"], 32);
    assert!(out.join("contact_sheet.png").is_file());
    let (wlo, whi) = to_input(&whole).bounds().unwrap();
    for (row, (file, valid)) in json["results"].as_array().unwrap().iter().zip(&r.files) {
        let file = file.as_ref().expect("a surface");
        assert!(*valid && row["valid"] == true, "{row}");
        assert!(row["uhd_kept"].as_f64().unwrap().is_finite());
        // written in the input's frame, float32-exact and checked as written
        let m = qemesh::geometry::io::load_mesh(file).unwrap();
        let (mlo, mhi) = m.bounds().unwrap();
        // inside the frame's cube [-1, 1]³ mapped back: the whole shape's box centre ±
        // its longest side / 1.8 (the outputs of the untrained micro VAE fill the frame)
        let (centre, half) = ((wlo + whi) * 0.5, (whi - wlo).max_element() / 1.8);
        let tol = 1e-3 * half;
        assert!(
            mlo.cmpge(centre - half - tol).all() && mhi.cmple(centre + half + tol).all(),
            "{mlo} {mhi}"
        );
        assert!(mlo.x > 80.0, "not in the input's frame: {mlo}");
        assert!(qemesh::ponq::check::check_mesh(&m).is_valid_solid());
    }
    // edit: a whole mesh, its own frame, the upper half redone
    let whole_file = dir.join("chair.obj");
    qemesh::geometry::io::save_mesh(&whole_file, &whole).unwrap();
    let out = dir.join("edit");
    let r = run(args(
        "edit",
        &[
            "--input",
            &s(&whole_file),
            "--out",
            &s(&out),
            "--count",
            "2",
            "--region",
            "-1",
            "0",
            "-1",
            "1",
            "1",
            "1",
        ],
    ))
    .unwrap();
    assert_eq!(r.mask_kept, 32);
    assert_eq!(r.files.iter().filter(|f| f.0.is_some()).count(), 2);
}

#[test]
fn inputs_that_make_no_sense_are_errors_with_nothing_written() {
    let dir = temp_dir("completion-errors");
    let (_, part) = cut_chair();
    let input = dir.join("half.obj");
    qemesh::geometry::io::save_mesh(&input, &part).unwrap();
    let empty = dir.join("empty.obj");
    std::fs::write(&empty, "# no faces\nv 0 0 0\n").unwrap();
    let out = dir.join("never");
    let fail = |cmd: Command| -> String {
        let e = run(cmd).unwrap_err().to_string();
        assert!(!out.exists(), "{e}: something was written");
        e
    };
    let (i, o) = (s(&input), s(&out));
    let e = fail(args(
        "complete",
        &["--input", &s(&empty), "--out", &o, "--normalized"],
    ));
    assert!(e.contains("empty.obj") && e.contains("no faces"), "{e}");
    let e = fail(args(
        "complete",
        &[
            "--input",
            &i,
            "--out",
            &o,
            "--normalized",
            "--keep",
            "1.5",
            "0",
            "0",
            "2",
            "1",
            "1",
        ],
    ));
    assert!(e.contains("outside the normalised frame"), "{e}");
    let e = fail(args(
        "edit",
        &[
            "--input", &i, "--out", &o, "--region", "-3", "-3", "-3", "-2", "-2", "-2",
        ],
    ));
    assert!(e.contains("outside the normalised frame"), "{e}");
    // a box that holds no whole latent cell (cells are 0.5 wide at the micro config)
    let e = fail(args(
        "complete",
        &[
            "--input",
            &i,
            "--out",
            &o,
            "--normalized",
            "--keep",
            "0.1",
            "0.1",
            "0.1",
            "0.4",
            "0.4",
            "0.4",
        ],
    ));
    assert!(
        e.contains("half.obj") && e.contains("keeps no latent cell"),
        "{e}"
    );
    let e = fail(args(
        "complete",
        &[
            "--input",
            &i,
            "--out",
            &o,
            "--normalized",
            "--keep",
            "-1",
            "-1",
            "-1",
            "1",
            "1",
            "1",
        ],
    ));
    assert!(e.contains("nothing left to generate"), "{e}");
    let e = fail(args(
        "complete",
        &[
            "--input",
            &i,
            "--out",
            &o,
            "--normalized",
            "--keep-side",
            "y>1.5",
        ],
    ));
    assert!(e.contains("outside the normalised frame"), "{e}");
    // a bundle from before the encoder was kept: it samples, but cannot complete
    let ck = Checkpoint::read(bundle_path()).unwrap();
    let host: Vec<(&str, &[usize], &[f32])> = ck
        .tensors
        .iter()
        .filter(|(n, _)| !n.starts_with("vae.encoder."))
        .map(|(n, t)| (n.as_str(), t.shape.as_slice(), t.data.as_slice()))
        .collect();
    let old = dir.join("old_bundle.safetensors");
    std::fs::write(
        &old,
        qemesh::nn::checkpoint::to_bytes(&host, ck.config.as_deref().unwrap(), &ck.metadata)
            .unwrap(),
    )
    .unwrap();
    let b = Bundle::load(gpu(), &old).unwrap();
    assert!(!b.has_encoder);
    let sample_opts = qemesh::model::generate::GenerateOptions::default()
        .with_sampler(ddim(2))
        .with_batch(1);
    let sampled =
        qemesh::model::generate::generate(&b, &[0], &sample_opts, &mut |_| Ok(())).unwrap();
    assert!(sampled[0].mesh.is_some(), "an old bundle still samples");
    let mut argv = vec![
        "qemesh",
        "complete",
        "--weights",
        old.to_str().unwrap(),
        "--input",
        &i,
        "--out",
        &o,
    ];
    argv.push("--normalized");
    let e = fail(Cli::try_parse_from(argv).unwrap().command);
    assert!(
        e.contains("old_bundle.safetensors") && e.contains("has no encoder"),
        "{e}"
    );
    let e = qemesh::cli::reconstruct::load_reconstruction_vae(gpu(), &old)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("old_bundle.safetensors") && e.contains("has no encoder"),
        "{e}"
    );
    // ... and a bundle with part of an encoder is a broken file, named as such
    let dropped = ck
        .tensors
        .keys()
        .find(|n| n.starts_with("vae.encoder."))
        .unwrap()
        .clone();
    let some: Vec<(&str, &[usize], &[f32])> = ck
        .tensors
        .iter()
        .filter(|(n, _)| **n != dropped)
        .map(|(n, t)| (n.as_str(), t.shape.as_slice(), t.data.as_slice()))
        .collect();
    let p = dir.join("partial.safetensors");
    std::fs::write(
        &p,
        qemesh::nn::checkpoint::to_bytes(&some, ck.config.as_deref().unwrap(), &ck.metadata)
            .unwrap(),
    )
    .unwrap();
    let e = Bundle::load(gpu(), &p).unwrap_err().to_string();
    assert!(
        e.contains("1 tensors of the VAE encoder are missing") && e.contains(&dropped),
        "{e}"
    );
    // `bundle --from` gives the old file its encoder back, the same tensors as the original
    let vae = bundle_path().with_file_name("vae.safetensors");
    let rebuilt = dir.join("rebuilt.safetensors");
    let sum = qemesh::model::rebundle::add_encoder(gpu(), &old, &vae, &rebuilt).unwrap();
    assert!(sum.bytes_after > sum.bytes_before && sum.encoder_tensors > 0);
    let r = Checkpoint::read(&rebuilt).unwrap();
    assert_eq!(r.tensors.len(), ck.tensors.len());
    for (n, t) in &ck.tensors {
        assert_eq!(r.tensors[n].data, t.data, "{n}");
    }
    assert!(Bundle::load(gpu(), &rebuilt).unwrap().has_encoder);
    qemesh::cli::reconstruct::load_reconstruction_vae(gpu(), &rebuilt).unwrap();
    // another VAE's decoders are refused, and nothing is written
    let other = dir.join("other_vae.safetensors");
    let cfg = qemesh::model::VaeConfig::from_json(qemesh::testing::MICRO_VAE_CONFIG).unwrap();
    let v = qemesh::model::Vae::new(gpu(), &cfg, 11).unwrap();
    qemesh::train::vae::save_weights(&v, &other, 0).unwrap();
    let never = dir.join("never.safetensors");
    let e = qemesh::model::rebundle::add_encoder(gpu(), &old, &other, &never)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("other_vae.safetensors") && e.contains("not the VAE the bundle was made from"),
        "{e}"
    );
    assert!(!never.exists());
    let e = qemesh::model::rebundle::add_encoder(gpu(), &rebuilt, &vae, &never)
        .unwrap_err()
        .to_string();
    assert!(e.contains("already has an encoder"), "{e}");
}

#[test]
fn the_generator_completes_and_edits_like_the_pipeline() {
    use qemesh::{CompleteOptions, GenerateOptions, Generator, Weights};
    let g = Generator::on_gpu(gpu().clone(), Weights::from(bundle_path())).unwrap();
    let (whole, part) = cut_chair();
    let opts = CompleteOptions::default()
        .with_count(2)
        .with_frame(Frame::Normalized)
        .with_generate(
            GenerateOptions::default()
                .with_sampler(ddim(3))
                .with_batch(2),
        );
    let keep = Keep::Side {
        axis: 1,
        above: true,
        value: 0.0,
    };
    let a = g.complete(&part, keep, &opts).unwrap();
    let b = g.complete(&part, keep, &opts).unwrap();
    assert_eq!(a.len(), 2);
    for (x, y) in a.iter().zip(&b) {
        let (x, y) = (x.as_ref().unwrap(), y.as_ref().unwrap());
        assert!(x.valid, "{x:?}");
        assert_eq!(x.positions, y.positions);
    }
    let region = FrameBox::new(&[-1.0, -1.0, -1.0, 1.0, 0.0, 1.0]).unwrap();
    let e = g
        .edit(&whole, region, &opts.clone().with_frame(Frame::OwnBounds))
        .unwrap();
    assert!(e.iter().all(|m| m.as_ref().is_ok_and(|m| m.valid)));
    // a mask that keeps everything is a typed error from the job
    let all = FrameBox::new(&[-1.0, -1.0, -1.0, 1.0, 1.0, 1.0]).unwrap();
    let err = g.complete(&part, Keep::Box(all), &opts).unwrap_err();
    assert!(
        matches!(err, qemesh::Error::BadInput(ref m) if m.contains("nothing left to generate")),
        "{err}"
    );
}
