//! `qemesh devices`: every adapter wgpu sees, with the limits and features kernels care about.
use crate::gpu::{list_adapters, KernelVariants, WANTED_FEATURES};
use crate::ops::policy::{
    kernel_variants_from_env, subgroup_lanes_for, subgroups_from_env, tiled_on,
};
use crate::{Error, Result};

#[derive(clap::Args, Debug)]
pub struct DevicesArgs {
    /// Also list every feature of each adapter, not only those qemesh kernels use.
    #[arg(long)]
    pub all_features: bool,
}

pub fn run(args: &DevicesArgs) -> Result<()> {
    let adapters = list_adapters();
    if adapters.is_empty() {
        // Same message as Gpu::new, so the user learns which driver to install.
        return Err(crate::gpu::Gpu::new()
            .err()
            .unwrap_or_else(|| Error::gpu("no GPU adapter found")));
    }
    let variants = kernel_variants_from_env()?;
    let subgroups = subgroups_from_env()?;
    let chosen = std::env::var("QEMESH_ADAPTER")
        .ok()
        .filter(|s| !s.is_empty());
    for (i, a) in adapters.iter().enumerate() {
        let info = &a.info;
        let l = &a.limits;
        let matched = match &chosen {
            Some(f) => info.name.to_lowercase().contains(&f.to_lowercase()),
            None => false,
        };
        println!(
            "[{i}] {}{}",
            info.name,
            if matched {
                "  (matches QEMESH_ADAPTER)"
            } else {
                ""
            }
        );
        println!(
            "    backend: {:?}, type: {:?}",
            info.backend, info.device_type
        );
        println!("    driver: {} {}", info.driver, info.driver_info);
        println!(
            "    limits: storage binding {} MiB, buffer {} MiB, workgroups/dim {}, invocations/workgroup {}, \
             workgroup size {}x{}x{}, workgroup memory {} KiB, storage buffers/stage {}",
            l.max_storage_buffer_binding_size >> 20,
            l.max_buffer_size >> 20,
            l.max_compute_workgroups_per_dimension,
            l.max_compute_invocations_per_workgroup,
            l.max_compute_workgroup_size_x,
            l.max_compute_workgroup_size_y,
            l.max_compute_workgroup_size_z,
            l.max_compute_workgroup_storage_size >> 10,
            l.max_storage_buffers_per_shader_stage,
        );
        if info.subgroup_min_size > 0 {
            println!(
                "    subgroup size: {}..{}",
                info.subgroup_min_size, info.subgroup_max_size
            );
        }
        let used: Vec<String> = (a.features & WANTED_FEATURES)
            .iter_names()
            .map(|(n, _)| n.to_string())
            .collect();
        println!(
            "    kernel features: {}",
            if used.is_empty() {
                "none".into()
            } else {
                used.join(", ")
            }
        );
        // Which kernel variants conv3d and matmul run on this adapter.
        println!(
            "    kernel variants: {}{}",
            if tiled_on(variants, info.device_type == wgpu::DeviceType::Cpu) {
                "workgroup-tiled (conv3d implicit GEMM, matmul_tiled)"
            } else {
                "register-blocked (conv3d, matmul)"
            },
            if variants == KernelVariants::Auto {
                ""
            } else {
                "  (forced by QEMESH_KERNELS)"
            }
        );
        // Whether the register matmul and conv3d share lane-uniform loads across subgroups.
        if !tiled_on(variants, info.device_type == wgpu::DeviceType::Cpu) {
            println!(
                "    subgroup kernels: {}",
                match (
                    subgroups,
                    subgroup_lanes_for(info, a.features & WANTED_FEATURES)
                ) {
                    (false, _) => "off (QEMESH_SUBGROUPS=off)".to_string(),
                    (true, Some(s)) => {
                        format!("on, {s} lanes (matmul_subgroup, conv3d_subgroup)")
                    }
                    (true, None) => "not available (needs SUBGROUP with one fixed size)".into(),
                }
            );
        }
        match crate::gpu::pipeline_cache_location(info, a.features) {
            Ok(path) => {
                let size = std::fs::metadata(&path).map(|m| m.len()).ok();
                println!(
                    "    pipeline cache on disk: {} ({})",
                    path.display(),
                    size.map_or("not written yet".to_string(), |b| format!(
                        "{} KiB",
                        b.div_ceil(1024)
                    ))
                );
            }
            Err(why) => println!("    pipeline cache on disk: {why}"),
        }
        if args.all_features {
            let all: Vec<String> = a
                .features
                .iter_names()
                .map(|(n, _)| n.to_string())
                .collect();
            println!("    all features: {}", all.join(", "));
        }
    }
    Ok(())
}
