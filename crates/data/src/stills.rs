//! Still-image sets: O_E (arm-only frames of an empty table) and O_RC
//! (frames of random objects with the target among them).
//!
//! ```text
//! DIR/manifest.json         kind `empty` or `real-clutter`
//! DIR/frames/000000.png     one frame per label row, named by its index
//! DIR/labels.csv            index,task,gripper,joint1,...,joint6,objects
//! ```
//!
//! `task` is the task sentence or empty; `objects` is a `;`-separated list
//! of `shape:colour:x:y:yaw` (see [`SceneObject::to_compact`]), empty for
//! none. Indices are 0, 1, 2, ... in row order.
//!
//! Each frame is written atomically (temp file, fsync, rename) before its
//! label line is appended and fsynced, so a frame counts once its line,
//! newline included, is on disk. Readers ignore an unterminated last line
//! and frames without a label; [`StillsWriter::append`] removes both.

use std::collections::HashSet;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use asor_proto::task::TaskSpec;
use image::RgbImage;

use crate::episode::SceneObject;
use crate::error::{DataError, Result};
use crate::fsio;
use crate::manifest::{Counts, Manifest, ManifestHeader};

/// Directory of the frames.
pub const FRAMES_DIR: &str = "frames";
/// Label file.
pub const LABELS_FILE: &str = "labels.csv";
/// Header of the label file.
pub const LABELS_HEADER: &str =
    "index,task,gripper,joint1,joint2,joint3,joint4,joint5,joint6,objects";

const KINDS: &str = "a still-image set (empty or real-clutter)";

/// What is known about one still frame.
#[derive(Debug, Clone, PartialEq)]
pub struct StillLabel {
    /// The task the frame is for (the O_RC target), if any.
    pub task: Option<TaskSpec>,
    /// Gripper open flag, as in the steps CSV.
    pub gripper: f32,
    /// Joints as in the steps CSV (pulse µs / 2000; joint6 is 0).
    pub joints: [f32; 6],
    /// Objects visible in the frame.
    pub objects: Vec<SceneObject>,
}

impl StillLabel {
    fn to_row(&self, index: u64) -> String {
        let task = self.task.map(|t| t.to_string()).unwrap_or_default();
        let mut s = format!("{index},{task},{}", self.gripper);
        for j in self.joints {
            s.push_str(&format!(",{j}"));
        }
        s.push(',');
        let objects: Vec<String> = self.objects.iter().map(SceneObject::to_compact).collect();
        s.push_str(&objects.join(";"));
        s
    }

    fn parse_row(line: &str) -> Result<(u64, StillLabel), String> {
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        if f.len() != 10 {
            return Err(format!("expected 10 columns, found {}", f.len()));
        }
        let index = f[0]
            .parse::<u64>()
            .map_err(|_| format!("index {:?} is not a non-negative integer", f[0]))?;
        let task = if f[1].is_empty() {
            None
        } else {
            Some(f[1].parse::<TaskSpec>().map_err(|e| e.to_string())?)
        };
        let num = |i: usize, name: &str| match f[i].parse::<f32>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(format!("{name} {:?} is not a finite number", f[i])),
        };
        let gripper = num(2, "gripper")?;
        let mut joints = [0.0; 6];
        for (k, j) in joints.iter_mut().enumerate() {
            *j = num(3 + k, &format!("joint{}", k + 1))?;
        }
        let objects = f[9]
            .split(';')
            .filter(|s| !s.is_empty())
            .map(SceneObject::from_compact)
            .collect::<Result<_, _>>()?;
        Ok((
            index,
            StillLabel {
                task,
                gripper,
                joints,
                objects,
            },
        ))
    }

    fn check(&self) -> Result<(), String> {
        if !self.gripper.is_finite() || self.joints.iter().any(|j| !j.is_finite()) {
            return Err("gripper and joints must be finite".into());
        }
        for o in &self.objects {
            if !(o.x.is_finite() && o.y.is_finite() && o.yaw.is_finite()) {
                return Err(format!("object {} has a non-finite pose", o.to_compact()));
            }
        }
        Ok(())
    }
}

fn frame_path(dir: &Path, index: u64) -> PathBuf {
    dir.join(FRAMES_DIR).join(format!("{index:06}.png"))
}

