//! Line charts drawn on the CPU (image drawing, not model math): the loss curves the
//! trainers write every few hundred steps (RUN_DIR/loss.png from log.csv) and any other
//! x/y series. Axes with tick labels, optional log-y, a legend; NaN/inf points (and, on a
//! log axis, values <= 0) are skipped and the line joins its neighbours across them.
use super::font::{fit_text, text_width};
use super::image::{stroke_segment, Image, Rect};
use crate::{Error, Result};
use std::path::Path;

/// One named line of a chart.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Series {
    pub name: String,
    /// (x, y) in drawing order.
    pub points: Vec<(f64, f64)>,
}

impl Series {
    pub fn new(name: impl Into<String>, points: Vec<(f64, f64)>) -> Series {
        Series {
            name: name.into(),
            points,
        }
    }
}

/// Chart size and axes.
#[derive(Clone, Debug, PartialEq)]
pub struct ChartOptions {
    /// Image size in pixels (at least 200 x 150).
    pub width: u32,
    pub height: u32,
    /// Logarithmic y axis (decades); values <= 0 are skipped.
    pub log_y: bool,
    /// Label of the y axis, drawn vertically (empty: none).
    pub y_label: String,
}

impl Default for ChartOptions {
    fn default() -> Self {
        ChartOptions {
            width: 800,
            height: 480,
            log_y: false,
            y_label: String::new(),
        }
    }
}

const BACKGROUND: [u8; 4] = [255, 255, 255, 255];
const INK: [u8; 4] = [40, 40, 48, 255];
const GRID: [u8; 4] = [226, 228, 234, 255];
const FRAME: [u8; 4] = [120, 122, 130, 255];
/// Line colours in legend order: distinct hues, dark enough on white.
const PALETTE: [[u8; 4]; 8] = [
    [30, 100, 190, 255],
    [225, 110, 20, 255],
    [40, 150, 60, 255],
    [200, 40, 50, 255],
    [130, 80, 180, 255],
    [20, 160, 170, 255],
    [150, 100, 60, 255],
    [210, 70, 160, 255],
];
/// Half-width of the plotted lines in pixels.
const LINE_RADIUS: f64 = 0.9;
/// Wanted number of ticks per axis (the nice step may give a few more or fewer).
const TARGET_TICKS: usize = 6;

/// Draw a line chart of `series` and write it to `path` as PNG (atomically).
pub fn line_chart(
    path: &Path,
    title: &str,
    x_label: &str,
    series: &[Series],
    opts: &ChartOptions,
) -> Result<()> {
    draw_line_chart(title, x_label, series, opts)
        .map_err(|e| e.in_file(path))?
        .save_png(path)
}

