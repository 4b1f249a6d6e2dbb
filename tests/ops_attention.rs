//! Multi-head self-attention, both ways it runs (the fused kernels and the matmuls with a
//! softmax): forward and backward vs f64 CPU references (odd T and head dims, logits scaled
//! up to prove the softmax stable), gradients vs finite differences.
use qemesh::ops::attention::{attention, attention_scaled, attention_with, AttentionImpl};
use qemesh::tensor::Tensor;
use qemesh::testing::{assert_close, gpu, grad_check, random_vec, GradCheck};

struct Reference {
    out: Vec<f32>,
    dq: Vec<f32>,
    dk: Vec<f32>,
    dv: Vec<f32>,
}

/// f64 attention over [B, T, E] with `h` heads, and its gradients for upstream `g`.
#[allow(clippy::too_many_arguments)]
fn cpu_attention(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    g: &[f32],
    b: usize,
    t: usize,
    e: usize,
    h: usize,
    scale: f64,
) -> Reference {
    let dh = e / h;
    let at = |x: &[f32], bi: usize, ti: usize, hi: usize, d: usize| {
        x[(bi * t + ti) * e + hi * dh + d] as f64
    };
    let n = b * t * e;
    let (mut out, mut dq, mut dk, mut dv) =
        (vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    for bi in 0..b {
        for hi in 0..h {
            for i in 0..t {
                let s: Vec<f64> = (0..t)
                    .map(|j| {
                        scale
                            * (0..dh)
                                .map(|d| at(q, bi, i, hi, d) * at(k, bi, j, hi, d))
                                .sum::<f64>()
                    })
                    .collect();
                let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let z: f64 = s.iter().map(|x| (x - m).exp()).sum();
                let p: Vec<f64> = s.iter().map(|x| (x - m).exp() / z).collect();
                let o: Vec<f64> = (0..dh)
                    .map(|d| (0..t).map(|j| p[j] * at(v, bi, j, hi, d)).sum())
                    .collect();
                let dp: Vec<f64> = (0..t)
                    .map(|j| {
                        (0..dh)
                            .map(|d| at(g, bi, i, hi, d) * at(v, bi, j, hi, d))
                            .sum()
                    })
                    .collect();
                let delta: f64 = (0..dh).map(|d| at(g, bi, i, hi, d) * o[d]).sum();
                let row = (bi * t + i) * e + hi * dh;
                out[row..row + dh].copy_from_slice(&o);
                for j in 0..t {
                    let ds = p[j] * (dp[j] - delta);
                    for d in 0..dh {
                        let ii = (bi * t + i) * e + hi * dh + d;
                        let jj = (bi * t + j) * e + hi * dh + d;
                        dq[ii] += scale * ds * at(k, bi, j, hi, d);
                        dk[jj] += scale * ds * at(q, bi, i, hi, d);
                        dv[jj] += p[j] * at(g, bi, i, hi, d);
                    }
                }
            }
        }
    }
    let f = |x: Vec<f64>| x.into_iter().map(|v| v as f32).collect();
    Reference {
        out: f(out),
        dq: f(dq),
        dk: f(dk),
        dv: f(dv),
    }
}

const IMPLS: [AttentionImpl; 2] = [AttentionImpl::Fused, AttentionImpl::Matmul];

fn check(b: usize, t: usize, e: usize, h: usize, logit_gain: f32, seed: u64) {
    for how in IMPLS {
        check_on(b, t, e, h, logit_gain, seed, how);
    }
}

fn check_on(
    b: usize,
    t: usize,
    e: usize,
    h: usize,
    logit_gain: f32,
    seed: u64,
    how: AttentionImpl,
) {
    let gpu = gpu();
    let n = b * t * e;
    let q: Vec<f32> = random_vec(seed, n, -1.0, 1.0)
        .iter()
        .map(|x| x * logit_gain)
        .collect();
    let k: Vec<f32> = random_vec(seed + 1, n, -1.0, 1.0)
        .iter()
        .map(|x| x * logit_gain)
        .collect();
    let v = random_vec(seed + 2, n, -1.0, 1.0);
    let up = random_vec(seed + 3, n, -1.0, 1.0);
    let scale = 1.0 / ((e / h) as f64).sqrt();
    let want = cpu_attention(&q, &k, &v, &up, b, t, e, h, scale);
    let shape = [b, t, e];
    let tq = Tensor::from_slice(gpu, &shape, &q)
        .unwrap()
        .requires_grad_leaf();
    let tk = Tensor::from_slice(gpu, &shape, &k)
        .unwrap()
        .requires_grad_leaf();
    let tv = Tensor::from_slice(gpu, &shape, &v)
        .unwrap()
        .requires_grad_leaf();
    let tup = Tensor::from_slice(gpu, &shape, &up).unwrap();
    let out = attention_with(&tq, &tk, &tv, h, scale as f32, how).unwrap();
    let what = format!("attention {how:?} B{b} T{t} E{e} H{h} gain {logit_gain}");
    let got = out.to_vec().unwrap();
    assert!(
        got.iter().all(|x| x.is_finite()),
        "{what}: non-finite output"
    );
    assert_close(&got, &want.out, 1e-4, 1e-5, &format!("{what}: out"));
    let loss = qemesh::ops::sum_all(&qemesh::ops::mul(&out, &tup).unwrap()).unwrap();
    let grads = loss.backward().unwrap();
    // Gradients carry the logit gain: compare relative to their own magnitude.
    for (name, t_, w) in [
        ("dq", &tq, &want.dq),
        ("dk", &tk, &want.dk),
        ("dv", &tv, &want.dv),
    ] {
        let got = grads.get(t_).unwrap().to_vec().unwrap();
        let mag = w.iter().fold(0.0f32, |m, x| m.max(x.abs()));
        assert_close(
            &got,
            w,
            2e-3,
            2e-4 * mag.max(1.0),
            &format!("{what}: {name}"),
        );
    }
}

#[test]
fn matches_cpu_reference_on_odd_sizes() {
    // Head dims 4 (4 rows per invocation; T = 37 leaves a ragged block), 5 (a partial vec4
    // chunk) and 20 (3, 2 and 1 rows per invocation in the forward, dq and dk/dv kernels,
    // five chunks). Few distinct head dims: each is
    // its own set of pipelines, and lavapipe compiles each for seconds on a cold cache.
    check(2, 37, 12, 3, 1.0, 1);
    check(2, 7, 15, 3, 1.0, 2);
    check(3, 19, 40, 2, 1.0, 3);
}

#[test]
fn many_workgroups_and_tiles_per_head() {
    // Head dim 20: 76 rows per workgroup tile, so T = 203 spans three tiles (the last with
    // 51 rows), and 68 / 102 / 203 row blocks of 3 / 2 / 1 rows (forward, dq, dk/dv) span
    // two to four workgroups of 64, the last ones partly idle.
    check(1, 203, 40, 2, 1.0, 4);
}

#[test]
fn large_logits_are_stable() {
    // q and k scaled by 50: logits up to ~2500·√Dh, far past f32 exp overflow (88) without
    // the running-max subtraction.
    check(2, 29, 12, 3, 50.0, 5);
    check(1, 64, 15, 3, 50.0, 6);
}

#[test]
fn gradients_match_finite_differences() {
    let (b, t, h, dh) = (2, 7, 3, 5);
    let shape = [b, t, h * dh];
    let n = b * t * h * dh;
    let q = random_vec(7, n, -1.0, 1.0);
    let k = random_vec(8, n, -1.0, 1.0);
    let v = random_vec(9, n, -1.0, 1.0);
    for how in IMPLS {
        grad_check(
            &[(&shape, &q), (&shape, &k), (&shape, &v)],
            GradCheck::default(),
            &format!("attention {how:?} T7 Dh5 H3 B2"),
            |ts| attention_with(&ts[0], &ts[1], &ts[2], h, 1.0 / (dh as f32).sqrt(), how),
        );
    }
}

#[test]
fn the_matmul_path_on_whole_vec4_rows_matches_the_reference() {
    // T = 64: the softmax's vec4 rows; T = 128 adds P V (n = Dh = 16, k = 128) computed
    // transposed on the subgroup matmul.
    check_on(2, 64, 32, 2, 1.0, 13, AttentionImpl::Matmul);
    check_on(1, 128, 32, 2, 4.0, 14, AttentionImpl::Matmul);
}

#[test]
fn the_default_is_the_matmul_path_for_training_on_cpu_adapters() {
    if std::env::var("QEMESH_ATTENTION").is_ok() {
        return; // forced either way
    }
    let g = gpu();
    let want = if g.tiled_kernels() {
        AttentionImpl::Fused
    } else {
        AttentionImpl::Matmul
    };
    assert_eq!(AttentionImpl::for_shape(g, 16, 4, 512, true).unwrap(), want);
    // forward only (sampling), or 64 x 4 x 4096^2 logits (16 GiB): fused on any adapter
    for (batch, tokens, backward) in [(16, 512, false), (64, 4096, true)] {
        assert_eq!(
            AttentionImpl::for_shape(g, batch, 4, tokens, backward).unwrap(),
            AttentionImpl::Fused
        );
    }
}

#[test]
fn only_the_requested_gradients_are_returned() {
    let g = gpu();
    let shape = [1, 5, 10];
    let q = Tensor::from_slice(g, &shape, &random_vec(10, 50, -1.0, 1.0))
        .unwrap()
        .requires_grad_leaf();
    let k = Tensor::from_slice(g, &shape, &random_vec(11, 50, -1.0, 1.0)).unwrap();
    let v = Tensor::from_slice(g, &shape, &random_vec(12, 50, -1.0, 1.0)).unwrap();
    let out = attention_scaled(&q, &k, &v, 2, 0.3).unwrap();
    let grads = qemesh::ops::sum_all(&out).unwrap().backward().unwrap();
    assert_eq!(grads.len(), 1);
    assert_eq!(grads.get(&q).unwrap().shape(), &shape);
}

#[test]
fn bad_shapes_are_errors() {
    let g = gpu();
    let a = Tensor::zeros(g, &[2, 5, 12]).unwrap();
    let b = Tensor::zeros(g, &[2, 6, 12]).unwrap();
    let e = attention(&a, &b, &a, 3).unwrap_err().to_string();
    assert!(e.contains("attention") && e.contains("[2, 6, 12]"), "{e}");
    let e = attention(&a, &a, &a, 5).unwrap_err().to_string();
    assert!(e.contains("5 heads"), "{e}");
    let wide = Tensor::zeros(g, &[1, 2, 130]).unwrap();
    assert!(attention(&wide, &wide, &wide, 1).is_err());
    assert!(attention(&a, &a, &a, 0).is_err());
}
