//! conv3d through the engine: every (kernel, stride, padding) the kernels take against the
//! CPU reference on odd sizes (forward and the three gradients via autograd), multi-block
//! shapes with z tails, both paths of the 1x1x1 conv, the few-pair weight gradient,
//! the weight repacks kept between passes until the weight changes, small dispatches in
//! smaller workgroups, finite-difference gradient checks,
//! and the errors for unsupported input. Both variants run everywhere: the register
//! kernels lavapipe picks and the workgroup-tiled implicit GEMMs real GPUs pick; the
//! register kernels' subgroup twins are checked against the plain ones bit for bit.
use qemesh::gpu::Gpu;
use qemesh::ops::conv3d::{self, Conv3dShape, Conv3dVariant};
use qemesh::ops::matmul::MatmulVariant;
use qemesh::ops::{self, reference};
use qemesh::tensor::Tensor;
use qemesh::testing::{assert_close, gpu, grad_check, random_vec, GradCheck};

const RTOL: f32 = 1e-4;
const ATOL: f32 = 1e-4;

fn upload(shape: &[usize], data: &[f32]) -> Tensor {
    Tensor::from_slice(gpu(), shape, data).expect("upload")
}

fn x_shape(s: &Conv3dShape) -> Vec<usize> {
    vec![s.batch, s.c_in, s.in_dims[0], s.in_dims[1], s.in_dims[2]]
}

fn out_dims_shape(s: &Conv3dShape) -> Vec<usize> {
    let o = s.out_dims();
    vec![s.batch, s.c_out, o[0], o[1], o[2]]
}

fn w_shape(s: &Conv3dShape) -> Vec<usize> {
    vec![s.c_out, s.c_in, s.kernel, s.kernel, s.kernel]
}

/// Whether the profiled work ran `entry`.
fn ran(p: &qemesh::gpu::Profile, entry: &str) -> bool {
    p.kernels.iter().any(|k| k.entry == entry)
}

const VARIANTS: [Conv3dVariant; 2] = [Conv3dVariant::Register, Conv3dVariant::Tiled];

/// Forward with bias, then backward of <y, gy>: every output and gradient vs the
/// reference, on each variant.
fn check_op(s: Conv3dShape, seed: u64) {
    for variant in VARIANTS {
        check_op_on(s, seed, variant);
    }
}

fn check_op_on(s: Conv3dShape, seed: u64, variant: Conv3dVariant) {
    let what = format!("{s:?} {variant:?}");
    let x = random_vec(seed, s.input_len(), -1.0, 1.0);
    let w = random_vec(seed + 1, s.weight_len(), -1.0, 1.0);
    let b = random_vec(seed + 2, s.c_out, -1.0, 1.0);
    let gy = random_vec(seed + 3, s.output_len(), -1.0, 1.0);
    let xt = upload(&x_shape(&s), &x).requires_grad_leaf();
    let wt = upload(&w_shape(&s), &w).requires_grad_leaf();
    let bt = upload(&[s.c_out], &b).requires_grad_leaf();
    let y = conv3d::conv3d_with(&xt, &wt, Some(&bt), s.stride, s.pad, variant).expect("conv3d");
    let o = s.out_dims();
    assert_eq!(y.shape(), [s.batch, s.c_out, o[0], o[1], o[2]], "{what}");
    let want = reference::conv3d_forward(&s, &x, &w, Some(&b));
    assert_close(
        &y.to_vec().unwrap(),
        &want,
        RTOL,
        ATOL,
        &format!("forward {what}"),
    );
    let gyt = upload(y.shape(), &gy);
    let loss = ops::sum_all(&ops::mul(&y, &gyt).unwrap()).unwrap();
    let grads = loss.backward().expect("backward");
    let gx = grads.get(&xt).expect("x grad").to_vec().unwrap();
    let gw = grads.get(&wt).expect("w grad").to_vec().unwrap();
    let gb = grads.get(&bt).expect("bias grad").to_vec().unwrap();
    let (want_gw, want_gb) = reference::conv3d_backward_weight(&s, &x, &gy);
    let want_gx = reference::conv3d_backward_input(&s, &gy, &w);
    assert_close(&gx, &want_gx, RTOL, ATOL, &format!("input grad {what}"));
    assert_close(&gw, &want_gw, RTOL, 1e-3, &format!("weight grad {what}"));
    assert_close(&gb, &want_gb, RTOL, 1e-3, &format!("bias grad {what}"));
}

