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
