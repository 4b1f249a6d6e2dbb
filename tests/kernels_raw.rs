//! The conv3d / upsample / matmul WGSL kernels against the CPU references on odd sizes,
//! and exact adjoint (gradient) checks of the backward entry points, through the raw
//! wgpu harness. Every shader in shaders/ must also parse and validate with naga.

// The harness and references carry items only the bench uses.
#[allow(dead_code)]
#[path = "kernels_raw_harness/mod.rs"]
mod harness;
#[allow(dead_code)]
#[path = "../src/ops/reference.rs"]
mod reference;

use harness::Gpu;
use qemesh::geometry::rng::Rng;
use reference::{Conv3dShape, MatmulShape};

fn random(rng: &mut Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.range(-1.0, 1.0) as f32).collect()
}

/// Largest |a - b| relative to the largest |b| (at least 1).
fn assert_close(what: &str, got: &[f32], want: &[f32], tol: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(1f64, |m, v| m.max(v.abs() as f64));
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let err = (*g as f64 - *w as f64).abs() / scale;
        assert!(
            err <= tol,
            "{what}: element {i}: got {g}, want {w} (relative error {err:e})"
        );
    }
}

fn dot(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum()
}

fn check_conv(gpu: &Gpu, shape: Conv3dShape, rng: &mut Rng) {
    assert!(shape.problem().is_none() && harness::conv_window_problem(&shape).is_none());
    let x = random(rng, shape.input_len());
    let w = random(rng, shape.weight_len());
    let bias = random(rng, shape.c_out);
    let gy = random(rng, shape.output_len());
    let (xb, wb, bb, gyb) = (
        gpu.upload(&x),
        gpu.upload(&w),
        gpu.upload(&bias),
        gpu.upload(&gy),
    );
    let y_buf = gpu.zeros(shape.output_len());
    let gx_buf = gpu.zeros(shape.input_len());
    let gw_buf = gpu.zeros(shape.weight_len());
    let gb_buf = gpu.zeros(shape.c_out);
    let mut all = harness::conv3d_forward(gpu, &shape, &xb, &wb, &bb, &y_buf);
    all.extend(harness::conv3d_backward_input(
        gpu, &shape, &gyb, &wb, &gx_buf,
    ));
    all.extend(harness::conv3d_backward_weight(
        gpu, &shape, &xb, &gyb, &gw_buf, &gb_buf,
    ));
    gpu.run(&all);
    let y = gpu.download(&y_buf, shape.output_len());
    let gx = gpu.download(&gx_buf, shape.input_len());
    let gw = gpu.download(&gw_buf, shape.weight_len());
    let gb = gpu.download(&gb_buf, shape.c_out);

    let tag = format!("{shape:?}");
    assert_close(
        &format!("forward {tag}"),
        &y,
        &reference::conv3d_forward(&shape, &x, &w, Some(&bias)),
        1e-5,
    );
    assert_close(
        &format!("backward-input {tag}"),
        &gx,
        &reference::conv3d_backward_input(&shape, &gy, &w),
        1e-5,
    );
    let (gw_ref, gb_ref) = reference::conv3d_backward_weight(&shape, &x, &gy);
    assert_close(&format!("backward-weight {tag}"), &gw, &gw_ref, 1e-5);
    assert_close(&format!("backward-bias {tag}"), &gb, &gb_ref, 1e-5);

    // Adjoint identities of the linear map (x, w) -> conv(x, w) (without bias), evaluated
    // on the GPU results: <conv(x), gy> = <x, gx> = <w, gw>; <bias, gb> = <bias-only output, gy>.
    let y_nobias: Vec<f32> = reference::conv3d_forward(&shape, &x, &w, None);
    let lhs = dot(&y_nobias, &gy);
    let scale = lhs.abs().max(1.0);
    let out_vox: usize = shape.out_dims().iter().product();
    let y_gpu_nobias: Vec<f32> = y
        .iter()
        .enumerate()
        .map(|(n, v)| v - bias[(n / out_vox) % shape.c_out])
        .collect();
    let gpu_lhs = dot(&y_gpu_nobias, &gy);
    for (what, rhs) in [
        ("input", dot(&x, &gx)),
        ("weight", dot(&w, &gw)),
        ("forward", gpu_lhs),
    ] {
        assert!(
            (lhs - rhs).abs() <= 1e-4 * scale,
            "adjoint ({what}) {tag}: {lhs} vs {rhs}"
        );
    }
}

#[test]
fn conv3d_entry_points_match_reference_and_are_adjoint() {
    let gpu = Gpu::new();
    let mut rng = Rng::new(7);
    let mut n = 0;
    for kernel in 1..=4 {
        for stride in 1..=2 {
            for pad in 0..=1 {
                let in_dims = if (kernel + stride + pad) % 2 == 0 {
                    [7, 7, 7]
                } else {
                    [9, 6, 5]
                };
                let shape = Conv3dShape {
                    batch: 2,
                    c_in: 3,
                    c_out: 5,
                    in_dims,
                    kernel,
                    stride,
                    pad,
                };
                check_conv(&gpu, shape, &mut rng);
                n += 1;
            }
        }
    }
    // More than one channel block each way, and z extents spanning several z blocks of
    // the kernels (Z_TILE = 8) with a partial last block.
    let extra = [
        Conv3dShape {
            batch: 1,
            c_in: 11,
            c_out: 17,
            in_dims: [5, 4, 11],
            kernel: 3,
            stride: 1,
            pad: 1,
        },
        Conv3dShape {
            batch: 3,
            c_in: 9,
            c_out: 10,
            in_dims: [6, 5, 21],
            kernel: 3,
            stride: 2,
            pad: 1,
        },
        Conv3dShape {
            batch: 1,
            c_in: 2,
            c_out: 19,
            in_dims: [3, 3, 19],
            kernel: 2,
            stride: 1,
            pad: 0,
        },
        Conv3dShape {
            batch: 2,
            c_in: 4,
            c_out: 3,
            in_dims: [4, 5, 18],
            kernel: 4,
            stride: 2,
            pad: 1,
        },
    ];
    for shape in extra {
        check_conv(&gpu, shape, &mut rng);
    }
    assert_eq!(n, 16);
}

