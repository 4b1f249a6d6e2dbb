//! The embedding API (`qemesh::Generator`) end to end on a micro bundle: loading from a
//! path, from bytes, on a host's own device; meshes with unit normals and indices in
//! range; the wgpu buffers; releasing the pooled memory; the typed errors; and
//! `qemesh sample` on the built-in weights.
use std::path::PathBuf;
use std::sync::OnceLock;

use qemesh::generator::{default_bundle_bytes, DEFAULT_BUNDLE_NAME};
use qemesh::testing::{gpu, micro_bundle, temp_dir};
use qemesh::{
    Error, GenerateOptions, Generator, Mesh, MeshBuffers, Progress, Sampler, Stage, Vertex, Weights,
};

/// A conditional micro bundle over chair and table, made once.
fn bundle() -> &'static PathBuf {
    static B: OnceLock<PathBuf> = OnceLock::new();
    B.get_or_init(|| micro_bundle("generator-api", &["chair", "table"]))
}

fn fast(category: Option<&str>) -> GenerateOptions {
    let o = GenerateOptions::default()
        .with_sampler(Sampler::Ddim {
            steps: 3,
            eta: 0.0,
            spacing: qemesh::model::diffusion::Spacing::Leading,
        })
        .with_batch(2);
    match category {
        Some(c) => o.with_category(c),
        None => o,
    }
}

/// What every generated mesh must satisfy.
fn check_mesh(m: &Mesh) {
    assert!(
        m.valid && m.closed && m.manifold && !m.self_intersecting,
        "{m:?}"
    );
    assert!(m.triangle_count() > 0 && m.indices.len() == 3 * m.triangle_count());
    assert_eq!(m.normals.len(), m.positions.len());
    let n = m.positions.len() as u32;
    assert!(m.indices.iter().all(|&i| i < n), "an index out of range");
    for (i, v) in m.normals.iter().enumerate() {
        let len = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        assert!((len - 1.0).abs() < 1e-5, "normal {i} has length {len}");
    }
    for p in &m.positions {
        assert!(
            p.iter().all(|c| c.is_finite() && c.abs() <= 1.0 + 1e-6),
            "{p:?}"
        );
    }
    // outward: the area-weighted normals point away from the centroid on average
    let c = m
        .positions
        .iter()
        .fold([0.0f64; 3], |a, p| [0, 1, 2].map(|k| a[k] + p[k] as f64));
    let c = c.map(|x| x / m.positions.len() as f64);
    let outward: f64 = m
        .positions
        .iter()
        .zip(&m.normals)
        .map(|(p, n)| {
            (0..3)
                .map(|k| (p[k] as f64 - c[k]) * n[k] as f64)
                .sum::<f64>()
        })
        .sum();
    assert!(outward > 0.0, "normals point inward: {outward}");
}

#[test]
fn the_generator_is_send_and_sync() {
    fn both<T: Send + Sync>() {}
    both::<Generator>();
    both::<MeshBuffers>();
}

#[test]
fn loads_from_a_path_and_from_bytes_and_generates_valid_meshes() {
    let path = bundle();
    let from_path = Generator::on_gpu(gpu().clone(), Weights::from(path)).unwrap();
    assert_eq!(from_path.categories(), ["chair", "table"]);
    let bytes = std::fs::read(path).unwrap();
    let from_bytes = Generator::on_gpu(
        gpu().clone(),
        Weights::Bytes {
            name: "in-memory bundle",
            bytes: &bytes,
        },
    )
    .unwrap();
    assert_eq!(
        from_bytes.weights_name(),
        std::path::Path::new("in-memory bundle")
    );
    let a = from_path.generate(5, &fast(Some("table"))).unwrap();
    check_mesh(&a);
    assert_eq!((a.seed, a.category.as_deref()), (5, Some("table")));
    // the same weights from memory: the same mesh
    assert_eq!(a, from_bytes.generate(5, &fast(Some("table"))).unwrap());
    // generate is sample 0 of generate_many (and of `qemesh sample --seed 5`)
    let many = from_path.generate_many(5, 2, &fast(Some("table"))).unwrap();
    assert_eq!(many.len(), 2);
    let many: Vec<Mesh> = many.into_iter().map(Result::unwrap).collect();
    assert_eq!(many[0], a);
    check_mesh(&many[1]);
    assert_ne!(many[1].positions, a.positions);
    // another category, another mesh
    let chair = from_path.generate(5, &fast(Some("chair"))).unwrap();
    check_mesh(&chair);
    assert_ne!(chair.positions, a.positions);
}