/// Parses `labels.csv`; returns the labels and the byte length of the
/// complete (newline-terminated) lines.
fn read_labels(path: &Path) -> Result<(Vec<StillLabel>, usize)> {
    let text = fsio::read_string(path)?;
    let complete = text.rfind('\n').map_or(0, |i| i + 1);
    let mut labels = Vec::new();
    let mut lines = text[..complete].lines().enumerate();
    match lines.next() {
        Some((_, h)) if h.trim() == LABELS_HEADER => {}
        _ => {
            return Err(DataError::Csv {
                path: path.to_owned(),
                line: 1,
                message: format!("expected the header {LABELS_HEADER:?}"),
            });
        }
    }
    for (i, line) in lines {
        if line.trim().is_empty() {
            continue;
        }
        let err = |message: String| DataError::Csv {
            path: path.to_owned(),
            line: i + 1,
            message,
        };
        let (index, label) = StillLabel::parse_row(line).map_err(err)?;
        if index != labels.len() as u64 {
            return Err(err(format!(
                "index {index} out of sequence, expected {}",
                labels.len()
            )));
        }
        labels.push(label);
    }
    Ok((labels, complete))
}

fn count(labels: &[StillLabel]) -> Counts {
    let mut c = Counts::default();
    for l in labels {
        c.add(l.task, 0, 1);
    }
    c
}

/// Writes a still-image set.
#[derive(Debug)]
pub struct StillsWriter {
    dir: PathBuf,
    manifest: Manifest,
    labels: File,
    next: u64,
    finished: bool,
}

impl StillsWriter {
    /// Starts a new set in `dir`, which must be missing or empty;
    /// `header.kind` must be `empty` or `real-clutter`.
    pub fn create(dir: impl AsRef<Path>, header: ManifestHeader) -> Result<StillsWriter> {
        let dir = dir.as_ref().to_owned();
        let manifest = Manifest::new(header);
        manifest.check(&Manifest::path(&dir))?;
        manifest.expect_kind(&dir, |k| k.is_stills(), KINDS)?;
        fsio::create_empty_dir(&dir)?;
        fsio::create_dir_all(&dir.join(FRAMES_DIR))?;
        let labels_path = dir.join(LABELS_FILE);
        fsio::write_synced(&labels_path, format!("{LABELS_HEADER}\n").as_bytes())?;
        manifest.write(&dir)?;
        let labels = open_append(&labels_path)?;
        Ok(StillsWriter {
            dir,
            manifest,
            labels,
            next: 0,
            finished: false,
        })
    }

    /// Reopens a set to add frames; drops what a crash left behind (an
    /// unterminated label line, frames without a label, temp files) and
    /// recomputes the manifest counts.
    pub fn append(dir: impl AsRef<Path>) -> Result<StillsWriter> {
        let dir = dir.as_ref().to_owned();
        let mut manifest = Manifest::read(&dir)?;
        manifest.expect_kind(&dir, |k| k.is_stills(), KINDS)?;
        let labels_path = dir.join(LABELS_FILE);
        let (labels, complete) = read_labels(&labels_path)?;
        let len = std::fs::metadata(&labels_path)
            .map_err(|e| DataError::io("stat", &labels_path, e))?
            .len();
        if len != complete as u64 {
            let f = OpenOptions::new()
                .write(true)
                .open(&labels_path)
                .map_err(|e| DataError::io("open", &labels_path, e))?;
            f.set_len(complete as u64)
                .and_then(|()| f.sync_all())
                .map_err(|e| DataError::io("truncate", &labels_path, e))?;
        }
        let n = labels.len() as u64;
        let frames = dir.join(FRAMES_DIR);
        for name in fsio::list_names(&frames)? {
            let stray = match name.strip_suffix(".png").map(str::parse::<u64>) {
                Some(Ok(i)) => i >= n,
                _ => name.starts_with('.'),
            };
            if stray {
                fsio::remove_file_if_exists(&frames.join(name))?;
            }
        }
        fsio::remove_file_if_exists(&fsio::tmp_path(&Manifest::path(&dir)))?;
        for l in &labels {
            if let Some(t) = l.task {
                manifest.note_task(t);
            }
        }
        manifest.counts = count(&labels);
        manifest.write(&dir)?;
        let labels = open_append(&labels_path)?;
        Ok(StillsWriter {
            dir,
            manifest,
            labels,
            next: n,
            finished: false,
        })
    }

    /// The manifest (counts as of the last push).
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Number of frames in the set.
    pub fn len(&self) -> u64 {
        self.next
    }

    /// Whether the set has no frames.
    pub fn is_empty(&self) -> bool {
        self.next == 0
    }

