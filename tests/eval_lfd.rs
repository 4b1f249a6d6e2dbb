//! Light field distance: identical shapes 0, a copy rotated by a dodecahedron symmetry ~0,
//! different shapes clearly > 0.
use glam::DVec3;
use qemesh::data::synth::{generate, Category};
use qemesh::eval::lfd::{
    dodecahedron_rotations, lfd_distance, lfd_features, render_silhouette, IMAGE_SIZE,
};
use qemesh::geometry::primitives::cuboid;

#[test]
fn lfd_identical_rotated_and_different_shapes() {
    let chair = generate(Category::Chair, 3);
    let airplane = generate(Category::Airplane, 4);
    let f_chair = lfd_features(&chair);
    // translation and scale do not matter (the mesh is normalized first)
    let mut moved = chair.clone();
    moved.map_positions(|p| p * 3.0 + DVec3::new(1.0, -2.0, 0.5));
    assert_eq!(lfd_distance(&f_chair, &lfd_features(&moved)), 0);
    assert_eq!(lfd_distance(&f_chair, &f_chair.clone()), 0);

    // a rotation of the dodecahedral group maps camera set 0 onto itself
    let rot = dodecahedron_rotations()[7];
    let mut rotated = chair.clone();
    rotated.map_positions(|p| rot * p);
    let d_rot = lfd_distance(&f_chair, &lfd_features(&rotated));

    let d_diff = lfd_distance(&f_chair, &lfd_features(&airplane));
    let d_box = lfd_distance(
        &f_chair,
        &lfd_features(&cuboid(DVec3::ZERO, DVec3::new(0.5, 0.2, 0.1))),
    );
    println!(
        "LFD chair vs rotated chair {d_rot}, chair vs airplane {d_diff}, chair vs box {d_box}"
    );
    assert!(
        d_diff > 1000,
        "dissimilar shapes are in the thousands: {d_diff}"
    );
    assert!(d_box > 1000, "{d_box}");
    // Not 0: each view of the rotated copy is the original's view turned in the image plane,
    // and the reference's features (silhouette bounding-box centre, 8-neighbour perimeter)
    // are only approximately invariant to that.
    assert!(
        d_rot * 3 < d_diff,
        "rotated copy {d_rot} should be far closer than another shape {d_diff}"
    );
    assert!(d_rot * 3 < d_box, "rotated copy {d_rot} vs box {d_box}");
    assert_eq!(
        lfd_distance(&f_chair, &lfd_features(&airplane)),
        lfd_distance(&lfd_features(&airplane), &f_chair),
        "symmetric"
    );
}

#[test]
fn silhouette_of_a_box_has_the_projected_area() {
    // a 1 × 0.5 × 0.25 box seen along z covers 1 × 0.5 of the [-1, 1]² window: 1/8 of the pixels
    let b = cuboid(DVec3::ZERO, DVec3::new(0.5, 0.25, 0.125));
    let img = render_silhouette(&b.positions, &b.triangles, DVec3::Z);
    let covered = img.iter().filter(|&&c| c).count() as f64;
    let expected = (IMAGE_SIZE * IMAGE_SIZE) as f64 / 8.0;
    assert!(
        (covered - expected).abs() / expected < 0.02,
        "covered {covered}, expected {expected}"
    );
}
