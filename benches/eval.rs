//! `cargo bench --bench eval`: the evaluation's CPU costs. Prints a plain table (no criterion:
//! the numbers are per pair / per shape averages over a few repetitions, enough to size runs).
//! - Chamfer, approxmatch EMD (2048 points) and exact EMD (256, 512 points) per pair, one core;
//! - the three CD + EMD matrices of an 8 vs 8 table on all cores, extrapolated to 200 vs 200;
//! - LFD features per shape and LFD distance per pair;
//! - JSD of 200 vs 200 clouds, mesh checks per mesh;
//! - on the wgpu adapter (lavapipe in CI): CD and approxmatch EMD matrices of a 20 × 20 block
//!   at 2048 points, per pair and extrapolated to the 200 vs 200 table's three matrices
//!   (only these with QEMESH_BENCH_GPU_ONLY=1).
//!
//! `-- --emd` prints only the approxmatch rows (per pair over four pairs, one core; the 8 vs 8
//! CD + EMD matrices); `-- --twin` (implies `--emd`) then runs benches/emd_twin.py, a plain
//! numpy approxmatch, on the same four pairs with one thread, three rounds alternating with
//! qemesh's timing, and prints the ratio of the best times (and of the CPU times) and the
//! largest relative difference between the two EMD values; `--python PATH` (python3).
use qemesh::data::synth::{generate, Category};
use qemesh::eval::distance::{approx_emd, chamfer, chamfer_with, exact_emd, Cloud, NearestSearch};
use qemesh::eval::lfd::{lfd_distance, lfd_features};
use qemesh::eval::matrix::{
    cloud_matrix, cloud_matrix_gpu, shared_gpu, worker_count, DistanceBackend, PointDistance,
};
use qemesh::eval::metrics::jsd_sets;
use qemesh::eval::quality::check_flags;
use qemesh::eval::shapes::{sample_mesh, CloudParams, Normalize};
use qemesh::geometry::Mesh;
use std::path::Path;
use std::time::Instant;

fn per(reps: usize, mut f: impl FnMut()) -> f64 {
    let t = Instant::now();
    for _ in 0..reps {
        f();
    }
    t.elapsed().as_secs_f64() / reps as f64
}

/// utime + stime of this process from /proc/self/stat (Linux; clock ticks of 1/100 s).
fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let rest = stat.rsplit_once(')')?.1;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

struct Args {
    emd_only: bool,
    twin: bool,
    python: String,
}

fn parse_args() -> Args {
    let mut a = Args {
        emd_only: false,
        twin: false,
        python: "python3".into(),
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        match flag.as_str() {
            "--emd" => a.emd_only = true,
            "--twin" => {
                a.emd_only = true;
                a.twin = true;
            }
            "--python" => {
                a.python = it
                    .next()
                    .unwrap_or_else(|| panic!("--python needs a value"))
            }
            // cargo bench passes --bench to harness = false targets
            "--bench" => {}
            other => panic!("unknown flag {other:?} (see benches/eval.rs)"),
        }
    }
    a
}

/// Pairs of the three matrices of a 200 vs 200 table (gen×ref whole, the two symmetric
/// ones above the diagonal).
const PAIRS_200: f64 = (200 * 200 + 2 * 199 * 100) as f64;

fn main() {
    let args = parse_args();
    let meshes = bench_meshes();
    let c2048 = sample_clouds(&meshes, 2048);
    if std::env::var_os("QEMESH_BENCH_GPU_ONLY").is_some() {
        println!("| measurement | value |");
        println!("|---|---|");
        gpu_rows(&c2048);
        return;
    }
    println!("| measurement | value |");
    println!("|---|---|");
    if args.emd_only {
        emd_rows(&c2048, &args);
        return;
    }
    chamfer_rows(&meshes, &c2048);
    emd_pair_rows(&meshes, &c2048);
    matrix_rows(&c2048);
    lfd_rows(&meshes);
    jsd_row(&c2048);
    mesh_check_row(&meshes);
    gpu_rows(&c2048);
}

/// 24 synthetic shapes, chairs and airplanes in turn.
fn bench_meshes() -> Vec<Mesh> {
    (0..24u64)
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
        .collect()
}

