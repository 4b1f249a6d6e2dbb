//! Losses: forward vs f64 CPU references on sizes that are not multiples of a workgroup's
//! share, weighted (masked) means, overflow-free BCE, and gradients vs finite differences.
use qemesh::ops::loss::{self, Loss};
use qemesh::tensor::Tensor;
use qemesh::testing::{assert_close, gpu, grad_check, random_vec, GradCheck};

fn term(kind: Loss, a: f64, b: f64) -> f64 {
    match kind {
        Loss::Mse => (a - b) * (a - b),
        Loss::L1 => (a - b).abs(),
        Loss::BceWithLogits => {
            // The textbook form, in f64 where it does not overflow for |a| ≤ 100.
            let p = 1.0 / (1.0 + (-a).exp());
            -(b * p.ln() + (1.0 - b) * (1.0 - p).ln())
        }
        Loss::KlNormal => 0.5 * (a * a + b.exp() - 1.0 - b),
    }
}

fn cpu_loss(kind: Loss, a: &[f32], b: &[f32], w: Option<&[f32]>) -> f32 {
    let (mut num, mut den) = (0.0f64, 0.0f64);
    for i in 0..a.len() {
        let wi = w.map_or(1.0, |w| w[i] as f64);
        num += wi * term(kind, a[i] as f64, b[i] as f64);
        den += wi;
    }
    (num / den) as f32
}

const KINDS: [Loss; 4] = [Loss::Mse, Loss::L1, Loss::BceWithLogits, Loss::KlNormal];

fn inputs(kind: Loss, seed: u64, n: usize) -> (Vec<f32>, Vec<f32>) {
    let a = random_vec(seed, n, -2.0, 2.0);
    let b = match kind {
        Loss::BceWithLogits => random_vec(seed + 1, n, 0.0, 1.0),
        _ => random_vec(seed + 1, n, -2.0, 2.0),
    };
    (a, b)
}

#[test]
fn losses_match_cpu_reference_plain_and_weighted() {
    let g = gpu();
    // 5003: two full partial blocks (2048 elements each) and a ragged third.
    let n = 5003;
    for (s, kind) in KINDS.into_iter().enumerate() {
        let (a, b) = inputs(kind, 10 + s as u64, n);
        let w: Vec<f32> = random_vec(20 + s as u64, n, 0.0, 1.0)
            .into_iter()
            .map(|x| if x < 0.3 { 0.0 } else { x })
            .collect();
        let ta = Tensor::from_slice(g, &[7, 1, 707], &a[..7 * 707]).unwrap();
        let tb = Tensor::from_slice(g, &[7, 1, 707], &b[..7 * 707]).unwrap();
        let got = loss::weighted_loss(kind, &ta, &tb, None).unwrap();
        assert_eq!(got.shape(), &[] as &[usize]);
        let want = cpu_loss(kind, &a[..4949], &b[..4949], None);
        assert_close(
            &[got.item().unwrap()],
            &[want],
            1e-5,
            1e-6,
            &format!("{kind:?}"),
        );

        let ta = Tensor::from_slice(g, &[n], &a).unwrap();
        let tb = Tensor::from_slice(g, &[n], &b).unwrap();
        let tw = Tensor::from_slice(g, &[n], &w).unwrap();
        let got = loss::weighted_loss(kind, &ta, &tb, Some(&tw)).unwrap();
        let want = cpu_loss(kind, &a, &b, Some(&w));
        assert_close(
            &[got.item().unwrap()],
            &[want],
            1e-5,
            1e-6,
            &format!("{kind:?} weighted"),
        );
    }
}

#[test]
fn convenience_functions_are_the_plain_means() {
    let g = gpu();
    let (a, b) = inputs(Loss::Mse, 3, 301);
    let ta = Tensor::from_slice(g, &[301], &a).unwrap();
    let tb = Tensor::from_slice(g, &[301], &b).unwrap();
    let bce_b: Vec<f32> = b.iter().map(|x| (x + 2.0) / 4.0).collect();
    let tbce = Tensor::from_slice(g, &[301], &bce_b).unwrap();
    let cases = [
        (
            loss::mse(&ta, &tb).unwrap(),
            cpu_loss(Loss::Mse, &a, &b, None),
        ),
        (
            loss::l1(&ta, &tb).unwrap(),
            cpu_loss(Loss::L1, &a, &b, None),
        ),
        (
            loss::bce_with_logits(&ta, &tbce).unwrap(),
            cpu_loss(Loss::BceWithLogits, &a, &bce_b, None),
        ),
        (
            loss::kl_normal(&ta, &tb).unwrap(),
            cpu_loss(Loss::KlNormal, &a, &b, None),
        ),
    ];
    for (i, (got, want)) in cases.into_iter().enumerate() {
        assert_close(
            &[got.item().unwrap()],
            &[want],
            1e-5,
            1e-6,
            &format!("case {i}"),
        );
    }
}

