//! `asor eval`: trained checkpoints closed-loop in the simulator, one
//! report per checkpoint (`OUT/<method>/…`) and a comparison table and
//! chart (`OUT/comparison.md`, `OUT/comparison.png`).

use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use asor_eval::{
    EvalConfig, EvalReport, comparison_chart_png, comparison_markdown, evaluate_batched,
};
use asor_proto::TaskSpec;
use asor_world::Clutter;

use asor_model::{CALIBRATION_FILE, Calibration};

use crate::policy::{CameraFault, GateSpec, ModelPolicy};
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
    /// The confidence gate's (threshold, commands in a row), if applied.
    pub gate: Option<(f32, u32)>,
    /// What the camera shows the policy.
    pub fault: CameraFault,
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
    // Before any thread exists: candle's ops on the workers' own threads.
    let set = crate::policy::candle_inline();
    if !set.is_empty() {
        tracing::debug!(
            "set {} to 1 (candle on the workers' threads)",
            set.join(", ")
        );
    }
    let cks = dirs
        .iter()
        .map(|d| resolve_checkpoint(d))
        .collect::<Result<Vec<_>>>()?;
    // Fail on a broken checkpoint (or a missing calibration) before any
    // trial runs.
    let mut gates = Vec::new();
    for ck in &cks {
        ModelPolicy::load(ck, false)?;
        gates.push(match plan.gate {
            Some((min, frames)) => {
                let Some(calibration) = Calibration::load(ck)? else {
                    bail!(
                        "{} has no {CALIBRATION_FILE}: run `asor calibrate --checkpoint {}` first",
                        ck.display(),
                        ck.display()
                    );
                };
                Some(GateSpec {
                    calibration,
                    min,
                    frames,
                })
            }
            None => None,
        });
    }
    fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut reports = Vec::new();
    let total = cks.len() * plan.tasks.len() * plan.clutter.len() * plan.trials;
    let methods = cks
        .iter()
        .map(|ck| Ok(asor_model::checkpoint::read_config(ck)?.method.to_string()))
        .collect::<Result<Vec<_>>>()?;
    let names = report_names(&cks, &methods);
    for (i, ((ck, name), gate)) in cks.iter().zip(&names).zip(&gates).enumerate() {
        let sub = out.join(name);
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
        let load = || {
            let p = ModelPolicy::load(ck, viz)?.with_fault(plan.fault);
            Ok(match gate {
                Some(g) => p.with_gate(g.clone()),
                None => p,
            })
        };
        let mut report = evaluate_batched(&cfg, load, &|d, _| progress(done_before + d, total))?;
        report.policy.clone_from(name);
        report.write_all(&sub)?;
        fs::write(sub.join("checkpoint.txt"), format!("{}\n", ck.display()))?;
        reports.push(report);
    }
    write_comparison(&reports, out)?;
    Ok(reports)
}

/// Each checkpoint's name in the reports: its method, or, where several
/// checkpoints share a method, `{method}-{run}` (the run directory's name),
/// so no report overwrites another's and the paired table tells them apart.
fn report_names(cks: &[PathBuf], methods: &[String]) -> Vec<String> {
    methods
        .iter()
        .zip(cks)
        .map(|(m, ck)| {
            if methods.iter().filter(|o| *o == m).count() == 1 {
                return m.clone();
            }
            let run = if ck.file_name().is_some_and(|n| n == CHECKPOINT_DIR) {
                ck.parent().unwrap_or(ck)
            } else {
                ck
            };
            let run = run
                .file_name()
                .map_or_else(|| "run".into(), |n| n.to_string_lossy().into_owned());
            format!("{m}-{run}")
        })
        .collect()
}

fn write_comparison(reports: &[EvalReport], out: &Path) -> Result<()> {
    fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut md = comparison_markdown(reports);
    md.push_str(&paired_markdown(reports));
    fs::write(out.join("comparison.md"), md)?;
    comparison_chart_png(reports, 900, 420)
        .save(out.join("comparison.png"))
        .context("writing comparison.png")?;
    Ok(())
}

