//! The services both trainers (`train vae`, `train diffusion`) share: the
//! learning-rate schedule, the run folder (log.csv, val.csv, loss-curve PNG, rotating
//! atomic checkpoints with `last` and `best`), the progress line, the NaN guard and the
//! Ctrl-C flag.
pub mod diagnose;
pub mod diffusion;
pub mod dist;
pub mod run;
pub mod vae;

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
#[cfg(feature = "cli")]
use std::sync::atomic::Ordering;
use std::sync::{Arc, OnceLock};

pub use crate::model::files::meta_value;
use crate::nn::Checkpoint;
use crate::tensor::Tensor;
use crate::{Error, Result};

/// Linear warm-up from 0 to `lr` over `warmup` steps, then cosine from `lr` to `min_lr`
/// at `total` steps (constant `min_lr` after).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LrSchedule {
    pub lr: f32,
    pub min_lr: f32,
    pub warmup: u64,
    pub total: u64,
}

impl LrSchedule {
    /// The rate of optimizer step `step` (0-based).
    pub fn at(&self, step: u64) -> f32 {
        if self.warmup > 0 && step < self.warmup {
            return self.lr * (step + 1) as f32 / self.warmup as f32;
        }
        let span = self.total.saturating_sub(self.warmup).max(1);
        let t = ((step - self.warmup.min(step)) as f64 / span as f64).min(1.0);
        let cos = 0.5 * (1.0 + (std::f64::consts::PI * t).cos());
        (self.min_lr as f64 + (self.lr - self.min_lr) as f64 * cos) as f32
    }
}

/// Set by Ctrl-C (SIGINT); trainers check it between steps, save and exit 0.
pub fn stop_requested() -> &'static Arc<AtomicBool> {
    static FLAG: OnceLock<Arc<AtomicBool>> = OnceLock::new();
    FLAG.get_or_init(|| Arc::new(AtomicBool::new(false)))
}

/// Install the Ctrl-C handler once per process (a second Ctrl-C exits at once). Without
/// the cargo feature `cli` there is none: a library user sets [`stop_requested`] itself.
#[cfg(feature = "cli")]
pub fn install_ctrlc() {
    static ONCE: OnceLock<()> = OnceLock::new();
    ONCE.get_or_init(|| {
        let flag = stop_requested().clone();
        let _ = ctrlc::set_handler(move || {
            if flag.swap(true, Ordering::SeqCst) {
                eprintln!("\nsecond Ctrl-C: exiting without saving");
                std::process::exit(130);
            }
            eprintln!("\nCtrl-C: finishing this step, saving a checkpoint, then exiting");
        });
    });
}

/// Without the cargo feature `cli`, no handler is installed (see the `cli` build's).
#[cfg(not(feature = "cli"))]
pub fn install_ctrlc() {}

/// The first non-finite value among named loss terms, as an error naming the step.
pub fn check_finite(step: u64, terms: &[(&str, f32)]) -> Result<()> {
    if let Some((name, v)) = terms.iter().find(|(_, v)| !v.is_finite()) {
        return Err(Error::input(format!(
            "loss term {name} is {v} at step {step}: training stopped; the last checkpoint \
             (before this step) is intact. Lower --lr, or check the data of this batch"
        )));
    }
    Ok(())
}

/// A training run's folder.
pub struct RunDir {
    pub dir: PathBuf,
    keep: usize,
}

/// A CSV file with a fixed header, appended row by row (flushed after each row).
pub struct CsvLog {
    path: PathBuf,
    file: std::fs::File,
    columns: usize,
}

impl CsvLog {
    /// Open for appending; a new or empty file gets the header, an existing one must have
    /// exactly this header. With `truncate_after_step`, rows of later steps (left by a run
    /// that died after its last checkpoint) are dropped so a resumed run does not log a
    /// step twice.
    pub fn open(path: &Path, header: &[&str], truncate_after_step: Option<u64>) -> Result<CsvLog> {
        let head = header.join(",");
        let mut keep = String::new();
        if path.exists() {
            let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
            let mut lines = text.lines();
            match lines.next() {
                Some(h) if h == head => {}
                Some(h) if !h.is_empty() => {
                    return Err(Error::bad_file(
                        path,
                        format!("its header {h:?} is not this run's {head:?} (another config?)"),
                    ))
                }
                _ => {}
            }
            keep.push_str(&head);
            keep.push('\n');
            for l in lines {
                let step: Option<u64> = l.split(',').next().and_then(|s| s.parse().ok());
                let drop = matches!((truncate_after_step, step), (Some(t), Some(s)) if s > t);
                if !drop && !l.is_empty() {
                    keep.push_str(l);
                    keep.push('\n');
                }
            }
        } else {
            keep.push_str(&head);
            keep.push('\n');
        }
        crate::error::write_atomic(path, keep.as_bytes())?;
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(path)
            .map_err(|e| Error::io(path, e))?;
        Ok(CsvLog {
            path: path.to_path_buf(),
            file,
            columns: header.len(),
        })
    }

    pub fn row(&mut self, values: &[String]) -> Result<()> {
        debug_assert_eq!(values.len(), self.columns);
        let line = values.join(",") + "\n";
        self.file
            .write_all(line.as_bytes())
            .and_then(|_| self.file.flush())
            .map_err(|e| Error::io(&self.path, e))
    }
}

/// Format a float for the CSV logs (full f32 precision, no locale).
pub fn fmt_f(v: f64) -> String {
    format!("{v:.6e}")
}

