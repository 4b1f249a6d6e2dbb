//! The GPU distance matrices (shaders/chamfer.wgsl, shaders/emd.wgsl) against the CPU
//! references of src/eval/distance.rs, and `qemesh eval --device gpu` against `--device cpu`.
use qemesh::data::synth::{generate, Category};
use qemesh::eval::chamfer::{chamfer_pairs, GpuClouds};
use qemesh::eval::distance::{approx_emd, chamfer, Cloud};
use qemesh::eval::emd::approx_emd_pairs;
use qemesh::eval::matrix::{
    cloud_matrix, cloud_matrix_gpu, DistMatrix, DistanceBackend, PointDistance,
};
use qemesh::eval::shapes::{sample_mesh, CloudParams, Normalize};
use qemesh::testing::{gpu, random_vec, temp_dir, write_synth_meshes};
use std::process::Command;

fn none(_: u64) {}

fn random_cloud(seed: u64, n: usize) -> Cloud {
    let v = random_vec(seed, n * 3, -0.5, 0.5);
    let pts: Vec<[f32; 3]> = v.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect();
    Cloud::from_points(&pts)
}

fn surface_cloud(category: Category, seed: u64, points: usize) -> Cloud {
    let params = CloudParams {
        points,
        seed,
        mesh_normalize: Normalize::Unit,
        cloud_normalize: Normalize::None,
        outer_surface: false,
    };
    let mesh = generate(category, seed);
    Cloud::from_points(&sample_mesh(&mesh, &format!("shape{seed}"), &params).unwrap())
}

fn assert_matrices_close(got: &DistMatrix, want: &DistMatrix, rtol: f64, what: &str) {
    assert_eq!(
        (got.rows, got.cols),
        (want.rows, want.cols),
        "{what}: shape"
    );
    for r in 0..want.rows {
        for c in 0..want.cols {
            let (g, w) = (got.get(r, c), want.get(r, c));
            assert!(
                (g - w).abs() <= rtol * w.abs() + 1e-12,
                "{what}: [{r}, {c}] GPU {g} vs CPU {w} (relative error {:.2e})",
                (g - w).abs() / w.abs()
            );
        }
    }
}

#[test]
fn chamfer_matrices_match_cpu_on_odd_sizes() {
    // 37 and 53 points (n != m), a one-point cloud, and 700 points (two workgroups per
    // direction, the last one partly filled).
    let a: Vec<Cloud> = [37, 53, 1, 700]
        .iter()
        .enumerate()
        .map(|(i, &n)| random_cloud(i as u64, n))
        .collect();
    let b: Vec<Cloud> = [53, 37, 700]
        .iter()
        .enumerate()
        .map(|(i, &n)| random_cloud(100 + i as u64, n))
        .collect();
    let kind = PointDistance::Chamfer;
    let got = cloud_matrix_gpu(gpu(), &a, &b, false, kind, &none).unwrap();
    let want = cloud_matrix(&a, &b, false, kind, DistanceBackend::Cpu, &none).unwrap();
    assert_matrices_close(&got, &want, 1e-4, "Chamfer a x b");
    let got = cloud_matrix_gpu(gpu(), &a, &a, true, kind, &none).unwrap();
    let want = cloud_matrix(&a, &a, true, kind, DistanceBackend::Cpu, &none).unwrap();
    assert_matrices_close(&got, &want, 1e-4, "Chamfer a x a (symmetric)");
    for i in 0..a.len() {
        assert_eq!(got.get(i, i), 0.0);
    }
}

#[test]
fn chamfer_of_a_cloud_with_itself_is_zero_and_empty_clouds_give_nan() {
    let c = random_cloud(7, 53);
    let clouds = GpuClouds::upload(gpu(), &[&c, &Cloud::default()]).unwrap();
    let d = chamfer_pairs(gpu(), &clouds, &[(0, 0), (0, 1)], &none).unwrap();
    assert_eq!(d[0], 0.0);
    assert!(d[1].is_nan() && chamfer(&c, &Cloud::default()).is_nan());
    let err = chamfer_pairs(gpu(), &clouds, &[(0, 2)], &none).unwrap_err();
    assert!(err.to_string().contains("past the 2 uploaded"), "{err}");
}

#[test]
fn approx_emd_matrices_match_cpu_on_odd_sizes() {
    for n in [37, 53] {
        let a: Vec<Cloud> = (0..3).map(|i| random_cloud(10 * n as u64 + i, n)).collect();
        let b: Vec<Cloud> = (0..4)
            .map(|i| random_cloud(1000 + 10 * n as u64 + i, n))
            .collect();
        let kind = PointDistance::ApproxEmd;
        let got = cloud_matrix_gpu(gpu(), &a, &b, false, kind, &none).unwrap();
        let want = cloud_matrix(&a, &b, false, kind, DistanceBackend::Cpu, &none).unwrap();
        assert_matrices_close(&got, &want, 1e-3, &format!("EMD a x b, {n} points"));
        let got = cloud_matrix_gpu(gpu(), &b, &b, true, kind, &none).unwrap();
        let want = cloud_matrix(&b, &b, true, kind, DistanceBackend::Cpu, &none).unwrap();
        assert_matrices_close(&got, &want, 1e-3, &format!("EMD b x b, {n} points"));
    }
}

