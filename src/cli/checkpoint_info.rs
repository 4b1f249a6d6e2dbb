//! `qemesh checkpoint-info FILE`: what a safetensors checkpoint holds — its config and
//! metadata, then each tensor's dtype, shape and value statistics (non-finite values are
//! counted, since they are the usual reason to inspect a checkpoint). Needs no GPU.
use std::path::PathBuf;

use crate::nn::checkpoint::{Checkpoint, HostTensor};
use crate::Result;

#[derive(clap::Args, Debug)]
pub struct CheckpointInfoArgs {
    /// The .safetensors file.
    pub file: PathBuf,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

struct Stats {
    min: f64,
    max: f64,
    mean: f64,
    std: f64,
    non_finite: usize,
}

fn stats(t: &HostTensor) -> Stats {
    let finite: Vec<f64> = t
        .data
        .iter()
        .filter(|v| v.is_finite())
        .map(|&v| v as f64)
        .collect();
    let n = finite.len().max(1) as f64;
    let mean = finite.iter().sum::<f64>() / n;
    let var = finite.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    Stats {
        min: finite.iter().copied().fold(f64::INFINITY, f64::min),
        max: finite.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        mean,
        std: var.sqrt(),
        non_finite: t.data.len() - finite.len(),
    }
}

pub fn run(args: &CheckpointInfoArgs) -> Result<()> {
    let ck = Checkpoint::read(&args.file)?;
    let total: usize = ck.tensors.values().map(|t| t.data.len()).sum();
    if args.json {
        let tensors: serde_json::Map<String, serde_json::Value> = ck
            .tensors
            .iter()
            .map(|(name, t)| {
                let s = stats(t);
                let finite_or_null = |v: f64| {
                    if v.is_finite() {
                        serde_json::json!(v)
                    } else {
                        serde_json::Value::Null
                    }
                };
                let v = serde_json::json!({
                    "dtype": t.dtype,
                    "shape": t.shape,
                    "min": finite_or_null(s.min),
                    "max": finite_or_null(s.max),
                    "mean": s.mean,
                    "std": s.std,
                    "non_finite": s.non_finite,
                });
                (name.clone(), v)
            })
            .collect();
        let out = serde_json::json!({
            "file": args.file.display().to_string(),
            "config": ck.config,
            "metadata": ck.metadata,
            "parameters": total,
            "tensors": tensors,
        });
        println!("{out:#}");
        return Ok(());
    }
    println!("{}", args.file.display());
    match &ck.config {
        Some(c) => println!("config: {c}"),
        None => println!("config: (none)"),
    }
    for (k, v) in &ck.metadata {
        println!("{k}: {v}");
    }
    println!("{} tensors, {total} values", ck.tensors.len());
    let width = ck.tensors.keys().map(|k| k.len()).max().unwrap_or(4);
    for (name, t) in &ck.tensors {
        let s = stats(t);
        let bad = if s.non_finite > 0 {
            format!("  {} NON-FINITE", s.non_finite)
        } else {
            String::new()
        };
        println!(
            "  {name:<width$}  {:<4} {:<18} min {:>10.4e} max {:>10.4e} mean {:>10.3e} std {:>9.3e}{bad}",
            t.dtype,
            format!("{:?}", t.shape),
            s.min,
            s.max,
            s.mean,
            s.std
        );
    }
    Ok(())
}
