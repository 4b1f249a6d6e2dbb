//! Throughput of the model kernels of src/ops/{norm, trilinear, attention, loss} on the
//! current adapter: `cargo bench --bench ops`. One line per case: time per call and the
//! rate (GB/s of compulsory traffic, or GFLOP/s of the matmul-like work).
use std::time::Instant;

use qemesh::gpu::Gpu;
use qemesh::ops::{self, attention, loss, norm, trilinear};
use qemesh::tensor::{no_grad, Tensor};
use qemesh::testing::random_vec;

/// Process CPU seconds (user + system) so far, from /proc/self/stat; None off Linux.
fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let fields: Vec<&str> = stat.rsplit(')').next()?.split_whitespace().collect();
    let ticks = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0) // USER_HZ
}

/// Seconds per call of `f`: the fastest of `reps` synced calls after a warm-up call that
/// builds the pipelines (the minimum, because the CI-kind machine is shared). Also prints
/// the mean CPU seconds per call of the whole process (on lavapipe the kernels run on this
/// process's threads), which other load on the machine does not inflate.
fn time(gpu: &Gpu, reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    gpu.sync().unwrap();
    let cpu0 = cpu_seconds();
    let best = (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            gpu.sync().unwrap();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min);
    if let (Some(a), Some(b)) = (cpu0, cpu_seconds()) {
        print!("[cpu {:.1} ms/call] ", (b - a) / reps as f64 * 1e3);
    }
    best
}

fn tensor(gpu: &Gpu, shape: &[usize], seed: u64, lo: f32, hi: f32) -> Tensor {
    let n = shape.iter().product();
    Tensor::from_slice(gpu, shape, &random_vec(seed, n, lo, hi)).unwrap()
}

fn report(what: &str, secs: f64, amount: f64, unit: &str) {
    println!(
        "{what}: {:.2} ms, {:.2} {unit}",
        secs * 1e3,
        amount / secs / 1e9
    );
}

fn main() {
    let gpu = Gpu::new().unwrap_or_else(|e| panic!("{e}"));
    println!(
        "adapter: {} ({:?}, {:?})",
        gpu.info().name,
        gpu.info().backend,
        gpu.info().device_type
    );
    let reps = std::env::var("QEMESH_BENCH_REPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);

    // GroupNorm [8, 32, 32³], 8 groups, affine.
    let shape = [8, 32, 32, 32, 32];
    let n: usize = shape.iter().product();
    let x = tensor(&gpu, &shape, 1, -1.0, 1.0);
    let w = tensor(&gpu, &[32], 2, 0.5, 1.5);
    let b = tensor(&gpu, &[32], 3, -0.5, 0.5);
    {
        let _g = no_grad();
        let s = time(&gpu, reps, || {
            norm::group_norm(&x, 8, Some(&w), Some(&b), 1e-5).unwrap();
        });
        // compulsory: read x twice for the two-pass statistics, once to normalize, write y
        report(
            "group_norm fwd [8,32,32^3]",
            s,
            (4 * n * 4) as f64,
            "GB/s (4 passes)",
        );
    }
    let xg = x.requires_grad_leaf();
    let wg = w.requires_grad_leaf();
    let bg = b.requires_grad_leaf();
    let up = tensor(&gpu, &shape, 4, -1.0, 1.0);
    let s = time(&gpu, reps, || {
        let y = norm::group_norm(&xg, 8, Some(&wg), Some(&bg), 1e-5).unwrap();
        let l = ops::sum_all(&ops::mul(&y, &up).unwrap()).unwrap();
        l.backward().unwrap();
    });
    println!(
        "group_norm fwd+bwd [8,32,32^3] (incl. the mul + sum_all of the test loss): {:.2} ms",
        s * 1e3
    );

    // Attention T = 512, E = 32, 4 heads, B = 8.
    let (bt, t, e, h) = (8, 512, 32, 4);
    let q = tensor(&gpu, &[bt, t, e], 5, -1.0, 1.0);
    let k = tensor(&gpu, &[bt, t, e], 6, -1.0, 1.0);
    let v = tensor(&gpu, &[bt, t, e], 7, -1.0, 1.0);
    // QKᵀ and PV: 2 · 2 · B · H · T² · Dh flops
    let fwd_flops = 4.0 * (bt * t * t * e) as f64;
    {
        let _g = no_grad();
        let s = time(&gpu, reps, || {
            attention::attention(&q, &k, &v, h).unwrap();
        });
        report("attention fwd B8 T512 E32 H4", s, fwd_flops, "GFLOP/s");
    }
    let (qg, kg, vg) = (
        q.requires_grad_leaf(),
        k.requires_grad_leaf(),
        v.requires_grad_leaf(),
    );
    let go = tensor(&gpu, &[bt, t, e], 8, -1.0, 1.0);
    let s = time(&gpu, reps, || {
        let o = attention::attention(&qg, &kg, &vg, h).unwrap();
        let l = ops::sum_all(&ops::mul(&o, &go).unwrap()).unwrap();
        l.backward().unwrap();
    });
    // backward recompute: QKᵀ twice, dO·Vᵀ twice, dq, dk, dv: 7 T²·Dh products vs 2
    report(
        "attention fwd+bwd B8 T512 E32 H4",
        s,
        fwd_flops * (2.0 + 7.0) / 2.0,
        "GFLOP/s",
    );

    // Trilinear: latent [4, 8, 32³] sampled at 4 · 28672 points (the occupancy decoder's 7
    // taps of 4096 points).
    let grid = tensor(&gpu, &[4, 8, 32, 32, 32], 9, -1.0, 1.0);
    let p = 7 * 4096;
    let pts = tensor(&gpu, &[4, p, 3], 10, -1.0, 1.0);
    {
        let _g = no_grad();
        let s = time(&gpu, reps, || {
            trilinear::trilinear(&grid, &pts).unwrap();
        });
        let samples = (4 * p * 8) as f64;
        println!(
            "trilinear fwd 4x{p} points, C8, 32^3: {:.2} ms, {:.1} M samples/s",
            s * 1e3,
            samples / s / 1e6
        );
    }
    let gg = grid.requires_grad_leaf();
    let gup = tensor(&gpu, &[4, p, 8], 11, -1.0, 1.0);
    let s = time(&gpu, reps, || {
        let y = trilinear::trilinear(&gg, &pts).unwrap();
        let l = ops::sum_all(&ops::mul(&y, &gup).unwrap()).unwrap();
        l.backward().unwrap();
    });
    println!(
        "trilinear fwd+bwd (grid grad, auto scatter): {:.2} ms",
        s * 1e3
    );

    // Losses over 4M elements.
    let m = 1 << 22;
    let a = tensor(&gpu, &[m], 12, -1.0, 1.0);
    let bb = tensor(&gpu, &[m], 13, 0.0, 1.0);
    let _g = no_grad();
    for kind in [loss::Loss::Mse, loss::Loss::BceWithLogits] {
        let s = time(&gpu, reps, || {
            loss::weighted_loss(kind, &a, &bb, None).unwrap();
        });
        report(&format!("{kind:?} over 4M"), s, (2 * m * 4) as f64, "GB/s");
    }
}
