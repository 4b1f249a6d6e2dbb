//! GroupNorm: forward and backward vs f64 CPU references on odd shapes, on both row
//! reductions (a workgroup per long row, an invocation per short row), stability under a
//! large common offset, and gradients vs finite differences; the same for the fused
//! group_norm_silu.
use qemesh::ops::norm::{group_norm, group_norm_silu};
use qemesh::tensor::Tensor;
use qemesh::testing::{assert_close, gpu, grad_check, random_vec, GradCheck};

struct Reference {
    y: Vec<f32>,
    dx: Vec<f32>,
    dw: Vec<f32>,
    db: Vec<f32>,
}

/// f64 GroupNorm forward and backward for upstream gradient `g`.
fn cpu_group_norm(
    x: &[f32],
    shape: &[usize],
    groups: usize,
    w: &[f32],
    b: &[f32],
    g: &[f32],
    eps: f64,
) -> Reference {
    let (n, c) = (shape[0], shape[1]);
    let s: usize = shape[2..].iter().product();
    let cpg = c / groups;
    let m = cpg * s;
    let mut r = Reference {
        y: vec![0.0; x.len()],
        dx: vec![0.0; x.len()],
        dw: vec![0.0; c],
        db: vec![0.0; c],
    };
    let (mut dw, mut db) = (vec![0.0f64; c], vec![0.0f64; c]);
    for row in 0..n * groups {
        let range = row * m..(row + 1) * m;
        let mean = x[range.clone()].iter().map(|&v| v as f64).sum::<f64>() / m as f64;
        let var = x[range.clone()]
            .iter()
            .map(|&v| (v as f64 - mean).powi(2))
            .sum::<f64>()
            / m as f64;
        let rstd = 1.0 / (var + eps).sqrt();
        let (mut c1, mut c2) = (0.0f64, 0.0f64);
        for i in range.clone() {
            let ch = (i / s) % c;
            let xhat = (x[i] as f64 - mean) * rstd;
            r.y[i] = (xhat * w[ch] as f64 + b[ch] as f64) as f32;
            let wg = w[ch] as f64 * g[i] as f64;
            c1 += wg;
            c2 += wg * xhat;
            dw[ch] += g[i] as f64 * xhat;
            db[ch] += g[i] as f64;
        }
        let (c1, c2) = (c1 / m as f64, c2 / m as f64);
        for i in range {
            let ch = (i / s) % c;
            let xhat = (x[i] as f64 - mean) * rstd;
            r.dx[i] = (rstd * (w[ch] as f64 * g[i] as f64 - c1 - xhat * c2)) as f32;
        }
    }
    r.dw = dw.iter().map(|&v| v as f32).collect();
    r.db = db.iter().map(|&v| v as f32).collect();
    r
}

fn silu(a: f64) -> f64 {
    a / (1.0 + (-a).exp())
}

fn silu_grad(a: f64) -> f64 {
    let s = 1.0 / (1.0 + (-a).exp());
    s * (1.0 + a * (1.0 - s))
}

/// f64 silu(GroupNorm) forward and backward: the GroupNorm reference with the upstream
/// gradient multiplied by silu' of its output.
fn cpu_group_norm_silu(
    x: &[f32],
    shape: &[usize],
    groups: usize,
    w: &[f32],
    b: &[f32],
    g: &[f32],
    eps: f64,
) -> Reference {
    let plain = cpu_group_norm(x, shape, groups, w, b, g, eps);
    let chained: Vec<f32> = plain
        .y
        .iter()
        .zip(g)
        .map(|(&a, &gi)| (gi as f64 * silu_grad(a as f64)) as f32)
        .collect();
    let mut r = cpu_group_norm(x, shape, groups, w, b, &chained, eps);
    r.y = plain.y.iter().map(|&a| silu(a as f64) as f32).collect();
    r
}

fn check_against_cpu(shape: &[usize], groups: usize, offset: f32, spread: f32, seed: u64) {
    check_variant(shape, groups, offset, spread, seed, false);
    check_variant(shape, groups, offset, spread, seed, true);
}

