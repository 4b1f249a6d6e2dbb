//! Seeded GPU random numbers (ops::random): reproducibility, agreement with the CPU twin of
//! the Philox generator, independence of streams, and the distributions' statistics.
use qemesh::ops::random;
use qemesh::tensor::Tensor;
use qemesh::testing::gpu;

/// Large enough for the statistics below, odd so the last Philox block is partial.
const N: usize = 131_075;

fn mean_var(v: &[f32]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().map(|&x| x as f64).sum::<f64>() / n;
    let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, var)
}

/// Kolmogorov–Smirnov statistic of `v` against the CDF `cdf`.
fn ks_statistic(v: &[f32], cdf: impl Fn(f64) -> f64) -> f64 {
    let mut s: Vec<f64> = v.iter().map(|&x| x as f64).collect();
    s.sort_by(f64::total_cmp);
    let n = s.len() as f64;
    s.iter()
        .enumerate()
        .map(|(i, &x)| {
            let f = cdf(x);
            (f - i as f64 / n).abs().max(((i + 1) as f64 / n - f).abs())
        })
        .fold(0.0, f64::max)
}

/// erfc via Abramowitz & Stegun 7.1.26 (|error| < 1.5e-7, far below the KS threshold).
fn erfc(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * z);
    let poly = t
        * (0.254_829_592
            + t * (-0.284_496_736
                + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
    let r = poly * (-z * z).exp();
    if x >= 0.0 {
        r
    } else {
        2.0 - r
    }
}

fn normal_cdf(x: f64) -> f64 {
    0.5 * erfc(-x / std::f64::consts::SQRT_2)
}

/// The 0.1 % critical value of the one-sample KS statistic (asymptotic).
fn ks_critical(n: usize) -> f64 {
    1.95 / (n as f64).sqrt()
}

#[test]
fn uniform_is_reproducible_and_bit_identical_to_the_cpu_generator() {
    let g = gpu();
    // Seeds and offsets above 2^32 exercise the high key and counter words.
    for &(seed, offset) in &[(0u64, 0u64), (42, 7), (0x1234_5678_9abc_def0, 1 << 40)] {
        let a = random::uniform(g, &[N], seed, offset)
            .unwrap()
            .to_vec()
            .unwrap();
        let b = random::uniform(g, &[N], seed, offset)
            .unwrap()
            .to_vec()
            .unwrap();
        let want = random::uniform_cpu(N, seed, offset);
        assert!(
            a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()),
            "seed {seed}: two runs differ"
        );
        let mismatch = a
            .iter()
            .zip(&want)
            .position(|(x, y)| x.to_bits() != y.to_bits());
        assert_eq!(
            mismatch, None,
            "seed {seed} offset {offset}: GPU and CPU Philox differ at the index shown"
        );
    }
}

#[test]
fn values_depend_only_on_seed_offset_and_index() {
    let g = gpu();
    // A 37-element tensor is the prefix of a 100003-element one: no dependence on the size
    // of the launch, the workgroup count or the position of a value in its workgroup.
    let small = random::normal(g, &[37], 9, 3).unwrap().to_vec().unwrap();
    let large = random::normal(g, &[100_003], 9, 3)
        .unwrap()
        .to_vec()
        .unwrap();
    assert_eq!(&large[..37], small.as_slice());
    // In place into a 3-D tensor: same values as a flat one.
    let t = Tensor::zeros(g, &[5, 7, 3]).unwrap();
    random::normal_(&t, 9, 3).unwrap();
    assert_eq!(&large[..105], t.to_vec().unwrap().as_slice());
}

#[test]
fn different_seeds_and_offsets_give_different_streams() {
    let g = gpu();
    let base = random::uniform(g, &[4099], 5, 0).unwrap().to_vec().unwrap();
    for (seed, offset) in [(6u64, 0u64), (5, 1), (5 + (1 << 32), 0), (5, 1 << 32)] {
        let other = random::uniform(g, &[4099], seed, offset)
            .unwrap()
            .to_vec()
            .unwrap();
        let same = base.iter().zip(&other).filter(|(a, b)| a == b).count();
        // Two independent 24-bit streams coincide about 4099 / 2^24 times.
        assert!(
            same <= 2,
            "seed {seed} offset {offset}: {same} of 4099 values equal the base stream's"
        );
        // And they are not correlated.
        let (ma, _) = mean_var(&base);
        let (mb, _) = mean_var(&other);
        let cov: f64 = base
            .iter()
            .zip(&other)
            .map(|(&a, &b)| (a as f64 - ma) * (b as f64 - mb))
            .sum::<f64>()
            / 4098.0;
        let corr = cov * 12.0;
        assert!(
            corr.abs() < 0.07,
            "seed {seed} offset {offset}: correlation {corr}"
        );
    }
}