    /// Adds a frame and its label durably; returns its index.
    pub fn push(&mut self, frame: &RgbImage, label: &StillLabel) -> Result<u64> {
        let index = self.next;
        let path = frame_path(&self.dir, index);
        fsio::check_size(&path, self.manifest.image_size(), frame.dimensions())?;
        label
            .check()
            .map_err(|m| DataError::Argument(format!("still frame {index}: {m}")))?;
        fsio::write_png_rgb_atomic(&path, frame)?;
        let labels_path = self.dir.join(LABELS_FILE);
        let line = format!("{}\n", label.to_row(index));
        self.labels
            .write_all(line.as_bytes())
            .and_then(|()| self.labels.sync_data())
            .map_err(|e| DataError::io("append to", &labels_path, e))?;
        self.next += 1;
        self.manifest.counts.add(label.task, 0, 1);
        if let Some(t) = label.task {
            self.manifest.note_task(t);
        }
        Ok(index)
    }

    /// Writes the final manifest. (Dropping the writer also tries to.)
    pub fn finish(mut self) -> Result<Manifest> {
        self.finished = true;
        self.manifest.write(&self.dir)?;
        Ok(self.manifest.clone())
    }
}

impl Drop for StillsWriter {
    fn drop(&mut self) {
        if !self.finished {
            let _ = self.manifest.write(&self.dir);
        }
    }
}

fn open_append(path: &Path) -> Result<File> {
    OpenOptions::new()
        .append(true)
        .open(path)
        .map_err(|e| DataError::io("open for append", path, e))
}

/// A still-image set opened for reading.
#[derive(Debug, Clone)]
pub struct StillSet {
    dir: PathBuf,
    manifest: Manifest,
    labels: Vec<StillLabel>,
}

