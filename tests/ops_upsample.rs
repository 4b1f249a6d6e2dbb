//! Nearest x2 upsampling through the engine: forward and backward against the CPU
//! reference on odd sizes, a finite-difference check, and the rank error.
use qemesh::ops::{self, reference};
use qemesh::tensor::Tensor;
use qemesh::testing::{assert_close, gpu, grad_check, random_vec, GradCheck};

#[test]
fn upsample_matches_the_reference_both_ways() {
    let (shape, dims) = ([2, 3, 3, 5, 2], [3, 5, 2]);
    let planes = 6;
    let n = planes * 30;
    let x = random_vec(1, n, -1.0, 1.0);
    let gy = random_vec(2, n * 8, -1.0, 1.0);
    let xt = Tensor::from_slice(gpu(), &shape, &x)
        .unwrap()
        .requires_grad_leaf();
    let y = ops::upsample_nearest2(&xt).unwrap();
    assert_eq!(y.shape(), [2, 3, 6, 10, 4]);
    let want = reference::upsample2_forward(&x, planes, dims);
    assert_close(&y.to_vec().unwrap(), &want, 0.0, 0.0, "forward");
    let gyt = Tensor::from_slice(gpu(), y.shape(), &gy).unwrap();
    let grads = ops::sum_all(&ops::mul(&y, &gyt).unwrap())
        .unwrap()
        .backward()
        .unwrap();
    let want = reference::upsample2_backward(&gy, planes, dims);
    let got = grads.get(&xt).unwrap().to_vec().unwrap();
    assert_close(&got, &want, 1e-6, 1e-6, "backward");
}

#[test]
fn upsample_gradient_matches_finite_differences() {
    let shape = [1, 2, 3, 1, 2];
    let x = random_vec(3, 12, -1.0, 1.0);
    grad_check(&[(&shape, &x)], GradCheck::default(), "upsample", |t| {
        ops::upsample_nearest2(&t[0])
    });
}

#[test]
fn upsample_rejects_non_volumes() {
    let t = Tensor::zeros(gpu(), &[2, 3, 4]).unwrap();
    let msg = ops::upsample_nearest2(&t).expect_err("rank 3").to_string();
    assert!(msg.contains("upsample_nearest2"), "{msg}");
}
