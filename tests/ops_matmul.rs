//! matmul / linear through the engine: both kernel variants with every transpose and
//! bias combination against the CPU reference, batch broadcasting, the subgroup twin of
//! the register kernel against the plain one, the interleaved long-K entry, the backward
//! via finite differences, and shape errors.
use qemesh::gpu::Gpu;
use qemesh::ops::matmul::{self, BiasAxis, Gemm, MatmulVariant};
use qemesh::ops::reference::{self, MatmulShape};
use qemesh::tensor::Tensor;
use qemesh::testing::{assert_close, gpu, grad_check, random_vec, GradCheck};

const VARIANTS: [MatmulVariant; 2] = [MatmulVariant::Register, MatmulVariant::Tiled];

fn upload(shape: &[usize], data: &[f32]) -> Tensor {
    Tensor::from_slice(gpu(), shape, data).expect("upload")
}

#[test]
fn gemm_variants_match_the_reference() {
    let mut seed = 0;
    for variant in VARIANTS {
        for trans_a in [false, true] {
            for trans_b in [false, true] {
                // n = 28: rows of C are whole vec4s (the vec4-store entry), the last
                // 8-column block half full.
                for (with_bias, b_broadcast, n) in [
                    (false, false, 29),
                    (true, true, 29),
                    (false, true, 29),
                    (false, false, 28),
                    (true, true, 28),
                    (true, false, 28),
                ] {
                    seed += 1;
                    let (batch, m, k) = (2, 37, 71);
                    let mut shape = MatmulShape::dense(batch, m, n, k, trans_a, trans_b);
                    if b_broadcast {
                        shape.b_batch_stride = 0;
                    }
                    let a = random_vec(seed, batch * m * k, -1.0, 1.0);
                    let b_len = if b_broadcast { k * n } else { batch * k * n };
                    let b = random_vec(seed + 100, b_len, -1.0, 1.0);
                    let bias = random_vec(seed + 200, n, -1.0, 1.0);
                    let g = Gemm {
                        batch,
                        m,
                        n,
                        k,
                        trans_a,
                        trans_b,
                        a_broadcast: false,
                        b_broadcast,
                        variant,
                    };
                    let (at, bt, biast) = (
                        upload(&[a.len()], &a),
                        upload(&[b_len], &b),
                        upload(&[n], &bias),
                    );
                    let bias_arg = with_bias.then_some((&biast, BiasAxis::Columns));
                    let c = matmul::gemm(&at, &bt, bias_arg, &g, &[batch, m, n]).unwrap();
                    let want = reference::matmul(&shape, &a, &b, with_bias.then_some(&bias[..]));
                    assert_close(
                        &c.to_vec().unwrap(),
                        &want,
                        1e-5,
                        1e-4,
                        &format!("{g:?} bias={with_bias}"),
                    );
                }
            }
        }
    }
}

#[test]
fn long_k_with_few_outputs_splits_and_matches_the_reference() {
    // 2 x 1 x 1 output blocks over K = 3001 (the 1x1x1 conv's weight-gradient form, and a
    // 1-row product): the register kernel splits K into slices that do not divide it,
    // and the sum of the splits must match, bias (added once) included.
    let mut seed = 500;
    for (batch, m, n, k, trans_a, trans_b) in [
        (2, 11, 7, 3001, false, true),
        (1, 1, 13, 2900, true, false),
        (3, 5, 9, 777, true, true),
        // n a multiple of 4: the vec4-store entry, split the same way
        (2, 11, 8, 3001, false, true),
    ] {
        seed += 1;
        let shape = MatmulShape::dense(batch, m, n, k, trans_a, trans_b);
        let a = random_vec(seed, batch * m * k, -1.0, 1.0);
        let b = random_vec(seed + 1, batch * k * n, -1.0, 1.0);
        let bias = random_vec(seed + 2, n, -1.0, 1.0);
        let want = reference::matmul(&shape, &a, &b, Some(&bias[..]));
        for variant in VARIANTS {
            let g = Gemm {
                batch,
                m,
                n,
                k,
                trans_a,
                trans_b,
                a_broadcast: false,
                b_broadcast: false,
                variant,
            };
            let (at, bt, biast) = (
                upload(&[a.len()], &a),
                upload(&[b.len()], &b),
                upload(&[n], &bias),
            );
            let c = matmul::gemm(
                &at,
                &bt,
                Some((&biast, BiasAxis::Columns)),
                &g,
                &[batch, m, n],
            )
            .unwrap();
            assert_eq!(c.shape(), [batch, m, n]);
            assert_close(&c.to_vec().unwrap(), &want, 1e-4, 1e-3, &format!("{g:?}"));
        }
    }
}