impl StillSet {
    /// Opens the set in `dir`: reads the manifest and the labels and checks
    /// that every labelled frame exists (frames are decoded on demand).
    pub fn open(dir: impl AsRef<Path>) -> Result<StillSet> {
        let dir = dir.as_ref().to_owned();
        let manifest = Manifest::read(&dir)?;
        manifest.expect_kind(&dir, |k| k.is_stills(), KINDS)?;
        let (labels, _) = read_labels(&dir.join(LABELS_FILE))?;
        let present: HashSet<String> = fsio::list_names(&dir.join(FRAMES_DIR))?
            .into_iter()
            .collect();
        for i in 0..labels.len() as u64 {
            let path = frame_path(&dir, i);
            if !path
                .file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| present.contains(n))
            {
                return Err(DataError::MissingFrame { path });
            }
        }
        Ok(StillSet {
            dir,
            manifest,
            labels,
        })
    }

    /// The manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.labels.len()
    }

    /// Whether the set is empty.
    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }

    /// All labels, index = position.
    pub fn labels(&self) -> &[StillLabel] {
        &self.labels
    }

    /// The label of frame `i`.
    pub fn label(&self, i: usize) -> Option<&StillLabel> {
        self.labels.get(i)
    }

    /// Path of frame `i`.
    pub fn frame_path(&self, i: usize) -> PathBuf {
        frame_path(&self.dir, i as u64)
    }

    /// Decodes frame `i`, checking its size.
    pub fn frame(&self, i: usize) -> Result<RgbImage> {
        if i >= self.len() {
            return Err(DataError::Argument(format!(
                "{}: frame {i} out of range (the set has {})",
                self.dir.display(),
                self.len()
            )));
        }
        fsio::read_rgb_sized(&self.frame_path(i), self.manifest.image_size())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::manifest::DatasetKind;
    use crate::testutil::{RED_BOWL, TempDir, frame};
    use asor_proto::task::{Colour, Shape};

    fn label(i: usize) -> StillLabel {
        let f = i as f32;
        StillLabel {
            task: (i % 2 == 1).then_some(TaskSpec::PAPER[i % 10]),
            gripper: 1.0 - f / 9.0,
            joints: [0.7 + f / 3.0, 0.8, 0.6, 0.75, 0.675, 0.0],
            objects: (0..i % 3)
                .map(|k| SceneObject {
                    shape: if k == 0 { RED_BOWL.0 } else { Shape::QrBox },
                    colour: if k == 0 {
                        RED_BOWL.1
                    } else {
                        Colour::BlackWhite
                    },
                    x: 0.1 * f,
                    y: -0.3 + k as f32 / 7.0,
                    yaw: 1.0 / 3.0,
                })
                .collect(),
        }
    }

    fn header() -> ManifestHeader {
        ManifestHeader::new(DatasetKind::RealClutter, 9, 5)
    }

    #[test]
    fn round_trip_and_append() {
        let t = TempDir::new("stills");
        let dir = t.path().join("rc");
        let mut w = StillsWriter::create(&dir, header()).unwrap();
        for i in 0..4 {
            assert_eq!(w.push(&frame(9, 5, i as u8), &label(i)).unwrap(), i as u64);
        }
        assert!(w.push(&frame(8, 5, 0), &label(0)).is_err(), "wrong size");
        let m = w.finish().unwrap();
        assert_eq!(m.counts.frames, 4);
        assert_eq!(m.counts.per_task.len(), 2);

        let mut w = StillsWriter::append(&dir).unwrap();
        assert_eq!(w.len(), 4);
        w.push(&frame(9, 5, 4), &label(4)).unwrap();
        drop(w);

        let s = StillSet::open(&dir).unwrap();
        assert_eq!(s.len(), 5);
        assert_eq!(s.manifest().counts.frames, 5);
        assert_eq!(s.manifest().header.kind, DatasetKind::RealClutter);
        for i in 0..5 {
            assert_eq!(s.label(i).unwrap(), &label(i), "label {i}");
            assert_eq!(s.frame(i).unwrap(), frame(9, 5, i as u8));
        }
        assert!(s.frame(5).is_err());
        let text = std::fs::read_to_string(dir.join(LABELS_FILE)).unwrap();
        assert!(text.starts_with(LABELS_HEADER));
        assert!(text.contains(",pick up the white towel,"), "{text}");
        assert!(
            text.contains("bowl:red:0.2:-0.3:0.33333334;qr-box:black-white:"),
            "{text}"
        );
    }

    #[test]
    fn crash_leftovers_are_ignored_then_cleaned() {
        let t = TempDir::new("stills-crash");
        let dir = t.path().join("e");
        let mut h = header();
        h.kind = DatasetKind::Empty;
        let mut w = StillsWriter::create(&dir, h).unwrap();
        w.push(&frame(9, 5, 0), &label(0)).unwrap();
        w.push(&frame(9, 5, 1), &label(1)).unwrap();
        drop(w);
        // Crash while pushing frame 2 (written, label torn) and frame 3
        // (temp file only).
        frame(9, 5, 2).save(dir.join("frames/000002.png")).unwrap();
        std::fs::write(dir.join("frames/.000003.png.tmp"), b"junk").unwrap();
        let mut f = OpenOptions::new()
            .append(true)
            .open(dir.join(LABELS_FILE))
            .unwrap();
        f.write_all(b"2,,0.5,0.1").unwrap();
        drop(f);

        assert_eq!(StillSet::open(&dir).unwrap().len(), 2);
        let mut w = StillsWriter::append(&dir).unwrap();
        assert!(!dir.join("frames/000002.png").exists());
        assert!(!dir.join("frames/.000003.png.tmp").exists());
        w.push(&frame(9, 5, 7), &label(7)).unwrap();
        w.finish().unwrap();
        let s = StillSet::open(&dir).unwrap();
        assert_eq!(s.len(), 3);
        assert_eq!(s.label(2).unwrap(), &label(7));
        assert_eq!(s.frame(2).unwrap(), frame(9, 5, 7));
    }

    #[test]
    fn rejects_bad_sets() {
        let t = TempDir::new("stills-bad");
        let dir = t.path().join("s");
        let mut w = StillsWriter::create(&dir, header()).unwrap();
        w.push(&frame(9, 5, 0), &label(0)).unwrap();
        w.push(&frame(9, 5, 1), &label(1)).unwrap();
        w.finish().unwrap();
        std::fs::remove_file(dir.join("frames/000001.png")).unwrap();
        let err = StillSet::open(&dir).unwrap_err();
        assert!(matches!(err, DataError::MissingFrame { .. }), "{err}");
        assert!(err.to_string().contains("000001.png"), "{err}");
        let labels = dir.join(LABELS_FILE);
        std::fs::write(
            &labels,
            format!("{LABELS_HEADER}\n0,,1,0,0,0,0,0,0,cup:red:0:0:0\n"),
        )
        .unwrap();
        let err = StillSet::open(&dir).unwrap_err();
        assert!(
            err.to_string().contains("labels.csv:2") && err.to_string().contains("cup"),
            "{err}"
        );
        std::fs::write(&labels, format!("{LABELS_HEADER}\n1,,1,0,0,0,0,0,0,\n")).unwrap();
        assert!(
            StillSet::open(&dir)
                .unwrap_err()
                .to_string()
                .contains("out of sequence")
        );
        let mut h = header();
        h.kind = DatasetKind::Demos;
        assert!(matches!(
            StillsWriter::create(t.path().join("x"), h),
            Err(DataError::WrongKind { .. })
        ));
    }
}
