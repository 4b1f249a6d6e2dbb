//! The one ground-truth path (samples → outer-surface filter → fit) that `prepare` and
//! `remesh` share: the filter itself, and `prepare`'s targets being exactly that path's.
use glam::DVec3;
use qemesh::data::ground_truth::{
    ground_truth, outer_surface_mask, outer_surface_mask_per_probe, CONTACT_GAP,
};
use qemesh::data::prepare::{prepare_mesh, PrepareOptions};
use qemesh::data::remesh::RemeshOptions;
use qemesh::data::source::fnv1a64;
use qemesh::data::synth::{generate, Category};
use qemesh::data::targets::TargetOptions;
use qemesh::geometry::normalize::normalize_mesh;
use qemesh::geometry::orient::orient_consistently;
use qemesh::geometry::primitives::cuboid;
use qemesh::geometry::sample::sample_surface;
use qemesh::geometry::{Mesh, Rng};

#[test]
fn buried_faces_of_overlapping_boxes_are_dropped() {
    // box A [-0.5, 0.5]³ and box B shifted by 0.5 in x: the part of each box's surface
    // inside the other is buried; the union is a box, with no concave contact
    let mut m = cuboid(DVec3::ZERO, DVec3::splat(0.5));
    m.append(&cuboid(DVec3::new(0.5, 0.0, 0.0), DVec3::splat(0.5)));
    let s = sample_surface(&m, 20_000, &mut Rng::new(2));
    for threads in [1, 3] {
        let keep = outer_surface_mask(&m, &s, CONTACT_GAP, threads);
        for (i, p) in s.points.iter().enumerate() {
            // the buried faces are x = 0 (of B) and x = 0.5 (of A) within |y|, |z| < 0.5
            let on_buried_face = (p.x.abs() < 1e-9 || (p.x - 0.5).abs() < 1e-9)
                && p.y.abs() < 0.5 - 1e-6
                && p.z.abs() < 0.5 - 1e-6;
            // the sides of the overlap slab (0 < x < 0.5) are outer surface of both: kept
            assert_eq!(keep[i], !on_buried_face, "sample {p}, {threads} threads");
        }
        // 2 of 12 box faces are buried: about 1/6 of the samples
        let removed = keep.iter().filter(|k| !**k).count();
        let share = removed as f64 / s.points.len() as f64;
        assert!((share - 1.0 / 6.0).abs() < 0.02, "{share}");
    }
}

/// The shared probes decide exactly as one winding number per probe does, on unions of
/// overlapping parts of every category, on slits below and above the gap, whatever the
/// thread count, and with samples carrying no useful face index.
#[test]
fn shared_probes_decide_like_one_winding_number_per_probe() {
    let mut shapes: Vec<(String, Mesh)> = Vec::new();
    for (i, cat) in Category::ALL.into_iter().enumerate() {
        for seed in [i as u64, 40 + i as u64] {
            let mut m = generate(cat, seed);
            normalize_mesh(&mut m, 0.9);
            shapes.push((format!("{cat} {seed}"), m));
        }
    }
    for gap in [3e-4, 0.05] {
        let mut m = cuboid(DVec3::new(0.0, 0.0, -0.3), DVec3::new(0.6, 0.5, 0.3));
        m.append(&cuboid(
            DVec3::new(0.1, 0.0, gap + 0.25),
            DVec3::new(0.4, 0.3, 0.25),
        ));
        shapes.push((format!("slit {gap}"), m));
    }
    for (name, m) in &shapes {
        let mut s = sample_surface(m, 12_000, &mut Rng::new(5));
        let want = outer_surface_mask_per_probe(m, &s, CONTACT_GAP);
        let removed = want.iter().filter(|k| !**k).count();
        assert_eq!(
            removed > 0,
            name != "slit 0.05",
            "{name}: {removed} dropped"
        );
        for threads in [1, 3] {
            let got = outer_surface_mask(m, &s, CONTACT_GAP, threads);
            let wrong = got.iter().zip(&want).filter(|(a, b)| a != b).count();
            assert_eq!(
                wrong, 0,
                "{name}, {threads} threads: {wrong} of {removed} differ"
            );
        }
        s.faces = (0..s.points.len() as u32).collect();
        assert!(
            outer_surface_mask(m, &s, CONTACT_GAP, 2) == want,
            "{name}, no face runs"
        );
    }
}