/// Runs `gemm` on `gpu` (operands uploaded there; a bias with its axis if given) and
/// returns C and the entry points that ran. Tests that check which entry ran pass a device
/// of their own: a profile records every dispatch on its device, those of tests running
/// beside them included.
fn gemm_on(
    gpu: &Gpu,
    g: &Gemm,
    a: &[f32],
    b: &[f32],
    bias: Option<(&[f32], BiasAxis)>,
) -> (Vec<f32>, Vec<&'static str>) {
    let put = |d: &[f32]| Tensor::from_slice(gpu, &[d.len()], d).unwrap();
    let (at, bt) = (put(a), put(b));
    let biast = bias.map(|(d, axis)| (put(d), axis));
    let (c, profile) = gpu
        .profile(|| {
            let bias_arg = biast.as_ref().map(|(t, axis)| (t, *axis));
            matmul::gemm(&at, &bt, bias_arg, g, &[g.batch, g.m, g.n])
        })
        .unwrap();
    let entries = profile.kernels.iter().map(|k| k.entry).collect();
    (c.to_vec().unwrap(), entries)
}

#[test]
fn long_k_products_along_k_interleave_the_splits_and_match_the_reference() {
    // `matmul_k_lanes` takes long-K products with few outputs whose operands both run along
    // k (A stored M x K, B stored N x K: the 1x1x1 conv's weight gradient) on the register
    // variant, without a bias: 8 neighbouring splits share a chunk of K; its `_lanes4` twin
    // (both operands read as vec4s along k) where K is a multiple of 4. K not a multiple
    // of 8 or of the chunk (lanes that run out early), m and n that leave partial blocks,
    // m = 1, several chunks with a short last one, and the tiny VAE's 16 x 8 over 32768
    // voxels; then shapes it must leave to `matmul` / `matmul_store4` (a bias, A stored
    // K x M, a short K).
    // A device of its own (see gemm_on).
    let own = Gpu::new().unwrap();
    let mut seed = 520;
    let (lanes, lanes4, neither) = (Some("matmul_k_lanes"), Some("matmul_k_lanes4"), None);
    for (batch, m, n, k, trans_a, bias, entry) in [
        (2, 11, 7, 3001, false, false, lanes),
        (1, 1, 13, 5003, false, false, lanes),
        (3, 6, 16, 9001, false, false, lanes),
        (2, 11, 7, 3004, false, false, lanes4),
        (1, 1, 13, 5000, false, false, lanes4),
        (3, 6, 16, 9000, false, false, lanes4),
        (1, 16, 8, 32768, false, false, lanes4),
        (2, 11, 8, 3001, false, true, neither),
        (2, 11, 7, 3001, true, false, neither),
        (2, 11, 7, 300, false, false, neither),
    ] {
        seed += 1;
        let shape = MatmulShape::dense(batch, m, n, k, trans_a, true);
        let a = random_vec(seed, batch * m * k, -1.0, 1.0);
        let b = random_vec(seed + 1, batch * k * n, -1.0, 1.0);
        let bias_v = random_vec(seed + 2, n, -1.0, 1.0);
        let want = reference::matmul(&shape, &a, &b, bias.then_some(&bias_v[..]));
        let g = Gemm {
            batch,
            m,
            n,
            k,
            trans_a,
            trans_b: true,
            a_broadcast: false,
            b_broadcast: false,
            variant: MatmulVariant::Register,
        };
        let bias_arg = bias.then_some((&bias_v[..], BiasAxis::Columns));
        let (got, entries) = gemm_on(&own, &g, &a, &b, bias_arg);
        let ran = entries
            .iter()
            .copied()
            .find(|e| e.starts_with("matmul_k_lanes"));
        assert_eq!(
            ran, entry,
            "{g:?}: the k-lanes entry chosen (ran {entries:?})"
        );
        // Sums over up to 32768 terms of products of [-1, 1] values.
        assert_close(&got, &want, 1e-4, 2e-3, &format!("{g:?}"));
    }
}

