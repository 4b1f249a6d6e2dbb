//! `cargo bench --bench eval`: the evaluation's CPU costs. Prints a plain table (no criterion:
//! the numbers are per pair / per shape averages over a few repetitions, enough to size runs).
//! - Chamfer, approxmatch EMD (2048 points) and exact EMD (256, 512 points) per pair, one core;
//! - the three CD + EMD matrices of an 8 vs 8 table on all cores, extrapolated to 200 vs 200;
//! - LFD features per shape and LFD distance per pair;
//! - JSD of 200 vs 200 clouds, mesh checks per mesh;
//! - on the wgpu adapter (lavapipe in CI): CD and approxmatch EMD matrices of a 20 × 20 block
//!   at 2048 points, per pair and extrapolated to the 200 vs 200 table's three matrices
//!   (only these with QEMESH_BENCH_GPU_ONLY=1).
use qemesh::data::synth::{generate, Category};
use qemesh::eval::distance::{approx_emd, chamfer, exact_emd, Cloud};
use qemesh::eval::lfd::{lfd_distance, lfd_features};
use qemesh::eval::matrix::{
    cloud_matrix, cloud_matrix_gpu, shared_gpu, worker_count, DistanceBackend, PointDistance,
};
use qemesh::eval::metrics::jsd_sets;
use qemesh::eval::quality::check_flags;
use qemesh::eval::shapes::{sample_mesh, CloudParams, Normalize};
use std::time::Instant;

fn per(reps: usize, mut f: impl FnMut()) -> f64 {
    let t = Instant::now();
    for _ in 0..reps {
        f();
    }
    t.elapsed().as_secs_f64() / reps as f64
}

fn main() {
    let params = |points| CloudParams {
        points,
        seed: 0,
        mesh_normalize: Normalize::Unit,
        cloud_normalize: Normalize::None,
    };
    let meshes: Vec<_> = (0..24u64)
        .map(|s| {
            generate(
                if s % 2 == 0 {
                    Category::Chair
                } else {
                    Category::Airplane
                },
                s,
            )
        })
        .collect();
    let clouds = |points: usize| -> Vec<Cloud> {
        meshes
            .iter()
            .enumerate()
            .map(|(i, m)| {
                Cloud::from_points(&sample_mesh(m, &format!("s{i}"), &params(points)).unwrap())
            })
            .collect()
    };
    let c2048 = clouds(2048);
    if std::env::var_os("QEMESH_BENCH_GPU_ONLY").is_some() {
        println!("| measurement | value |");
        println!("|---|---|");
        gpu_rows(&c2048);
        return;
    }
    println!("| measurement | value |");
    println!("|---|---|");
    let cd = per(20, || {
        std::hint::black_box(chamfer(&c2048[0], &c2048[1]));
    });
    println!(
        "| Chamfer per pair, 2048 pts, 1 core | {:.2} ms |",
        cd * 1e3
    );
    let emd = per(3, || {
        std::hint::black_box(approx_emd(&c2048[0], &c2048[1]).unwrap());
    });
    println!(
        "| approxmatch EMD per pair, 2048 pts, 1 core | {:.1} ms |",
        emd * 1e3
    );
    for n in [256, 512] {
        let c = clouds(n);
        let e = per(2, || {
            std::hint::black_box(exact_emd(&c[0], &c[1]).unwrap());
        });
        println!(
            "| exact EMD per pair, {n} pts, 1 core | {:.1} ms |",
            e * 1e3
        );
    }
    let (g, r) = (&c2048[..8], &c2048[8..16]);
    let none = |_: u64| {};
    let t = Instant::now();
    for kind in [PointDistance::Chamfer, PointDistance::ApproxEmd] {
        cloud_matrix(g, r, false, kind, DistanceBackend::Cpu, &none).unwrap();
        cloud_matrix(g, g, true, kind, DistanceBackend::Cpu, &none).unwrap();
        cloud_matrix(r, r, true, kind, DistanceBackend::Cpu, &none).unwrap();
    }
    let pairs = (8 * 8 + 2 * 28) as f64;
    let per_pair = t.elapsed().as_secs_f64() / pairs;
    let pairs_200 = (200 * 200 + 2 * 199 * 100) as f64;
    println!(
        "| CD + EMD matrices 8 vs 8 on {} threads | {:.1} s ({:.1} ms per pair) -> 200 vs 200: {:.0} min |",
        worker_count(),
        t.elapsed().as_secs_f64(),
        per_pair * 1e3,
        per_pair * pairs_200 / 60.0
    );
    let t = Instant::now();
    let feats: Vec<_> = meshes.iter().take(6).map(lfd_features).collect();
    let per_shape = t.elapsed().as_secs_f64() / 6.0;
    println!(
        "| LFD features per shape (100 silhouettes 256², {:.0} faces avg), 1 core | {:.0} ms |",
        meshes
            .iter()
            .take(6)
            .map(|m| m.num_triangles())
            .sum::<usize>() as f64
            / 6.0,
        per_shape * 1e3
    );
    let lfd = per(50, || {
        std::hint::black_box(lfd_distance(&feats[0], &feats[1]));
    });
    println!("| LFD distance per pair, 1 core | {:.3} ms |", lfd * 1e3);
    println!(
        "| LFD 200 vs 200 (400 shapes' features + 79800 pairs) on {} threads, estimated | {:.1} min |",
        worker_count(),
        (400.0 * per_shape + pairs_200 * lfd) / worker_count() as f64 / 60.0
    );
    let pts: Vec<Vec<[f32; 3]>> = (0..400)
        .map(|i| {
            c2048[i % 24]
                .x
                .iter()
                .zip(&c2048[i % 24].y)
                .zip(&c2048[i % 24].z)
                .map(|((x, y), z)| [*x, *y, *z])
                .collect()
        })
        .collect();
    let (a, b): (Vec<&[[f32; 3]]>, Vec<&[[f32; 3]]>) = (
        pts[..200].iter().map(|p| p.as_slice()).collect(),
        pts[200..].iter().map(|p| p.as_slice()).collect(),
    );
    let jsd = per(1, || {
        std::hint::black_box(jsd_sets(&a, &b).unwrap());
    });
    println!(
        "| JSD 200 vs 200 clouds of 2048 pts, 1 core | {:.2} s |",
        jsd
    );
    let check = per(1, || {
        for m in &meshes {
            std::hint::black_box(check_flags(m));
        }
    }) / meshes.len() as f64;
    println!(
        "| mesh checks per mesh ({:.0} faces avg), 1 core | {:.1} ms |",
        meshes.iter().map(|m| m.num_triangles()).sum::<usize>() as f64 / meshes.len() as f64,
        check * 1e3
    );
    gpu_rows(&c2048);
}

