//! The one error type of this crate.
//!
//! Every variant that concerns data on disk names the path at fault, so
//! printing an error with `{}` alone says what to fix.

use std::path::PathBuf;

use asor_data::DataError;

/// Everything that can go wrong opening the sources, validating a sampler
/// configuration or building a batch.
#[derive(Debug, thiserror::Error)]
pub enum AugmentError {
    /// A source directory does not exist (or is not a directory).
    #[error("{what} {} does not exist or is not a directory", path.display())]
    MissingDir {
        /// What the directory should hold, e.g. "demo set".
        what: &'static str,
        /// The directory.
        path: PathBuf,
    },
    /// Reading a source failed; the inner error names the file.
    #[error("{what}: {source}")]
    Data {
        /// What was being read, e.g. "demo set".
        what: &'static str,
        /// The directory (or file) being read.
        path: PathBuf,
        /// The underlying error (boxed: it is large).
        #[source]
        source: Box<DataError>,
    },
    /// A source's images are not square.
    #[error("{what} {}: images are {}x{}, but every source must be square", path.display(), found.0, found.1)]
    NotSquare {
        /// What the directory holds.
        what: &'static str,
        /// The directory.
        path: PathBuf,
        /// Width and height found.
        found: (u32, u32),
    },
    /// A source's images differ in size from the first demo set's.
    #[error(
        "{what} {}: images are {}x{}, but the demo set {} has {}x{}",
        path.display(), found.0, found.1, reference.display(), expected.0, expected.1
    )]
    ImageSize {
        /// What the directory holds.
        what: &'static str,
        /// The directory with the odd size.
        path: PathBuf,
        /// Its image size.
        found: (u32, u32),
        /// The demo set every size is compared with.
        reference: PathBuf,
        /// The demo set's image size.
        expected: (u32, u32),
    },
    /// An episode's task names an object the simulator does not know.
    #[error("{}: unknown task {task:?}: {reason}", path.display())]
    UnknownTask {
        /// The episode directory.
        path: PathBuf,
        /// The task sentence.
        task: String,
        /// Why it is unusable.
        reason: String,
    },
    /// A demo set has no episodes.
    #[error("demo set {} has no episodes", path.display())]
    NoEpisodes {
        /// The demo set directory.
        path: PathBuf,
    },
    /// A still-image set has no frames.
    #[error("{what} {} has no frames", path.display())]
    NoStills {
        /// What the directory holds.
        what: &'static str,
        /// The directory.
        path: PathBuf,
    },
    /// The cut-out library lacks an object at some grid cells.
    #[error("cut-out library {}: {object} is missing at cell(s) {cells:?} (every object needs all 16)", path.display())]
    MissingCutouts {
        /// The library directory.
        path: PathBuf,
        /// The object, e.g. `red bowl`.
        object: String,
        /// The missing cells (1..=16).
        cells: Vec<u8>,
    },
    /// No demo set was given.
    #[error("no demo set given")]
    NoDemos,
    /// The sampler configuration does not fit the sources.
    #[error("sampler configuration: {0}")]
    Config(String),
}

impl AugmentError {
    /// A [`AugmentError::Data`] error.
    pub fn data(what: &'static str, path: impl Into<PathBuf>, source: DataError) -> AugmentError {
        AugmentError::Data {
            what,
            path: path.into(),
            source: Box::new(source),
        }
    }
}
