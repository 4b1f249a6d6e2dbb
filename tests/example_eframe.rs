//! examples/eframe_host, a windowed eframe (egui-wgpu, wgpu 30) host, as a person would use
//! it: built as its own package, run in a real X window under Xvfb on lavapipe, driven by
//! `QEMESH_EFRAME_AUTOTEST` (Generate, Cancel at the second denoising step, Generate
//! again, a screenshot of the window once the mesh is drawn). The test checks what the
//! example printed (the cancel came back as `Cancelled`, the next job made a valid solid,
//! frames kept being drawn while it generated) and reads the screenshot back: the mesh's
//! orange is on screen.
//!
//! Needs `xvfb-run` (Debian's `xvfb`, which `.ci/run` installs); without it the test says
//! so and passes, unless `QEMESH_REQUIRE_XVFB=1` (set by `.ci/run`) makes that a failure.
use std::path::{Path, PathBuf};
use std::process::Command;

use qemesh::testing::temp_dir;

fn have(tool: &str) -> bool {
    Command::new("sh")
        .args(["-c", &format!("command -v {tool}")])
        .output()
        .is_ok_and(|o| o.status.success())
}

/// Build the example (its own package and lock file, in target/eframe_host).
fn build(root: &Path) -> PathBuf {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let target = root.join("target/eframe_host");
    let out = Command::new(cargo)
        .args(["build", "--release", "--manifest-path"])
        .arg(root.join("examples/eframe_host/Cargo.toml"))
        .arg("--target-dir")
        .arg(&target)
        .output()
        .expect("running cargo");
    assert!(
        out.status.success(),
        "building examples/eframe_host failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    target.join("release/qemesh-eframe-host")
}

fn read_png(path: &Path) -> (u32, u32, Vec<u8>) {
    let file = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let decoder = png::Decoder::new(std::io::BufReader::new(file));
    let mut reader = decoder.read_info().unwrap();
    let mut rgba = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut rgba).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgba);
    rgba.truncate(info.buffer_size());
    (info.width, info.height, rgba)
}

#[test]
fn the_eframe_host_generates_cancels_and_draws_a_mesh_in_a_real_window() {
    if !have("xvfb-run") {
        assert!(
            std::env::var("QEMESH_REQUIRE_XVFB").as_deref() != Ok("1"),
            "QEMESH_REQUIRE_XVFB=1 but xvfb-run is not installed (apt-get install xvfb)"
        );
        eprintln!("skipped: xvfb-run not found (apt-get install xvfb)");
        return;
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let exe = build(root);
    let dir = temp_dir("example-eframe");
    let shot = dir.join("window.png");
    let out = Command::new("timeout")
        .arg("300")
        .args(["xvfb-run", "-a", "-s", "-screen 0 1024x768x24"])
        .arg(&exe)
        .env("QEMESH_EFRAME_AUTOTEST", &shot)
        .env("QEMESH_EFRAME_STEPS", "20")
        .env("WGPU_BACKEND", "vulkan")
        .output()
        .expect("running xvfb-run");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    let report = format!(
        "exit {:?}\nstdout:\n{stdout}\nstderr:\n{stderr}",
        out.status
    );
    assert!(out.status.success(), "{report}");
    let line = |prefix: &str| {
        stdout
            .lines()
            .find_map(|l| l.strip_prefix(prefix))
            .unwrap_or_else(|| panic!("no {prefix:?} line\n{report}"))
            .to_string()
    };
    // the cancel: asked mid-way through the denoising, answered with Cancelled
    let cancel = line("autotest: cancel at step ");
    let (step, steps) = cancel.split_once(" of ").unwrap();
    let (step, steps): (usize, usize) = (step.parse().unwrap(), steps.parse().unwrap());
    assert!(step >= 2 && step < steps, "{cancel}");
    line("autotest: cancelled after ");
    // the generator still worked: a valid solid
    let mesh = line("autotest: mesh ");
    assert!(mesh.ends_with("valid solid true"), "{mesh}");
    // the UI kept drawing while the jobs ran
    let frames = line("autotest: frames ");
    let (total, during) = frames.split_once(", frames while generating ").unwrap();
    let (total, during): (u64, u64) = (total.parse().unwrap(), during.parse().unwrap());
    assert!(during >= 10 && total > during, "{frames}");
    line("autotest: screenshot ");

    // the screenshot: the mesh's orange covers a real part of the 3D view
    let (w, h, rgba) = read_png(&shot);
    assert!(w >= 600 && h >= 400, "{w}x{h}");
    let orange = rgba
        .chunks_exact(4)
        .filter(|p| {
            let (r, g, b) = (p[0] as i32, p[1] as i32, p[2] as i32);
            r > 60 && r > g + 25 && g > b + 10
        })
        .count();
    let share = orange as f64 / (w * h) as f64;
    assert!(
        share > 0.01 && share < 0.8,
        "{:.2} % of the window in the mesh's colour\n{report}",
        100.0 * share
    );
    eprintln!(
        "{:.1} % of the window shows the mesh; {total} frames, {during} while generating",
        100.0 * share
    );
}
