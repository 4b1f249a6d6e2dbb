//! The non-blocking path the web build runs (`Gpu::read_async`, `Gpu::sync_async`,
//! `model::generate_async`), run natively under pollster: it must give exactly what the
//! blocking path gives (the same launches; only the waits differ), report the GPU's
//! progress in order, and stop on a cancel leaving the bundle usable.
use std::sync::OnceLock;

use qemesh::model::bundle::Bundle;
use qemesh::model::diffusion::{Sampler, Spacing};
use qemesh::model::generate::{Progress, Stage};
use qemesh::model::generate_async::generate_one;
use qemesh::tensor::Tensor;
use qemesh::testing::{gpu, micro_bundle};
use qemesh::{Error, GenerateOptions, Generator, Weights};

fn bundle_path() -> &'static std::path::PathBuf {
    static B: OnceLock<std::path::PathBuf> = OnceLock::new();
    B.get_or_init(|| micro_bundle("web-async", &["chair", "table"]))
}

const STEPS: usize = 3;

fn sampler() -> Sampler {
    Sampler::Ddim {
        steps: STEPS,
        eta: 0.0,
        spacing: Spacing::Leading,
    }
}

fn async_options(seed: u64, category: &str) -> GenerateOptions {
    GenerateOptions::default()
        .with_sampler(sampler())
        .with_seed(seed)
        .with_category(category)
        .with_batch(1)
        .with_overlap(false)
}

#[test]
fn read_async_and_sync_async_give_what_the_blocking_calls_give() {
    let g = gpu();
    let data: Vec<f32> = (0..1000).map(|i| (i as f32 * 0.37).sin()).collect();
    let t = Tensor::from_slice(g, &[10, 100], &data).unwrap();
    let doubled = t.scale(2.0).unwrap();
    let awaited = pollster::block_on(doubled.to_vec_async()).unwrap();
    assert_eq!(awaited, doubled.to_vec().unwrap());
    assert_eq!(awaited[7], data[7] * 2.0);
    // a sync with nothing recorded, and one after work, both return
    pollster::block_on(g.sync_async()).unwrap();
    let _ = t.scale(3.0).unwrap();
    pollster::block_on(g.sync_async()).unwrap();
}

#[test]
fn the_async_generation_is_the_blocking_generations_sample_0() {
    let g = gpu();
    let generator = Generator::on_gpu(g.clone(), Weights::from(bundle_path())).unwrap();
    let options = GenerateOptions::default()
        .with_sampler(sampler())
        .with_category("table");
    let blocking = generator.generate(5, &options).unwrap();
    let b = Bundle::load(g, bundle_path()).unwrap();
    let mut seen: Vec<Progress> = Vec::new();
    let shape = pollster::block_on(generate_one(&b, &async_options(5, "table"), &mut |p| {
        seen.push(p);
        Ok(())
    }))
    .unwrap();
    let mesh = shape.mesh.expect("a surface");
    let positions: Vec<[f32; 3]> = mesh
        .positions
        .iter()
        .map(|p| p.as_vec3().to_array())
        .collect();
    assert_eq!(positions, blocking.positions);
    let indices: Vec<u32> = mesh.triangles.iter().flatten().copied().collect();
    assert_eq!(indices, blocking.indices);
    assert!(shape.stats.valid && blocking.valid);
    // the reports: each denoising step in order, then the stages, then done
    let stages: Vec<(Stage, usize)> = seen.iter().map(|p| (p.stage, p.step)).collect();
    let mut want: Vec<(Stage, usize)> = (0..=STEPS).map(|k| (Stage::Denoising, k)).collect();
    want.extend([
        (Stage::Decoding, 0),
        (Stage::Extracting, 0),
        (Stage::Done, 0),
    ]);
    assert_eq!(stages, want);
    assert_eq!(seen.last().unwrap().fraction(), 1.0);
    // another seed, another mesh
    let other = pollster::block_on(generate_one(
        &b,
        &async_options(6, "table"),
        &mut |_| Ok(()),
    ))
    .unwrap();
    assert_ne!(other.mesh.map(|m| m.positions), Some(mesh.positions));
}

#[test]
fn a_cancel_stops_the_async_generation_and_bad_options_are_errors() {
    let b = Bundle::load(gpu(), bundle_path()).unwrap();
    let stop_at_2 = |p: Progress| match (p.stage, p.step) {
        (Stage::Denoising, 2) => Err(Error::Cancelled),
        _ => Ok(()),
    };
    let mut f = stop_at_2;
    let out = pollster::block_on(generate_one(&b, &async_options(5, "table"), &mut f));
    assert!(matches!(out, Err(Error::Cancelled)), "{out:?}");
    let mut unknown = async_options(5, "sofa");
    let out = pollster::block_on(generate_one(&b, &unknown, &mut |_| Ok(())));
    assert!(out.unwrap_err().to_string().contains("sofa"));
    unknown.category = Some("table".into());
    unknown.batch = 0;
    assert!(pollster::block_on(generate_one(&b, &unknown, &mut |_| Ok(()))).is_err());
    // the bundle still generates after the cancel
    let ok = pollster::block_on(generate_one(
        &b,
        &async_options(5, "table"),
        &mut |_| Ok(()),
    ));
    assert!(ok.unwrap().stats.valid);
}
