//! Nearest x2 upsampling through the engine: forward and backward against the CPU
//! reference on odd sizes, a finite-difference check, and the rank error.
use qemesh::ops::{self, reference};
use qemesh::tensor::Tensor;
use qemesh::testing::{assert_close, gpu, grad_check, random_vec, GradCheck};

#[test]
fn upsample_matches_the_reference_both_ways() {
    // One invocation per coarse voxel (odd coarse z), per pair of coarse z (z 2 mod 4) or
    // per 4 (z a multiple of 4): even and odd extents on every axis.
    let own = qemesh::gpu::Gpu::new().unwrap();
    for (seed, shape, entry) in [
        (1, [2, 3, 3, 5, 2], "pairs"),
        (3, [1, 2, 4, 3, 5], ""),
        (5, [3, 1, 1, 1, 7], ""),
        (7, [1, 2, 3, 3, 6], "pairs"),
        (9, [2, 2, 3, 5, 4], "quads"),
        (11, [1, 3, 2, 3, 12], "quads"),
    ] {
        let dims = [shape[2], shape[3], shape[4]];
        let planes = shape[0] * shape[1];
        let n = planes * dims.iter().product::<usize>();
        let x = random_vec(seed, n, -1.0, 1.0);
        let gy = random_vec(seed + 1, n * 8, -1.0, 1.0);
        let xt = Tensor::from_slice(&own, &shape, &x)
            .unwrap()
            .requires_grad_leaf();
        let (y, p) = own.profile(|| ops::upsample_nearest2(&xt)).unwrap();
        let forward = if entry.is_empty() {
            "upsample2_forward".to_string()
        } else {
            format!("upsample2_forward_{entry}")
        };
        assert!(
            p.kernels.iter().any(|k| k.entry == forward),
            "{shape:?}: {forward} ran"
        );
        assert_eq!(
            y.shape(),
            [shape[0], shape[1], 2 * dims[0], 2 * dims[1], 2 * dims[2]]
        );
        let want = reference::upsample2_forward(&x, planes, dims);
        assert_close(
            &y.to_vec().unwrap(),
            &want,
            0.0,
            0.0,
            &format!("forward {shape:?}"),
        );
        let gyt = Tensor::from_slice(&own, y.shape(), &gy).unwrap();
        let grads = ops::sum_all(&ops::mul(&y, &gyt).unwrap())
            .unwrap()
            .backward()
            .unwrap();
        let want = reference::upsample2_backward(&gy, planes, dims);
        let got = grads.get(&xt).unwrap().to_vec().unwrap();
        assert_close(&got, &want, 1e-6, 1e-6, &format!("backward {shape:?}"));
    }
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