#[test]
fn approx_emd_spans_several_workgroups_and_clustered_points() {
    // 600 points: two workgroups per pair. Surface samples cluster, so the sharp early
    // levels match most of the mass (uniform random points barely exercise them).
    let a = surface_cloud(Category::Chair, 1, 600);
    let b = surface_cloud(Category::Chair, 2, 600);
    let clouds = GpuClouds::upload(gpu(), &[&a, &b]).unwrap();
    let got = approx_emd_pairs(gpu(), &clouds, &[(0, 1), (1, 0), (0, 0)], &none).unwrap();
    let want = [
        approx_emd(&a, &b).unwrap(),
        approx_emd(&b, &a).unwrap(),
        approx_emd(&a, &a).unwrap(),
    ];
    for (k, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= 1e-3 * w.abs() + 1e-7,
            "pair {k}: GPU {g} vs CPU {w}"
        );
    }
    assert!(
        got[2] < 0.1 * got[0],
        "a cloud matched with itself: {}",
        got[2]
    );
}

#[test]
fn approx_emd_rejects_clouds_of_different_sizes() {
    let (a, b) = (random_cloud(1, 37), random_cloud(2, 53));
    let clouds = GpuClouds::upload(gpu(), &[&a, &b]).unwrap();
    let err = approx_emd_pairs(gpu(), &clouds, &[(0, 1)], &none).unwrap_err();
    assert!(err.to_string().contains("equal size"), "{err}");
}

#[test]
fn one_pair_at_2048_points_matches_cpu() {
    let a = surface_cloud(Category::Airplane, 3, 2048);
    let b = surface_cloud(Category::Airplane, 4, 2048);
    let clouds = GpuClouds::upload(gpu(), &[&a, &b]).unwrap();
    let cd = chamfer_pairs(gpu(), &clouds, &[(0, 1)], &none).unwrap()[0];
    let want_cd = chamfer(&a, &b);
    assert!(
        (cd - want_cd).abs() <= 1e-4 * want_cd,
        "CD GPU {cd} vs CPU {want_cd}"
    );
    let emd = approx_emd_pairs(gpu(), &clouds, &[(0, 1)], &none).unwrap()[0];
    let want_emd = approx_emd(&a, &b).unwrap();
    println!(
        "2048 points: CD GPU {cd:.9} CPU {want_cd:.9} ({:.1e}), EMD GPU {emd:.7} CPU {want_emd:.7} ({:.1e})",
        (cd - want_cd).abs() / want_cd,
        (emd - want_emd).abs() / want_emd
    );
    assert!(
        (emd - want_emd).abs() <= 1e-3 * want_emd,
        "EMD GPU {emd} vs CPU {want_emd}"
    );
}

fn eval_json(
    gen: &std::path::Path,
    refs: &std::path::Path,
    device: &str,
    out: &std::path::Path,
) -> serde_json::Value {
    let run = Command::new(env!("CARGO_BIN_EXE_qemesh"))
        .args([
            "eval",
            "--generated",
            gen.to_str().unwrap(),
            "--reference",
            refs.to_str().unwrap(),
        ])
        .args([
            "--metrics",
            "cd,emd,jsd,mesh",
            "--points",
            "256",
            "--no-cache",
            "--device",
            device,
        ])
        .args(["--json", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "--device {device}: {}\n{}",
        String::from_utf8_lossy(&run.stdout),
        String::from_utf8_lossy(&run.stderr)
    );
    serde_json::from_str(&std::fs::read_to_string(out).unwrap()).unwrap()
}

#[test]
fn eval_table_is_the_same_on_gpu_and_cpu() {
    let root = temp_dir("eval-gpu");
    let (gen, refs) = (root.join("gen"), root.join("ref"));
    write_synth_meshes(&gen, Category::Chair, "g", 0..4);
    write_synth_meshes(&refs, Category::Chair, "r", 20..24);
    let cpu = eval_json(&gen, &refs, "cpu", &root.join("cpu.json"));
    let gpu = eval_json(&gen, &refs, "gpu", &root.join("gpu.json"));
    assert_eq!(cpu["protocol"]["backend"], "cpu");
    assert_eq!(gpu["protocol"]["backend"], "gpu");
    for (key, rtol) in [("mmd_cd", 1e-4), ("mmd_emd", 1e-3), ("jsd", 0.0)] {
        let (c, g) = (cpu[key].as_f64().unwrap(), gpu[key].as_f64().unwrap());
        assert!(
            c > 0.0 && (g - c).abs() <= rtol * c,
            "{key}: GPU {g} vs CPU {c}"
        );
    }
    // coverage and 1-NNA are decided by which distance is smallest: same on both backends
    for key in [
        "cov_cd",
        "nna_cd",
        "cov_emd",
        "nna_emd",
        "watertight",
        "manifold",
    ] {
        assert_eq!(cpu[key], gpu[key], "{key}");
    }
    // No usable adapter: a warning and the CPU backend, not a failure.
    let fallback = Command::new(env!("CARGO_BIN_EXE_qemesh"))
        .env("QEMESH_ADAPTER", "no-such-adapter-anywhere")
        .args([
            "eval",
            "--generated",
            gen.to_str().unwrap(),
            "--reference",
            refs.to_str().unwrap(),
        ])
        .args([
            "--device",
            "gpu",
            "--metrics",
            "cd",
            "--points",
            "64",
            "--no-cache",
        ])
        .arg("--json")
        .arg(root.join("fallback.json"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&fallback.stderr);
    assert!(fallback.status.success(), "{stderr}");
    assert!(
        stderr.contains("warning: --device gpu") && stderr.contains("on the CPU instead"),
        "{stderr}"
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("fallback.json")).unwrap())
            .unwrap();
    assert_eq!(json["protocol"]["backend"], "cpu");
    assert_eq!(json["protocol"]["backend_emd"], "cpu");
    let bad = Command::new(env!("CARGO_BIN_EXE_qemesh"))
        .args([
            "eval",
            "--generated",
            gen.to_str().unwrap(),
            "--reference",
            refs.to_str().unwrap(),
        ])
        .args(["--device", "tpu"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("--device tpu: expected auto, gpu or cpu")
    );
    std::fs::remove_dir_all(&root).unwrap();
}
