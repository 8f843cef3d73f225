//! Reader of episodic datasets, for the trainer.
//!
//! [`Dataset::open`] trusts the `episodes/` directory rather than the
//! manifest counts, validates every episode cheaply (metadata, CSV, frame
//! files present, declared image size) and decodes frames only on demand.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use image::RgbImage;

use crate::csv::{self, Step};
use crate::episode::EpisodeMeta;
use crate::error::{DataError, Result};
use crate::fsio;
use crate::layout::{self, CAMERA_DIR, EPISODE_FILE, STEPS_FILE};
use crate::manifest::Manifest;

/// An episodic dataset opened for reading.
#[derive(Debug, Clone)]
pub struct Dataset {
    dir: PathBuf,
    manifest: Manifest,
    episodes: Vec<Episode>,
}

/// One episode: metadata, steps, and frames decoded on demand.
#[derive(Debug, Clone)]
pub struct Episode {
    dir: PathBuf,
    meta: EpisodeMeta,
    steps: Vec<Step>,
    image_size: (u32, u32),
}

/// Where [`Dataset::sample_start`] landed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SequenceStart {
    /// Index of the episode in [`Dataset::episodes`].
    pub episode: usize,
    /// First step row.
    pub start: usize,
}

impl Dataset {
    /// Opens the dataset in `dir` and validates every episode; the error
    /// names the first bad episode.
    pub fn open(dir: impl AsRef<Path>) -> Result<Dataset> {
        let dir = dir.as_ref().to_owned();
        let manifest = Manifest::read(&dir)?;
        manifest.expect_kind(
            &dir,
            |k| k.is_episodic(),
            "an episodic dataset (demos or imported)",
        )?;
        let mut episodes = Vec::new();
        for (_, id) in layout::list_episodes(&dir)? {
            let ep_dir = layout::episode_dir(&dir, &id);
            let ep = Episode::open(&ep_dir, &id, manifest.image_size())
                .map_err(|e| e.in_episode(&ep_dir))?;
            episodes.push(ep);
        }
        Ok(Dataset {
            dir,
            manifest,
            episodes,
        })
    }

    /// The dataset directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The manifest (its counts may lag the episodes by one after a crash).
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// All episodes in id order.
    pub fn episodes(&self) -> &[Episode] {
        &self.episodes
    }

    /// The `i`-th episode.
    pub fn episode(&self, i: usize) -> Option<&Episode> {
        self.episodes.get(i)
    }

    /// Number of episodes.
    pub fn len(&self) -> usize {
        self.episodes.len()
    }

    /// Whether there are no episodes.
    pub fn is_empty(&self) -> bool {
        self.episodes.is_empty()
    }

    /// Total number of steps (= frames) over all episodes.
    pub fn total_steps(&self) -> usize {
        self.episodes.iter().map(Episode::len).sum()
    }

    /// Decodes every frame header and checks its size (slow: opens every
    /// image file). [`Dataset::open`] only checks that the files exist.
    pub fn verify_frames(&self) -> Result<()> {
        self.episodes.iter().try_for_each(Episode::verify_frames)
    }

    /// Picks a `(episode, start)` uniformly among all valid starts of a
    /// sequence of `len` rows `step_size` apart, from a caller-provided
    /// random number. `None` if no episode is long enough (or `len` or
    /// `step_size` is 0).
    pub fn sample_start(
        &self,
        rng_u64: u64,
        len: usize,
        step_size: usize,
    ) -> Option<SequenceStart> {
        let span = span(len, step_size)?;
        let starts = |e: &Episode| (e.len() + 1).saturating_sub(span);
        let total: u64 = self.episodes.iter().map(|e| starts(e) as u64).sum();
        if total == 0 {
            return None;
        }
        // Lemire's multiply-shift maps the u64 to 0..total without the
        // bias of `%`.
        let mut k = ((u128::from(rng_u64) * u128::from(total)) >> 64) as u64;
        for (i, e) in self.episodes.iter().enumerate() {
            let n = starts(e) as u64;
            if k < n {
                return Some(SequenceStart {
                    episode: i,
                    start: k as usize,
                });
            }
            k -= n;
        }
        None
    }

    /// [`Dataset::sample_start`], then [`Episode::sequence`]: returns where
    /// it landed and the decoded frames with their steps.
    pub fn sample_sequence(
        &self,
        rng_u64: u64,
        len: usize,
        step_size: usize,
    ) -> Result<(SequenceStart, Vec<(RgbImage, Step)>)> {
        let at = self.sample_start(rng_u64, len, step_size).ok_or_else(|| {
            DataError::Argument(format!(
                "{}: no episode has a sequence of {len} rows {step_size} apart",
                self.dir.display()
            ))
        })?;
        let seq = self.episodes[at.episode].sequence(at.start, len, step_size)?;
        Ok((at, seq))
    }
}

