//! Trilinear sampling: the axis order and cell-centre alignment against a hand-computed
//! asymmetric grid, clamp-to-edge borders, a batched CPU reference, the grid gradient's two
//! scatter variants (float atomics and compare-exchange) under heavy contention, and
//! gradients vs finite differences.
use qemesh::ops::trilinear::{trilinear, trilinear_with, Scatter};
use qemesh::tensor::Tensor;
use qemesh::testing::{assert_close, gpu, grad_check, random_vec, GradCheck};

/// Coordinate in [-1, 1] of continuous index `u` along an axis of `n` cells.
fn coord(u: f32, n: usize) -> f32 {
    (u + 0.5) / n as f32 * 2.0 - 1.0
}

/// f64 reference: grid [B, C, X, Y, Z], points [B, P, 3] -> [B, P, C].
fn cpu_sample(grid: &[f32], gs: [usize; 5], points: &[f32]) -> Vec<f32> {
    let [b, c, x, y, z] = gs;
    let p = points.len() / (3 * b);
    let dims = [x, y, z];
    let mut out = Vec::with_capacity(b * p * c);
    for bi in 0..b {
        for pi in 0..p {
            let pt = &points[(bi * p + pi) * 3..][..3];
            let mut lo = [0usize; 3];
            let mut hi = [0usize; 3];
            let mut t = [0f64; 3];
            for a in 0..3 {
                let n = dims[a] as f64;
                let u = ((pt[a] as f64 + 1.0) * 0.5 * n - 0.5).clamp(0.0, n - 1.0);
                lo[a] = (u.floor() as usize).min(dims[a] - 1);
                hi[a] = (lo[a] + 1).min(dims[a] - 1);
                t[a] = u - lo[a] as f64;
            }
            for ch in 0..c {
                let mut acc = 0.0f64;
                for k in 0..8 {
                    let pick = |a: usize| (k >> (2 - a)) & 1;
                    let mut w = 1.0;
                    let mut idx = [0usize; 3];
                    for a in 0..3 {
                        let hi_side = pick(a) == 1;
                        idx[a] = if hi_side { hi[a] } else { lo[a] };
                        w *= if hi_side { t[a] } else { 1.0 - t[a] };
                    }
                    let flat = (((bi * c + ch) * x + idx[0]) * y + idx[1]) * z + idx[2];
                    acc += w * grid[flat] as f64;
                }
                out.push(acc as f32);
            }
        }
    }
    out
}

#[test]
fn hand_computed_asymmetric_grid() {
    // X, Y, Z = 2, 3, 4 with f = 100 x + 10 y + z at integer index (x, y, z). Any swapped
    // or mirrored axis changes these values (and most would read out of the 2×3×4 shape).
    let (nx, ny, nz) = (2, 3, 4);
    let mut grid = Vec::new();
    for x in 0..nx {
        for y in 0..ny {
            for z in 0..nz {
                grid.push((100 * x + 10 * y + z) as f32);
            }
        }
    }
    let at = |u: f32, v: f32, w: f32| [coord(u, nx), coord(v, ny), coord(w, nz)];
    let cases: Vec<([f32; 3], f32)> = vec![
        // cell centres sample their own value exactly
        (at(0.0, 0.0, 0.0), 0.0),
        (at(1.0, 2.0, 3.0), 123.0),
        (at(0.0, 2.0, 1.0), 21.0),
        // between centres: f is linear, so the trilinear value is f at the index
        (at(0.25, 1.5, 2.75), 25.0 + 15.0 + 2.75),
        (at(0.5, 0.1, 0.6), 50.0 + 1.0 + 0.6),
        // raw coordinates: p = 0 is the middle of every axis, u = n/2 - 0.5
        ([0.0, 0.0, 0.0], 50.0 + 10.0 + 1.5),
        // clamp to edge: the cube's corners and beyond give the outer centres' values
        ([-1.0, -1.0, -1.0], 0.0),
        ([1.0, 1.0, 1.0], 123.0),
        ([-3.0, 0.0, 7.0], 0.0 + 10.0 + 3.0),
    ];
    let pts: Vec<f32> = cases.iter().flat_map(|(p, _)| *p).collect();
    let want: Vec<f32> = cases.iter().map(|(_, v)| *v).collect();
    let g = gpu();
    let tg = Tensor::from_slice(g, &[1, nx, ny, nz], &grid).unwrap();
    let tp = Tensor::from_slice(g, &[cases.len(), 3], &pts).unwrap();
    let got = trilinear(&tg, &tp).unwrap();
    assert_eq!(got.shape(), &[cases.len(), 1]);
    assert_close(&got.to_vec().unwrap(), &want, 1e-6, 1e-4, "hand grid");
}