/// Reads finished evaluations (`report.json` in each directory) and writes
/// their comparison.
pub fn compare(dirs: &[PathBuf], out: &Path) -> Result<()> {
    let mut reports = Vec::new();
    for d in dirs {
        let path = d.join("report.json");
        let text =
            fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        let r: EvalReport =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        reports.push(r);
    }
    write_comparison(&reports, out)
}

/// Trials are seeded by (seed, task, clutter, trial), so two reports with
/// the same configuration saw the same scenes: the paired table counts the
/// scenes only one method solved, with McNemar's exact two-sided p-value.
fn paired_markdown(reports: &[EvalReport]) -> String {
    let mut md = String::new();
    for (i, a) in reports.iter().enumerate() {
        for b in &reports[i + 1..] {
            if a.config.tasks != b.config.tasks
                || a.config.clutter != b.config.clutter
                || a.config.trials != b.config.trials
                || a.config.seed != b.config.seed
            {
                continue;
            }
            if md.is_empty() {
                md.push_str("\n## Paired comparison (same scenes)\n\n| clutter | pair | both | only first | only second | neither | McNemar p |\n|---|---|---|---|---|---|---|\n");
            }
            for clutter in a.overall.iter().map(|(c, _)| c.clone()) {
                let (mut both, mut only_a, mut only_b, mut neither) = (0, 0, 0, 0);
                for (ta, tb) in a.trials.iter().zip(&b.trials) {
                    if ta.clutter != clutter || ta.seed != tb.seed {
                        continue;
                    }
                    match (ta.success, tb.success) {
                        (true, true) => both += 1,
                        (true, false) => only_a += 1,
                        (false, true) => only_b += 1,
                        (false, false) => neither += 1,
                    }
                }
                md.push_str(&format!(
                    "| {clutter} | {} vs {} | {both} | {only_a} | {only_b} | {neither} | {:.3} |\n",
                    a.policy,
                    b.policy,
                    mcnemar_exact(only_a, only_b)
                ));
            }
        }
    }
    md
}

/// Exact two-sided McNemar p-value: a binomial test of `b` against `b + c` at 1/2.
pub fn mcnemar_exact(b: usize, c: usize) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    let k = b.min(c);
    // P(X <= k) for X ~ Bin(n, 1/2), in logs for large n.
    let ln_half_n = -(n as f64) * std::f64::consts::LN_2;
    let mut ln_c = 0.0f64; // ln C(n, 0)
    let mut tail = 0.0;
    for i in 0..=k {
        if i > 0 {
            ln_c += ((n - i + 1) as f64).ln() - (i as f64).ln();
        }
        tail += (ln_c + ln_half_n).exp();
    }
    (2.0 * tail).min(1.0)
}

#[cfg(test)]
mod tests {
    use super::{mcnemar_exact, report_names};
    use std::path::PathBuf;

    #[test]
    fn checkpoints_of_one_method_get_their_run_names() {
        let cks: Vec<PathBuf> = ["runs/L-na/checkpoint", "models/na3x", "runs/J11/checkpoint"]
            .iter()
            .map(PathBuf::from)
            .collect();
        let methods = ["no-attention", "no-attention", "asor-ea"].map(String::from);
        assert_eq!(
            report_names(&cks, &methods),
            ["no-attention-L-na", "no-attention-na3x", "asor-ea"]
        );
    }

    #[test]
    fn mcnemar_matches_binomial_tails() {
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        // n = 10, k = 1: 2 · (1 + 10) / 1024.
        assert!((mcnemar_exact(1, 9) - 22.0 / 1024.0).abs() < 1e-12);
        assert!((mcnemar_exact(9, 1) - 22.0 / 1024.0).abs() < 1e-12);
        assert_eq!(mcnemar_exact(5, 5), 1.0);
    }
}
