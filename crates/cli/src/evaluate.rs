//! `asor eval`: trained checkpoints closed-loop in the simulator, one
//! report per checkpoint (`OUT/<method>/…`) and a comparison table and
//! chart (`OUT/comparison.md`, `OUT/comparison.png`).

use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use asor_eval::{EvalConfig, EvalReport, comparison_chart_png, comparison_markdown, evaluate};
use asor_proto::TaskSpec;
use asor_world::Clutter;

use crate::policy::ModelPolicy;
use crate::train::CHECKPOINT_DIR;

/// What to run.
#[derive(Debug, Clone)]
pub struct EvalPlan {
    /// Tasks.
    pub tasks: Vec<TaskSpec>,
    /// Clutter conditions.
    pub clutter: Vec<Clutter>,
    /// Trials per cell.
    pub trials: usize,
    /// Seed.
    pub seed: u64,
    /// Trials per cell to record as `.rrd`.
    pub record: usize,
    /// Worker threads (0: all cores).
    pub threads: usize,
    /// Time limit per trial, simulated seconds.
    pub max_seconds: f32,
}

/// A run directory's checkpoint, or the checkpoint directory itself.
pub fn resolve_checkpoint(dir: &Path) -> Result<PathBuf> {
    for cand in [dir.join(CHECKPOINT_DIR), dir.to_owned()] {
        if cand.join(asor_model::checkpoint::CONFIG_FILE).is_file() {
            return Ok(cand);
        }
    }
    bail!(
        "{} holds no checkpoint (expected {} or {})",
        dir.display(),
        dir.join(CHECKPOINT_DIR).join("config.json").display(),
        dir.join("config.json").display()
    )
}

/// Evaluates every checkpoint and writes the reports under `out`.
pub fn run(
    dirs: &[PathBuf],
    plan: &EvalPlan,
    out: &Path,
    progress: &dyn Fn(usize, usize),
) -> Result<Vec<EvalReport>> {
    let cks = dirs
        .iter()
        .map(|d| resolve_checkpoint(d))
        .collect::<Result<Vec<_>>>()?;
    // Fail on a broken checkpoint before any trial runs.
    for ck in &cks {
        ModelPolicy::load(ck, false)?;
    }
    fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut reports = Vec::new();
    let total = cks.len() * plan.tasks.len() * plan.clutter.len() * plan.trials;
    for (i, ck) in cks.iter().enumerate() {
        let name = asor_model::checkpoint::read_config(ck)?.method.to_string();
        let sub = out.join(&name);
        let cfg = EvalConfig {
            tasks: plan.tasks.clone(),
            clutter: plan.clutter.clone(),
            trials: plan.trials,
            seed: plan.seed,
            max_seconds: plan.max_seconds,
            threads: plan.threads,
            rrd_dir: (plan.record > 0).then(|| sub.join("rrd")),
            rrd_trials: plan.record,
        };
        let viz = plan.record > 0;
        let done_before = i * plan.tasks.len() * plan.clutter.len() * plan.trials;
        let report = evaluate(&cfg, || ModelPolicy::load(ck, viz), &|d, _| {
            progress(done_before + d, total)
        })?;
        report.write_all(&sub)?;
        fs::write(sub.join("checkpoint.txt"), format!("{}\n", ck.display()))?;
        reports.push(report);
    }
    fs::write(out.join("comparison.md"), comparison_markdown(&reports))?;
    comparison_chart_png(&reports, 900, 420)
        .save(out.join("comparison.png"))
        .context("writing comparison.png")?;
    Ok(reports)
}
