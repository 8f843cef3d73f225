//! `asor replay`: a recorded run's inputs (or any episodic dataset of ours)
//! through another checkpoint. Each episode's frames go, in order, through
//! the checkpoint's three stages exactly as the services run them
//! ([`Runner::step`]: `attention_step` → `vision_step` → `motor_row`, batch
//! 1, the motor state reset at the start of every episode); its commands
//! are compared with the recorded ones, or with a second checkpoint's
//! (`--against`), per joint: mean, 95th percentile and maximum of the
//! absolute difference. Written: `replay.json`, `replay.md`, and
//! `replay.rrd` with the frames, the checkpoints' attention maps, masked
//! frames and reconstructions, and every command series per joint.
//!
//! The statistics are pure ([`diff_stats`], [`compare`]); the rest is I/O.
//! Nothing here reads a clock or draws a random number, so the same inputs
//! and checkpoints give the same `replay.json`, bit for bit.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use asor_augment::{Preprocess, chw_to_rgb};
use asor_data::Dataset;
use asor_model::{Runner, StepOutput, checkpoint};
use candle_core::Device;
use image::RgbImage;
use serde::Serialize;

use crate::evaluate::resolve_checkpoint;

/// The compared channels of a command row: the gripper flag and joints 1–5
/// (the row's seventh value is always 0).
pub const JOINTS: [&str; 6] = ["gripper", "joint1", "joint2", "joint3", "joint4", "joint5"];

/// The absolute differences of one joint over a set of steps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DiffStats {
    /// Mean.
    pub mean: f64,
    /// 95th percentile (nearest rank: the smallest value at least 95 % of
    /// the values do not exceed).
    pub p95: f64,
    /// Maximum.
    pub max: f64,
}

/// Mean, 95th percentile (nearest rank) and maximum of absolute
/// differences; all 0 for none.
pub fn diff_stats(abs: &[f64]) -> DiffStats {
    if abs.is_empty() {
        return DiffStats {
            mean: 0.0,
            p95: 0.0,
            max: 0.0,
        };
    }
    let mut v = abs.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    // Nearest rank: ceil(0.95 n), 1-based, in integers so no rounding
    // moves it.
    let rank = (95 * n).div_ceil(100).max(1);
    DiffStats {
        mean: v.iter().sum::<f64>() / n as f64,
        p95: v[rank - 1],
        max: v[n - 1],
    }
}

/// Per joint of [`JOINTS`], the statistics of `|new - reference|` over the
/// rows (paired in order; extra rows of either side are ignored). The
/// difference is taken in `f64`, where it is exact for `f32` values.
pub fn compare(new: &[[f32; 7]], reference: &[[f32; 7]]) -> [DiffStats; 6] {
    std::array::from_fn(|j| {
        let abs: Vec<f64> = new
            .iter()
            .zip(reference)
            .map(|(a, b)| (f64::from(a[j]) - f64::from(b[j])).abs())
            .collect();
        diff_stats(&abs)
    })
}

/// `asor replay`'s arguments.
#[derive(Debug, Clone)]
pub struct ReplayArgs {
    /// A run directory (its `inputs/`) or a dataset directory.
    pub run: PathBuf,
    /// The checkpoint to run.
    pub checkpoint: PathBuf,
    /// A second checkpoint to compare with instead of the recorded commands.
    pub against: Option<PathBuf>,
    /// Episode indices (in the dataset's order); all when empty.
    pub episodes: Vec<usize>,
    /// Every `stride`-th row of an episode, from its first (1: every row,
    /// as a recorded run's rows are the policy's steps; a demonstration's
    /// rows are 0.1 s apart, the policy's period is the checkpoint's
    /// `step_size` rows).
    pub stride: usize,
    /// Output directory.
    pub out: PathBuf,
}

/// One checkpoint's part of a replay.
struct Side {
    name: &'static str,
    runner: Runner,
    pre: Preprocess,
}

impl Side {
    fn load(name: &'static str, dir: &Path) -> Result<Side> {
        let ck = resolve_checkpoint(dir)?;
        let model = checkpoint::load(&ck, &Device::Cpu)
            .with_context(|| format!("loading the checkpoint {}", ck.display()))?;
        let size = model.config().size as u32;
        Ok(Side {
            name,
            runner: Runner::new(model),
            pre: Preprocess { size },
        })
    }