#[test]
fn every_configuration_matches_the_reference() {
    let mut n = 0;
    for kernel in 1..=4 {
        for stride in 1..=2 {
            for pad in 0..=1 {
                let in_dims = if (kernel + stride + pad) % 2 == 0 {
                    [7, 7, 7]
                } else {
                    [9, 6, 5]
                };
                let s = Conv3dShape {
                    batch: 2,
                    c_in: 3,
                    c_out: 5,
                    in_dims,
                    kernel,
                    stride,
                    pad,
                };
                check_op(s, 100 + n);
                n += 1;
            }
        }
    }
    assert_eq!(n, 16);
}

#[test]
fn multi_block_shapes_with_z_tails_match_the_reference() {
    // More than one channel block each way, and z extents spanning several z blocks of
    // the kernels (8 or 16 z per invocation) with a partial last block.
    let shapes = [
        (1, 11, 17, [5, 4, 11], 3, 1, 1),
        (3, 9, 10, [6, 5, 21], 3, 2, 1),
        (1, 2, 19, [3, 3, 19], 2, 1, 0),
        (2, 4, 3, [4, 5, 18], 4, 2, 1),
        (2, 20, 18, [3, 2, 13], 1, 1, 0),
        // Odd channel counts and odd extents on the tiny config's layer kinds: a stride-2
        // Down (phases with a missing last position), the 1-channel k2 first conv, k3 pad 1.
        (3, 5, 13, [9, 7, 17], 3, 2, 1),
        (2, 1, 8, [9, 8, 11], 2, 1, 0),
        (1, 13, 3, [5, 9, 7], 3, 1, 1),
        // z extents of 4 and less (4 z per invocation): the U-Net's 4^3 level, and an
        // output z extent of 1.
        (2, 5, 9, [5, 4, 4], 3, 1, 1),
        (2, 4, 6, [3, 5, 3], 3, 1, 0),
        // More than one 64-row workgroup tile of the tiled variant: in the forward and
        // weight gradient (c_out 70), in the input gradient (c_in 70).
        (1, 3, 70, [4, 3, 5], 3, 1, 1),
        (1, 70, 2, [3, 4, 5], 3, 2, 1),
    ];
    for (i, (batch, c_in, c_out, in_dims, kernel, stride, pad)) in shapes.into_iter().enumerate() {
        let s = Conv3dShape {
            batch,
            c_in,
            c_out,
            in_dims,
            kernel,
            stride,
            pad,
        };
        check_op(s, 200 + i as u64);
    }
}

/// The 1x1x1 conv has two implementations (conv kernels, matmul kernel): both agree with
/// the reference whichever one `conv3d` routes to.
#[test]
fn pointwise_conv_on_both_kernels_matches_the_reference() {
    let s = Conv3dShape {
        batch: 2,
        c_in: 13,
        c_out: 9,
        in_dims: [5, 3, 11],
        kernel: 1,
        stride: 1,
        pad: 0,
    };
    let x = random_vec(1, s.input_len(), -1.0, 1.0);
    let w = random_vec(2, s.weight_len(), -1.0, 1.0);
    let b = random_vec(3, s.c_out, -1.0, 1.0);
    let gy = random_vec(4, s.output_len(), -1.0, 1.0);
    let (xt, wt, bt) = (
        upload(&x_shape(&s), &x),
        upload(&w_shape(&s), &w),
        upload(&[s.c_out], &b),
    );
    let gyt = upload(&[s.batch, s.c_out, 5, 3, 11], &gy);
    let want = reference::conv3d_forward(&s, &x, &w, Some(&b));
    let want_nobias = reference::conv3d_forward(&s, &x, &w, None);
    let conv = conv3d::forward_raw(&xt, &wt, Some(&bt), &s).unwrap();
    assert_close(&conv.to_vec().unwrap(), &want, RTOL, ATOL, "conv kernel");
    let conv = conv3d::forward_raw(&xt, &wt, None, &s).unwrap();
    assert_close(
        &conv.to_vec().unwrap(),
        &want_nobias,
        RTOL,
        ATOL,
        "conv kernel, no bias",
    );
    for variant in [MatmulVariant::Register, MatmulVariant::Tiled] {
        let mm = conv3d::pointwise_forward_raw(&xt, &wt, Some(&bt), &s, variant).unwrap();
        assert_close(
            &mm.to_vec().unwrap(),
            &want,
            RTOL,
            ATOL,
            &format!("{variant:?}"),
        );
    }
    let gx = conv3d::backward_input_raw(&gyt, &wt, &s).unwrap();
    let want_gx = reference::conv3d_backward_input(&s, &gy, &w);
    assert_close(
        &gx.to_vec().unwrap(),
        &want_gx,
        RTOL,
        ATOL,
        "conv kernel input grad",
    );
    let gw = conv3d::backward_weight_raw(&xt, &gyt, &s).unwrap();
    let (want_gw, want_gb) = reference::conv3d_backward_weight(&s, &x, &gy);
    assert_close(
        &gw.to_vec().unwrap(),
        &want_gw,
        RTOL,
        1e-3,
        "conv kernel weight grad",
    );
    let gb = conv3d::backward_bias_raw(&gyt, &s).unwrap();
    assert_close(&gb.to_vec().unwrap(), &want_gb, RTOL, 1e-3, "bias grad");
}