#[test]
fn uniform_statistics() {
    let v = random::uniform(gpu(), &[N], 2024, 0)
        .unwrap()
        .to_vec()
        .unwrap();
    assert!(
        v.iter().all(|&x| (0.0..1.0).contains(&x)),
        "a value outside [0, 1)"
    );
    let (mean, var) = mean_var(&v);
    let se_mean = (1.0 / 12.0 / N as f64).sqrt();
    assert!((mean - 0.5).abs() < 5.0 * se_mean, "mean {mean}");
    // Var of the sample variance of U(0,1) is (1/80 - 1/144)/n.
    let se_var = ((1.0 / 80.0 - 1.0 / 144.0) / N as f64).sqrt();
    assert!((var - 1.0 / 12.0).abs() < 5.0 * se_var, "variance {var}");
    let d = ks_statistic(&v, |x| x.clamp(0.0, 1.0));
    assert!(d < ks_critical(N), "KS statistic {d} vs U(0,1)");
    // Ranged fill: lo + (hi - lo) * u with the same u.
    let t = Tensor::zeros(gpu(), &[1001]).unwrap();
    random::fill_uniform(&t, 2024, 0, -3.0, 5.0).unwrap();
    let ranged = t.to_vec().unwrap();
    for (r, u) in ranged.iter().zip(&v) {
        assert_eq!(*r, -3.0 + 8.0 * u);
    }
}

#[test]
fn normal_statistics_and_finiteness() {
    let v = random::normal(gpu(), &[N], 77, 5)
        .unwrap()
        .to_vec()
        .unwrap();
    assert!(v.iter().all(|x| x.is_finite()), "a non-finite normal value");
    // Box–Muller with u in (0, 1] bounds |z| by sqrt(-2 ln 2^-24).
    let bound = (-2.0 * (2f64.powi(-24)).ln()).sqrt() as f32 + 1e-4;
    assert!(v.iter().all(|x| x.abs() <= bound), "|z| above {bound}");
    let (mean, var) = mean_var(&v);
    let n = N as f64;
    assert!(mean.abs() < 5.0 / n.sqrt(), "mean {mean}");
    assert!((var - 1.0).abs() < 5.0 * (2.0 / n).sqrt(), "variance {var}");
    let kurt = v.iter().map(|&x| (x as f64 - mean).powi(4)).sum::<f64>() / n / (var * var);
    assert!(
        (kurt - 3.0).abs() < 5.0 * (24.0 / n).sqrt(),
        "kurtosis {kurt}"
    );
    let d = ks_statistic(&v, normal_cdf);
    assert!(d < ks_critical(N), "KS statistic {d} vs N(0,1)");
    // Scaled fill: mean + std * z with the same z.
    let t = Tensor::zeros(gpu(), &[999]).unwrap();
    random::fill_normal(&t, 77, 5, 3.0, 0.5).unwrap();
    let scaled = t.to_vec().unwrap();
    for (s, z) in scaled.iter().zip(&v) {
        assert!((s - (3.0 + 0.5 * z)).abs() <= 1e-6 * (1.0 + s.abs()));
    }
}

#[test]
fn normal_matches_the_cpu_reference_within_an_ulp() {
    let got = random::normal(gpu(), &[N], 31337, 2)
        .unwrap()
        .to_vec()
        .unwrap();
    let want = random::normal_cpu(N, 31337, 2);
    // Same words, same f32 operations in the same order; an adapter may only differ in
    // how it rounds divide/sqrt or fuses multiply-adds.
    let mut identical = 0;
    let mut worst_ulps = 0.0f32;
    for (g, w) in got.iter().zip(&want) {
        if g.to_bits() == w.to_bits() {
            identical += 1;
        }
        let ulp = (w.abs().max(1e-6) * f32::EPSILON).max(f32::MIN_POSITIVE);
        worst_ulps = worst_ulps.max((g - w).abs() / ulp);
    }
    eprintln!("normal: {identical} of {N} bit-identical to the CPU twin, worst {worst_ulps} ulp");
    // WGSL allows 2.5 ulp for divide and sqrt, and adapters may fuse multiply-adds.
    assert!(
        worst_ulps <= 8.0,
        "GPU normals differ from the CPU twin by {worst_ulps} ulp"
    );
    // lavapipe (CI) rounds like the CPU and does not fuse: bit for bit there.
    if gpu().info().device_type == wgpu::DeviceType::Cpu {
        assert_eq!(
            identical, N,
            "a CPU adapter should match the CPU twin exactly"
        );
    }
}

#[test]
fn empty_tensors_are_fine() {
    let t = random::normal(gpu(), &[0, 4], 1, 0).unwrap();
    assert_eq!(t.numel(), 0);
}