/// [`line_chart`] without the file: the chart as an image.
pub fn draw_line_chart(
    title: &str,
    x_label: &str,
    series: &[Series],
    opts: &ChartOptions,
) -> Result<Image> {
    if opts.width < 200 || opts.height < 150 || opts.width > 8192 || opts.height > 8192 {
        return Err(Error::config(format!(
            "chart size {}x{} is outside 200x150 ..= 8192x8192",
            opts.width, opts.height
        )));
    }
    // the points that can be drawn: finite, and positive on a log axis
    let drawable: Vec<Vec<(f64, f64)>> = series
        .iter()
        .map(|s| {
            s.points
                .iter()
                .copied()
                .filter(|&(x, y)| x.is_finite() && y.is_finite() && (!opts.log_y || y > 0.0))
                .collect()
        })
        .collect();
    let all = drawable.iter().flatten();
    let x_axis = Axis::fit(all.clone().map(|p| p.0), false);
    let y_axis = Axis::fit(all.map(|p| p.1), opts.log_y);
    let x_ticks = x_axis.ticks();
    let y_ticks = y_axis.ticks();

    let mut img = Image::new(opts.width, opts.height, BACKGROUND);
    let (w, h) = (opts.width as i32, opts.height as i32);
    let y_tick_width = y_ticks
        .iter()
        .map(|t| text_width(&t.1, 1))
        .max()
        .unwrap_or(0) as i32;
    let left = 10 + if opts.y_label.is_empty() { 0 } else { 14 } + y_tick_width + 8;
    let plot = Rect {
        x0: left,
        y0: 38,
        x1: w - 18,
        y1: h - 42,
    };
    let px_x = |x: f64| plot.x0 as f64 + x_axis.unit(x) * plot.width() as f64;
    let px_y = |y: f64| plot.y1 as f64 - y_axis.unit(y) * plot.height() as f64;

    // grid and tick labels
    for (v, label) in &y_ticks {
        let py = px_y(*v).round() as i32;
        img.fill_rect(hline(plot.x0, plot.x1, py), GRID);
        img.fill_rect(hline(plot.x0 - 4, plot.x0, py), FRAME);
        let tw = text_width(label, 1) as i32;
        img.draw_text(plot.x0 - 7 - tw, py - 3, label, INK, 1);
    }
    for (v, label) in &x_ticks {
        let px = px_x(*v).round() as i32;
        img.fill_rect(vline(px, plot.y0, plot.y1), GRID);
        img.fill_rect(vline(px, plot.y1, plot.y1 + 4), FRAME);
        let tw = text_width(label, 1) as i32;
        img.draw_text(px - tw / 2, plot.y1 + 8, label, INK, 1);
    }
    img.stroke_rect(
        Rect {
            x0: plot.x0 - 1,
            y0: plot.y0 - 1,
            x1: plot.x1 + 1,
            y1: plot.y1 + 1,
        },
        FRAME,
    );

    // title, axis labels
    let title = fit_text(title, (w - 20) as u32, 2);
    img.draw_text((w - text_width(&title, 2) as i32) / 2, 10, &title, INK, 2);
    let x_label = fit_text(x_label, plot.width() as u32, 1);
    let xl = text_width(&x_label, 1) as i32;
    img.draw_text(
        plot.x0 + (plot.width() - xl) / 2,
        plot.y1 + 24,
        &x_label,
        INK,
        1,
    );
    if !opts.y_label.is_empty() {
        let y_label = fit_text(&opts.y_label, plot.height() as u32, 1);
        let yl = text_width(&y_label, 1) as i32;
        img.draw_text_up(10, plot.y0 + (plot.height() + yl) / 2, &y_label, INK, 1);
    }

    // the lines, each through a coverage mask so its own joints never double-blend
    let mut mask = vec![0f32; (plot.width() * plot.height()) as usize];
    for (i, pts) in drawable.iter().enumerate() {
        if pts.is_empty() {
            continue;
        }
        mask.fill(0.0);
        let px: Vec<(f64, f64)> = pts.iter().map(|&(x, y)| (px_x(x), px_y(y))).collect();
        if px.len() == 1 {
            // a lone point gets a dot the line would not draw
            stroke_segment(&mut mask, plot, px[0], px[0], 2.5 * LINE_RADIUS);
        }
        for seg in px.windows(2) {
            stroke_segment(&mut mask, plot, seg[0], seg[1], LINE_RADIUS);
        }
        img.composite_mask(plot, &mask, PALETTE[i % PALETTE.len()]);
    }
    if drawable.iter().all(|p| p.is_empty()) {
        let msg = if series.iter().all(|s| s.points.is_empty()) {
            "no data"
        } else if opts.log_y {
            "no finite positive values"
        } else {
            "no finite values"
        };
        let tw = text_width(msg, 2) as i32;
        img.draw_text(
            plot.x0 + (plot.width() - tw) / 2,
            plot.y0 + plot.height() / 2 - 7,
            msg,
            FRAME,
            2,
        );
    }
    draw_legend(&mut img, plot, series, &drawable);
    Ok(img)
}

/// The legend box in the plot's top-right corner: a colour swatch and the name of each
/// series, "(no data)" after those with nothing drawable.
fn draw_legend(img: &mut Image, plot: Rect, series: &[Series], drawable: &[Vec<(f64, f64)>]) {
    if series.is_empty() {
        return;
    }
    let max_text = (plot.width() as u32 / 2).max(60);
    let names: Vec<String> = series
        .iter()
        .zip(drawable)
        .map(|(s, d)| {
            let name = if d.is_empty() {
                format!("{} (no data)", s.name)
            } else {
                s.name.clone()
            };
            fit_text(&name, max_text, 1)
        })
        .collect();
    let row = 12;
    let swatch = 18;
    let text_w = names.iter().map(|n| text_width(n, 1)).max().unwrap_or(0) as i32;
    let bw = 8 + swatch + 6 + text_w + 8;
    let bh = 6 + row * names.len() as i32 + 2;
    let bx = (plot.x1 - 8 - bw).max(plot.x0);
    let by = plot.y0 + 8;
    let frame = Rect {
        x0: bx,
        y0: by,
        x1: bx + bw,
        y1: by + bh,
    };
    img.fill_rect(frame, [255, 255, 255, 225]);
    img.stroke_rect(frame, GRID);
    for (i, name) in names.iter().enumerate() {
        let y = by + 6 + row * i as i32;
        let color = PALETTE[i % PALETTE.len()];
        img.fill_rect(
            Rect {
                x0: bx + 8,
                y0: y + 2,
                x1: bx + 8 + swatch,
                y1: y + 4,
            },
            color,
        );
        img.draw_text(bx + 8 + swatch + 6, y, name, INK, 1);
    }
}