/// How the bench samples a mesh: `points` points, seed 0, the evaluation's unit frame.
fn params(points: usize) -> CloudParams {
    CloudParams {
        points,
        seed: 0,
        mesh_normalize: Normalize::Unit,
        cloud_normalize: Normalize::None,
        outer_surface: false,
    }
}

/// A cloud of `points` points on each mesh.
fn sample_clouds(meshes: &[Mesh], points: usize) -> Vec<Cloud> {
    meshes
        .iter()
        .enumerate()
        .map(|(i, m)| {
            Cloud::from_points(&sample_mesh(m, &format!("s{i}"), &params(points)).unwrap())
        })
        .collect()
}

/// Chamfer per pair at 2048 points (brute force and kd-tree), and both at 8192.
fn chamfer_rows(meshes: &[Mesh], c2048: &[Cloud]) {
    let cd = per(20, || {
        std::hint::black_box(chamfer(&c2048[0], &c2048[1]));
    });
    let cd_tree = per(20, || {
        std::hint::black_box(chamfer_with(&c2048[0], &c2048[1], NearestSearch::KdTree));
    });
    println!(
        "| Chamfer per pair, 2048 pts, 1 core (brute force; the kd-tree beside it) | {:.2} ms ({:.2} ms, {:.1}x) |",
        cd * 1e3,
        cd_tree * 1e3,
        cd_tree / cd
    );
    // Where the brute force stops paying: both at growing sizes (chamfer() switches to the
    // kd-tree above BRUTE_FORCE_MAX_PAIRS, here forced either way).
    let big = sample_clouds(&meshes[..2], 8192);
    let (a8, b8) = (&big[0], &big[1]);
    let brute_8k = per(2, || {
        std::hint::black_box(chamfer_with(a8, b8, NearestSearch::BruteForce));
    });
    let tree_8k = per(2, || {
        std::hint::black_box(chamfer_with(a8, b8, NearestSearch::KdTree));
    });
    println!(
        "| Chamfer per pair, 8192 pts, 1 core: brute force / kd-tree | {:.1} / {:.1} ms |",
        brute_8k * 1e3,
        tree_8k * 1e3
    );
}

/// approxmatch EMD per pair at 2048 points, exact EMD at 256 and 512.
fn emd_pair_rows(meshes: &[Mesh], c2048: &[Cloud]) {
    let emd = per(3, || {
        std::hint::black_box(approx_emd(&c2048[0], &c2048[1]).unwrap());
    });
    println!(
        "| approxmatch EMD per pair, 2048 pts, 1 core | {:.1} ms |",
        emd * 1e3
    );
    for n in [256, 512] {
        let c = sample_clouds(meshes, n);
        let e = per(2, || {
            std::hint::black_box(exact_emd(&c[0], &c[1]).unwrap());
        });
        println!(
            "| exact EMD per pair, {n} pts, 1 core | {:.1} ms |",
            e * 1e3
        );
    }
}

/// The three CD and EMD matrices of 8 vs 8 on all cores, extrapolated to 200 vs 200.
fn matrix_rows(c2048: &[Cloud]) {
    let (g, r) = (&c2048[..8], &c2048[8..16]);
    let none = |_: u64| {};
    let t = Instant::now();
    let mut split = [0.0; 2];
    for (i, kind) in [PointDistance::Chamfer, PointDistance::ApproxEmd]
        .into_iter()
        .enumerate()
    {
        let t_kind = Instant::now();
        cloud_matrix(g, r, false, kind, DistanceBackend::Cpu, &none).unwrap();
        cloud_matrix(g, g, true, kind, DistanceBackend::Cpu, &none).unwrap();
        cloud_matrix(r, r, true, kind, DistanceBackend::Cpu, &none).unwrap();
        split[i] = t_kind.elapsed().as_secs_f64();
    }
    let pairs = (8 * 8 + 2 * 28) as f64;
    let per_pair = t.elapsed().as_secs_f64() / pairs;
    println!(
        "| CD + EMD matrices 8 vs 8 on {} threads | {:.1} s ({:.1} ms per pair: CD {:.1}, EMD {:.1}) -> 200 vs 200: {:.0} min |",
        worker_count(),
        t.elapsed().as_secs_f64(),
        per_pair * 1e3,
        split[0] / pairs * 1e3,
        split[1] / pairs * 1e3,
        per_pair * PAIRS_200 / 60.0
    );
}

