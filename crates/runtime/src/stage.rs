//! What the processing stages share: why an input was not processed, and
//! how that is counted, once, in the service's health.

use crate::Stats;

/// Why a stage did not process an input. Nothing is published for it and
/// the service goes on.
#[derive(Debug, thiserror::Error)]
pub enum Dropped {
    /// No task is known yet (the episode driver republishes it every second).
    #[error("no task yet")]
    NoTask,
    /// The input belongs to another episode than the current task's.
    #[error("input of episode {got}, the current episode is {current}")]
    OtherEpisode {
        /// The input's episode.
        got: u64,
        /// The stage's episode.
        current: u64,
    },
    /// The input decoded but does not fit this stage (sizes, shapes).
    #[error("input does not fit: {0}")]
    Mismatch(String),
    /// The model refused or failed on the input.
    #[error("model: {0}")]
    Model(String),
}

impl Dropped {
    /// Counts the drop in `stats` (stale for episode mismatches, malformed
    /// otherwise) and logs it at a level that fits: a missing task or an old
    /// episode is routine, a mismatch is not.
    pub fn count(&self, stats: &Stats) {
        match self {
            Dropped::NoTask | Dropped::OtherEpisode { .. } => {
                Stats::add(&stats.dropped_stale, 1);
                tracing::debug!(reason = %self, "input dropped");
            }
            Dropped::Mismatch(_) | Dropped::Model(_) => {
                Stats::add(&stats.dropped_malformed, 1);
                tracing::warn!(reason = %self, "input dropped");
            }
        }
    }
}
