//! `qemesh render --input MESH --output FILE.png [--size 512] [--views 4]`: a shaded
//! preview of a mesh (Lambert key and fill light, rim light, ground shadow), rendered
//! headless with a wgpu render pipeline.
use super::remesh::print_lines;
use crate::geometry::io::load_mesh;
use crate::gpu::Gpu;
use crate::render::mesh::{render_views, MAX_TILE, MAX_VIEWS};
use crate::{Error, Result};
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args, Debug)]
pub struct RenderArgs {
    /// Mesh file (.obj or .ply), read like every other command reads meshes.
    #[arg(long)]
    pub input: PathBuf,
    /// Output image (.png).
    #[arg(long)]
    pub output: PathBuf,
    /// Side of each view in pixels (16..=4096); the PNG is a grid of views.
    #[arg(long, default_value_t = 512)]
    pub size: u32,
    /// Views around the vertical (y) axis, in a grid of ceil(sqrt(views)) columns (1..=64).
    #[arg(long, default_value_t = 4)]
    pub views: u32,
}

pub fn run(args: RenderArgs) -> Result<()> {
    // the cheap checks before loading the mesh and starting the GPU
    let is_png = args
        .output
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("png"));
    if !is_png {
        return Err(Error::config(format!(
            "--output {}: the preview is written as PNG; give a .png file name",
            args.output.display()
        )));
    }
    if !(16..=MAX_TILE).contains(&args.size) {
        return Err(Error::config(format!(
            "--size {}: must be in 16..={MAX_TILE} pixels",
            args.size
        )));
    }
    if !(1..=MAX_VIEWS).contains(&args.views) {
        return Err(Error::config(format!(
            "--views {}: must be in 1..={MAX_VIEWS}",
            args.views
        )));
    }
    let mesh = load_mesh(&args.input)?;
    mesh.validate().map_err(|e| e.in_file(&args.input))?;
    let gpu = Gpu::new()?;
    let start = Instant::now();
    let image =
        render_views(&gpu, &mesh, args.size, args.views).map_err(|e| e.in_file(&args.input))?;
    image.save_png(&args.output)?;
    print_lines(&[format!(
        "{}: {}x{} PNG, {} view(s) of {} ({} vertices, {} faces), {:.0} ms on {}",
        args.output.display(),
        image.width(),
        image.height(),
        args.views,
        args.input.display(),
        mesh.num_vertices(),
        mesh.num_triangles(),
        start.elapsed().as_secs_f64() * 1e3,
        gpu.info().name
    )])
}
