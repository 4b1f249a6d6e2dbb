//! CPU Chamfer / EMD references on hand-computed cases, and the approxmatch-vs-exact gap.
use qemesh::data::synth::{generate, Category};
use qemesh::eval::distance::{
    approx_emd, chamfer, chamfer_with, exact_emd, Cloud, NearestSearch, BRUTE_FORCE_MAX_PAIRS,
};
use qemesh::eval::matrix::{cloud_matrix, DistanceBackend, PointDistance};
use qemesh::eval::shapes::{sample_mesh, CloudParams, Normalize};
use qemesh::geometry::Rng;

fn cloud(points: &[[f32; 3]]) -> Cloud {
    Cloud::from_points(points)
}

fn random_cloud(rng: &mut Rng, n: usize) -> Cloud {
    let p: Vec<[f32; 3]> = (0..n)
        .map(|_| [rng.f32() - 0.5, rng.f32() - 0.5, rng.f32() - 0.5])
        .collect();
    cloud(&p)
}

#[test]
fn chamfer_hand_computed() {
    // X = {0, e_x}, Y = {0}: mean_x min_y = (0 + 1)/2, mean_y min_x = 0.
    let x = cloud(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]);
    let y = cloud(&[[0.0, 0.0, 0.0]]);
    assert!((chamfer(&x, &y) - 0.5).abs() < 1e-12);
    assert!((chamfer(&y, &x) - 0.5).abs() < 1e-12);
    // two single points 2 apart: 4 + 4 (squared, summed, no 1/2)
    let a = cloud(&[[0.0, 0.0, 0.0]]);
    let b = cloud(&[[0.0, 2.0, 0.0]]);
    assert!((chamfer(&a, &b) - 8.0).abs() < 1e-12);
    // X = {0, 1, 3} on a line, Y = {1, 2}: from X: 1, 0, 1 -> 2/3; from Y: 0, 1 -> 1/2
    let x = cloud(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [3.0, 0.0, 0.0]]);
    let y = cloud(&[[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]);
    assert!((chamfer(&x, &y) - (2.0 / 3.0 + 0.5)).abs() < 1e-9);
    assert_eq!(chamfer(&x, &x), 0.0);
}

#[test]
fn exact_emd_hand_computed() {
    // X = {0, 1}, Y = {0.1, 1.2} on a line: best matching 0->0.1, 1->1.2, mean 0.15
    let x = cloud(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]);
    let y = cloud(&[[1.2, 0.0, 0.0], [0.1, 0.0, 0.0]]);
    assert!((exact_emd(&x, &y).unwrap() - 0.15).abs() < 1e-6);
    // a permutation of the same cloud costs 0
    let z = cloud(&[[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]);
    assert!(exact_emd(&x, &z).unwrap().abs() < 1e-12);
    // crossing is never optimal: 4 corners of a unit square vs the same shifted by (0, 0, 1)
    let sq = [
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [1.0, 1.0, 0.0],
    ];
    let up: Vec<[f32; 3]> = sq.iter().rev().map(|p| [p[0], p[1], 1.0]).collect();
    assert!((exact_emd(&cloud(&sq), &cloud(&up)).unwrap() - 1.0).abs() < 1e-6);
    assert!(
        exact_emd(&x, &cloud(&[[0.0; 3]])).is_err(),
        "unequal sizes are an error"
    );
}

#[test]
fn approx_emd_hand_computed() {
    // one point each: the last round (level 0) matches all the mass, cost = the distance
    let a = cloud(&[[0.0, 0.0, 0.0]]);
    let b = cloud(&[[0.3, 0.4, 0.0]]);
    assert!((approx_emd(&a, &b).unwrap() - 0.5).abs() < 1e-5);
    // identical clouds match (almost) to themselves in the first rounds
    let mut rng = Rng::new(5);
    let c = random_cloud(&mut rng, 200);
    assert!(approx_emd(&c, &c).unwrap() < 1e-3);
    assert!(approx_emd(&a, &c).is_err(), "unequal sizes are an error");
}