    /// One step on a frame as the attention service reads it: the frame
    /// (already at the camera's size for a recorded run) preprocessed to the
    /// model's side with no shift.
    fn step(&mut self, frame: &RgbImage) -> Result<StepOutput> {
        let chw = self.pre.chw(frame, (0, 0));
        Ok(self.runner.step(&chw)?)
    }
}

/// The dataset a replay reads: `RUN/inputs` when there is one, else `RUN`.
pub fn inputs_of(run: &Path) -> PathBuf {
    let inputs = run.join(asor_launch::inputs::INPUTS_DIR);
    if inputs.join(asor_data::manifest::MANIFEST_FILE).is_file() {
        inputs
    } else {
        run.to_owned()
    }
}

/// One joint's line of a report.
#[derive(Debug, Clone, Serialize)]
pub struct JointLine {
    /// The joint.
    pub joint: &'static str,
    /// Its statistics.
    #[serde(flatten)]
    pub stats: DiffStats,
}

fn lines(stats: [DiffStats; 6]) -> Vec<JointLine> {
    JOINTS
        .iter()
        .zip(stats)
        .map(|(&joint, stats)| JointLine { joint, stats })
        .collect()
}

/// One replayed episode.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeReport {
    /// Index in the dataset.
    pub index: usize,
    /// The episode's id.
    pub id: String,
    /// The task.
    pub task: String,
    /// Steps replayed.
    pub steps: usize,
    /// For a recorded run: whether the recorder holds every command the
    /// motor sent in the episode (`null` for other datasets).
    pub complete: Option<bool>,
    /// Per joint.
    pub joints: Vec<JointLine>,
}

/// What `replay.json` holds.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayReport {
    /// The dataset read.
    pub inputs: String,
    /// The checkpoint run.
    pub checkpoint: String,
    /// Every how many rows of an episode were replayed.
    pub stride: usize,
    /// What its commands are compared with: `recorded`, or a checkpoint.
    pub against: String,
    /// Steps over all episodes.
    pub steps: usize,
    /// Per joint over all steps.
    pub joints: Vec<JointLine>,
    /// Per episode.
    pub episodes: Vec<EpisodeReport>,
}

impl ReplayReport {
    /// The per-joint table (Markdown).
    pub fn table(&self) -> String {
        let mut s = String::new();
        let every = match self.stride {
            1 => String::new(),
            n => format!(", every {n}th row"),
        };
        let _ = writeln!(
            s,
            "{} vs {} on {} ({} steps, {} episodes{every}): |difference| per joint\n",
            self.checkpoint,
            self.against,
            self.inputs,
            self.steps,
            self.episodes.len()
        );
        let _ = writeln!(s, "| joint | mean | p95 | max |\n|---|---|---|---|");
        for l in &self.joints {
            let _ = writeln!(
                s,
                "| {} | {:.6} | {:.6} | {:.6} |",
                l.joint, l.stats.mean, l.stats.p95, l.stats.max
            );
        }
        s
    }

    /// `replay.md`: the table, then one line per episode.
    pub fn markdown(&self) -> String {
        let mut s = format!("# asor replay\n\n{}\n", self.table());
        let _ = writeln!(
            s,
            "| episode | task | steps | complete | mean over joints | max |\n|---|---|---|---|---|---|"
        );
        for e in &self.episodes {
            let n = e.joints.len().max(1) as f64;
            let mean = e.joints.iter().map(|l| l.stats.mean).sum::<f64>() / n;
            let max = e.joints.iter().map(|l| l.stats.max).fold(0.0, f64::max);
            let complete = e.complete.map_or("-".to_owned(), |c| c.to_string());
            let _ = writeln!(
                s,
                "| {} | {} | {} | {complete} | {mean:.6} | {max:.6} |",
                e.id, e.task, e.steps
            );
        }
        s
    }
}

/// The Rerun recording of a replay.
struct Recording {
    rec: rerun::RecordingStream,
}

