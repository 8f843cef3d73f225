//! The supervisor's decisions, with no processes and no clock: which service
//! to start next, when a start has failed, whether and when an exited child
//! is restarted, and the order of stopping. The launcher's shell feeds it
//! what happened and the time, and does what it answers.
//!
//! Start-up is sequential: service `i + 1` starts once `i` is alive (its
//! liveliness token was seen). A child that exits or misses its ready
//! timeout during start-up fails the launch. After start-up a child that
//! exits is restarted (if its profile says so) after a back-off of 0.5 s,
//! doubling up to 10 s; a child that stayed up for 30 s starts again at
//! 0.5 s. Stopping goes in reverse start order.

use std::time::{Duration, Instant};

/// First restart delay.
pub const BACKOFF_START: Duration = Duration::from_millis(500);
/// Longest restart delay.
pub const BACKOFF_MAX: Duration = Duration::from_secs(10);
/// A child up this long counts as healthy: its next restart is quick again.
pub const BACKOFF_RESET: Duration = Duration::from_secs(30);

/// Delay before restart number `failures + 1` of a crash loop.
pub fn backoff(failures: u32) -> Duration {
    BACKOFF_START
        .saturating_mul(1u32 << failures.min(16))
        .min(BACKOFF_MAX)
}

/// What one service is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum State {
    /// Not started yet.
    Pending,
    /// Started during start-up, its token not seen yet.
    Starting {
        /// When it started.
        since: Instant,
        /// When it must be alive.
        deadline: Instant,
    },
    /// Running (alive, or restarted after start-up).
    Running {
        /// When this process started.
        since: Instant,
    },
    /// Exited; restarted at `at`.
    Backoff {
        /// When to restart.
        at: Instant,
    },
    /// Exited and not restarted.
    Down,
}

#[derive(Debug, Clone)]
struct Slot {
    restart: bool,
    ready_timeout: Duration,
    state: State,
    failures: u32,
    restarts: u32,
}

/// What the shell should do now.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Action {
    /// Start service `i` (the first time or again).
    Spawn(usize),
    /// Start-up failed: stop everything and report.
    Fail(usize, Failure),
}

/// Why start-up failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Failure {
    /// No liveliness token within the ready timeout.
    ReadyTimeout(Duration),
}

/// What happens after an exit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Exit {
    /// Restart after `after` (restart number `attempt`).
    Restart {
        /// Delay.
        after: Duration,
        /// 1 for the first restart.
        attempt: u32,
    },
    /// The profile says not to restart it; it stays down.
    StayDown,
    /// It exited during start-up: the launch fails.
    Fail,
    /// The launcher is stopping: expected.
    Stopping,
}

/// Supervision state of one profile's services.
#[derive(Debug, Clone)]
pub struct Supervisor {
    slots: Vec<Slot>,
    started_up: bool,
    stopping: bool,
}

impl Supervisor {
    /// Services in start order: `(restart, ready_timeout)` each.
    pub fn new(services: impl IntoIterator<Item = (bool, Duration)>) -> Supervisor {
        Supervisor {
            slots: services
                .into_iter()
                .map(|(restart, ready_timeout)| Slot {
                    restart,
                    ready_timeout,
                    state: State::Pending,
                    failures: 0,
                    restarts: 0,
                })
                .collect(),
            started_up: false,
            stopping: false,
        }
    }

    /// The state of service `i`.
    pub fn state(&self, i: usize) -> State {
        self.slots[i].state
    }

    /// Whether every service has been alive once.
    pub fn started_up(&self) -> bool {
        self.started_up
    }

    /// Restarts of service `i` so far.
    pub fn restarts(&self, i: usize) -> u32 {
        self.slots[i].restarts
    }

    /// What to do at `now`. Call after every event and at [`Self::next_deadline`].
    pub fn poll(&mut self, now: Instant) -> Vec<Action> {
        let mut out = Vec::new();
        if self.stopping {
            return out;
        }
        if !self.started_up {
            match self
                .slots
                .iter()
                .position(|s| !matches!(s.state, State::Running { .. }))
            {
                None => self.started_up = true,
                Some(i) => match self.slots[i].state {
                    State::Pending => out.push(Action::Spawn(i)),
                    State::Starting { deadline, .. } if now >= deadline => {
                        out.push(Action::Fail(
                            i,
                            Failure::ReadyTimeout(self.slots[i].ready_timeout),
                        ));
                    }
                    _ => {}
                },
            }
            return out;
        }
        for (i, s) in self.slots.iter().enumerate() {
            if let State::Backoff { at } = s.state
                && now >= at
            {
                out.push(Action::Spawn(i));
            }
        }
        out
    }

    /// Service `i` was started at `now`.
    pub fn spawned(&mut self, i: usize, now: Instant) {
        let s = &mut self.slots[i];
        s.state = if self.started_up {
            State::Running { since: now }
        } else {
            State::Starting {
                since: now,
                deadline: now + s.ready_timeout,
            }
        };
    }

    /// Service `i`'s liveliness token appeared.
    pub fn alive(&mut self, i: usize) {
        if let State::Starting { since, .. } = self.slots[i].state {
            self.slots[i].state = State::Running { since };
        }
    }

    /// Service `i`'s process exited at `now`.
    pub fn exited(&mut self, i: usize, now: Instant) -> Exit {
        let s = &mut self.slots[i];
        let since = match s.state {
            State::Running { since } | State::Starting { since, .. } => since,
            _ => now,
        };
        if self.stopping {
            s.state = State::Down;
            return Exit::Stopping;
        }
        if !self.started_up {
            s.state = State::Down;
            return Exit::Fail;
        }
        if !s.restart {
            s.state = State::Down;
            return Exit::StayDown;
        }
        if now.duration_since(since) >= BACKOFF_RESET {
            s.failures = 0;
        }
        let after = backoff(s.failures);
        s.failures += 1;
        s.restarts += 1;
        s.state = State::Backoff { at: now + after };
        Exit::Restart {
            after,
            attempt: s.restarts,
        }
    }