#[test]
fn gemm_row_bias_and_broadcast_a() {
    // The 1x1x1-conv form: one A for the whole batch, one bias per row.
    let (batch, m, n, k) = (3, 9, 70, 13);
    let a = random_vec(1, m * k, -1.0, 1.0);
    let b = random_vec(2, batch * k * n, -1.0, 1.0);
    let bias = random_vec(3, m, -1.0, 1.0);
    let mut shape = MatmulShape::dense(batch, m, n, k, false, false);
    shape.a_batch_stride = 0;
    let plain = reference::matmul(&shape, &a, &b, None);
    let want: Vec<f32> = plain
        .iter()
        .enumerate()
        .map(|(i, v)| v + bias[(i / n) % m])
        .collect();
    for variant in VARIANTS {
        let g = Gemm {
            batch,
            m,
            n,
            k,
            trans_a: false,
            trans_b: false,
            a_broadcast: true,
            b_broadcast: false,
            variant,
        };
        let (at, bt, biast) = (
            upload(&[m, k], &a),
            upload(&[batch, k, n], &b),
            upload(&[m], &bias),
        );
        let c = matmul::gemm(&at, &bt, Some((&biast, BiasAxis::Rows)), &g, &[batch, m, n]).unwrap();
        assert_close(
            &c.to_vec().unwrap(),
            &want,
            1e-5,
            1e-4,
            &format!("{variant:?}"),
        );
    }
}

#[test]
fn matmul_broadcasts_the_batch_and_matches_the_reference() {
    // (a shape, b shape, the batch the output gets)
    let cases: [(&[usize], &[usize]); 4] = [
        (&[2, 3, 5, 7], &[7, 4]),
        (&[5, 7], &[3, 7, 4]),
        (&[2, 1, 5, 7], &[1, 3, 7, 4]),
        (&[3, 5, 7], &[3, 7, 4]),
    ];
    for variant in VARIANTS {
        for (i, (sa, sb)) in cases.iter().enumerate() {
            let a = random_vec(10 + i as u64, sa.iter().product(), -1.0, 1.0);
            let b = random_vec(20 + i as u64, sb.iter().product(), -1.0, 1.0);
            let c = matmul::matmul_with(&upload(sa, &a), &upload(sb, &b), variant).unwrap();
            // Reference: materialize each operand per output batch entry.
            let out_batch: Vec<usize> = c.shape()[..c.rank() - 2].to_vec();
            let batch: usize = out_batch.iter().product();
            let pick = |shape: &[usize], data: &[f32], bi: usize, mat: usize| -> Vec<f32> {
                let own = &shape[..shape.len() - 2];
                let lead = out_batch.len() - own.len();
                let (mut idx, mut rem, mut stride) = (0, bi, 1);
                for d in (0..out_batch.len()).rev() {
                    let coord = rem % out_batch[d];
                    rem /= out_batch[d];
                    if d >= lead {
                        let od = own[d - lead];
                        idx += if od == 1 { 0 } else { coord } * stride;
                        stride *= od;
                    }
                }
                data[idx * mat..(idx + 1) * mat].to_vec()
            };
            let mut want = Vec::new();
            for bi in 0..batch {
                let am = pick(sa, &a, bi, 35);
                let bm = pick(sb, &b, bi, 28);
                want.extend(reference::matmul(
                    &MatmulShape::dense(1, 5, 4, 7, false, false),
                    &am,
                    &bm,
                    None,
                ));
            }
            assert_close(
                &c.to_vec().unwrap(),
                &want,
                1e-5,
                1e-5,
                &format!("{variant:?} {sa:?} @ {sb:?}"),
            );
        }
    }
}

#[test]
fn matmul_gradients_match_finite_differences() {
    // The last three: 64 columns in the forward (and dB), or in dA: on lavapipe those
    // products run on `matmul_subgroup`, the 9-row forward on `matmul_subgroup_rows16_b4`.
    let cases: [(&[usize], &[usize]); 7] = [
        (&[2, 3, 4], &[4, 5]),
        (&[3, 4], &[2, 4, 5]),
        (&[2, 3, 4], &[2, 4, 5]),
        (&[2, 1, 3, 2], &[1, 2, 2, 3]),
        (&[2, 3, 4], &[4, 64]),
        (&[3, 64], &[64, 2]),
        (&[9, 3], &[3, 64]),
    ];
    for variant in VARIANTS {
        for (i, (sa, sb)) in cases.iter().enumerate() {
            let a = random_vec(30 + i as u64, sa.iter().product(), -1.0, 1.0);
            let b = random_vec(40 + i as u64, sb.iter().product(), -1.0, 1.0);
            grad_check(
                &[(sa, &a), (sb, &b)],
                GradCheck::default(),
                &format!("matmul {variant:?} {sa:?} @ {sb:?}"),
                |t| matmul::matmul_with(&t[0], &t[1], variant),
            );
        }
    }
}