#[test]
fn weight_gradient_splits_are_summed_on_vec4s_where_the_weights_allow() {
    // `conv3d_backward_weight_reduce_vec4` where c_out * c_in * K^3 is a multiple of 4,
    // the scalar reduce elsewhere; both against the reference.
    let own = Gpu::new().unwrap();
    for (i, (c_in, c_out, vec4)) in [(1, 4, true), (3, 8, true), (1, 5, false), (3, 3, false)]
        .into_iter()
        .enumerate()
    {
        let s = Conv3dShape {
            batch: 2,
            c_in,
            c_out,
            in_dims: [6, 5, 7],
            kernel: 3,
            stride: 1,
            pad: 1,
        };
        let x = random_vec(980 + i as u64, s.input_len(), -1.0, 1.0);
        let gy = random_vec(990 + i as u64, s.output_len(), -1.0, 1.0);
        let o = s.out_dims();
        let xt = Tensor::from_slice(&own, &x_shape(&s), &x).unwrap();
        let gyt = Tensor::from_slice(&own, &[s.batch, s.c_out, o[0], o[1], o[2]], &gy).unwrap();
        let (gw, p) = own
            .profile(|| conv3d::backward_weight_raw(&xt, &gyt, &s))
            .unwrap();
        let chosen = ran(&p, "conv3d_backward_weight_reduce_vec4");
        assert_eq!(chosen, vec4, "{s:?}: the vec4 reduce chosen");
        let (want, _) = reference::conv3d_backward_weight(&s, &x, &gy);
        assert_close(&gw.to_vec().unwrap(), &want, RTOL, 1e-3, &format!("{s:?}"));
    }
}

#[test]
fn bias_gradient_reads_vec4s_where_the_voxels_allow() {
    // `conv3d_backward_bias_vec4` where each channel's out voxels are whole vec4s (more
    // of them than one workgroup's 64 lanes take, and fewer), the scalar entry elsewhere.
    let own = Gpu::new().unwrap();
    for (i, (batch, c_out, out_dims, vec4)) in [
        (3, 5, [9, 8, 20], true),
        (2, 3, [2, 2, 4], true),
        (2, 4, [5, 3, 11], false),
    ]
    .into_iter()
    .enumerate()
    {
        // a 1x1x1 conv, so that the out dims are the in dims
        let s = Conv3dShape {
            batch,
            c_in: 1,
            c_out,
            in_dims: out_dims,
            kernel: 1,
            stride: 1,
            pad: 0,
        };
        let x = vec![0.0; s.input_len()];
        let gy = random_vec(960 + i as u64, s.output_len(), -1.0, 1.0);
        let gyt = Tensor::from_slice(
            &own,
            &[batch, c_out, out_dims[0], out_dims[1], out_dims[2]],
            &gy,
        )
        .unwrap();
        let (gb, p) = own.profile(|| conv3d::backward_bias_raw(&gyt, &s)).unwrap();
        let chosen = ran(&p, "conv3d_backward_bias_vec4");
        assert_eq!(chosen, vec4, "{s:?}: conv3d_backward_bias_vec4 chosen");
        let (_, want) = reference::conv3d_backward_weight(&s, &x, &gy);
        assert_close(&gb.to_vec().unwrap(), &want, RTOL, 1e-3, &format!("{s:?}"));
    }
}

