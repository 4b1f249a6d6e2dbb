//! Extraction bench (harness = false): Delaunay throughput, then the remesh sweep over
//! the shared real meshes and synthetic shapes, printed as a table.
//!
//! cargo bench --bench extract -- [--delaunay-only | --sweep-only] [--delaunay-case uniform|grid]
//!     [--delaunay-points FILE.npy]   (only that Delaunay; see benches/cgal_delaunay.py)
//!     [--res 32,64,128]
//!     [--synthetic N] [--real-limit N] [--only NAME[,NAME]] [--repeat N] [--k 4] [--lite]
//!     [--no-outside-seeding] [--lloyd 3]
//! Timings: wall ms per stage (the machine may be shared) and the extraction thread's CPU ms.
use glam::DVec3;
use qemesh::data::remesh::{remesh_normalized, RemeshOptions};
use qemesh::geometry::io::load_mesh;
use qemesh::geometry::normalize::normalize_mesh;
use qemesh::geometry::{Mesh, Rng};
use qemesh::ponq::check::check_mesh;
use qemesh::ponq::extract::{extract, extract_lite, thread_cpu_ns};
use qemesh::ponq::metrics::{metrics_against, points_chamfer, MetricOptions};
use qemesh::ponq::predicates::delaunay::Delaunay;
use std::path::PathBuf;
use std::time::Instant;

fn shared_meshes_dir() -> Option<PathBuf> {
    let cands = [
        std::env::var("QEMESH_SHARED_DATA").ok().map(PathBuf::from),
        Some(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data/meshes")),
        Some(PathBuf::from("/work/shared/data/meshes")),
    ];
    cands.into_iter().flatten().find(|p| p.is_dir())
}

fn delaunay_bench(which: &str) {
    println!("## Delaunay throughput (single thread)");
    let mut rng = Rng::new(1);
    let uniform: Vec<DVec3> = (0..1_000_000)
        .map(|_| DVec3::new(rng.f64(), rng.f64(), rng.f64()))
        .collect();
    let mut grid = Vec::new();
    for i in 0..100 {
        for j in 0..100 {
            for k in 0..100 {
                grid.push(DVec3::new(i as f64, j as f64, k as f64));
            }
        }
    }
    for (name, pts) in [
        ("uniform random 1M", &uniform),
        ("grid 100^3 (cospherical)", &grid),
    ] {
        // `--delaunay-case uniform|grid` runs one of the two (e.g. under a profiler)
        if !(which == "both" || name.starts_with(which)) {
            continue;
        }
        let t = Instant::now();
        let c0 = thread_cpu_ns();
        let d = Delaunay::build(pts, 7);
        let s = t.elapsed().as_secs_f64();
        let cpu = c0
            .and_then(|c0| thread_cpu_ns().map(|c1| (c1 - c0) as f64 * 1e-9))
            .unwrap_or(f64::NAN);
        println!(
            "{name}: {} tets; wall {:.2} s = {:.2} M points/s; thread CPU {:.2} s = {:.2} M points/s",
            d.tets.len(),
            s,
            pts.len() as f64 / s / 1e6,
            cpu,
            pts.len() as f64 / cpu / 1e6
        );
    }
}

/// Delaunay of the points in an N×3 `.npy` file (what benches/cgal_delaunay.py writes,
/// so that CGAL and this crate triangulate the same points in one run).
fn delaunay_points_bench(path: &std::path::Path) {
    let pts: Vec<DVec3> = match qemesh::eval::npy::read_points(path) {
        Ok(p) => p
            .iter()
            .map(|q| DVec3::new(q[0] as f64, q[1] as f64, q[2] as f64))
            .collect(),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    };
    let c0 = thread_cpu_ns();
    let t = Instant::now();
    let d = Delaunay::build(&pts, 7);
    let s = t.elapsed().as_secs_f64();
    let cpu = c0
        .and_then(|c0| thread_cpu_ns().map(|c1| (c1 - c0) as f64 * 1e-9))
        .unwrap_or(s);
    println!(
        "qemesh Delaunay {}: {} tets, wall {s:.2} s, thread CPU {cpu:.2} s = {:.3} M points/s",
        path.display(),
        d.tets.len(),
        pts.len() as f64 / cpu / 1e6
    );
}

/// The remesh sweep's settings (flags of `cargo bench --bench extract -- ...`).
struct Sweep {
    res: Vec<usize>,
    synthetic: usize,
    real_limit: usize,
    lloyd: usize,
    k: usize,
    /// `--repeat N`: extract each shape's PoNQ N more times and print the best wall ms per
    /// stage (steadier than one run on a shared machine; the CPU clock ticks in 4 ms)
    repeat: usize,
    lite: bool,
    seed_outside: bool,
    /// `--only a,b` keeps the named shapes of the sweep (e.g. to re-check failures)
    only: Option<String>,
}

/// One resolution's row of the summary.
#[derive(Default)]
struct ResSummary {
    count: usize,
    ok: usize,
    within2x: usize,
    ms_sum: f64,
    cpu_sum: f64,
    cd_sum: f64,
    cdp_sum: f64,
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let value = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1).cloned())
    };
    let has = |flag: &str| args.iter().any(|a| a == flag);
    if let Some(path) = value("--delaunay-points") {
        delaunay_points_bench(std::path::Path::new(&path));
        return;
    }
    if !has("--sweep-only") {
        delaunay_bench(&value("--delaunay-case").unwrap_or("both".into()));
    }
    if has("--delaunay-only") {
        return;
    }
    let sweep = Sweep {
        res: value("--res")
            .unwrap_or("32,64,128".into())
            .split(',')
            .filter_map(|s| s.parse().ok())
            .collect(),
        synthetic: value("--synthetic")
            .and_then(|s| s.parse().ok())
            .unwrap_or(50),
        real_limit: value("--real-limit")
            .and_then(|s| s.parse().ok())
            .unwrap_or(usize::MAX),
        lloyd: value("--lloyd").and_then(|s| s.parse().ok()).unwrap_or(3),
        k: value("--k").and_then(|s| s.parse().ok()).unwrap_or(4),
        repeat: value("--repeat").and_then(|s| s.parse().ok()).unwrap_or(0),
        lite: has("--lite"),
        seed_outside: !has("--no-outside-seeding"),
        only: value("--only"),
    };
    remesh_sweep(&sweep);
}

