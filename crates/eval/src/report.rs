//! Reports: Markdown tables, CSV, JSON and the files of an evaluation.

use crate::{EvalError, EvalReport, Tally};
use std::fmt::Write as _;
use std::path::Path;

/// `k/n`, the rate and the Wilson interval, e.g. `9/10 · 90 % [60–98]`.
fn cell_text(successes: usize, trials: usize, rate: f64, ci: (f64, f64)) -> String {
    format!(
        "{successes}/{trials} · {:.0} % [{:.0}–{:.0}]",
        100.0 * rate,
        100.0 * ci.0,
        100.0 * ci.1
    )
}

fn tally_text(t: &Tally) -> String {
    cell_text(t.successes, t.trials, t.rate, t.wilson95)
}

/// Quotes a CSV field when it needs it (RFC 4180).
fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_owned()
    }
}

/// Header of [`EvalReport::csv`].
pub const TRIALS_HEADER: &str = "policy,task,sentence,clutter,clutter_count,trial,seed,success,seconds,reason,rejected_commands,policy_steps,tool_travel_m,lift_m,dx_m,held,gate_held_steps,low_confidence_steps";

/// Header of [`EvalReport::cells_csv`].
pub const CELLS_HEADER: &str =
    "policy,task,clutter,successes,trials,rate,wilson95_low,wilson95_high";

