//! The dataset manifest, `DIR/manifest.json`, shared by every dataset kind.

use std::fmt;
use std::path::{Path, PathBuf};

use asor_proto::task::{Action, Colour, Shape, TaskSpec};
use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};
use crate::fsio;

/// Version of the on-disk layout written by this crate.
pub const FORMAT_VERSION: u32 = 1;

/// File name of the manifest inside a dataset directory.
pub const MANIFEST_FILE: &str = "manifest.json";

/// What a dataset directory holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DatasetKind {
    /// Simulated demonstrations, O_D (episodes).
    Demos,
    /// Arm-only frames of an empty table, O_E (still images).
    Empty,
    /// Library of RGBA object cut-outs.
    Cutouts,
    /// Frames of random real objects with the target among them, O_RC
    /// (still images).
    RealClutter,
    /// Demonstrations imported from the authors' layout (episodes).
    Imported,
}

impl DatasetKind {
    /// The name used in the manifest.
    pub fn name(self) -> &'static str {
        match self {
            DatasetKind::Demos => "demos",
            DatasetKind::Empty => "empty",
            DatasetKind::Cutouts => "cutouts",
            DatasetKind::RealClutter => "real-clutter",
            DatasetKind::Imported => "imported",
        }
    }

    /// Kinds stored as episodes (`episodes/<id>/`).
    pub fn is_episodic(self) -> bool {
        matches!(self, DatasetKind::Demos | DatasetKind::Imported)
    }

    /// Kinds stored as still images (`frames/` + `labels.csv`).
    pub fn is_stills(self) -> bool {
        matches!(self, DatasetKind::Empty | DatasetKind::RealClutter)
    }
}

impl fmt::Display for DatasetKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An action of the vocabulary with its numeric code.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct VocabAction {
    /// The action.
    pub action: Action,
    /// The authors' code (5001, 5002).
    pub code: u32,
}

/// The task vocabulary in id order (one-hot index = position).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Vocabulary {
    /// Actions with their codes.
    pub actions: Vec<VocabAction>,
    /// Shapes in id order.
    pub shapes: Vec<Shape>,
    /// Colours in id order.
    pub colours: Vec<Colour>,
}

impl Vocabulary {
    /// The vocabulary of this build of `asor-proto`.
    pub fn current() -> Vocabulary {
        Vocabulary {
            actions: Action::ALL
                .into_iter()
                .map(|action| VocabAction {
                    action,
                    code: action.code(),
                })
                .collect(),
            shapes: Shape::ALL.to_vec(),
            colours: Colour::ALL.to_vec(),
        }
    }
}

/// Episode and frame counts of one task.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TaskCount {
    /// The task.
    pub task: TaskSpec,
    /// Number of episodes (still-image sets: 0).
    pub episodes: u64,
    /// Number of frames.
    pub frames: u64,
}

/// Dataset totals. For episodic datasets these may lag the directory by one
/// episode after a crash; readers trust the directory.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counts {
    /// Number of episodes (still-image sets and cut-out libraries: 0).
    pub episodes: u64,
    /// Number of frames (cut-out libraries: number of cut-outs).
    pub frames: u64,
    /// Per-task counts, in order of first appearance.
    pub per_task: Vec<TaskCount>,
}

impl Counts {
    /// Adds `episodes` episodes with `frames` frames in total, of `task`
    /// if known.
    pub fn add(&mut self, task: Option<TaskSpec>, episodes: u64, frames: u64) {
        self.episodes += episodes;
        self.frames += frames;
        if let Some(task) = task {
            match self.per_task.iter_mut().find(|c| c.task == task) {
                Some(c) => {
                    c.episodes += episodes;
                    c.frames += frames;
                }
                None => self.per_task.push(TaskCount {
                    task,
                    episodes,
                    frames,
                }),
            }
        }
    }
}

/// What the producer of a dataset says about it; the writers add the rest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ManifestHeader {
    /// What the dataset holds.
    pub kind: DatasetKind,
    /// Tasks the dataset is meant for; writers append any task they see that
    /// is not listed.
    pub tasks: Vec<TaskSpec>,
    /// Frame width in pixels (cut-out libraries: the full frame width).
    pub image_width: u32,
    /// Frame height in pixels (cut-out libraries: the full frame height).
    pub image_height: u32,
    /// Master seed of the producer.
    pub seed: u64,
    /// Version string of the simulator (or other source) that made the data.
    pub simulator: String,
    /// Free-text description of the clutter regime.
    pub clutter: String,
    /// The command line that created the dataset.
    pub command_line: String,
}

