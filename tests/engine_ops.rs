//! Elementwise, reduction and shape kernels: forward vs CPU references on odd sizes (not
//! multiples of the workgroup size) and backward vs finite differences.
use qemesh::ops::{self, elementwise as ew};
use qemesh::tensor::Tensor;
use qemesh::testing::{assert_close, gpu, grad_check, random_vec, GradCheck};

fn strides(shape: &[usize]) -> Vec<usize> {
    ops::contiguous_strides(shape)
}

/// CPU broadcasting binary op.
fn cpu_binary(
    a: &[f32],
    sa: &[usize],
    b: &[f32],
    sb: &[usize],
    f: impl Fn(f32, f32) -> f32,
) -> (Vec<f32>, Vec<usize>) {
    let out = ew::broadcast_shapes(sa, sb).unwrap();
    let n: usize = out.iter().product();
    let (ta, tb) = (strides(sa), strides(sb));
    let r = out.len();
    let mut v = Vec::with_capacity(n);
    for i in 0..n {
        let (mut rest, mut ia, mut ib) = (i, 0, 0);
        for d in (0..r).rev() {
            let c = rest % out[d];
            rest /= out[d];
            if let Some(k) = (d + sa.len()).checked_sub(r) {
                if sa[k] != 1 {
                    ia += c * ta[k];
                }
            }
            if let Some(k) = (d + sb.len()).checked_sub(r) {
                if sb[k] != 1 {
                    ib += c * tb[k];
                }
            }
        }
        v.push(f(a[ia], b[ib]));
    }
    (v, out)
}

type BinaryFn = fn(&Tensor, &Tensor) -> qemesh::Result<Tensor>;
type CpuFn = fn(f32, f32) -> f32;

#[test]
fn binary_broadcast_matches_cpu() {
    // the first four take the scalar kernels, the rest the vec4 ones (sizes of whole
    // vec4s): flat, b splat along the inner dim, b contiguous along it, a splat, and both
    // broadcast along different outer dims
    let cases: [(&[usize], &[usize]); 9] = [
        (&[1037], &[1037]),
        (&[3, 5, 7], &[5, 1]),
        (&[1, 9], &[11, 1]),
        (&[2, 1, 3], &[]),
        (&[1036], &[1036]),
        (&[3, 4, 8], &[4, 1]),
        (&[2, 3, 8], &[8]),
        (&[4, 1], &[3, 4, 8]),
        (&[6, 1, 4], &[1, 5, 4]),
    ];
    for (k, (sa, sb)) in cases.iter().enumerate() {
        let a = random_vec(k as u64, sa.iter().product(), -2.0, 2.0);
        let b = random_vec(100 + k as u64, sb.iter().product(), 0.5, 2.0);
        let ta = Tensor::from_slice(gpu(), sa, &a).unwrap();
        let tb = Tensor::from_slice(gpu(), sb, &b).unwrap();
        let ops: [(&str, BinaryFn, CpuFn); 7] = [
            ("add", ops::add, |x, y| x + y),
            ("sub", ops::sub, |x, y| x - y),
            ("mul", ops::mul, |x, y| x * y),
            ("div", ops::div, |x, y| x / y),
            ("maximum", ops::maximum, f32::max),
            ("minimum", ops::minimum, f32::min),
            ("greater_equal", ops::greater_equal, |x, y| {
                (x >= y) as u8 as f32
            }),
        ];
        for (name, op, f) in ops {
            let got = op(&ta, &tb).unwrap();
            let (want, shape) = cpu_binary(&a, sa, &b, sb, f);
            assert_eq!(got.shape(), shape.as_slice(), "{name} {sa:?} {sb:?}");
            assert_close(
                &got.to_vec().unwrap(),
                &want,
                1e-6,
                1e-6,
                &format!("{name} {sa:?} {sb:?}"),
            );
        }
    }
    assert!(ops::add(
        &Tensor::zeros(gpu(), &[3, 4]).unwrap(),
        &Tensor::zeros(gpu(), &[5]).unwrap()
    )
    .is_err());
}

