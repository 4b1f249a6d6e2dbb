//! examples/headless_render on lavapipe: this test compiles the example's own source (the
//! `#[path]` module below, so `cargo test --test example_headless` alone builds it; a full
//! `cargo test` also builds the example binary) and runs its `run` with a micro bundle:
//! its own Vulkan device, the generator on it, its own pipeline, a PNG that must show a
//! shaded mesh on the background.
#[allow(dead_code)]
#[path = "../examples/headless_render/main.rs"]
mod headless_render;

use qemesh::testing::{micro_bundle, temp_dir};

fn args(out: &std::path::Path, weights: std::path::PathBuf) -> headless_render::Args {
    headless_render::Args {
        output: out.to_path_buf(),
        weights: Some(weights),
        seed: 1,
        category: None,
        steps: 3,
        size: 96,
    }
}

#[test]
fn the_example_renders_a_generated_mesh_to_a_png() {
    let bundle = micro_bundle("example-headless", &["chair", "table"]);
    let dir = temp_dir("example-headless-out");
    let out = dir.join("frames/headless.png");
    let report = headless_render::run(&args(&out, bundle.clone())).unwrap();
    assert!(report.valid && report.triangles > 0, "{report:?}");
    // the first category when none is named
    assert_eq!(report.category.as_deref(), Some("chair"));

    // read the file back independently of the example
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&out).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut rgba = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut rgba).unwrap();
    assert_eq!((info.width, info.height), (96, 96));
    assert_eq!(info.color_type, png::ColorType::Rgba);
    let pixels: Vec<&[u8]> = rgba.chunks_exact(4).collect();
    let background = pixels[0];
    let covered = pixels.iter().filter(|p| **p != background).count();
    assert_eq!(covered, report.covered_pixels);
    // the fitted camera fills a good part of the frame, and not all of it
    let total = pixels.len();
    assert!(
        covered > total / 10 && covered < total * 9 / 10,
        "{covered} of {total} pixels covered"
    );
    // Lambert shading: many shades, brighter toward the light, none brighter than the
    // surface colour
    let mut shades: Vec<&[u8]> = pixels
        .iter()
        .copied()
        .filter(|p| *p != background)
        .collect();
    shades.sort();
    shades.dedup();
    assert!(shades.len() > 20, "only {} shades: flat", shades.len());
    assert!(pixels
        .iter()
        .filter(|p| **p != background)
        .all(|p| p[3] == 255 && p[0] >= p[2]));

    // bad input is an error, not a panic
    let mut a = args(&out, dir.join("missing.safetensors"));
    let e = headless_render::run(&a).unwrap_err().to_string();
    assert!(e.contains("missing.safetensors"), "{e}");
    a.weights = Some(bundle);
    a.category = Some("lamp".into());
    let e = headless_render::run(&a).unwrap_err().to_string();
    assert!(e.contains("lamp") && e.contains("chair, table"), "{e}");
}
