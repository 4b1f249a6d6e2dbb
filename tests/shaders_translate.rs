//! Portability: wgpu hands Metal MSL and Direct3D HLSL that naga translates from the WGSL.
//! Two checks, both with naga's own MSL and HLSL writers:
//! - every entry point of every shaders/*.wgsl (with its prelude) at its default override
//!   values;
//! - every pipeline the runtime really compiles, with the override constants it sets: a
//!   micro VAE trained two steps, a micro U-Net trained two steps, and a guided generation,
//!   run once on a device with every optional feature qemesh uses (subgroups, float
//!   atomics where the adapter has them) and its default kernel variants, and once on a
//!   device with no optional feature and the workgroup-tiled variants forced.
use std::collections::BTreeSet;
use std::path::Path;

use qemesh::data::synth::Category;
use qemesh::gpu::{Gpu, KernelVariants, PipelineSpec};
use qemesh::testing::{micro_bundle, prepare_synth_dataset, temp_dir, MICRO_VAE_CONFIG};

/// The MSL version wgpu's Metal backend targets on current macOS (2.4: macOS 12), and the
/// HLSL shader model its DX12 backend needs for wave (subgroup) operations.
const MSL_VERSION: (u8, u8) = (2, 4);
const HLSL_MODEL: naga::back::hlsl::ShaderModel = naga::back::hlsl::ShaderModel::V6_0;

/// Translate `entry` of `source` with `constants` to MSL and HLSL; the failures as text.
fn translate(
    what: &str,
    source: &str,
    stage: naga::ShaderStage,
    entry: &str,
    constants: &[(&str, f64)],
) -> Vec<String> {
    let mut failures = Vec::new();
    let module = match naga::front::wgsl::parse_str(source) {
        Ok(m) => m,
        Err(e) => return vec![format!("{what}: parse: {}", e.emit_to_string(source))],
    };
    let info = match naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    )
    .validate(&module)
    {
        Ok(i) => i,
        Err(e) => return vec![format!("{what}: validation: {}", e.emit_to_string(source))],
    };
    let overrides: naga::back::PipelineConstants =
        constants.iter().map(|(k, v)| (k.to_string(), *v)).collect();
    let (module, info) = match naga::back::pipeline_constants::process_overrides(
        &module,
        &info,
        Some((stage, entry)),
        &overrides,
    ) {
        Ok(x) => x,
        Err(e) => return vec![format!("{what}: overrides {constants:?}: {e}")],
    };
    let msl_options = naga::back::msl::Options {
        lang_version: MSL_VERSION,
        ..Default::default()
    };
    let msl_pipeline = naga::back::msl::PipelineOptions {
        entry_point: Some((stage, entry.to_string())),
        ..Default::default()
    };
    match naga::back::msl::write_string(&module, &info, &msl_options, &msl_pipeline) {
        Ok((text, _)) if text.contains(entry) => {}
        Ok(_) => failures.push(format!("{what}: MSL output lacks the entry point")),
        Err(e) => failures.push(format!("{what}: MSL: {e}")),
    }
    let hlsl_options = naga::back::hlsl::Options {
        shader_model: HLSL_MODEL,
        ..Default::default()
    };
    let hlsl_pipeline = naga::back::hlsl::PipelineOptions {
        entry_point: Some((stage, entry.to_string())),
    };
    let mut text = String::new();
    let written = naga::back::hlsl::Writer::new(&mut text, &hlsl_options, &hlsl_pipeline)
        .write(&module, &info, None);
    match written {
        Ok(_) if text.contains(entry) => {}
        Ok(_) => failures.push(format!("{what}: HLSL output lacks the entry point")),
        Err(e) => failures.push(format!("{what}: HLSL: {e}")),
    }
    failures
}

#[test]
fn every_entry_point_of_every_shader_translates_to_msl_and_hlsl() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "wgsl"))
        .collect();
    files.sort();
    let (mut failures, mut entries) = (Vec::new(), 0);
    for path in &files {
        let own = std::fs::read_to_string(path).unwrap();
        let source = match own
            .lines()
            .next()
            .and_then(|l| l.strip_prefix("// prelude: "))
        {
            Some(p) => std::fs::read_to_string(dir.join(p.trim())).unwrap() + &own,
            None => own,
        };
        let module = naga::front::wgsl::parse_str(&source)
            .unwrap_or_else(|e| panic!("{}: {}", path.display(), e.emit_to_string(&source)));
        for ep in &module.entry_points {
            entries += 1;
            let what = format!("{}::{}", path.file_name().unwrap().display(), ep.name);
            failures.extend(translate(&what, &source, ep.stage, &ep.name, &[]));
        }
    }
    assert!(entries > 50, "only {entries} entry points found");
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// A device with no optional feature (WebGPU defaults), as a host might create it.
fn bare_gpu() -> Gpu {
    let instance =
        wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapter =
        pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions::default()))
            .expect("an adapter (CI has lavapipe)");
    let info = adapter.get_info();
    let (device, queue) =
        pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor::default())).unwrap();
    Gpu::from_device(device, queue, info)
}