fn hline(x0: i32, x1: i32, y: i32) -> Rect {
    Rect {
        x0,
        y0: y,
        x1,
        y1: y + 1,
    }
}

fn vline(x: i32, y0: i32, y1: i32) -> Rect {
    Rect {
        x0: x,
        y0,
        x1: x + 1,
        y1,
    }
}

/// One axis: the shown range (in log10 units on a log axis) and how values map onto it.
#[derive(Clone, Copy, Debug)]
struct Axis {
    lo: f64,
    hi: f64,
    log: bool,
}

impl Axis {
    /// The range of `values` with a little room at both ends; [0, 1] (or [1, 10] on a log
    /// axis) when there are none; a single value gets a range around it.
    fn fit(values: impl Iterator<Item = f64>, log: bool) -> Axis {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for v in values {
            let v = if log { v.log10() } else { v };
            lo = lo.min(v);
            hi = hi.max(v);
        }
        if lo > hi {
            return Axis {
                lo: 0.0,
                hi: 1.0,
                log,
            };
        }
        let span = hi - lo;
        if span <= 1e-12 * lo.abs().max(hi.abs()).max(1e-300) {
            let pad = if log {
                0.5
            } else if lo == 0.0 {
                1.0
            } else {
                0.1 * lo.abs()
            };
            return Axis {
                lo: lo - pad,
                hi: hi + pad,
                log,
            };
        }
        Axis {
            lo: lo - 0.03 * span,
            hi: hi + 0.03 * span,
            log,
        }
    }

    /// Where `v` (a data value) falls on the axis, 0 at the low end, 1 at the high end.
    fn unit(&self, v: f64) -> f64 {
        let v = if self.log { v.log10() } else { v };
        (v - self.lo) / (self.hi - self.lo)
    }

    /// Tick positions (data values) inside the range, with their labels.
    fn ticks(&self) -> Vec<(f64, String)> {
        if self.log {
            log_ticks(self.lo, self.hi)
        } else {
            let step = nice_step((self.hi - self.lo) / (TARGET_TICKS - 1) as f64);
            let first = (self.lo / step).ceil() as i64;
            let last = (self.hi / step).floor() as i64;
            (first..=last)
                .map(|k| {
                    let v = k as f64 * step;
                    (v, format_linear(v, step))
                })
                .collect()
        }
    }
}

/// The 1, 2 or 5 times a power of ten closest to `raw` (on a log scale, roughly).
fn nice_step(raw: f64) -> f64 {
    let exp = raw.log10().floor();
    let base = 10f64.powf(exp);
    let m = raw / base;
    let nice = if m < 1.5 {
        1.0
    } else if m < 3.0 {
        2.0
    } else if m < 7.0 {
        5.0
    } else {
        10.0
    };
    nice * base
}

/// A tick label with as many decimals as the step needs; scientific for very large or
/// very small magnitudes.
fn format_linear(v: f64, step: f64) -> String {
    if v.abs() < step * 1e-6 {
        return "0".to_string();
    }
    let mag = v.abs().max(step);
    if !(1e-3..1e6).contains(&mag) || step < 1e-4 {
        // enough significant digits to tell neighbouring ticks apart
        let digits = ((mag / step).log10().ceil().max(0.0) as usize).min(6);
        return format_sci(v, digits);
    }
    let decimals = (-step.log10().floor()).max(0.0) as usize;
    format!("{v:.decimals$}")
}

/// `v` as "m.mmme-k" with `decimals` decimals in the mantissa, trailing zeros removed.
fn format_sci(v: f64, decimals: usize) -> String {
    let s = format!("{v:.decimals$e}");
    match s.split_once('e') {
        Some((m, e)) if m.contains('.') => {
            format!("{}e{e}", m.trim_end_matches('0').trim_end_matches('.'))
        }
        _ => s,
    }
}