impl ManifestHeader {
    /// A header with empty strings, seed 0 and no tasks.
    pub fn new(kind: DatasetKind, image_width: u32, image_height: u32) -> ManifestHeader {
        ManifestHeader {
            kind,
            tasks: Vec::new(),
            image_width,
            image_height,
            seed: 0,
            simulator: String::new(),
            clutter: String::new(),
            command_line: String::new(),
        }
    }
}

/// Contents of `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Layout version ([`FORMAT_VERSION`]).
    pub format_version: u32,
    /// The producer's description.
    #[serde(flatten)]
    pub header: ManifestHeader,
    /// Vocabulary the task one-hots use.
    pub vocabulary: Vocabulary,
    /// Totals.
    pub counts: Counts,
}

impl Manifest {
    /// A fresh manifest with zero counts and the current vocabulary.
    pub fn new(header: ManifestHeader) -> Manifest {
        Manifest {
            format_version: FORMAT_VERSION,
            header,
            vocabulary: Vocabulary::current(),
            counts: Counts::default(),
        }
    }

    /// Path of the manifest of the dataset in `dir`.
    pub fn path(dir: &Path) -> PathBuf {
        dir.join(MANIFEST_FILE)
    }

    /// Frame size `(width, height)`.
    pub fn image_size(&self) -> (u32, u32) {
        (self.header.image_width, self.header.image_height)
    }

    /// Reads and checks the manifest of the dataset in `dir`.
    pub fn read(dir: &Path) -> Result<Manifest> {
        let path = Manifest::path(dir);
        if !path.exists() && dir.is_dir() {
            return Err(DataError::invalid(
                dir,
                format!("not a dataset: no {MANIFEST_FILE}"),
            ));
        }
        Manifest::parse(&fsio::read_string(&path)?, &path)
    }

    /// Parses and checks a manifest's JSON text; `path` is only used in
    /// error messages.
    pub fn parse(text: &str, path: &Path) -> Result<Manifest> {
        let path = path.to_owned();
        let m: Manifest = serde_json::from_str(text).map_err(|error| DataError::Json {
            path: path.clone(),
            error,
        })?;
        if m.format_version > FORMAT_VERSION || m.format_version == 0 {
            return Err(DataError::UnsupportedVersion {
                path,
                found: m.format_version,
                supported: FORMAT_VERSION,
            });
        }
        m.check(&path)?;
        Ok(m)
    }

    /// Errors if the declared sizes are unusable.
    pub(crate) fn check(&self, path: &Path) -> Result<()> {
        if self.header.image_width == 0 || self.header.image_height == 0 {
            return Err(DataError::invalid(
                path,
                format!(
                    "image size {}x{} is empty",
                    self.header.image_width, self.header.image_height
                ),
            ));
        }
        Ok(())
    }

    /// Errors unless the manifest in `dir` declares one of the kinds `ok`
    /// accepts.
    pub(crate) fn expect_kind(
        &self,
        dir: &Path,
        ok: fn(DatasetKind) -> bool,
        expected: &'static str,
    ) -> Result<()> {
        if ok(self.header.kind) {
            Ok(())
        } else {
            Err(DataError::WrongKind {
                path: dir.to_owned(),
                found: self.header.kind,
                expected,
            })
        }
    }

    /// Writes the manifest into `dir` atomically (temp file, fsync, rename,
    /// fsync of the directory).
    pub fn write(&self, dir: &Path) -> Result<()> {
        fsio::write_json_atomic(&Manifest::path(dir), self)
    }

    /// Adds `task` to the task list unless present.
    pub(crate) fn note_task(&mut self, task: TaskSpec) {
        if !self.header.tasks.contains(&task) {
            self.header.tasks.push(task);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_is_flat_and_round_trips() {
        let mut h = ManifestHeader::new(DatasetKind::RealClutter, 128, 96);
        h.tasks = TaskSpec::PAPER.to_vec();
        h.command_line = "asor record --seed 7".into();
        let mut m = Manifest::new(h);
        m.counts.add(Some(TaskSpec::PAPER[0]), 1, 40);
        m.counts.add(Some(TaskSpec::PAPER[0]), 1, 2);
        m.counts.add(None, 0, 5);
        assert_eq!(m.counts.frames, 47);
        assert_eq!(m.counts.per_task.len(), 1);
        assert_eq!(m.counts.per_task[0].frames, 42);
        let v = serde_json::to_value(&m).unwrap();
        assert_eq!(v["kind"], "real-clutter");
        assert_eq!(v["image_width"], 128);
        assert_eq!(v["vocabulary"]["actions"][1]["code"], 5002);
        assert_eq!(v["vocabulary"]["shapes"][2], "qr-box");
        assert_eq!(v["vocabulary"]["colours"][4], "red");
        let back: Manifest = serde_json::from_value(v).unwrap();
        assert_eq!(back, m);
    }
}