/// More than 65535 column tiles of 64 (4.3 M voxels): the tiled variant folds them over
/// the grid's x and z, forward and backward-input.
#[test]
fn tiled_variant_folds_a_grid_wider_than_the_dimension_limit() {
    use qemesh::ops::conv3d_tiled;
    let s = Conv3dShape {
        batch: 1,
        c_in: 1,
        c_out: 1,
        in_dims: [163, 163, 163],
        kernel: 2,
        stride: 1,
        pad: 0,
    };
    assert!(s.output_len() / 64 > 65535 && s.input_len() / 64 > 65535);
    let x = random_vec(61, s.input_len(), -1.0, 1.0);
    let w = random_vec(62, s.weight_len(), -1.0, 1.0);
    let gy = random_vec(63, s.output_len(), -1.0, 1.0);
    let (xt, wt) = (upload(&x_shape(&s), &x), upload(&w_shape(&s), &w));
    let o = s.out_dims();
    let gyt = upload(&[1, 1, o[0], o[1], o[2]], &gy);
    let y = conv3d_tiled::forward_raw(&xt, &wt, None, &s).unwrap();
    let want = reference::conv3d_forward(&s, &x, &w, None);
    assert_close(&y.to_vec().unwrap(), &want, RTOL, ATOL, "folded forward");
    let gx = conv3d_tiled::backward_input_raw(&gyt, &wt, &s).unwrap();
    let want = reference::conv3d_backward_input(&s, &gy, &w);
    assert_close(
        &gx.to_vec().unwrap(),
        &want,
        RTOL,
        ATOL,
        "folded input grad",
    );
}

#[test]
fn few_pair_weight_gradient_runs_on_lanes_and_matches_the_reference() {
    // Convs with at most 8 (ci, tap) pairs take `conv3d_backward_weight_lanes` (gy read
    // channels-first, 8 lanes per chunk of output rows, lane l at oz = l, l + 8, ...), or
    // its `_x4` twin (4 z per lane and step) where the out z extent is a multiple of 4 and
    // at least 32. Chunks of output rows that cross a batch entry; out z extents under and not a multiple of 8 (idle and tail lanes),
    // stride 2 and pad 1 (taps outside the input), two channel blocks with a partial last
    // one, k1 with 6 and 8 channels, the tiny config's first conv itself, and on the twin
    // 9 quads (a lane with two), stride 2, pad 1 and k1; then 16 pairs, which must stay on
    // the sliding-window kernels.
    let own = Gpu::new().unwrap();
    let (lanes, x4, none) = (
        Some("conv3d_backward_weight_lanes"),
        Some("conv3d_backward_weight_lanes_x4"),
        None,
    );
    for (i, (batch, c_in, c_out, in_dims, kernel, stride, pad, entry)) in [
        (2, 1, 8, [9, 8, 11], 2, 1, 0, lanes),
        (1, 1, 10, [7, 6, 9], 2, 2, 1, lanes),
        (3, 1, 3, [5, 5, 5], 2, 1, 1, lanes),
        (1, 8, 5, [4, 5, 6], 1, 1, 0, lanes),
        (1, 6, 4, [5, 4, 7], 1, 2, 0, lanes),
        (1, 1, 8, [3, 3, 29], 2, 1, 0, lanes),
        (8, 1, 8, [33, 33, 33], 2, 1, 0, x4),
        (3, 1, 10, [4, 6, 35], 2, 1, 1, x4),
        (1, 1, 6, [5, 4, 63], 2, 2, 1, x4),
        (1, 8, 5, [3, 2, 40], 1, 1, 0, x4),
        (2, 6, 4, [3, 3, 64], 1, 2, 0, x4),
        (1, 2, 4, [4, 4, 5], 2, 1, 0, none),
    ]
    .into_iter()
    .enumerate()
    {
        let s = Conv3dShape {
            batch,
            c_in,
            c_out,
            in_dims,
            kernel,
            stride,
            pad,
        };
        let seed = 900 + 10 * i as u64;
        let x = random_vec(seed, s.input_len(), -1.0, 1.0);
        let gy = random_vec(seed + 1, s.output_len(), -1.0, 1.0);
        let o = s.out_dims();
        // A device of its own: a profile records every dispatch on its device, those of
        // tests running beside this one included.
        let put = |shape: &[usize], d: &[f32]| Tensor::from_slice(&own, shape, d).unwrap();
        let xt = put(&x_shape(&s), &x);
        let gyt = put(&[s.batch, s.c_out, o[0], o[1], o[2]], &gy);
        let (gw, p) = own
            .profile(|| conv3d::backward_weight_raw(&xt, &gyt, &s))
            .unwrap();
        let ran = p
            .kernels
            .iter()
            .map(|k| k.entry)
            .find(|e| e.starts_with("conv3d_backward_weight_lanes"));
        assert_eq!(ran, entry, "{s:?}: the few-pair entry chosen");
        let (want, _) = reference::conv3d_backward_weight(&s, &x, &gy);
        // Sums over up to 262144 products of [-1, 1] values.
        assert_close(&gw.to_vec().unwrap(), &want, RTOL, 1e-2, &format!("{s:?}"));
    }
}