/// Rows covered by a sequence: `(len - 1) * step_size + 1`.
fn span(len: usize, step_size: usize) -> Option<usize> {
    if len == 0 || step_size == 0 {
        return None;
    }
    (len - 1).checked_mul(step_size)?.checked_add(1)
}

impl Episode {
    fn open(dir: &Path, id: &str, image_size: (u32, u32)) -> Result<Episode> {
        let meta: EpisodeMeta = fsio::read_json(&dir.join(EPISODE_FILE))?;
        let json = dir.join(EPISODE_FILE);
        if meta.id != id {
            return Err(DataError::invalid(
                &json,
                format!("id {:?} does not match the directory name", meta.id),
            ));
        }
        fsio::check_size(&json, image_size, (meta.image_width, meta.image_height))?;
        let csv_path = dir.join(STEPS_FILE);
        let steps = csv::read_steps(&csv_path)?;
        if steps.len() != meta.steps {
            return Err(DataError::invalid(
                &csv_path,
                format!(
                    "{} rows, but episode.json says {} steps",
                    steps.len(),
                    meta.steps
                ),
            ));
        }
        for (i, pair) in steps.windows(2).enumerate() {
            if pair[1].timestamp <= pair[0].timestamp {
                return Err(DataError::invalid(
                    &csv_path,
                    format!("row {}: timestamps are not strictly increasing", i + 2),
                ));
            }
        }
        let camera = dir.join(CAMERA_DIR);
        let present: HashSet<String> = fsio::list_names(&camera)?.into_iter().collect();
        for s in &steps {
            let name = layout::frame_file_name(s.timestamp);
            if !present.contains(&name) {
                return Err(DataError::MissingFrame {
                    path: camera.join(name),
                });
            }
        }
        Ok(Episode {
            dir: dir.to_owned(),
            meta,
            steps,
            image_size,
        })
    }

    /// The episode directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The metadata.
    pub fn meta(&self) -> &EpisodeMeta {
        &self.meta
    }

    /// All steps in order.
    pub fn steps(&self) -> &[Step] {
        &self.steps
    }

    /// Number of steps (= frames).
    pub fn len(&self) -> usize {
        self.steps.len()
    }

    /// Whether the episode has no steps (never true for a written one).
    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// Path of the frame of step `i`.
    pub fn frame_path(&self, i: usize) -> Option<PathBuf> {
        let s = self.steps.get(i)?;
        Some(
            self.dir
                .join(CAMERA_DIR)
                .join(layout::frame_file_name(s.timestamp)),
        )
    }

    /// Decodes the frame of step `i`, checking its size.
    pub fn frame(&self, i: usize) -> Result<RgbImage> {
        let path = self.frame_path(i).ok_or_else(|| {
            DataError::Argument(format!(
                "episode {}: frame {i} out of range (it has {} steps)",
                self.meta.id,
                self.len()
            ))
        })?;
        fsio::read_rgb_sized(&path, self.image_size)
    }

    /// Rows `start, start + step_size, ...` (`len` of them) with their
    /// decoded frames.
    pub fn sequence(
        &self,
        start: usize,
        len: usize,
        step_size: usize,
    ) -> Result<Vec<(RgbImage, Step)>> {
        let last = span(len, step_size).and_then(|s| start.checked_add(s - 1));
        match last {
            Some(last) if last < self.len() => {}
            _ => {
                return Err(DataError::Argument(format!(
                    "episode {}: a sequence of {len} rows {step_size} apart from row {start} \
                     does not fit in its {} steps",
                    self.meta.id,
                    self.len()
                )));
            }
        }
        (0..len)
            .map(|k| {
                let i = start + k * step_size;
                Ok((self.frame(i)?, self.steps[i]))
            })
            .collect()
    }