#[test]
fn unsupported_conv3d_configurations_are_named() {
    let shape = Conv3dShape {
        batch: 1,
        c_in: 1,
        c_out: 1,
        in_dims: [8; 3],
        kernel: 5,
        stride: 1,
        pad: 2,
    };
    let msg = harness::conv_window_problem(&shape).expect("kernel 5 is outside the supported set");
    assert!(msg.contains("kernel 5"), "{msg}");
    let tiny = Conv3dShape {
        in_dims: [2, 8, 8],
        kernel: 3,
        pad: 0,
        ..shape
    };
    assert!(tiny.problem().is_some());
}

#[test]
fn upsample2_matches_reference_and_is_adjoint() {
    let gpu = Gpu::new();
    let mut rng = Rng::new(11);
    let (planes, dims) = (6, [3, 5, 2]);
    let coarse = planes * 30;
    let x = random(&mut rng, coarse);
    let g = random(&mut rng, coarse * 8);
    let (xb, gb) = (gpu.upload(&x), gpu.upload(&g));
    let (yb, gxb) = (gpu.zeros(coarse * 8), gpu.zeros(coarse));
    let mut d = harness::upsample2(&gpu, planes, dims, false, &xb, &yb);
    d.extend(harness::upsample2(&gpu, planes, dims, true, &gb, &gxb));
    gpu.run(&d);
    let y = gpu.download(&yb, coarse * 8);
    let gx = gpu.download(&gxb, coarse);
    assert_close(
        "upsample forward",
        &y,
        &reference::upsample2_forward(&x, planes, dims),
        0.0,
    );
    assert_close(
        "upsample backward",
        &gx,
        &reference::upsample2_backward(&g, planes, dims),
        1e-6,
    );
    let (lhs, rhs) = (dot(&y, &g), dot(&x, &gx));
    assert!(
        (lhs - rhs).abs() <= 1e-4 * lhs.abs().max(1.0),
        "upsample adjoint: {lhs} vs {rhs}"
    );
}

#[test]
fn matmul_variants_match_reference() {
    let gpu = Gpu::new();
    let mut rng = Rng::new(13);
    for tiled in [false, true] {
        for trans_a in [false, true] {
            for trans_b in [false, true] {
                for with_bias in [false, true] {
                    let mut shape = MatmulShape::dense(2, 37, 29, 71, trans_a, trans_b);
                    if with_bias {
                        // The Linear case: one weight broadcast over the batch.
                        shape.b_batch_stride = 0;
                    }
                    let a = random(&mut rng, shape.batch * shape.m * shape.k);
                    let b = random(&mut rng, shape.batch * shape.k * shape.n);
                    let bias = random(&mut rng, shape.n);
                    let (ab, bb, biasb) = (gpu.upload(&a), gpu.upload(&b), gpu.upload(&bias));
                    let cb = gpu.zeros(shape.batch * shape.m * shape.n);
                    let bias_ref = with_bias.then_some(&bias[..]);
                    gpu.run(&harness::matmul(
                        &gpu,
                        &shape,
                        tiled,
                        &ab,
                        &bb,
                        with_bias.then_some(&biasb),
                        &cb,
                    ));
                    let c = gpu.download(&cb, shape.batch * shape.m * shape.n);
                    assert_close(
                        &format!("matmul tiled={tiled} {shape:?} bias={with_bias}"),
                        &c,
                        &reference::matmul(&shape, &a, &b, bias_ref),
                        1e-5,
                    );
                }
            }
        }
    }
}

#[test]
fn every_shader_parses_and_validates_with_naga() {
    for (name, src) in [
        ("conv3d", harness::CONV3D_WGSL),
        ("matmul", harness::MATMUL_WGSL),
        ("upsample", harness::UPSAMPLE_WGSL),
        ("fma_ceiling", harness::FMA_WGSL),
    ] {
        let module = naga::front::wgsl::parse_str(src)
            .unwrap_or_else(|e| panic!("{name}.wgsl: {}", e.emit_to_string(src)));
        naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::all(),
        )
        .validate(&module)
        .unwrap_or_else(|e| panic!("{name}.wgsl: {e:?}"));
    }
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    let mine = [
        "conv3d.wgsl",
        "matmul.wgsl",
        "upsample.wgsl",
        "fma_ceiling.wgsl",
    ];
    for entry in std::fs::read_dir(&dir).expect("shaders/") {
        let path = entry.expect("dir entry").path();
        let name = path
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or_default()
            .to_string();
        assert!(
            !name.ends_with(".wgsl")
                || mine.contains(&name.as_str())
                || naga::front::wgsl::parse_str(&std::fs::read_to_string(&path).expect("read"))
                    .is_ok(),
            "{name} does not parse"
        );
    }
}
