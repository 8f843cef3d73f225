//! The input recorder's shell: a task on the launcher's node that feeds the
//! pure [`Recorder`] from the bus, and a thread that writes its rows as an
//! `asor-data` dataset, `RUN/inputs/episodes/<id>/{episode.json, steps.csv,
//! camera-1/*.png}`, one episode per pipeline episode, one row per frame
//! the policy read (`augmentor/frame`, the attention stage's input, at the
//! camera's size) with the command it was answered with (`motor/command`).
//! `asor replay` reads it.
//!
//! It never holds up the pipeline: frames and commands come through
//! [`Node::recent`] subscribers, whose callback on Zenoh's thread only moves
//! bytes into a bounded slot (the newest 16 unread), so a recorder that
//! falls behind loses the oldest messages (the gaps in their sequence
//! numbers are counted) and never blocks a link. The
//! disk is the writer thread's; the bus task waits for it, never the other
//! way round. Tasks and the simulator's episode reports are rare and come
//! reliably.

use crate::recorder::{Closed, Counts, Event, Recorder, Row};
use anyhow::{Context, Result};
use asor_data::{DatasetKind, DatasetWriter, EpisodeMeta, ManifestHeader, Step};
use asor_proto::keys;
use asor_runtime::Node;
use image::RgbImage;
use serde::Serialize;
use std::path::{Path, PathBuf};
use tokio::sync::mpsc;

/// The dataset directory of a run's inputs.
pub const INPUTS_DIR: &str = "inputs";
/// The recorder's counts, beside the dataset's manifest.
pub const REPORT_FILE: &str = "recorder.json";
/// Events queued for the writer thread at most.
const QUEUE: usize = 256;
/// Unread frames (and commands) kept for the recorder: a pause of the
/// launcher's task of this many pipeline cycles loses nothing.
const RECENT: usize = 16;

/// What the writer thread did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Written {
    /// Episodes written.
    pub episodes: u64,
    /// Rows written.
    pub rows: u64,
    /// Rows that could not be written (the first error is in `errors`).
    pub rows_not_written: u64,
    /// The first few errors.
    pub errors: Vec<String>,
}

impl Written {
    fn error(&mut self, e: impl std::fmt::Display) {
        if self.errors.len() < 8 {
            tracing::warn!(error = %e, "recording the inputs");
            self.errors.push(e.to_string());
        }
    }
}

/// What a recording did: the recorder's counts and the writer's.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// The dataset.
    pub dir: PathBuf,
    /// Counted by the recorder over the whole run.
    pub counts: Counts,
    /// What reached the disk.
    pub written: Written,
}

impl Report {
    /// One line for the launcher's output.
    pub fn line(&self) -> String {
        let c = &self.counts;
        format!(
            "inputs: {} episodes, {} rows in {} (frames: {} seen, {} missed, {} unanswered; commands: {} seen, {} missed, {} without their frame)",
            self.written.episodes,
            self.written.rows,
            self.dir.display(),
            c.frames,
            c.frames_missed,
            c.frames_unanswered,
            c.commands,
            c.commands_missed,
            c.commands_unmatched,
        )
    }
}

/// A recorder running on the launcher's node until [`Recording::finish`].
pub struct Recording {
    stop: asor_runtime::ShutdownTrigger,
    task: tokio::task::JoinHandle<Result<Report>>,
}

impl Recording {
    /// Subscribes on `node` and starts recording into `dir` (replaced if it
    /// holds an earlier run's inputs; made at the first row).
    pub async fn start(node: &Node, dir: PathBuf) -> Result<Recording> {
        if dir.exists() {
            std::fs::remove_dir_all(&dir)
                .with_context(|| format!("removing the earlier inputs {}", dir.display()))?;
        }
        let frames = node.recent(keys::AUGMENTOR_FRAME, RECENT).await?;
        let commands = node.recent(keys::MOTOR_COMMAND, RECENT).await?;
        let tasks = node.subscriber(keys::TASK_SPEC).await?;
        let ends = node.subscriber(keys::SIM_EPISODE).await?;
        let (stop, mut stopped) = asor_runtime::shutdown();
        let task = tokio::spawn(async move {
            let (tx, rx) = mpsc::channel(QUEUE);
            let out = dir.clone();
            let writer = tokio::task::spawn_blocking(move || write(&out, rx));
            let mut core = Recorder::new();
            loop {
                // Biased: a task before the rows it names; a frame before
                // the command that answers it.
                let events = tokio::select! {
                    biased;
                    () = stopped.wait() => break,
                    t = tasks.recv() => core.on_task(&t?),
                    e = ends.recv() => {
                        core.on_end(&e?);
                        Vec::new()
                    }
                    f = frames.recv() => {
                        core.on_frame(f);
                        Vec::new()
                    }
                    c = commands.recv() => core.on_command(&c),
                };
                if !send(&tx, events).await {
                    break;
                }
            }
            // What the slots still hold (frames before the commands that
            // answer them), then the last episode.
            while let Some(f) = frames.try_recv() {
                core.on_frame(f);
            }
            let mut last = Vec::new();
            while let Some(c) = commands.try_recv() {
                last.extend(core.on_command(&c));
            }
            last.extend(core.finish());
            send(&tx, last).await;
            drop(tx);
            let written = writer.await.context("the inputs' writer thread")?;
            let report = Report {
                dir: dir.clone(),
                counts: core.totals(),
                written,
            };
            if report.written.episodes > 0 {
                let path = dir.join(REPORT_FILE);
                std::fs::write(&path, serde_json::to_string_pretty(&report)?)
                    .with_context(|| format!("writing {}", path.display()))?;
            }
            Ok(report)
        });
        Ok(Recording { stop, task })
    }