/// The sweep's shapes: the shared real meshes (up to `real_limit`), then `synthetic`
/// procedural ones, less those `--only` leaves out.
fn sweep_shapes(sweep: &Sweep) -> Vec<(String, Mesh)> {
    let mut shapes: Vec<(String, Mesh)> = Vec::new();
    match shared_meshes_dir() {
        Some(dir) => {
            let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
                .unwrap()
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|e| e == "obj"))
                .collect();
            files.sort();
            for f in files.into_iter().take(sweep.real_limit) {
                match load_mesh(&f) {
                    Ok(m) => {
                        shapes.push((f.file_stem().unwrap().to_string_lossy().into_owned(), m))
                    }
                    Err(e) => println!("skip {}: {e}", f.display()),
                }
            }
        }
        None => println!("shared meshes not found (set QEMESH_SHARED_DATA): real meshes skipped"),
    }
    use qemesh::data::synth::{generate, Category};
    for s in 0..sweep.synthetic {
        let cat = Category::ALL[s % Category::ALL.len()];
        shapes.push((format!("synth-{}-{s}", cat.name()), generate(cat, s as u64)));
    }
    if let Some(only) = &sweep.only {
        let names: Vec<&str> = only.split(',').collect();
        shapes.retain(|(name, _)| names.contains(&name.as_str()));
    }
    shapes
}

/// Remesh every shape at every resolution: a table row per (shape, resolution), then the
/// summary per resolution.
fn remesh_sweep(sweep: &Sweep) {
    let shapes = sweep_shapes(sweep);
    let k = sweep.k;
    println!("\n## Remesh sweep (K = {k}, {} shapes; CD squared summed both ways, [-1,1] frame, 100k samples; F at 0.02)", shapes.len());
    println!("| mesh | res | points | faces | comps | closed | manifold | self-int | CD | CD PoNQ pts | NC | F | filter ms | fit ms | delaunay | costs | labels | maxflow | repair | output | extract ms | extract CPU ms |");
    println!("(delaunay … output: the extracting thread's CPU ms per stage)");
    println!(
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
    );
    let mut summary: Vec<(usize, ResSummary)> = Vec::new();
    for &n in &sweep.res {
        let mut sum = ResSummary::default();
        for (name, mesh) in &shapes {
            remesh_row(sweep, name, mesh, n, &mut sum);
        }
        let ResSummary {
            ok,
            count,
            within2x,
            ..
        } = sum;
        println!(
            "<!-- res {n}: {ok}/{count} valid, {within2x}/{count} CD within 2x of PoNQ points -->"
        );
        summary.push((n, sum));
    }
    println!("\n## Summary");
    println!("| res | shapes | closed+manifold+no self-int+outward | CD ≤ 2× PoNQ points' | mean extract CPU ms | mean extract wall ms | mean CD | mean CD PoNQ points |");
    println!("|---|---|---|---|---|---|---|---|");
    for (n, s) in summary {
        let mean = |v: f64| v / s.count.max(1) as f64;
        let (count, ok, w2) = (s.count, s.ok, s.within2x);
        let (cpu, ms, cd, cdp) = (
            mean(s.cpu_sum),
            mean(s.ms_sum),
            mean(s.cd_sum),
            mean(s.cdp_sum),
        );
        println!("| {n} | {count} | {ok}/{count} | {w2}/{count} | {cpu:.0} | {ms:.0} | {cd:.3e} | {cdp:.3e} |");
    }
}