impl EvalReport {
    /// The results as Markdown: the run's parameters, a task × clutter table
    /// (successes/trials, rate, Wilson 95 % interval) with an overall row,
    /// and why the failures ended.
    pub fn markdown(&self) -> String {
        let c = &self.config;
        let mut s = format!("# Evaluation: {}\n\n", self.policy);
        let _ = writeln!(
            s,
            "- seed {}, {} trials per cell, {} tasks × {} clutter conditions = {} trials",
            c.seed,
            c.trials,
            c.tasks.len(),
            c.clutter.len(),
            self.trials.len()
        );
        let _ = writeln!(
            s,
            "- time limit {:.0} s simulated; policy input {}², a policy step every {} control steps ({:.1} s)",
            c.max_seconds,
            self.input_size,
            self.period_steps,
            0.1 * f64::from(self.period_steps)
        );
        let _ = writeln!(
            s,
            "- wall time {:.1} s on {} threads; simulator `{}`",
            self.wall_seconds,
            if c.threads == 0 {
                "all".to_owned()
            } else {
                c.threads.to_string()
            },
            self.simulator
        );
        s += "- cells: successes/trials · rate [Wilson 95 % interval, %]\n\n";
        s += "| task |";
        for (name, _) in &self.overall {
            let _ = write!(s, " clutter {name} |");
        }
        s += "\n|---|";
        s += &"---|".repeat(self.overall.len());
        s += "\n";
        for task in &c.tasks {
            let _ = write!(s, "| {task} |");
            for (name, _) in &self.overall {
                match self
                    .cells
                    .iter()
                    .find(|x| x.task == *task && x.clutter == *name)
                {
                    Some(x) => {
                        let _ = write!(
                            s,
                            " {} |",
                            cell_text(x.successes, x.trials, x.rate, x.wilson95)
                        );
                    }
                    None => s += " – |",
                }
            }
            s += "\n";
        }
        s += "| **overall** |";
        for (_, t) in &self.overall {
            let _ = write!(s, " **{}** |", tally_text(t));
        }
        s += "\n";
        let mut reasons: Vec<(String, usize)> = Vec::new();
        for t in self.trials.iter().filter(|t| !t.success) {
            match reasons.iter_mut().find(|(r, _)| *r == t.reason) {
                Some(r) => r.1 += 1,
                None => reasons.push((t.reason.clone(), 1)),
            }
        }
        let rejected: u64 = self.trials.iter().map(|t| t.rejected_commands).sum();
        let steps: u64 = self.trials.iter().map(|t| t.policy_steps).sum();
        let _ = writeln!(
            s,
            "\nFailures: {}; rejected commands: {rejected} of {steps}.",
            if reasons.is_empty() {
                "none".to_owned()
            } else {
                reasons
                    .iter()
                    .map(|(r, n)| format!("{n} {r}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            }
        );
        let succ: Vec<f32> = self
            .trials
            .iter()
            .filter(|t| t.success)
            .map(|t| t.seconds)
            .collect();
        if !succ.is_empty() {
            let _ = writeln!(
                s,
                "Mean time to success: {:.1} s (simulated).",
                succ.iter().sum::<f32>() / succ.len() as f32
            );
        }
        s
    }

    /// One CSV row per trial under [`TRIALS_HEADER`] (the `trials.csv` file).
    pub fn csv(&self) -> String {
        let mut s = String::from(TRIALS_HEADER);
        s.push('\n');
        for t in &self.trials {
            let _ = writeln!(
                s,
                "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
                csv_field(&self.policy),
                t.task.slug(),
                csv_field(&t.task.to_string()),
                csv_field(&t.clutter),
                t.clutter_count,
                t.trial,
                t.seed,
                t.success,
                t.seconds,
                csv_field(&t.reason),
                t.rejected_commands,
                t.policy_steps,
                t.tool_travel_m,
                t.lift_m,
                t.dx_m,
                t.held,
                t.gate_held_steps,
                t.low_confidence_steps
            );
        }
        s
    }

    /// One CSV row per cell under [`CELLS_HEADER`], then one per clutter
    /// condition with task `all` (the `cells.csv` file).
    pub fn cells_csv(&self) -> String {
        let mut s = String::from(CELLS_HEADER);
        s.push('\n');
        let p = csv_field(&self.policy);
        for c in &self.cells {
            let _ = writeln!(
                s,
                "{p},{},{},{},{},{},{},{}",
                c.task.slug(),
                csv_field(&c.clutter),
                c.successes,
                c.trials,
                c.rate,
                c.wilson95.0,
                c.wilson95.1
            );
        }
        for (name, t) in &self.overall {
            let _ = writeln!(
                s,
                "{p},all,{},{},{},{},{},{}",
                csv_field(name),
                t.successes,
                t.trials,
                t.rate,
                t.wilson95.0,
                t.wilson95.1
            );
        }
        s
    }

    /// The whole report as JSON (reads back with `serde_json::from_value::<EvalReport>`).
    pub fn json(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or(serde_json::Value::Null)
    }

    /// Writes `results.md`, `trials.csv`, `cells.csv`, `report.json` and
    /// `success.png` (900 × 540) into `dir`, creating it.
    pub fn write_all(&self, dir: &Path) -> Result<(), EvalError> {
        let io = |path: &Path| {
            let path = path.to_owned();
            move |source| EvalError::Io { path, source }
        };
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let json = serde_json::to_string_pretty(&self.json()).unwrap_or_default() + "\n";
        for (name, text) in [
            ("results.md", self.markdown()),
            ("trials.csv", self.csv()),
            ("cells.csv", self.cells_csv()),
            ("report.json", json),
        ] {
            let path = dir.join(name);
            std::fs::write(&path, text).map_err(io(&path))?;
        }
        let path = dir.join("success.png");
        self.chart_png(900, 540)
            .save(&path)
            .map_err(|e| EvalError::Image {
                path: path.clone(),
                message: e.to_string(),
            })
    }
}

/// One Markdown table comparing several reports: a row per method (report),
/// a column per clutter condition (in order of first appearance), each cell
/// the rate pooled over that report's tasks with its Wilson 95 % interval;
/// then the same per task.
pub fn comparison_markdown(reports: &[EvalReport]) -> String {
    let mut conditions: Vec<String> = Vec::new();
    for r in reports {
        for (c, _) in &r.overall {
            if !conditions.contains(c) {
                conditions.push(c.clone());
            }
        }
    }
    let header = |first: &str| {
        let mut s = format!("| {first} |");
        for c in &conditions {
            let _ = write!(s, " clutter {c} |");
        }
        s += "\n|---|";
        s += &"---|".repeat(conditions.len());
        s + "\n"
    };
    let mut s = String::from("## Success rate by method (all tasks pooled)\n\n");
    s += "Cells: successes/trials · rate [Wilson 95 % interval, %].\n\n";
    s += &header("method");
    for r in reports {
        let _ = write!(
            s,
            "| {} ({} tasks, {} trials/cell, seed {}) |",
            r.policy,
            r.config.tasks.len(),
            r.config.trials,
            r.config.seed
        );
        for c in &conditions {
            match r.overall.iter().find(|(n, _)| n == c) {
                Some((_, t)) => {
                    let _ = write!(s, " {} |", tally_text(t));
                }
                None => s += " – |",
            }
        }
        s += "\n";
    }
    let mut tasks = Vec::new();
    for r in reports {
        for t in &r.config.tasks {
            if !tasks.contains(t) {
                tasks.push(*t);
            }
        }
    }
    s += "\n## Per task\n\n";
    s += &header("task / method");
    for task in &tasks {
        for r in reports {
            if !r.config.tasks.contains(task) {
                continue;
            }
            let _ = write!(s, "| {task} / {} |", r.policy);
            for c in &conditions {
                match r.cells.iter().find(|x| x.task == *task && x.clutter == *c) {
                    Some(x) => {
                        let _ = write!(
                            s,
                            " {} |",
                            cell_text(x.successes, x.trials, x.rate, x.wilson95)
                        );
                    }
                    None => s += " – |",
                }
            }
            s += "\n";
        }
    }
    s
}
