//! render: loss-curve charts from a training log, shaded mesh previews on the GPU, their
//! PNG files, and `qemesh render`'s errors.
use qemesh::render::{line_chart, plot_log_csv, ChartOptions, Series};
use std::path::{Path, PathBuf};

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("qemesh-render-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// Decode a PNG with the png crate: (width, height, RGBA8 pixels).
fn decode_png(path: &Path) -> (u32, u32, Vec<u8>) {
    let file = std::io::BufReader::new(std::fs::File::open(path).unwrap());
    let mut reader = png::Decoder::new(file).read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgba, "{}", path.display());
    assert_eq!(info.bit_depth, png::BitDepth::Eight);
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

/// Pixels within `tol` (per channel) of `rgb`.
fn count_near(rgba: &[u8], rgb: [u8; 3], tol: i32) -> usize {
    rgba.chunks_exact(4)
        .filter(|p| (0..3).all(|c| (p[c] as i32 - rgb[c] as i32).abs() <= tol))
        .count()
}

/// Pixels that are not the white background.
fn count_ink(rgba: &[u8]) -> usize {
    rgba.len() / 4 - count_near(rgba, [255, 255, 255], 0)
}

// the chart palette's first two colours (src/render/plot.rs)
const FIRST: [u8; 3] = [30, 100, 190];
const SECOND: [u8; 3] = [225, 110, 20];

fn write_log(name: &str, text: &str) -> PathBuf {
    let path = scratch(name);
    std::fs::write(&path, text).unwrap();
    path
}

/// A decaying loss with noise, a KL term that starts at exactly 0, an lr column (not a
/// loss), an empty cell, a NaN and an inf.
fn synthetic_log() -> String {
    let mut s = String::from("step,loss,kl_loss,lr\n");
    for i in 0..400 {
        let step = i * 25;
        let loss = 2.0 * (-(i as f64) / 80.0).exp() + 0.01 + 0.002 * ((i * 7919 % 13) as f64);
        let kl = if i < 5 { 0.0 } else { 1e-3 * (i as f64).sqrt() };
        let loss = match i {
            100 => String::new(),
            150 => "NaN".to_string(),
            200 => "inf".to_string(),
            _ => format!("{loss}"),
        };
        s += &format!("{step},{loss},{kl},3e-4\n");
    }
    s
}

#[test]
fn log_csv_chart_is_drawn_at_the_chart_size_with_log_y_and_zeros() {
    let csv = write_log("log.csv", &synthetic_log());
    for log_y in [false, true] {
        let png = scratch(&format!("loss_{log_y}.png"));
        plot_log_csv(&csv, &png, &[], log_y).unwrap();
        let (w, h, rgba) = decode_png(&png);
        assert_eq!((w, h), (800, 480));
        // both loss lines are drawn across the plot: hundreds of pixels of each colour
        let first = count_near(&rgba, FIRST, 40);
        let second = count_near(&rgba, SECOND, 40);
        assert!(
            first > 600,
            "log_y {log_y}: {first} pixels of the loss line"
        );
        assert!(
            second > 400,
            "log_y {log_y}: {second} pixels of the kl_loss line"
        );
        // axes, grid, labels and lines, but mostly background
        let ink = count_ink(&rgba);
        assert!(
            ink > 8000 && ink < (w * h / 2) as usize,
            "log_y {log_y}: {ink} non-background pixels"
        );
    }
    // the two axes differ: on the log axis the early zeros are gone and the curve shape
    // changes
    let (_, _, lin) = decode_png(&scratch("loss_false.png"));
    let (_, _, log) = decode_png(&scratch("loss_true.png"));
    assert_ne!(lin, log);
}

#[test]
fn log_csv_columns_can_be_picked_and_unknown_ones_are_named() {
    let csv = write_log("picked.csv", &synthetic_log());
    let png = scratch("picked.png");
    plot_log_csv(&csv, &png, &["lr"], false).unwrap();
    let (_, _, rgba) = decode_png(&png);
    // one series: only the first colour is there (the constant lr is a flat line)
    assert!(count_near(&rgba, FIRST, 30) > 500);
    assert!(count_near(&rgba, SECOND, 30) < 5);

    let e = plot_log_csv(&csv, &png, &["recon"], false)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("picked.csv") && e.contains("no column 'recon'") && e.contains("kl_loss"),
        "{e}"
    );
    let bad = write_log("bad.csv", "epoch,loss\n0,1\n");
    let e = plot_log_csv(&bad, &png, &[], false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("bad.csv") && e.contains("'step'"), "{e}");
    let e = plot_log_csv(&scratch("missing.csv"), &png, &[], false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing.csv"), "{e}");
}

#[test]
fn line_chart_handles_empty_and_non_finite_series() {
    // a folder of its own, for the check that no temporary file is left (tests run in
    // parallel and write their own temporaries elsewhere)
    let png = scratch("edge").join("edge.png");
    std::fs::create_dir_all(png.parent().unwrap()).unwrap();
    let opts = ChartOptions {
        width: 320,
        height: 200,
        log_y: true,
        ..ChartOptions::default()
    };
    // nothing drawable at all: an empty series, a NaN/inf/negative one (log axis)
    let series = [
        Series::new("empty", vec![]),
        Series::new(
            "bad",
            vec![(0.0, f64::NAN), (1.0, f64::INFINITY), (2.0, -1.0)],
        ),
    ];
    line_chart(&png, "nothing", "x", &series, &opts).unwrap();
    let (w, h, rgba) = decode_png(&png);
    assert_eq!((w, h), (320, 200));
    // only the legend swatch (18 x 2 pixels) has the first colour
    assert!(count_near(&rgba, FIRST, 30) <= 36 && count_ink(&rgba) > 500);

    // a single point and a constant series still draw
    let series = [
        Series::new("one", vec![(3.0, 0.5)]),
        Series::new("flat", vec![(0.0, 2.0), (10.0, 2.0)]),
    ];
    line_chart(&png, "degenerate", "x", &series, &opts).unwrap();
    let (_, _, rgba) = decode_png(&png);
    assert!(count_near(&rgba, FIRST, 40) > 10, "the lone point's dot");
    assert!(count_near(&rgba, SECOND, 40) > 200, "the flat line");

    // no series at all
    line_chart(&png, "none", "x", &[], &ChartOptions::default()).unwrap();
    let e = line_chart(
        &png,
        "tiny",
        "x",
        &[],
        &ChartOptions {
            width: 10,
            ..ChartOptions::default()
        },
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("chart size 10x480"), "{e}");
    // written atomically: no temporary sibling left behind
    let dir = png.parent().unwrap();
    let leftovers: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

// ---- mesh previews (GPU) ----

use glam::DVec3;
use qemesh::data::synth::{generate, Category};
use qemesh::geometry::primitives::cuboid;
use qemesh::geometry::Mesh;
use qemesh::render::{contact_sheet, fit_view, render_views, Image};
use qemesh::testing::gpu;

/// Mesh pixels: the surface is a saturated blue, the background and the ground shadow are
/// near grey, so colourfulness (max - min channel) tells them apart.
fn is_mesh_pixel(p: [u8; 4]) -> bool {
    let (hi, lo) = (p[0].max(p[1]).max(p[2]), p[0].min(p[1]).min(p[2]));
    hi - lo > 20
}

fn luminance(p: [u8; 4]) -> f64 {
    0.2126 * p[0] as f64 + 0.7152 * p[1] as f64 + 0.0722 * p[2] as f64
}

/// The tile at grid position (col, row), each `size` pixels square.
fn tile(img: &Image, col: u32, row: u32, size: u32) -> Vec<[u8; 4]> {
    let mut out = Vec::new();
    for y in row * size..(row + 1) * size {
        for x in col * size..(col + 1) * size {
            out.push(img.pixel(x, y));
        }
    }
    out
}

fn covered_fraction(pixels: &[[u8; 4]]) -> f64 {
    pixels.iter().filter(|&&p| is_mesh_pixel(p)).count() as f64 / pixels.len() as f64
}

#[test]
fn rendered_cube_fills_the_frame_and_its_lit_face_is_brighter() {
    // off the origin: the camera must find it
    let center = DVec3::new(3.0, -1.0, 2.0);
    let cube = cuboid(center, DVec3::splat(0.5));
    let size = 128;
    let img = render_views(gpu(), &cube, size, 1).unwrap();
    assert_eq!((img.width(), img.height()), (size, size));
    let pixels = tile(&img, 0, 0, size);
    let covered = covered_fraction(&pixels);
    assert!((0.15..0.7).contains(&covered), "covered fraction {covered}");
    // the camera is fitted: the silhouette spans most of the frame one way or the other
    let (mut x0, mut x1, mut y0, mut y1) = (size, 0, size, 0);
    for y in 0..size {
        for x in 0..size {
            if is_mesh_pixel(img.pixel(x, y)) {
                (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
            }
        }
    }
    let span = (x1 - x0).max(y1 - y0) as f64 / size as f64;
    assert!(
        span > 0.8 && x0 > 0 && y0 > 0 && x1 < size - 1 && y1 < size - 1,
        "{span}"
    );

    // the visible faces, by how squarely they face the key light
    let view = fit_view(&cube, 0, 1).unwrap();
    let mut faces = Vec::new();
    for n in [
        DVec3::X,
        DVec3::Y,
        DVec3::Z,
        -DVec3::X,
        -DVec3::Y,
        -DVec3::Z,
    ] {
        let face_center = center + 0.5 * n;
        if n.dot(view.eye - face_center) <= 0.0 {
            continue;
        }
        let (px, py) = view.project(face_center, size).unwrap();
        let mut sum = 0.0;
        for dy in -2..=2 {
            for dx in -2..=2 {
                let p = img.pixel((px as i32 + dx) as u32, (py as i32 + dy) as u32);
                assert!(
                    is_mesh_pixel(p),
                    "face {n} centre at ({px}, {py}) is not mesh"
                );
                sum += luminance(p);
            }
        }
        faces.push((n.dot(view.key_light), sum / 25.0, n));
    }
    assert_eq!(
        faces.len(),
        3,
        "a cube seen from above at an angle shows three faces"
    );
    faces.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (dim, lit) = (faces[0], faces[2]);
    assert!(lit.0 - dim.0 > 0.2, "{faces:?}");
    assert!(
        lit.1 > dim.1 + 15.0,
        "face {} (n.key {:.2}) has luminance {:.1}, face {} (n.key {:.2}) {:.1}",
        lit.2,
        lit.0,
        lit.1,
        dim.2,
        dim.0,
        dim.1
    );
    // the ground shadow: grey pixels clearly darker than the background corner
    let background = luminance(img.pixel(0, 0));
    let shadow = pixels
        .iter()
        .filter(|&&p| !is_mesh_pixel(p) && luminance(p) < background - 25.0)
        .count();
    assert!(shadow > 100, "{shadow} shadow pixels");
}

#[test]
fn views_around_a_chair_differ_and_show_it() {
    let chair = generate(Category::Chair, 0);
    let size = 96;
    let img = render_views(gpu(), &chair, size, 4).unwrap();
    assert_eq!((img.width(), img.height()), (2 * size, 2 * size));
    let tiles: Vec<Vec<[u8; 4]>> = (0..4).map(|i| tile(&img, i % 2, i / 2, size)).collect();
    for (i, t) in tiles.iter().enumerate() {
        let covered = covered_fraction(t);
        assert!(covered > 0.08, "view {i}: covered fraction {covered}");
    }
    for i in 0..4 {
        for j in i + 1..4 {
            let diff: f64 = tiles[i]
                .iter()
                .zip(&tiles[j])
                .map(|(a, b)| {
                    (0..3)
                        .map(|c| (a[c] as f64 - b[c] as f64).abs())
                        .sum::<f64>()
                })
                .sum::<f64>()
                / (3 * size * size) as f64;
            assert!(
                diff > 3.0,
                "views {i} and {j} differ by {diff:.2} per channel"
            );
        }
    }
}

#[test]
fn preview_pngs_decode_to_the_grid_size() {
    let cube = cuboid(DVec3::ZERO, DVec3::new(1.0, 0.5, 0.25));
    for (views, want) in [(2, (128, 64)), (3, (128, 128)), (1, (64, 64))] {
        let path = scratch(&format!("views{views}.png"));
        render_views(gpu(), &cube, 64, views)
            .unwrap()
            .save_png(&path)
            .unwrap();
        let (w, h, rgba) = decode_png(&path);
        assert_eq!((w, h), want, "{views} views");
        let covered = rgba
            .chunks_exact(4)
            .filter(|p| is_mesh_pixel([p[0], p[1], p[2], p[3]]))
            .count();
        assert!(covered > 400 * views as usize, "{views} views: {covered}");
    }
    let e = render_views(gpu(), &cube, 8, 1).unwrap_err().to_string();
    assert!(e.contains("16..=4096") && e.contains("8"), "{e}");
    let e = render_views(gpu(), &cube, 64, 0).unwrap_err().to_string();
    assert!(e.contains("views"), "{e}");
    let e = render_views(gpu(), &Mesh::default(), 64, 1)
        .unwrap_err()
        .to_string();
    assert!(e.contains("no faces"), "{e}");
}

#[test]
fn contact_sheet_has_a_labelled_tile_per_mesh() {
    let meshes = vec![
        ("cube".to_string(), cuboid(DVec3::ZERO, DVec3::splat(1.0))),
        ("table".to_string(), generate(Category::Table, 3)),
        ("car".to_string(), generate(Category::Car, 1)),
    ];
    let path = scratch("sheet.png");
    contact_sheet(gpu(), &meshes, 80, &path).unwrap();
    let (w, h, rgba) = decode_png(&path);
    // 3 meshes: 2 columns, 2 rows of an 80-pixel tile over a 14-pixel label strip
    assert_eq!((w, h), (160, 2 * 94));
    let px = |x: u32, y: u32| {
        let i = 4 * (y * w + x) as usize;
        [rgba[i], rgba[i + 1], rgba[i + 2], rgba[i + 3]]
    };
    for (i, (name, _)) in meshes.iter().enumerate() {
        let (x0, y0) = ((i as u32 % 2) * 80, (i as u32 / 2) * 94);
        let mut covered = 0;
        let mut ink = 0;
        for y in y0..y0 + 94 {
            for x in x0..x0 + 80 {
                let p = px(x, y);
                if y < y0 + 80 && is_mesh_pixel(p) {
                    covered += 1;
                }
                if y >= y0 + 80 && luminance(p) < 120.0 {
                    ink += 1;
                }
            }
        }
        assert!(covered > 300, "{name}: {covered} mesh pixels");
        assert!(ink > 10, "{name}: {ink} label pixels");
    }
    // the empty fourth cell is background only
    assert_eq!(covered_fraction(&tile_at(&rgba, w, 80, 94, 80)), 0.0);

    let e = contact_sheet(gpu(), &[], 80, &path)
        .unwrap_err()
        .to_string();
    assert!(e.contains("at least one mesh"), "{e}");
    let bad = vec![("broken".to_string(), Mesh::default())];
    let e = contact_sheet(gpu(), &bad, 80, &path)
        .unwrap_err()
        .to_string();
    assert!(e.contains("'broken'") && e.contains("no faces"), "{e}");
}

/// The `size`-pixel square at (x0, y0) of an RGBA buffer `w` pixels wide.
fn tile_at(rgba: &[u8], w: u32, x0: u32, y0: u32, size: u32) -> Vec<[u8; 4]> {
    let mut out = Vec::new();
    for y in y0..y0 + size {
        for x in x0..x0 + size {
            let i = 4 * (y * w + x) as usize;
            out.push([rgba[i], rgba[i + 1], rgba[i + 2], rgba[i + 3]]);
        }
    }
    out
}

// ---- the CLI ----

fn qemesh() -> std::process::Command {
    std::process::Command::new(env!("CARGO_BIN_EXE_qemesh"))
}

#[test]
fn render_cli_writes_the_png_and_names_bad_input() {
    let obj = scratch("cli_cube.obj");
    qemesh::geometry::io::save_mesh(&obj, &cuboid(DVec3::ZERO, DVec3::splat(1.0))).unwrap();
    let png = scratch("cli_cube.png");
    let out = qemesh()
        .args(["render", "--size", "48", "--views", "2", "--input"])
        .arg(&obj)
        .arg("--output")
        .arg(&png)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(decode_png(&png).0, 96);
    assert_eq!(decode_png(&png).1, 48);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("96x48 PNG"), "{stdout}");

    let fails = |args: &[&str], input: &Path, output: &Path| {
        let out = qemesh()
            .arg("render")
            .args(args)
            .arg("--input")
            .arg(input)
            .arg("--output")
            .arg(output)
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(1), "{args:?}");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let missing = scratch("no_such_mesh.obj");
    let e = fails(&[], &missing, &png);
    assert!(e.contains("no_such_mesh.obj"), "{e}");
    let e = fails(&[], &obj, &scratch("cube.jpg"));
    assert!(e.contains("cube.jpg") && e.contains("PNG"), "{e}");
    let e = fails(&["--views", "0"], &obj, &png);
    assert!(e.contains("--views 0"), "{e}");
    let garbage = write_log("garbage.ply", "ply\nformat nonsense\n");
    let e = fails(&[], &garbage, &png);
    assert!(e.contains("garbage.ply"), "{e}");
}