#[test]
fn weight_repacks_are_kept_until_the_weight_changes() {
    // The forward and input-gradient repacks are kept on the weight's buffer: a second
    // pass on the same weight runs no repack, a write to the weight (a kernel binding it
    // read-write, as AdamW does, or an upload, as checkpoint loading does) drops them, and
    // every result matches the reference for the weight it had at the time. A stride-1
    // conv's input gradient (the forward kernel on the flipped weight) and a stride-2 one
    // (the gather kernel) keep their repacks apart from the forward's.
    let own = Gpu::new().unwrap();
    for (i, (stride, pad)) in [(1, 1), (2, 1)].into_iter().enumerate() {
        let s = Conv3dShape {
            batch: 1,
            c_in: 3,
            c_out: 10,
            in_dims: [5, 4, 8],
            kernel: 3,
            stride,
            pad,
        };
        let seed = 1500 + 10 * i as u64;
        let x = random_vec(seed, s.input_len(), -1.0, 1.0);
        let gy = random_vec(seed + 3, s.output_len(), -1.0, 1.0);
        let put = |shape: &[usize], d: &[f32]| Tensor::from_slice(&own, shape, d).unwrap();
        let (xt, gyt) = (put(&x_shape(&s), &x), put(&out_dims_shape(&s), &gy));
        let mut w = random_vec(seed + 1, s.weight_len(), -1.0, 1.0);
        let wt = put(&w_shape(&s), &w);
        // (forward, input gradient, repack dispatches) on the weight as it is now
        let run = || {
            let ((y, gx), p) = own
                .profile(|| {
                    let y = conv3d::forward_raw(&xt, &wt, None, &s)?;
                    let gx = conv3d::backward_input_raw(&gyt, &wt, &s)?;
                    Ok((y.to_vec()?, gx.to_vec()?))
                })
                .unwrap();
            let repacks: u64 = p
                .kernels
                .iter()
                .filter(|k| k.entry.starts_with("conv3d_repack_weight"))
                .map(|k| k.dispatches)
                .sum();
            (y, gx, repacks)
        };
        let check = |w: &[f32], y: &[f32], gx: &[f32], what: &str| {
            let want_y = reference::conv3d_forward(&s, &x, w, None);
            let want_gx = reference::conv3d_backward_input(&s, &gy, w);
            assert_close(y, &want_y, RTOL, ATOL, &format!("forward {what} {s:?}"));
            assert_close(
                gx,
                &want_gx,
                RTOL,
                ATOL,
                &format!("input grad {what} {s:?}"),
            );
        };
        let (y0, gx0, r0) = run();
        assert_eq!(r0, 2, "{s:?}: the first passes repack the weight twice");
        check(&w, &y0, &gx0, "first");
        let (y1, gx1, r1) = run();
        assert_eq!(r1, 0, "{s:?}: the second passes reuse both repacks");
        assert_eq!((&y0, &gx0), (&y1, &gx1), "{s:?}: reused repacks, same bits");
        // A kernel that writes the weight in place (as AdamW does): copy another weight in.
        let w2 = random_vec(seed + 7, s.weight_len(), -1.0, 1.0);
        ops::optim::copy_into(&wt, &put(&w_shape(&s), &w2)).unwrap();
        let before = wt.storage().writes();
        let (y2, gx2, r2) = run();
        assert_eq!(r2, 2, "{s:?}: a kernel wrote the weight: repacked");
        assert_eq!(
            wt.storage().writes(),
            before,
            "{s:?}: reading the weight is no write"
        );
        check(&w2, &y2, &gx2, "after an in-place kernel");
        // An upload into the weight (as checkpoint loading does).
        w.iter_mut().for_each(|v| *v = -*v);
        own.write(wt.storage(), bytemuck::cast_slice(&w)).unwrap();
        let (y3, gx3, r3) = run();
        assert_eq!(r3, 2, "{s:?}: an upload changed the weight: repacked");
        check(&w, &y3, &gx3, "after an upload");
    }
}