    /// When [`Self::poll`] may next have something to do.
    pub fn next_deadline(&self) -> Option<Instant> {
        if self.stopping {
            return None;
        }
        self.slots
            .iter()
            .filter_map(|s| match s.state {
                State::Starting { deadline, .. } => Some(deadline),
                State::Backoff { at } => Some(at),
                _ => None,
            })
            .min()
    }

    /// Stops supervising; returns the services to stop, last started first.
    pub fn stop(&mut self) -> Vec<usize> {
        self.stopping = true;
        (0..self.slots.len())
            .rev()
            .filter(|&i| {
                matches!(
                    self.slots[i].state,
                    State::Running { .. } | State::Starting { .. }
                )
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: Duration = Duration::from_secs(1);
    const NONE: [Action; 0] = [];

    fn three() -> Supervisor {
        Supervisor::new([(true, 10 * S), (false, 10 * S), (true, 2 * S)])
    }

    /// Starts all three in order at t0 (each alive at once).
    fn start_all(sv: &mut Supervisor, t0: Instant) {
        for i in 0..3 {
            assert_eq!(sv.poll(t0), [Action::Spawn(i)]);
            sv.spawned(i, t0);
            assert_eq!(sv.poll(t0), NONE, "nothing until {i} is alive");
            sv.alive(i);
        }
        assert_eq!(sv.poll(t0), NONE);
        assert!(sv.started_up());
    }

    #[test]
    fn backoff_doubles_from_half_a_second_to_ten() {
        let ms: Vec<u128> = (0..8).map(|f| backoff(f).as_millis()).collect();
        assert_eq!(ms, [500, 1000, 2000, 4000, 8000, 10_000, 10_000, 10_000]);
        assert_eq!(backoff(u32::MAX), BACKOFF_MAX);
    }

    #[test]
    fn starts_in_order_each_after_the_previous_is_alive() {
        let mut sv = three();
        start_all(&mut sv, Instant::now());
    }

    #[test]
    fn a_missed_ready_timeout_or_early_exit_fails_the_launch() {
        let t0 = Instant::now();
        let mut sv = three();
        sv.poll(t0);
        sv.spawned(0, t0);
        assert_eq!(sv.poll(t0 + 9 * S), NONE);
        assert_eq!(sv.next_deadline(), Some(t0 + 10 * S));
        assert_eq!(
            sv.poll(t0 + 10 * S),
            [Action::Fail(0, Failure::ReadyTimeout(10 * S))]
        );
        let mut sv = three();
        sv.poll(t0);
        sv.spawned(0, t0);
        assert_eq!(sv.exited(0, t0 + S), Exit::Fail);
    }

    #[test]
    fn crash_loop_backs_off_and_resets_after_thirty_seconds_up() {
        let t0 = Instant::now();
        let mut sv = three();
        start_all(&mut sv, t0);
        let mut t = t0 + S;
        let mut delays = Vec::new();
        for _ in 0..7 {
            match sv.exited(0, t) {
                Exit::Restart { after, .. } => delays.push(after.as_millis()),
                e => panic!("{e:?}"),
            }
            assert_eq!(
                sv.next_deadline(),
                Some(t + Duration::from_millis(*delays.last().unwrap() as u64))
            );
            assert_eq!(sv.poll(t), NONE, "not before the delay");
            t += Duration::from_millis(*delays.last().unwrap() as u64);
            assert_eq!(sv.poll(t), [Action::Spawn(0)]);
            sv.spawned(0, t);
            t += Duration::from_millis(100);
        }
        assert_eq!(delays, [500, 1000, 2000, 4000, 8000, 10_000, 10_000]);
        assert_eq!(sv.restarts(0), 7);
        // Up for 30 s: the next restart is quick again.
        t += BACKOFF_RESET;
        assert_eq!(
            sv.exited(0, t),
            Exit::Restart {
                after: BACKOFF_START,
                attempt: 8
            }
        );
    }

    #[test]
    fn a_service_without_restart_stays_down() {
        let t0 = Instant::now();
        let mut sv = three();
        start_all(&mut sv, t0);
        assert_eq!(sv.exited(1, t0 + S), Exit::StayDown);
        assert_eq!(sv.state(1), State::Down);
        assert_eq!(sv.poll(t0 + 100 * S), NONE);
        assert_eq!(sv.next_deadline(), None);
    }

    #[test]
    fn stops_in_reverse_order_and_exits_are_then_expected() {
        let t0 = Instant::now();
        let mut sv = three();
        start_all(&mut sv, t0);
        assert_eq!(sv.exited(1, t0 + S), Exit::StayDown);
        assert_eq!(sv.stop(), [2, 0]);
        assert_eq!(sv.exited(2, t0 + S), Exit::Stopping);
        assert_eq!(sv.poll(t0 + 100 * S), NONE);
        // A service in back-off is not restarted once stopping.
        let mut sv = three();
        start_all(&mut sv, t0);
        sv.exited(0, t0);
        assert_eq!(sv.stop(), [2, 1]);
        assert_eq!(sv.poll(t0 + 100 * S), NONE);
        // Stopping during start-up stops what started.
        let mut sv = three();
        sv.poll(t0);
        sv.spawned(0, t0);
        sv.alive(0);
        sv.poll(t0);
        sv.spawned(1, t0);
        assert_eq!(sv.stop(), [1, 0]);
    }
}