#[test]
fn k_lanes_gradient_matches_finite_differences() {
    // dA = dC B^T of a [2, 3] @ [3, 600] product contracts over C's 600 columns with B
    // stored along them: on the register variant that runs on `matmul_k_lanes4`. B is held
    // fixed (600 x 3 perturbations would only re-check the forward).
    let a = random_vec(61, 6, -1.0, 1.0);
    let bv = random_vec(62, 1800, -1.0, 1.0);
    let b = upload(&[3, 600], &bv);
    let gc = random_vec(63, 1200, -1.0, 1.0);
    let g = Gemm {
        batch: 1,
        m: 2,
        n: 3,
        k: 600,
        trans_a: false,
        trans_b: true,
        a_broadcast: false,
        b_broadcast: false,
        variant: MatmulVariant::Register,
    };
    let (_, entries) = gemm_on(&Gpu::new().unwrap(), &g, &gc, &bv, None);
    assert!(
        entries.contains(&"matmul_k_lanes4"),
        "dA's product runs on matmul_k_lanes4"
    );
    grad_check(
        &[(&[2, 3], &a)],
        GradCheck::default(),
        "matmul [2, 3] @ [3, 600], dA on matmul_k_lanes4",
        |t| matmul::matmul_with(&t[0], &b, MatmulVariant::Register),
    );
}

#[test]
fn swapped_product_gradient_matches_finite_differences() {
    // dA = G B^T of a [64, 3] @ [3, 128] product is 64 x 3 over k = 128: on lavapipe it runs
    // as (B G^T)^T on `matmul_subgroup_bk4` (B stored N x K, k a multiple of 4), then
    // transposed. B is held fixed.
    let a = random_vec(71, 192, -1.0, 1.0);
    let bv = random_vec(72, 384, -1.0, 1.0);
    if gpu().subgroup_lanes() == Some(8) {
        let g = Gemm {
            batch: 1,
            m: 64,
            n: 3,
            k: 128,
            trans_a: false,
            trans_b: true,
            a_broadcast: false,
            b_broadcast: false,
            variant: MatmulVariant::Register,
        };
        let gc = random_vec(73, 8192, -1.0, 1.0);
        let (_, entries) = gemm_on(&Gpu::new().unwrap(), &g, &gc, &bv, None);
        assert!(
            entries.contains(&"matmul_subgroup_bk4"),
            "dA's product runs transposed on matmul_subgroup_bk4 (ran {entries:?})"
        );
    }
    grad_check(
        &[(&[64, 3], &a)],
        GradCheck::default(),
        "matmul [64, 3] @ [3, 128], dA transposed on matmul_subgroup_bk4",
        |t| matmul::matmul_with(&t[0], &upload(&[3, 128], &bv), MatmulVariant::Register),
    );
}

