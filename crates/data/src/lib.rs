//! ASOR datasets on disk.
//!
//! * [`csv`]: the steps CSV in the authors' column layout ([`Step`]).
//! * [`episode`], [`manifest`], [`layout`]: what an episodic dataset holds.
//! * [`writer`]: the crash-safe [`DatasetWriter`] / [`EpisodeWriter`].
//! * [`reader`]: [`Dataset`] / [`Episode`] for the trainer.
//! * [`stills`]: still-image sets (O_E, O_RC).
//! * [`cutouts`]: the RGBA cut-out library; [`mod@paste`]: the authors' paste
//!   augmentation.
//! * [`import`]: importer for the authors' public layout.
//! * `lerobot` (feature `lerobot`): export of an episodic dataset in the LeRobot format.
//!
//! Layout of an episodic dataset (kinds `demos`, `imported`):
//!
//! ```text
//! DIR/manifest.json
//! DIR/episodes/000000/episode.json
//! DIR/episodes/000000/steps.csv
//! DIR/episodes/000000/camera-1/<timestamp>.png
//! DIR/.partial/...      episodes being written, invisible to readers
//! ```
#![deny(missing_docs)]

pub mod csv;
pub mod cutouts;
pub mod episode;
pub mod error;
mod fsio;
pub mod import;
pub mod layout;
#[cfg(feature = "lerobot")]
pub mod lerobot;
pub mod manifest;
pub mod paste;
pub mod reader;
pub mod stills;
pub mod writer;

#[cfg(test)]
mod testutil;

pub use csv::{STEPS_HEADER, Step};
pub use cutouts::{Cutout, CutoutLibrary, CutoutWriter};
pub use episode::{EpisodeMeta, SceneObject};
pub use error::{DataError, Result};
pub use import::{ImportOptions, ImportReport, import_authors};
#[cfg(feature = "lerobot")]
pub use lerobot::{LeRobotOptions, LeRobotReport, export_lerobot};
pub use manifest::{DatasetKind, Manifest, ManifestHeader};
pub use paste::{PasteJitter, grid_cell_origin, paste, paste_in_cell};
pub use reader::{Dataset, Episode, SequenceStart};
pub use stills::{StillLabel, StillSet, StillsWriter};
pub use writer::{DatasetWriter, EpisodeWriter};
