//! The buffer pool: a repeated forward + backward step allocates nothing new after the
//! first, and bytes in use return to their pre-step level once the graph and grads drop.
//! Alone in its own binary because it asserts on the device-wide pool counters.
use qemesh::ops::{self, elementwise as ew};
use qemesh::tensor::{Parameter, Tensor};
use qemesh::testing::{gpu, random_vec};

fn step(w: &Parameter, b: &Parameter, x: &Tensor) -> f32 {
    // h = silu(Σ_i x[n,i,1] * w[i,j] + b), a few shape ops, loss = mean.
    let xw = ops::mul(&ops::reshape(x, &[5, 7, 1]).unwrap(), &w.tensor()).unwrap();
    let h =
        ew::silu(&ops::add(&ops::sum(&xw, &[1], false).unwrap(), &b.tensor()).unwrap()).unwrap();
    let parts = ops::concat(
        &[&ops::narrow(&h, 1, 0, 4).unwrap(), &ew::square(&h).unwrap()],
        1,
    )
    .unwrap();
    let loss = ops::mean_all(&ops::permute(&parts, &[1, 0]).unwrap()).unwrap();
    let grads = loss.backward().unwrap();
    w.accumulate_grad(&grads).unwrap();
    b.accumulate_grad(&grads).unwrap();
    let value = loss.item().unwrap();
    // Read a gradient too, as an optimizer step would use it.
    assert!(w
        .grad()
        .unwrap()
        .to_vec()
        .unwrap()
        .iter()
        .all(|v| v.is_finite()));
    w.zero_grad();
    b.zero_grad();
    value
}

#[test]
fn repeated_step_allocates_nothing_and_frees_its_graph() {
    let g = gpu();
    let w = Parameter::new(g, "layer.weight", &[7, 13], &random_vec(1, 91, -0.5, 0.5)).unwrap();
    let b = Parameter::new(g, "layer.bias", &[13], &random_vec(2, 13, -0.5, 0.5)).unwrap();
    let x = Tensor::from_slice(g, &[5, 7], &random_vec(3, 35, -1.0, 1.0)).unwrap();
    g.sync().unwrap();
    let before = g.pool_stats();
    let first = step(&w, &b, &x);
    let after_first = g.pool_stats();
    assert_eq!(
        after_first.bytes_in_use, before.bytes_in_use,
        "step 1 left buffers in use: {before:?} -> {after_first:?}"
    );
    assert!(
        after_first.allocations > before.allocations,
        "the first step must allocate its working buffers"
    );
    for i in 2..=4 {
        let value = step(&w, &b, &x);
        assert_eq!(
            value, first,
            "step {i} computed a different loss from identical inputs"
        );
        let now = g.pool_stats();
        assert_eq!(
            now.allocations, after_first.allocations,
            "step {i} allocated new buffers: {after_first:?} -> {now:?}"
        );
        assert_eq!(now.bytes_allocated, after_first.bytes_allocated);
        assert_eq!(
            now.bytes_in_use, before.bytes_in_use,
            "step {i} leaked buffers"
        );
    }
    drop((w, b, x));
    assert!(
        g.pool_stats().bytes_in_use < before.bytes_in_use,
        "dropping parameters must release their buffers"
    );
}

#[test]
fn release_cached_hands_free_buffers_back_and_the_pool_refills() {
    // a device of its own: the shared one's counters belong to the test above
    let g = qemesh::gpu::Gpu::new().unwrap();
    let keep = Tensor::from_slice(&g, &[100], &random_vec(4, 100, -1.0, 1.0)).unwrap();
    let in_use = g.pool_stats().bytes_in_use;
    {
        let a = Tensor::from_slice(&g, &[5000], &random_vec(5, 5000, -1.0, 1.0)).unwrap();
        let b = ew::add_scalar(&a, 1.0).unwrap();
        assert_eq!(b.to_vec().unwrap()[7], a.to_vec().unwrap()[7] + 1.0);
    }
    let before = g.pool_stats();
    assert_eq!(before.bytes_in_use, in_use);
    assert!(before.bytes_cached >= 2 * 5000 * 4, "{before:?}");
    let released = g.release_cached().unwrap();
    let after = g.pool_stats();
    assert_eq!(released, before.bytes_cached);
    assert_eq!((after.bytes_cached, after.bytes_in_use), (0, in_use));
    assert_eq!(after.bytes_released, released);
    // live tensors keep their buffers, and new work allocates afresh
    assert_eq!(keep.to_vec().unwrap().len(), 100);
    let c = ew::mul_scalar(&keep, 2.0).unwrap();
    assert!(g.pool_stats().allocations > after.allocations);
    assert_eq!(c.to_vec().unwrap()[3], 2.0 * keep.to_vec().unwrap()[3]);
}
