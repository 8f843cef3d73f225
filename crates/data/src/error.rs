//! The one error type of this crate.
//!
//! Every variant names the file or directory at fault and says what is wrong
//! with it. Inner errors (I/O, JSON, image codecs) are part of the message, so
//! printing an error with `{}` alone tells the whole story.

use std::path::{Path, PathBuf};

use crate::manifest::DatasetKind;

/// Result alias used throughout the crate.
pub type Result<T, E = DataError> = std::result::Result<T, E>;

/// Everything that can go wrong reading or writing a dataset.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// An operating-system call on `path` failed.
    #[error("cannot {action} {}: {error}", path.display())]
    Io {
        /// What was being done, e.g. "read", "rename into place".
        action: &'static str,
        /// The file or directory.
        path: PathBuf,
        /// The underlying error.
        error: std::io::Error,
    },
    /// A JSON file does not parse, or does not have the expected fields.
    #[error("bad JSON in {}: {error}", path.display())]
    Json {
        /// The JSON file.
        path: PathBuf,
        /// The underlying error.
        error: serde_json::Error,
    },
    /// An image could not be decoded or encoded.
    #[error("bad image {}: {error}", path.display())]
    Image {
        /// The image file.
        path: PathBuf,
        /// The underlying error.
        error: image::ImageError,
    },
    /// A Parquet file could not be written (or an Arrow array for it built).
    #[cfg(feature = "lerobot")]
    #[error("cannot write Parquet {}: {error}", path.display())]
    Parquet {
        /// The Parquet file.
        path: PathBuf,
        /// The underlying error.
        error: parquet::errors::ParquetError,
    },
    /// A CSV file has a malformed line.
    #[error("{}:{line}: {message}", path.display())]
    Csv {
        /// The CSV file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong with that line.
        message: String,
    },
    /// [`crate::DatasetWriter::create`] (or another `create`) was pointed at
    /// a directory that already holds files.
    #[error("refusing to create a dataset in {}: the directory exists and is not empty", path.display())]
    NotEmpty {
        /// The directory.
        path: PathBuf,
    },
    /// An image does not have the size the dataset declares.
    #[error("{}: image is {}x{}, the dataset declares {}x{}", path.display(), found.0, found.1, expected.0, expected.1)]
    ImageSize {
        /// The image file (or the episode it was pushed to).
        path: PathBuf,
        /// Width and height the manifest declares.
        expected: (u32, u32),
        /// Width and height found.
        found: (u32, u32),
    },
    /// A frame listed by a CSV row has no image file.
    #[error("missing frame {}", path.display())]
    MissingFrame {
        /// The image file that should exist.
        path: PathBuf,
    },
    /// One episode of a dataset is unusable.
    #[error("bad episode {}: {reason}", path.display())]
    Episode {
        /// The episode directory.
        path: PathBuf,
        /// What is wrong with it.
        reason: Box<DataError>,
    },
    /// The manifest says the directory holds another kind of dataset.
    #[error("{} holds a `{found}` dataset, expected {expected}", path.display())]
    WrongKind {
        /// The dataset directory.
        path: PathBuf,
        /// The kind the manifest declares.
        found: DatasetKind,
        /// What the caller can read or write.
        expected: &'static str,
    },
    /// The manifest was written by a newer version of this crate.
    #[error("{}: format version {found} is not supported (this build reads up to {supported})", path.display())]
    UnsupportedVersion {
        /// The manifest file.
        path: PathBuf,
        /// Version found.
        found: u32,
        /// Newest version this build understands.
        supported: u32,
    },
    /// Anything else wrong with the contents of a file or directory.
    #[error("{}: {message}", path.display())]
    Invalid {
        /// The file or directory.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A caller passed an argument that cannot be honoured (index out of
    /// range, zero step size, a value that cannot be stored, ...).
    #[error("{0}")]
    Argument(String),
    /// The importer found nothing it could import.
    #[error("nothing importable under {}: {} demo(s) skipped{}", path.display(), skipped.len(), first_reason(skipped))]
    NothingToImport {
        /// The source root.
        path: PathBuf,
        /// Each skipped demo with the reason.
        skipped: Vec<String>,
    },
}

fn first_reason(skipped: &[String]) -> String {
    match skipped.first() {
        Some(s) => format!(" (first: {s})"),
        None => String::new(),
    }
}

impl DataError {
    /// An I/O error on `path` while doing `action`.
    pub(crate) fn io(action: &'static str, path: &Path, error: std::io::Error) -> DataError {
        DataError::Io {
            action,
            path: path.to_owned(),
            error,
        }
    }

    /// A content error on `path`.
    pub(crate) fn invalid(path: &Path, message: impl Into<String>) -> DataError {
        DataError::Invalid {
            path: path.to_owned(),
            message: message.into(),
        }
    }

    /// Wraps `self` as a problem of the episode in `dir`.
    pub(crate) fn in_episode(self, dir: &Path) -> DataError {
        DataError::Episode {
            path: dir.to_owned(),
            reason: Box::new(self),
        }
    }
}