#[test]
fn batched_sampling_matches_cpu_reference() {
    let g = gpu();
    let gs = [2, 3, 5, 6, 7];
    let p = 101; // not a multiple of the 64-point workgroup
    let grid = random_vec(1, gs.iter().product(), -1.0, 1.0);
    // Beyond [-1, 1] too, to exercise the clamp.
    let pts = random_vec(2, gs[0] * p * 3, -1.2, 1.2);
    let tg = Tensor::from_slice(g, &gs, &grid).unwrap();
    let tp = Tensor::from_slice(g, &[gs[0], p, 3], &pts).unwrap();
    let got = trilinear(&tg, &tp).unwrap();
    assert_eq!(got.shape(), &[2, p, 3]);
    let want = cpu_sample(&grid, gs, &pts);
    assert_close(&got.to_vec().unwrap(), &want, 1e-5, 1e-5, "batched");
}

/// d grid for upstream `up` [B, P, C]: the transpose of the sampling.
fn cpu_grid_grad(gs: [usize; 5], points: &[f32], up: &[f32]) -> Vec<f32> {
    let n: usize = gs.iter().product();
    let mut d = vec![0.0f64; n];
    // Sampling is linear in the grid: probe it with unit grids.
    for (i, di) in d.iter_mut().enumerate() {
        let mut e = vec![0.0f32; n];
        e[i] = 1.0;
        let s = cpu_sample(&e, gs, points);
        *di = s.iter().zip(up).map(|(&a, &b)| a as f64 * b as f64).sum();
    }
    d.into_iter().map(|v| v as f32).collect()
}

#[test]
fn grid_gradient_both_scatter_variants_match_cpu() {
    let g = gpu();
    // 2000 points into 2×3×2 cells: many atomic adds collide on every cell.
    let gs = [2, 2, 2, 3, 2];
    let p = 1000;
    let grid = random_vec(3, gs.iter().product(), -1.0, 1.0);
    let pts = random_vec(4, gs[0] * p * 3, -1.1, 1.1);
    let up = random_vec(5, gs[0] * p * gs[1], -1.0, 1.0);
    let want = cpu_grid_grad(gs, &pts, &up);
    let mut variants = vec![Scatter::CompareExchange, Scatter::Auto];
    if g.has(wgpu::Features::SHADER_FLOAT32_ATOMIC) {
        variants.push(Scatter::FloatAtomic);
    } else {
        println!("adapter lacks SHADER_FLOAT32_ATOMIC: float-atomic scatter not tested here");
        assert!(trilinear_with(
            &Tensor::zeros(g, &gs).unwrap(),
            &Tensor::zeros(g, &[2, 1, 3]).unwrap(),
            Scatter::FloatAtomic
        )
        .is_err());
    }
    for scatter in variants {
        let tg = Tensor::from_slice(g, &gs, &grid)
            .unwrap()
            .requires_grad_leaf();
        let tp = Tensor::from_slice(g, &[gs[0], p, 3], &pts).unwrap();
        let tup = Tensor::from_slice(g, &[gs[0], p, gs[1]], &up).unwrap();
        let y = trilinear_with(&tg, &tp, scatter).unwrap();
        let loss = qemesh::ops::sum_all(&qemesh::ops::mul(&y, &tup).unwrap()).unwrap();
        let grads = loss.backward().unwrap();
        let got = grads.get(&tg).unwrap().to_vec().unwrap();
        assert_close(&got, &want, 1e-4, 1e-4, &format!("d grid, {scatter:?}"));
    }
}