#[test]
fn approxmatch_gap_to_exact_emd() {
    // The field reports approxmatch; state how far it is from the exact EMD on small clouds.
    let mut rng = Rng::new(11);
    let mut worst: f64 = 0.0;
    let mut sum = 0.0;
    let trials = 6;
    for t in 0..trials {
        let n = if t % 2 == 0 { 64 } else { 128 };
        let a = random_cloud(&mut rng, n);
        let b = random_cloud(&mut rng, n);
        let approx = approx_emd(&a, &b).unwrap();
        let exact = exact_emd(&a, &b).unwrap();
        let gap = (approx - exact) / exact;
        println!(
            "n={n}: approxmatch {approx:.5}, exact {exact:.5}, relative gap {:+.2}%",
            100.0 * gap
        );
        worst = worst.max(gap.abs());
        sum += gap;
        // approxmatch is a (soft) transport plan; it cannot beat the optimum by more than the
        // little mass it leaves unmatched
        assert!(
            approx > 0.97 * exact,
            "approx {approx} far below exact {exact}"
        );
    }
    println!(
        "mean relative gap {:+.2}%, worst {:.2}%",
        100.0 * sum / trials as f64,
        100.0 * worst
    );
    // and on surface samples of two different shapes normalized to [-0.5, 0.5]
    use qemesh::data::synth::{generate, Category};
    use qemesh::eval::shapes::{sample_mesh, CloudParams, Normalize};
    let params = CloudParams {
        points: 256,
        seed: 0,
        mesh_normalize: Normalize::Unit,
        cloud_normalize: Normalize::None,
        outer_surface: false,
    };
    let a = cloud(&sample_mesh(&generate(Category::Chair, 1), "a", &params).unwrap());
    let b = cloud(&sample_mesh(&generate(Category::Chair, 2), "b", &params).unwrap());
    let (approx, exact) = (approx_emd(&a, &b).unwrap(), exact_emd(&a, &b).unwrap());
    let gap = (approx - exact) / exact;
    println!("two chairs, 256 surface samples: approxmatch {approx:.5}, exact {exact:.5}, relative gap {:+.2}%", 100.0 * gap);
    assert!(approx > 0.97 * exact && gap < 0.3, "{approx} vs {exact}");
    assert!(
        worst < 0.3,
        "approxmatch within 30% of exact EMD on uniform clouds, got {worst}"
    );
}

#[test]
fn matrices_match_pairwise_calls_and_are_symmetric() {
    let mut rng = Rng::new(2);
    let a: Vec<Cloud> = (0..4).map(|_| random_cloud(&mut rng, 32)).collect();
    let b: Vec<Cloud> = (0..3).map(|_| random_cloud(&mut rng, 32)).collect();
    let none = |_: u64| {};
    let m = cloud_matrix(
        &a,
        &b,
        false,
        PointDistance::Chamfer,
        DistanceBackend::Cpu,
        &none,
    )
    .unwrap();
    for i in 0..4 {
        for j in 0..3 {
            assert_eq!(m.get(i, j), chamfer(&a[i], &b[j]));
        }
    }
    let s = cloud_matrix(
        &a,
        &a,
        true,
        PointDistance::ApproxEmd,
        DistanceBackend::Cpu,
        &none,
    )
    .unwrap();
    for i in 0..4 {
        assert_eq!(s.get(i, i), 0.0);
        for j in 0..4 {
            assert_eq!(s.get(i, j), s.get(j, i));
        }
    }
    assert!((s.get(0, 1) - approx_emd(&a[0], &a[1]).unwrap()).abs() < 1e-12);
}

/// approxmatch exactly as docs/evaluation.md / the reference kernel state it, with libm exp and the
/// full n×m matrices: the oracle for the optimized implementation.
fn approx_emd_oracle(a: &[[f32; 3]], b: &[[f32; 3]]) -> f64 {
    let (n, m) = (a.len(), b.len());
    let d2: Vec<f32> = (0..n * m)
        .map(|k| (0..3).map(|c| (a[k / m][c] - b[k % m][c]).powi(2)).sum())
        .collect();
    let (mut remain_l, mut remain_r) = (vec![1f32; n], vec![1f32; m]);
    let mut cost = 0f64;
    for j in (-2..=7).rev() {
        let level = if j == -2 { 0.0 } else { -(4f32.powi(j)) };
        let e: Vec<f32> = d2.iter().map(|&d| (level * d).exp()).collect();
        let ratio_l: Vec<f32> = (0..n)
            .map(|x| remain_l[x] / (1e-9 + (0..m).map(|y| e[x * m + y] * remain_r[y]).sum::<f32>()))
            .collect();
        let mut ratio_r = vec![0f32; m];
        for y in 0..m {
            let s = remain_r[y] * (0..n).map(|x| e[x * m + y] * ratio_l[x]).sum::<f32>();
            ratio_r[y] = (remain_r[y] / (s + 1e-9)).min(1.0) * remain_r[y];
            remain_r[y] = (remain_r[y] - s).max(0.0);
        }
        for x in 0..n {
            let mut used = 0f32;
            for y in 0..m {
                let w = e[x * m + y] * ratio_l[x] * ratio_r[y];
                used += w;
                cost += (w * d2[x * m + y].sqrt()) as f64;
            }
            remain_l[x] = (remain_l[x] - used).max(0.0);
        }
    }
    cost / n as f64
}

