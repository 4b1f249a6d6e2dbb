//! The latent-diffusion side: the U-Net's kernels (timestep embedding, dropout) against CPU
//! references, the schedule against closed-form values, DDIM (S = T, η = 1) against DDPM
//! step for step, the U-Net's gradients by finite differences on a micro instance,
//! sampling determinism, clipped sampling, the latent normalisations, and (with the
//! trainer) an overfitting test: a handful of latents become the samples.
use qemesh::model::config::LatentNorm;
use qemesh::model::config::{Prediction, UnetConfig};
use qemesh::model::diffusion::{
    apply_step, clipped_eps, ddim_coefs, ddim_timesteps, ddpm_coefs, predicted_eps, q_sample,
    sample, target, ClipRange, Sampler, Schedule,
};
use qemesh::model::latents::LatentStats;
use qemesh::model::unet::Unet;
use qemesh::nn::Ctx;
use qemesh::ops::{self, diffusion as dops, random};
use qemesh::tensor::{no_grad, Tensor};
use qemesh::testing::{assert_close, gpu, grad_check, random_vec, GradCheck};

/// The micro U-Net of `testing::MICRO_UNET_CONFIG` (8 and 16 channels at 4³ and 2³,
/// attention at both and in the middle, 4 heads) with this file's training settings: six
/// steps, a checkpoint every three, EMA decay 0.9.
fn micro() -> UnetConfig {
    let mut cfg = UnetConfig::from_json(qemesh::testing::MICRO_UNET_CONFIG).unwrap();
    let t = &mut cfg.train;
    (t.batch, t.warmup_steps, t.max_steps) = (3, 5, 6);
    (t.ema_decay, t.checkpoint_every, t.keep_checkpoints) = (0.9, 3, 2);
    cfg
}

#[test]
fn timestep_embedding_matches_the_reference() {
    // 5 rows (not a multiple of the workgroup), width 22 (odd half), t up to 999
    let t = [0.0f32, 1.0, 17.0, 500.0, 999.0];
    let tt = Tensor::from_slice(gpu(), &[5], &t).unwrap();
    let got = dops::timestep_embedding(&tt, 22).unwrap();
    assert_eq!(got.shape(), [5, 22]);
    let want = dops::timestep_embedding_cpu(&t, 22);
    assert_close(
        &got.to_vec().unwrap(),
        &want,
        0.0,
        3e-4,
        "timestep embedding",
    );
    // row 0 (t = 0) is [1.., 0..]
    assert_eq!(want[0], 1.0);
    assert_eq!(want[11], 0.0);
    let e = dops::timestep_embedding(&tt, 7).unwrap_err().to_string();
    assert!(e.contains("even"), "{e}");
}

#[test]
fn dropout_mask_matches_the_reference_and_keeps_the_mean() {
    let n = 10_007;
    let x = Tensor::from_vec(gpu(), &[n], vec![1.0; n]).unwrap();
    let y = dops::dropout(&x, 0.25, 9, 3).unwrap().to_vec().unwrap();
    let want = dops::dropout_mask_cpu(n, 0.25, 9, 3);
    assert_eq!(y, want, "mask differs from the CPU reference");
    let kept = y.iter().filter(|&&v| v > 0.0).count() as f64 / n as f64;
    assert!((kept - 0.75).abs() < 0.02, "kept fraction {kept}");
    let mean = y.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
    assert!((mean - 1.0).abs() < 0.03, "mean {mean}");
    // another offset, another mask; p = 0 is the identity
    let z = dops::dropout(&x, 0.25, 9, 4).unwrap().to_vec().unwrap();
    assert_ne!(y, z);
    assert_eq!(
        dops::dropout(&x, 0.0, 9, 3).unwrap().to_vec().unwrap(),
        vec![1.0; n]
    );
    assert!(dops::dropout(&x, 1.0, 9, 3).is_err());
}

#[test]
fn dropout_gradient_matches_finite_differences() {
    let x = random_vec(4, 37, -1.0, 1.0);
    grad_check(&[(&[37], &x)], GradCheck::default(), "dropout", |t| {
        dops::dropout(&t[0], 0.3, 5, 1)
    });
}

#[test]
fn schedule_matches_closed_form_values() {
    let s = Schedule::linear(1000, 1e-4, 2e-2);
    assert!((s.betas[0] - 1e-4).abs() < 1e-15 && (s.betas[999] - 2e-2).abs() < 1e-15);
    // ᾱ_t = exp(Σ ln(1 - β_s)), β_s = β_0 + s·Δ: against the product, in closed form for
    // small t (1 - β_0)(1 - β_0 - Δ), and DDPM's well-known ᾱ_T ≈ 4.04e-5.
    let delta = (2e-2 - 1e-4) / 999.0;
    assert!((s.alphas_cumprod[0] - (1.0 - 1e-4)).abs() < 1e-15);
    assert!((s.alphas_cumprod[1] - (1.0 - 1e-4) * (1.0 - 1e-4 - delta)).abs() < 1e-15);
    for t in [10usize, 250, 500, 999] {
        let log: f64 = (0..=t)
            .map(|k| (1.0 - (1e-4 + k as f64 * delta)).ln())
            .sum();
        assert!((s.alphas_cumprod[t] - log.exp()).abs() < 1e-12 * log.exp().max(1e-3));
    }
    let last = s.alphas_cumprod[999];
    assert!((last - 4.0358e-5).abs() < 2e-8, "alpha_bar_T {last:e}");
    // second-order expansion: ln ᾱ_t ≈ -Σβ - Σβ²/2
    let t = 100usize;
    let sum: f64 = (0..=t).map(|k| 1e-4 + k as f64 * delta).sum();
    let sum2: f64 = (0..=t).map(|k| (1e-4 + k as f64 * delta).powi(2)).sum();
    assert!((s.alphas_cumprod[t].ln() + sum + sum2 / 2.0).abs() < 1e-6);
}

#[test]
fn ddim_with_all_steps_and_eta_one_is_ddpm() {
    let s = Schedule::linear(1000, 1e-4, 2e-2);
    let ts = ddim_timesteps(1000, 1000).unwrap();
    assert_eq!(ts.len(), 1000);
    for (i, &t) in ts.iter().enumerate() {
        assert_eq!(t, 999 - i);
        let a = ddpm_coefs(&s, t);
        let b = ddim_coefs(&s, t, ts.get(i + 1).copied(), 1.0);
        let close = |x: f64, y: f64| (x - y).abs() <= 1e-9 * (1.0 + x.abs());
        assert!(
            close(a.a, b.a) && close(a.b, b.b) && close(a.sigma, b.sigma),
            "t {t}: DDPM {a:?} vs DDIM {b:?}"
        );
    }
    // and the per-step mean and variance of the GPU step: x_t, ε̂ fixed, many z draws
    let n = 20_000;
    let x = Tensor::from_vec(gpu(), &[n], vec![0.7; n]).unwrap();
    let eps = Tensor::from_vec(gpu(), &[n], vec![-0.3; n]).unwrap();
    let z = random::normal(gpu(), &[n], 1, 0).unwrap();
    let c = ddim_coefs(&s, 500, Some(499), 1.0);
    let y = apply_step(&x, &eps, &c, Some(&z))
        .unwrap()
        .to_vec()
        .unwrap();
    let mean = y.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
    let var = y.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n as f64;
    let alpha = 1.0 - s.betas[500];
    let ab = s.alphas_cumprod[500];
    let want_mean = (0.7 - s.betas[500] / (1.0 - ab).sqrt() * -0.3) / alpha.sqrt();
    let want_var = s.posterior_variance(500);
    assert!((mean - want_mean).abs() < 4.0 * want_var.sqrt() / (n as f64).sqrt());
    assert!(
        (var / want_var - 1.0).abs() < 0.05,
        "variance {var} vs {want_var}"
    );
    // fewer steps end at t = 0 with no noise
    let plan = Sampler::Ddim {
        spacing: qemesh::model::diffusion::Spacing::Leading,
        steps: 50,
        eta: 0.0,
    }
    .plan(&s)
    .unwrap();
    assert_eq!((plan.len(), plan[0].t, plan[49].t), (50, 980, 0));
    assert!(plan.iter().all(|c| c.sigma == 0.0));
    assert!(ddim_timesteps(1000, 1001).is_err());
}