fn check_variant(
    shape: &[usize],
    groups: usize,
    offset: f32,
    spread: f32,
    seed: u64,
    fused_silu: bool,
) {
    let g = gpu();
    let n: usize = shape.iter().product();
    let c = shape[1];
    let x: Vec<f32> = random_vec(seed, n, -spread, spread)
        .into_iter()
        .map(|v| v + offset)
        .collect();
    let w = random_vec(seed + 1, c, 0.5, 1.5);
    let b = random_vec(seed + 2, c, -0.5, 0.5);
    let up = random_vec(seed + 3, n, -1.0, 1.0);
    let eps = 1e-5;
    let reference = if fused_silu {
        cpu_group_norm_silu
    } else {
        cpu_group_norm
    };
    let want = reference(&x, shape, groups, &w, &b, &up, eps as f64);

    let tx = Tensor::from_slice(g, shape, &x)
        .unwrap()
        .requires_grad_leaf();
    let tw = Tensor::from_slice(g, &[c], &w)
        .unwrap()
        .requires_grad_leaf();
    let tb = Tensor::from_slice(g, &[c], &b)
        .unwrap()
        .requires_grad_leaf();
    let tup = Tensor::from_slice(g, shape, &up).unwrap();
    let op = if fused_silu {
        group_norm_silu
    } else {
        group_norm
    };
    let y = op(&tx, groups, Some(&tw), Some(&tb), eps).unwrap();
    let name = if fused_silu {
        "group_norm_silu"
    } else {
        "group_norm"
    };
    let what = format!("{name} {shape:?} / {groups} groups, offset {offset}");
    assert_close(
        &y.to_vec().unwrap(),
        &want.y,
        1e-4,
        2e-4,
        &format!("{what}: y"),
    );
    let loss = qemesh::ops::sum_all(&qemesh::ops::mul(&y, &tup).unwrap()).unwrap();
    let grads = loss.backward().unwrap();
    let get = |t: &Tensor| grads.get(t).unwrap().to_vec().unwrap();
    // dx is a difference of O(1) terms scaled by rstd: compare relative to that scale.
    let dx_scale = want.dx.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    assert_close(
        &get(&tx),
        &want.dx,
        1e-3,
        1e-3 * dx_scale,
        &format!("{what}: dx"),
    );
    let m = (n / c) as f32;
    assert_close(
        &get(&tw),
        &want.dw,
        1e-3,
        1e-4 * m.sqrt(),
        &format!("{what}: dw"),
    );
    assert_close(
        &get(&tb),
        &want.db,
        1e-3,
        1e-4 * m.sqrt(),
        &format!("{what}: db"),
    );
}

#[test]
fn short_rows_match_cpu_reference() {
    // Group rows of 2·105 = 210 < 512 and channel rows of 105: one invocation per row.
    check_against_cpu(&[3, 6, 5, 7, 3], 3, 0.0, 2.0, 1);
    // [N, C] features (no spatial axes), 37 rows.
    check_against_cpu(&[37, 12], 4, 0.0, 2.0, 2);
}

#[test]
fn long_rows_match_cpu_reference() {
    // Group rows of 2·1287 = 2574 and channel rows of 1287 (not multiples of the 128
    // invocations of a row's workgroup): a workgroup per row.
    check_against_cpu(&[2, 4, 9, 11, 13], 2, 0.0, 2.0, 3);
}

#[test]
fn spatial_multiple_of_four_matches_cpu_reference() {
    // Spatial sizes divisible by 4 take the per-channel-row vec4 kernels (normalize_rows,
    // input_grad_rows): short rows (120) and long rows (864), odd channel counts per group.
    check_against_cpu(&[2, 6, 4, 5, 6], 3, 0.0, 2.0, 41);
    check_against_cpu(&[3, 10, 8, 9, 12], 2, 0.0, 2.0, 42);
    check_against_cpu(&[2, 4, 8, 9, 12], 4, 100.0, 0.2, 43);
}

