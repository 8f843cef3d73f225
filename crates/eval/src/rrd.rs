//! Per-trial Rerun recordings: the policy's input frame, its pictures, its
//! commands as time series, the task and the outcome, on a `step` timeline
//! (control steps of 0.1 s). Written to a file, never streamed to a viewer.

use crate::{EvalError, PolicyAction, TrialResult};
use asor_world::Outcome;
use image::RgbImage;
use std::path::{Path, PathBuf};

/// Application id of every recording this project writes (as `asor-cli`'s).
pub const APP_ID: &str = "asor";

/// The command channels logged under `/command/…`: the row's open flag and joints 1–5.
pub const COMMANDS: [&str; 6] = ["gripper", "joint1", "joint2", "joint3", "joint4", "joint5"];

/// A recording of one trial, saved to an `.rrd` file.
pub struct TrialRecorder {
    rec: rerun::RecordingStream,
    path: PathBuf,
}

impl TrialRecorder {
    /// Creates the recording at `path` (parent directories too).
    pub fn create(path: &Path, recording_id: &str) -> Result<TrialRecorder, EvalError> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|source| EvalError::Io {
                path: dir.to_owned(),
                source,
            })?;
        }
        let err = |e: &dyn std::fmt::Display| EvalError::Rerun {
            path: path.to_owned(),
            message: e.to_string(),
        };
        let rec = rerun::RecordingStreamBuilder::new(APP_ID)
            .recording_id(recording_id)
            .save(path)
            .map_err(|e| err(&e))?;
        let me = TrialRecorder {
            rec,
            path: path.to_owned(),
        };
        for name in COMMANDS {
            me.rec
                .log_static(
                    format!("command/{name}"),
                    &rerun::SeriesLines::new()
                        .with_names([name])
                        .with_widths([1.5]),
                )
                .map_err(|e| me.err(&e))?;
        }
        for name in ["lift_m", "dx_m"] {
            me.rec
                .log_static(
                    format!("state/{name}"),
                    &rerun::SeriesLines::new().with_names([name]),
                )
                .map_err(|e| me.err(&e))?;
        }
        Ok(me)
    }

    fn err(&self, e: &dyn std::fmt::Display) -> EvalError {
        EvalError::Rerun {
            path: self.path.clone(),
            message: e.to_string(),
        }
    }

    /// Logs the task text at step 0.
    pub fn log_task(&mut self, text: &str) -> Result<(), EvalError> {
        self.rec.set_time_sequence("step", 0);
        self.rec
            .log("task", &rerun::TextDocument::new(text))
            .map_err(|e| self.err(&e))
    }

    /// Logs one policy step at control step `step`: the frame the policy saw,
    /// its pictures, its command row and the target's state.
    pub fn log_step(
        &mut self,
        step: u32,
        frame: &RgbImage,
        action: &PolicyAction,
        outcome: &Outcome,
    ) -> Result<(), EvalError> {
        let rec = &self.rec;
        rec.set_time_sequence("step", i64::from(step));
        let rgb = |img: &RgbImage| {
            rerun::Image::from_rgb24(img.as_raw().clone(), [img.width(), img.height()])
        };
        rec.log("camera/rgb", &rgb(frame))
            .map_err(|e| self.err(&e))?;
        if let Some(a) = &action.viz.attention {
            rec.log(
                "policy/attention",
                &rerun::Image::from_l8(a.as_raw().clone(), [a.width(), a.height()]),
            )
            .map_err(|e| self.err(&e))?;
        }
        if let Some(m) = &action.viz.masked {
            rec.log("policy/masked", &rgb(m))
                .map_err(|e| self.err(&e))?;
        }
        if let Some(r) = &action.viz.reconstruction {
            rec.log("policy/reconstruction", &rgb(r))
                .map_err(|e| self.err(&e))?;
        }
        for (name, v) in COMMANDS.iter().zip(action.row) {
            rec.log(
                format!("command/{name}"),
                &rerun::Scalars::single(f64::from(v)),
            )
            .map_err(|e| self.err(&e))?;
        }
        for (name, v) in [("lift_m", outcome.lift), ("dx_m", outcome.dx)] {
            rec.log(
                format!("state/{name}"),
                &rerun::Scalars::single(f64::from(v)),
            )
            .map_err(|e| self.err(&e))?;
        }
        Ok(())
    }

    /// Logs the trial's result as text at control step `step`.
    pub fn log_outcome(&mut self, step: u32, r: &TrialResult) -> Result<(), EvalError> {
        self.rec.set_time_sequence("step", i64::from(step));
        let text = format!(
            "{}: {} after {:.1} s (lift {:.3} m, dx {:.3} m, held {}, {} of {} commands rejected, tool travel {:.3} m)",
            if r.success { "SUCCESS" } else { "FAILURE" },
            r.reason,
            r.seconds,
            r.lift_m,
            r.dx_m,
            r.held,
            r.rejected_commands,
            r.policy_steps,
            r.tool_travel_m
        );
        self.rec
            .log("outcome", &rerun::TextDocument::new(text))
            .map_err(|e| self.err(&e))
    }

    /// Flushes everything to disk and closes the file.
    pub fn finish(self) -> Result<(), EvalError> {
        self.rec.flush_blocking().map_err(|e| self.err(&e))
    }
}