fn small_prepare(n: usize, samples: usize) -> PrepareOptions {
    PrepareOptions {
        resolution: n,
        samples: Some(samples),
        targets: TargetOptions {
            k: 2,
            occupancy_points: 500,
            ..Default::default()
        },
        ..Default::default()
    }
}

/// `prepare`'s samples and PoNQ are the shared path's, run on the same normalized mesh
/// with the shape's RNG stream: nothing else filters or fits.
#[test]
fn prepared_targets_are_the_shared_ground_truth() {
    let opts = small_prepare(16, 6000);
    for (cat, seed) in [(Category::Chair, 3), (Category::Car, 1)] {
        let id = format!("{cat}_{seed}");
        let mesh = generate(cat, seed);
        let (rec, _) = prepare_mesh(mesh.clone(), &id, "test", Some(cat), &opts).unwrap();
        let mut normalized = mesh;
        orient_consistently(&mut normalized);
        normalize_mesh(&mut normalized, opts.margin);
        let mut rng = Rng::derive(opts.seed, fnv1a64(&id));
        let gt = ground_truth(&normalized, &opts.ground_truth_options(), &mut rng);
        assert!(
            gt.removed > 0,
            "{id}: parts overlap, some samples are buried"
        );
        assert_eq!(
            (
                rec.meta.counts.samples,
                rec.meta.counts.inner_samples_removed
            ),
            (gt.samples.points.len(), gt.removed)
        );
        let p = rec.ponq();
        assert_eq!(p.cells, gt.ponq.cells);
        for (a, b) in p.points.iter().zip(&gt.ponq.points) {
            assert!((*a - *b).abs().max_element() < 1e-6, "{id}: {a} vs {b}");
        }
        // the same sample set (the file holds it sorted by cell)
        let key = |v: [f32; 3]| v.map(f32::to_bits);
        let mut stored: Vec<_> = rec.sample_points.iter().map(|&v| key(v)).collect();
        let mut drawn: Vec<_> = gt
            .samples
            .points
            .iter()
            .map(|v| key(v.as_vec3().to_array()))
            .collect();
        stored.sort_unstable();
        drawn.sort_unstable();
        assert!(stored == drawn, "{id}: sample sets differ");
    }
    // and `remesh` builds the same options from its own settings
    let remesh = RemeshOptions {
        grid_n: 16,
        k: 2,
        samples: Some(6000),
        ..Default::default()
    };
    let mut from_prepare = opts.ground_truth_options();
    from_prepare.threads = 0;
    assert_eq!(remesh.ground_truth_options(), from_prepare);
}

/// Two boxes stacked along z with a slit of `gap` between them: the walls facing each
/// other across it are not the solid's boundary when the slit is below CONTACT_GAP.
/// `prepare` used to keep them (its own filter probed 1e-5 in front of each sample).
#[test]
fn prepare_drops_walls_facing_across_a_slit_below_the_contact_gap() {
    let gap = 3e-4;
    let mut m: Mesh = cuboid(DVec3::new(0.0, 0.0, -0.3), DVec3::new(0.6, 0.5, 0.3));
    m.append(&cuboid(
        DVec3::new(0.1, 0.0, gap + 0.25),
        DVec3::new(0.4, 0.3, 0.25),
    ));
    let (rec, _) = prepare_mesh(m, "slit", "test", None, &small_prepare(16, 20_000)).unwrap();
    let norm = &rec.meta.normalization;
    let walls = rec
        .sample_points
        .iter()
        .map(|p| norm.invert(DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64)))
        .filter(|p| {
            let covered = (p.x - 0.1).abs() < 0.4 - 1e-3 && p.y.abs() < 0.3 - 1e-3;
            covered && (p.z.abs() < 1e-5 || (p.z - gap).abs() < 1e-5)
        })
        .count();
    assert_eq!(walls, 0, "{walls} samples on the slit's walls");
    // the walls are 0.96 of the 7.4 of surface area: 13 %
    let share = rec.meta.counts.inner_samples_removed as f64 / 20_000.0;
    assert!((share - 0.96 / 7.4).abs() < 0.015, "{share}");
}