#[test]
fn trailing_spacing_starts_at_the_last_timestep() {
    use qemesh::model::diffusion::{ddim_timesteps_spaced, Spacing};
    let lead = ddim_timesteps_spaced(1000, 50, Spacing::Leading).unwrap();
    let trail = ddim_timesteps_spaced(1000, 50, Spacing::Trailing).unwrap();
    assert_eq!(lead, ddim_timesteps(1000, 50).unwrap());
    assert_eq!((lead.len(), lead[0], lead[49]), (50, 980, 0));
    assert_eq!(
        (trail.len(), trail[0], trail[1], trail[49]),
        (50, 999, 979, 19)
    );
    assert!(trail.windows(2).all(|w| w[0] > w[1]));
    // all T steps: both are every timestep; S = 3 of T = 10: 9, 6, 3 (uneven T/S)
    let all: Vec<usize> = (0..10).rev().collect();
    assert_eq!(
        ddim_timesteps_spaced(10, 10, Spacing::Trailing).unwrap(),
        all
    );
    assert_eq!(
        ddim_timesteps_spaced(10, 3, Spacing::Trailing).unwrap(),
        [9, 6, 3]
    );
    assert!(ddim_timesteps_spaced(10, 11, Spacing::Trailing).is_err());
    // the sampler's plan follows the spacing, and its name says so
    let s = Schedule::linear(1000, 1e-4, 2e-2);
    let sampler = Sampler::Ddim {
        steps: 50,
        eta: 0.0,
        spacing: Spacing::Trailing,
    };
    let plan = sampler.plan(&s).unwrap();
    assert_eq!((plan[0].t, plan[49].t), (999, 19));
    assert_eq!(sampler.name(), "ddim-50 eta 0 trailing");
}

#[test]
fn guidance_mixes_the_conditional_and_null_outputs() {
    use qemesh::model::diffusion::{sample_from, sample_noise, Guidance, Spacing};
    // Every weight random, so that the label reaches the output.
    let unet = Unet::new(gpu(), &micro(), 3, 4, 2, 2).unwrap();
    for (i, v) in unet.store.vars().iter().enumerate() {
        let n = v.parameter().tensor().numel();
        v.parameter()
            .load(&random_vec(100 + i as u64, n, -0.2, 0.2))
            .unwrap();
    }
    let s = Sampler::Ddim {
        steps: 3,
        eta: 0.0,
        spacing: Spacing::Trailing,
    };
    let ids = [0u64, 1];
    let x = || sample_noise(gpu(), &[2, 3, 4, 4, 4], 9, &ids, 0).unwrap();
    let run = |labels: Option<&[usize]>, g: Option<Guidance>| {
        sample_from(&unet, &s, x(), labels, None, g, 9, &ids, |_, _| Ok(()))
    };
    let get =
        |labels: &[usize], g: Option<Guidance>| run(Some(labels), g).unwrap().to_vec().unwrap();
    let null = unet.null_label();
    let cond = get(&[0, 1], None);
    let uncond = get(&[null, null], None);
    let w1 = get(&[0, 1], Some(Guidance { weight: 1.0 }));
    let w0 = get(&[0, 1], Some(Guidance { weight: 0.0 }));
    let w3 = get(&[0, 1], Some(Guidance { weight: 3.0 }));
    assert_close(&w1, &cond, 1e-4, 1e-5, "weight 1 is the conditional model");
    assert_close(&w0, &uncond, 1e-4, 1e-5, "weight 0 is the null label");
    let diff = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max)
    };
    assert!(diff(&cond, &uncond) > 1e-3, "the label changes the output");
    assert!(
        diff(&w3, &cond) > 1e-3,
        "weight 3 moves past the conditional output"
    );
    let e = run(None, Some(Guidance { weight: 2.0 }))
        .unwrap_err()
        .to_string();
    assert!(e.contains("conditional U-Net"), "{e}");
    let e = run(Some(&[0, 1]), Some(Guidance { weight: -1.0 }))
        .unwrap_err()
        .to_string();
    assert!(e.contains(">= 0"), "{e}");
}

#[test]
fn q_sample_mixes_signal_and_noise_by_the_schedule() {
    let s = Schedule::linear(1000, 1e-4, 2e-2);
    let x0 = Tensor::from_vec(gpu(), &[2, 1, 1, 1, 3], vec![1.0; 6]).unwrap();
    let e = Tensor::from_vec(gpu(), &[2, 1, 1, 1, 3], vec![2.0; 6]).unwrap();
    let y = q_sample(&s, &x0, &e, &[0, 999]).unwrap().to_vec().unwrap();
    let f = |t: usize| {
        let ab = s.alphas_cumprod[t];
        (ab.sqrt() + 2.0 * (1.0 - ab).sqrt()) as f32
    };
    assert_close(
        &y,
        &[f(0), f(0), f(0), f(999), f(999), f(999)],
        1e-6,
        1e-6,
        "q_sample",
    );
}

#[test]
fn unet_gradients_match_finite_differences() {
    let mut cfg = micro();
    cfg.dropout = 0.0;
    for classes in [0usize, 2] {
        let unet = Unet::new(gpu(), &cfg, 3, 4, classes, 5).unwrap();
        // zero-initialised output layers would hide every other gradient: give them values
        for name in ["conv_out.weight", "conv_out.bias"] {
            let p = unet.store.get(name).unwrap();
            let n = p.parameter().tensor().numel();
            p.parameter().load(&random_vec(8, n, -0.2, 0.2)).unwrap();
        }
        for v in unet.store.vars() {
            if v.name().ends_with("conv2.weight") || v.name().contains("proj_out") {
                let n = v.parameter().tensor().numel();
                v.parameter().load(&random_vec(9, n, -0.1, 0.1)).unwrap();
            }
        }
        let x = random_vec(1, 2 * 3 * 64, -1.0, 1.0);
        let xt = Tensor::from_slice(gpu(), &[2, 3, 4, 4, 4], &x).unwrap();
        let target =
            Tensor::from_vec(gpu(), &[2, 3, 4, 4, 4], random_vec(2, 384, -1.0, 1.0)).unwrap();
        let labels = [1usize, 2];
        let lab = (classes > 0).then_some(&labels[..]);
        let loss_of = || ops::mse(&unet.forward(&xt, &[3, 700], lab, &Ctx::eval())?, &target);
        let loss = loss_of().unwrap();
        let grads = loss.backward().unwrap();
        let mut names = vec![
            "time_embed.0.weight",
            "conv_in.weight",
            "down.0.res.0.conv1.weight",
            "down.0.res.0.time_emb_proj.bias",
            "down.0.attn.qkv.weight",
            "down.1.res.0.skip.weight",
            "mid.attn.proj_out.weight",
            "mid.res2.norm2.weight",
            "up.1.res.skip.bias",
            "up.1.up.conv.weight",
            "up.0.attn.norm.bias",
            "conv_out.weight",
        ];
        if classes > 0 {
            names.push("label_emb.weight");
        }
        let failures = qemesh::testing::check_parameter_gradients(
            &unet.store,
            &grads,
            &names,
            (1e-2, 1e-6),
            (0.03, 2e-5),
            || loss_of().unwrap().item().unwrap() as f64,
        );
        assert!(
            failures.is_empty(),
            "classes {classes}: {}",
            failures.join("; ")
        );
    }
}