#[test]
fn clamp_between_selects_and_routes_the_gradient() {
    // per-channel bounds [1, 3, 1] over [2, 3, 4]: values below, inside and above
    let x: Vec<f32> = (0..24).map(|i| i as f32 * 0.37 - 4.1).collect();
    let lo = [-1.0f32, 0.0, -3.0];
    let hi = [1.0f32, 2.5, -2.0];
    let tx = Tensor::from_slice(gpu(), &[2, 3, 4], &x)
        .unwrap()
        .requires_grad_leaf();
    let tlo = Tensor::from_slice(gpu(), &[1, 3, 1], &lo).unwrap();
    let thi = Tensor::from_slice(gpu(), &[1, 3, 1], &hi).unwrap();
    let y = tx.clamp_between(&tlo, &thi).unwrap();
    let want: Vec<f32> = (0..24)
        .map(|i| x[i].max(lo[(i / 4) % 3]).min(hi[(i / 4) % 3]))
        .collect();
    assert_close(&y.to_vec().unwrap(), &want, 0.0, 0.0, "clamp_between");
    let grads = y.sum_all().unwrap().backward().unwrap();
    let gx = grads.get(&tx).unwrap().to_vec().unwrap();
    for i in 0..24 {
        let inside = x[i] > lo[(i / 4) % 3] && x[i] < hi[(i / 4) % 3];
        assert_eq!(gx[i], inside as u8 as f32, "gradient of element {i}");
    }
}

#[test]
fn binary_backward_reduces_broadcast_dims() {
    // [3, 5] with [1, 5]: the scalar kernels; [3, 8] with [1, 8] and with [3, 1]: the vec4
    // ones, b contiguous along the inner dim and b splat
    let shapes: [(&[usize], &[usize]); 3] =
        [(&[3, 5], &[1, 5]), (&[3, 8], &[1, 8]), (&[3, 8], &[3, 1])];
    for (k, (sa, sb)) in shapes.into_iter().enumerate() {
        let (na, nb) = (sa.iter().product(), sb.iter().product());
        let a = random_vec(1 + 10 * k as u64, na, -1.0, 1.0);
        let b = random_vec(2 + 10 * k as u64, nb, 0.5, 1.5);
        // Denominators kept away from 0, where differences of a/b are meaningless.
        let a_pos = random_vec(3 + 10 * k as u64, na, 0.5, 1.5);
        for (name, op) in [
            ("add", ops::add as fn(&Tensor, &Tensor) -> _),
            ("sub", ops::sub),
            ("mul", ops::mul),
            ("div", ops::div),
            // a in [-1, 1] against b in [0.5, 1.5] and the reverse: both operands win
            // somewhere (the random values are ties with probability 0, where the gradient
            // jumps).
            ("maximum", ops::maximum),
            ("minimum", ops::minimum),
        ] {
            grad_check(&[(sa, &a), (sb, &b)], GradCheck::default(), name, |x| {
                op(&x[0], &x[1])
            });
            grad_check(&[(sb, &b), (sa, &a_pos)], GradCheck::default(), name, |x| {
                op(&x[0], &x[1])
            });
        }
    }
}

type UnaryCase = (
    &'static str,
    fn(&Tensor) -> qemesh::Result<Tensor>,
    fn(f32) -> f32,
    f32,
    f32,
);

fn unary_cases() -> Vec<UnaryCase> {
    fn sig(x: f32) -> f32 {
        1.0 / (1.0 + (-x).exp())
    }
    vec![
        ("silu", ew::silu, |x| x * sig(x), -4.0, 4.0),
        (
            "leaky_relu",
            |x| ew::leaky_relu(x, 0.2),
            |x| if x > 0.0 { x } else { 0.2 * x },
            -3.0,
            3.0,
        ),
        ("sigmoid", ew::sigmoid, sig, -6.0, 6.0),
        ("tanh", ew::tanh, f32::tanh, -3.0, 3.0),
        (
            "softplus",
            ew::softplus,
            |x| (1.0 + x.exp()).ln(),
            -5.0,
            5.0,
        ),
        ("exp", ew::exp, f32::exp, -3.0, 3.0),
        ("log", ew::log, f32::ln, 0.2, 4.0),
        ("sqrt", ew::sqrt, f32::sqrt, 0.2, 4.0),
        ("square", ew::square, |x| x * x, -3.0, 3.0),
        ("neg", ew::neg, |x| -x, -3.0, 3.0),
        ("abs", ew::abs, f32::abs, -3.0, 3.0),
        (
            "add_scalar",
            |x| ew::add_scalar(x, 1.5),
            |x| x + 1.5,
            -3.0,
            3.0,
        ),
        (
            "mul_scalar",
            |x| ew::mul_scalar(x, -0.7),
            |x| x * -0.7,
            -3.0,
            3.0,
        ),
    ]
}

