//! Throughput of the model kernels of src/ops/{norm, trilinear, attention, loss, qem_loss} on the
//! current adapter: `cargo bench --bench ops`. One line per case: time per call and the
//! rate (GB/s of compulsory traffic, or GFLOP/s of the matmul-like work).
//! Options: QEMESH_BENCH_REPS (repetitions, default 5), QEMESH_BENCH_ONLY (comma-separated
//! section names, e.g. `attention`: group_norm, attention, trilinear, qem_loss, losses).
use std::time::Instant;

use qemesh::gpu::Gpu;
use qemesh::ops::{self, attention, loss, norm, ponq_head, qem_loss, trilinear};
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
    let only: Vec<String> = std::env::var("QEMESH_BENCH_ONLY")
        .map(|s| s.split(',').map(|x| x.trim().to_string()).collect())
        .unwrap_or_default();
    let run = |section: &str| only.is_empty() || only.iter().any(|o| section.contains(o.as_str()));

    if run("group_norm") {
        bench_group_norm(&gpu, reps);
    }

    if run("attention") {
        bench_attention(&gpu, reps);
    }

    if run("trilinear") {
        bench_trilinear(&gpu, reps);
    }

    if run("qem_loss") {
        bench_qem_loss(&gpu, reps);
    }

    if run("losses") {
        bench_losses(&gpu, reps);
    }
}