#[test]
fn subgroup_matmul_matches_the_plain_kernel_and_the_reference() {
    // `matmul_subgroup` shares each A value across the lanes of a subgroup. It runs where n
    // is a multiple of 4 and the column-block count (n / 8) a multiple of the subgroup size:
    // on lavapipe (8 lanes), n in 60..64 or 128; with more than 8 rows as
    // `matmul_subgroup_rows16`; `_b4` where B is not transposed, and in 8-row blocks `_bk4`
    // where it is and k is a multiple of 4. Odd m (lanes loading
    // clamped rows; 37 and 19 end in a partial 16-row block, 21 in one of 5 rows), m under
    // 8, 8 and 16 exactly, a half-full last column block (n = 60) on both B loads, both
    // transposes, both bias axes, a broadcast A and a split K; then a shape it must leave to
    // the plain kernel (n = 24). Where n cannot take them (not a multiple of 4, or too few
    // column blocks) but m fills whole subgroups (64 rows) and k >= 128, C^T =
    // op(B)^T op(A)^T runs on them and is transposed.
    // A device of its own (see gemm_on).
    let on = &Gpu::new().unwrap();
    let info = on.info();
    if info.device_type == wgpu::DeviceType::Cpu && info.backend == wgpu::Backend::Vulkan {
        assert_eq!(
            on.subgroup_lanes(),
            Some(8),
            "lavapipe has fixed 8-lane subgroups"
        );
    }
    let off = Gpu::new().unwrap();
    off.set_subgroup_kernels(false);
    assert_eq!(off.subgroup_lanes(), None);
    let mut seed = 900;
    for (batch, m, n, k, trans_a, trans_b, bias_axis, a_broadcast) in [
        (2, 37, 64, 71, false, true, Some(BiasAxis::Columns), false),
        (1, 5, 128, 33, true, false, None, false),
        (3, 19, 60, 40, true, true, Some(BiasAxis::Rows), true),
        (2, 21, 64, 45, false, false, None, true),
        // 8 x 1 output blocks per batch entry over K = 3001: splits (bias added once)
        (1, 8, 64, 3001, false, false, Some(BiasAxis::Columns), false),
        // 2 x 1 16-row blocks over K = 3001: splits on the 16-row entry
        (1, 32, 64, 3001, true, false, Some(BiasAxis::Rows), false),
        (2, 16, 128, 20, false, true, None, false),
        (2, 16, 24, 50, false, true, Some(BiasAxis::Columns), false),
        // n not a multiple of 4 but m = 64 (8 row blocks): C^T on the subgroup kernels
        (2, 64, 59, 130, false, false, Some(BiasAxis::Columns), true),
        (1, 64, 6, 300, true, true, Some(BiasAxis::Rows), false),
        // n = 32: too few column blocks for a subgroup; transposed
        (2, 64, 32, 128, false, true, Some(BiasAxis::Columns), false),
        // the same with K under 128: left to the plain kernel
        (1, 64, 59, 127, false, true, None, false),
        (1, 64, 32, 127, false, false, None, false),
        // vec4 B with a half-full last column block, and transposed onto it
        (1, 12, 60, 20, false, false, Some(BiasAxis::Columns), false),
        (1, 64, 13, 50, true, false, Some(BiasAxis::Rows), false),
        // 8-row blocks with B read as vec4s along n, then along k (A along k, then A
        // stored K x M), and along k with splits of whole vec4s
        (2, 6, 64, 30, false, false, None, true),
        (2, 5, 64, 36, false, true, Some(BiasAxis::Columns), false),
        (1, 7, 128, 44, true, true, Some(BiasAxis::Rows), false),
        (1, 8, 64, 3000, false, true, Some(BiasAxis::Columns), false),
        // 16-row blocks with B transposed and k a multiple of 4: still scalar B loads
        (2, 37, 64, 72, false, true, Some(BiasAxis::Columns), false),
        // 4100 rows with B transposed: B^T stored first, then read as vec4s
        (1, 4100, 64, 59, false, true, Some(BiasAxis::Columns), false),
        (2, 4096, 128, 20, true, true, Some(BiasAxis::Rows), true),
    ] {
        seed += 1;
        let mut shape = MatmulShape::dense(batch, m, n, k, trans_a, trans_b);
        let a_len = if a_broadcast { m * k } else { batch * m * k };
        if a_broadcast {
            shape.a_batch_stride = 0;
        }
        let a = random_vec(seed, a_len, -1.0, 1.0);
        let b = random_vec(seed + 1, batch * k * n, -1.0, 1.0);
        let bias_len = if bias_axis == Some(BiasAxis::Rows) {
            m
        } else {
            n
        };
        let bias = random_vec(seed + 2, bias_len, -1.0, 1.0);
        let g = Gemm {
            batch,
            m,
            n,
            k,
            trans_a,
            trans_b,
            a_broadcast,
            b_broadcast: false,
            variant: MatmulVariant::Register,
        };
        let bias_arg = bias_axis.map(|axis| (&bias[..], axis));
        let subgroup_entry = |entries: Vec<&'static str>| {
            entries
                .into_iter()
                .find(|e| e.starts_with("matmul_subgroup"))
        };
        let (c_on, entries_on) = gemm_on(on, &g, &a, &b, bias_arg);
        let (c_off, entries_off) = gemm_on(&off, &g, &a, &b, bias_arg);
        let (ran_subgroup, ran_off) = (subgroup_entry(entries_on), subgroup_entry(entries_off));
        let lanes = on.subgroup_lanes().unwrap_or(0) as usize;
        let fills = |cols: usize| {
            lanes > 0 && cols.is_multiple_of(4) && cols.div_ceil(8).is_multiple_of(lanes)
        };
        // (rows, TRANS_B) of the product that runs: C's, or C^T's where C is computed
        // transposed (n rows; its B is A, so TRANS_B is !trans_a)
        let runs = if fills(n) {
            Some((m, trans_b))
        } else if fills(m) && k >= 128 {
            Some((n, !trans_a))
        } else {
            None
        };
        // B read as vec4s along n where it is not transposed; in 8-row blocks along k where
        // it is and k is a multiple of 4 (the split lengths are then too)
        // (and from 4096 rows, B^T is stored first so that B is not transposed)
        let expected =
            runs.map(
                |(rows, tb)| match (rows > 8, tb && rows < 4096, k.is_multiple_of(4)) {
                    (true, false, _) => "matmul_subgroup_rows16_b4",
                    (true, true, _) => "matmul_subgroup_rows16",
                    (false, false, _) => "matmul_subgroup_b4",
                    (false, true, true) => "matmul_subgroup_bk4",
                    (false, true, false) => "matmul_subgroup",
                },
            );
        assert_eq!(ran_subgroup, expected, "{g:?}: subgroup entry chosen");
        assert_eq!(ran_off, None, "{g:?}: subgroup kernels switched off");
        // The same K order and FMAs: the same bits.
        assert_eq!(c_on, c_off, "{g:?}: subgroup and plain kernels differ");
        let want = match bias_axis {
            Some(BiasAxis::Rows) => {
                let mut w = reference::matmul(&shape, &a, &b, None);
                for (i, v) in w.iter_mut().enumerate() {
                    *v += bias[(i / n) % m];
                }
                w
            }
            _ => reference::matmul(&shape, &a, &b, bias_axis.map(|_| &bias[..])),
        };
        assert_close(&c_on, &want, 1e-4, 1e-3, &format!("{g:?}"));
    }
}