impl Recording {
    fn create(path: &Path, sides: &[&str]) -> Result<Recording> {
        let rec = rerun::RecordingStreamBuilder::new(crate::rrd::APP_ID)
            .recording_id("asor-replay")
            .save(path)
            .with_context(|| format!("opening the Rerun recording {}", path.display()))?;
        for j in JOINTS {
            for who in sides.iter().copied().chain(["recorded"]) {
                rec.log_static(
                    format!("command/{j}/{who}"),
                    &rerun::SeriesLines::new()
                        .with_names([format!("{j} {who}")])
                        .with_widths([1.5]),
                )?;
            }
        }
        Ok(Recording { rec })
    }

    fn at(&self, step: i64, episode: i64, k: i64) {
        self.rec.set_time_sequence("step", step);
        self.rec.set_time_sequence("episode", episode);
        self.rec.set_time_sequence("frame", k);
    }

    fn task(&self, text: &str) -> Result<()> {
        Ok(self.rec.log("task", &rerun::TextDocument::new(text))?)
    }

    fn frame(&self, img: &RgbImage) -> Result<()> {
        Ok(self.rec.log(
            "frame",
            &rerun::Image::from_rgb24(img.as_raw().clone(), [img.width(), img.height()]),
        )?)
    }

    /// A checkpoint's pictures and command at the current time.
    fn side(&self, who: &str, s: usize, att_side: usize, out: &StepOutput) -> Result<()> {
        let rgb = |v: &[f32]| rerun::Image::from_rgb24(chw_to_rgb(v, s), [s as u32, s as u32]);
        if let Some(map) = &out.attention {
            let bytes: Vec<u8> = map
                .iter()
                .map(|v| (v.clamp(0.0, 1.0) * 255.0) as u8)
                .collect();
            let a = att_side as u32;
            self.rec.log(
                format!("{who}/attention"),
                &rerun::Image::from_l8(bytes, [a, a]),
            )?;
        }
        if let Some(m) = &out.masked {
            self.rec.log(format!("{who}/masked"), &rgb(m))?;
        }
        self.rec
            .log(format!("{who}/reconstruction"), &rgb(&out.reconstruction))?;
        self.commands(who, &out.row)
    }

    fn commands(&self, who: &str, row: &[f32; 7]) -> Result<()> {
        for (j, v) in JOINTS.iter().zip(row) {
            self.rec.log(
                format!("command/{j}/{who}"),
                &rerun::Scalars::single(f64::from(*v)),
            )?;
        }
        Ok(())
    }

    fn finish(self) -> Result<()> {
        self.rec
            .flush_blocking()
            .context("flushing the Rerun recording")
    }
}