#[test]
fn unary_matches_cpu() {
    for (i, (name, op, f, lo, hi)) in unary_cases().into_iter().enumerate() {
        // 3001: the scalar kernel; 3000: the vec4 one
        for n in [3001, 3000] {
            let x = random_vec(i as u64, n, lo, hi);
            let got = op(&Tensor::from_slice(gpu(), &[n], &x).unwrap())
                .unwrap()
                .to_vec()
                .unwrap();
            let want: Vec<f32> = x.iter().map(|&v| f(v)).collect();
            assert_close(&got, &want, 2e-5, 2e-6, &format!("{name} x{n}"));
        }
    }
    // Stability at large |x| (no inf/inf).
    let big = Tensor::from_slice(gpu(), &[4], &[-100.0, 100.0, -30.0, 30.0]).unwrap();
    assert_close(
        &ew::sigmoid(&big).unwrap().to_vec().unwrap(),
        &[0.0, 1.0, 0.0, 1.0],
        1e-6,
        1e-6,
        "sigmoid large",
    );
    assert_close(
        &ew::tanh(&big).unwrap().to_vec().unwrap(),
        &[-1.0, 1.0, -1.0, 1.0],
        1e-6,
        1e-6,
        "tanh large",
    );
    assert_close(
        &ew::softplus(&big).unwrap().to_vec().unwrap(),
        &[0.0, 100.0, 0.0, 30.0],
        1e-6,
        1e-6,
        "softplus large",
    );
}

#[test]
fn fill_writes_every_element_on_both_kernels() {
    // 3001 and 5 elements: the scalar kernel; 3000 and 4: the vec4 one. The buffer is
    // dirtied first (a pooled buffer holds whatever its last tensor left).
    let own = qemesh::gpu::Gpu::new().unwrap();
    for (n, entry) in [
        (3001, "fill"),
        (3000, "fill_vec4"),
        (5, "fill"),
        (4, "fill_vec4"),
    ] {
        let t = Tensor::from_slice(&own, &[n], &random_vec(n as u64, n, -1.0, 1.0)).unwrap();
        let ((), p) = own.profile(|| ew::fill_into(&t, 2.5)).unwrap();
        assert!(
            p.kernels.iter().any(|k| k.entry == entry),
            "{n} elements: {entry} ran"
        );
        assert_eq!(t.to_vec().unwrap(), vec![2.5; n], "{n} elements");
    }
}

#[test]
fn unary_gradients() {
    for (i, (name, op, _, lo, hi)) in unary_cases().into_iter().enumerate() {
        // Keep clear of the kinks of leaky_relu and abs, where differences are meaningless.
        // 23 elements: the scalar backward kernel; 24: the vec4 one.
        for n in [23usize, 24] {
            let x: Vec<f32> = random_vec(50 + i as u64, n, lo, hi)
                .into_iter()
                .map(|v| if v.abs() < 0.05 { v + 0.1 } else { v })
                .collect();
            grad_check(&[(&[n], &x)], GradCheck::default(), name, |t| op(&t[0]));
        }
    }
}

fn cpu_sum(x: &[f32], shape: &[usize], axes: &[usize]) -> Vec<f32> {
    let keep: Vec<usize> = shape
        .iter()
        .enumerate()
        .map(|(d, &s)| if axes.contains(&d) { 1 } else { s })
        .collect();
    let ks = strides(&keep);
    let mut out = vec![0f64; keep.iter().product()];
    let xs = strides(shape);
    for (i, &v) in x.iter().enumerate() {
        let mut o = 0;
        for d in 0..shape.len() {
            let c = (i / xs[d]) % shape[d];
            if !axes.contains(&d) {
                o += c * ks[d];
            }
        }
        out[o] += v as f64;
    }
    out.into_iter().map(|v| v as f32).collect()
}

#[test]
fn sum_and_mean_match_cpu() {
    let shape = [3, 7, 5, 11];
    let x = random_vec(7, shape.iter().product(), -1.0, 1.0);
    let t = Tensor::from_slice(gpu(), &shape, &x).unwrap();
    for axes in [
        vec![0],
        vec![1],
        vec![3],
        vec![0, 2],
        vec![1, 3],
        vec![0, 1, 2, 3],
        vec![],
    ] {
        let want = cpu_sum(&x, &shape, &axes);
        let s = ops::sum(&t, &axes, false).unwrap();
        let expect_shape: Vec<usize> = (0..4)
            .filter(|d| !axes.contains(d))
            .map(|d| shape[d])
            .collect();
        assert_eq!(s.shape(), expect_shape.as_slice());
        assert_close(
            &s.to_vec().unwrap(),
            &want,
            1e-5,
            1e-5,
            &format!("sum {axes:?}"),
        );
        let m = ops::mean(&t, &axes, true).unwrap();
        assert_eq!(m.rank(), 4);
        let count: usize = axes.iter().map(|&a| shape[a]).product();
        let want_mean: Vec<f32> = want.iter().map(|v| v / count as f32).collect();
        assert_close(
            &m.to_vec().unwrap(),
            &want_mean,
            1e-5,
            1e-6,
            &format!("mean {axes:?}"),
        );
    }
    // A long reduction that takes several chunked passes.
    let n = 300_001;
    let big = random_vec(8, n, 0.0, 1.0);
    let want: f64 = big.iter().map(|&v| v as f64).sum();
    let got = ops::sum_all(&Tensor::from_slice(gpu(), &[n], &big).unwrap()).unwrap();
    assert_eq!(got.shape(), &[] as &[usize]);
    assert_close(
        &[got.item().unwrap()],
        &[want as f32],
        1e-5,
        0.0,
        "sum_all of 300001",
    );
    let mean = ops::mean_all(&Tensor::from_slice(gpu(), &[n], &big).unwrap())
        .unwrap()
        .item()
        .unwrap();
    assert_close(
        &[mean],
        &[(want / n as f64) as f32],
        1e-5,
        0.0,
        "mean_all of 300001",
    );
}