/// Ticks of a log axis over log10 range [lo, hi]: every decade (or every few when there
/// are many); within less than three decades, 1-2-5 (then 1..9) times the decades.
fn log_ticks(lo: f64, hi: f64) -> Vec<(f64, String)> {
    let (d0, d1) = (lo.floor() as i32, hi.ceil() as i32);
    let inside = |e: f64| e >= lo - 1e-9 && e <= hi + 1e-9;
    let decades: Vec<i32> = (d0..=d1).filter(|&d| inside(d as f64)).collect();
    if decades.len() >= 4 {
        let stride = decades.len().div_ceil(TARGET_TICKS + 2).max(1);
        return decades
            .iter()
            .filter(|&&d| d.rem_euclid(stride as i32) == 0)
            .map(|&d| (10f64.powi(d), format_power(d)))
            .collect();
    }
    for mantissas in [
        &[1.0, 2.0, 5.0][..],
        &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0],
    ] {
        let mut ticks = Vec::new();
        for d in d0..=d1 {
            for &m in mantissas {
                let v = m * 10f64.powi(d);
                if inside(v.log10()) {
                    ticks.push((v, format_log_value(v)));
                }
            }
        }
        if ticks.len() >= 3 {
            return ticks;
        }
    }
    // less than a ninth of a decade: linear ticks in value space are the readable ones
    let (a, b) = (10f64.powf(lo), 10f64.powf(hi));
    let step = nice_step((b - a) / (TARGET_TICKS - 1) as f64);
    let first = (a / step).ceil() as i64;
    let last = (b / step).floor() as i64;
    (first..=last)
        .map(|k| k as f64 * step)
        .filter(|&v| v > 0.0)
        .map(|v| (v, format_linear(v, step)))
        .collect()
}

/// 10^d as a short label: "0.01", "1", "1000", "1e-5", "1e7".
fn format_power(d: i32) -> String {
    if (-3..=4).contains(&d) {
        format_log_value(10f64.powi(d))
    } else {
        format!("1e{d}")
    }
}

/// A value of the form m x 10^d, written without float noise.
fn format_log_value(v: f64) -> String {
    let d = v.log10().floor() as i32;
    if (-3..=4).contains(&d) {
        let decimals = (-d).max(0) as usize;
        format!("{v:.decimals$}")
    } else {
        format_sci(v, 0)
    }
}

/// Plot columns of a training log (`log.csv`: a header row whose first column is `step`,
/// then one row per logged step) as a line chart PNG. `columns` names the columns to plot;
/// empty means every column whose name contains "loss" (every column but `step` when
/// none does). Empty cells and NaN/inf are skipped; with `log_y`, so are values <= 0.
/// A final line without a newline (a writer caught mid-line) is ignored.
pub fn plot_log_csv(csv: &Path, png: &Path, columns: &[&str], log_y: bool) -> Result<()> {
    let text = std::fs::read_to_string(csv).map_err(|e| Error::io(csv, e))?;
    let log = parse_log_csv(&text).map_err(|e| e.in_file(csv))?;
    let picked: Vec<usize> = if columns.is_empty() {
        let losses: Vec<usize> = (1..log.names.len())
            .filter(|&i| log.names[i].to_ascii_lowercase().contains("loss"))
            .collect();
        if losses.is_empty() {
            (1..log.names.len()).collect()
        } else {
            losses
        }
    } else {
        columns
            .iter()
            .map(|c| {
                log.names.iter().position(|n| n == c).ok_or_else(|| {
                    Error::bad_file(
                        csv,
                        format!("no column '{c}' (the header has: {})", log.names.join(", ")),
                    )
                })
            })
            .collect::<Result<_>>()?
    };
    if picked.is_empty() {
        return Err(Error::bad_file(csv, "no column to plot besides 'step'"));
    }
    let series: Vec<Series> = picked
        .iter()
        .map(|&c| Series {
            name: log.names[c].clone(),
            points: log.rows.iter().map(|r| (r[0], r[c])).collect(),
        })
        .collect();
    let run = csv
        .parent()
        .and_then(|p| p.file_name())
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let title = if run.is_empty() {
        "training loss".to_string()
    } else {
        format!("training loss: {run}")
    };
    let opts = ChartOptions {
        log_y,
        y_label: if log_y { "loss (log)" } else { "loss" }.to_string(),
        ..ChartOptions::default()
    };
    line_chart(png, &title, "step", &series, &opts)
}

/// A parsed training log: the header names and the rows (NaN for empty cells).
#[derive(Debug)]
struct LogCsv {
    names: Vec<String>,
    rows: Vec<Vec<f64>>,
}

