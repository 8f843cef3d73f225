//! Crash-safe writer of episodic datasets.
//!
//! An episode is written under `DIR/.partial/<id>/`; [`EpisodeWriter::finish`]
//! fsyncs every file and directory, renames the episode into
//! `DIR/episodes/<id>/` (one atomic step) and then rewrites the manifest
//! atomically. Whenever the process dies, every finished episode stays
//! readable and no unfinished one is visible; the manifest counts may lag the
//! directory by one episode, which [`DatasetWriter::append`] repairs.
//!
//! One process writes a dataset at a time; nothing guards against two
//! writers on the same directory.

use std::path::{Path, PathBuf};

use image::RgbImage;

use crate::csv::{self, Step};
use crate::episode::EpisodeMeta;
use crate::error::{DataError, Result};
use crate::fsio;
use crate::layout::{self, CAMERA_DIR, EPISODE_FILE, EPISODES_DIR, PARTIAL_DIR, STEPS_FILE};
use crate::manifest::{Counts, Manifest, ManifestHeader};

/// Writes episodes into a dataset directory.
#[derive(Debug)]
pub struct DatasetWriter {
    dir: PathBuf,
    manifest: Manifest,
    next: u64,
}

impl DatasetWriter {
    /// Starts a new dataset in `dir`, which must be missing or empty.
    ///
    /// `header.kind` must be an episodic kind (`demos` or `imported`).
    pub fn create(dir: impl AsRef<Path>, header: ManifestHeader) -> Result<DatasetWriter> {
        let dir = dir.as_ref().to_owned();
        let manifest = Manifest::new(header);
        manifest.check(&Manifest::path(&dir))?;
        manifest.expect_kind(
            &dir,
            |k| k.is_episodic(),
            "an episodic dataset (demos or imported)",
        )?;
        fsio::create_empty_dir(&dir)?;
        fsio::create_dir_all(&dir.join(EPISODES_DIR))?;
        layout::clean_partial(&dir)?;
        manifest.write(&dir)?;
        Ok(DatasetWriter {
            dir,
            manifest,
            next: 0,
        })
    }

    /// Reopens an existing episodic dataset to add episodes after the
    /// highest id present.
    ///
    /// Removes whatever a crash left in `DIR/.partial` and recomputes the
    /// manifest counts from the episodes on disk.
    pub fn append(dir: impl AsRef<Path>) -> Result<DatasetWriter> {
        let dir = dir.as_ref().to_owned();
        let mut manifest = Manifest::read(&dir)?;
        manifest.expect_kind(
            &dir,
            |k| k.is_episodic(),
            "an episodic dataset (demos or imported)",
        )?;
        layout::clean_partial(&dir)?;
        fsio::remove_file_if_exists(&fsio::tmp_path(&Manifest::path(&dir)))?;
        let ids = layout::list_episodes(&dir)?;
        let mut counts = Counts::default();
        for (_, id) in &ids {
            let ep_dir = layout::episode_dir(&dir, id);
            let meta: EpisodeMeta =
                fsio::read_json(&ep_dir.join(EPISODE_FILE)).map_err(|e| e.in_episode(&ep_dir))?;
            counts.add(Some(meta.task), 1, meta.steps as u64);
            manifest.note_task(meta.task);
        }
        manifest.counts = counts;
        manifest.write(&dir)?;
        let next = ids.last().map_or(0, |(n, _)| n + 1);
        Ok(DatasetWriter {
            dir,
            manifest,
            next,
        })
    }

    /// The dataset directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The manifest as last written.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The id the next episode will get.
    pub fn next_id(&self) -> String {
        layout::episode_id(self.next)
    }

    /// Starts the next episode. The writer fills `meta.id`, `meta.steps` and
    /// the image size; the rest is kept as given.
    pub fn begin_episode(&mut self, mut meta: EpisodeMeta) -> Result<EpisodeWriter<'_>> {
        let id = self.next_id();
        let partial = layout::partial_dir(&self.dir, &id);
        let dst = layout::episode_dir(&self.dir, &id);
        if dst.exists() {
            return Err(DataError::invalid(
                &dst,
                "episode already exists (is another writer using this dataset?)",
            ));
        }
        check_meta(&meta).map_err(|m| DataError::Argument(format!("episode {id}: {m}")))?;
        fsio::remove_dir_all_if_exists(&partial)?;
        fsio::create_dir_all(&partial.join(CAMERA_DIR))?;
        (meta.image_width, meta.image_height) = self.manifest.image_size();
        meta.id = id;
        meta.steps = 0;
        Ok(EpisodeWriter {
            dataset: self,
            dir: partial,
            meta,
            steps: Vec::new(),
            finished: false,
        })
    }
}