#[test]
fn small_dispatches_run_in_smaller_workgroups_with_the_same_result() {
    // At batch 1 the U-Net's 4^3 convs are 64 forward invocations; on a CPU adapter with
    // more threads than that makes 64-wide workgroups, they run in smaller ones (down to
    // the subgroup size). The result does not depend on the workgroup size: the same bits
    // as the batch-2 conv's first half, where the dispatch is large enough for 64.
    let own = Gpu::new().unwrap();
    let one = Conv3dShape {
        batch: 1,
        c_in: 64,
        c_out: 64,
        in_dims: [4, 4, 4],
        kernel: 3,
        stride: 1,
        pad: 1,
    };
    let threads = std::thread::available_parallelism().map_or(1, |t| t.get());
    let cpu = own.info().device_type == wgpu::DeviceType::Cpu;
    let min = own.subgroup_lanes().map_or(8, |l| l as usize);
    let wg = own.workgroup_size_for(64, 64);
    if cpu {
        // the largest power of two that gives every thread a workgroup, or the subgroup size
        assert!(
            wg.is_power_of_two() && (min.min(64)..=64).contains(&wg),
            "{wg}"
        );
        assert!(
            wg == min || 64usize.div_ceil(wg) >= threads,
            "{wg} for {threads} threads"
        );
        assert!(
            wg == 64 || 64usize.div_ceil(2 * wg) < threads,
            "{wg} for {threads} threads"
        );
    } else {
        assert_eq!(wg, 64, "GPUs keep the kernel's workgroup size");
    }
    assert_eq!(
        own.workgroup_size_for(64 * 64 * threads, 64),
        64,
        "a large dispatch keeps 64"
    );
    let x = random_vec(1600, 2 * one.input_len(), -1.0, 1.0);
    let w = random_vec(1601, one.weight_len(), -1.0, 1.0);
    let b = random_vec(1602, one.c_out, -1.0, 1.0);
    let put = |shape: &[usize], d: &[f32]| Tensor::from_slice(&own, shape, d).unwrap();
    let (wt, bt) = (put(&w_shape(&one), &w), put(&[64], &b));
    let two = Conv3dShape { batch: 2, ..one };
    let y1 = conv3d::forward_raw(
        &put(&x_shape(&one), &x[..one.input_len()]),
        &wt,
        Some(&bt),
        &one,
    )
    .unwrap()
    .to_vec()
    .unwrap();
    let y2 = conv3d::forward_raw(&put(&x_shape(&two), &x), &wt, Some(&bt), &two)
        .unwrap()
        .to_vec()
        .unwrap();
    assert_eq!(y1, y2[..y1.len()], "batch 1 in small workgroups vs batch 2");
    let want = reference::conv3d_forward(&one, &x[..one.input_len()], &w, Some(&b));
    assert_close(&y1, &want, RTOL, ATOL, "batch 1 forward");
}

#[test]
fn conv3d_gradients_match_finite_differences() {
    let opts = GradCheck::default();
    // The autograd wiring is the same for every kernel size (the kernels themselves are
    // checked against the reference for all of them above); two forwards per element
    // keep these tiny. (1, 1, 0) runs the matmul path when POINTWISE_VIA_MATMUL is on; the
    // 4^3 k3 case the subgroup twins of forward and backward-input on lavapipe; the
    // 1-channel k2 case the few-pair weight gradient.
    for (i, (kernel, stride, pad, xs)) in [
        (3, 2, 1, [1, 2, 4, 3, 3]),
        (2, 1, 0, [1, 2, 4, 3, 3]),
        (1, 1, 0, [1, 2, 4, 3, 3]),
        (3, 1, 1, [1, 2, 4, 4, 4]),
        (2, 1, 1, [2, 1, 3, 4, 3]),
    ]
    .into_iter()
    .enumerate()
    {
        let ws = [2, xs[1], kernel, kernel, kernel];
        let x = random_vec(10 + i as u64, xs.iter().product(), -1.0, 1.0);
        let w = random_vec(20 + i as u64, ws.iter().product(), -1.0, 1.0);
        let b = random_vec(30 + i as u64, 2, -1.0, 1.0);
        for variant in VARIANTS {
            grad_check(
                &[(&xs, &x), (&ws, &w), (&[2], &b)],
                opts,
                &format!("conv3d k{kernel} s{stride} p{pad} {variant:?}"),
                |t| conv3d::conv3d_with(&t[0], &t[1], Some(&t[2]), stride, pad, variant),
            );
        }
    }
}

