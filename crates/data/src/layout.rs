//! Names of the files and directories of an episodic dataset:
//!
//! ```text
//! DIR/manifest.json
//! DIR/episodes/<id>/episode.json
//! DIR/episodes/<id>/steps.csv
//! DIR/episodes/<id>/camera-1/<timestamp>.png
//! DIR/.partial/<id>/...          (episodes being written; ignored by readers)
//! ```

use std::path::{Path, PathBuf};

use crate::error::{DataError, Result};
use crate::fsio;

/// Directory of finished episodes.
pub const EPISODES_DIR: &str = "episodes";
/// Directory of episodes being written.
pub const PARTIAL_DIR: &str = ".partial";
/// Camera directory inside an episode.
pub const CAMERA_DIR: &str = "camera-1";
/// Episode metadata file.
pub const EPISODE_FILE: &str = "episode.json";
/// Steps CSV file.
pub const STEPS_FILE: &str = "steps.csv";

/// The id of the `n`-th episode: zero-padded to 6 digits (`000042`).
pub fn episode_id(n: u64) -> String {
    format!("{n:06}")
}

/// Parses an episode id (all ASCII digits) back to its number.
pub fn parse_episode_id(id: &str) -> Option<u64> {
    if id.is_empty() || !id.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    id.parse().ok()
}

/// File name of the frame of the step with this timestamp.
pub fn frame_file_name(timestamp: u64) -> String {
    format!("{timestamp}.png")
}

/// Lists the finished episodes of the dataset in `dir` as `(number, id)`,
/// in numeric order. Hidden entries are ignored; any other entry whose name
/// is not an id is an error.
pub(crate) fn list_episodes(dir: &Path) -> Result<Vec<(u64, String)>> {
    let episodes = dir.join(EPISODES_DIR);
    let mut ids = Vec::new();
    for name in fsio::list_names(&episodes)? {
        if name.starts_with('.') {
            continue;
        }
        match parse_episode_id(&name) {
            Some(n) if episodes.join(&name).is_dir() => ids.push((n, name)),
            _ => {
                return Err(DataError::invalid(
                    &episodes.join(&name),
                    "unexpected entry: episode directories are named by a number",
                ));
            }
        }
    }
    ids.sort();
    for pair in ids.windows(2) {
        if pair[0].0 == pair[1].0 {
            return Err(DataError::invalid(
                &episodes,
                format!(
                    "episodes {} and {} have the same number",
                    pair[0].1, pair[1].1
                ),
            ));
        }
    }
    Ok(ids)
}

/// `DIR/episodes/<id>`.
pub(crate) fn episode_dir(dir: &Path, id: &str) -> PathBuf {
    dir.join(EPISODES_DIR).join(id)
}

/// `DIR/.partial/<id>`.
pub(crate) fn partial_dir(dir: &Path, id: &str) -> PathBuf {
    dir.join(PARTIAL_DIR).join(id)
}

/// Removes everything under `DIR/.partial` (left by a crash) and recreates
/// it empty.
pub(crate) fn clean_partial(dir: &Path) -> Result<()> {
    let partial = dir.join(PARTIAL_DIR);
    fsio::remove_dir_all_if_exists(&partial)?;
    fsio::create_dir_all(&partial)?;
    fsio::sync_dir(dir)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_zero_padded_and_parse_back() {
        assert_eq!(episode_id(0), "000000");
        assert_eq!(episode_id(42), "000042");
        assert_eq!(episode_id(1_234_567), "1234567");
        assert_eq!(parse_episode_id("000042"), Some(42));
        assert_eq!(parse_episode_id("1234567"), Some(1_234_567));
        assert_eq!(parse_episode_id("-1"), None);
        assert_eq!(parse_episode_id(""), None);
        assert_eq!(parse_episode_id("00a"), None);
    }
}
