//! The one training loop both trainers run. It owns what every run shares: the step count
//! and the learning-rate schedule, log.csv and val.csv, the progress line, when to
//! checkpoint and validate, `best`, the NaN guard (checked after the backward pass and
//! before the update, so the last checkpoint stays good), Ctrl-C (finish the step, save,
//! exit 0) and the loss curve. A model supplies a [`Recipe`]: its step in two halves, its
//! validation and its checkpoint.
use std::sync::atomic::Ordering;
use std::time::Instant;

use super::{check_finite, CsvLog, LrSchedule, RunDir};
use crate::Result;

/// What the model reports of a step once it is applied.
pub struct StepReport {
    /// log.csv's values after the step column.
    pub row: Vec<String>,
    /// Training examples in the step (the throughput figures).
    pub examples: usize,
    /// The progress line's text.
    pub message: String,
    /// `Some(line)` when this step ended an epoch: the line to print.
    pub epoch_done: Option<String>,
}

/// A validation's result.
pub struct Validation {
    /// val.csv's row (its first column is the step, as the header has it).
    pub row: Vec<String>,
    /// Lower is better: the loop keeps the lowest as `best` and marks its checkpoint.
    /// `None`: this validation does not rank checkpoints.
    pub score: Option<f64>,
    /// The line to print.
    pub message: String,
}

/// When the loop validates (and always after the schedule's last step, unless `Never`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ValidateWhen {
    Every(u64),
    EpochEnd,
    Never,
}

/// One model's part of a training run.
pub trait Recipe {
    /// The forward and backward pass of step `step + 1` at rate `lr`, keeping the
    /// gradients for [`Recipe::apply`]; returns the named loss terms (the total first),
    /// which the loop checks before anything is applied.
    fn compute(&mut self, step: u64, lr: f32) -> Result<Vec<(&'static str, f32)>>;
    /// Apply the kept gradients (clipping, the optimizer, any weight average).
    fn apply(&mut self, step: u64, lr: f32) -> Result<StepReport>;
    /// Measure the model after `step` steps (`None`: nothing to measure with).
    fn validate(&mut self, step: u64) -> Result<Option<Validation>>;
    /// Write the checkpoint of `step` (and the run's weights file) into `run`.
    fn save(&mut self, run: &RunDir, step: u64, best: f64) -> Result<()>;
    /// Whether to stop before the next step, given this process's Ctrl-C flag: a
    /// data-parallel recipe agrees with its other ranks (any rank's flag stops all of them
    /// at the same step).
    fn agree_stop(&mut self, local: bool) -> Result<bool> {
        Ok(local)
    }
}

/// The schedule and files of a run.
pub struct LoopSettings<'a> {
    pub run: &'a RunDir,
    /// log.csv's header, "step" first.
    pub log_header: Vec<&'static str>,
    pub val_header: Vec<&'static str>,
    pub schedule: LrSchedule,
    /// The schedule's last step.
    pub max_steps: u64,
    /// Stop here with a checkpoint (the schedule still spans `max_steps`).
    pub stop_at: Option<u64>,
    pub checkpoint_every: u64,
    pub validate: ValidateWhen,
    pub progress: bool,
    /// This process writes the run's files (log.csv, val.csv, checkpoints, loss.png) and
    /// validates: true but on the ranks other than 0 of a data-parallel run, which only
    /// compute their share of every step.
    pub writer: bool,
}

/// What a leg of the loop did.
#[derive(Clone, Debug, Default)]
pub struct LoopOutcome {
    pub first_step: u64,
    /// The step count at the end.
    pub steps: u64,
    /// The total loss of every step of this leg, in order.
    pub losses: Vec<f32>,
    pub stopped_by_user: bool,
    pub wall_seconds: f64,
    /// Training examples over the leg's wall time.
    pub examples_per_second: f64,
    pub best: f64,
}

/// Run `recipe` from step `step` (0, or the resumed checkpoint's) with the best score so
/// far `best`, until the schedule ends, `stop_at`, or Ctrl-C.
pub fn run_loop(
    recipe: &mut dyn Recipe,
    s: &LoopSettings,
    mut step: u64,
    mut best: f64,
) -> Result<LoopOutcome> {
    super::install_ctrlc();
    let stop = super::stop_requested();
    let run = s.run;
    let (mut log, mut val_log) = if s.writer {
        (
            Some(CsvLog::open(&run.log_csv(), &s.log_header, Some(step))?),
            Some(CsvLog::open(&run.val_csv(), &s.val_header, Some(step))?),
        )
    } else {
        (None, None)
    };
    let mut out = LoopOutcome {
        first_step: step,
        ..Default::default()
    };
    let started = Instant::now();
    let mut examples = 0usize;
    let bar = crate::bar::Bar::steps(s.progress && s.writer, s.max_steps, step);
    let plot = || {
        if !s.writer {
            return;
        }
        if let Err(e) =
            crate::render::plot::plot_log_csv(&run.log_csv(), &run.loss_png(), &[], true)
        {
            eprintln!("note: loss curve not written: {e}");
        }
    };
    let end = s.stop_at.map_or(s.max_steps, |e| e.min(s.max_steps));
    while step < end {
        if recipe.agree_stop(stop.load(Ordering::SeqCst))? {
            out.stopped_by_user = true;
            break;
        }
        let lr = s.schedule.at(step);
        let terms = recipe.compute(step, lr)?;
        check_finite(step + 1, &terms)?;
        let report = recipe.apply(step, lr)?;
        step += 1;
        examples += report.examples;
        let mut row = vec![step.to_string()];
        row.extend(report.row);
        if let Some(log) = &mut log {
            log.row(&row)?;
        }
        out.losses.push(terms.first().map_or(f32::NAN, |t| t.1));
        bar.set_position(step);
        bar.set_message(|| report.message);
        if s.writer && (step % s.checkpoint_every == 0 || step == s.max_steps || step == end) {
            recipe.save(run, step, best)?;
        }
        if let (Some(line), true) = (&report.epoch_done, s.writer) {
            bar.println(line);
            plot();
        }
        let validate_now = match s.validate {
            ValidateWhen::Every(n) => (n > 0 && step % n == 0) || step == s.max_steps,
            ValidateWhen::EpochEnd => report.epoch_done.is_some() || step == s.max_steps,
            ValidateWhen::Never => false,
        };
        if let (true, Some(val_log)) = (validate_now, &mut val_log) {
            if let Some(v) = recipe.validate(step)? {
                val_log.row(&v.row)?;
                bar.println(&v.message);
                if v.score.is_some_and(|score| score < best) {
                    best = v.score.unwrap_or(best);
                    recipe.save(run, step, best)?;
                    run.mark_best()?;
                }
            }
        }
    }
    if out.stopped_by_user && s.writer {
        recipe.save(run, step, best)?;
        eprintln!(
            "stopped at step {step}; checkpoint saved to {} (continue with --resume)",
            run.last().display()
        );
    }
    plot();
    bar.finish();
    out.steps = step;
    out.best = best;
    out.wall_seconds = started.elapsed().as_secs_f64();
    out.examples_per_second = examples as f64 / out.wall_seconds.max(1e-9);
    Ok(out)
}