#[test]
fn bce_with_logits_is_finite_and_exact_for_huge_logits() {
    let g = gpu();
    let x = [-100.0f32, -30.0, 0.0, 30.0, 100.0, 95.0];
    let y = [0.0f32, 1.0, 0.5, 0.0, 1.0, 0.0];
    let tx = Tensor::from_slice(g, &[6], &x)
        .unwrap()
        .requires_grad_leaf();
    let ty = Tensor::from_slice(g, &[6], &y).unwrap();
    let l = loss::bce_with_logits(&tx, &ty).unwrap();
    // Per element: max(x,0) - x y + log1p(e^-|x|), in f64.
    let want: f64 = x
        .iter()
        .zip(&y)
        .map(|(&x, &y)| {
            let (x, y) = (x as f64, y as f64);
            x.max(0.0) - x * y + (-x.abs()).exp().ln_1p()
        })
        .sum::<f64>()
        / 6.0;
    assert_close(
        &[l.item().unwrap()],
        &[want as f32],
        1e-6,
        1e-6,
        "bce huge logits",
    );
    let grads = l.backward().unwrap();
    let dx = grads.get(&tx).unwrap().to_vec().unwrap();
    let want_dx: Vec<f32> = x
        .iter()
        .zip(&y)
        .map(|(&x, &y)| ((1.0 / (1.0 + (-(x as f64)).exp()) - y as f64) / 6.0) as f32)
        .collect();
    assert_close(&dx, &want_dx, 1e-5, 1e-7, "bce gradient huge logits");
}

#[test]
fn l1_subgradient_is_zero_where_equal() {
    let g = gpu();
    let a = Tensor::from_slice(g, &[4], &[1.0, 2.0, 3.0, -1.0])
        .unwrap()
        .requires_grad_leaf();
    let b = Tensor::from_slice(g, &[4], &[1.0, 1.0, 5.0, -1.0]).unwrap();
    let grads = loss::l1(&a, &b).unwrap().backward().unwrap();
    let d = grads.get(&a).unwrap().to_vec().unwrap();
    assert_eq!(d, vec![0.0, 0.25, -0.25, 0.0]);
}

#[test]
fn all_zero_mask_gives_zero_loss_and_gradient() {
    let g = gpu();
    let a = Tensor::from_slice(g, &[3], &[1.0, 2.0, 3.0])
        .unwrap()
        .requires_grad_leaf();
    let b = Tensor::zeros(g, &[3]).unwrap();
    let w = Tensor::zeros(g, &[3]).unwrap();
    let l = loss::weighted_loss(Loss::Mse, &a, &b, Some(&w)).unwrap();
    assert_eq!(l.item().unwrap(), 0.0);
    let d = l.backward().unwrap().get(&a).unwrap().to_vec().unwrap();
    assert_eq!(d, vec![0.0; 3]);
}

#[test]
fn loss_gradients_match_finite_differences() {
    let n = 13;
    for (s, kind) in KINDS.into_iter().enumerate() {
        let (a, mut b) = inputs(kind, 40 + s as u64, n);
        if kind == Loss::L1 {
            // Keep |a - b| well above the finite-difference step (the kink at 0).
            for (bi, ai) in b.iter_mut().zip(&a) {
                if (*bi - ai).abs() < 0.1 {
                    *bi = ai + 0.5;
                }
            }
        }
        let w = random_vec(50 + s as u64, n, 0.0, 2.0);
        grad_check(
            &[(&[n], &a), (&[n], &b)],
            GradCheck::default(),
            &format!("{kind:?}"),
            |t| loss::weighted_loss(kind, &t[0], &t[1], None),
        );
        let gpu_w = Tensor::from_slice(gpu(), &[n], &w).unwrap();
        grad_check(
            &[(&[n], &a), (&[n], &b)],
            GradCheck::default(),
            &format!("{kind:?} weighted"),
            |t| loss::weighted_loss(kind, &t[0], &t[1], Some(&gpu_w)),
        );
    }
}

#[test]
fn bad_shapes_are_errors() {
    let g = gpu();
    let a = Tensor::zeros(g, &[3, 4]).unwrap();
    let b = Tensor::zeros(g, &[4, 3]).unwrap();
    let e = loss::mse(&a, &b).unwrap_err().to_string();
    assert!(e.contains("mse") && e.contains("[4, 3]"), "{e}");
    let w = Tensor::zeros(g, &[12]).unwrap();
    let e = loss::weighted_loss(Loss::L1, &a, &a, Some(&w))
        .unwrap_err()
        .to_string();
    assert!(e.contains("weight"), "{e}");
    let empty = Tensor::zeros(g, &[0]).unwrap();
    assert!(loss::mse(&empty, &empty).is_err());
}