/// LFD features per shape and distance per pair, and the 200 vs 200 estimate from them.
fn lfd_rows(meshes: &[Mesh]) {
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
        (400.0 * per_shape + PAIRS_200 * lfd) / worker_count() as f64 / 60.0
    );
}

/// JSD of 200 vs 200 clouds (the 24 clouds repeated).
fn jsd_row(c2048: &[Cloud]) {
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
}

/// The exact mesh checks per mesh.
fn mesh_check_row(meshes: &[Mesh]) {
    let check = per(1, || {
        for m in meshes {
            std::hint::black_box(check_flags(m));
        }
    }) / meshes.len() as f64;
    println!(
        "| mesh checks per mesh ({:.0} faces avg), 1 core | {:.1} ms |",
        meshes.iter().map(|m| m.num_triangles()).sum::<usize>() as f64 / meshes.len() as f64,
        check * 1e3
    );
}

/// The four pairs the approxmatch rows and the numpy twin time.
const EMD_PAIRS: [(usize, usize); 4] = [(0, 1), (2, 3), (4, 9), (10, 17)];

/// approxmatch per pair on one core (wall and process CPU time), the 8 vs 8 CD + EMD
/// matrices on all cores, and with `--twin` the numpy twin on the same pairs.
fn emd_rows(c2048: &[Cloud], args: &Args) {
    let reps = 5;
    // mean wall and CPU time per pair, the best wall time of each pair (averaged over the
    // pairs: the steadier figure on a shared machine) and the values
    let time_pairs = || -> (f64, f64, f64, Vec<f64>) {
        let (t, cpu) = (Instant::now(), process_cpu_seconds());
        let (mut values, mut best) = (Vec::new(), 0.0);
        for &(i, j) in &EMD_PAIRS {
            let mut fastest = f64::INFINITY;
            for _ in 0..reps {
                let t = Instant::now();
                values.push(approx_emd(&c2048[i], &c2048[j]).unwrap());
                fastest = fastest.min(t.elapsed().as_secs_f64());
            }
            best += fastest / EMD_PAIRS.len() as f64;
        }
        let count = (EMD_PAIRS.len() * reps) as f64;
        let cpu = process_cpu_seconds()
            .zip(cpu)
            .map_or(f64::NAN, |(b, a)| b - a);
        (t.elapsed().as_secs_f64() / count, cpu / count, best, values)
    };
    let (wall, cpu, best, values) = time_pairs();
    println!(
        "| approxmatch EMD per pair, 2048 pts, 1 core (4 pairs x {reps}) | {:.1} ms ({:.1} ms CPU, best {:.1} ms) |",
        wall * 1e3,
        cpu * 1e3,
        best * 1e3
    );
    // the three matrices of an 8 vs 8 table, CD then EMD, wall and CPU time (all threads)
    let (g, r) = (&c2048[..8], &c2048[8..16]);
    let none = |_: u64| {};
    let pairs = (8 * 8 + 2 * 28) as f64;
    let pairs_200 = (200 * 200 + 2 * 199 * 100) as f64;
    let mut total = (0.0, 0.0);
    for (kind, name) in [
        (PointDistance::Chamfer, "CD"),
        (PointDistance::ApproxEmd, "EMD"),
    ] {
        let (t, cpu) = (Instant::now(), process_cpu_seconds());
        cloud_matrix(g, r, false, kind, DistanceBackend::Cpu, &none).unwrap();
        cloud_matrix(g, g, true, kind, DistanceBackend::Cpu, &none).unwrap();
        cloud_matrix(r, r, true, kind, DistanceBackend::Cpu, &none).unwrap();
        let wall = t.elapsed().as_secs_f64();
        let cpu = process_cpu_seconds()
            .zip(cpu)
            .map_or(f64::NAN, |(b, a)| b - a);
        total = (total.0 + wall, total.1 + cpu);
        println!(
            "| {name} matrices 8 vs 8 on {} threads | {:.2} s ({:.1} ms CPU per pair) |",
            worker_count(),
            wall,
            cpu / pairs * 1e3
        );
    }
    println!(
        "| CD + EMD matrices 8 vs 8 on {} threads | {:.1} s ({:.1} ms per pair) -> 200 vs 200: {:.0} min ({:.0} min at the CPU time per pair they took, on {} free cores) |",
        worker_count(),
        total.0,
        total.0 / pairs * 1e3,
        total.0 / pairs * pairs_200 / 60.0,
        total.1 / pairs * pairs_200 / worker_count() as f64 / 60.0,
        worker_count()
    );
    if !args.twin {
        return;
    }
    let dir = std::env::temp_dir().join(format!("qemesh-emd-twin-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut files = Vec::new();
    for &(i, j) in &EMD_PAIRS {
        for k in [i, j] {
            let c = &c2048[k];
            let pts: Vec<[f32; 3]> = (0..c.len()).map(|p| c.point(p)).collect();
            let path = dir.join(format!("cloud{k}.npy"));
            qemesh::eval::npy::write_points(&path, &pts).unwrap();
            files.push(path);
        }
    }
    // The machine is shared and its load changes from second to second: alternate qemesh
    // and the twin for a few rounds and compare the best of each (and the CPU time summed).
    let rounds = 3;
    let (mut ours_best, mut ours_cpu) = (best, cpu);
    let (mut twin_best, mut twin_cpu, mut twin_report) = (f64::INFINITY, 0.0, None);
    for round in 0..rounds {
        let twin = match run_twin(&args.python, &files) {
            Ok(t) => t,
            Err(e) => {
                println!("| numpy twin | skipped: {e} |");
                std::fs::remove_dir_all(&dir).unwrap();
                return;
            }
        };
        twin_best = twin_best.min(twin.ms_per_pair);
        twin_cpu += twin.cpu_ms_per_pair / rounds as f64;
        twin_report = Some(twin);
        if round + 1 < rounds {
            let (_, cpu, best, _) = time_pairs();
            ours_best = ours_best.min(best);
            ours_cpu += cpu;
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
    let twin = twin_report.unwrap();
    let ours_cpu = ours_cpu / rounds as f64;
    let worst = EMD_PAIRS
        .iter()
        .enumerate()
        .map(|(k, _)| ((values[k * reps] - twin.emd[k]) / twin.emd[k]).abs())
        .fold(0.0f64, f64::max);
    println!(
        "| numpy {} approxmatch (benches/emd_twin.py, {} thread), same 4 pairs, best of {rounds} rounds alternating with qemesh | {:.0} ms per pair ({:.0} ms CPU) against qemesh's {:.1} ms ({:.1} ms CPU): qemesh {:.1}x faster ({:.1}x per CPU-second); EMD values within {:.1e} relative |",
        twin.numpy,
        twin.threads,
        twin_best,
        twin_cpu,
        ours_best * 1e3,
        ours_cpu * 1e3,
        twin_best / (ours_best * 1e3),
        twin_cpu / (ours_cpu * 1e3),
        worst
    );
}

/// What benches/emd_twin.py reports on its last line (`twin: {json}`).
#[derive(serde::Deserialize)]
struct TwinReport {
    ms_per_pair: f64,
    cpu_ms_per_pair: f64,
    emd: Vec<f64>,
    numpy: String,
    threads: usize,
}

fn run_twin(python: &str, files: &[std::path::PathBuf]) -> Result<TwinReport, String> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/emd_twin.py");
    let out = std::process::Command::new(python)
        .arg(&script)
        .args(files)
        .args(["--threads", "1"])
        .output()
        .map_err(|e| format!("{python}: {e}"))?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    if !out.status.success() {
        return Err(format!(
            "{} failed: {}",
            script.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    let line = stdout
        .lines()
        .find_map(|l| l.strip_prefix("twin: "))
        .ok_or_else(|| format!("{}: no `twin:` line", script.display()))?;
    serde_json::from_str(line).map_err(|e| format!("twin report {line:?}: {e}"))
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