#[test]
fn approx_emd_matches_the_plain_algorithm() {
    let mut rng = Rng::new(21);
    for (n, spread) in [(50, 1.0f32), (300, 1.0), (300, 0.1)] {
        let pa: Vec<[f32; 3]> = (0..n)
            .map(|_| [spread * rng.f32(), spread * rng.f32(), spread * rng.f32()])
            .collect();
        let pb: Vec<[f32; 3]> = (0..n)
            .map(|_| {
                [
                    spread * rng.f32(),
                    spread * rng.f32(),
                    spread * rng.f32() + 0.05,
                ]
            })
            .collect();
        let fast = approx_emd(&cloud(&pa), &cloud(&pb)).unwrap();
        let plain = approx_emd_oracle(&pa, &pb);
        assert!(
            (fast - plain).abs() <= 1e-4 * plain,
            "n={n}: optimized {fast} vs plain {plain}"
        );
    }
}

#[test]
fn chamfer_matches_brute_force_on_random_clouds() {
    // the kd-tree Chamfer against an all-pairs f64 minimum, on sizes that share no
    // structure (n != m, one single point)
    let mut rng = Rng::new(11);
    for (n, m) in [(37, 53), (1, 200), (301, 7)] {
        let (a, b) = (random_cloud(&mut rng, n), random_cloud(&mut rng, m));
        let mean_min = |p: &Cloud, q: &Cloud| -> f64 {
            (0..p.len())
                .map(|i| {
                    (0..q.len())
                        .map(|j| {
                            (0..3)
                                .map(|k| (p.point(i)[k] as f64 - q.point(j)[k] as f64).powi(2))
                                .sum::<f64>()
                        })
                        .fold(f64::INFINITY, f64::min)
                })
                .sum::<f64>()
                / p.len() as f64
        };
        let want = mean_min(&a, &b) + mean_min(&b, &a);
        let got = chamfer(&a, &b);
        assert!(
            (got - want).abs() <= 1e-12 * want,
            "{n}x{m}: {got} vs {want}"
        );
    }
    assert!(chamfer(&random_cloud(&mut rng, 5), &Cloud::default()).is_nan());
}

#[test]
fn brute_force_chamfer_is_the_kd_tree_one_to_the_bit() {
    // The protocol's 2048-point surface clouds (brute force) and ragged random sizes on
    // both sides of a chunk of 4, against the kd-tree on the same Morton order: the same
    // f64 minima summed in the same order, so equal bits.
    let surface = |category, seed| {
        let params = CloudParams {
            points: 2048,
            seed,
            mesh_normalize: Normalize::Unit,
            cloud_normalize: Normalize::None,
            outer_surface: false,
        };
        let mesh = generate(category, seed);
        Cloud::from_points(&sample_mesh(&mesh, &format!("shape{seed}"), &params).unwrap())
    };
    let chair = surface(Category::Chair, 3);
    let plane = surface(Category::Airplane, 4);
    assert!(chair.len() * plane.len() <= BRUTE_FORCE_MAX_PAIRS);
    let mut pairs = vec![(chair.clone(), plane), (chair.clone(), chair)];
    let mut rng = Rng::new(5);
    for (n, m) in [(1, 1), (2, 9), (13, 6), (255, 130), (1001, 97)] {
        pairs.push((random_cloud(&mut rng, n), random_cloud(&mut rng, m)));
    }
    for (a, b) in &pairs {
        let (fast, tree) = (chamfer(a, b), chamfer_with(a, b, NearestSearch::KdTree));
        assert!(fast.is_finite());
        assert_eq!(
            fast.to_bits(),
            tree.to_bits(),
            "{} x {}: brute force {fast} vs kd-tree {tree}",
            a.len(),
            b.len()
        );
    }
    // above the brute-force bound the kd-tree runs; the two still agree
    let big = random_cloud(&mut rng, BRUTE_FORCE_MAX_PAIRS / 3000 + 1);
    let other = random_cloud(&mut rng, 3000);
    assert_eq!(
        chamfer(&big, &other).to_bits(),
        chamfer_with(&big, &other, NearestSearch::KdTree).to_bits()
    );
}
