//! Set metrics on tiny hand-checked cases.
use qemesh::eval::distance::Cloud;
use qemesh::eval::matrix::{cloud_matrix, DistMatrix, DistanceBackend, PointDistance};
use qemesh::eval::metrics::{jsd_histograms, jsd_sets, mmd_cov, nna_ideal, one_nna};
use qemesh::geometry::Rng;

fn blob(rng: &mut Rng, centre: [f32; 3], n: usize, spread: f32) -> Vec<[f32; 3]> {
    (0..n)
        .map(|_| {
            [
                centre[0] + spread * (rng.f32() - 0.5),
                centre[1] + spread * (rng.f32() - 0.5),
                centre[2] + spread * (rng.f32() - 0.5),
            ]
        })
        .collect()
}

#[test]
fn mmd_cov_hand_computed() {
    // 2 generated × 3 reference
    let d = DistMatrix::new(2, 3, vec![1.0, 4.0, 2.0, 3.0, 0.5, 5.0]);
    let r = mmd_cov(&d).unwrap();
    // per reference min over generated: 1, 0.5, 2 -> mean 7/6
    assert!((r.mmd - 7.0 / 6.0).abs() < 1e-12);
    // nearest references of the generated: 0 and 1 -> 2 of 3 covered
    assert!((r.cov - 2.0 / 3.0).abs() < 1e-12);
}

#[test]
fn identical_sets_cover_everything_with_zero_mmd() {
    let mut rng = Rng::new(1);
    let clouds: Vec<Cloud> = (0..5)
        .map(|i| Cloud::from_points(&blob(&mut rng, [i as f32, 0.0, 0.0], 64, 0.3)))
        .collect();
    let none = |_: u64| {};
    let d = cloud_matrix(
        &clouds,
        &clouds,
        false,
        PointDistance::Chamfer,
        DistanceBackend::Cpu,
        &none,
    )
    .unwrap();
    let r = mmd_cov(&d).unwrap();
    assert_eq!(r.mmd, 0.0);
    assert_eq!(r.cov, 1.0);
    // a set compared with itself is indistinguishable... except that leave-one-out always
    // finds the copy in the other set: 1-NNA 0 %
    let s = cloud_matrix(
        &clouds,
        &clouds,
        true,
        PointDistance::Chamfer,
        DistanceBackend::Cpu,
        &none,
    )
    .unwrap();
    assert_eq!(one_nna(&s, &s, &d).unwrap(), 0.0);
}

#[test]
fn disjoint_clusters_give_full_1nna() {
    let mut rng = Rng::new(2);
    let gen: Vec<Cloud> = (0..4)
        .map(|_| Cloud::from_points(&blob(&mut rng, [0.0, 0.0, 0.0], 64, 0.2)))
        .collect();
    let refs: Vec<Cloud> = (0..6)
        .map(|_| Cloud::from_points(&blob(&mut rng, [5.0, 0.0, 0.0], 64, 0.2)))
        .collect();
    let none = |_: u64| {};
    let m = |a: &[Cloud], b: &[Cloud], s| {
        cloud_matrix(a, b, s, PointDistance::Chamfer, DistanceBackend::Cpu, &none).unwrap()
    };
    let acc = one_nna(
        &m(&gen, &gen, true),
        &m(&refs, &refs, true),
        &m(&gen, &refs, false),
    )
    .unwrap();
    assert_eq!(acc, 1.0);
    // and COV: every generated shape picks some reference; 4 generated cover at most 4 of 6
    assert!(mmd_cov(&m(&gen, &refs, false)).unwrap().cov <= 4.0 / 6.0);
}

#[test]
fn nna_ideal_is_what_two_samples_of_one_distribution_score() {
    assert!((nna_ideal(40, 40).unwrap() - (0.5 - 1.0 / 158.0)).abs() < 1e-12);
    assert!((nna_ideal(100, 40).unwrap() - 11460.0 / 19460.0).abs() < 1e-12);
    assert_eq!(nna_ideal(1, 0), None);
    // Monte Carlo: 10 "generated" and 4 "reference" points drawn from one uniform
    // distribution on a line, 3000 draws; the mean 1-NNA is the closed form (0.5604)
    let (g, r, trials) = (10usize, 4usize, 3000);
    let mut rng = Rng::new(11);
    let dist = |a: &[f64], b: &[f64]| -> DistMatrix {
        let v = a
            .iter()
            .flat_map(|x| b.iter().map(move |y| (x - y).abs()))
            .collect();
        DistMatrix::new(a.len(), b.len(), v)
    };
    let mut total = 0.0;
    for _ in 0..trials {
        let gs: Vec<f64> = (0..g).map(|_| rng.f32() as f64).collect();
        let rs: Vec<f64> = (0..r).map(|_| rng.f32() as f64).collect();
        total += one_nna(&dist(&gs, &gs), &dist(&rs, &rs), &dist(&gs, &rs)).unwrap();
    }
    let mean = total / trials as f64;
    let ideal = nna_ideal(g, r).unwrap();
    assert!(
        (mean - ideal).abs() < 0.01,
        "mean 1-NNA {mean} vs closed form {ideal}"
    );
    // and it is not 0.5 at these sizes: the bound above tells them apart
    assert!(ideal - 0.5 > 0.05);
}

