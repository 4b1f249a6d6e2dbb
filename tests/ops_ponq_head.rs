//! PoNQ head parameterizations (cell_points, unit_normals, cholesky_quadric): forward vs
//! f64 CPU references on odd sizes (B = 2, N = 5, K = 3: no multiple of a workgroup),
//! gradients vs f64 central differences of those references and vs f32 finite differences
//! of the kernels, saturation and zero guards, the axis convention, and the shape errors.
use qemesh::ops::{self, ponq_head};
use qemesh::tensor::{no_grad, Tensor};
use qemesh::testing::{assert_close, gpu, grad_check, random_vec, GradCheck};

const B: usize = 2;
const N: usize = 5;
const K: usize = 3;
const CELLS: usize = N * N * N;

/// f64 softplus with PyTorch's threshold (linear above 20).
fn softplus(x: f64) -> f64 {
    if x > 20.0 {
        x
    } else {
        x.exp().ln_1p()
    }
}

/// The reference of one element of cell_points: channel `c` of flat `cell`.
fn point_coord(raw: f64, c: usize, cell: usize, n: usize) -> f64 {
    let h = 2.0 / n as f64;
    let ijk = [cell / (n * n), (cell / n) % n, cell % n];
    -1.0 + (ijk[c % 3] as f64 + 0.5) * h + 0.5 * h * raw.tanh()
}

fn normal_group(r: &[f64]) -> Vec<f64> {
    let s = (r.iter().map(|x| x * x).sum::<f64>() + 1e-12).sqrt();
    r.iter().map(|x| x / s).collect()
}

/// (L00, L10, L11, L20, L21, L22) → A = L Lᵀ as (xx, xy, xz, yy, yz, zz).
fn quadric_group(r: &[f64]) -> Vec<f64> {
    let l = [
        [softplus(r[0]), 0.0, 0.0],
        [r[1], softplus(r[2]), 0.0],
        [r[3], r[4], softplus(r[5])],
    ];
    let a = |i: usize, j: usize| (0..3).map(|m| l[i][m] * l[j][m]).sum::<f64>();
    vec![a(0, 0), a(0, 1), a(0, 2), a(1, 1), a(1, 2), a(2, 2)]
}

/// A = S S for S symmetric with (xx, xy, xz, yy, yz, zz) = r + (1/√3, 0, 0, 1/√3, 0, 1/√3).
fn square_group(r: &[f64]) -> Vec<f64> {
    let o = 1.0 / 3f64.sqrt();
    let m = [
        [r[0] + o, r[1], r[2]],
        [r[1], r[3] + o, r[4]],
        [r[2], r[4], r[5] + o],
    ];
    let a = |i: usize, j: usize| (0..3).map(|k| m[i][k] * m[k][j]).sum::<f64>();
    vec![a(0, 0), a(0, 1), a(0, 2), a(1, 1), a(1, 2), a(2, 2)]
}

/// Apply a per-(b, k, cell) group function to a `[B, per·K, N, N, N]` array.
fn map_groups(raw: &[f32], per: usize, n: usize, f: &dyn Fn(&[f64]) -> Vec<f64>) -> Vec<f64> {
    let cells = n * n * n;
    let mut out = vec![0.0; raw.len()];
    for g in 0..raw.len() / per {
        let (bk, cell) = (g / cells, g % cells);
        let idx: Vec<usize> = (0..per).map(|j| (bk * per + j) * cells + cell).collect();
        let r: Vec<f64> = idx.iter().map(|&i| raw[i] as f64).collect();
        for (&i, v) in idx.iter().zip(f(&r)) {
            out[i] = v;
        }
    }
    out
}

/// d(Σ w·f)/d raw per group by f64 central differences: a reference independent of the
/// kernels' hand-derived backward.
fn group_grads(
    raw: &[f32],
    w: &[f32],
    per: usize,
    n: usize,
    f: &dyn Fn(&[f64]) -> Vec<f64>,
) -> Vec<f32> {
    let cells = n * n * n;
    let mut out = vec![0.0f32; raw.len()];
    for g in 0..raw.len() / per {
        let (bk, cell) = (g / cells, g % cells);
        let idx: Vec<usize> = (0..per).map(|j| (bk * per + j) * cells + cell).collect();
        let r: Vec<f64> = idx.iter().map(|&i| raw[i] as f64).collect();
        let proj =
            |r: &[f64]| -> f64 { f(r).iter().zip(&idx).map(|(v, &i)| v * w[i] as f64).sum() };
        for (j, &i) in idx.iter().enumerate() {
            let eps = 1e-6;
            let (mut up, mut down) = (r.clone(), r.clone());
            up[j] += eps;
            down[j] -= eps;
            out[i] = ((proj(&up) - proj(&down)) / (2.0 * eps)) as f32;
        }
    }
    out
}