#[test]
fn linear_matches_the_reference_and_its_gradients() {
    for variant in VARIANTS {
        let (rows, inf, outf) = (19, 13, 10);
        let x = random_vec(1, rows * inf, -1.0, 1.0);
        let w = random_vec(2, outf * inf, -1.0, 1.0);
        let b = random_vec(3, outf, -1.0, 1.0);
        let y = matmul::linear_with(
            &upload(&[rows, inf], &x),
            &upload(&[outf, inf], &w),
            Some(&upload(&[outf], &b)),
            variant,
        )
        .unwrap();
        // y = x w^T + b: B stored [out, in] is TRANS_B.
        let want = reference::matmul(
            &MatmulShape::dense(1, rows, outf, inf, false, true),
            &x,
            &w,
            Some(&b),
        );
        assert_close(
            &y.to_vec().unwrap(),
            &want,
            1e-5,
            1e-5,
            &format!("linear {variant:?}"),
        );
        let xs = [2, 3, 5];
        let x = random_vec(4, 30, -1.0, 1.0);
        let w = random_vec(5, 20, -1.0, 1.0);
        let b = random_vec(6, 4, -1.0, 1.0);
        grad_check(
            &[(&xs, &x), (&[4, 5], &w), (&[4], &b)],
            GradCheck::default(),
            &format!("linear {variant:?}"),
            |t| matmul::linear_with(&t[0], &t[1], Some(&t[2]), variant),
        );
        grad_check(
            &[(&xs, &x), (&[4, 5], &w)],
            GradCheck::default(),
            &format!("linear without bias {variant:?}"),
            |t| matmul::linear_with(&t[0], &t[1], None, variant),
        );
        // 9 rows into 64 features: on lavapipe the forward (B = w transposed) runs on
        // `matmul_subgroup_rows16`.
        grad_check(
            &[
                (&[9, 3], &random_vec(7, 27, -1.0, 1.0)),
                (&[64, 3], &random_vec(8, 192, -1.0, 1.0)),
            ],
            GradCheck::default(),
            &format!("linear 3 -> 64 {variant:?}"),
            |t| matmul::linear_with(&t[0], &t[1], None, variant),
        );
    }
}

#[test]
fn matmul_shape_errors_are_clear() {
    let a = Tensor::zeros(gpu(), &[3, 4]).unwrap();
    let b = Tensor::zeros(gpu(), &[5, 2]).unwrap();
    let msg = matmul::matmul(&a, &b)
        .expect_err("inner mismatch")
        .to_string();
    assert!(msg.contains("inner dimensions 4 and 5"), "{msg}");
    let v = Tensor::zeros(gpu(), &[4]).unwrap();
    assert!(matmul::matmul(&a, &v).is_err());
    let a3 = Tensor::zeros(gpu(), &[2, 3, 4]).unwrap();
    let b3 = Tensor::zeros(gpu(), &[3, 4, 2]).unwrap();
    let msg = matmul::matmul(&a3, &b3)
        .expect_err("batch mismatch")
        .to_string();
    assert!(msg.contains("batch"), "{msg}");
    let w = Tensor::zeros(gpu(), &[6, 5]).unwrap();
    let msg = matmul::linear(&a, &w, None)
        .expect_err("features")
        .to_string();
    assert!(msg.contains("input features"), "{msg}");
    let w = Tensor::zeros(gpu(), &[6, 4]).unwrap();
    let bias = Tensor::zeros(gpu(), &[5]).unwrap();
    let msg = matmul::linear(&a, &w, Some(&bias))
        .expect_err("bias")
        .to_string();
    assert!(msg.contains("bias"), "{msg}");
}