/// Points whose continuous indices sit at least 0.15 from every integer knot and inside
/// the clamp range, so central differences never straddle a kink.
fn off_knot_points(seed: u64, count: usize, dims: [usize; 3]) -> Vec<f32> {
    let r = random_vec(seed, count * 6, 0.0, 1.0);
    let mut out = Vec::new();
    for i in 0..count {
        for a in 0..3 {
            let cell = (r[i * 6 + a] * (dims[a] - 1) as f32).floor();
            let frac = 0.15 + 0.7 * r[i * 6 + 3 + a];
            out.push(coord(cell + frac, dims[a]));
        }
    }
    out
}

#[test]
fn gradients_match_finite_differences() {
    let gs = [2, 2, 3, 4, 3];
    let p = 5;
    let grid = random_vec(6, gs.iter().product(), -1.0, 1.0);
    let pts = off_knot_points(7, gs[0] * p, [3, 4, 3]);
    // Step 2e-3 in p is at most 0.006 in index units, well inside the 0.15 margin.
    let opts = GradCheck {
        eps: 2e-3,
        ..GradCheck::default()
    };
    for scatter in [Scatter::CompareExchange, Scatter::Auto] {
        grad_check(
            &[(&gs, &grid), (&[gs[0], p, 3], &pts)],
            opts,
            &format!("trilinear {scatter:?}"),
            |t| trilinear_with(&t[0], &t[1], scatter),
        );
    }
    // Unbatched, with points outside the cube (clamped: zero point gradient).
    let mut pts1 = off_knot_points(8, 3, [3, 4, 3]);
    pts1.extend([1.5, 0.1, -0.05, -2.0, -1.7, 0.2]);
    grad_check(
        &[(&gs[1..], &grid[..72]), (&[5, 3], &pts1)],
        opts,
        "trilinear unbatched",
        |t| trilinear(&t[0], &t[1]),
    );
}

#[test]
fn float_atomic_shader_keeps_the_same_corner_code() {
    // the float-atomic scatter must be a separate module; a drift between its corner code
    // and the sampler's would scatter to other cells than sampled, so both kernels are
    // built on the one prelude and neither file defines the corner code itself
    use qemesh::ops::trilinear::{KERNEL, SCATTER_F32_KERNEL};
    let prelude = include_str!("../shaders/trilinear_corners.wgsl");
    for (name, kernel, own) in [
        (
            "trilinear",
            &KERNEL,
            include_str!("../shaders/trilinear.wgsl"),
        ),
        (
            "trilinear_scatter_f32",
            &SCATTER_F32_KERNEL,
            include_str!("../shaders/trilinear_scatter_f32.wgsl"),
        ),
    ] {
        assert_eq!(kernel.source, format!("{prelude}{own}"), "{name}");
        for def in [
            "struct TrilinearParams",
            "fn corners(",
            "fn weights(",
            "fn axis(",
        ] {
            assert!(!own.contains(def), "{name}.wgsl defines {def} again");
        }
    }
    assert!(prelude.contains("fn corners(") && prelude.contains("struct TrilinearParams"));
}

#[test]
fn bad_shapes_are_errors() {
    let g = gpu();
    let grid = Tensor::zeros(g, &[2, 3, 4, 5]).unwrap();
    let e = trilinear(&grid, &Tensor::zeros(g, &[7, 2]).unwrap())
        .unwrap_err()
        .to_string();
    assert!(e.contains("trilinear") && e.contains("[7, 2]"), "{e}");
    let batched = Tensor::zeros(g, &[2, 3, 4, 5, 6]).unwrap();
    assert!(trilinear(&batched, &Tensor::zeros(g, &[3, 7, 3]).unwrap()).is_err());
    assert!(trilinear(&batched, &Tensor::zeros(g, &[7, 3]).unwrap()).is_err());
    let flat = Tensor::zeros(g, &[2, 0, 4, 5]).unwrap();
    assert!(trilinear(&flat, &Tensor::zeros(g, &[7, 3]).unwrap()).is_err());
}