    /// Stops recording, writes the last episode and returns the report.
    pub async fn finish(self) -> Result<Report> {
        self.stop.fire();
        self.task.await.context("the input recorder")?
    }
}

/// Hands events to the writer; false once it is gone.
async fn send(tx: &mpsc::Sender<Event>, events: Vec<Event>) -> bool {
    for e in events {
        if tx.send(e).await.is_err() {
            tracing::warn!("the inputs' writer stopped; recording ends");
            return false;
        }
    }
    true
}

/// The writer thread: episodes into the dataset at `dir` until the queue
/// closes. Errors are counted and logged, and never stop the launcher.
fn write(dir: &Path, mut rx: mpsc::Receiver<Event>) -> Written {
    let mut w = Written::default();
    let mut dataset: Option<DatasetWriter> = None;
    let mut next = rx.blocking_recv();
    while let Some(event) = next.take() {
        let Event::Row(first) = event else {
            // An episode without rows: nothing to write.
            next = rx.blocking_recv();
            continue;
        };
        let segment = first.segment;
        let ds = match &mut dataset {
            Some(d) => d,
            None => match create(dir, &first) {
                Ok(d) => dataset.insert(d),
                Err(e) => {
                    w.error(format!("creating {}: {e}", dir.display()));
                    w.rows_not_written += 1;
                    next = rx.blocking_recv();
                    continue;
                }
            },
        };
        let mut meta = EpisodeMeta::new(first.task, 0);
        meta.extra = serde_json::json!({ "episode_id": first.episode });
        let mut ep = match ds.begin_episode(meta) {
            Ok(ep) => Some(ep),
            Err(e) => {
                w.error(e);
                None
            }
        };
        let mut frame_ids = Vec::new();
        let mut row = Some(first);
        let mut closed = None;
        loop {
            if let Some(r) = row.take() {
                match ep.as_mut().map(|ep| push(ep, &r, frame_ids.len() as u64)) {
                    Some(Ok(())) => frame_ids.push(r.frame_id),
                    Some(Err(e)) => {
                        w.error(e);
                        w.rows_not_written += 1;
                    }
                    None => w.rows_not_written += 1,
                }
            }
            match rx.blocking_recv() {
                Some(Event::Row(r)) if r.segment == segment => row = Some(r),
                Some(Event::Closed(c)) if c.segment == segment => {
                    closed = Some(c);
                    next = rx.blocking_recv();
                    break;
                }
                other => {
                    next = other;
                    break;
                }
            }
        }
        let Some(mut ep) = ep else { continue };
        if ep.is_empty() {
            continue;
        }
        describe(ep.meta_mut(), closed.as_ref(), &frame_ids);
        let n = ep.len() as u64;
        match ep.finish() {
            Ok(_) => {
                w.episodes += 1;
                w.rows += n;
            }
            Err(e) => {
                w.error(e);
                w.rows_not_written += n;
            }
        }
    }
    w
}

fn create(dir: &Path, first: &Row) -> asor_data::Result<DatasetWriter> {
    let mut h = ManifestHeader::new(DatasetKind::Demos, first.width, first.height);
    h.simulator = format!(
        "asor {}: a run's pipeline inputs (augmentor/frame with the motor/command that answered it)",
        env!("CARGO_PKG_VERSION")
    );
    h.command_line = std::env::args().collect::<Vec<_>>().join(" ");
    DatasetWriter::create(dir, h)
}