fn parse_log_csv(text: &str) -> Result<LogCsv> {
    let mut lines: Vec<&str> = text.split('\n').collect();
    // the piece after the last newline is a line still being written (or empty)
    lines.pop();
    let mut lines = lines
        .into_iter()
        .enumerate()
        .map(|(i, l)| (i + 1, l.strip_suffix('\r').unwrap_or(l)))
        .filter(|(_, l)| !l.trim().is_empty());
    let Some((_, header)) = lines.next() else {
        return Err(Error::input("empty log: no header row"));
    };
    let names: Vec<String> = header
        .split(',')
        .map(|n| n.trim().trim_matches('"').to_string())
        .collect();
    if names[0] != "step" {
        return Err(Error::input(format!(
            "the header's first column is '{}', not 'step'",
            names[0]
        )));
    }
    let mut rows = Vec::new();
    for (line_no, line) in lines {
        let cells: Vec<&str> = line.split(',').collect();
        if cells.len() != names.len() {
            return Err(Error::input(format!(
                "line {line_no} has {} fields, the header {}",
                cells.len(),
                names.len()
            )));
        }
        let row = cells
            .iter()
            .zip(&names)
            .map(|(c, name)| {
                let c = c.trim();
                if c.is_empty() {
                    return Ok(f64::NAN);
                }
                c.parse::<f64>().map_err(|_| {
                    Error::input(format!(
                        "line {line_no}, column '{name}': '{c}' is not a number"
                    ))
                })
            })
            .collect::<Result<Vec<f64>>>()?;
        rows.push(row);
    }
    Ok(LogCsv { names, rows })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nice_steps_are_one_two_five() {
        assert_eq!(nice_step(0.25), 0.2);
        assert_eq!(nice_step(2120.0), 2000.0);
        assert_eq!(nice_step(3.0), 5.0);
        assert_eq!(nice_step(7.0), 10.0);
        assert_eq!(nice_step(1.0), 1.0);
        assert!((nice_step(0.0004) - 0.0005).abs() < 1e-15);
    }

    #[test]
    fn linear_labels_have_the_decimals_the_step_needs() {
        assert_eq!(format_linear(0.30000000000000004, 0.1), "0.3");
        assert_eq!(format_linear(2000.0, 500.0), "2000");
        assert_eq!(format_linear(-0.0, 0.5), "0");
        assert_eq!(format_linear(1.5e-5, 1e-5), "1.5e-5");
        assert_eq!(format_linear(2.5e6, 5e5), "2.5e6");
    }

    #[test]
    fn log_ticks_cover_decades_or_mantissas() {
        let t = log_ticks(-4.1, 0.2);
        let labels: Vec<&str> = t.iter().map(|t| t.1.as_str()).collect();
        assert_eq!(labels, ["1e-4", "0.001", "0.01", "0.1", "1"]);
        let t = log_ticks(-6.3, -5.05);
        let labels: Vec<&str> = t.iter().map(|t| t.1.as_str()).collect();
        assert_eq!(labels, ["1e-6", "2e-6", "5e-6"]);
        // a twentieth of a decade: value-space ticks, still inside the range
        let t = log_ticks(0.0, 0.05);
        assert!(t.len() >= 2, "{t:?}");
        assert!(t
            .iter()
            .all(|&(v, _)| (1.0..=10f64.powf(0.05)).contains(&v)));
        // thirty decades: thinned to a readable count
        assert!(log_ticks(-30.0, 0.0).len() <= TARGET_TICKS + 2);
    }

    #[test]
    fn csv_rows_parse_with_empty_cells_and_a_partial_last_line() {
        let log = parse_log_csv("step,loss,val_loss\n0,1.5,\n10,0.5,0.7\n20,0.2").unwrap();
        assert_eq!(log.names, ["step", "loss", "val_loss"]);
        assert_eq!(log.rows.len(), 2);
        assert!(log.rows[0][2].is_nan());
        assert_eq!(log.rows[1], [10.0, 0.5, 0.7]);
        let e = parse_log_csv("epoch,loss\n0,1\n").unwrap_err().to_string();
        assert!(e.contains("not 'step'"), "{e}");
        let e = parse_log_csv("step,loss\n0,1,2\n").unwrap_err().to_string();
        assert!(e.contains("line 2 has 3 fields"), "{e}");
        let e = parse_log_csv("step,loss\n0,abc\n").unwrap_err().to_string();
        assert!(e.contains("'abc' is not a number"), "{e}");
        assert!(parse_log_csv("").is_err());
    }
}
