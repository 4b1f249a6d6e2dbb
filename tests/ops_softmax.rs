//! softmax over the last axis through the engine: the scalar rows (a length that is not a
//! multiple of 4) and the vec4 rows against a CPU reference, logits far from 0 (the running
//! max keeps exp from overflowing), the backward via finite differences, shape errors.
use qemesh::ops;
use qemesh::tensor::Tensor;
use qemesh::testing::{assert_close, gpu, grad_check, random_vec, GradCheck};

fn upload(shape: &[usize], data: &[f32]) -> Tensor {
    Tensor::from_slice(gpu(), shape, data).expect("upload")
}

/// Softmax of each row of `n`, in f64.
fn reference(x: &[f32], n: usize) -> Vec<f32> {
    x.chunks(n)
        .flat_map(|row| {
            let m = row.iter().fold(f64::MIN, |m, &v| m.max(v as f64));
            let e: Vec<f64> = row.iter().map(|&v| (v as f64 - m).exp()).collect();
            let l: f64 = e.iter().sum();
            e.into_iter().map(move |v| (v / l) as f32)
        })
        .collect()
}

#[test]
fn softmax_matches_the_reference_on_scalar_and_vec4_rows() {
    // 7 and 13: scalar rows; 16 and 512 (an attention row): vec4 rows. 70 rows: a partial
    // last workgroup. Offsets of +-80 would overflow exp without the running max.
    for (i, (shape, offset)) in [
        (vec![70, 7], 0.0),
        (vec![2, 5, 13], 80.0),
        (vec![70, 16], -80.0),
        (vec![3, 512], 40.0),
    ]
    .into_iter()
    .enumerate()
    {
        let n = *shape.last().unwrap();
        let len: usize = shape.iter().product();
        let x: Vec<f32> = random_vec(40 + i as u64, len, -6.0, 6.0)
            .into_iter()
            .map(|v| v + offset)
            .collect();
        let y = ops::softmax(&upload(&shape, &x)).unwrap();
        assert_eq!(y.shape(), &shape[..]);
        let got = y.to_vec().unwrap();
        assert_close(
            &got,
            &reference(&x, n),
            1e-5,
            1e-6,
            &format!("softmax {shape:?}"),
        );
        for row in got.chunks(n) {
            let s: f32 = row.iter().sum();
            assert!((s - 1.0).abs() < 1e-5, "{shape:?}: a row sums to {s}");
        }
    }
}

#[test]
fn softmax_gradient_matches_finite_differences() {
    for (i, shape) in [[3usize, 5], [2, 8]].into_iter().enumerate() {
        let x = random_vec(50 + i as u64, shape.iter().product(), -2.0, 2.0);
        grad_check(
            &[(&shape, &x)],
            GradCheck::default(),
            &format!("softmax {shape:?}"),
            |t| ops::softmax(&t[0]),
        );
    }
}

#[test]
fn softmax_of_an_empty_axis_is_a_clear_error() {
    let x = Tensor::from_slice(gpu(), &[3, 0], &[]).unwrap();
    let msg = ops::softmax(&x).unwrap_err().to_string();
    assert!(msg.contains("non-empty last axis"), "{msg}");
}
