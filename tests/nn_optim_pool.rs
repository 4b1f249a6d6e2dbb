//! A full training step (forward, backward, gradient accumulation, clipped AdamW step, EMA
//! update) allocates nothing new after the first step. Alone in its own binary because it
//! asserts on the device-wide pool counters.
use qemesh::nn::{AdamW, Ema};
use qemesh::ops::{self, elementwise as ew};
use qemesh::tensor::{Parameter, Tensor};
use qemesh::testing::{gpu, random_vec};

fn train_step(params: &[&Parameter], x: &Tensor, opt: &mut AdamW, ema: &mut Ema) -> f32 {
    let (w, b) = (params[0], params[1]);
    let xw = ops::mul(&ops::reshape(x, &[5, 7, 1]).unwrap(), &w.tensor()).unwrap();
    let h =
        ew::silu(&ops::add(&ops::sum(&xw, &[1], false).unwrap(), &b.tensor()).unwrap()).unwrap();
    let loss = ops::mean_all(&ew::square(&h).unwrap()).unwrap();
    let grads = loss.backward().unwrap();
    for p in params {
        p.accumulate_grad(&grads).unwrap();
    }
    drop(grads);
    let value = loss.item().unwrap();
    opt.step(params).unwrap();
    ema.update(params).unwrap();
    opt.zero_grad(params);
    value
}

#[test]
fn training_step_allocates_nothing_after_the_first() {
    let g = gpu();
    let w = Parameter::new(g, "w", &[7, 13], &random_vec(1, 91, -0.5, 0.5)).unwrap();
    let b = Parameter::new(g, "b", &[13], &random_vec(2, 13, -0.5, 0.5)).unwrap();
    let x = Tensor::from_slice(g, &[5, 7], &random_vec(3, 35, -1.0, 1.0)).unwrap();
    let params = [&w, &b];
    let mut opt = AdamW::with(&params, 1e-2, (0.9, 0.999), 1e-8, 0.01, Some(0.05)).unwrap();
    let mut ema = Ema::new(&params, 0.999).unwrap();
    g.sync().unwrap();
    let before = g.pool_stats();
    let first = train_step(&params, &x, &mut opt, &mut ema);
    g.sync().unwrap();
    let after_first = g.pool_stats();
    assert_eq!(
        after_first.bytes_in_use, before.bytes_in_use,
        "step 1 left buffers in use: {before:?} -> {after_first:?}"
    );
    let mut last = first;
    for i in 2..=5 {
        last = train_step(&params, &x, &mut opt, &mut ema);
        g.sync().unwrap();
        let now = g.pool_stats();
        assert_eq!(
            now.allocations, after_first.allocations,
            "step {i} allocated new buffers: {after_first:?} -> {now:?}"
        );
        assert_eq!(
            now.bytes_in_use, before.bytes_in_use,
            "step {i} leaked buffers"
        );
    }
    // The steps did train: the loss went down and clipping was on.
    assert!(last < first, "loss {first} -> {last}");
    let norm = opt.last_grad_norm().unwrap().unwrap();
    assert!(norm.is_finite() && norm > 0.0, "grad norm {norm}");
}