impl RunDir {
    pub fn create(dir: &Path, keep: usize) -> Result<RunDir> {
        std::fs::create_dir_all(dir.join("checkpoints")).map_err(|e| Error::io(dir, e))?;
        Ok(RunDir {
            dir: dir.to_path_buf(),
            keep: keep.max(1),
        })
    }
    pub fn log_csv(&self) -> PathBuf {
        self.dir.join("log.csv")
    }
    pub fn val_csv(&self) -> PathBuf {
        self.dir.join("val.csv")
    }
    pub fn loss_png(&self) -> PathBuf {
        self.dir.join("loss.png")
    }
    pub fn last(&self) -> PathBuf {
        self.dir.join("checkpoints").join("last.safetensors")
    }
    pub fn best(&self) -> PathBuf {
        self.dir.join("checkpoints").join("best.safetensors")
    }
    fn numbered(&self, step: u64) -> PathBuf {
        self.dir
            .join("checkpoints")
            .join(format!("step-{step:08}.safetensors"))
    }

    /// Write a checkpoint as `last` (atomic), copy it to `step-N`, and keep only the newest
    /// `keep` numbered ones.
    pub fn save_checkpoint(
        &self,
        step: u64,
        tensors: &[(String, Tensor)],
        config: &str,
        metadata: &BTreeMap<String, String>,
    ) -> Result<()> {
        let named: Vec<(&str, &Tensor)> = tensors.iter().map(|(n, t)| (n.as_str(), t)).collect();
        crate::nn::checkpoint::save(self.last(), &named, config, metadata)?;
        let bytes = std::fs::read(self.last()).map_err(|e| Error::io(self.last(), e))?;
        crate::error::write_atomic(self.numbered(step), &bytes)?;
        let mut numbered: Vec<PathBuf> = std::fs::read_dir(self.dir.join("checkpoints"))
            .map_err(|e| Error::io(&self.dir, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("step-") && n.ends_with(".safetensors"))
            })
            .collect();
        numbered.sort();
        while numbered.len() > self.keep {
            let old = numbered.remove(0);
            std::fs::remove_file(&old).map_err(|e| Error::io(&old, e))?;
        }
        Ok(())
    }

    /// Copy `last` to `best`.
    pub fn mark_best(&self) -> Result<()> {
        let bytes = std::fs::read(self.last()).map_err(|e| Error::io(self.last(), e))?;
        crate::error::write_atomic(self.best(), &bytes)
    }

    /// The checkpoint to resume from: `last`, or an error saying there is none.
    pub fn resume_checkpoint(&self) -> Result<Checkpoint> {
        let last = self.last();
        if !last.exists() {
            return Err(Error::config(format!(
                "--resume: {} has no checkpoint ({} is missing); start without --resume",
                self.dir.display(),
                last.display()
            )));
        }
        Checkpoint::read(&last)
    }
}

/// What every resumable trainer restores from its checkpoint: the AdamW state, the step
/// and the data position, after checking the run's seed. Returns `(step, position)`.
pub fn resume_optimizer_and_position(
    ck: &Checkpoint,
    opt: &mut crate::nn::store::StoreAdamW,
    seed: u64,
) -> Result<(u64, crate::data::batch::LoaderPosition)> {
    let steps = ck
        .metadata
        .get("adamw_steps")
        .ok_or_else(|| Error::bad_file(&ck.path, "no optimizer state"))?;
    opt.load_state(ck, steps)?;
    let step = meta_value(ck, "step")?;
    let theirs: u64 = meta_value(ck, "seed")?;
    if theirs != seed {
        return Err(Error::config(format!(
            "--resume: {} was trained with --seed {theirs}, not {seed}",
            ck.path.display()
        )));
    }
    let position = serde_json::from_str(
        ck.metadata
            .get("loader_position")
            .ok_or_else(|| Error::bad_file(&ck.path, "no loader position"))?,
    )
    .map_err(|e| Error::bad_file(&ck.path, format!("loader position: {e}")))?;
    Ok((step, position))
}

/// A fresh run must not overwrite one: an error when `run` already has a checkpoint.
pub fn refuse_existing_run(run: &RunDir) -> Result<()> {
    if run.last().exists() {
        return Err(Error::config(format!(
            "{} already holds a run (checkpoints/last.safetensors): pass --resume to continue \
             it, or choose another --out",
            run.dir.display()
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn schedule_warms_up_then_follows_the_cosine() {
        let s = LrSchedule {
            lr: 1e-3,
            min_lr: 5e-5,
            warmup: 10,
            total: 110,
        };
        assert!((s.at(0) - 1e-4).abs() < 1e-9);
        assert!((s.at(9) - 1e-3).abs() < 1e-9);
        assert!((s.at(10) - 1e-3).abs() < 1e-9);
        assert!((s.at(60) - (5e-5 + 0.5 * (1e-3 - 5e-5))).abs() < 1e-7);
        assert!((s.at(110) - 5e-5).abs() < 1e-9);
        assert!((s.at(500) - 5e-5).abs() < 1e-9);
    }
    #[test]
    fn nan_guard_names_step_and_term() {
        let e = check_finite(17, &[("loss", 1.0), ("occupancy", f32::NAN)]).unwrap_err();
        let m = e.to_string();
        assert!(m.contains("occupancy") && m.contains("step 17"), "{m}");
        assert!(check_finite(1, &[("a", 0.5)]).is_ok());
    }
}