#[test]
fn reduction_gradients() {
    let x = random_vec(9, 3 * 4 * 5, -1.0, 1.0);
    let s: &[usize] = &[3, 4, 5];
    grad_check(&[(s, &x)], GradCheck::default(), "sum [0,2]", |t| {
        ops::sum(&t[0], &[0, 2], false)
    });
    grad_check(&[(s, &x)], GradCheck::default(), "mean [1] keepdim", |t| {
        ops::mean(&t[0], &[1], true)
    });
    grad_check(&[(s, &x)], GradCheck::default(), "sum_all", |t| {
        ops::sum_all(&t[0])
    });
    grad_check(&[(s, &x)], GradCheck::default(), "mean_all", |t| {
        ops::mean_all(&t[0])
    });
}

#[test]
fn shape_ops_match_cpu() {
    let shape = [3, 5, 7];
    let x = random_vec(10, 105, -1.0, 1.0);
    let t = Tensor::from_slice(gpu(), &shape, &x).unwrap();
    // permute [2, 0, 1]: out[k][i][j] = x[i][j][k]
    let p = ops::permute(&t, &[2, 0, 1]).unwrap();
    assert_eq!(p.shape(), &[7, 3, 5]);
    let mut want = Vec::new();
    for k in 0..7 {
        for i in 0..3 {
            for j in 0..5 {
                want.push(x[(i * 5 + j) * 7 + k]);
            }
        }
    }
    assert_close(&p.to_vec().unwrap(), &want, 0.0, 0.0, "permute");
    // narrow axis 1, 1..4
    let n = ops::narrow(&t, 1, 1, 3).unwrap();
    let mut want = Vec::new();
    for i in 0..3 {
        for j in 1..4 {
            for k in 0..7 {
                want.push(x[(i * 5 + j) * 7 + k]);
            }
        }
    }
    assert_close(&n.to_vec().unwrap(), &want, 0.0, 0.0, "narrow");
    // concat along axis 1 of [3,5,7] and [3,2,7]
    let y = random_vec(11, 42, -1.0, 1.0);
    let ty = Tensor::from_slice(gpu(), &[3, 2, 7], &y).unwrap();
    let c = ops::concat(&[&t, &ty], 1).unwrap();
    assert_eq!(c.shape(), &[3, 7, 7]);
    let mut want = Vec::new();
    for i in 0..3 {
        want.extend_from_slice(&x[i * 35..(i + 1) * 35]);
        want.extend_from_slice(&y[i * 14..(i + 1) * 14]);
    }
    assert_close(&c.to_vec().unwrap(), &want, 0.0, 0.0, "concat");
    // reshape shares the buffer and keeps the data order
    let r = ops::reshape(&t, &[15, 7]).unwrap();
    assert_eq!(r.shape(), &[15, 7]);
    assert_close(&r.to_vec().unwrap(), &x, 0.0, 0.0, "reshape");
    assert!(ops::reshape(&t, &[4, 7]).is_err());
    assert!(ops::permute(&t, &[0, 0, 1]).is_err());
    assert!(ops::narrow(&t, 1, 3, 3).is_err());
    // expand [5,1] -> [3,5,4]
    let e = ops::expand(
        &Tensor::from_slice(gpu(), &[5, 1], &x[..5]).unwrap(),
        &[3, 5, 4],
    )
    .unwrap();
    let want: Vec<f32> = (0..60).map(|i| x[(i / 4) % 5]).collect();
    assert_close(&e.to_vec().unwrap(), &want, 0.0, 0.0, "expand");
}