/// Runs a replay and writes its files; returns the report.
pub fn run(a: &ReplayArgs) -> Result<ReplayReport> {
    let dir = inputs_of(&a.run);
    let ds = Dataset::open(&dir).with_context(|| {
        format!(
            "{}: no recorded inputs (RUN/inputs) and not a dataset",
            a.run.display()
        )
    })?;
    if ds.is_empty() {
        bail!("{} holds no episodes", dir.display());
    }
    let picked: Vec<usize> = if a.episodes.is_empty() {
        (0..ds.len()).collect()
    } else {
        a.episodes.clone()
    };
    if let Some(&bad) = picked.iter().find(|&&i| i >= ds.len()) {
        bail!(
            "--episodes: no episode {bad} ({} has {})",
            dir.display(),
            ds.len()
        );
    }
    let mut sides = vec![Side::load("new", &a.checkpoint)?];
    if let Some(old) = &a.against {
        sides.push(Side::load("old", old)?);
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let names: Vec<&str> = sides.iter().map(|s| s.name).collect();
    let rec = Recording::create(&a.out.join("replay.rrd"), &names)?;

    let (mut all_new, mut all_ref) = (Vec::new(), Vec::new());
    let mut episodes = Vec::new();
    let mut step = 0i64;
    for &i in &picked {
        let ep = &ds.episodes()[i];
        let meta = ep.meta();
        for s in &mut sides {
            s.runner.reset(meta.task)?;
        }
        rec.at(step, i as i64, 0);
        rec.task(&format!("episode {} ({}): {}", meta.id, i, meta.sentence))?;
        let (mut new_rows, mut ref_rows) = (Vec::new(), Vec::new());
        for (k, recorded) in ep.steps().iter().enumerate().step_by(a.stride.max(1)) {
            let img = ep.frame(k)?;
            rec.at(step, i as i64, k as i64);
            rec.frame(&img)?;
            let recorded = recorded.targets();
            rec.commands("recorded", &recorded)?;
            let mut rows = Vec::with_capacity(sides.len());
            for s in &mut sides {
                let out = s.step(&img).with_context(|| {
                    format!("episode {}, step {k}: the {} checkpoint", meta.id, s.name)
                })?;
                let cfg = s.runner.model().config();
                rec.side(s.name, cfg.size, cfg.att_side(), &out)?;
                rows.push(out.row);
            }
            new_rows.push(rows[0]);
            ref_rows.push(rows.get(1).copied().unwrap_or(recorded));
            step += 1;
        }
        episodes.push(EpisodeReport {
            index: i,
            id: meta.id.clone(),
            task: meta.sentence.clone(),
            steps: new_rows.len(),
            complete: meta.extra.get("complete").and_then(|v| v.as_bool()),
            joints: lines(compare(&new_rows, &ref_rows)),
        });
        all_new.extend(new_rows);
        all_ref.extend(ref_rows);
    }
    rec.finish()?;
    let report = ReplayReport {
        inputs: dir.display().to_string(),
        checkpoint: a.checkpoint.display().to_string(),
        stride: a.stride.max(1),
        against: a
            .against
            .as_ref()
            .map_or("recorded".to_owned(), |p| p.display().to_string()),
        steps: all_new.len(),
        joints: lines(compare(&all_new, &all_ref)),
        episodes,
    };
    let json = a.out.join("replay.json");
    std::fs::write(&json, serde_json::to_string_pretty(&report)? + "\n")
        .with_context(|| format!("writing {}", json.display()))?;
    let md = a.out.join("replay.md");
    std::fs::write(&md, report.markdown()).with_context(|| format!("writing {}", md.display()))?;
    for e in &episodes_incomplete(&report) {
        tracing::warn!(
            episode = %e,
            "the recorder missed commands of this episode: the replayed motor state differs from the pipeline's after the gap"
        );
    }
    Ok(report)
}

fn episodes_incomplete(r: &ReplayReport) -> Vec<String> {
    r.episodes
        .iter()
        .filter(|e| e.complete == Some(false))
        .map(|e| e.id.clone())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn statistics_of_absolute_differences() {
        // 1..=20: mean 10.5, nearest-rank p95 the 19th value, max 20.
        let v: Vec<f64> = (1..=20).rev().map(f64::from).collect();
        let s = diff_stats(&v);
        assert_eq!((s.mean, s.p95, s.max), (10.5, 19.0, 20.0));
        // One value: it is every statistic.
        let s = diff_stats(&[0.25]);
        assert_eq!((s.mean, s.p95, s.max), (0.25, 0.25, 0.25));
        // 100 values: the 95th.
        let v: Vec<f64> = (0..100).map(f64::from).collect();
        assert_eq!(diff_stats(&v).p95, 94.0);
        // None: zeros.
        assert_eq!(diff_stats(&[]).max, 0.0);
    }

    #[test]
    fn per_joint_differences_of_command_rows() {
        let a = [
            [1.0, 0.5, 0.5, 0.5, 0.5, 0.5, 0.0],
            [0.0, 0.5, 0.5, 0.5, 0.5, 0.5, 0.0],
        ];
        let mut b = a;
        b[0][2] = 0.25;
        b[1][2] = 0.75;
        b[1][0] = 1.0;
        let s = compare(&a, &b);
        assert_eq!(
            s[0],
            DiffStats {
                mean: 0.5,
                p95: 1.0,
                max: 1.0
            }
        );
        assert_eq!(
            s[2],
            DiffStats {
                mean: 0.25,
                p95: 0.25,
                max: 0.25
            }
        );
        for j in [1, 3, 4, 5] {
            assert_eq!(s[j].max, 0.0, "joint {j}");
        }
        // Against itself: all zero.
        assert!(compare(&a, &a).iter().all(|s| s.max == 0.0));
        // The difference is exact: f32 neighbours differ by one ulp.
        let x = 0.7f32;
        let y = f32::from_bits(x.to_bits() + 1);
        let mut c = a;
        c[0][1] = x;
        let mut d = a;
        d[0][1] = y;
        assert_eq!(compare(&c, &d)[1].max, f64::from(y) - f64::from(x));
    }
}