#[test]
fn conv3d_without_bias_and_with_frozen_inputs() {
    let s = Conv3dShape {
        batch: 1,
        c_in: 3,
        c_out: 4,
        in_dims: [4, 5, 6],
        kernel: 3,
        stride: 1,
        pad: 1,
    };
    let x = random_vec(5, s.input_len(), -1.0, 1.0);
    let w = random_vec(6, s.weight_len(), -1.0, 1.0);
    let xt = upload(&x_shape(&s), &x);
    let wt = upload(&w_shape(&s), &w).requires_grad_leaf();
    let y = ops::conv3d(&xt, &wt, None, 1, 1).unwrap();
    let want = reference::conv3d_forward(&s, &x, &w, None);
    assert_close(&y.to_vec().unwrap(), &want, RTOL, ATOL, "no bias");
    // Only the weight requires grad: the graph returns just its gradient.
    let grads = ops::sum_all(&y).unwrap().backward().unwrap();
    assert_eq!(grads.len(), 1);
    let ones = vec![1.0; s.output_len()];
    let (want_gw, _) = reference::conv3d_backward_weight(&s, &x, &ones);
    assert_close(
        &grads.get(&wt).unwrap().to_vec().unwrap(),
        &want_gw,
        RTOL,
        1e-3,
        "gw",
    );
}

#[test]
fn unsupported_conv3d_input_is_a_clear_error() {
    let x = upload(&[1, 2, 8, 8, 8], &vec![0.0; 1024]);
    let err = |w: &[usize], bias: Option<&[usize]>, stride, pad| {
        let wt = Tensor::zeros(gpu(), w).unwrap();
        let bt = bias.map(|b| Tensor::zeros(gpu(), b).unwrap());
        ops::conv3d(&x, &wt, bt.as_ref(), stride, pad)
            .expect_err("must be rejected")
            .to_string()
    };
    let msg = err(&[3, 2, 5, 5, 5], None, 1, 2);
    assert!(msg.contains("kernel 5"), "{msg}");
    let msg = err(&[3, 2, 3, 3, 3], None, 3, 1);
    assert!(msg.contains("stride 3"), "{msg}");
    let msg = err(&[3, 4, 3, 3, 3], None, 1, 1);
    assert!(msg.contains("does not fit"), "{msg}");
    let msg = err(&[3, 2, 3, 3, 2], None, 1, 1);
    assert!(msg.contains("does not fit"), "{msg}");
    let msg = err(&[3, 2, 3, 3, 3], Some(&[4]), 1, 1);
    assert!(msg.contains("bias"), "{msg}");
    let small = upload(&[1, 2, 2, 8, 8], &vec![0.0; 256]);
    let w = Tensor::zeros(gpu(), &[3, 2, 3, 3, 3]).unwrap();
    let msg = ops::conv3d(&small, &w, None, 1, 0)
        .expect_err("too small")
        .to_string();
    assert!(msg.contains("smaller than the kernel"), "{msg}");
    let flat = upload(&[2, 8, 8, 8], &vec![0.0; 1024]);
    assert!(ops::conv3d(&flat, &w, None, 1, 1).is_err());
}

/// Forward, backward-input and backward-weight on `gpu` (operands uploaded there), with
/// whether each ran on its `_subgroup` twin.
fn conv_on(
    gpu: &Gpu,
    s: &Conv3dShape,
    x: &[f32],
    w: &[f32],
    b: &[f32],
    gy: &[f32],
) -> [(Vec<f32>, bool); 3] {
    let put = |shape: &[usize], d: &[f32]| Tensor::from_slice(gpu, shape, d).unwrap();
    let (xt, wt, bt) = (put(&x_shape(s), x), put(&w_shape(s), w), put(&[s.c_out], b));
    let o = s.out_dims();
    let gyt = put(&[s.batch, s.c_out, o[0], o[1], o[2]], gy);
    let (y, p) = gpu
        .profile(|| conv3d::forward_raw(&xt, &wt, Some(&bt), s))
        .unwrap();
    // The forward twin with vec4 windows where the input's z extent is a multiple of 4.
    let fwd_twin = if s.in_dims[2].is_multiple_of(4) {
        "conv3d_forward_subgroup_x4"
    } else {
        "conv3d_forward_subgroup"
    };
    let fwd = (y.to_vec().unwrap(), ran(&p, fwd_twin));
    let (gx, p) = gpu
        .profile(|| conv3d::backward_input_raw(&gyt, &wt, s))
        .unwrap();
    // Stride 1 runs the input gradient on the forward kernel (flipped weight).
    let bwi = (
        gx.to_vec().unwrap(),
        [
            "conv3d_backward_input_subgroup",
            "conv3d_forward_subgroup",
            "conv3d_forward_subgroup_x4",
        ]
        .iter()
        .any(|e| ran(&p, e)),
    );
    let (gw, p) = gpu
        .profile(|| conv3d::backward_weight_raw(&xt, &gyt, s))
        .unwrap();
    let bww = (
        gw.to_vec().unwrap(),
        ran(&p, "conv3d_backward_weight_subgroup"),
    );
    [fwd, bwi, bww]
}