/// Train the micro VAE and U-Net two steps each and generate with guidance on `gpu`.
fn workload(gpu: &Gpu, tag: &str, data: &Path, bundle: &Path) {
    use qemesh::model::bundle::Bundle;
    use qemesh::model::config::UnetConfig;
    use qemesh::model::diffusion::{Sampler, Spacing};
    use qemesh::model::generate::{generate, GenerateOptions};
    use qemesh::model::VaeConfig;
    use qemesh::train::diffusion::{train_diffusion, LatentSource, TrainDiffusionOptions};
    use qemesh::train::vae::{train_vae, TrainVaeOptions};
    let mut vae = VaeConfig::from_json(MICRO_VAE_CONFIG).unwrap();
    vae.train.max_steps = 2;
    train_vae(
        gpu,
        &TrainVaeOptions {
            data: data.to_path_buf(),
            config: vae,
            out: temp_dir(&format!("translate-{tag}-vae")),
            resume: false,
            seed: 1,
            val_every: Some(2),
            progress: false,
            prefetch: 0,
            stop_at: None,
            init: None,
            freeze: Vec::new(),
        },
    )
    .expect("training the micro VAE");
    let mut unet = UnetConfig::from_json(qemesh::testing::MICRO_UNET_CONFIG).unwrap();
    unet.train.max_steps = 2;
    train_diffusion(
        gpu,
        &TrainDiffusionOptions {
            latents: LatentSource::Cache(bundle.with_file_name("latents")),
            vae: None,
            config: unet,
            out: temp_dir(&format!("translate-{tag}-unet")),
            resume: false,
            seed: 2,
            conditional: true,
            progress: false,
            stop_at: None,
        },
    )
    .expect("training the micro U-Net");
    let b = Bundle::load(gpu, bundle).unwrap();
    let opts = GenerateOptions::default()
        .with_sampler(Sampler::Ddim {
            steps: 2,
            eta: 0.5,
            spacing: Spacing::Leading,
        })
        .with_category("chair")
        .with_guidance(2.0)
        .with_batch(2);
    generate(&b, &[0, 1], &opts, &mut |_| Ok(())).expect("generating");
}

#[test]
fn every_pipeline_the_runtime_compiles_translates_with_and_without_optional_features() {
    let data = prepare_synth_dataset(
        "translate",
        &[(Category::Chair, 3)],
        &["chair_0", "chair_1"],
        &["chair_2"],
        16,
        1500,
        400,
    );
    let bundle = micro_bundle("translate-bundle", &["chair", "table"]);
    let rich = Gpu::new().unwrap();
    workload(&rich, "rich", &data, &bundle);
    let bare = bare_gpu();
    assert!(
        !bare.has(wgpu::Features::SUBGROUP) && !bare.has(wgpu::Features::SHADER_FLOAT32_ATOMIC)
    );
    bare.set_kernel_variants(KernelVariants::Tiled);
    workload(&bare, "bare", &data, &bundle);

    let specs: Vec<PipelineSpec> = rich
        .compiled_pipelines()
        .into_iter()
        .chain(bare.compiled_pipelines())
        .collect();
    let families: BTreeSet<&str> = specs.iter().map(|s| s.family).collect();
    // the variants that only one of the devices runs are among them
    let mut wanted = vec!["conv3d", "conv3d_tiled", "matmul", "trilinear", "attention"];
    if rich.has(wgpu::Features::SHADER_FLOAT32_ATOMIC) {
        wanted.push("trilinear_scatter_f32");
    }
    for family in wanted {
        assert!(
            families.contains(family),
            "{family} not compiled: {families:?}"
        );
    }
    if rich.subgroup_lanes().is_some() {
        assert!(
            families.iter().any(|f| f.contains("subgroup")),
            "subgroup kernels not compiled on {}: {families:?}",
            rich.info().name
        );
    }
    let mut seen = BTreeSet::new();
    let mut failures = Vec::new();
    for s in &specs {
        let key = format!("{}::{} {:?}", s.family, s.entry, s.constants);
        if seen.insert(key.clone()) {
            failures.extend(translate(
                &key,
                s.source,
                naga::ShaderStage::Compute,
                s.entry,
                &s.constants,
            ));
        }
    }
    eprintln!(
        "{} distinct pipelines of {} families translated to MSL {}.{} and HLSL {:?}",
        seen.len(),
        families.len(),
        MSL_VERSION.0,
        MSL_VERSION.1,
        HLSL_MODEL
    );
    assert!(seen.len() > 100, "only {} pipelines compiled", seen.len());
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// The checker can fail, and the constants reach the writers: an override without a
/// default translates only when the pipeline sets it, and a missing entry point is
/// reported.
#[test]
fn translate_reports_unset_overrides_and_missing_entry_points() {
    let source = "override WG: u32;
        @group(0) @binding(0) var<storage, read_write> x: array<f32>;
        @compute @workgroup_size(WG) fn main(@builtin(global_invocation_id) i: vec3<u32>) {
            if i.x < arrayLength(&x) { x[i.x] = 2.0 * x[i.x]; }
        }";
    let compute = naga::ShaderStage::Compute;
    assert!(translate("set", source, compute, "main", &[("WG", 64.0)]).is_empty());
    let unset = translate("unset", source, compute, "main", &[]);
    assert!(
        !unset.is_empty() && unset[0].contains("overrides"),
        "{unset:?}"
    );
    let missing = translate("missing", source, compute, "other", &[("WG", 64.0)]);
    assert_eq!(missing.len(), 2, "MSL and HLSL both report it: {missing:?}");
}