fn check_meta(meta: &EpisodeMeta) -> Result<(), String> {
    if !(meta.step_period_s.is_finite() && meta.step_period_s > 0.0) {
        return Err(format!(
            "step period {} s is not positive",
            meta.step_period_s
        ));
    }
    for o in &meta.objects {
        if !(o.x.is_finite() && o.y.is_finite() && o.yaw.is_finite()) {
            return Err(format!("object {} has a non-finite pose", o.to_compact()));
        }
    }
    Ok(())
}

/// Writes one episode; see the [module documentation](self).
///
/// Dropping it without [`EpisodeWriter::finish`] discards the episode.
#[derive(Debug)]
pub struct EpisodeWriter<'a> {
    dataset: &'a mut DatasetWriter,
    dir: PathBuf,
    meta: EpisodeMeta,
    steps: Vec<Step>,
    finished: bool,
}

impl EpisodeWriter<'_> {
    /// The id this episode will have.
    pub fn id(&self) -> &str {
        &self.meta.id
    }

    /// The metadata, e.g. to set `success` or `extra` once known.
    /// `id`, `steps` and the image size are overwritten at finish.
    pub fn meta_mut(&mut self) -> &mut EpisodeMeta {
        &mut self.meta
    }

    /// Number of steps pushed so far.
    pub fn len(&self) -> usize {
        self.steps.len()
    }

    /// Whether no step was pushed yet.
    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// Adds one step and its frame. The frame must have the dataset's image
    /// size, the floats must be finite and timestamps strictly increasing
    /// (each names its own frame file).
    pub fn push(&mut self, frame: &RgbImage, step: Step) -> Result<()> {
        let id = &self.meta.id;
        fsio::check_size(
            &self.dir,
            self.dataset.manifest.image_size(),
            frame.dimensions(),
        )?;
        step.check_finite().map_err(|m| {
            DataError::Argument(format!("episode {id}, step {}: {m}", self.steps.len()))
        })?;
        if let Some(last) = self.steps.last()
            && step.timestamp <= last.timestamp
        {
            return Err(DataError::Argument(format!(
                "episode {id}, step {}: timestamp {} does not follow {}",
                self.steps.len(),
                step.timestamp,
                last.timestamp
            )));
        }
        let path = self
            .dir
            .join(CAMERA_DIR)
            .join(layout::frame_file_name(step.timestamp));
        fsio::write_png_rgb(&path, frame)?;
        self.steps.push(step);
        Ok(())
    }

    /// Makes the episode durable and visible, then updates the manifest.
    /// Returns the final metadata.
    pub fn finish(mut self) -> Result<EpisodeMeta> {
        if self.steps.is_empty() {
            return Err(DataError::Argument(format!(
                "episode {} has no steps",
                self.meta.id
            )));
        }
        self.meta.steps = self.steps.len();
        (self.meta.image_width, self.meta.image_height) = self.dataset.manifest.image_size();
        let camera = self.dir.join(CAMERA_DIR);
        for step in &self.steps {
            fsio::sync_file(&camera.join(layout::frame_file_name(step.timestamp)))?;
        }
        fsio::sync_dir(&camera)?;
        fsio::write_synced(
            &self.dir.join(STEPS_FILE),
            csv::steps_to_string(&self.steps).as_bytes(),
        )?;
        let json_path = self.dir.join(EPISODE_FILE);
        let mut json = serde_json::to_vec_pretty(&self.meta).map_err(|error| DataError::Json {
            path: json_path.clone(),
            error,
        })?;
        json.push(b'\n');
        fsio::write_synced(&json_path, &json)?;
        fsio::sync_dir(&self.dir)?;

        let ds = &mut *self.dataset;
        let dst = layout::episode_dir(&ds.dir, &self.meta.id);
        if dst.exists() {
            return Err(DataError::invalid(
                &dst,
                "episode already exists (is another writer using this dataset?)",
            ));
        }
        std::fs::rename(&self.dir, &dst)
            .map_err(|e| DataError::io("rename into place", &dst, e))?;
        self.finished = true;
        fsio::sync_dir(&ds.dir.join(EPISODES_DIR))?;
        fsio::sync_dir(&ds.dir.join(PARTIAL_DIR))?;
        ds.next += 1;

        ds.manifest
            .counts
            .add(Some(self.meta.task), 1, self.steps.len() as u64);
        ds.manifest.note_task(self.meta.task);
        ds.manifest.write(&ds.dir)?;
        Ok(self.meta.clone())
    }
}

