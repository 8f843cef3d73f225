//! `asor sim expert`: the scripted expert's success rate per task and clutter
//! level, without rendering.

use asor_proto::TaskSpec;
use asor_world::expert::{Expert, run_episode};
use asor_world::{Clutter, SceneSpec, Sim, SimConfig};
use std::time::Duration;

/// Success counts of one task in one condition.
#[derive(Debug, Clone, PartialEq)]
pub struct Cell {
    /// The task.
    pub task: TaskSpec,
    /// The clutter level.
    pub clutter: Clutter,
    /// Episodes run.
    pub trials: usize,
    /// Episodes that met the success rule.
    pub successes: usize,
    /// Mean simulated episode length in seconds.
    pub mean_seconds: f32,
    /// Seeds of the failures, for replay.
    pub failed_seeds: Vec<u64>,
}

/// Seed of episode `i` of `task` at a clutter level, shared with the recorder
/// so that a failure seen here can be re-recorded and viewed.
pub fn episode_seed(base: u64, task: &TaskSpec, clutter: Clutter, i: usize) -> u64 {
    let t = TaskSpec::PAPER.iter().position(|p| p == task).unwrap_or(99) as u64;
    base.wrapping_mul(1_000_003)
        .wrapping_add(t * 100_000 + u64::from(clutter.max) * 10_000 + i as u64)
}

/// Runs `episodes` seeded episodes of `task` at `clutter`.
pub fn check(task: TaskSpec, clutter: Clutter, episodes: usize, seed: u64) -> anyhow::Result<Cell> {
    let mut cell = Cell {
        task,
        clutter,
        trials: 0,
        successes: 0,
        mean_seconds: 0.0,
        failed_seeds: Vec::new(),
    };
    let mut total = 0.0;
    for i in 0..episodes {
        let s = episode_seed(seed, &task, clutter, i);
        let spec = SceneSpec::for_task(task, clutter, s)?;
        let mut sim = Sim::new(&spec, SimConfig::default());
        let mut expert = Expert::new(task, s);
        let out = run_episode(&mut sim, &mut expert, |_, _| {});
        cell.trials += 1;
        total += out.time;
        if out.success {
            cell.successes += 1;
        } else {
            cell.failed_seeds.push(s);
        }
    }
    cell.mean_seconds = total / cell.trials.max(1) as f32;
    Ok(cell)
}

/// Formats cells as a Markdown table.
pub fn table(cells: &[Cell], elapsed: Duration) -> String {
    let mut s = String::from(
        "| task | clutter | success | trials | rate | mean episode (s) |\n|---|---|---|---|---|---|\n",
    );
    for c in cells {
        s += &format!(
            "| {} | {} | {} | {} | {:.1} % | {:.1} |\n",
            c.task,
            c.clutter,
            c.successes,
            c.trials,
            100.0 * c.successes as f32 / c.trials.max(1) as f32,
            c.mean_seconds
        );
    }
    let (n, k): (usize, usize) = cells
        .iter()
        .fold((0, 0), |(n, k), c| (n + c.trials, k + c.successes));
    s += &format!(
        "\noverall: {k}/{n} ({:.1} %), {:.1} s wall\n",
        100.0 * k as f32 / n.max(1) as f32,
        elapsed.as_secs_f32()
    );
    s
}