#[test]
fn large_common_offset_keeps_precision() {
    // Variance 0.013 under a mean of 100: a one-pass E[x²] − E[x]² in f32 loses every
    // digit here; the two-pass statistics keep them, and so do the Welford updates of the
    // vec4 rows (spatial size a multiple of 4, rows of 2304).
    check_against_cpu(&[2, 4, 9, 11, 13], 4, 100.0, 0.2, 4);
    check_against_cpu(&[3, 6, 5, 7, 3], 2, 100.0, 0.2, 5);
    check_against_cpu(&[2, 4, 8, 9, 16], 2, 100.0, 0.2, 6);
}

#[test]
fn without_affine_is_plain_normalization() {
    let g = gpu();
    let shape = [2, 6, 5, 3];
    let n = 180;
    let x = random_vec(7, n, -3.0, 3.0);
    let ones = vec![1.0; 6];
    let zeros = vec![0.0; 6];
    let want = cpu_group_norm(&x, &shape, 3, &ones, &zeros, &vec![0.0; n], 1e-5);
    let tx = Tensor::from_slice(g, &shape, &x).unwrap();
    let y = group_norm(&tx, 3, None, None, 1e-5).unwrap();
    assert_close(&y.to_vec().unwrap(), &want.y, 1e-4, 1e-4, "no affine");
}

#[test]
fn fused_silu_without_affine_matches_cpu_reference() {
    // No weight and bias: the chain factor uses the plain normalized value. Both row
    // reductions: short rows (30) and long rows (2·693 = 1386).
    let g = gpu();
    for (shape, groups, seed) in [
        ([2usize, 6, 5, 3, 2], 3usize, 21u64),
        ([2, 4, 7, 9, 11], 2, 22),
    ] {
        let n: usize = shape.iter().product();
        let c = shape[1];
        let x = random_vec(seed, n, -3.0, 3.0);
        let up = random_vec(seed + 1, n, -1.0, 1.0);
        let (ones, zeros) = (vec![1.0; c], vec![0.0; c]);
        let want = cpu_group_norm_silu(&x, &shape, groups, &ones, &zeros, &up, 1e-5);
        let tx = Tensor::from_slice(g, &shape, &x)
            .unwrap()
            .requires_grad_leaf();
        let y = group_norm_silu(&tx, groups, None, None, 1e-5).unwrap();
        let what = format!("group_norm_silu {shape:?} no affine");
        assert_close(&y.to_vec().unwrap(), &want.y, 1e-4, 1e-4, &what);
        let tup = Tensor::from_slice(g, &shape, &up).unwrap();
        let loss = qemesh::ops::sum_all(&qemesh::ops::mul(&y, &tup).unwrap()).unwrap();
        let grads = loss.backward().unwrap();
        let dx_scale = want.dx.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        assert_close(
            &grads.get(&tx).unwrap().to_vec().unwrap(),
            &want.dx,
            1e-3,
            1e-3 * dx_scale,
            &format!("{what}: dx"),
        );
    }
}

#[test]
fn fused_silu_equals_silu_of_group_norm_on_the_gpu() {
    // The fused op and the two-op composition it replaces, forward and all gradients.
    let g = gpu();
    let shape = [3usize, 10, 4, 5, 3];
    let n: usize = shape.iter().product();
    let x = random_vec(31, n, -2.0, 2.0);
    let w = random_vec(32, 10, 0.5, 1.5);
    let b = random_vec(33, 10, -0.5, 0.5);
    let up = random_vec(34, n, -1.0, 1.0);
    let tup = Tensor::from_slice(g, &shape, &up).unwrap();
    let mut results = Vec::new();
    for fused in [false, true] {
        let tx = Tensor::from_slice(g, &shape, &x)
            .unwrap()
            .requires_grad_leaf();
        let tw = Tensor::from_slice(g, &[10], &w)
            .unwrap()
            .requires_grad_leaf();
        let tb = Tensor::from_slice(g, &[10], &b)
            .unwrap()
            .requires_grad_leaf();
        let y = if fused {
            group_norm_silu(&tx, 5, Some(&tw), Some(&tb), 1e-5).unwrap()
        } else {
            let a = group_norm(&tx, 5, Some(&tw), Some(&tb), 1e-5).unwrap();
            qemesh::ops::elementwise::silu(&a).unwrap()
        };
        let loss = qemesh::ops::sum_all(&qemesh::ops::mul(&y, &tup).unwrap()).unwrap();
        let grads = loss.backward().unwrap();
        let get = |t: &Tensor| grads.get(t).unwrap().to_vec().unwrap();
        results.push([y.to_vec().unwrap(), get(&tx), get(&tw), get(&tb)]);
    }
    for (i, name) in ["y", "dx", "dw", "db"].iter().enumerate() {
        assert_close(&results[1][i], &results[0][i], 1e-4, 1e-4, name);
    }
}