/// Remesh one shape at resolution `n`: print its row (and with `--repeat` its best stage
/// times) and add it to the resolution's summary.
fn remesh_row(sweep: &Sweep, name: &str, mesh: &Mesh, n: usize, sum: &mut ResSummary) {
    let mut m = mesh.clone();
    normalize_mesh(&mut m, 0.9);
    let opts = RemeshOptions {
        grid_n: n,
        k: sweep.k,
        lite: sweep.lite,
        fit: qemesh::ponq::fit::FitOptions {
            lloyd_iterations: sweep.lloyd,
            ..Default::default()
        },
        extract: qemesh::ponq::extract::ExtractOptions {
            seed_outside: sweep.seed_outside,
            ..Default::default()
        },
        ..Default::default()
    };
    let r = remesh_normalized(&m, &opts);
    let cpu_ms = r.stats.cpu_ms.unwrap_or(f64::NAN);
    let c = check_mesh(&r.mesh);
    let ref_samples = r.reference(100_000);
    let met = metrics_against(&ref_samples, &r.mesh, &MetricOptions::default(), 11);
    let cdp = points_chamfer(&r.ponq.points, &ref_samples);
    let s = &r.stats;
    let valid = c.is_valid_solid();
    println!(
        "| {name} | {n} | {} | {} | {} | {} | {} | {} | {:.3e} | {:.3e} | {:.3} | {:.3} | {:.0} | {:.0} | {:.0} | {:.0} | {:.0} | {:.0} | {:.0} | {:.0} | {:.0} | {:.0} |",
        s.points, c.faces, c.components, c.closed, c.edge_manifold && c.vertex_manifold, c.intersecting_pairs, met.chamfer, cdp, met.normal_consistency, met.f_score, r.ms_filter, r.ms_fit, s.cpu_ms_stages[0], s.cpu_ms_stages[1], s.cpu_ms_stages[2], s.cpu_ms_stages[3], s.cpu_ms_stages[4], s.cpu_ms_stages[5], s.ms_total(), cpu_ms
    );
    if sweep.repeat > 0 {
        print_best_of_repeats(sweep.repeat, name, n, &r.ponq, &opts);
    }
    sum.count += 1;
    sum.ok += valid as usize;
    sum.within2x += (met.chamfer <= 2.0 * cdp) as usize;
    sum.ms_sum += s.ms_total();
    sum.cpu_sum += cpu_ms;
    sum.cd_sum += met.chamfer;
    sum.cdp_sum += cdp;
}

/// Extract `ponq` `repeat` more times and print the best wall ms of each stage.
fn print_best_of_repeats(
    repeat: usize,
    name: &str,
    n: usize,
    ponq: &qemesh::ponq::Ponq,
    opts: &RemeshOptions,
) {
    let mut best = [f64::INFINITY; 7];
    for _ in 0..repeat {
        let (_, t) = if opts.lite {
            extract_lite(ponq, &opts.extract)
        } else {
            extract(ponq, &opts.extract)
        };
        let stages = [
            t.ms_delaunay,
            t.ms_costs,
            t.ms_labels,
            t.ms_maxflow,
            t.ms_repair,
            t.ms_output,
            t.ms_total(),
        ];
        for (b, x) in best.iter_mut().zip(stages) {
            *b = b.min(x);
        }
    }
    println!(
        "<!-- {name} {n}: best of {repeat} wall ms: delaunay {:.1}, costs {:.1}, labels {:.1}, maxflow {:.1}, repair {:.1}, output {:.1}, total {:.1} -->",
        best[0], best[1], best[2], best[3], best[4], best[5], best[6]
    );
}