/// GPU matrices: a 20 × 20 block of 2048-point clouds (the 24 bench clouds, overlapping),
/// timed after a warm-up block that compiles the pipelines.
fn gpu_rows(c2048: &[Cloud]) {
    let gpu = match shared_gpu() {
        Ok(g) => g,
        Err(e) => {
            println!("| GPU rows | skipped: {e} |");
            return;
        }
    };
    let none = |_: u64| {};
    let (g, r) = (&c2048[..20], &c2048[4..24]);
    let pairs_200 = (200 * 200 + 2 * 199 * 100) as f64;
    let mut total_200 = 0.0;
    for (kind, name) in [
        (PointDistance::Chamfer, "Chamfer"),
        (PointDistance::ApproxEmd, "approxmatch EMD"),
    ] {
        cloud_matrix_gpu(&gpu, &g[..2], &r[..2], false, kind, &none).unwrap();
        let t = Instant::now();
        cloud_matrix_gpu(&gpu, g, r, false, kind, &none).unwrap();
        let block = t.elapsed().as_secs_f64();
        let per_pair = block / 400.0;
        total_200 += per_pair * pairs_200;
        println!(
            "| {name} matrix 20 x 20 at 2048 pts on {} | {:.2} s ({:.2} ms per pair) -> 200 vs 200 (3 matrices, {pairs_200} pairs): {:.1} min |",
            gpu.info().name,
            block,
            per_pair * 1e3,
            per_pair * pairs_200 / 60.0
        );
    }
    println!(
        "| CD + EMD matrices 200 vs 200 on {}, extrapolated | {:.1} min |",
        gpu.info().name,
        total_200 / 60.0
    );
}