    /// Reads every frame header and checks its size.
    pub fn verify_frames(&self) -> Result<()> {
        for i in 0..self.len() {
            if let Some(path) = self.frame_path(i) {
                fsio::check_size(&path, self.image_size, fsio::image_size(&path)?)
                    .map_err(|e| e.in_episode(&self.dir))?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{TempDir, frame, header, meta, step};
    use crate::writer::DatasetWriter;
    use asor_proto::task::TaskSpec;

    /// Two episodes: 6 steps of PAPER[0] and 11 steps of PAPER[7].
    fn two_episodes(t: &TempDir) -> PathBuf {
        let dir = t.path().join("ds");
        let mut w = DatasetWriter::create(&dir, header(10, 7)).unwrap();
        for (e, (task, n)) in [(TaskSpec::PAPER[0], 6), (TaskSpec::PAPER[7], 11)]
            .into_iter()
            .enumerate()
        {
            let mut m = meta(task);
            m.seed = 40 + e as u64;
            m.extra = serde_json::json!({ "note": e });
            let mut ep = w.begin_episode(m).unwrap();
            for i in 0..n {
                ep.push(
                    &frame(10, 7, (e * 50 + i) as u8),
                    step(200 + 2 * i as u64, task, i),
                )
                .unwrap();
            }
            ep.finish().unwrap();
        }
        dir
    }

    #[test]
    fn round_trip_of_a_two_episode_dataset() {
        let t = TempDir::new("roundtrip");
        let dir = two_episodes(&t);
        let ds = Dataset::open(&dir).unwrap();
        assert_eq!(ds.len(), 2);
        assert_eq!(ds.total_steps(), 17);
        let m = ds.manifest();
        assert_eq!(m.counts.episodes, 2);
        assert_eq!(m.counts.frames, 17);
        assert_eq!(m.counts.per_task.len(), 2);
        assert_eq!(m.image_size(), (10, 7));
        for (e, (task, n)) in [(TaskSpec::PAPER[0], 6), (TaskSpec::PAPER[7], 11)]
            .into_iter()
            .enumerate()
        {
            let ep = &ds.episodes()[e];
            assert_eq!(ep.meta().id, layout::episode_id(e as u64));
            assert_eq!(ep.meta().task, task);
            assert_eq!(ep.meta().sentence, task.to_string());
            assert_eq!(ep.meta().seed, 40 + e as u64);
            assert_eq!(ep.meta().extra["note"], e);
            assert_eq!((ep.meta().image_width, ep.meta().image_height), (10, 7));
            assert_eq!(ep.len(), n);
            for i in 0..n {
                assert_eq!(ep.steps()[i], step(200 + 2 * i as u64, task, i));
                assert_eq!(
                    ep.frame(i).unwrap(),
                    frame(10, 7, (e * 50 + i) as u8),
                    "ep {e} frame {i}"
                );
            }
            // Random access in any order.
            assert_eq!(
                ep.frame(n - 1).unwrap(),
                frame(10, 7, (e * 50 + n - 1) as u8)
            );
            assert!(ep.frame(n).is_err());
        }
        ds.verify_frames().unwrap();
    }

    #[test]
    fn sequence_picks_rows_step_size_apart() {
        let t = TempDir::new("sequence");
        let ds = Dataset::open(two_episodes(&t)).unwrap();
        let ep = &ds.episodes()[1];
        // Rows 0, 5, 10 of 11 (timestamps are 200 + 2 * row).
        let seq = ep.sequence(0, 3, 5).unwrap();
        let rows: Vec<u64> = seq.iter().map(|(_, s)| s.timestamp).collect();
        assert_eq!(rows, vec![200, 210, 220]);
        assert_eq!(seq[2].0, frame(10, 7, 50 + 10));
        assert_eq!(seq[1].1, ep.steps()[5]);
        let rows: Vec<u64> = ep
            .sequence(3, 4, 2)
            .unwrap()
            .iter()
            .map(|(_, s)| s.timestamp)
            .collect();
        assert_eq!(rows, vec![206, 210, 214, 218]);
        assert!(ep.sequence(1, 3, 5).is_err(), "row 11 does not exist");
        assert!(ep.sequence(0, 1, 0).is_err(), "zero step size");
        assert!(ep.sequence(usize::MAX, 2, 1).is_err());
        assert!(ep.sequence(0, usize::MAX, usize::MAX).is_err());
    }

    #[test]
    fn sampling_is_uniform_over_valid_starts_and_deterministic() {
        let t = TempDir::new("sample");
        let ds = Dataset::open(two_episodes(&t)).unwrap();
        // len 2, step 5 needs 6 rows: episode 0 has 1 start, episode 1 has 6.
        let mut hits = vec![0usize; 7];
        let n = 7000u64;
        for k in 0..n {
            let r = k.wrapping_mul(u64::MAX / n);
            let at = ds.sample_start(r, 2, 5).unwrap();
            let flat = if at.episode == 0 {
                at.start
            } else {
                1 + at.start
            };
            assert!(at.episode == 1 || at.start == 0);
            hits[flat] += 1;
        }
        assert!(hits.iter().all(|&h| h.abs_diff(1000) <= 2), "{hits:?}");
        assert_eq!(
            ds.sample_start(0, 2, 5),
            Some(SequenceStart {
                episode: 0,
                start: 0
            })
        );
        assert_eq!(
            ds.sample_start(u64::MAX, 2, 5),
            Some(SequenceStart {
                episode: 1,
                start: 5
            })
        );
        // Only episode 1 is long enough for 3 rows 5 apart.
        let (at, seq) = ds.sample_sequence(12345, 3, 5).unwrap();
        assert_eq!(at.episode, 1);
        assert_eq!(seq.len(), 3);
        assert_eq!(ds.sample_sequence(12345, 3, 5).unwrap().1, seq);
        assert!(ds.sample_start(1, 4, 5).is_none());
        assert!(ds.sample_sequence(1, 4, 5).is_err());
        assert!(ds.sample_start(1, 0, 5).is_none());
    }

    fn open_err(dir: &Path) -> String {
        let err = Dataset::open(dir).unwrap_err();
        assert!(matches!(err, DataError::Episode { .. }), "{err}");
        err.to_string()
    }

    #[test]
    fn rejects_an_episode_with_a_missing_frame() {
        let t = TempDir::new("missing-frame");
        let dir = two_episodes(&t);
        let victim = dir.join("episodes/000001/camera-1/210.png");
        std::fs::remove_file(&victim).unwrap();
        let msg = open_err(&dir);
        assert!(msg.contains("000001"), "{msg}");
        assert!(
            msg.contains("missing frame") && msg.contains("210.png"),
            "{msg}"
        );
    }

    #[test]
    fn rejects_an_episode_with_the_wrong_image_size() {
        let t = TempDir::new("wrong-size");
        let dir = two_episodes(&t);
        // Declared size wrong: caught at open.
        let json = dir.join("episodes/000000/episode.json");
        let text = std::fs::read_to_string(&json).unwrap();
        std::fs::write(
            &json,
            text.replace("\"image_width\": 10", "\"image_width\": 12"),
        )
        .unwrap();
        let msg = open_err(&dir);
        assert!(
            msg.contains("000000") && msg.contains("12x7") && msg.contains("10x7"),
            "{msg}"
        );
        std::fs::write(&json, text).unwrap();
        Dataset::open(&dir).unwrap();

        // A frame file of the wrong size: caught when decoded or verified.
        let png = dir.join("episodes/000001/camera-1/204.png");
        frame(11, 7, 0).save(&png).unwrap();
        let ds = Dataset::open(&dir).unwrap();
        let err = ds.episodes()[1].frame(2).unwrap_err();
        assert!(
            matches!(err, DataError::ImageSize { found: (11, 7), .. }),
            "{err}"
        );
        assert!(err.to_string().contains("204.png"), "{err}");
        let msg = ds.verify_frames().unwrap_err().to_string();
        assert!(msg.contains("000001") && msg.contains("204.png"), "{msg}");
    }

    #[test]
    fn rejects_bad_csv_and_bad_json_naming_the_episode() {
        let t = TempDir::new("bad-files");
        let dir = two_episodes(&t);
        let csv = dir.join("episodes/000001/steps.csv");
        let text = std::fs::read_to_string(&csv).unwrap();
        std::fs::write(&csv, text.replacen("\n202,", "\n202,x", 1)).unwrap();
        let msg = open_err(&dir);
        assert!(
            msg.contains("000001") && msg.contains("steps.csv:3"),
            "{msg}"
        );
        let cut: String = text.lines().take(4).map(|l| format!("{l}\n")).collect();
        std::fs::write(&csv, cut).unwrap();
        assert!(open_err(&dir).contains("says 11 steps"));
        std::fs::write(&csv, text).unwrap();
        std::fs::write(dir.join("episodes/000000/episode.json"), "{").unwrap();
        let msg = open_err(&dir);
        assert!(msg.contains("000000") && msg.contains("bad JSON"), "{msg}");
    }

    #[test]
    fn open_rejects_a_directory_that_is_not_a_dataset() {
        let t = TempDir::new("not-a-dataset");
        let err = Dataset::open(t.path()).unwrap_err();
        assert!(err.to_string().contains("not a dataset"), "{err}");
        let dir = two_episodes(&t);
        std::fs::create_dir(dir.join("episodes/junk")).unwrap();
        assert!(
            Dataset::open(&dir)
                .unwrap_err()
                .to_string()
                .contains("junk")
        );
    }
}