fn to_f32(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

/// Autograd gradient of Σ w·op(raw) wrt raw.
fn autograd(raw: &[f32], shape: &[usize], w: &[f32], op: impl Fn(&Tensor) -> Tensor) -> Vec<f32> {
    let g = gpu();
    let x = Tensor::from_slice(g, shape, raw)
        .unwrap()
        .requires_grad_leaf();
    let wt = Tensor::from_slice(g, shape, w).unwrap();
    let l = ops::sum_all(&ops::mul(&op(&x), &wt).unwrap()).unwrap();
    let grads = l.backward().unwrap();
    grads.get(&x).unwrap().to_vec().unwrap()
}

#[test]
fn cell_points_match_reference_and_stay_in_their_cells() {
    let g = gpu();
    let shape = [B, 3 * K, N, N, N];
    let mut raw = random_vec(1, B * 3 * K * CELLS, -3.0, 3.0);
    // Saturated logits must give the cell's faces, not NaN.
    for (i, v) in [1e30f32, -1e30, 100.0, -100.0, 15.5, -9.0]
        .into_iter()
        .enumerate()
    {
        raw[i * 37] = v;
    }
    let t = Tensor::from_slice(g, &shape, &raw).unwrap();
    let got = ponq_head::cell_points(&t, K).unwrap();
    assert_eq!(got.shape(), &shape);
    let got = got.to_vec().unwrap();
    let want: Vec<f32> = raw
        .iter()
        .enumerate()
        .map(|(i, &r)| point_coord(r as f64, (i / CELLS) % (3 * K), i % CELLS, N) as f32)
        .collect();
    assert_close(&got, &want, 1e-6, 1e-6, "cell_points");
    let h = 2.0 / N as f32;
    for (i, &v) in got.iter().enumerate() {
        let cell = i % CELLS;
        let ijk = [cell / (N * N), (cell / N) % N, cell % N];
        let lo = -1.0 + ijk[(i / CELLS) % 3] as f32 * h;
        assert!(
            v >= lo - 1e-6 && v <= lo + h + 1e-6,
            "element {i}: {v} outside [{lo}, {}]",
            lo + h
        );
    }

    let w = random_vec(2, raw.len(), -1.0, 1.0);
    let auto = autograd(&raw, &shape, &w, |x| ponq_head::cell_points(x, K).unwrap());
    let want: Vec<f32> = raw
        .iter()
        .zip(&w)
        .map(|(&r, &w)| {
            let t = (r as f64).tanh();
            (w as f64 * 0.5 * 2.0 / N as f64 * (1.0 - t * t)) as f32
        })
        .collect();
    assert_close(&auto, &want, 1e-4, 1e-7, "cell_points gradient");
}

#[test]
fn cell_points_follow_the_grid_axis_order() {
    // raw = 0 puts every point at its cell centre; check one asymmetric cell by hand:
    // (i, j, k) = (3, 1, 4) of a 5³ grid, flat (3·5 + 1)·5 + 4 = 84.
    let g = gpu();
    let t = Tensor::zeros(g, &[1, 3, N, N, N]).unwrap();
    let v = ponq_head::cell_points(&t, 1).unwrap().to_vec().unwrap();
    let h = 0.4f32;
    let centre = |i: usize| -1.0 + (i as f32 + 0.5) * h;
    let got = [v[84], v[CELLS + 84], v[2 * CELLS + 84]];
    assert_close(
        &got,
        &[centre(3), centre(1), centre(4)],
        0.0,
        1e-6,
        "axis order",
    );
}

#[test]
fn cell_points_gradient_matches_finite_differences() {
    let raw = random_vec(3, 2 * 6 * 27, -2.0, 2.0);
    grad_check(
        &[(&[2, 6, 3, 3, 3], &raw)],
        GradCheck::default(),
        "cell_points",
        |t| ponq_head::cell_points(&t[0], 2),
    );
}

#[test]
fn unit_normals_match_reference_and_guard_zero() {
    let g = gpu();
    let shape = [B, 3 * K, N, N, N];
    let mut raw = random_vec(4, B * 3 * K * CELLS, -2.0, 2.0);
    // Group (b 0, k 1, cell 7) is all zero; group (b 1, k 2, cell 100) tiny.
    for j in 0..3 {
        raw[(3 + j) * CELLS + 7] = 0.0;
        raw[((K + 2) * 3 + j) * CELLS + 100] = 1e-30;
    }
    let t = Tensor::from_slice(g, &shape, &raw).unwrap();
    let got = ponq_head::unit_normals(&t, K).unwrap().to_vec().unwrap();
    let want = map_groups(&raw, 3, N, &normal_group);
    assert_close(&got, &to_f32(&want), 1e-5, 1e-6, "unit_normals");
    assert!(got.iter().all(|v| v.is_finite()));
    assert_eq!(got[3 * CELLS + 7], 0.0);
    // Every other normal is unit length.
    for gi in 0..B * K * CELLS {
        let (bk, cell) = (gi / CELLS, gi % CELLS);
        let len: f32 = (0..3)
            .map(|j| got[(bk * 3 + j) * CELLS + cell].powi(2))
            .sum::<f32>()
            .sqrt();
        if (bk, cell) != (1, 7) && (bk, cell) != (K + 2, 100) {
            assert!((len - 1.0).abs() < 1e-5, "group {gi}: |n| = {len}");
        }
    }

    let w = random_vec(5, raw.len(), -1.0, 1.0);
    let auto = autograd(&raw, &shape, &w, |x| ponq_head::unit_normals(x, K).unwrap());
    assert!(auto.iter().all(|v| v.is_finite()), "zero-guarded gradient");
    // The reference FD step (1e-6) is far larger than the tiny group's length: compare the
    // ordinary groups only.
    let mut want = group_grads(&raw, &w, 3, N, &normal_group);
    let mut auto_cmp = auto.clone();
    for j in 0..3 {
        for i in [(3 + j) * CELLS + 7, ((K + 2) * 3 + j) * CELLS + 100] {
            want[i] = 0.0;
            auto_cmp[i] = 0.0;
        }
    }
    assert_close(&auto_cmp, &want, 1e-4, 1e-6, "unit_normals gradient");
}

#[test]
fn unit_normals_gradient_matches_finite_differences() {
    let mut raw = random_vec(6, 2 * 6 * 8, -1.0, 1.0);
    // Keep every raw vector well away from zero length (the FD step is 1e-2).
    for v in raw.iter_mut() {
        *v += 0.5 * v.signum();
    }
    grad_check(
        &[(&[2, 6, 2, 2, 2], &raw)],
        GradCheck::default(),
        "unit_normals",
        |t| ponq_head::unit_normals(&t[0], 2),
    );
}

#[test]
fn cholesky_quadric_matches_reference() {
    let g = gpu();
    let shape = [B, 6 * K, N, N, N];
    let mut raw = random_vec(7, B * 6 * K * CELLS, -2.5, 2.5);
    // Diagonal raws across softplus's regimes: the series below -3, log(1 + e^x), the
    // linear branch above 20; off-diagonal raws large too.
    let diag_values = [
        -30.0f32, -10.0, -3.5, -3.0, -2.9, 0.0, 5.0, 19.9, 20.5, 40.0,
    ];
    for (m, &v) in diag_values.iter().enumerate() {
        let (bk, cell) = (m % (B * K), 3 * m + 1);
        for j in [0, 2, 5] {
            raw[(bk * 6 + j) * CELLS + cell] = v;
        }
        raw[(bk * 6 + 1) * CELLS + cell] = 0.5 * v;
    }
    let t = Tensor::from_slice(g, &shape, &raw).unwrap();
    let got = ponq_head::cholesky_quadric(&t, K)
        .unwrap()
        .to_vec()
        .unwrap();
    let want = map_groups(&raw, 6, N, &quadric_group);
    // atol: l10 l20 + l11 l21 and the like cancel to a few f32 roundings of O(1) terms
    // (softplus's own precision is checked, tightly, by the test below).
    assert_close(&got, &to_f32(&want), 2e-5, 1e-6, "cholesky_quadric");
    // A is PSD: every diagonal entry >= 0 and xx·yy >= xy².
    for gi in 0..B * K * CELLS {
        let (bk, cell) = (gi / CELLS, gi % CELLS);
        let a = |j: usize| got[(bk * 6 + j) * CELLS + cell] as f64;
        assert!(a(0) >= 0.0 && a(3) >= 0.0 && a(5) >= 0.0);
        assert!(
            a(0) * a(3) >= a(1) * a(1) * (1.0 - 1e-5) - 1e-12,
            "group {gi}"
        );
    }

    let w = random_vec(8, raw.len(), -1.0, 1.0);
    let auto = autograd(&raw, &shape, &w, |x| {
        ponq_head::cholesky_quadric(x, K).unwrap()
    });
    let want = group_grads(&raw, &w, 6, N, &quadric_group);
    // atol scaled to the groups with raws of 40 (gradients up to ~200).
    assert_close(&auto, &want, 1e-4, 1e-5, "cholesky_quadric gradient");
}

#[test]
fn softplus_is_pytorchs_to_float_precision() {
    // One diagonal raw per cell, the others zero: A_xx = softplus(x)².
    let g = gpu();
    let n = 4;
    let cells = n * n * n;
    let xs: Vec<f32> = (0..cells)
        .map(|i| -25.0 + 50.0 * i as f32 / (cells - 1) as f32)
        .collect();
    let mut raw = vec![0.0f32; 6 * cells];
    raw[..cells].copy_from_slice(&xs);
    let t = Tensor::from_slice(g, &[1, 6, n, n, n], &raw).unwrap();
    let a = {
        let _g = no_grad();
        ponq_head::cholesky_quadric(&t, 1)
            .unwrap()
            .to_vec()
            .unwrap()
    };
    let got: Vec<f32> = a[..cells].iter().map(|v| v.sqrt()).collect();
    let want: Vec<f32> = xs.iter().map(|&x| softplus(x as f64) as f32).collect();
    assert_close(&got, &want, 3e-6, 0.0, "softplus");
}

#[test]
fn cholesky_quadric_gradient_matches_finite_differences() {
    let raw = random_vec(9, 2 * 12 * 8, -1.5, 1.5);
    grad_check(
        &[(&[2, 12, 2, 2, 2], &raw)],
        GradCheck::default(),
        "cholesky_quadric",
        |t| ponq_head::cholesky_quadric(&t[0], 2),
    );
}

#[test]
fn square_quadric_matches_reference() {
    let g = gpu();
    let shape = [B, 6 * K, N, N, N];
    let raw = random_vec(17, B * 6 * K * CELLS, -2.0, 2.0);
    let t = Tensor::from_slice(g, &shape, &raw).unwrap();
    let got = ponq_head::square_quadric(&t, K).unwrap().to_vec().unwrap();
    let want = map_groups(&raw, 6, N, &square_group);
    assert_close(&got, &to_f32(&want), 2e-5, 1e-6, "square_quadric");
    // A = S², S symmetric: PSD (diagonal >= 0, 2x2 minors >= 0).
    for gi in 0..B * K * CELLS {
        let (bk, cell) = (gi / CELLS, gi % CELLS);
        let a = |j: usize| got[(bk * 6 + j) * CELLS + cell] as f64;
        assert!(a(0) >= 0.0 && a(3) >= 0.0 && a(5) >= 0.0, "group {gi}");
        assert!(
            a(0) * a(3) >= a(1) * a(1) * (1.0 - 1e-4) - 1e-9,
            "group {gi}"
        );
        assert!(
            a(3) * a(5) >= a(4) * a(4) * (1.0 - 1e-4) - 1e-9,
            "group {gi}"
        );
    }
    let w = random_vec(18, raw.len(), -1.0, 1.0);
    let auto = autograd(&raw, &shape, &w, |x| {
        ponq_head::square_quadric(x, K).unwrap()
    });
    let want = group_grads(&raw, &w, 6, N, &square_group);
    assert_close(&auto, &want, 1e-4, 1e-5, "square_quadric gradient");
}

#[test]
fn square_quadric_gradient_matches_finite_differences() {
    let raw = random_vec(19, 2 * 12 * 8, -1.5, 1.5);
    grad_check(
        &[(&[2, 12, 2, 2, 2], &raw)],
        GradCheck::default(),
        "square_quadric",
        |t| ponq_head::square_quadric(&t[0], 2),
    );
}

#[test]
fn square_quadric_reaches_rank_one_blocks_continuously() {
    // The raws that give n nᵀ (S = n nᵀ, the PSD root of a projector) for normals turning
    // through n_x = 0: A must follow n nᵀ on both sides, with raws that move by O(angle),
    // where a Cholesky factor's first column would flip sign.
    let g = gpu();
    let o = 1.0 / 3f64.sqrt();
    let angles = [-0.2f64, -0.05, 0.0, 0.05, 0.2];
    let mut raw = vec![0.0f32; 6 * angles.len()];
    let cells = angles.len();
    let mut prev: Option<Vec<f64>> = None;
    for (c, &t) in angles.iter().enumerate() {
        let n = [t.sin(), t.cos() * 0.6, t.cos() * 0.8];
        let s = [
            n[0] * n[0] - o,
            n[0] * n[1],
            n[0] * n[2],
            n[1] * n[1] - o,
            n[1] * n[2],
            n[2] * n[2] - o,
        ];
        if let Some(p) = &prev {
            let step: f64 = s
                .iter()
                .zip(p)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(
                step < 0.2,
                "raws jump by {step} between neighbouring angles"
            );
        }
        prev = Some(s.to_vec());
        for j in 0..6 {
            raw[j * cells + c] = s[j] as f32;
        }
    }
    // one (b, k) group per cell of a 1 x 6 x cells "grid" is not cubic; use K = 1 and put the
    // five cells into a 2³ grid (three cells left zero).
    let mut grid = vec![0.0f32; 6 * 8];
    for j in 0..6 {
        for c in 0..cells {
            grid[j * 8 + c] = raw[j * cells + c];
        }
    }
    let t = Tensor::from_slice(g, &[1, 6, 2, 2, 2], &grid).unwrap();
    let a = ponq_head::square_quadric(&t, 1).unwrap().to_vec().unwrap();
    for (c, &t) in angles.iter().enumerate() {
        let n = [t.sin(), t.cos() * 0.6, t.cos() * 0.8];
        let want = [
            n[0] * n[0],
            n[0] * n[1],
            n[0] * n[2],
            n[1] * n[1],
            n[1] * n[2],
            n[2] * n[2],
        ];
        for j in 0..6 {
            let got = a[j * 8 + c] as f64;
            assert!(
                (got - want[j]).abs() < 1e-5,
                "angle {t}: A[{j}] {got} vs {}",
                want[j]
            );
        }
    }
}

#[test]
fn bad_shapes_are_errors() {
    let g = gpu();
    let err = |t: &Tensor, f: fn(&Tensor, usize) -> qemesh::Result<Tensor>, k: usize| {
        f(t, k).unwrap_err().to_string()
    };
    let rank4 = Tensor::zeros(g, &[3, 4, 4, 4]).unwrap();
    let e = err(&rank4, ponq_head::cell_points, 1);
    assert!(e.contains("cell_points") && e.contains("rank 4"), "{e}");
    let seven = Tensor::zeros(g, &[1, 7, 2, 2, 2]).unwrap();
    let e = err(&seven, ponq_head::unit_normals, 2);
    assert!(
        e.contains("unit_normals") && e.contains("not a multiple of 3"),
        "{e}"
    );
    let six = Tensor::zeros(g, &[1, 6, 2, 2, 2]).unwrap();
    let e = err(&six, ponq_head::cell_points, 3);
    assert!(e.contains("expected 3·K = 9"), "{e}");
    let e = err(&six, ponq_head::cell_points, 0);
    assert!(e.contains("K = 0"), "{e}");
    let nine = Tensor::zeros(g, &[1, 9, 2, 2, 2]).unwrap();
    let e = err(&nine, ponq_head::cholesky_quadric, 1);
    assert!(
        e.contains("cholesky_quadric") && e.contains("not a multiple of 6"),
        "{e}"
    );
    let e = err(&six, ponq_head::cholesky_quadric, 2);
    assert!(e.contains("expected 6·K = 12"), "{e}");
    let box_grid = Tensor::zeros(g, &[1, 3, 4, 5, 5]).unwrap();
    let e = err(&box_grid, ponq_head::cell_points, 1);
    assert!(e.contains("not a cubic grid"), "{e}");
    let e = err(
        &Tensor::zeros(g, &[1, 6, 3, 3, 2]).unwrap(),
        ponq_head::cholesky_quadric,
        1,
    );
    assert!(e.contains("not a cubic grid"), "{e}");
}