/// The U-Net on a second device forced onto the workgroup-tiled conv3d and matmul kernels
/// (what discrete GPUs run): the register kernels' output and every parameter gradient.
#[test]
fn tiled_gpu_kernels_give_the_same_unet_gradients() {
    use qemesh::gpu::{Gpu, KernelVariants};
    let mut cfg = micro();
    cfg.dropout = 0.0;
    let tiled = Gpu::new().unwrap();
    tiled.set_kernel_variants(KernelVariants::Tiled);
    let x = random_vec(11, 2 * 3 * 64, -1.0, 1.0);
    let run = |g: &Gpu| {
        let unet = Unet::new(g, &cfg, 3, 4, 0, 5).unwrap();
        // non-zero output layers, so every gradient is non-zero
        for v in unet.store.vars() {
            if v.name().starts_with("conv_out") || v.name().contains("proj_out") {
                let n = v.parameter().tensor().numel();
                v.parameter().load(&random_vec(12, n, -0.2, 0.2)).unwrap();
            }
        }
        let xt = Tensor::from_slice(g, &[2, 3, 4, 4, 4], &x).unwrap();
        let y = unet.forward(&xt, &[3, 700], None, &Ctx::eval()).unwrap();
        let out = y.to_vec().unwrap();
        let grads = ops::sum_all(&ops::mul(&y, &y).unwrap())
            .unwrap()
            .backward()
            .unwrap();
        let per_var = qemesh::testing::gradients_by_name(&unet.store, &grads);
        (out, per_var)
    };
    let (want_out, want_grads) = run(gpu());
    let (out, grads) = run(&tiled);
    assert_close(&out, &want_out, 1e-3, 1e-5, "output");
    qemesh::testing::assert_same_gradients(&grads, &want_grads, 2e-3);
}

#[test]
fn fresh_unet_predicts_zero_and_dropout_only_acts_in_training() {
    let cfg = micro();
    let unet = Unet::new(gpu(), &cfg, 3, 4, 0, 1).unwrap();
    let x = Tensor::from_vec(gpu(), &[1, 3, 4, 4, 4], random_vec(3, 192, -1.0, 1.0)).unwrap();
    let _g = no_grad();
    // zero-initialised conv_out: ε̂ = 0 before training
    let y = unet
        .forward(&x, &[10], None, &Ctx::eval())
        .unwrap()
        .to_vec()
        .unwrap();
    assert!(y.iter().all(|&v| v == 0.0));
    for v in unet.store.vars() {
        if v.name().starts_with("conv_out") || v.name().ends_with("conv2.weight") {
            let n = v.parameter().tensor().numel();
            v.parameter().load(&random_vec(4, n, -0.2, 0.2)).unwrap();
        }
    }
    let e1 = unet
        .forward(&x, &[10], None, &Ctx::eval())
        .unwrap()
        .to_vec()
        .unwrap();
    let e2 = unet
        .forward(&x, &[10], None, &Ctx::eval())
        .unwrap()
        .to_vec()
        .unwrap();
    assert_eq!(e1, e2);
    let t1 = unet
        .forward(&x, &[10], None, &Ctx::train(1, 0))
        .unwrap()
        .to_vec()
        .unwrap();
    let t2 = unet
        .forward(&x, &[10], None, &Ctx::train(1, 0))
        .unwrap()
        .to_vec()
        .unwrap();
    let t3 = unet
        .forward(&x, &[10], None, &Ctx::train(1, 1))
        .unwrap()
        .to_vec()
        .unwrap();
    assert_eq!(t1, t2, "the same (seed, step) must redraw the same masks");
    assert_ne!(t1, e1);
    assert_ne!(t1, t3);
    // errors name the problem
    let e = unet
        .forward(&x, &[1000], None, &Ctx::eval())
        .unwrap_err()
        .to_string();
    assert!(e.contains("timestep 1000"), "{e}");
    let e = unet
        .forward(&x, &[1], Some(&[0]), &Ctx::eval())
        .unwrap_err()
        .to_string();
    assert!(e.contains("unconditional"), "{e}");
    let e = Unet::new(gpu(), &cfg, 3, 5, 0, 1).unwrap_err().to_string();
    assert!(e.contains("does not halve"), "{e}");
}

#[test]
fn sampling_is_deterministic_and_independent_of_the_batch() {
    let unet = random_output_unet();
    let s = Sampler::Ddim {
        steps: 5,
        eta: 1.0,
        spacing: qemesh::model::diffusion::Spacing::Leading,
    };
    let a = sample(&unet, &s, None, None, 7, &[0, 1, 2], |_, _| {})
        .unwrap()
        .to_vec()
        .unwrap();
    let b = sample(&unet, &s, None, None, 7, &[0, 1, 2], |_, _| {})
        .unwrap()
        .to_vec()
        .unwrap();
    assert_eq!(a, b);
    // sample 1 alone is sample 1 of the batch
    let one = sample(&unet, &s, None, None, 7, &[1], |_, _| {})
        .unwrap()
        .to_vec()
        .unwrap();
    assert_eq!(&a[192..384], &one[..]);
    let other = sample(&unet, &s, None, None, 8, &[1], |_, _| {})
        .unwrap()
        .to_vec()
        .unwrap();
    assert_ne!(one, other);
}

/// A micro U-Net whose output layer has random weights (a fresh one predicts ε̂ = 0).
fn random_output_unet() -> Unet {
    let unet = Unet::new(gpu(), &micro(), 3, 4, 0, 2).unwrap();
    for v in unet.store.vars() {
        if v.name().starts_with("conv_out") {
            let n = v.parameter().tensor().numel();
            v.parameter().load(&random_vec(5, n, -0.1, 0.1)).unwrap();
        }
    }
    unet
}

#[test]
fn v_targets_give_back_the_noise() {
    let s = Schedule::linear(1000, 1e-4, 2e-2);
    let shape = [3usize, 2, 2, 2, 2];
    let n: usize = shape.iter().product();
    let x0 = Tensor::from_slice(gpu(), &shape, &random_vec(3, n, -2.0, 2.0)).unwrap();
    let e = Tensor::from_slice(gpu(), &shape, &random_vec(4, n, -2.0, 2.0)).unwrap();
    let t = [0usize, 400, 999];
    let eps_target = target(&s, Prediction::Epsilon, &x0, &e, &t).unwrap();
    assert_eq!(eps_target.to_vec().unwrap(), e.to_vec().unwrap());
    let v = target(&s, Prediction::V, &x0, &e, &t)
        .unwrap()
        .to_vec()
        .unwrap();
    let (xv, ev) = (x0.to_vec().unwrap(), e.to_vec().unwrap());
    let per = n / 3;
    for (i, got) in v.iter().enumerate() {
        let ab = s.alphas_cumprod[t[i / per]];
        let want = ab.sqrt() * ev[i] as f64 - (1.0 - ab).sqrt() * xv[i] as f64;
        assert!((*got as f64 - want).abs() < 1e-5, "v[{i}] {got} vs {want}");
    }
    // a perfect v̂ at x_t gives back ε, row by row (each row at its own t)
    let x_t = q_sample(&s, &x0, &e, &t).unwrap();
    for (r, &tr) in t.iter().enumerate() {
        let row = |x: &Tensor| x.narrow(0, r, 1).unwrap();
        let vt = Tensor::from_slice(gpu(), &[1, 2, 2, 2, 2], &v[r * per..(r + 1) * per]).unwrap();
        let got = predicted_eps(&s, Prediction::V, tr, &row(&x_t), &vt).unwrap();
        assert_close(
            &got.to_vec().unwrap(),
            &ev[r * per..(r + 1) * per],
            1e-4,
            1e-4,
            &format!("ε from v at t = {tr}"),
        );
    }
}

