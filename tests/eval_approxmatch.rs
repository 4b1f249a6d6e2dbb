//! approxmatch EMD (src/eval/approxmatch.rs) against a plain f64 approxmatch on odd sizes,
//! against the implementation it replaced ("today's code" of issue 12, kept below as the
//! reference) on 2048-point surface clouds, its builds against each other, and the error of
//! its fast exp. The tolerance for agreeing with today's code is tests/eval_gpu.rs's for EMD.
use qemesh::data::synth::{generate, Category};
use qemesh::eval::distance::{
    approx_emd, approx_emd_using, approx_emd_with, exp_neg, exp_neg_fused, ApproxScratch, Cloud,
    Sweeps, APPROXMATCH_LEVELS,
};
use qemesh::eval::shapes::{sample_mesh, CloudParams, Normalize};
use qemesh::geometry::Rng;

/// Counts this thread's heap allocations, for the no-allocation-per-pair test.
struct CountingAlloc;

thread_local! {
    static ALLOCATIONS: std::cell::Cell<u64> = const { std::cell::Cell::new(0) };
}

// SAFETY: every call is forwarded to the system allocator unchanged.
unsafe impl std::alloc::GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        ALLOCATIONS.with(|c| c.set(c.get() + 1));
        unsafe { std::alloc::System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        unsafe { std::alloc::System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: std::alloc::Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.with(|c| c.set(c.get() + 1));
        unsafe { std::alloc::System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

/// tests/eval_gpu.rs's relative tolerance between two approxmatch EMD implementations.
const EMD_RTOL: f64 = 1e-3;

/// float32 approxmatch against the f64 one (2e-6 measured on these clouds).
const F64_RTOL: f64 = 1e-5;

fn random_cloud(rng: &mut Rng, n: usize, spread: f32, shift: f32) -> Cloud {
    let p: Vec<[f32; 3]> = (0..n)
        .map(|_| {
            [
                spread * (rng.f32() - 0.5),
                spread * (rng.f32() - 0.5),
                spread * (rng.f32() - 0.5) + shift,
            ]
        })
        .collect();
    Cloud::from_points(&p)
}

fn surface_cloud(category: Category, seed: u64, points: usize) -> Cloud {
    let params = CloudParams {
        points,
        seed,
        mesh_normalize: Normalize::Unit,
        cloud_normalize: Normalize::None,
        outer_surface: false,
    };
    let mesh = generate(category, seed);
    Cloud::from_points(&sample_mesh(&mesh, &format!("shape{seed}"), &params).unwrap())
}

/// The builds this CPU can run.
fn builds() -> Vec<Sweeps> {
    let mut b = vec![Sweeps::Auto, Sweeps::Portable, Sweeps::PortableFused];
    if is_avx2_fma() {
        b.push(Sweeps::Avx2Fma);
    }
    b
}

fn is_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::arch::is_x86_feature_detected!("avx2")
        && std::arch::is_x86_feature_detected!("fma");
    #[allow(unreachable_code)]
    false
}

fn emd(a: &Cloud, b: &Cloud, sweeps: Sweeps) -> f64 {
    approx_emd_using(a, b, &mut ApproxScratch::default(), sweeps).unwrap()
}

/// approxmatch as the reference kernel states it, in f64 with libm exp, on the full n×m
/// matrices: no compaction, no skipping, no fused passes.
fn approxmatch_f64(a: &Cloud, b: &Cloud) -> f64 {
    let (n, m) = (a.len(), b.len());
    let (pa, pb) = (a.to_dvec3(), b.to_dvec3());
    let d2: Vec<f64> = (0..n * m)
        .map(|k| pa[k / m].distance_squared(pb[k % m]))
        .collect();
    let (mut remain_l, mut remain_r) = (vec![1f64; n], vec![1f64; m]);
    let mut cost = 0f64;
    for &level in &APPROXMATCH_LEVELS {
        let level = level as f64;
        let e: Vec<f64> = d2.iter().map(|&d| (level * d).exp()).collect();
        let ratio_l: Vec<f64> = (0..n)
            .map(|x| remain_l[x] / (1e-9 + (0..m).map(|y| e[x * m + y] * remain_r[y]).sum::<f64>()))
            .collect();
        let mut ratio_r = vec![0f64; m];
        for y in 0..m {
            let s = remain_r[y] * (0..n).map(|x| e[x * m + y] * ratio_l[x]).sum::<f64>();
            ratio_r[y] = (remain_r[y] / (s + 1e-9)).min(1.0) * remain_r[y];
            remain_r[y] = (remain_r[y] - s).max(0.0);
        }
        for x in 0..n {
            let mut used = 0f64;
            for y in 0..m {
                let w = e[x * m + y] * ratio_l[x] * ratio_r[y];
                used += w;
                cost += w * d2[x * m + y].sqrt();
            }
            remain_l[x] = (remain_l[x] - used).max(0.0);
        }
    }
    cost / n as f64
}

#[test]
fn matches_a_plain_f64_approxmatch_on_odd_sizes() {
    // sizes that are not multiples of the 8 lanes or the 16-row blocks; spreads from a tight
    // cluster (the sharp levels match most of the mass) to one wider than the skip distance
    // of every sharp level (most column chunks are skipped there)
    let mut rng = Rng::new(41);
    let mut worst: f64 = 0.0;
    for (n, spread, shift) in [
        (1, 1.0, 0.3),
        (37, 1.0, 0.05),
        (53, 0.1, 0.01),
        (53, 4.0, 0.2),
        (300, 1.0, 0.05),
        (300, 0.1, 0.02),
    ] {
        let a = random_cloud(&mut rng, n, spread, 0.0);
        let b = random_cloud(&mut rng, n, spread, shift);
        let want = approxmatch_f64(&a, &b);
        for sweeps in builds() {
            let got = emd(&a, &b, sweeps);
            let rel = (got - want).abs() / want;
            worst = worst.max(rel);
            assert!(
                rel <= F64_RTOL,
                "n={n} spread={spread} {sweeps:?}: {got} vs f64 {want} ({rel:.1e})"
            );
        }
    }
    println!("worst relative difference to the f64 approxmatch: {worst:.1e}");
}

#[test]
fn matches_todays_code_on_2048_point_surface_clouds() {
    let pairs = [
        (
            surface_cloud(Category::Airplane, 3, 2048),
            surface_cloud(Category::Airplane, 4, 2048),
        ),
        (
            surface_cloud(Category::Chair, 1, 2048),
            surface_cloud(Category::Airplane, 2, 2048),
        ),
    ];
    for (k, (a, b)) in pairs.iter().enumerate() {
        let (got, today) = (approx_emd(a, b).unwrap(), old_approx_emd(a, b));
        let rel = (got - today).abs() / today;
        println!("pair {k}: {got:.7} vs today's {today:.7} ({rel:.1e})");
        assert!(rel <= EMD_RTOL, "pair {k}: {got} vs today's {today}");
    }
    // a cloud against itself: the sharp levels match nearly everything in place
    let a = &pairs[0].0;
    assert!(approx_emd(a, a).unwrap() < 0.1 * approx_emd(a, &pairs[0].1).unwrap());
}

#[test]
fn the_builds_agree() {
    let clouds = [
        (
            surface_cloud(Category::Chair, 5, 700),
            surface_cloud(Category::Chair, 6, 700),
        ),
        {
            let mut rng = Rng::new(3);
            (
                random_cloud(&mut rng, 301, 1.0, 0.0),
                random_cloud(&mut rng, 301, 1.0, 0.1),
            )
        },
    ];
    for (a, b) in &clouds {
        let fused = emd(a, b, Sweeps::PortableFused);
        if is_avx2_fma() {
            // the same operations in the same order: the same bits
            assert_eq!(emd(a, b, Sweeps::Avx2Fma), fused);
            assert_eq!(emd(a, b, Sweeps::Auto), fused);
        }
        let portable = emd(a, b, Sweeps::Portable);
        assert!(
            (portable - fused).abs() <= 1e-5 * fused,
            "separate vs fused multiply-adds: {portable} vs {fused}"
        );
    }
}

#[test]
fn scratch_reuse_across_sizes_changes_nothing() {
    let mut rng = Rng::new(9);
    let pairs: Vec<(Cloud, Cloud)> = [300, 37, 301, 8, 300]
        .iter()
        .map(|&n| {
            (
                random_cloud(&mut rng, n, 1.0, 0.0),
                random_cloud(&mut rng, n, 1.0, 0.1),
            )
        })
        .collect();
    let mut scratch = ApproxScratch::default();
    for (a, b) in &pairs {
        let reused = approx_emd_with(a, b, &mut scratch).unwrap();
        assert_eq!(reused, approx_emd(a, b).unwrap());
    }
}

#[test]
fn a_pair_allocates_nothing_once_the_scratch_has_grown() {
    let a = surface_cloud(Category::Chair, 7, 2048);
    let b = surface_cloud(Category::Airplane, 8, 2048);
    let c = surface_cloud(Category::Chair, 9, 2048);
    let mut scratch = ApproxScratch::default();
    approx_emd_with(&a, &b, &mut scratch).unwrap();
    let before = ALLOCATIONS.with(|c| c.get());
    approx_emd_with(&b, &c, &mut scratch).unwrap();
    approx_emd_with(&c, &a, &mut scratch).unwrap();
    let after = ALLOCATIONS.with(|c| c.get());
    assert_eq!(after - before, 0, "allocations in two pairs");
    // and the counter does count
    drop(std::hint::black_box(vec![0u8; 16]));
    assert_eq!(ALLOCATIONS.with(|c| c.get()), after + 1);
}

#[test]
fn bad_input_is_an_error() {
    let mut rng = Rng::new(1);
    let a = random_cloud(&mut rng, 37, 1.0, 0.0);
    let b = random_cloud(&mut rng, 53, 1.0, 0.0);
    let err = approx_emd(&a, &b).unwrap_err().to_string();
    assert!(err.contains("equal size"), "{err}");
    let mut c = random_cloud(&mut rng, 37, 1.0, 0.0);
    c.y[5] = f32::NAN;
    let err = approx_emd(&a, &c).unwrap_err().to_string();
    assert!(err.contains("second point cloud has a non-finite"), "{err}");
    assert!(approx_emd(&Cloud::default(), &Cloud::default())
        .unwrap()
        .is_nan());
}

#[test]
fn fast_exp_error_is_bounded() {
    // both builds' exp against f64 exp on [-86.5, 0] (every exponent the sweeps take), and
    // the quarter trick exp(x) = exp(x/4)^4 the fused sweeps use for the sharper level
    // The bound: 2e-7, plus 7.5e-8·|x| from x·log2e in float32 (its rounding, 2^-24·|x|, and
    // log2e's, 1.3e-8·|x|); the rounding of x = level·d² itself, which every float32
    // approxmatch has, is larger.
    let mut rng = Rng::new(7);
    let (mut worst, mut worst_fused, mut worst_quarter) = (0f64, 0f64, 0f64);
    let rel = |got: f32, x: f32| ((got as f64 - (x as f64).exp()) / (x as f64).exp()).abs();
    for k in 0..=400_000 {
        let x = if k % 2 == 0 {
            -86.5 * (k / 2) as f32 / 200_000.0
        } else {
            -86.5 * rng.f32()
        };
        let bound = 2e-7 + 7.5e-8 * x.abs() as f64;
        worst = worst.max(rel(exp_neg(x), x) / bound);
        worst_fused = worst_fused.max(rel(exp_neg_fused(x), x) / bound);
        // exp(x/4) to the 4th: 4 times the error at x/4, plus two roundings
        let q = exp_neg_fused(x / 4.0);
        let quarter_bound = 4.0 * (2e-7 + 7.5e-8 * x.abs() as f64 / 4.0) + 1.2e-7;
        worst_quarter = worst_quarter.max(rel((q * q) * (q * q), x) / quarter_bound);
    }
    println!(
        "worst relative error as a fraction of the bound: {worst:.2} (separate multiply-adds), {worst_fused:.2} (fused), {worst_quarter:.2} (exp(x/4)^4)"
    );
    assert!(
        worst <= 1.0 && worst_fused <= 1.0 && worst_quarter <= 1.0,
        "{worst} {worst_fused} {worst_quarter}"
    );
    for f in [exp_neg, exp_neg_fused] {
        assert_eq!(f(0.0), 1.0);
        assert!(f(-86.5) > 0.0);
        assert_eq!(f(-86.501), 0.0);
        assert_eq!(f(-1e30), 0.0);
    }
}

// ---- today's code (src/eval/distance.rs of 51bcc8c), verbatim but for names ----

const LANES: usize = 8;

#[inline]
fn dot_lanes(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for l in 0..LANES {
            acc[l] += x[l] * y[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}

#[inline]
fn sum_lanes(a: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let chunks = a.chunks_exact(LANES);
    let tail: f32 = chunks.remainder().iter().sum();
    for x in chunks {
        for l in 0..LANES {
            acc[l] += x[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}

#[inline(always)]
fn old_exp_neg(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding and subtracting rounds to an integer
    let xc = x.max(-87.0);
    let t = xc * LOG2E + ROUND;
    let n = t - ROUND;
    let r = xc - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    // n as an integer straight from t's mantissa bits (no float-to-int conversion)
    let n_int = t.to_bits() as i32 - ROUND.to_bits() as i32;
    let scale = f32::from_bits(((n_int + 127) as u32) << 23);
    if x < -87.0 {
        0.0
    } else {
        p * scale
    }
}

/// Buffers reused across pairs by one worker thread.
#[derive(Default)]
struct OldScratch {
    e_row: Vec<f32>,
    /// distances (not squared) of the current row in the matching sweep
    dist_row: Vec<f32>,
    bx: Vec<f32>,
    by: Vec<f32>,
    bz: Vec<f32>,
    remain_rc: Vec<f32>,
    ratio_rc: Vec<f32>,
    col: Vec<f32>,
    active_r: Vec<usize>,
}

fn old_approx_emd(a: &Cloud, b: &Cloud) -> f64 {
    let s = &mut OldScratch::default();
    let (n, m) = (a.len(), b.len());
    assert_eq!(n, m);
    let mut remain_l = vec![1f32; n];
    let mut remain_r = vec![1f32; m];
    let mut ratio_l = vec![0f32; n];
    let mut cost = 0f64;
    for &level in &APPROXMATCH_LEVELS {
        // Points whose mass is used up contribute exact zeros: compact the live columns (as
        // the reference kernel does with its listR) and skip the dead rows.
        s.active_r.clear();
        s.active_r.extend((0..m).filter(|&j| remain_r[j] > 0.0));
        let k = s.active_r.len();
        if k == 0 {
            break;
        }
        s.bx.clear();
        s.by.clear();
        s.bz.clear();
        s.remain_rc.clear();
        for &j in &s.active_r {
            s.bx.push(b.x[j]);
            s.by.push(b.y[j]);
            s.bz.push(b.z[j]);
            s.remain_rc.push(remain_r[j]);
        }
        s.col.clear();
        s.col.resize(k, 0.0);
        s.e_row.resize(k, 0.0);
        s.dist_row.resize(k, 0.0);
        for i in 0..n {
            ratio_l[i] = 0.0;
            if remain_l[i] <= 0.0 {
                continue;
            }
            let (px, py, pz) = (a.x[i], a.y[i], a.z[i]);
            // zipped slices: no bounds checks, so the exp loop vectorizes
            let coords = s.bx[..k].iter().zip(&s.by[..k]).zip(&s.bz[..k]);
            for (e, ((&x, &y), &z)) in s.e_row[..k].iter_mut().zip(coords) {
                let (dx, dy, dz) = (px - x, py - y, pz - z);
                *e = old_exp_neg(level * (dx * dx + dy * dy + dz * dz));
            }
            let sum = 1e-9f32 + dot_lanes(&s.e_row, &s.remain_rc);
            let r = remain_l[i] / sum;
            ratio_l[i] = r;
            for jc in 0..k {
                s.col[jc] += s.e_row[jc] * r;
            }
        }
        s.ratio_rc.clear();
        for jc in 0..k {
            let rem = s.remain_rc[jc];
            let consumed = s.col[jc] * rem;
            s.ratio_rc.push((rem / (consumed + 1e-9)).min(1.0) * rem);
            remain_r[s.active_r[jc]] = (rem - consumed).max(0.0);
        }
        for i in 0..n {
            let r = ratio_l[i];
            if r == 0.0 {
                continue;
            }
            let (px, py, pz) = (a.x[i], a.y[i], a.z[i]);
            let coords = s.bx[..k]
                .iter()
                .zip(&s.by[..k])
                .zip(&s.bz[..k])
                .zip(&s.ratio_rc[..k]);
            for ((w, dist), (((&x, &y), &z), &rr)) in s.e_row[..k]
                .iter_mut()
                .zip(s.dist_row[..k].iter_mut())
                .zip(coords)
            {
                let (dx, dy, dz) = (px - x, py - y, pz - z);
                let d2 = dx * dx + dy * dy + dz * dz;
                *dist = d2.sqrt();
                *w = old_exp_neg(level * d2) * r * rr;
            }
            let used = sum_lanes(&s.e_row);
            let row_cost = dot_lanes(&s.e_row, &s.dist_row);
            remain_l[i] = (remain_l[i] - used).max(0.0);
            cost += row_cost as f64;
        }
    }
    cost / n as f64
}