/// `Gpu::gpu_seconds` (the bench's timer) times the passes a closure records and leaves
/// the results intact.
#[test]
fn gpu_seconds_times_the_recorded_work() {
    let (m, n, k) = (33, 17, 65);
    let a = random_vec(1, m * k, -1.0, 1.0);
    let b = random_vec(2, k * n, -1.0, 1.0);
    let (at, bt) = (upload(&[m, k], &a), upload(&[k, n], &b));
    let mut out = None;
    let seconds = gpu()
        .gpu_seconds(|| {
            // More dispatches than one submit holds, so several passes are timed.
            for _ in 0..70 {
                out = Some(matmul::matmul(&at, &bt)?);
            }
            Ok(())
        })
        .expect("timed work");
    if gpu().has(wgpu::Features::TIMESTAMP_QUERY) {
        let s = seconds.expect("timestamps on an adapter that has them");
        assert!(s > 0.0 && s < 60.0, "{s} s");
    } else {
        assert!(seconds.is_none());
    }
    let want = reference::matmul(&MatmulShape::dense(1, m, n, k, false, false), &a, &b, None);
    let got = out.expect("ran").to_vec().unwrap();
    assert_close(&got, &want, 1e-5, 1e-5, "matmul recorded under gpu_seconds");
}

#[test]
fn one_column_products_run_on_matmul_n1_and_match_the_reference() {
    // n = 1 with A's rows along k and K a multiple of 4 (D_occ's logits): `matmul_n1`, 4
    // rows per invocation. m not a multiple of 4, batches with a shared B, both bias axes;
    // then shapes it must leave to the other kernels (A stored K x M, K not a multiple of 4).
    // A device of its own (see gemm_on).
    let own = Gpu::new().unwrap();
    let mut seed = 1300;
    for (batch, m, k, trans_a, trans_b, b_broadcast, bias_axis, expected) in [
        (
            1,
            4099,
            128,
            false,
            true,
            false,
            Some(BiasAxis::Columns),
            true,
        ),
        (3, 37, 20, false, false, true, Some(BiasAxis::Rows), true),
        (2, 6, 4, false, true, false, None, true),
        (1, 64, 128, true, true, false, None, false),
        (1, 50, 30, false, true, false, None, false),
    ] {
        seed += 3;
        let n = 1;
        let mut shape = MatmulShape::dense(batch, m, n, k, trans_a, trans_b);
        if b_broadcast {
            shape.b_batch_stride = 0;
        }
        let a = random_vec(seed, batch * m * k, -1.0, 1.0);
        let b = random_vec(seed + 1, if b_broadcast { k } else { batch * k }, -1.0, 1.0);
        let bias = random_vec(
            seed + 2,
            if bias_axis == Some(BiasAxis::Rows) {
                m
            } else {
                1
            },
            -1.0,
            1.0,
        );
        let g = Gemm {
            batch,
            m,
            n,
            k,
            trans_a,
            trans_b,
            a_broadcast: false,
            b_broadcast,
            variant: MatmulVariant::Register,
        };
        let (c, entries) = gemm_on(&own, &g, &a, &b, bias_axis.map(|axis| (&bias[..], axis)));
        assert_eq!(
            entries.contains(&"matmul_n1"),
            expected,
            "{g:?}: matmul_n1 chosen (ran {entries:?})"
        );
        let mut want = reference::matmul(&shape, &a, &b, None);
        if let Some(axis) = bias_axis {
            for (i, v) in want.iter_mut().enumerate() {
                *v += if axis == BiasAxis::Rows {
                    bias[i % m]
                } else {
                    bias[0]
                };
            }
        }
        assert_close(&c, &want, 1e-4, 1e-4, &format!("{g:?}"));
    }
    // and the gradients of a one-output Linear, whose forward runs there
    let x = random_vec(1310, 5 * 8, -1.0, 1.0);
    let w = random_vec(1311, 8, -1.0, 1.0);
    let bias = random_vec(1312, 1, -1.0, 1.0);
    grad_check(
        &[(&[5, 8], &x), (&[1, 8], &w), (&[1], &bias)],
        GradCheck::default(),
        "linear 8 -> 1",
        |t| matmul::linear_with(&t[0], &t[1], Some(&t[2]), MatmulVariant::Register),
    );
}

