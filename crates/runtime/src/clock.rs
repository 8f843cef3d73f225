//! The one clock of a service process. Cores never read it: the shell
//! reads it once per event and passes a [`Now`] in.

use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// The time of one event, as the shell read it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Now {
    /// Wall time in ns since the Unix epoch (capture times, latencies).
    pub wall_ns: u64,
    /// Monotonic time since the service started (watchdogs, periods).
    pub since_start: Duration,
}

/// Reads the wall clock and the monotonic one from a fixed start.
#[derive(Debug, Clone, Copy)]
pub struct Clock {
    start: Instant,
}

impl Clock {
    /// A clock whose monotonic time starts now.
    pub fn start() -> Clock {
        Clock {
            start: Instant::now(),
        }
    }

    /// The time now.
    pub fn now(&self) -> Now {
        Now {
            wall_ns: wall_ns(),
            since_start: self.start.elapsed(),
        }
    }
}

/// Wall time in ns since the Unix epoch (0 before it).
pub fn wall_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}