/// A host application's device: WebGPU default limits and no optional features.
fn host_device() -> (wgpu::Device, wgpu::Queue) {
    let instance =
        wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapter =
        pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions::default()))
            .expect("an adapter (CI has lavapipe)");
    pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor::default())).unwrap()
}

fn read_buffer(device: &wgpu::Device, queue: &wgpu::Queue, src: &wgpu::Buffer) -> Vec<u8> {
    let staging = device.create_buffer(&wgpu::BufferDescriptor {
        label: None,
        size: src.size(),
        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let mut encoder = device.create_command_encoder(&Default::default());
    encoder.copy_buffer_to_buffer(src, 0, &staging, 0, src.size());
    queue.submit([encoder.finish()]);
    staging
        .slice(..)
        .map_async(wgpu::MapMode::Read, |r| r.unwrap());
    device.poll(wgpu::PollType::wait_indefinitely()).unwrap();
    let bytes = staging.get_mapped_range(..).unwrap().to_vec();
    staging.unmap();
    bytes
}

#[test]
fn on_a_host_device_it_uploads_buffers_and_releases_its_memory() {
    let (device, queue) = host_device();
    let g = Generator::load(&device, &queue, bundle()).unwrap();
    let weights_bytes = g.bytes_in_use();
    assert!(weights_bytes > 0);
    let mesh = g.generate(2, &fast(None)).unwrap();
    check_mesh(&mesh);
    assert_eq!(mesh.category, None);
    // the generation's working buffers went back to the pool, not to wgpu; what stays in
    // use beside the weights is the conv weights' repacks, kept for the next generation,
    // which allocates nothing more
    let with_repacks = g.bytes_in_use();
    assert!(
        with_repacks > weights_bytes,
        "the conv weights' repacks are kept"
    );
    assert!(
        with_repacks < 3 * weights_bytes,
        "{with_repacks} for {weights_bytes} of weights"
    );
    assert_eq!(
        g.generate(2, &fast(None)).unwrap(),
        mesh,
        "the kept repacks, the same mesh"
    );
    assert_eq!(g.bytes_in_use(), with_repacks);
    let cached = g.cached_bytes();
    assert!(cached > 0, "a generation leaves pooled buffers");

    let buffers = g.upload(&mesh).unwrap();
    assert_eq!(buffers.vertex_count as usize, mesh.vertex_count());
    assert_eq!(buffers.index_count as usize, mesh.indices.len());
    assert_eq!(buffers.vertex.size(), 24 * mesh.vertex_count() as u64);
    assert_eq!(buffers.index.size(), 4 * mesh.indices.len() as u64);
    assert!(buffers.vertex.usage().contains(wgpu::BufferUsages::VERTEX));
    assert!(buffers.index.usage().contains(wgpu::BufferUsages::INDEX));
    let layout = MeshBuffers::vertex_layout();
    assert_eq!(layout.array_stride, std::mem::size_of::<Vertex>() as u64);
    assert_eq!(
        layout
            .attributes
            .iter()
            .map(|a| a.offset)
            .collect::<Vec<_>>(),
        [0, 12]
    );
    // the buffers hold exactly the mesh, interleaved
    let v = read_buffer(&device, &queue, &buffers.vertex);
    assert_eq!(v, bytemuck::cast_slice::<Vertex, u8>(&mesh.vertices()));
    let first = bytemuck::cast_slice::<u8, f32>(&v[..24]);
    assert_eq!(first[..3], mesh.positions[0]);
    assert_eq!(first[3..], mesh.normals[0]);
    let i = read_buffer(&device, &queue, &buffers.index);
    assert_eq!(i, bytemuck::cast_slice::<u32, u8>(&mesh.indices));

    let released = g.release_memory().unwrap();
    assert_eq!(
        released,
        cached + with_repacks - weights_bytes,
        "pooled buffers and repacks"
    );
    assert_eq!(g.cached_bytes(), 0);
    assert_eq!(g.bytes_in_use(), weights_bytes, "the weights stay");
    assert_eq!(g.release_memory().unwrap(), 0);
    // it still generates, the same mesh, allocating afresh
    assert_eq!(g.generate(2, &fast(None)).unwrap(), mesh);
    assert!(g.cached_bytes() > 0);
}

#[test]
fn bad_weights_and_options_are_typed_errors_naming_the_file() {
    let dir = temp_dir("generator-errors");
    let on = |w: Weights| Generator::on_gpu(gpu().clone(), w).unwrap_err();

    let missing = dir.join("nope.safetensors");
    match on(Weights::from(&missing)) {
        Error::Io { path, .. } => assert_eq!(path, missing),
        e => panic!("{e:?}"),
    }

    let bytes = std::fs::read(bundle()).unwrap();
    let truncated = dir.join("truncated.safetensors");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    match on(Weights::from(&truncated)) {
        Error::BadFile { path, problem } => {
            assert_eq!(path, truncated);
            assert!(problem.contains("truncated"), "{problem}");
        }
        e => panic!("{e:?}"),
    }
    let e = on(Weights::Bytes {
        name: "cut.safetensors",
        bytes: &bytes[..100],
    });
    assert!(
        matches!(&e, Error::BadFile { path, .. } if path.ends_with("cut.safetensors")),
        "{e:?}"
    );

    // a safetensors file that is not a bundle: the VAE beside it, and a latent cache
    let vae = bundle().with_file_name("vae.safetensors");
    let e = on(Weights::from(&vae)).to_string();
    assert!(
        e.contains("vae.safetensors") && e.contains("is a VAE file"),
        "{e}"
    );
    let latents = bundle()
        .with_file_name("latents")
        .join("latents.safetensors");
    match on(Weights::from(&latents)) {
        Error::BadFile { path, problem } => {
            assert_eq!(path, latents);
            assert!(
                problem.contains("not a qemesh generation bundle"),
                "{problem}"
            );
        }
        e => panic!("{e:?}"),
    }

    let g = Generator::on_gpu(gpu().clone(), Weights::from(bundle())).unwrap();
    match g.generate(0, &fast(Some("lamp"))).unwrap_err() {
        Error::BadInput(m) => {
            assert!(m.contains("\"lamp\"") && m.contains("chair, table"), "{m}");
            assert!(m.contains("micro_bundle.safetensors"), "{m}");
        }
        e => panic!("{e:?}"),
    }
    let mut o = fast(None);
    o.sampler = Sampler::Ddim {
        steps: 0,
        eta: 0.0,
        spacing: qemesh::model::diffusion::Spacing::Leading,
    };
    assert!(g.generate(0, &o).is_err());
    o.batch = 0;
    assert!(g.generate_many(0, 2, &o).is_err());
    // a mesh that does not fit its buffers is refused, not uploaded
    let mut m = g.generate(1, &fast(None)).unwrap();
    m.indices[0] = m.positions.len() as u32;
    let e = g.upload(&m).unwrap_err().to_string();
    assert!(e.contains("out of range"), "{e}");
}

#[test]
fn the_built_in_weights_load_and_sample_without_weights_cycles_their_categories() {
    let bytes = default_bundle_bytes();
    let ck = qemesh::nn::Checkpoint::from_bytes(DEFAULT_BUNDLE_NAME, bytes).unwrap();
    assert_eq!(ck.metadata["kind"], "bundle");
    let g = Generator::on_gpu(gpu().clone(), Weights::Default).unwrap();
    let labels = g.categories().to_vec();
    assert!(
        !labels.is_empty(),
        "the shipped bundle is class-conditional"
    );
    let e = g.generate(0, &fast(Some("lamp"))).unwrap_err().to_string();
    assert!(
        e.contains(DEFAULT_BUNDLE_NAME) && e.contains(&labels.join(", ")),
        "{e}"
    );

    use clap::Parser;
    use qemesh::cli::{sample, Cli, Command};
    let out = temp_dir("generator-sample-default");
    let parse = |extra: &[&str]| {
        let mut argv = vec!["qemesh", "sample", "--no-progress", "--sheet-cell", "32"];
        argv.extend(extra);
        match Cli::try_parse_from(argv).unwrap().command {
            Command::Sample(a) => a,
            other => panic!("parsed as {other:?}"),
        }
    };
    let o = out.display().to_string();
    let args = parse(&["--count", "2", "--batch", "2", "--steps", "2", "--out", &o]);
    assert!(args.weights.is_none());
    let r = sample::run_with(gpu(), &args).unwrap();
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&r.json).unwrap()).unwrap();
    assert_eq!(json["weights"], DEFAULT_BUNDLE_NAME);
    assert_eq!(json["cycle_categories"], true);
    for (i, row) in json["samples"].as_array().unwrap().iter().enumerate() {
        assert_eq!(row["category"], labels[i % labels.len()].as_str(), "{row}");
    }
    // an unknown category lists the labels of the built-in weights
    let e = sample::run_with(gpu(), &parse(&["--category", "lamp", "--out", &o]))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(DEFAULT_BUNDLE_NAME) && e.contains(&labels.join(", ")) && e.contains("all"),
        "{e}"
    );
    let e = sample::run_with(
        gpu(),
        &parse(&["--category", "all", "--interpolate", "1", "2", "--out", &o]),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("interpolation"), "{e}");
}