#[test]
fn linear_leaky_relu_runs_in_the_epilogue_and_matches_the_two_ops() {
    // 4100 rows into 64 features with B (the weight) transposed: on subgroup devices the
    // product runs on `matmul_subgroup_rows16_b4` with the leaky ReLU in its epilogue and no
    // elementwise pass; small products and other devices apply it after the product. Either
    // way the output and every gradient equal linear + leaky_relu as two ops.
    // A device of its own (see gemm_on).
    let own = Gpu::new().unwrap();
    let slope = 0.2;
    for (rows, inf, outf, fused) in [(4100, 20, 64, true), (19, 13, 10, false)] {
        let x = random_vec(1400 + rows as u64, rows * inf, -1.0, 1.0);
        let w = random_vec(1401, outf * inf, -1.0, 1.0);
        let b = random_vec(1402, outf, -0.5, 0.5);
        let leaf = |shape: &[usize], v: &[f32]| {
            Tensor::from_slice(&own, shape, v)
                .unwrap()
                .requires_grad_leaf()
        };
        let (tx, tw, tb) = (
            leaf(&[rows, inf], &x),
            leaf(&[outf, inf], &w),
            leaf(&[outf], &b),
        );
        let (y, profile) = own
            .profile(|| {
                matmul::linear_leaky_relu_with(&tx, &tw, Some(&tb), slope, MatmulVariant::Register)
            })
            .unwrap();
        let entries: Vec<&str> = profile.kernels.iter().map(|k| k.entry).collect();
        let elementwise = entries.iter().any(|e| e.starts_with("unary"));
        if own.subgroup_lanes() == Some(8) {
            assert_eq!(
                (entries.contains(&"matmul_subgroup_rows16_b4"), elementwise),
                (fused, !fused),
                "{rows} rows: the epilogue used (ran {entries:?})"
            );
        }
        // against the reference, and bit for bit against the two ops
        let mut want = reference::matmul(
            &MatmulShape::dense(1, rows, outf, inf, false, true),
            &x,
            &w,
            Some(&b),
        );
        for v in want.iter_mut() {
            *v = if *v > 0.0 { *v } else { slope * *v };
        }
        let got = y.to_vec().unwrap();
        assert_close(
            &got,
            &want,
            1e-4,
            1e-4,
            &format!("linear_leaky_relu {rows} rows"),
        );
        let two = matmul::linear_with(&tx, &tw, Some(&tb), MatmulVariant::Register)
            .and_then(|z| z.leaky_relu(slope))
            .unwrap();
        assert_eq!(got, two.to_vec().unwrap(), "{rows} rows: fused vs two ops");
        let r = Tensor::from_slice(
            &own,
            &[rows, outf],
            &random_vec(1403, rows * outf, -1.0, 1.0),
        )
        .unwrap();
        let grads_of = |t: &Tensor| {
            let loss = qemesh::ops::sum_all(&qemesh::ops::mul(t, &r).unwrap()).unwrap();
            let g = loss.backward().unwrap();
            [&tx, &tw, &tb].map(|p| g.get(p).unwrap().to_vec().unwrap())
        };
        let (fused_grads, two_grads) = (grads_of(&y), grads_of(&two));
        for (i, (a, b)) in fused_grads.iter().zip(&two_grads).enumerate() {
            assert_eq!(a, b, "{rows} rows: gradient {i}, fused vs two ops");
        }
    }
    // finite differences on a small one (there the activation runs after the product; on
    // 4100 rows a step of eps moves enough pre-activations across the kink that differences
    // do not converge, which is why the fused one is checked against the two ops above)
    let (xs, ws) = (
        random_vec(1410, 5 * 4, -1.0, 1.0),
        random_vec(1411, 3 * 4, -1.0, 1.0),
    );
    let bs = random_vec(1412, 3, -1.0, 1.0);
    grad_check(
        &[(&[5, 4], &xs), (&[3, 4], &ws), (&[3], &bs)],
        GradCheck::default(),
        "linear_leaky_relu 4 -> 3",
        |t| matmul::linear_leaky_relu_with(&t[0], &t[1], Some(&t[2]), 0.1, MatmulVariant::Register),
    );
}