impl Drop for EpisodeWriter<'_> {
    fn drop(&mut self) {
        if !self.finished {
            // Best effort: `.partial` is invisible to readers anyway and is
            // cleaned by the next `create`/`append`.
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::manifest::DatasetKind;
    use crate::reader::Dataset;
    use crate::testutil::{TempDir, frame, header, meta, step};
    use asor_proto::task::TaskSpec;

    fn write_episode(w: &mut DatasetWriter, task: TaskSpec, n: usize, seed: u8) -> EpisodeMeta {
        let mut ep = w.begin_episode(meta(task)).unwrap();
        for i in 0..n {
            ep.push(
                &frame(8, 6, seed.wrapping_add(i as u8)),
                step(100 + i as u64, task, i),
            )
            .unwrap();
        }
        ep.meta_mut().success = Some(true);
        ep.finish().unwrap()
    }

    #[test]
    fn create_refuses_a_non_empty_directory() {
        let t = TempDir::new("create-nonempty");
        std::fs::write(t.path().join("stray.txt"), b"x").unwrap();
        let err = DatasetWriter::create(t.path(), header(8, 6)).unwrap_err();
        assert!(matches!(err, DataError::NotEmpty { .. }), "{err}");
        assert!(err.to_string().contains("not empty"), "{err}");
        assert!(err.to_string().contains(&t.path().display().to_string()));

        // Existing empty dir and missing dir are fine.
        let empty = t.path().join("empty");
        std::fs::create_dir(&empty).unwrap();
        DatasetWriter::create(&empty, header(8, 6)).unwrap();
        DatasetWriter::create(t.path().join("missing/deeper"), header(8, 6)).unwrap();
        // ... but not twice.
        assert!(DatasetWriter::create(&empty, header(8, 6)).is_err());
    }

    #[test]
    fn create_refuses_still_kinds() {
        let t = TempDir::new("create-kind");
        let mut h = header(8, 6);
        h.kind = DatasetKind::Empty;
        let err = DatasetWriter::create(t.path().join("d"), h).unwrap_err();
        assert!(matches!(err, DataError::WrongKind { .. }), "{err}");
    }

    #[test]
    fn push_checks_size_order_and_finiteness() {
        let t = TempDir::new("push-checks");
        let mut w = DatasetWriter::create(t.path(), header(8, 6)).unwrap();
        let task = TaskSpec::PAPER[0];
        let mut ep = w.begin_episode(meta(task)).unwrap();
        let err = ep.push(&frame(9, 6, 0), step(1, task, 0)).unwrap_err();
        assert!(
            matches!(err, DataError::ImageSize { found: (9, 6), .. }),
            "{err}"
        );
        ep.push(&frame(8, 6, 0), step(5, task, 0)).unwrap();
        assert!(ep.push(&frame(8, 6, 0), step(5, task, 1)).is_err());
        let mut bad = step(6, task, 1);
        bad.joints[2] = f32::INFINITY;
        assert!(
            ep.push(&frame(8, 6, 0), bad)
                .unwrap_err()
                .to_string()
                .contains("joint3")
        );
        assert_eq!(ep.len(), 1);
        ep.finish().unwrap();
        let ep = w.begin_episode(meta(task)).unwrap();
        assert!(ep.finish().is_err(), "empty episodes are refused");
        assert_eq!(Dataset::open(t.path()).unwrap().len(), 1);
    }

    #[test]
    fn dropped_episode_leaves_nothing_visible() {
        let t = TempDir::new("drop");
        let task = TaskSpec::PAPER[1];
        let mut w = DatasetWriter::create(t.path(), header(8, 6)).unwrap();
        write_episode(&mut w, task, 3, 0);
        {
            let mut ep = w.begin_episode(meta(task)).unwrap();
            assert_eq!(ep.id(), "000001");
            ep.push(&frame(8, 6, 1), step(1, task, 0)).unwrap();
            assert!(t.path().join(PARTIAL_DIR).join("000001").exists());
        }
        assert!(!t.path().join(PARTIAL_DIR).join("000001").exists());
        assert!(!t.path().join(EPISODES_DIR).join("000001").exists());
        let ds = Dataset::open(t.path()).unwrap();
        assert_eq!(ds.len(), 1);
        // The id is reused by the next episode, so ids stay contiguous.
        assert_eq!(write_episode(&mut w, task, 2, 9).id, "000001");
        drop(w);
        let ds = Dataset::open(t.path()).unwrap();
        assert_eq!(ds.len(), 2);
        assert_eq!(ds.manifest().counts.episodes, 2);
        assert_eq!(ds.manifest().counts.frames, 5);
    }

    #[test]
    fn half_written_partial_is_ignored_and_cleaned_by_append() {
        let t = TempDir::new("partial");
        let task = TaskSpec::PAPER[6];
        let mut w = DatasetWriter::create(t.path(), header(8, 6)).unwrap();
        write_episode(&mut w, task, 2, 0);
        write_episode(&mut w, task, 3, 0);
        drop(w);
        // A crash mid-episode: half-written files in `.partial/000002`, and a
        // manifest that lags (pretend the crash hit before its update).
        let partial = t.path().join(PARTIAL_DIR).join("000002");
        std::fs::create_dir_all(partial.join(CAMERA_DIR)).unwrap();
        std::fs::write(partial.join(CAMERA_DIR).join("100.png"), b"\x89PNG\r\n").unwrap();
        std::fs::write(partial.join(STEPS_FILE), "timestamp,task,user,grip").unwrap();
        let mut m = Manifest::read(t.path()).unwrap();
        m.counts = Counts::default();
        m.write(t.path()).unwrap();
        std::fs::write(t.path().join(".manifest.json.tmp"), b"{ half").unwrap();

        let ds = Dataset::open(t.path()).unwrap();
        assert_eq!(ds.len(), 2);
        assert_eq!(ds.episodes()[1].meta().id, "000001");

        let mut w = DatasetWriter::append(t.path()).unwrap();
        assert!(!partial.exists());
        assert!(!t.path().join(".manifest.json.tmp").exists());
        assert_eq!(w.manifest().counts.episodes, 2, "counts rebuilt from disk");
        assert_eq!(w.manifest().counts.frames, 5);
        assert_eq!(w.next_id(), "000002");
        write_episode(&mut w, task, 4, 3);
        let ds = Dataset::open(t.path()).unwrap();
        assert_eq!(ds.len(), 3);
        assert_eq!(ds.manifest().counts.frames, 9);
        assert_eq!(ds.manifest().counts.per_task[0].episodes, 3);
    }

    /// Body of the child process of `sigkill_at_any_instant_keeps_the_dataset_readable`;
    /// does nothing in a normal test run.
    #[test]
    fn crash_child_writer() {
        let Some(dir) = std::env::var_os("ASOR_DATA_CRASH_CHILD_DIR") else {
            return;
        };
        let dir = PathBuf::from(dir);
        let mut w = if dir.join("manifest.json").exists() {
            DatasetWriter::append(&dir).unwrap()
        } else {
            DatasetWriter::create(&dir, header(16, 12)).unwrap()
        };
        let task = TaskSpec::PAPER[3];
        for e in 0u64.. {
            let mut ep = w.begin_episode(meta(task)).unwrap();
            for i in 0..(3 + e % 5) {
                ep.push(
                    &frame(16, 12, (e + i) as u8),
                    step(1000 + i, task, i as usize),
                )
                .unwrap();
            }
            ep.finish().unwrap();
        }
    }

    #[test]
    fn sigkill_at_any_instant_keeps_the_dataset_readable() {
        use std::process::{Command, Stdio};
        use std::time::{Duration, Instant};
        let t = TempDir::new("sigkill");
        let dir = t.path().join("ds");
        let exe = std::env::current_exe().unwrap();
        let mut seen = 0;
        for round in 0..6u64 {
            let mut child = Command::new(&exe)
                .args([
                    "writer::tests::crash_child_writer",
                    "--exact",
                    "--test-threads=1",
                ])
                .env("ASOR_DATA_CRASH_CHILD_DIR", &dir)
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .unwrap();
            // Wait until the child has added episodes, then kill it at a
            // varying instant.
            let start = Instant::now();
            loop {
                let n = std::fs::read_dir(dir.join(EPISODES_DIR)).map_or(0, |d| d.count());
                if n > seen + 1 || start.elapsed() > Duration::from_secs(20) {
                    break;
                }
                std::thread::sleep(Duration::from_millis(2));
            }
            std::thread::sleep(Duration::from_micros(round * 1700 % 5000));
            child.kill().unwrap();
            child.wait().unwrap();

            let ds = Dataset::open(&dir).unwrap();
            assert!(ds.len() > seen, "round {round}: child made no progress");
            for (i, ep) in ds.episodes().iter().enumerate() {
                assert_eq!(ep.meta().id, layout::episode_id(i as u64));
                assert_eq!(ep.len(), ep.meta().steps);
                ep.frame(ep.len() - 1).unwrap();
            }
            let m = &ds.manifest().counts;
            assert!(m.episodes as usize == ds.len() || m.episodes as usize + 1 == ds.len());
            seen = ds.len();
        }
    }
}
