//! The QEM loss kernel pair: forward values and gradients vs an f64 CPU reference (whose
//! gradients are f64 central differences, independent of the kernel's hand-derived
//! backward) on odd sizes (B = 2, N = 5, K = 3, cells with 1..7 samples and some with
//! many, table and sample ranges in shuffled order), K = 1 and K = 8, ties, f32 finite
//! differences through raw -> heads -> qem_loss, and the input errors.
use qemesh::geometry::rng::Rng;
use qemesh::ops::qem_loss::{self, QemSamples, CHAMFER, NORMAL, POINT_PLANE, QUADRIC};
use qemesh::ops::{self, ponq_head};
use qemesh::tensor::{no_grad, Tensor};
use qemesh::testing::{assert_close, gpu, random_vec};

/// One batch of surface samples, as `QemSamples::upload` takes it.
struct Case {
    b: usize,
    n: usize,
    k: usize,
    cells: Vec<[u32; 4]>,
    points: Vec<[f32; 3]>,
    normals: Vec<[f32; 3]>,
}

impl Case {
    fn grid_cells(&self) -> usize {
        self.n.pow(3)
    }
    /// Flat index of (b, channel, cell) in a [B, per·K, N, N, N] tensor.
    fn at(&self, per: usize, b: usize, ch: usize, cell: usize) -> usize {
        (b * per * self.k + ch) * self.grid_cells() + cell
    }
    fn shape(&self, per: usize) -> [usize; 5] {
        [self.b, per * self.k, self.n, self.n, self.n]
    }
    fn upload(&self) -> QemSamples {
        QemSamples::upload(
            gpu(),
            self.b,
            self.n,
            &self.cells,
            &self.points,
            &self.normals,
        )
        .unwrap()
    }
}

/// `per_item` active cells per batch item with 1..=7 samples each, except that the first
/// cells of item 0 get the counts in `big`; the table is in random cell order and the
/// samples of the cells are laid out in another random order.
fn make_case(seed: u64, b: usize, n: usize, k: usize, per_item: usize, big: &[u32]) -> Case {
    let mut rng = Rng::new(seed);
    let cells_n = n * n * n;
    let mut entries: Vec<(u32, u32, u32)> = Vec::new(); // (b, cell, count)
    for bi in 0..b {
        let mut all: Vec<u32> = (0..cells_n as u32).collect();
        for i in (1..all.len()).rev() {
            all.swap(i, rng.below(i + 1));
        }
        for (m, &cell) in all.iter().take(per_item).enumerate() {
            let count = match big.get(m) {
                Some(&c) if bi == 0 => c,
                _ => 1 + rng.below(7) as u32,
            };
            entries.push((bi as u32, cell, count));
        }
    }
    // Sample blocks in a shuffled order, unrelated to the table's.
    let mut block_order: Vec<usize> = (0..entries.len()).collect();
    for i in (1..block_order.len()).rev() {
        block_order.swap(i, rng.below(i + 1));
    }
    let h = 2.0 / n as f64;
    let mut cells = vec![[0u32; 4]; entries.len()];
    let (mut points, mut normals) = (Vec::new(), Vec::new());
    for &e in &block_order {
        let (bi, cell, count) = entries[e];
        let c = cell as usize;
        let ijk = [c / (n * n), (c / n) % n, c % n];
        cells[e] = [bi, cell, points.len() as u32, count];
        for _ in 0..count {
            let p: [f32; 3] = std::array::from_fn(|a| {
                (-1.0 + (ijk[a] as f64 + rng.range(0.02, 0.98)) * h) as f32
            });
            let v: [f64; 3] = std::array::from_fn(|_| rng.normal());
            let len = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            points.push(p);
            normals.push(v.map(|x| (x / len) as f32));
        }
    }
    Case {
        b,
        n,
        k,
        cells,
        points,
        normals,
    }
}

/// The f64 reference: the four losses, each sample's assigned k (in table order) and, per
/// (cell entry, k), the index of its nearest sample.
struct Reference {
    losses: [f64; 4],
    assigned: Vec<usize>,
    nearest: Vec<usize>,
}