#[test]
fn clipped_eps_is_the_noise_of_the_clipped_x0() {
    let s = Schedule::linear(1000, 1e-4, 2e-2);
    let shape = [2usize, 3, 2, 2, 2];
    let n: usize = shape.iter().product();
    let x = random_vec(1, n, -2.0, 2.0);
    let e = random_vec(2, n, -1.5, 1.5);
    let (tx, te) = (
        Tensor::from_slice(gpu(), &shape, &x).unwrap(),
        Tensor::from_slice(gpu(), &shape, &e).unwrap(),
    );
    let (lo, hi) = ([-0.5f32, -1.0, 0.2], [0.5f32, 0.0, 0.3]);
    let clip = ClipRange::new(gpu(), &lo, &hi).unwrap();
    let wide = ClipRange::new(gpu(), &[-1e6; 3], &[1e6; 3]).unwrap();
    for t in [0usize, 37, 500, 999] {
        let ab = s.alphas_cumprod[t];
        let got = clipped_eps(&s, t, &tx, &te, &clip)
            .unwrap()
            .to_vec()
            .unwrap();
        let want: Vec<f32> = (0..n)
            .map(|i| {
                let ch = (i / 8) % 3;
                let x0 = ((x[i] as f64 - (1.0 - ab).sqrt() * e[i] as f64) / ab.sqrt())
                    .clamp(lo[ch] as f64, hi[ch] as f64);
                ((x[i] as f64 - ab.sqrt() * x0) / (1.0 - ab).sqrt()) as f32
            })
            .collect();
        assert_close(&got, &want, 2e-3, 2e-4, &format!("clipped ε at t = {t}"));
        // a range that clips nothing leaves ε̂ as it is
        let same = clipped_eps(&s, t, &tx, &te, &wide)
            .unwrap()
            .to_vec()
            .unwrap();
        assert_close(&same, &e, 2e-3, 2e-4, &format!("unclipped ε at t = {t}"));
    }
    assert!(ClipRange::new(gpu(), &[1.0], &[0.0]).is_err());
    assert!(ClipRange::new(gpu(), &[0.0, 0.0], &[1.0]).is_err());
}

#[test]
fn clipped_sampling_ends_inside_the_range() {
    let unet = random_output_unet();
    let s = Sampler::Ddim {
        steps: 5,
        eta: 0.0,
        spacing: qemesh::model::diffusion::Spacing::Leading,
    };
    let ids = [0u64, 1];
    let free = sample(&unet, &s, None, None, 7, &ids, |_, _| {})
        .unwrap()
        .to_vec()
        .unwrap();
    let (lo, hi) = ([-0.1f32, -0.2, 0.0], [0.1f32, 0.0, 0.05]);
    let clip = ClipRange::new(gpu(), &lo, &hi).unwrap();
    let clipped = sample(&unet, &s, None, Some(&clip), 7, &ids, |_, _| {})
        .unwrap()
        .to_vec()
        .unwrap();
    // DDIM's last step returns x̂_0 itself, so every value is inside its channel's range
    let plane = 64;
    for (i, v) in clipped.iter().enumerate() {
        let ch = (i / plane) % 3;
        assert!(
            *v >= lo[ch] - 1e-5 && *v <= hi[ch] + 1e-5,
            "value {i} = {v} outside [{}, {}]",
            lo[ch],
            hi[ch]
        );
    }
    assert!(
        free.iter().any(|v| v.abs() > 0.2),
        "the unclipped sampler stays inside the range too: the test shows nothing"
    );
}

#[test]
fn latent_normalisations_round_trip_and_keep_old_files_readable() {
    // 5 rows of 3 channels × 7 values, each channel on its own offset and scale
    let (rows, c, per) = (5usize, 3usize, 7usize);
    let raw = random_vec(9, rows * c * per, -1.0, 1.0);
    let data: Vec<f32> = raw
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let ch = (i / per) % c;
            [0.0f32, 4.0, -2.0][ch] + [1.0f32, 6.0, 0.1][ch] * v * v.abs()
        })
        .collect();
    let channel = |v: &[f32], ch: usize| -> Vec<f64> {
        v.iter()
            .enumerate()
            .filter(|(i, _)| (i / per) % c == ch)
            .map(|(_, x)| *x as f64)
            .collect()
    };
    for norm in [LatentNorm::MinMax, LatentNorm::Standard] {
        let st = LatentStats::of_with(&data, rows, c, norm).unwrap();
        let x = st.normalize_host(&data, per);
        let (lo, hi) = st.normalized_range();
        for ch in 0..c {
            let v = channel(&x, ch);
            let mean = v.iter().sum::<f64>() / v.len() as f64;
            let var = v.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / v.len() as f64;
            let (mn, mx) = v
                .iter()
                .fold((f64::MAX, f64::MIN), |(a, b), &y| (a.min(y), b.max(y)));
            match norm {
                LatentNorm::MinMax => {
                    assert!(
                        (mn + 1.0).abs() < 1e-5 && (mx - 1.0).abs() < 1e-5,
                        "{norm:?} {ch}"
                    );
                }
                LatentNorm::Standard => {
                    assert!(
                        mean.abs() < 1e-5 && (var - 1.0).abs() < 1e-4,
                        "{norm:?} {ch}: {mean} {var}"
                    );
                }
            }
            assert!((lo[ch] as f64 - mn).abs() < 1e-5 && (hi[ch] as f64 - mx).abs() < 1e-5);
        }
        let t = Tensor::from_slice(gpu(), &[rows, c, per], &x).unwrap();
        let back = st.denormalize(&t).unwrap().to_vec().unwrap();
        assert_close(&back, &data, 1e-5, 1e-5, &format!("{norm:?} round trip"));
        let file = std::path::Path::new("stats.json");
        assert_eq!(LatentStats::from_json(&st.to_json(), file).unwrap(), st);
    }
    // a file written before the normalisation field: min / max, and it serialises back
    // without the new fields, so older checkpoints still resume
    let old = r#"{"min":[-1.0,0.5],"max":[3.0,2.5]}"#;
    let st = LatentStats::from_json(old, std::path::Path::new("old.json")).unwrap();
    assert_eq!(st.norm, LatentNorm::MinMax);
    assert_eq!(st.to_json(), old);
    let err = LatentStats::from_json(
        r#"{"min":[0.0],"max":[1.0],"norm":"standard","mean":[0.5]}"#,
        std::path::Path::new("bad.json"),
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("bad.json") && err.contains("std"), "{err}");
}

mod training {
    use super::{LatentNorm, LatentStats, Prediction};
    use std::path::{Path, PathBuf};
    use std::sync::OnceLock;

    use qemesh::data::synth::Category;
    use qemesh::model::config::UnetConfig;
    use qemesh::model::latents::LatentCache;
    use qemesh::model::{Vae, VaeConfig};
    use qemesh::testing::{gpu, prepare_synth_dataset, temp_dir};
    use qemesh::train::diffusion::{
        load_diffusion, train_diffusion, LatentSource, TrainDiffusionOptions,
    };
    use qemesh::train::vae::save_weights;

