//! AdamW with global gradient-norm clipping and the weight EMA, against CPU references of
//! PyTorch's semantics (torch.nn.utils.clip_grad_norm_ then torch.optim.AdamW.step).
use qemesh::nn::{AdamW, Ema};
use qemesh::ops;
use qemesh::tensor::{Parameter, Tensor};
use qemesh::testing::{assert_close, gpu, random_vec};

/// Odd sizes; 1031 spans several norm partials, [1] is a lone scalar. 300 and 4 × 1030
/// take the vec4 kernels (the latter over two workgroups and 17 norm partials, the last
/// ragged), the others the scalar ones.
const SHAPES: [&[usize]; 6] = [&[7, 13], &[1], &[300], &[3, 5, 17], &[1031], &[4, 1030]];

struct Hyper {
    lr: f64,
    b1: f64,
    b2: f64,
    eps: f64,
    wd: f64,
    max_norm: Option<f64>,
}

/// The CPU reference: PyTorch's algorithm in f64.
struct RefAdamW {
    h: Hyper,
    params: Vec<Vec<f64>>,
    m: Vec<Vec<f64>>,
    v: Vec<Vec<f64>>,
    steps: Vec<i32>,
}

impl RefAdamW {
    fn new(h: Hyper, init: &[Vec<f32>]) -> Self {
        let params: Vec<Vec<f64>> = init
            .iter()
            .map(|p| p.iter().map(|&x| x as f64).collect())
            .collect();
        let zeros: Vec<Vec<f64>> = params.iter().map(|p| vec![0.0; p.len()]).collect();
        RefAdamW {
            h,
            m: zeros.clone(),
            v: zeros,
            steps: vec![0; params.len()],
            params,
        }
    }

    /// Returns the total norm clip_grad_norm_ reports.
    fn step(&mut self, grads: &[Option<Vec<f32>>]) -> f64 {
        let norm = grads
            .iter()
            .flatten()
            .flat_map(|g| g.iter())
            .map(|&x| (x as f64).powi(2))
            .sum::<f64>()
            .sqrt();
        let scale = match self.h.max_norm {
            Some(max) => (max / (norm + 1e-6)).min(1.0),
            None => 1.0,
        };
        let h = &self.h;
        for (i, g) in grads.iter().enumerate() {
            let Some(g) = g else { continue };
            self.steps[i] += 1;
            let t = self.steps[i];
            let bc1 = 1.0 - h.b1.powi(t);
            let bc2 = 1.0 - h.b2.powi(t);
            let state = self.params[i]
                .iter_mut()
                .zip(self.m[i].iter_mut())
                .zip(self.v[i].iter_mut());
            for (&gj, ((p, m), v)) in g.iter().zip(state) {
                let gj = gj as f64 * scale;
                *p *= 1.0 - h.lr * h.wd;
                *m = h.b1 * *m + (1.0 - h.b1) * gj;
                *v = h.b2 * *v + (1.0 - h.b2) * gj * gj;
                let denom = v.sqrt() / bc2.sqrt() + h.eps;
                *p -= h.lr / bc1 * *m / denom;
            }
        }
        norm
    }
}

