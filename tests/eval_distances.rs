//! CPU Chamfer / EMD references on hand-computed cases, and the approxmatch-vs-exact gap.
use qemesh::eval::distance::{approx_emd, chamfer, exact_emd, Cloud};
use qemesh::eval::matrix::{cloud_matrix, DistanceBackend, PointDistance};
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