fn reference(case: &Case, pts: &[f64], nrm: &[f64], quad: &[f64]) -> Reference {
    let k = case.k;
    let (mut sums, mut spread) = ([0.0f64; 4], 0.0f64);
    let (mut assigned, mut nearest) = (Vec::new(), Vec::new());
    let mut s_total = 0usize;
    for &[b, cell, first, count] in &case.cells {
        let (b, cell) = (b as usize, cell as usize);
        let v: Vec<[f64; 3]> = (0..k)
            .map(|kk| std::array::from_fn(|a| pts[case.at(3, b, 3 * kk + a, cell)]))
            .collect();
        let nv: Vec<[f64; 3]> = (0..k)
            .map(|kk| std::array::from_fn(|a| nrm[case.at(3, b, 3 * kk + a, cell)]))
            .collect();
        // Full symmetric A from (xx, xy, xz, yy, yz, zz).
        let av: Vec<[[f64; 3]; 3]> = (0..k)
            .map(|kk| {
                let q = |j: usize| quad[case.at(6, b, 6 * kk + j, cell)];
                [[q(0), q(1), q(2)], [q(1), q(3), q(4)], [q(2), q(4), q(5)]]
            })
            .collect();
        let mut best_j = vec![(f64::INFINITY, 0usize); k];
        for j in first as usize..(first + count) as usize {
            let s = case.points[j].map(|x| x as f64);
            let ns = case.normals[j].map(|x| x as f64);
            let d2 = |kk: usize| (0..3).map(|a| (v[kk][a] - s[a]).powi(2)).sum::<f64>();
            let mut a = 0;
            for (kk, best) in best_j.iter_mut().enumerate() {
                if d2(kk) < d2(a) {
                    a = kk;
                }
                if d2(kk) < best.0 {
                    *best = (d2(kk), j);
                }
            }
            let e: f64 = (0..3).map(|x| ns[x] * (v[a][x] - s[x])).sum();
            sums[0] += e * e;
            sums[1] += (0..3).map(|x| (nv[a][x] - ns[x]).powi(2)).sum::<f64>();
            for r in 0..3 {
                for c in 0..3 {
                    sums[2] += (av[a][r][c] - ns[r] * ns[c]).powi(2);
                }
            }
            sums[3] += d2(a);
            assigned.push(a);
            s_total += 1;
        }
        spread += best_j.iter().map(|b| b.0).sum::<f64>();
        nearest.extend(best_j.iter().map(|b| b.1));
    }
    let s = s_total as f64;
    let p = (k * case.cells.len()) as f64;
    Reference {
        losses: [
            sums[0] / s,
            sums[1] / s,
            sums[2] / s,
            sums[3] / s + spread / p,
        ],
        assigned,
        nearest,
    }
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

/// d(Σ w·losses)/d (points, normals, quadrics) by f64 central differences of the
/// reference, over the active cells' entries (zero elsewhere).
fn reference_grads(
    case: &Case,
    pts: &[f32],
    nrm: &[f32],
    quad: &[f32],
    w: &[f32; 4],
) -> [Vec<f32>; 3] {
    let mut x = [f64s(pts), f64s(nrm), f64s(quad)];
    let proj = |x: &[Vec<f64>; 3]| -> f64 {
        let l = reference(case, &x[0], &x[1], &x[2]).losses;
        (0..4).map(|i| l[i] * w[i] as f64).sum()
    };
    let mut out = [
        vec![0.0f32; pts.len()],
        vec![0.0f32; nrm.len()],
        vec![0.0f32; quad.len()],
    ];
    let eps = 1e-6;
    for (input, per) in [(0, 3), (1, 3), (2, 6)] {
        for &[b, cell, _, _] in &case.cells {
            for ch in 0..per * case.k {
                let i = case.at(per, b as usize, ch, cell as usize);
                let x0 = x[input][i];
                x[input][i] = x0 + eps;
                let up = proj(&x);
                x[input][i] = x0 - eps;
                let down = proj(&x);
                x[input][i] = x0;
                out[input][i] = ((up - down) / (2.0 * eps)) as f32;
            }
        }
    }
    out
}

/// Head outputs from random raws (so normals are unit and quadrics PSD, as in training).
fn head_outputs(case: &Case, seed: u64) -> [Vec<f32>; 3] {
    let g = gpu();
    let _ng = no_grad();
    let raw = |per: usize, s: u64, lo: f32, hi: f32| {
        let shape = case.shape(per);
        Tensor::from_slice(g, &shape, &random_vec(s, shape.iter().product(), lo, hi)).unwrap()
    };
    let v = ponq_head::cell_points(&raw(3, seed, -2.0, 2.0), case.k).unwrap();
    let n = ponq_head::unit_normals(&raw(3, seed + 1, -1.0, 1.0), case.k).unwrap();
    let a = ponq_head::cholesky_quadric(&raw(6, seed + 2, -1.5, 1.5), case.k).unwrap();
    [
        v.to_vec().unwrap(),
        n.to_vec().unwrap(),
        a.to_vec().unwrap(),
    ]
}

/// qem_loss on leaves holding `values`; returns the losses and d(Σ w·losses)/d each input.
fn gpu_loss_and_grads(
    case: &Case,
    samples: &QemSamples,
    values: &[Vec<f32>; 3],
    w: &[f32; 4],
) -> (Vec<f32>, [Vec<f32>; 3]) {
    let g = gpu();
    let leaf = |v: &[f32], per: usize| {
        Tensor::from_slice(g, &case.shape(per), v)
            .unwrap()
            .requires_grad_leaf()
    };
    let (p, n, a) = (
        leaf(&values[0], 3),
        leaf(&values[1], 3),
        leaf(&values[2], 6),
    );
    let l = qem_loss::qem_loss(&p, &n, &a, case.k, samples).unwrap();
    assert_eq!(l.shape(), &[4]);
    let wt = Tensor::from_slice(g, &[4], w).unwrap();
    let total = ops::sum_all(&ops::mul(&l, &wt).unwrap()).unwrap();
    let grads = total.backward().unwrap();
    let get = |t: &Tensor| grads.get(t).unwrap().to_vec().unwrap();
    (l.to_vec().unwrap(), [get(&p), get(&n), get(&a)])
}

fn check_against_reference(case: &Case, seed: u64, w: [f32; 4], what: &str) {
    let samples = case.upload();
    assert_eq!(samples.num_cells(), case.cells.len());
    assert_eq!(samples.num_samples(), case.points.len());
    let values = head_outputs(case, seed);
    let (losses, grads) = gpu_loss_and_grads(case, &samples, &values, &w);
    let want = reference(
        case,
        &f64s(&values[0]),
        &f64s(&values[1]),
        &f64s(&values[2]),
    );
    let want_l: Vec<f32> = want.losses.iter().map(|&x| x as f32).collect();
    assert_close(&losses, &want_l, 1e-5, 0.0, &format!("{what}: losses"));
    let want_g = reference_grads(case, &values[0], &values[1], &values[2], &w);
    for (i, name) in ["points", "normals", "quadrics"].iter().enumerate() {
        assert_close(
            &grads[i],
            &want_g[i],
            1e-4,
            1e-7,
            &format!("{what}: d/d {name}"),
        );
    }
}

#[test]
fn losses_and_gradients_match_reference() {
    // 2 × 23 cells (not a multiple of the 64-cell workgroup), counts 1..7 plus 40 and 130.
    let case = make_case(1, 2, 5, 3, 23, &[40, 130]);
    assert!(case.cells.iter().any(|c| c[3] == 1));
    check_against_reference(&case, 10, [0.7, -1.3, 0.4, 1.9], "B2 N5 K3");
}

#[test]
fn one_and_eight_points_per_cell() {
    let case = make_case(2, 1, 3, 1, 7, &[12]);
    check_against_reference(&case, 20, [1.0, 0.5, -0.25, 2.0], "K1");
    // 70 cells: two workgroups, the second partial.
    let case = make_case(3, 2, 4, 8, 35, &[60, 25]);
    check_against_reference(&case, 30, [-0.5, 1.5, 0.75, 1.25], "K8");
}

#[test]
fn ties_go_to_the_lowest_k() {
    // Points 0 and 1 of every cell coincide: point 1 is never assigned, so its normal and
    // quadric get no gradient, while point 0's do.
    let case = make_case(4, 1, 3, 3, 9, &[]);
    let mut values = head_outputs(&case, 40);
    for &[b, cell, _, _] in &case.cells {
        for a in 0..3 {
            let from = case.at(3, b as usize, a, cell as usize);
            values[0][case.at(3, b as usize, 3 + a, cell as usize)] = values[0][from];
        }
    }
    let samples = case.upload();
    let (losses, grads) = gpu_loss_and_grads(&case, &samples, &values, &[1.0; 4]);
    let want = reference(
        &case,
        &f64s(&values[0]),
        &f64s(&values[1]),
        &f64s(&values[2]),
    );
    assert!(want.assigned.iter().all(|&a| a != 1));
    assert!(want.assigned.contains(&0));
    let want_l: Vec<f32> = want.losses.iter().map(|&x| x as f32).collect();
    assert_close(&losses, &want_l, 1e-5, 0.0, "ties: losses");
    let mut k0_normal_grad = 0.0f32;
    for &[b, cell, _, _] in &case.cells {
        for a in 0..3 {
            assert_eq!(grads[1][case.at(3, b as usize, 3 + a, cell as usize)], 0.0);
            k0_normal_grad += grads[1][case.at(3, b as usize, a, cell as usize)].abs();
        }
        for j in 0..6 {
            assert_eq!(grads[2][case.at(6, b as usize, 6 + j, cell as usize)], 0.0);
        }
    }
    assert!(k0_normal_grad > 0.0);
}

/// Σ w·qem_loss(heads(raws)) on the GPU, projected in f64.
fn composed(case: &Case, samples: &QemSamples, raws: &[Vec<f32>; 3], w: &[f32; 4]) -> f64 {
    let g = gpu();
    let _ng = no_grad();
    let t = |v: &[f32], per| Tensor::from_slice(g, &case.shape(per), v).unwrap();
    let l = qem_loss::qem_loss(
        &ponq_head::cell_points(&t(&raws[0], 3), case.k).unwrap(),
        &ponq_head::unit_normals(&t(&raws[1], 3), case.k).unwrap(),
        &ponq_head::cholesky_quadric(&t(&raws[2], 6), case.k).unwrap(),
        case.k,
        samples,
    )
    .unwrap()
    .to_vec()
    .unwrap();
    (0..4).map(|i| l[i] as f64 * w[i] as f64).sum()
}

/// cell_points on the CPU (to see whether a raw step moves an assignment).
fn points_of(case: &Case, raw: &[f32]) -> Vec<f64> {
    let n = case.n;
    let h = 2.0 / n as f64;
    raw.iter()
        .enumerate()
        .map(|(i, &r)| {
            let cell = i % case.grid_cells();
            let ijk = [cell / (n * n), (cell / n) % n, cell % n];
            let axis = (i / case.grid_cells()) % 3;
            -1.0 + (ijk[axis] as f64 + 0.5) * h + 0.5 * h * (r as f64).tanh()
        })
        .collect()
}

#[test]
fn composition_matches_finite_differences() {
    let g = gpu();
    // Few samples (S ≈ 90) so that each raw entry's gradient is well above f32 noise.
    let case = make_case(5, 2, 5, 3, 6, &[40, 1]);
    let samples = case.upload();
    let w = [30.0f32, 0.5, 0.2, 20.0];
    let raws = [
        random_vec(50, case.shape(3).iter().product(), -1.5, 1.5),
        random_vec(51, case.shape(3).iter().product(), -1.0, 1.0),
        random_vec(52, case.shape(6).iter().product(), -1.2, 1.2),
    ];
    // Autograd through the composition.
    let leaves: Vec<Tensor> = raws
        .iter()
        .zip([3, 3, 6])
        .map(|(r, per)| {
            Tensor::from_slice(g, &case.shape(per), r)
                .unwrap()
                .requires_grad_leaf()
        })
        .collect();
    let l = qem_loss::qem_loss(
        &ponq_head::cell_points(&leaves[0], case.k).unwrap(),
        &ponq_head::unit_normals(&leaves[1], case.k).unwrap(),
        &ponq_head::cholesky_quadric(&leaves[2], case.k).unwrap(),
        case.k,
        &samples,
    )
    .unwrap();
    let wt = Tensor::from_slice(g, &[4], &w).unwrap();
    let grads = ops::sum_all(&ops::mul(&l, &wt).unwrap())
        .unwrap()
        .backward()
        .unwrap();
    let auto: Vec<Vec<f32>> = leaves
        .iter()
        .map(|t| grads.get(t).unwrap().to_vec().unwrap())
        .collect();

    // Entries: every channel of the 40-sample cell, a one-sample
    // cell, two others, and one inactive cell (gradient 0).
    let mut picked: Vec<(usize, usize)> = Vec::new(); // (b, cell)
    let big = case.cells.iter().find(|c| c[3] == 40).unwrap();
    picked.push((big[0] as usize, big[1] as usize));
    let single = case.cells.iter().find(|c| c[3] == 1).unwrap();
    picked.push((single[0] as usize, single[1] as usize));
    for c in case.cells.iter().filter(|c| c[3] > 1 && c[3] < 40).take(2) {
        picked.push((c[0] as usize, c[1] as usize));
    }
    let inactive = (0..case.grid_cells())
        .find(|&c| !case.cells.iter().any(|e| e[0] == 1 && e[1] as usize == c))
        .unwrap();
    picked.push((1, inactive));

    let eps = 1e-2f32;
    let base_points = points_of(&case, &raws[0]);
    let base_values = |pts: &[f64]| {
        // Only the assignment matters here: normals and quadrics do not move it.
        let zeros3 = vec![0.0; raws[1].len()];
        let zeros6 = vec![0.0; raws[2].len()];
        let r = reference(&case, pts, &zeros3, &zeros6);
        (r.assigned, r.nearest)
    };
    let base_assignment = base_values(&base_points);
    let (mut checked, mut skipped) = (0, 0);
    for (input, per) in [(0usize, 3usize), (1, 3), (2, 6)] {
        let (mut got, mut want) = (Vec::new(), Vec::new());
        for &(b, cell) in &picked {
            for ch in 0..per * case.k {
                let i = case.at(per, b, ch, cell);
                let mut up = raws.clone();
                up[input][i] += eps;
                let mut down = raws.clone();
                down[input][i] -= eps;
                if input == 0
                    && (base_values(&points_of(&case, &up[0])) != base_assignment
                        || base_values(&points_of(&case, &down[0])) != base_assignment)
                {
                    // The step crosses an assignment switch: no derivative to compare.
                    skipped += 1;
                    continue;
                }
                let fd = (composed(&case, &samples, &up, &w)
                    - composed(&case, &samples, &down, &w))
                    / (2.0 * eps as f64);
                got.push(auto[input][i]);
                want.push(fd as f32);
                checked += 1;
            }
        }
        assert_close(
            &got,
            &want,
            2e-2,
            2e-4,
            &format!("composition: d/d raw input {input} (autograd vs finite differences)"),
        );
    }
    assert!(
        skipped * 10 < checked,
        "{skipped} entries skipped at assignment switches, {checked} checked"
    );
    // The inactive cell's entries are exactly zero.
    for (input, per) in [(0usize, 3usize), (1, 3), (2, 6)] {
        for ch in 0..per * case.k {
            assert_eq!(auto[input][case.at(per, 1, ch, inactive)], 0.0);
        }
    }
}

#[test]
fn upload_rejects_bad_samples() {
    let g = gpu();
    // N = 2: cell 0 spans [-1, 0]³, cell 7 spans [0, 1]³.
    let pts = [[-0.5f32, -0.5, -0.5], [0.5, 0.5, 0.5], [0.2, 0.7, 0.9]];
    let nrm = [[0.0f32, 0.0, 1.0]; 3];
    let up = |batch: usize, cells: &[[u32; 4]], p: &[[f32; 3]], n: &[[f32; 3]]| {
        QemSamples::upload(g, batch, 2, cells, p, n)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default()
    };
    let ok = [[0u32, 0, 0, 1], [0, 7, 1, 2]];
    let s = QemSamples::upload(g, 1, 2, &ok, &pts, &nrm).unwrap();
    assert_eq!((s.num_cells(), s.num_samples()), (2, 3));
    let e = up(1, &[[1, 0, 0, 1]], &pts, &nrm);
    assert!(
        e.contains("batch item 1") && e.contains("batch of 1"),
        "{e}"
    );
    let e = up(1, &[[0, 8, 0, 1]], &pts, &nrm);
    assert!(e.contains("flat index 8") && e.contains("8 cells"), "{e}");
    let e = up(1, &[[0, 0, 0, 0]], &pts, &nrm);
    assert!(e.contains("no samples"), "{e}");
    let e = up(1, &[[0, 7, 2, 2]], &pts, &nrm);
    assert!(
        e.contains("2..4") && e.contains("past the 3 samples"),
        "{e}"
    );
    let e = up(1, &[[0, 7, u32::MAX, 2]], &pts, &nrm);
    assert!(e.contains("past the 3 samples"), "{e}");
    let e = up(1, &[[0, 7, 1, 1], [0, 7, 2, 1]], &pts, &nrm);
    assert!(e.contains("repeats batch 0, cell 7"), "{e}");
    let e = up(1, &[], &pts, &nrm);
    assert!(e.contains("no active cells"), "{e}");
    let e = up(1, &ok, &pts, &nrm[..2]);
    assert!(e.contains("3 sample points but 2 normals"), "{e}");
    let mut bad = pts;
    bad[2][1] = f32::NAN;
    let e = up(1, &ok, &bad, &nrm);
    assert!(e.contains("sample 2 is not finite"), "{e}");
    let mut bad_n = nrm;
    bad_n[0][0] = f32::INFINITY;
    let e = up(1, &ok, &pts, &bad_n);
    assert!(e.contains("sample 0 is not finite"), "{e}");
    // Sample 2 in cell (0, 1, 1) = flat 3, not 7: an axis mix-up.
    let e = up(1, &[[0, 3, 2, 1]], &pts, &nrm);
    assert!(e.contains("outside its cell [0, 1, 1]"), "{e}");
    let e = up(0, &ok, &pts, &nrm);
    assert!(e.contains("must be positive"), "{e}");
}

#[test]
fn qem_loss_rejects_mismatched_tensors() {
    let g = gpu();
    let pts = [[-0.5f32, -0.5, -0.5]];
    let nrm = [[0.0f32, 0.0, 1.0]];
    let samples = QemSamples::upload(g, 2, 3, &[[1, 0, 0, 1]], &pts, &nrm).unwrap();
    let z = |s: &[usize]| Tensor::zeros(g, s).unwrap();
    let (p, q) = (z(&[2, 6, 3, 3, 3]), z(&[2, 12, 3, 3, 3]));
    assert!(qem_loss::qem_loss(&p, &p, &q, 2, &samples).is_ok());
    let err = |p: &Tensor, n: &Tensor, q: &Tensor, k: usize| {
        qem_loss::qem_loss(p, n, q, k, &samples)
            .unwrap_err()
            .to_string()
    };
    let e = err(&p, &p, &q, 0);
    assert!(e.contains("K = 0"), "{e}");
    let (p9, q9) = (z(&[2, 27, 3, 3, 3]), z(&[2, 54, 3, 3, 3]));
    let e = err(&p9, &p9, &q9, 9);
    assert!(e.contains("K = 9") && e.contains("1..=8"), "{e}");
    let e = err(&z(&[1, 6, 3, 3, 3]), &p, &q, 2);
    assert!(e.contains("points") && e.contains("batch 2 at 3³"), "{e}");
    let e = err(&p, &z(&[2, 6, 4, 4, 4]), &q, 2);
    assert!(e.contains("normals") && e.contains("uploaded"), "{e}");
    let e = err(&p, &p, &p, 2);
    assert!(
        e.contains("quadrics") && e.contains("expected 6·K = 12"),
        "{e}"
    );
    let e = err(&p, &z(&[2, 7, 3, 3, 3]), &q, 2);
    assert!(e.contains("not a multiple of 3"), "{e}");
    let e = err(&p, &p, &z(&[2, 12, 3, 3]), 2);
    assert!(e.contains("rank 4"), "{e}");
    let e = err(&p, &p, &z(&[2, 12, 3, 3, 2]), 2);
    assert!(e.contains("not a cubic grid"), "{e}");
    // The term order the constants name.
    assert_eq!([POINT_PLANE, NORMAL, QUADRIC, CHAMFER], [0, 1, 2, 3]);
}