    /// tests/model_vae.rs's micro VAE (16³ cells, 4 × 4³ latent), untrained.
    const MICRO_VAE: &str = qemesh::testing::MICRO_VAE_CONFIG;

    /// Three chairs and a table in train at 16³, and a micro VAE file; made once.
    pub(super) fn fixture() -> &'static (PathBuf, PathBuf) {
        static F: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
        F.get_or_init(|| {
            let out = prepare_synth_dataset(
                "model-diff",
                &[(Category::Chair, 3), (Category::Table, 1)],
                &["chair_0", "chair_1", "chair_2", "table_0"],
                &[],
                16,
                3000,
                200,
            );
            let vae = Vae::new(gpu(), &VaeConfig::from_json(MICRO_VAE).unwrap(), 3).unwrap();
            let path = temp_dir("model-diff-vae").join("vae.safetensors");
            save_weights(&vae, &path, 0).unwrap();
            (out, path)
        })
    }

    pub(super) fn options(out: &Path) -> TrainDiffusionOptions {
        let (data, vae) = fixture().clone();
        let mut cfg = super::micro();
        cfg.train.batch = 2;
        TrainDiffusionOptions {
            latents: LatentSource::Encode { data, vae },
            vae: None,
            config: cfg,
            out: out.to_path_buf(),
            resume: false,
            seed: 4,
            conditional: false,
            progress: false,
            stop_at: None,
        }
    }

    /// A micro U-Net (one level, 8 channels) on a short schedule: T = 100 with β up to 0.1,
    /// so ᾱ_T ≈ 0.005 and x_T is noise; no dropout, a high learning rate, a fast EMA.
    const OVERFIT_UNET: &str = r#"{
      "name": "unet_overfit", "base_channels": 8, "channel_mult": [1], "res_blocks": 1,
      "attention_max_side": 0, "heads": 1, "dropout": 0.0, "time_embed_mult": 2,
      "diffusion": { "timesteps": 100, "beta_start": 1e-3, "beta_end": 0.1 },
      "train": { "batch": 48, "lr": 3e-2, "weight_decay": 0.0, "warmup_steps": 10,
        "max_steps": 250, "clip": 1.0, "ema_decay": 0.9, "checkpoint_every": 1000,
        "keep_checkpoints": 1, "sample_every": 0, "sample_count": 0, "sample_steps": 10 }
    }"#;

    /// Euclidean distance of two latents.
    fn distance(a: &[f32], b: &[f32]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| ((x - y) as f64).powi(2))
            .sum::<f64>()
            .sqrt()
    }

    /// Issue 10 item 6. Trained through `train_diffusion` on a cache of three latents, the
    /// EMA weights sample those latents back: every sample (DDIM-20 from fresh noise,
    /// de-normalised) lies within a quarter of the latents' smallest spacing of one of
    /// them (their mean, what a model that learnt only the average would give, is 0.67 of
    /// it away), and every latent is some sample's nearest (no collapse onto one of them).
    /// Undertrained (1 or 30 steps, or lr 1e-5) the worst sample is 5–16 spacings away.
    #[test]
    fn a_handful_of_latents_become_the_samples() {
        overfit("model-diff-overfit", |_| {});
    }

    /// The same with v-prediction on standard-normalised latents.
    #[test]
    fn a_handful_of_latents_become_the_samples_with_v_prediction() {
        overfit("model-diff-overfit-v", |c| {
            c.diffusion.prediction = Prediction::V;
            c.diffusion.latent_norm = LatentNorm::Standard;
        });
    }

    fn overfit(name: &str, configure: fn(&mut UnetConfig)) {
        use qemesh::model::diffusion::{sample, Sampler};
        let dir = temp_dir(name);
        // 2 × 2³ latents: a level per channel and a ramp along axis r (channel 1 on its own
        // scale and offset, so the statistics' normalisation has to be undone)
        let (c, n, distinct) = (2usize, 2usize, 3usize);
        let plane = n * n * n;
        let levels = [[-1.0f32, 1.0], [1.0, 1.0], [0.0, 4.5]];
        let ramp = [0.6f32, -1.5];
        let latents: Vec<Vec<f32>> = (0..distinct)
            .map(|r| {
                let mut v = Vec::with_capacity(c * plane);
                for ch in 0..c {
                    for cell in 0..plane {
                        let ijk = [cell / (n * n), cell / n % n, cell % n];
                        let p = ijk[r] as f32 / (n - 1) as f32 * 2.0 - 1.0;
                        v.push(levels[r][ch] + ramp[ch] * p);
                    }
                }
                v
            })
            .collect();
        // each latent 16 times: a batch of 48 rows is 48 (latent, timestep, noise) draws
        // per step, which a micro U-Net this small needs to fit in a few hundred steps
        let copies = 16;
        let rows = distinct * copies;
        let data: Vec<f32> = (0..rows)
            .flat_map(|r| latents[r % distinct].clone())
            .collect();
        let mut cache = LatentCache {
            path: PathBuf::new(),
            channels: c,
            side: n,
            stats: LatentStats::of(&data, rows, c).unwrap(),
            data,
            shape_ids: (0..rows)
                .map(|r| format!("latent_{}_copy_{}", r % distinct, r / distinct))
                .collect(),
            categories: vec![None; rows],
            vae_hash: "none".into(),
        };
        cache.save(&dir.join("latents")).unwrap();
        let run = dir.join("run");
        let opts = TrainDiffusionOptions {
            latents: LatentSource::Cache(dir.join("latents")),
            vae: None,
            config: {
                let mut c = UnetConfig::from_json(OVERFIT_UNET).unwrap();
                configure(&mut c);
                c
            },
            out: run.clone(),
            resume: false,
            seed: 1,
            conditional: false,
            progress: false,
            stop_at: None,
        };
        train_diffusion(gpu(), &opts).unwrap();
        let (unet, stats, _) = load_diffusion(gpu(), &run.join("diffusion.safetensors")).unwrap();
        let ids: Vec<u64> = (0..16).collect();
        let ddim = Sampler::Ddim {
            spacing: qemesh::model::diffusion::Spacing::Leading,
            steps: 20,
            eta: 0.0,
        };
        let x = sample(&unet, &ddim, None, None, 3, &ids, |_, _| {}).unwrap();
        let z = stats.denormalize(&x).unwrap().to_vec().unwrap();
        let mut spacing = f64::INFINITY;
        for a in 0..distinct {
            for b in a + 1..distinct {
                spacing = spacing.min(distance(&latents[a], &latents[b]));
            }
        }
        // the bound separates memorising from averaging
        let mean: Vec<f32> = (0..c * plane)
            .map(|i| latents.iter().map(|l| l[i]).sum::<f32>() / distinct as f32)
            .collect();
        assert!(latents.iter().all(|l| distance(&mean, l) > 0.5 * spacing));
        let mut nearest_of = vec![0usize; distinct];
        let mut ratios = Vec::new();
        for s in z.chunks(c * plane) {
            let (r, d) = (0..distinct)
                .map(|r| (r, distance(s, &latents[r])))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap();
            nearest_of[r] += 1;
            ratios.push(d / spacing);
        }
        let worst = ratios.iter().copied().fold(0.0, f64::max);
        assert!(
            worst < 0.25,
            "a sample lies {worst:.3}× the latents' spacing ({spacing:.3}) from its nearest \
             latent; all: {ratios:.3?}"
        );
        assert!(
            nearest_of.iter().all(|&k| k > 0),
            "samples per training latent: {nearest_of:?}"
        );
    }

    #[test]
    fn latents_are_cached_with_statistics_and_reloaded() {
        let dir = temp_dir("model-diff-cache");
        let mut o = options(&dir);
        o.config.train.max_steps = 1;
        train_diffusion(gpu(), &o).unwrap();
        let cache = LatentCache::load(&dir.join("latents")).unwrap();
        assert_eq!((cache.len(), cache.channels, cache.side), (4, 4, 4));
        assert_eq!(cache.labels(), ["chair", "table"]);
        for ch in 0..4 {
            let vals: Vec<f32> = (0..4)
                .flat_map(|r| cache.data[r * 256 + ch * 64..r * 256 + ch * 64 + 64].to_vec())
                .collect();
            let lo = vals.iter().copied().fold(f32::INFINITY, f32::min);
            let hi = vals.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            assert_eq!((cache.stats.min[ch], cache.stats.max[ch]), (lo, hi));
        }
        let norm = cache.stats.normalize_host(&cache.data, 64);
        assert!(norm.iter().all(|v| (-1.0 - 1e-6..=1.0 + 1e-6).contains(v)));
        // denormalising on the GPU inverts the host normalisation
        let x = qemesh::tensor::Tensor::from_slice(gpu(), &[4, 4, 4, 4, 4], &norm).unwrap();
        let back = cache.stats.denormalize(&x).unwrap().to_vec().unwrap();
        qemesh::testing::assert_close(&back, &cache.data, 1e-5, 1e-5, "denormalize");
    }

    #[test]
    fn resume_reproduces_the_uninterrupted_run_and_the_ema_file_loads() {
        let straight = temp_dir("model-diff-straight");
        let s = train_diffusion(gpu(), &options(&straight)).unwrap();
        assert_eq!(s.losses.len(), 6);
        assert!(s.losses.iter().all(|l| l.is_finite() && *l > 0.0));
        let split = temp_dir("model-diff-split");
        let mut o = options(&split);
        o.stop_at = Some(4);
        let first = train_diffusion(gpu(), &o).unwrap();
        o.stop_at = None;
        o.resume = true;
        let second = train_diffusion(gpu(), &o).unwrap();
        assert_eq!(second.first_step, 4);
        let joined: Vec<f32> = first.losses.iter().chain(&second.losses).copied().collect();
        assert_eq!(joined, s.losses, "resumed run diverged");
        let a = qemesh::nn::Checkpoint::read(straight.join("diffusion.safetensors")).unwrap();
        let b = qemesh::nn::Checkpoint::read(split.join("diffusion.safetensors")).unwrap();
        assert_eq!(a.tensors.len(), b.tensors.len());
        for (name, t) in &a.tensors {
            assert!(
                t.data == b.tensors[name].data,
                "EMA tensor {name} differs after resume"
            );
        }
        let (unet, stats, labels) =
            load_diffusion(gpu(), &straight.join("diffusion.safetensors")).unwrap();
        assert_eq!(
            (unet.latent_channels, unet.latent_n, labels.len()),
            (4, 4, 0)
        );
        assert_eq!(stats.min.len(), 4);
        // the EMA differs from the training weights (decay 0.9 over 6 steps)
        let ck =
            qemesh::nn::Checkpoint::read(straight.join("checkpoints/last.safetensors")).unwrap();
        let w = ck
            .get(
                "conv_out.weight",
                unet.store.get("conv_out.weight").unwrap().shape(),
            )
            .unwrap();
        let e = unet
            .store
            .get("conv_out.weight")
            .unwrap()
            .parameter()
            .tensor()
            .to_vec()
            .unwrap();
        assert_ne!(w, &e[..]);
        // a run folder is not overwritten, and another architecture is named
        let e = train_diffusion(gpu(), &options(&split))
            .unwrap_err()
            .to_string();
        assert!(e.contains("--resume"), "{e}");
        let mut wide = options(&split);
        wide.config.base_channels = 16;
        wide.resume = true;
        let e = train_diffusion(gpu(), &wide).unwrap_err().to_string();
        assert!(
            e.contains("last.safetensors") && e.contains("differs"),
            "{e}"
        );
        // so is another target or normalisation
        let mut v = options(&split);
        v.config.diffusion.prediction = Prediction::V;
        v.resume = true;
        let e = train_diffusion(gpu(), &v).unwrap_err().to_string();
        assert!(
            e.contains("last.safetensors") && e.contains("\"prediction\":\"v\""),
            "{e}"
        );
    }

    #[test]
    fn a_v_prediction_model_on_standard_latents_trains_and_samples() {
        let dir = temp_dir("model-diff-v");
        let mut o = options(&dir);
        o.config.train.max_steps = 2;
        o.config.train.sample_every = 2;
        o.config.train.sample_count = 2;
        o.config.train.sample_steps = 3;
        o.config.diffusion.prediction = Prediction::V;
        o.config.diffusion.latent_norm = LatentNorm::Standard;
        o.vae = Some(fixture().1.clone());
        let s = train_diffusion(gpu(), &o).unwrap();
        assert!(s.losses.iter().all(|l| l.is_finite()));
        assert!(s.last_valid_fraction.is_some());
        let (unet, stats, _) = load_diffusion(gpu(), &dir.join("diffusion.safetensors")).unwrap();
        assert_eq!(unet.config.diffusion.prediction, Prediction::V);
        assert_eq!(stats.norm, LatentNorm::Standard);
        assert_eq!((stats.mean.len(), stats.std.len()), (4, 4));
    }

    #[test]
    fn a_conditional_model_trains_on_the_categories() {
        let dir = temp_dir("model-diff-cond");
        let mut o = options(&dir);
        o.config.train.max_steps = 2;
        o.conditional = true;
        let s = train_diffusion(gpu(), &o).unwrap();
        assert_eq!(s.losses.len(), 2);
        let (unet, _, labels) = load_diffusion(gpu(), &dir.join("diffusion.safetensors")).unwrap();
        assert_eq!(labels, ["chair", "table"]);
        assert_eq!(unet.classes, 2);
        assert!(unet.store.get("label_emb.weight").is_some());
    }

    #[test]
    fn the_sample_check_decodes_and_extracts_during_training() {
        let dir = temp_dir("model-diff-sample");
        let mut o = options(&dir);
        o.config.train.max_steps = 2;
        o.config.train.sample_every = 2;
        o.config.train.sample_count = 2;
        o.config.train.sample_steps = 3;
        let s = train_diffusion(gpu(), &o).unwrap();
        let f = s.last_valid_fraction.expect("sampled at step 2");
        assert!((0.0..=1.0).contains(&f));
        let val = std::fs::read_to_string(dir.join("val.csv")).unwrap();
        assert_eq!(val.lines().count(), 2, "{val}");
        assert!(dir.join("loss.png").exists());
    }
}

