//! `cargo bench --bench prepare`: time per stage of `prepare` on ~10k-face meshes
//! (a subdivided procedural airplane, and the largest shared mesh subdivided once) at
//! 32^3, 64^3 and 128^3, one core. Prints a plain table (no criterion: one run of a
//! second-long pipeline needs no statistics beyond a few repetitions). Then the
//! outer-surface filter with shared probes against one winding number per probe, side by
//! side (alternating runs, best of 3, one thread); `-- --filter-only` prints only that.
use qemesh::data::prepare::{prepare_mesh, PrepareOptions, StageTimes};
use qemesh::data::synth::{generate, Category};
use qemesh::geometry::primitives::subdivide;
use qemesh::geometry::Mesh;
use std::path::PathBuf;

fn shared_mesh(name: &str) -> Option<Mesh> {
    let dirs = [
        std::env::var_os("QEMESH_SHARED_DATA").map(PathBuf::from),
        Some(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data/meshes")),
        Some(PathBuf::from("/work/shared/data/meshes")),
    ];
    let dir = dirs.into_iter().flatten().find(|d| d.is_dir())?;
    qemesh::geometry::io::load_mesh(&dir.join(name)).ok()
}

/// CPU time this thread has used (user + system, Linux /proc/thread-self/stat, in ns; the
/// kernel counts in ticks of 10 ms, USER_HZ = 100): on a shared, loaded machine it is close
/// to what the wall time would be on an idle core.
fn thread_cpu_ns() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/thread-self/stat").ok()?;
    // fields after the ")" that closes the command name: state is field 3, utime 14, stime 15
    let rest = &text[text.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?;
    Some(ticks * 10_000_000)
}

fn row(label: &str, mesh: &Mesh, n: usize, reps: usize) {
    let opts = PrepareOptions {
        resolution: n,
        ..Default::default()
    };
    let mut sum = StageTimes::default();
    let cpu0 = thread_cpu_ns();
    for r in 0..reps {
        let (_, t) = prepare_mesh(mesh.clone(), &format!("bench{r}"), "bench", None, &opts)
            .expect("prepare");
        sum.add(&t);
    }
    let cpu = match (cpu0, thread_cpu_ns()) {
        (Some(a), Some(b)) => format!("{:>8.1}", (b - a) as f64 / 1e6 / reps as f64),
        _ => format!("{:>8}", "-"),
    };
    let ms = |d: std::time::Duration| d.as_secs_f64() * 1000.0 / reps as f64;
    println!(
        "| {label:<28} | {:>6} | {n:>4}^3 | {:>8.1} | {:>8.1} | {:>8.1} | {:>8.1} | {:>8.1} | {:>8.1} | {:>8.1} | {cpu} |",
        mesh.num_triangles(),
        ms(sum.bvh),
        ms(sum.distance),
        ms(sum.winding),
        ms(sum.sampling),
        ms(sum.outer),
        ms(sum.targets),
        ms(sum.total()),
    );
}

fn filter_rows(shapes: &[(String, Mesh)]) {
    use qemesh::data::ground_truth::{
        outer_surface_mask, outer_surface_mask_per_probe, CONTACT_GAP,
    };
    println!("\n| outer-surface filter, one thread | faces | samples | per probe ms | shared ms | ratio | same |");
    println!("|---|---|---|---|---|---|---|");
    for (label, mesh) in shapes {
        let mut m = mesh.clone();
        qemesh::geometry::normalize::normalize_mesh(&mut m, 0.9);
        for count in [100_000, 400_000] {
            let s = qemesh::geometry::sample::sample_surface(
                &m,
                count,
                &mut qemesh::geometry::Rng::new(1),
            );
            let (mut best_a, mut best_b) = (f64::INFINITY, f64::INFINITY);
            let mut same = true;
            for _ in 0..3 {
                let t = std::time::Instant::now();
                let a = outer_surface_mask_per_probe(&m, &s, CONTACT_GAP);
                best_a = best_a.min(t.elapsed().as_secs_f64() * 1e3);
                let t = std::time::Instant::now();
                let b = outer_surface_mask(&m, &s, CONTACT_GAP, 1);
                best_b = best_b.min(t.elapsed().as_secs_f64() * 1e3);
                same &= a == b;
            }
            println!(
                "| {label} | {} | {count} | {best_a:.0} | {best_b:.0} | {:.2} | {same} |",
                m.num_triangles(),
                best_a / best_b
            );
        }
    }
}

fn main() {
    let filter_only = std::env::args().any(|a| a == "--filter-only");
    // 2 subdivisions of a 600-700 face airplane give ~10k faces
    let base = (0..200)
        .map(|s| generate(Category::Airplane, s))
        .find(|m| (600..700).contains(&m.num_triangles()));
    let synthetic = subdivide(&subdivide(
        &base.unwrap_or_else(|| generate(Category::Airplane, 0)),
    ));
    if !filter_only {
        println!("prepare, one core, ms per shape (mean of the repetitions); samples 100k*(N/32)^2, K = 4, 16384 occupancy points");
        println!("stage columns are wall time; 'cpu' is this thread's on-CPU time for the whole shape (robust to other load)");
        println!("| mesh                         |  faces |   grid |  bvh     | distance | winding  | sampling | outer    | targets  | total    | cpu      |");
        println!("|------------------------------|--------|--------|----------|----------|----------|----------|----------|----------|----------|----------|");
        for (n, reps) in [(32, 3), (64, 3), (128, 1)] {
            row("synthetic airplane, subdiv 2", &synthetic, n, reps);
        }
        match shared_mesh("teddy_vhacd.obj") {
            Some(m) => {
                let m = subdivide(&m);
                let mut normalized = m.clone();
                qemesh::geometry::normalize::normalize_mesh(&mut normalized, 0.9);
                let bvh = qemesh::geometry::bvh::Bvh::new(&normalized);
                for n in [64, 128] {
                    let grid = qemesh::geometry::Grid::new(n);
                    let (_, st) = qemesh::geometry::sdf::signed_distance_grid(
                        &bvh,
                        grid,
                        &Default::default(),
                    );
                    println!(
                        "teddy_vhacd subdiv 1 at {n}^3: {} corners in {} certified components signed with {} winding numbers; \
                         {} corners with their own ({} ambiguous components); {} of {} distance blocks skipped",
                        grid.num_corners(),
                        st.components,
                        st.component_samples,
                        st.individual_corners,
                        st.ambiguous_components,
                        st.skipped_blocks,
                        (n / 4 + 1).pow(3)
                    );
                }
                for (n, reps) in [(64, 3), (128, 1)] {
                    row("teddy_vhacd, subdiv 1", &m, n, reps);
                }
            }
            None => println!("(shared meshes not found: teddy_vhacd row skipped)"),
        }
    }
    let mut shapes = vec![("synthetic airplane, subdiv 2".to_string(), synthetic)];
    for (cat, seed) in [(Category::Chair, 0), (Category::Table, 44)] {
        shapes.push((format!("synthetic {cat} {seed}"), generate(cat, seed)));
    }
    if let Some(m) = shared_mesh("teddy_vhacd.obj") {
        shapes.push(("teddy_vhacd (shared)".to_string(), m));
    }
    filter_rows(&shapes);
}