fn as_f32(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

/// Give each parameter in `with_grad` the gradient `c` by back-propagating Σ p ⊙ c.
fn set_grads(params: &[Parameter], grads: &[Option<Vec<f32>>]) {
    let g = gpu();
    let mut loss: Option<Tensor> = None;
    for (p, c) in params.iter().zip(grads) {
        let Some(c) = c else { continue };
        let ct = Tensor::from_slice(g, p.shape(), c).unwrap();
        let term = ops::sum_all(&ops::mul(&p.tensor(), &ct).unwrap()).unwrap();
        loss = Some(match loss {
            Some(l) => ops::add(&l, &term).unwrap(),
            None => term,
        });
    }
    let grads = loss.unwrap().backward().unwrap();
    for p in params {
        p.zero_grad();
        p.accumulate_grad(&grads).unwrap();
    }
}

fn make_params(seed: u64) -> (Vec<Parameter>, Vec<Vec<f32>>) {
    let g = gpu();
    let init: Vec<Vec<f32>> = SHAPES
        .iter()
        .enumerate()
        .map(|(i, s)| random_vec(seed + i as u64, s.iter().product(), -1.0, 1.0))
        .collect();
    let params = SHAPES
        .iter()
        .zip(&init)
        .enumerate()
        .map(|(i, (s, v))| Parameter::new(g, format!("layer{i}.weight"), s, v).unwrap())
        .collect();
    (params, init)
}

/// Run 4 steps on GPU and CPU; the parameter `skip` gets no gradient in step 3.
fn run_against_reference(h: Hyper, grad_scale: f32, expect_clipped: bool) {
    let (params, init) = make_params(100);
    let refs: Vec<&Parameter> = params.iter().collect();
    let mut opt = AdamW::with(
        &refs,
        h.lr as f32,
        (h.b1 as f32, h.b2 as f32),
        h.eps as f32,
        h.wd as f32,
        h.max_norm.map(|m| m as f32),
    )
    .unwrap();
    let mut cpu = RefAdamW::new(h, &init);
    let skip = 2;
    for step in 1..=4u64 {
        let grads: Vec<Option<Vec<f32>>> = SHAPES
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let n = s.iter().product();
                (step != 3 || i != skip)
                    .then(|| random_vec(1000 * step + i as u64, n, -grad_scale, grad_scale))
            })
            .collect();
        set_grads(&params, &grads);
        opt.step(&refs).unwrap();
        let want_norm = cpu.step(&grads);
        let got_norm = opt.last_grad_norm().unwrap();
        if let Some(max_norm) = cpu.h.max_norm {
            let got = got_norm.expect("clipping computes the norm");
            assert!(
                (got as f64 - want_norm).abs() <= 1e-5 * want_norm,
                "step {step}: norm {got} vs {want_norm}"
            );
            let clipped = want_norm > max_norm;
            assert_eq!(clipped, expect_clipped, "step {step}: clipping engaged?");
        } else {
            assert_eq!(got_norm, None);
        }
        for (i, p) in params.iter().enumerate() {
            let what = format!("step {step}, {} {:?}", p.name(), p.shape());
            assert_close(
                &p.tensor().to_vec().unwrap(),
                &as_f32(&cpu.params[i]),
                2e-5,
                2e-6,
                &format!("{what}: weights"),
            );
        }
        // The moments show the clip scale directly (Adam's update itself is nearly
        // invariant to a common gradient scale).
        let state = opt.state_tensors();
        for (i, p) in params.iter().enumerate() {
            assert_eq!(state[2 * i].0, format!("{}.exp_avg", p.name()));
            let m = state[2 * i].1.to_vec().unwrap();
            let v = state[2 * i + 1].1.to_vec().unwrap();
            let what = format!("step {step}, {}", p.name());
            // Absolute slack: f32 rounding of the moment recurrences (cancellations in m).
            let (m_atol, v_atol) = (2e-7 * grad_scale, 2e-7 * grad_scale * grad_scale);
            assert_close(
                &m,
                &as_f32(&cpu.m[i]),
                2e-5,
                m_atol,
                &format!("{what}: exp_avg"),
            );
            assert_close(
                &v,
                &as_f32(&cpu.v[i]),
                2e-5,
                v_atol,
                &format!("{what}: exp_avg_sq"),
            );
        }
    }
    assert_eq!(opt.step, 4);
    let steps = opt.parameter_steps();
    assert_eq!(
        steps[skip].1, 3,
        "a parameter without a gradient must not advance"
    );
    assert_eq!(steps[0].1, 4);
}

#[test]
fn adamw_matches_pytorch_reference_with_clipping_engaged() {
    // Gradients of ~1 per element over 1.6k elements: norm ≈ 23, clipped to 1.
    run_against_reference(
        Hyper {
            lr: 1e-2,
            b1: 0.9,
            b2: 0.99,
            eps: 1e-8,
            wd: 0.1,
            max_norm: Some(1.0),
        },
        1.0,
        true,
    );
}

#[test]
fn adamw_matches_pytorch_reference_with_clipping_not_engaged() {
    run_against_reference(
        Hyper {
            lr: 3e-3,
            b1: 0.8,
            b2: 0.999,
            eps: 1e-6,
            wd: 0.0,
            max_norm: Some(100.0),
        },
        0.5,
        false,
    );
}

#[test]
fn adamw_matches_pytorch_reference_without_clipping() {
    run_against_reference(
        Hyper {
            lr: 1e-3,
            b1: 0.9,
            b2: 0.999,
            eps: 1e-8,
            wd: 0.01,
            max_norm: None,
        },
        2.0,
        false,
    );
}