// GroupNorm [8, 32, 32³], 8 groups, affine.
fn bench_group_norm(gpu: &Gpu, reps: usize) {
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
        // what the kernels move: read x once for the one-pass statistics, once to
        // normalize, write y (the minimum is 2 passes: x read once, y written)
        report(
            "group_norm fwd [8,32,32^3]",
            s,
            (3 * n * 4) as f64,
            "GB/s (3 passes)",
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
}

// Attention at the U-Net's shapes: T = 512 (8³ latents) and 64 (4³), E = 32–128 with 4
// heads; B8 T512 E32 is the line earlier logs report, B16 T512 E64 unet_tiny's middle
// at the bench's batch 16, B1 T512 E32 and B1 T64 E64 its 8³ and 4³ levels at batch 1.
fn bench_attention(gpu: &Gpu, reps: usize) {
    let shapes = [
        (8, 512, 32, 4),
        (16, 512, 64, 4),
        (8, 512, 128, 4),
        (8, 64, 128, 4),
        // unet_tiny's attention at 8³ and 4³ as `qemesh sample --batch 1` runs it
        (1, 512, 32, 4),
        (1, 64, 64, 4),
    ];
    for (i, &(bt, t, e, h)) in shapes.iter().enumerate() {
        let seed = 5 + 4 * i as u64;
        let q = tensor(&gpu, &[bt, t, e], seed, -1.0, 1.0);
        let k = tensor(&gpu, &[bt, t, e], seed + 1, -1.0, 1.0);
        let v = tensor(&gpu, &[bt, t, e], seed + 2, -1.0, 1.0);
        let name = format!("B{bt} T{t} E{e} H{h}");
        // QKᵀ and PV: 2 · 2 · B · H · T² · Dh flops
        let fwd_flops = 4.0 * (bt * t * t * e) as f64;
        {
            let _g = no_grad();
            let s = time(&gpu, reps, || {
                attention::attention(&q, &k, &v, h).unwrap();
            });
            report(&format!("attention fwd {name}"), s, fwd_flops, "GFLOP/s");
        }
        let (qg, kg, vg) = (
            q.requires_grad_leaf(),
            k.requires_grad_leaf(),
            v.requires_grad_leaf(),
        );
        let go = tensor(&gpu, &[bt, t, e], seed + 3, -1.0, 1.0);
        let s = time(&gpu, reps, || {
            let o = attention::attention(&qg, &kg, &vg, h).unwrap();
            let l = ops::sum_all(&ops::mul(&o, &go).unwrap()).unwrap();
            l.backward().unwrap();
        });
        // backward recompute: QKᵀ twice, dO·Vᵀ twice, dq, dk, dv: 7 T²·Dh products vs 2
        report(
            &format!("attention fwd+bwd {name}"),
            s,
            fwd_flops * (2.0 + 7.0) / 2.0,
            "GFLOP/s",
        );
    }

    // Trilinear: latent [4, 8, 32³] sampled at 4 · 28672 points (the occupancy decoder's 7
    // taps of 4096 points).
}

fn bench_trilinear(gpu: &Gpu, reps: usize) {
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
}

// QEM loss at the training size: B = 8, N = 32, K = 2, 8192 samples per shape on a
// sphere of radius 0.6 (about 1500 active cells per shape, like a ShapeNet shape).
fn bench_qem_loss(gpu: &Gpu, reps: usize) {
    let (b, n, kk, per_shape) = (8, 32, 2, 8192);
    let h = 2.0 / n as f64;
    let mut rng = qemesh::geometry::rng::Rng::new(14);
    let (mut cells, mut pts, mut nrm) = (Vec::new(), Vec::new(), Vec::new());
    for bi in 0..b {
        let centre: [f64; 3] = std::array::from_fn(|_| rng.range(-0.2, 0.2));
        let mut shape: Vec<(u32, [f32; 3], [f32; 3])> = (0..per_shape)
            .map(|_| {
                let d: [f64; 3] = std::array::from_fn(|_| rng.normal());
                let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                let u = d.map(|x| x / len);
                let p: [f64; 3] = std::array::from_fn(|a| centre[a] + 0.6 * u[a]);
                let ijk = p.map(|x| (((x + 1.0) / h) as usize).min(n - 1));
                let cell = ((ijk[0] * n + ijk[1]) * n + ijk[2]) as u32;
                (cell, p.map(|x| x as f32), u.map(|x| x as f32))
            })
            .collect();
        shape.sort_by_key(|s| s.0);
        let mut start = 0;
        while start < shape.len() {
            let end = start
                + shape[start..]
                    .iter()
                    .take_while(|s| s.0 == shape[start].0)
                    .count();
            cells.push([
                bi as u32,
                shape[start].0,
                pts.len() as u32,
                (end - start) as u32,
            ]);
            for s in &shape[start..end] {
                pts.push(s.1);
                nrm.push(s.2);
            }
            start = end;
        }
    }
    let samples = qem_loss::QemSamples::upload(&gpu, b, n, &cells, &pts, &nrm).unwrap();
    let (v, nv, a) = {
        let _g = no_grad();
        (
            ponq_head::cell_points(&tensor(&gpu, &[b, 3 * kk, n, n, n], 15, -2.0, 2.0), kk)
                .unwrap(),
            ponq_head::unit_normals(&tensor(&gpu, &[b, 3 * kk, n, n, n], 16, -1.0, 1.0), kk)
                .unwrap(),
            ponq_head::cholesky_quadric(&tensor(&gpu, &[b, 6 * kk, n, n, n], 17, -1.0, 1.0), kk)
                .unwrap(),
        )
    };
    let what = format!(
        "qem_loss B{b} N{n} K{kk}, {} cells, {} samples",
        samples.num_cells(),
        samples.num_samples()
    );
    {
        let _g = no_grad();
        let s = time(&gpu, reps, || {
            qem_loss::qem_loss(&v, &nv, &a, kk, &samples).unwrap();
        });
        println!("{what} fwd: {:.2} ms", s * 1e3);
    }
    let (vg, ng, ag) = (
        v.requires_grad_leaf(),
        nv.requires_grad_leaf(),
        a.requires_grad_leaf(),
    );
    let wl = Tensor::from_slice(&gpu, &[4], &[100.0, 0.1, 0.1, 100.0]).unwrap();
    let s = time(&gpu, reps, || {
        let l = qem_loss::qem_loss(&vg, &ng, &ag, kk, &samples).unwrap();
        ops::sum_all(&ops::mul(&l, &wl).unwrap())
            .unwrap()
            .backward()
            .unwrap();
    });
    println!(
        "{what} fwd+bwd (incl. zero-filling the three dense gradients and the weighted sum): {:.2} ms",
        s * 1e3
    );
    // The share of the three zero-filled dense gradients the op's contract asks for.
    let s = time(&gpu, reps, || {
        for t in [&v, &nv, &a] {
            Tensor::zeros(&gpu, t.shape()).unwrap();
        }
    });
    println!(
        "{what}: zero-filling the three gradients alone: {:.2} ms",
        s * 1e3
    );
}

/// Losses over 4M elements.
fn bench_losses(gpu: &Gpu, reps: usize) {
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