#[test]
fn sample_category_all_cycles_and_none_is_the_null_label() {
    use clap::Parser;
    use qemesh::cli::{sample, Cli, Command};
    let path = bundle().display().to_string();
    let run = |extra: &[&str]| {
        let out = temp_dir(&format!("generator-sample-{}", extra.join("-")));
        let o = out.display().to_string();
        let mut argv = vec![
            "qemesh",
            "sample",
            "--weights",
            &path,
            "--no-progress",
            "--no-contact-sheet",
            "--count",
            "3",
            "--steps",
            "2",
            "--out",
            &o,
        ];
        argv.extend(extra);
        let args = match Cli::try_parse_from(argv).unwrap().command {
            Command::Sample(a) => a,
            other => panic!("parsed as {other:?}"),
        };
        sample::run_with(gpu(), &args).unwrap()
    };
    let cats = |r: &sample::SampleRun| -> Vec<Option<String>> {
        r.samples.iter().map(|s| s.stats.category.clone()).collect()
    };
    let all = run(&["--category", "all", "--batch", "2"]);
    let want = [Some("chair"), Some("table"), Some("chair")].map(|c| c.map(String::from));
    assert_eq!(cats(&all), want);
    // the default of a conditional model is `all`, whatever the batch
    let default = run(&["--batch", "3"]);
    assert_eq!(cats(&default), want);
    for (a, b) in all.samples.iter().zip(&default.samples) {
        assert_eq!(a.mesh, b.mesh, "sample {} differs by batch", a.stats.id);
    }
    // sample 1 of the cycle is sample 1 with --category table
    let table = run(&["--category", "table"]);
    assert_eq!(table.samples[1].mesh, all.samples[1].mesh);
    assert_ne!(table.samples[0].mesh, all.samples[0].mesh);
    let none = run(&["--category", "none"]);
    assert_eq!(cats(&none), [None, None, None]);
}