#[test]
fn subgroup_conv_kernels_match_the_plain_kernels_and_the_reference() {
    // The twins that share each lane-uniform load across a subgroup run where the
    // invocations per shared block are a multiple of the subgroup size: per (batch, channel
    // block) in forward / backward-input, per (split, channel block), i.e. c_in * kernel,
    // in backward-weight. On lavapipe (8 lanes): 4^3 (the 8 lanes of a forward subgroup
    // span 4 x positions, so the x taps outside the volume differ between lanes; in the
    // weight gradient kd taps outside it are computed as zeros), a 16-z block, stride 2
    // both ways, a 1-channel k2 conv whose input gradient is left to the plain kernel,
    // unaligned z rows (the forward twin's windows picked out of aligned vec4s) with stride
    // 2 or pad 1 and an odd input length (the vec4 view's last vec4 partly past it), an
    // z extent of 7 that the forward and input-gradient twins (vec4 stores along z) leave
    // to the plain kernels although whole subgroups would share their blocks,
    // an odd shape left to the plain kernels, and a k4 s2 shape only the weight gradient
    // shares.
    // A device of its own: a profile records every dispatch on its device, those of tests
    // running beside this one included.
    let on = &Gpu::new().unwrap();
    let off = Gpu::new().unwrap();
    off.set_subgroup_kernels(false);
    let eight = on.subgroup_lanes() == Some(8);
    for (i, (batch, c_in, c_out, in_dims, kernel, stride, pad, chosen)) in [
        (2, 8, 9, [4, 4, 4], 3, 1, 1, [true, true, true]),
        (1, 3, 10, [8, 6, 16], 3, 1, 1, [true, true, false]),
        (2, 8, 4, [8, 8, 8], 3, 2, 1, [true, true, true]),
        (1, 1, 8, [9, 6, 9], 2, 1, 0, [true, false, false]),
        (1, 3, 8, [15, 5, 7], 3, 2, 1, [true, false, false]),
        (1, 1, 8, [7, 7, 7], 2, 1, 1, [true, false, false]),
        (1, 2, 8, [8, 4, 7], 3, 1, 1, [false, false, false]),
        (1, 3, 5, [5, 3, 7], 3, 1, 1, [false, false, false]),
        (1, 2, 3, [5, 6, 7], 4, 2, 1, [false, false, true]),
    ]
    .into_iter()
    .enumerate()
    {
        let s = Conv3dShape {
            batch,
            c_in,
            c_out,
            in_dims,
            kernel,
            stride,
            pad,
        };
        let seed = 700 + 10 * i as u64;
        let x = random_vec(seed, s.input_len(), -1.0, 1.0);
        let w = random_vec(seed + 1, s.weight_len(), -1.0, 1.0);
        let b = random_vec(seed + 2, s.c_out, -1.0, 1.0);
        let gy = random_vec(seed + 3, s.output_len(), -1.0, 1.0);
        let with = conv_on(on, &s, &x, &w, &b, &gy);
        let without = conv_on(&off, &s, &x, &w, &b, &gy);
        let (want_gw, _) = reference::conv3d_backward_weight(&s, &x, &gy);
        let want = [
            reference::conv3d_forward(&s, &x, &w, Some(&b)),
            reference::conv3d_backward_input(&s, &gy, &w),
            want_gw,
        ];
        for (j, pass) in ["forward", "input grad", "weight grad"]
            .into_iter()
            .enumerate()
        {
            let ((got, ran), (plain, ran_plain)) = (&with[j], &without[j]);
            if eight {
                assert_eq!(*ran, chosen[j], "{s:?} {pass}: subgroup twin chosen");
            }
            assert!(!ran_plain, "{s:?} {pass}: subgroup kernels switched off");
            // The same FMAs in the same order: the same bits.
            assert_eq!(got, plain, "{s:?} {pass}: subgroup vs plain kernel");
            assert_close(got, &want[j], RTOL, 1e-3, &format!("{pass} {s:?}"));
        }
    }
}