/// Bundles and sampling: a micro VAE (fresh weights: its decoders give active cells
/// everywhere the latents put them) with a micro U-Net trained for a few steps on its
/// latents, bundled; sampled through the CLI's own code path.
mod generation {
    use std::path::{Path, PathBuf};
    use std::sync::OnceLock;

    use clap::Parser;
    use qemesh::cli::{sample, Cli, Command};
    use qemesh::model::bundle::{write_bundle, Bundle, KIND_BUNDLE};
    use qemesh::model::diffusion::Sampler;
    use qemesh::model::generate::GenerateOptions;
    use qemesh::nn::Checkpoint;
    use qemesh::testing::{gpu, temp_dir};
    use qemesh::train::diffusion::train_diffusion;

    /// (VAE file, diffusion file, bundle), made once.
    fn bundle_files() -> &'static (PathBuf, PathBuf, PathBuf) {
        static F: OnceLock<(PathBuf, PathBuf, PathBuf)> = OnceLock::new();
        F.get_or_init(|| {
            let (_, vae) = super::training::fixture().clone();
            let run = temp_dir("model-diff-bundle-run");
            let mut o = super::training::options(&run);
            o.config.train.max_steps = 4;
            train_diffusion(gpu(), &o).unwrap();
            let diffusion = run.join("diffusion.safetensors");
            let out = temp_dir("model-diff-bundle").join("weights/micro.safetensors");
            let s = write_bundle(gpu(), &vae, &diffusion, &out).unwrap();
            assert!(s.encoder_tensors > 0 && s.unet_tensors > 0, "{s:?}");
            (vae, diffusion, out)
        })
    }

    fn sample_args(extra: &[&str]) -> sample::SampleArgs {
        let (_, _, bundle) = bundle_files();
        let mut argv = vec![
            "qemesh".to_string(),
            "sample".into(),
            "--weights".into(),
            bundle.display().to_string(),
            "--no-progress".into(),
            "--sheet-cell".into(),
            "64".into(),
        ];
        argv.extend(extra.iter().map(|s| s.to_string()));
        match Cli::try_parse_from(argv).unwrap().command {
            Command::Sample(a) => a,
            other => panic!("parsed as {other:?}"),
        }
    }

    fn dir_arg(d: &Path) -> String {
        d.display().to_string()
    }

    #[test]
    fn a_bundle_holds_the_decoders_and_the_ema_and_names_what_is_missing() {
        let (vae, diffusion, path) = bundle_files();
        let ck = Checkpoint::read(path).unwrap();
        assert_eq!(ck.metadata["kind"], KIND_BUNDLE);
        assert!(ck
            .tensors
            .keys()
            .all(|k| k.starts_with("vae.") || k.starts_with("unet.")));
        // the whole VAE is in, the encoder too (`complete`, `edit` and `reconstruct` use it)
        assert!(ck.tensors.keys().any(|k| k.starts_with("vae.encoder.")));
        assert!(ck.tensors.contains_key("vae.occupancy.layers.0.weight"));
        assert!(ck
            .tensors
            .contains_key("vae.decoder.head_points.conv2.weight"));
        let cfg = ck.config_json().unwrap();
        assert_eq!(cfg["vae"]["name"], "micro");
        assert_eq!(cfg["unet"]["name"], "unet_micro");
        // the parts are the source files' values: decoders from the VAE, the U-Net's EMA
        let v = Checkpoint::read(vae).unwrap();
        let d = Checkpoint::read(diffusion).unwrap();
        for (name, t) in &v.tensors {
            assert_eq!(ck.tensors[&format!("vae.{name}")].data, t.data, "{name}");
        }
        assert_eq!(ck.tensors.len(), v.tensors.len() + d.tensors.len());
        for (name, t) in &d.tensors {
            assert_eq!(ck.tensors[&format!("unet.{name}")].data, t.data, "{name}");
        }
        let b = Bundle::load(gpu(), path).unwrap();
        assert_eq!((b.unet.latent_channels, b.unet.latent_n), (4, 4));
        assert!(b.labels.is_empty());
        assert_eq!(
            b.unet
                .store
                .get("conv_out.weight")
                .unwrap()
                .parameter()
                .tensor()
                .to_vec()
                .unwrap(),
            d.tensors["conv_out.weight"].data
        );
        assert_eq!(
            b.vae
                .store
                .get("occupancy.layers.0.weight")
                .unwrap()
                .parameter()
                .tensor()
                .to_vec()
                .unwrap(),
            v.tensors["occupancy.layers.0.weight"].data
        );
        // checkpoint-info reads it
        qemesh::cli::checkpoint_info::run(&qemesh::cli::checkpoint_info::CheckpointInfoArgs {
            file: path.clone(),
            json: true,
        })
        .unwrap();
        // single-model files are named as such
        let e = Bundle::load(gpu(), vae).unwrap_err().to_string();
        assert!(
            e.contains("vae.safetensors") && e.contains("is a VAE file"),
            "{e}"
        );
        let e = Bundle::load(gpu(), diffusion).unwrap_err().to_string();
        assert!(
            e.contains("is a diffusion file") && e.contains("qemesh bundle"),
            "{e}"
        );
        let dir = temp_dir("model-diff-bundle-bad");
        let e = write_bundle(gpu(), diffusion, vae, &dir.join("x.safetensors"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("is a diffusion file, not a VAE"), "{e}");
        // missing tensors are listed by part
        let keep = |drop: &dyn Fn(&str) -> bool| -> PathBuf {
            let host: Vec<(&str, &[usize], &[f32])> = ck
                .tensors
                .iter()
                .filter(|(n, _)| !drop(n))
                .map(|(n, t)| (n.as_str(), t.shape.as_slice(), t.data.as_slice()))
                .collect();
            let bytes = qemesh::nn::checkpoint::to_bytes(
                &host,
                ck.config.as_deref().unwrap(),
                &ck.metadata,
            )
            .unwrap();
            let p = dir.join("partial.safetensors");
            std::fs::write(&p, bytes).unwrap();
            p
        };
        let p = keep(&|n| n.starts_with("vae.occupancy.") || n == "unet.mid.attn.qkv.weight");
        let e = Bundle::load(gpu(), &p).unwrap_err().to_string();
        assert!(
            e.contains("partial.safetensors")
                && e.contains("tensors of the VAE decoders and D_occ are missing")
                && e.contains("vae.occupancy.layers.0.weight")
                && e.contains("1 tensors of the U-Net are missing (unet.mid.attn.qkv.weight)"),
            "{e}"
        );
        let p = keep(&|_| false);
        Bundle::load(gpu(), &p).unwrap();
        let mut meta = ck.metadata.clone();
        meta.remove("latent_stats");
        let host: Vec<(&str, &[usize], &[f32])> = ck
            .tensors
            .iter()
            .map(|(n, t)| (n.as_str(), t.shape.as_slice(), t.data.as_slice()))
            .collect();
        let bytes =
            qemesh::nn::checkpoint::to_bytes(&host, ck.config.as_deref().unwrap(), &meta).unwrap();
        std::fs::write(&p, bytes).unwrap();
        let e = Bundle::load(gpu(), &p).unwrap_err().to_string();
        assert!(e.contains("latent_stats"), "{e}");
    }

    #[test]
    fn sampling_writes_valid_solids_the_same_for_the_same_seed_whatever_the_batch() {
        let a = temp_dir("model-diff-sample-a");
        let args = sample_args(&[
            "--count",
            "3",
            "--batch",
            "2",
            "--steps",
            "4",
            "--seed",
            "5",
            "--out",
            &dir_arg(&a),
        ]);
        let r = sample::run_with(gpu(), &args).unwrap();
        assert_eq!(r.samples.len(), 3);
        for s in &r.samples {
            let st = &s.stats;
            assert!(st.active_cells > 0 && st.faces > 0, "{st:?}");
            assert!(
                st.valid && st.closed && st.manifold && !st.self_intersecting,
                "{st:?}"
            );
            assert!(st.ms_denoise > 0.0 && st.ms_decode > 0.0 && st.ms_extract > 0.0);
        }
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&r.json).unwrap()).unwrap();
        let rows = json["samples"].as_array().unwrap();
        assert_eq!(rows.len(), 3);
        assert_eq!(json["valid"], 3);
        assert_eq!(rows[2]["id"], 2);
        assert_eq!(rows[2]["seed"], 5);
        assert_eq!(rows[2]["obj"], "sample_s5_0002.obj");
        assert!(r.contact_sheet.as_ref().unwrap().exists());
        // the written files are valid solids as a float32 reader sees them
        for p in r.objs.iter().flatten() {
            let m = qemesh::geometry::io::load_mesh(p).unwrap();
            assert!(
                qemesh::ponq::check::check_mesh(&m).is_valid_solid(),
                "{}",
                p.display()
            );
        }
        // same seed and weights, another batch size: the same bytes
        let b = temp_dir("model-diff-sample-b");
        let args = sample_args(&[
            "--count",
            "3",
            "--batch",
            "1",
            "--steps",
            "4",
            "--seed",
            "5",
            "--out",
            &dir_arg(&b),
            "--no-contact-sheet",
        ]);
        let r2 = sample::run_with(gpu(), &args).unwrap();
        assert!(r2.contact_sheet.is_none());
        for i in 0..3 {
            let name = format!("sample_s5_{i:04}.obj");
            let (x, y) = (
                std::fs::read(a.join(&name)).unwrap(),
                std::fs::read(b.join(&name)).unwrap(),
            );
            assert!(x == y, "{name} differs between runs");
        }
        // another seed, another mesh (the comparison above can fail)
        let c = temp_dir("model-diff-sample-c");
        let args = sample_args(&[
            "--count",
            "1",
            "--steps",
            "4",
            "--seed",
            "6",
            "--out",
            &dir_arg(&c),
        ]);
        sample::run_with(gpu(), &args).unwrap();
        assert_ne!(
            std::fs::read(a.join("sample_s5_0000.obj")).unwrap(),
            std::fs::read(c.join("sample_s6_0000.obj")).unwrap()
        );
        // --format glb: the same float32 positions and faces as the OBJ of the same sample,
        // read back by an independent reader
        let g = temp_dir("model-diff-sample-glb");
        let args = sample_args(&[
            "--count",
            "1",
            "--steps",
            "4",
            "--seed",
            "5",
            "--format",
            "glb",
            "--no-contact-sheet",
            "--out",
            &dir_arg(&g),
        ]);
        let r = sample::run_with(gpu(), &args).unwrap();
        let glb = g.join("sample_s5_0000.glb");
        assert_eq!(r.objs[0].as_deref(), Some(glb.as_path()));
        let doc = gltf::Gltf::from_slice(&std::fs::read(&glb).unwrap()).unwrap();
        let blob = doc.blob.clone().unwrap();
        let prim = doc.meshes().next().unwrap().primitives().next().unwrap();
        let reader = prim.reader(|_| Some(&blob));
        let mut from_glb: Vec<[f32; 3]> = reader.read_positions().unwrap().collect();
        let faces = reader.read_indices().unwrap().into_u32().count() / 3;
        let obj = qemesh::geometry::io::load_mesh(&a.join("sample_s5_0000.obj")).unwrap();
        let mut from_obj: Vec<[f32; 3]> = obj
            .positions
            .iter()
            .map(|p| {
                assert_eq!(
                    p.as_vec3().as_dvec3(),
                    *p,
                    "OBJ coordinates are float32 values"
                );
                p.as_vec3().to_array()
            })
            .collect();
        let key = |p: &[f32; 3]| p.map(f32::to_bits);
        from_glb.sort_by_key(key);
        from_obj.sort_by_key(key);
        assert_eq!(from_glb, from_obj);
        assert_eq!(faces, obj.triangles.len());
        // clear errors
        let d = dir_arg(&c);
        let e = sample::run_with(gpu(), &sample_args(&["--category", "chair", "--out", &d]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("unconditional"), "{e}");
        let e = sample::run_with(
            gpu(),
            &sample_args(&["--sampler", "ddpm", "--steps", "5", "--out", &d]),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("DDIM's"), "{e}");
        let e = sample::run_with(gpu(), &sample_args(&["--steps", "2000", "--out", &d]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("DDIM steps 2000"), "{e}");
        let e = sample::run_with(gpu(), &sample_args(&["--count", "0", "--out", &d]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("--count"), "{e}");
        let (vae, _, _) = bundle_files();
        let mut args = sample_args(&["--out", &d]);
        args.weights = Some(vae.clone());
        let e = sample::run_with(gpu(), &args).unwrap_err().to_string();
        assert!(e.contains("is a VAE file"), "{e}");
    }

    #[test]
    fn interpolation_writes_every_frame_from_seed_a_to_seed_b() {
        let dir = temp_dir("model-diff-interp");
        let args = sample_args(&[
            "--interpolate",
            "3",
            "9",
            "--frames",
            "4",
            "--steps",
            "3",
            "--batch",
            "3",
            "--out",
            &dir_arg(&dir),
        ]);
        let r = sample::run_with(gpu(), &args).unwrap();
        assert_eq!(r.samples.len(), 4);
        let w: Vec<f64> = r.samples.iter().map(|s| s.stats.weight.unwrap()).collect();
        assert_eq!(w, [0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0]);
        for (i, p) in r.objs.iter().enumerate() {
            let p = p.as_ref().expect("a surface in every frame");
            assert_eq!(
                p.file_name().unwrap().to_str().unwrap(),
                format!("interp_3_9_{i:03}.obj")
            );
        }
        assert!(r.samples.iter().all(|s| s.stats.valid));
        // the ends are the two seeds' sample 0 (DDIM η = 0 has no per-step noise)
        let ends = temp_dir("model-diff-interp-ends");
        for seed in ["3", "9"] {
            let args = sample_args(&[
                "--count",
                "1",
                "--steps",
                "3",
                "--seed",
                seed,
                "--out",
                &dir_arg(&ends),
                "--no-contact-sheet",
            ]);
            sample::run_with(gpu(), &args).unwrap();
        }
        let read = |p: PathBuf| std::fs::read(p).unwrap();
        assert!(read(dir.join("interp_3_9_000.obj")) == read(ends.join("sample_s3_0000.obj")));
        assert!(read(dir.join("interp_3_9_003.obj")) == read(ends.join("sample_s9_0000.obj")));
        assert!(read(dir.join("interp_3_9_001.obj")) != read(dir.join("interp_3_9_000.obj")));
        let e = qemesh::model::generate::interpolate(
            &Bundle::load(gpu(), &bundle_files().2).unwrap(),
            3,
            9,
            1,
            &GenerateOptions::default(),
            &mut |_| Ok(()),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("at least 2 frames"), "{e}");
    }

    #[test]
    fn a_conditional_bundle_samples_a_named_category() {
        let vae = bundle_files().0.clone();
        let run = temp_dir("model-diff-cond-bundle");
        let mut o = super::training::options(&run);
        o.config.train.max_steps = 1;
        o.conditional = true;
        train_diffusion(gpu(), &o).unwrap();
        let path = run.join("cond.safetensors");
        let s = write_bundle(gpu(), &vae, &run.join("diffusion.safetensors"), &path).unwrap();
        assert_eq!(s.labels, ["chair", "table"]);
        let b = Bundle::load(gpu(), &path).unwrap();
        assert_eq!(b.label(Some("table")).unwrap(), Some(1));
        assert_eq!(b.label(None).unwrap(), Some(b.unet.null_label()));
        let e = b.label(Some("lamp")).unwrap_err().to_string();
        assert!(
            e.contains("unknown category \"lamp\"") && e.contains("chair, table"),
            "{e}"
        );
        let opts = GenerateOptions::default()
            .with_sampler(Sampler::Ddim {
                steps: 2,
                eta: 0.0,
                spacing: qemesh::model::diffusion::Spacing::Leading,
            })
            .with_category("chair")
            .with_overlap(false);
        let g = qemesh::model::generate::generate(&b, &[0], &opts, &mut |_| Ok(())).unwrap();
        assert_eq!(g[0].stats.category.as_deref(), Some("chair"));
        assert!(g[0].stats.valid, "{:?}", g[0].stats);
    }
}