fn slow(category: &str) -> GenerateOptions {
    fast(Some(category)).with_sampler(Sampler::Ddim {
        steps: 60,
        eta: 0.0,
        spacing: qemesh::model::diffusion::Spacing::Leading,
    })
}

/// Poll `job` until `done(progress)` or the deadline; the progress seen last.
fn wait_for<T>(job: &qemesh::GenerationJob<T>, done: impl Fn(&Progress) -> bool) -> Progress {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(300);
    loop {
        let p = job.progress();
        if done(&p) || std::time::Instant::now() > deadline {
            return p;
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
}

#[test]
fn a_job_reports_its_stages_is_cancelled_midway_and_leaves_the_generator_usable() {
    let g = Generator::on_gpu(gpu().clone(), Weights::from(bundle())).unwrap();
    g.warm_up(&slow("chair")).unwrap();
    let reference = g.generate(3, &fast(Some("chair"))).unwrap();
    let in_use = g.bytes_in_use();

    // a job runs in the background and hands over the same mesh as the blocking call
    let mut job = g.spawn(3, &fast(Some("chair")));
    let mut stages = vec![job.progress().stage];
    let mesh = loop {
        let p = job.progress();
        if stages.last() != Some(&p.stage) {
            stages.push(p.stage);
        }
        assert!(p.step <= p.steps && p.steps == 3, "{p:?}");
        if let Some(r) = job.try_take() {
            break r.unwrap();
        }
        std::thread::sleep(std::time::Duration::from_millis(1));
    };
    assert_eq!(mesh, reference);
    assert!(job.is_finished() && job.try_take().is_none(), "taken once");
    let last = job.progress();
    assert_eq!((last.stage, last.finished, last.total), (Stage::Done, 1, 1));
    assert_eq!(last.fraction(), 1.0);
    assert!(stages.contains(&Stage::Denoising), "{stages:?}");
    assert!(
        job.wait().is_err(),
        "wait after try_take says the result is gone"
    );

    // cancelled midway: Cancelled, its tensors freed, the generator still usable
    let job = g.spawn(4, &slow("chair"));
    let p = wait_for(&job, |p| p.stage == Stage::Denoising && p.step >= 2);
    assert!(p.step >= 2 && p.step < p.steps, "{p:?}");
    assert!(p.fraction() > 0.0 && p.fraction() < 1.0);
    job.cancel();
    match job.wait() {
        Err(Error::Cancelled) => {}
        other => panic!("a cancelled job finished with {other:?}"),
    }
    assert_eq!(
        g.bytes_in_use(),
        in_use,
        "the cancelled job's tensors went back"
    );
    assert_eq!(g.generate(3, &fast(Some("chair"))).unwrap(), reference);

    // many samples: progress counts them; dropping an unfinished job cancels it, and the
    // next job does not wait for it to run out
    let job = g.spawn_many(5, 3, &slow("table"));
    wait_for(&job, |p| p.step >= 1);
    drop(job);
    let many = g.spawn_many(5, 2, &fast(Some("table"))).wait().unwrap();
    assert_eq!(many.len(), 2);
    assert_eq!(
        many[0].as_ref().unwrap(),
        &g.generate(5, &fast(Some("table"))).unwrap()
    );
    // errors of the options come back through the job
    let e = g.spawn(0, &fast(Some("lamp"))).wait().unwrap_err();
    assert!(matches!(e, Error::BadInput(_)), "{e:?}");
}

#[test]
fn a_host_keeps_submitting_and_waiting_on_its_own_work_while_a_job_runs() {
    let (device, queue) = host_device();
    let g = Generator::load(&device, &queue, bundle()).unwrap();
    g.warm_up(&slow("chair")).unwrap();
    let frame_target = device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("the host's frame"),
        size: 1 << 16,
        usage: wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let mut job = g.spawn(1, &slow("chair"));
    // the host's frames: a submission of its own and a wait for exactly that one
    let mut frames = 0u32;
    let mut during = 0u32;
    let mesh = loop {
        let mut encoder = device.create_command_encoder(&Default::default());
        encoder.clear_buffer(&frame_target, 0, None);
        let index = queue.submit([encoder.finish()]);
        device
            .poll(wgpu::PollType::Wait {
                submission_index: Some(index),
                timeout: None,
            })
            .unwrap();
        frames += 1;
        if let Some(m) = job.try_take() {
            break m.unwrap();
        }
        during = frames;
    };
    check_mesh(&mesh);
    assert!(during >= 3, "{frames} frames, {during} while the job ran");
}

#[test]
fn warm_up_and_a_host_pipeline_cache_file() {
    // a host device without PIPELINE_CACHE: a typed error that says what to request
    let (device, queue) = host_device();
    let dir = temp_dir("generator-pipeline-cache");
    let e = Generator::load_with(
        &device,
        &queue,
        bundle(),
        &qemesh::LoadOptions::default().with_pipeline_cache(&dir),
    )
    .unwrap_err();
    assert_eq!(e.gpu_error(), Some(qemesh::GpuError::Unavailable), "{e}");
    assert!(e.to_string().contains("PIPELINE_CACHE"), "{e}");
    // with the feature (lavapipe has it): the cache file is written in the host's folder
    let instance =
        wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapter =
        pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions::default()))
            .unwrap();
    if !adapter.features().contains(wgpu::Features::PIPELINE_CACHE) {
        eprintln!("skipped: {} has no PIPELINE_CACHE", adapter.get_info().name);
        return;
    }
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        required_features: wgpu::Features::PIPELINE_CACHE,
        ..Default::default()
    }))
    .unwrap();
    {
        let g = Generator::load_with(
            &device,
            &queue,
            bundle(),
            &qemesh::LoadOptions::default().with_pipeline_cache(&dir),
        )
        .unwrap();
        g.warm_up(&fast(None)).unwrap();
        // warm: neither a generation nor a batch of them compiles anything more
        let compiled = g.gpu().pipeline_stats().pipelines;
        assert!(compiled > 20, "{compiled} pipelines");
        check_mesh(&g.generate(2, &fast(None)).unwrap());
        let many = g.generate_many(2, 3, &fast(None)).unwrap();
        assert_eq!(many.len(), 3);
        assert_eq!(
            g.gpu().pipeline_stats().pipelines,
            compiled,
            "warm_up missed some"
        );
        assert_eq!(
            g.gpu()
                .pipeline_stats()
                .disk_cache
                .as_deref()
                .map(|p| p.parent()),
            Some(Some(dir.as_path()))
        );
    }
    let files: Vec<_> = std::fs::read_dir(&dir).unwrap().collect();
    assert_eq!(files.len(), 1, "one cache file in the host's folder");
}