#[test]
fn adamw_rejects_a_different_parameter_list() {
    let (params, _) = make_params(7);
    let refs: Vec<&Parameter> = params.iter().collect();
    let mut opt = AdamW::new(&refs).unwrap();
    let err = opt.step(&refs[1..]).unwrap_err().to_string();
    assert!(err.contains("given 5 parameters, built for 6"), "{err}");
    let swapped = [refs[1], refs[0], refs[2], refs[3], refs[4], refs[5]];
    let err = opt.step(&swapped).unwrap_err().to_string();
    assert!(
        err.contains("layer1.weight") && err.contains("layer0.weight"),
        "{err}"
    );
    assert!(AdamW::new(&[]).is_err());
    opt.betas = (0.9, 1.0);
    let err = opt.step(&refs).unwrap_err().to_string();
    assert!(err.contains("betas"), "{err}");
    assert!(AdamW::with(&refs, 1e-3, (0.9, 0.999), 1e-8, 0.0, Some(0.0)).is_err());
    assert!(AdamW::with(&refs, f32::NAN, (0.9, 0.999), 1e-8, 0.0, None).is_err());
    assert!(AdamW::new(&[refs[0], refs[0]]).is_err());
}

#[test]
fn ema_follows_the_weights_with_its_decay() {
    let g = gpu();
    let (params, init) = make_params(55);
    let refs: Vec<&Parameter> = params.iter().collect();
    let decay = 0.9f32;
    let mut ema = Ema::new(&refs, decay).unwrap();
    let mut shadow: Vec<Vec<f64>> = init
        .iter()
        .map(|v| v.iter().map(|&x| x as f64).collect())
        .collect();
    for round in 0..3u64 {
        for (i, p) in params.iter().enumerate() {
            let v = random_vec(500 + 10 * round + i as u64, p.tensor().numel(), -2.0, 2.0);
            p.load(&v).unwrap();
            for (s, &x) in shadow[i].iter_mut().zip(&v) {
                *s = decay as f64 * *s + (1.0 - decay as f64) * x as f64;
            }
        }
        ema.update(&refs).unwrap();
    }
    for (i, p) in params.iter().enumerate() {
        let got = ema.shadow(p.name()).unwrap().to_vec().unwrap();
        assert_close(
            &got,
            &as_f32(&shadow[i]),
            1e-5,
            1e-6,
            &format!("ema {}", p.name()),
        );
    }
    assert_eq!(ema.updates, 3);
    // copy_to puts the shadow weights into the live parameters.
    ema.copy_to(&refs).unwrap();
    for (i, p) in params.iter().enumerate() {
        assert_close(
            &p.tensor().to_vec().unwrap(),
            &as_f32(&shadow[i]),
            1e-5,
            1e-6,
            &format!("copy_to {}", p.name()),
        );
    }
    assert!(Ema::new(&refs, 1.5).is_err());
    // Warmed up, update n uses min(decay, (1 + n) / (10 + n)): 0.1, then 2/11, ...
    let w = Parameter::new(g, "w", &[2], &[0.0, 4.0]).unwrap();
    let mut warm = Ema::new(&[&w], 0.998).unwrap();
    warm.warmup = true;
    let mut want = [0.0f64, 4.0];
    for (n, v) in [[1.0f32, 2.0], [3.0, -1.0], [5.0, 0.5]].iter().enumerate() {
        let d = (1.0 + n as f64) / (10.0 + n as f64);
        assert!((warm.current_decay() as f64 - d).abs() < 1e-7);
        w.load(v).unwrap();
        warm.update(&[&w]).unwrap();
        for (s, &x) in want.iter_mut().zip(v) {
            *s = d * *s + (1.0 - d) * x as f64;
        }
    }
    assert_close(
        &warm.shadow("w").unwrap().to_vec().unwrap(),
        &as_f32(&want),
        1e-6,
        1e-6,
        "warmed-up decay",
    );
    warm.updates = 10_000;
    assert_eq!(
        warm.current_decay(),
        0.998,
        "the decay takes over late in a run"
    );
    // The default decay barely moves after one update.
    let w = Parameter::new(g, "w", &[3], &[1.0, 2.0, 3.0]).unwrap();
    let mut slow = Ema::new(&[&w], qemesh::nn::ema::DEFAULT_DECAY).unwrap();
    w.load(&[2.0, 2.0, 2.0]).unwrap();
    slow.update(&[&w]).unwrap();
    assert_close(
        &slow.shadow("w").unwrap().to_vec().unwrap(),
        &[1.001, 2.0, 2.999],
        1e-6,
        1e-6,
        "default decay",
    );
}
