//! The command watchdog: a pure state machine, time passed in.
//!
//! The arm bridge feeds it every valid command and a periodic tick. If no
//! valid command arrives within the timeout, it says [`WatchdogAction::Hold`]
//! once: the bridge stops sending new targets, so the servos stay at the last
//! safe target. The next valid command resumes.

use std::time::Duration;

/// The default timeout: half a second, five commands at the authors' 10 Hz.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_millis(500);

/// Where the watchdog stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum WatchdogState {
    /// No valid command yet.
    Waiting,
    /// Valid commands arrive in time.
    Running,
    /// The last valid command is older than the timeout.
    Holding,
}

/// What happened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum WatchdogEvent {
    /// A valid command arrived.
    Command,
    /// Time passed (a periodic tick).
    Tick,
}

/// What the bridge must do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum WatchdogAction {
    /// Execute the command.
    Forward,
    /// The timeout just passed: hold the arm (reported once per hold).
    Hold,
    /// The command ends a hold: execute it and report the resume.
    Resume,
    /// Nothing to do.
    None,
}

/// The watchdog. `now` is any monotonic time since a fixed start.
#[derive(Debug, Clone)]
pub struct Watchdog {
    timeout: Duration,
    state: WatchdogState,
    last: Duration,
    holds: u64,
}

impl Watchdog {
    /// A watchdog waiting for its first command.
    pub fn new(timeout: Duration) -> Watchdog {
        Watchdog {
            timeout,
            state: WatchdogState::Waiting,
            last: Duration::ZERO,
            holds: 0,
        }
    }

    /// The timeout.
    pub fn timeout(&self) -> Duration {
        self.timeout
    }

    /// The current state.
    pub fn state(&self) -> WatchdogState {
        self.state
    }

    /// How many times the watchdog has held the arm.
    pub fn holds(&self) -> u64 {
        self.holds
    }

    /// Advances the state machine. A time earlier than the last command
    /// (a clock step back) counts as no time passed.
    pub fn step(&mut self, now: Duration, event: WatchdogEvent) -> WatchdogAction {
        match event {
            WatchdogEvent::Command => {
                let was = self.state;
                self.state = WatchdogState::Running;
                self.last = now;
                if was == WatchdogState::Holding {
                    WatchdogAction::Resume
                } else {
                    WatchdogAction::Forward
                }
            }
            WatchdogEvent::Tick => {
                if self.state == WatchdogState::Running
                    && now.saturating_sub(self.last) > self.timeout
                {
                    self.state = WatchdogState::Holding;
                    self.holds += 1;
                    WatchdogAction::Hold
                } else {
                    WatchdogAction::None
                }
            }
        }
    }
}

impl Default for Watchdog {
    fn default() -> Self {
        Watchdog::new(DEFAULT_TIMEOUT)
    }
}