#[test]
fn one_nna_hand_computed() {
    // generated {g0, g1}, reference {r0, r1}; g0's nearest is r0, g1's is g0, r0's is g0, r1's is r0
    let gg = DistMatrix::new(2, 2, vec![0.0, 2.0, 2.0, 0.0]);
    let rr = DistMatrix::new(2, 2, vec![0.0, 3.0, 3.0, 0.0]);
    let gr = DistMatrix::new(2, 2, vec![1.0, 9.0, 5.0, 9.0]);
    // correct: g1 (-> g0), r1 (-> r0); wrong: g0 (-> r0), r0 (-> g0)
    assert_eq!(one_nna(&gg, &rr, &gr).unwrap(), 0.5);
}

#[test]
fn jsd_is_zero_for_identical_sets_symmetric_and_positive_otherwise() {
    let mut rng = Rng::new(3);
    let a: Vec<Vec<[f32; 3]>> = (0..3)
        .map(|_| blob(&mut rng, [0.0, 0.0, 0.0], 500, 0.8))
        .collect();
    let b: Vec<Vec<[f32; 3]>> = (0..3)
        .map(|_| blob(&mut rng, [0.15, 0.0, 0.0], 500, 0.4))
        .collect();
    let ra: Vec<&[[f32; 3]]> = a.iter().map(|c| c.as_slice()).collect();
    let rb: Vec<&[[f32; 3]]> = b.iter().map(|c| c.as_slice()).collect();
    assert_eq!(jsd_sets(&ra, &ra).unwrap(), 0.0);
    let ab = jsd_sets(&ra, &rb).unwrap();
    let ba = jsd_sets(&rb, &ra).unwrap();
    assert!(ab > 0.05, "{ab}");
    assert!((ab - ba).abs() < 1e-12);
    assert!(ab <= 1.0, "log-2 JSD is at most 1");
    // disjoint histograms: exactly 1 bit
    assert!((jsd_histograms(&[1.0, 0.0], &[0.0, 3.0]).unwrap() - 1.0).abs() < 1e-12);
    // hand value: P = (1/2, 1/2), Q = (1, 0): M = (3/4, 1/4)
    let expected = 0.5 * (0.5 * (0.5f64 / 0.75).log2() + 0.5 * (0.5f64 / 0.25).log2())
        + 0.5 * (1.0f64 / 0.75).log2();
    assert!((jsd_histograms(&[1.0, 1.0], &[2.0, 0.0]).unwrap() - expected).abs() < 1e-12);
}

#[test]
fn mesh_rates_from_the_mesh_checks() {
    use glam::DVec3;
    use qemesh::eval::quality::{check_flags, rates_with};
    use qemesh::geometry::primitives::cuboid;
    let cube = cuboid(DVec3::ZERO, DVec3::splat(0.5));
    let f = check_flags(&cube);
    assert!(f.watertight && f.manifold && !f.self_intersecting, "{f:?}");
    // an open box: drop two faces
    let mut open = cube.clone();
    open.triangles.truncate(open.triangles.len() - 2);
    let f_open = check_flags(&open);
    assert!(!f_open.watertight, "{f_open:?}");
    // two overlapping boxes: closed but self-intersecting
    let mut two = cube.clone();
    two.append(&cuboid(DVec3::splat(0.3), DVec3::splat(0.5)));
    assert!(check_flags(&two).self_intersecting);
    let meshes = [cube.clone(), open.clone(), two.clone(), cube.clone()];
    let r = rates_with(meshes.iter(), check_flags).unwrap();
    assert_eq!(r.meshes, 4);
    assert_eq!(r.watertight, 0.75);
    assert_eq!(r.self_intersecting, 0.25);
    let faces = (3 * cube.num_triangles() + open.num_triangles() + two.num_triangles()
        - cube.num_triangles()) as f64
        / 4.0;
    assert_eq!(r.mean_faces, faces);
    assert!(rates_with(std::iter::empty(), check_flags).is_none());
}
