//! `qemesh data synth`: write procedural shapes as OBJ files.
use crate::data::synth::{generate, Category};
use crate::geometry::io::save_mesh;
use crate::{Error, Result};
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct SynthArgs {
    /// airplane, car, chair, rifle or table (or a ShapeNet synset id).
    #[arg(long)]
    pub category: Category,
    /// Number of shapes.
    #[arg(long, default_value_t = 100)]
    pub count: usize,
    /// Seed of the first shape; shape i uses seed + i.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder (created); files are <category>_<seed>.obj.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(args: SynthArgs) -> Result<()> {
    std::fs::create_dir_all(&args.out).map_err(|e| Error::io(&args.out, e))?;
    let mut faces = 0usize;
    for i in 0..args.count {
        let seed = args.seed + i as u64;
        let mesh = generate(args.category, seed);
        faces += mesh.num_triangles();
        save_mesh(
            &args.out.join(format!("{}_{seed:06}.obj", args.category)),
            &mesh,
        )?;
    }
    eprintln!(
        "wrote {} {} shapes ({} faces on average) to {}",
        args.count,
        args.category,
        faces / args.count.max(1),
        args.out.display()
    );
    Ok(())
}