fn push(ep: &mut asor_data::EpisodeWriter<'_>, r: &Row, k: u64) -> asor_data::Result<()> {
    let img = RgbImage::from_raw(r.width, r.height, r.rgb.clone()).ok_or_else(|| {
        asor_data::DataError::Argument(format!(
            "frame {}: {} bytes for {}x{}",
            r.frame_id,
            r.rgb.len(),
            r.width,
            r.height
        ))
    })?;
    let c = r.command;
    let step = Step {
        timestamp: k,
        task: r.task.action.code(),
        user: 0,
        gripper: c[0],
        joints: [c[1], c[2], c[3], c[4], c[5], c[6]],
    };
    ep.push(&img, step)
}

/// The episode's metadata once it is complete: the simulator's judgement
/// (seed, success), the frame ids of the rows and the recorder's counts.
fn describe(meta: &mut EpisodeMeta, closed: Option<&Closed>, frame_ids: &[u64]) {
    let episode = meta.extra["episode_id"].clone();
    let mut extra = serde_json::json!({
        "episode_id": episode,
        "frame_ids": frame_ids,
    });
    if let Some(c) = closed {
        if let Some(end) = c.end {
            meta.seed = end.seed;
            meta.success = Some(end.outcome == asor_proto::Outcome::Success);
            extra["outcome"] = end.outcome.name().into();
            extra["seconds"] = f64::from(end.seconds).into();
        }
        extra["complete"] = c.counts.complete().into();
        extra["recorder"] = serde_json::to_value(c.counts).unwrap_or_default();
    }
    meta.extra = extra;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recorder::End;
    use asor_data::Dataset;
    use asor_proto::{Outcome, TaskSpec};

    fn row(segment: u64, episode: u64, task: TaskSpec, frame_id: u64) -> Row {
        Row {
            segment,
            episode,
            task,
            frame_id,
            capture_ns: frame_id * 10,
            width: 4,
            height: 3,
            rgb: (0..36).map(|i| (i as u64 * 7 + frame_id) as u8).collect(),
            command: [1.0, 0.6, 0.7, 0.8, 0.9, 0.5 + frame_id as f32 / 1000.0, 0.0],
        }
    }

    fn closed(segment: u64, episode: u64, task: TaskSpec, rows: u64) -> Event {
        Event::Closed(Closed {
            segment,
            episode,
            task: Some(task),
            end: Some(End {
                outcome: Outcome::Success,
                seed: 77,
                seconds: 2.0,
            }),
            counts: Counts {
                rows,
                ..Counts::default()
            },
        })
    }

    #[test]
    fn recorded_rows_are_read_back_as_a_dataset() {
        let dir = std::env::temp_dir().join(format!("asor-inputs-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let (a, b) = (TaskSpec::PAPER[0], TaskSpec::PAPER[9]);
        let (tx, rx) = mpsc::channel(QUEUE);
        let events = [
            Event::Row(row(0, 1, a, 1)),
            Event::Row(row(0, 1, a, 2)),
            Event::Row(row(0, 1, a, 4)),
            closed(0, 1, a, 3),
            // An episode without rows, then one that never closes.
            Event::Closed(Closed {
                segment: 1,
                episode: 2,
                task: None,
                end: None,
                counts: Counts::default(),
            }),
            Event::Row(row(2, 3, b, 9)),
        ];
        for e in events {
            tx.blocking_send(e).unwrap();
        }
        drop(tx);
        let w = write(&dir, rx);
        assert_eq!((w.episodes, w.rows, w.rows_not_written), (2, 4, 0), "{w:?}");
        let ds = Dataset::open(&dir).unwrap();
        assert_eq!(ds.len(), 2);
        let e0 = &ds.episodes()[0];
        assert_eq!(e0.meta().task, a);
        assert_eq!(e0.meta().success, Some(true));
        assert_eq!(e0.meta().seed, 77);
        assert_eq!(e0.meta().extra["episode_id"], 1);
        assert_eq!(e0.meta().extra["frame_ids"], serde_json::json!([1, 2, 4]));
        assert_eq!(e0.meta().extra["complete"], true);
        assert_eq!(e0.len(), 3);
        for (k, id) in [1, 2, 4].into_iter().enumerate() {
            let r = row(0, 1, a, id);
            assert_eq!(e0.frame(k).unwrap().into_raw(), r.rgb);
            assert_eq!(e0.steps()[k].targets(), r.command);
            assert_eq!(e0.steps()[k].timestamp, k as u64);
            assert_eq!(e0.steps()[k].task, a.action.code());
        }
        let e1 = &ds.episodes()[1];
        assert_eq!((e1.meta().task, e1.len()), (b, 1));
        assert_eq!(e1.meta().success, None);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
