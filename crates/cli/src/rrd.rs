//! Rerun recordings of datasets: the camera frame, the joint commands as
//! time series and the task as text, on a `frame` timeline (global across
//! episodes) plus `episode` and `sim_time`.

use anyhow::{Context, Result};
use asor_data::{Dataset, Step};
use image::RgbImage;
use std::path::Path;

/// Application id of every recording this project writes.
pub const APP_ID: &str = "asor";

/// Names of the seven recorded command channels, as in the CSV.
pub const CHANNELS: [&str; 7] = [
    "gripper", "joint1", "joint2", "joint3", "joint4", "joint5", "joint6",
];

/// A recording stream writing to an `.rrd` file.
pub struct Recording {
    rec: rerun::RecordingStream,
    frame: i64,
}

impl Recording {
    /// Creates `path` (parent directories too).
    pub fn create(path: &Path, recording_id: &str) -> Result<Recording> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        let rec = rerun::RecordingStreamBuilder::new(APP_ID)
            .recording_id(recording_id)
            .save(path)
            .with_context(|| format!("opening the Rerun recording {}", path.display()))?;
        for name in CHANNELS {
            rec.log_static(
                format!("command/{name}"),
                &rerun::SeriesLines::new()
                    .with_names([name])
                    .with_widths([1.5]),
            )?;
        }
        Ok(Recording { rec, frame: 0 })
    }

    /// Logs one step of an episode.
    pub fn log_step(
        &mut self,
        episode: i64,
        image: &RgbImage,
        step: &Step,
        period_s: f64,
        k: usize,
    ) -> Result<()> {
        let rec = &self.rec;
        rec.set_time_sequence("frame", self.frame);
        rec.set_time_sequence("episode", episode);
        rec.set_duration_secs("sim_time", period_s * k as f64);
        rec.log(
            "camera/rgb",
            &rerun::Image::from_rgb24(image.as_raw().clone(), [image.width(), image.height()]),
        )?;
        for (name, v) in CHANNELS.iter().zip(step.targets()) {
            rec.log(
                format!("command/{name}"),
                &rerun::Scalars::single(f64::from(v)),
            )?;
        }
        self.frame += 1;
        Ok(())
    }

    /// Logs the task text at the current time.
    pub fn log_task(&mut self, episode: i64, text: &str) -> Result<()> {
        self.rec.set_time_sequence("frame", self.frame);
        self.rec.set_time_sequence("episode", episode);
        self.rec.log("task", &rerun::TextDocument::new(text))?;
        Ok(())
    }

    /// Flushes everything to disk.
    pub fn finish(self) -> Result<()> {
        self.rec
            .flush_blocking()
            .context("flushing the Rerun recording")?;
        Ok(())
    }
}

/// Writes the first `max_episodes` episodes of each dataset to one recording at `out`.
pub fn view_datasets(data: &[&Path], out: &Path, max_episodes: usize) -> Result<usize> {
    let id = data
        .iter()
        .map(|d| d.display().to_string())
        .collect::<Vec<_>>()
        .join("+");
    let mut rec = Recording::create(out, &format!("datasets-{id}"))?;
    let mut n = 0;
    for dir in data {
        let ds = Dataset::open(dir)?;
        for ep in ds.episodes().iter().take(max_episodes) {
            let meta = ep.meta();
            rec.log_task(
                n as i64,
                &format!(
                    "{}: episode {}: {} (distractors {}, success {:?}, seed {})",
                    dir.display(),
                    meta.id,
                    meta.sentence,
                    meta.clutter,
                    meta.success,
                    meta.seed
                ),
            )?;
            for (k, step) in ep.steps().iter().enumerate() {
                let img = ep.frame(k)?;
                rec.log_step(n as i64, &img, step, meta.step_period_s, k)?;
            }
            n += 1;
        }
    }
    rec.finish()?;
    Ok(n)
}