/// `x` of `shape` (row-major) read at `offset + Σ c_d strides[d]` for every c of `out`.
fn cpu_strided(x: &[f32], out: &[usize], strides: &[usize], offset: usize) -> Vec<f32> {
    let n: usize = out.iter().product();
    (0..n)
        .map(|i| {
            let (mut rest, mut at) = (i, offset);
            for d in (0..out.len()).rev() {
                at += (rest % out[d]) * strides[d];
                rest /= out[d];
            }
            x[at]
        })
        .collect()
}

#[test]
fn shape_ops_move_whole_vec4s_where_the_strides_allow() {
    // gather / scatter run on vec4s where the innermost dim is contiguous in whole vec4s
    // and every stride and the offset are whole vec4s: the attention heads' permute, a
    // narrow at an aligned start, a concat (scatter), an expand (stride 0); and on floats
    // where they are not: a narrow at an unaligned start, a permute of the last axis.
    let own = qemesh::gpu::Gpu::new().unwrap();
    let put = |shape: &[usize], seed: u64| {
        let v = random_vec(seed, shape.iter().product(), -1.0, 1.0);
        (Tensor::from_slice(&own, shape, &v).unwrap(), v)
    };
    let check = |what: &str, got: &Tensor, want: Vec<f32>, p: &qemesh::gpu::Profile, vec4: bool| {
        assert_eq!(got.to_vec().unwrap(), want, "{what}");
        let ran = p.kernels.iter().any(|k| k.entry.ends_with("_vec4"));
        assert_eq!(ran, vec4, "{what}: vec4 entry chosen");
    };
    let (x, xv) = put(&[2, 6, 3, 8], 30);
    let (y, p) = own.profile(|| ops::permute(&x, &[0, 2, 1, 3])).unwrap();
    check(
        "permute heads",
        &y,
        cpu_strided(&xv, &[2, 3, 6, 8], &[144, 8, 24, 1], 0),
        &p,
        true,
    );
    let (y, p) = own.profile(|| ops::narrow(&x, 1, 2, 3)).unwrap();
    check(
        "narrow aligned",
        &y,
        cpu_strided(&xv, &[2, 3, 3, 8], &[144, 24, 8, 1], 48),
        &p,
        true,
    );
    let (z, zv) = put(&[3, 5, 6], 31);
    let (y, p) = own.profile(|| ops::narrow(&z, 2, 1, 4)).unwrap();
    check(
        "narrow unaligned",
        &y,
        cpu_strided(&zv, &[3, 5, 4], &[30, 6, 1], 1),
        &p,
        false,
    );
    let (y, p) = own.profile(|| ops::permute(&x, &[0, 1, 3, 2])).unwrap();
    check(
        "permute last",
        &y,
        cpu_strided(&xv, &[2, 6, 8, 3], &[144, 24, 1, 8], 0),
        &p,
        false,
    );
    let (e, ev) = put(&[5, 1, 4], 32);
    let (y, p) = own.profile(|| ops::expand(&e, &[3, 5, 2, 4])).unwrap();
    check(
        "expand",
        &y,
        cpu_strided(&ev, &[3, 5, 2, 4], &[0, 4, 0, 1], 0),
        &p,
        true,
    );
    let (a, av) = put(&[2, 3, 8], 33);
    let (b, bv) = put(&[2, 5, 8], 34);
    let (c, p) = own.profile(|| ops::concat(&[&a, &b], 1)).unwrap();
    let mut want = Vec::new();
    for i in 0..2 {
        want.extend_from_slice(&av[i * 24..(i + 1) * 24]);
        want.extend_from_slice(&bv[i * 40..(i + 1) * 40]);
    }
    check("concat", &c, want, &p, true);
}

#[test]
fn shape_gradients() {
    let x = random_vec(12, 3 * 5 * 2, -1.0, 1.0);
    let y = random_vec(13, 3 * 2 * 2, -1.0, 1.0);
    let s: &[usize] = &[3, 5, 2];
    let o = GradCheck::default();
    grad_check(&[(s, &x)], o, "permute", |t| {
        ops::permute(&t[0], &[1, 2, 0])
    });
    grad_check(&[(s, &x)], o, "narrow", |t| ops::narrow(&t[0], 1, 2, 2));
    grad_check(&[(s, &x)], o, "reshape", |t| ops::reshape(&t[0], &[15, 2]));
    grad_check(&[(s, &x), (&[3, 2, 2], &y)], o, "concat", |t| {
        ops::concat(&[&t[0], &t[1]], 1)
    });
    grad_check(&[(&[5, 1], &x[..5])], o, "expand", |t| {
        ops::expand(&t[0], &[2, 5, 3])
    });
}