#[test]
fn gradients_match_finite_differences() {
    let x = random_vec(11, 2 * 4 * 3, -2.0, 2.0);
    let w = random_vec(12, 4, 0.5, 1.5);
    let b = random_vec(13, 4, -0.5, 0.5);
    let opts = GradCheck {
        eps: 5e-3,
        ..GradCheck::default()
    };
    grad_check(
        &[(&[2, 4, 3], &x), (&[4], &w), (&[4], &b)],
        opts,
        "group_norm affine",
        |t| group_norm(&t[0], 2, Some(&t[1]), Some(&t[2]), 1e-5),
    );
    let x2 = random_vec(14, 5 * 6, -2.0, 2.0);
    grad_check(&[(&[5, 6], &x2)], opts, "group_norm [N, C]", |t| {
        group_norm(&t[0], 3, None, None, 1e-5)
    });
    grad_check(
        &[(&[2, 4, 3], &x), (&[4], &w), (&[4], &b)],
        opts,
        "group_norm_silu affine",
        |t| group_norm_silu(&t[0], 2, Some(&t[1]), Some(&t[2]), 1e-5),
    );
    grad_check(&[(&[5, 6], &x2)], opts, "group_norm_silu [N, C]", |t| {
        group_norm_silu(&t[0], 3, None, None, 1e-5)
    });
    // Spatial size 4: the per-channel-row vec4 kernels.
    let x4 = random_vec(15, 2 * 3 * 4, -2.0, 2.0);
    let (w3, b3) = (random_vec(16, 3, 0.5, 1.5), random_vec(17, 3, -0.5, 0.5));
    for fused in [false, true] {
        let op = if fused { group_norm_silu } else { group_norm };
        grad_check(
            &[(&[2, 3, 4], &x4), (&[3], &w3), (&[3], &b3)],
            opts,
            &format!("spatial 4, fused silu {fused}"),
            |t| op(&t[0], 3, Some(&t[1]), Some(&t[2]), 1e-5),
        );
    }
}

#[test]
fn bad_arguments_are_errors() {
    let g = gpu();
    let x = Tensor::zeros(g, &[2, 6, 4]).unwrap();
    let w = Tensor::ones(g, &[6]).unwrap();
    let e = group_norm(&x, 4, None, None, 1e-5).unwrap_err().to_string();
    assert!(e.contains("4 groups") && e.contains("6 channels"), "{e}");
    let e = group_norm(&x, 3, Some(&w), None, 1e-5)
        .unwrap_err()
        .to_string();
    assert!(e.contains("both"), "{e}");
    let w5 = Tensor::ones(g, &[5]).unwrap();
    let e = group_norm(&x, 3, Some(&w5), Some(&w5), 1e-5)
        .unwrap_err()
        .to_string();
    assert!(e.contains("weight") && e.contains("[6]"), "{e}");
    let flat = Tensor::zeros(g, &[6]).unwrap();
    assert!(group_norm(&flat, 3, None, None, 1e-5).is_err());
    assert!(group_norm(&x, 3, None, None, 0.0).is_err());
    let e = group_norm_silu(&x, 4, None, None, 1e-5)
        .unwrap_err()
        .to_string();
    assert!(e.contains("4 groups") && e.contains("6 channels"), "{e}");
    assert!(group_norm_silu(&x, 3, Some(&w), None, 1e-5).is_err());
}
