//! Which motor commands may reach the arm: of the current episode, fresh,
//! in sequence per publisher, and from one publisher at a time. Pure: the
//! shell passes the monotonic time, the wall time and the publisher's
//! [`Origin`] in. A refused command is counted here and never reaches the
//! bridge, so it writes nothing and does not feed the watchdog.

use asor_proto::{Handover, HandoverStage, Header, Origin};
use std::time::Duration;

/// Most publishers whose last sequence number is remembered; past it the
/// one seen longest ago is forgotten (with this many publishers at once the
/// gate holds anyway).
pub const MAX_SOURCES: usize = 16;

/// Why a command was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refused {
    /// The sample carried no origin: its publisher cannot be told apart.
    NoOrigin,
    /// No task seen yet, so no current episode.
    NoEpisode,
    /// The command belongs to another episode.
    OtherEpisode {
        /// The command's episode.
        got: u64,
        /// The current one.
        current: u64,
    },
    /// The capture time is further than the timeout from the wall time
    /// (negative: in the future).
    Stale {
        /// Wall time minus capture time, in ms.
        age_ms: i64,
        /// The timeout, in ms.
        limit_ms: u64,
    },
    /// The sequence number does not increase for its publisher.
    Replayed {
        /// The command's sequence number.
        seq: u64,
        /// The last one accepted from the same publisher.
        last: u64,
    },
    /// More than one publisher within the timeout: the arm holds.
    SecondSource {
        /// Publishers seen within the timeout.
        sources: usize,
    },
    /// From a motor the launcher announced as starting (`asor replace`):
    /// refused until the switch, without a hold.
    Standby,
    /// From a motor the launcher switched away from: refused for good.
    Retired,
}

impl std::fmt::Display for Refused {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            Refused::NoOrigin => write!(f, "no origin: its publisher cannot be told apart"),
            Refused::NoEpisode => write!(f, "no task yet, so no current episode"),
            Refused::OtherEpisode { got, current } => {
                write!(f, "of episode {got}, the current episode is {current}")
            }
            Refused::Stale { age_ms, limit_ms } if age_ms < 0 => write!(
                f,
                "captured {} ms in the future (limit {limit_ms} ms)",
                -age_ms
            ),
            Refused::Stale { age_ms, limit_ms } => {
                write!(f, "stale: captured {age_ms} ms ago (limit {limit_ms} ms)")
            }
            Refused::Replayed { seq, last } => {
                write!(f, "replayed: sequence number {seq} after {last}")
            }
            Refused::SecondSource { sources } => write!(
                f,
                "holding: {sources} motor publishers within the watchdog time"
            ),
            Refused::Standby => write!(
                f,
                "from the motor being started in place of the running one"
            ),
            Refused::Retired => write!(f, "from a motor that was replaced"),
        }
    }
}

/// What the gate counted since it started.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
pub struct GateCounters {
    /// Commands without an origin.
    pub dropped_no_origin: u64,
    /// Commands before any task.
    pub dropped_no_episode: u64,
    /// Commands of another episode.
    pub dropped_other_episode: u64,
    /// Commands whose capture time is too old (or in the future).
    pub dropped_stale: u64,
    /// Commands whose sequence number did not increase.
    pub dropped_replayed: u64,
    /// Commands refused during a hold for a second publisher.
    pub dropped_second_source: u64,
    /// Holds for a second publisher.
    pub source_holds: u64,
    /// Commands of an announced new motor before the switch.
    pub dropped_standby: u64,
    /// Commands of a replaced motor after the switch.
    pub dropped_retired: u64,
    /// Switches from one motor instance to another.
    pub handovers: u64,
}

/// A hold for a second publisher, while it lasts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SourceHold {
    /// When it began (monotonic).
    pub since: Duration,
    /// Publishers seen within the timeout, as of the last command or tick.
    pub sources: usize,
}

#[derive(Debug, Clone, Copy)]
struct Seen {
    origin: Origin,
    seq: u64,
    at: Duration,
}

/// The gate.
///
/// A command passes when, in this order: it has an origin; a task set the
/// current episode and the command belongs to it; its capture time is within
/// `timeout` of the wall time (either side); its sequence number is greater
/// than the last one that passed these checks from the same origin. It is
/// then *seen*: if another origin was also seen within `timeout`, the gate
/// holds. The hold ends once only one origin has been seen for a full
/// `timeout` (the others silent that long), on a command or a tick; that
/// origin's next command passes.
#[derive(Debug, Clone)]
pub struct Gate {
    timeout: Duration,
    episode: Option<u64>,
    sources: Vec<Seen>,
    hold: Option<SourceHold>,
    counters: GateCounters,
    /// The motor being started in place of the running one.
    expected: Option<Origin>,
    /// Motors switched away from (the newest [`MAX_SOURCES`]).
    retired: Vec<Origin>,
    /// The last switch: its new motor, and when the last command before it
    /// passed, until the new motor's first passes.
    switch: Option<(Origin, Option<Duration>)>,
    /// When a command last passed.
    last_pass: Option<Duration>,
    /// Time from the last command before the last switch to the new
    /// motor's first one.
    last_gap: Option<Duration>,
}

impl Gate {
    /// A gate with no episode yet; `timeout` is the watchdog's.
    pub fn new(timeout: Duration) -> Gate {
        Gate {
            timeout,
            episode: None,
            sources: Vec::new(),
            hold: None,
            counters: GateCounters::default(),
            expected: None,
            retired: Vec::new(),
            switch: None,
            last_pass: None,
            last_gap: None,
        }
    }

    /// Takes in the launcher's hand-over message (`asor replace`): `Expect`
    /// refuses the new motor's commands without a hold until `Switch`,
    /// which makes it the only motor whose commands pass (every other one
    /// seen so far is retired and refused from then on; one never seen
    /// still makes the arm hold as a second publisher); `Cancel` forgets
    /// a new motor that did not come up (and refuses it, should it).
    pub fn handover(&mut self, now: Duration, h: &Handover) {
        match h.stage {
            HandoverStage::Expect => self.expected = Some(h.to),
            HandoverStage::Cancel => {
                if self.expected == Some(h.to) {
                    self.expected = None;
                }
                self.retire(h.to);
            }
            HandoverStage::Switch => {
                if self.expected == Some(h.to) {
                    self.expected = None;
                }
                let others: Vec<Origin> = self
                    .sources
                    .iter()
                    .map(|s| s.origin)
                    .chain(h.from)
                    .filter(|o| *o != h.to)
                    .collect();
                for o in others {
                    self.retire(o);
                }
                self.retired.retain(|o| *o != h.to);
                self.switch = Some((h.to, self.last_pass));
                // Until the new motor's first command passes, no gap is known.
                self.last_gap = None;
                self.counters.handovers += 1;
                self.tick(now);
            }
        }
    }

    fn retire(&mut self, o: Origin) {
        self.sources.retain(|s| s.origin != o);
        if !self.retired.contains(&o) {
            if self.retired.len() >= MAX_SOURCES {
                self.retired.remove(0);
            }
            self.retired.push(o);
        }
    }

    /// The time from the last command that passed before the last switch
    /// to the new motor's first one (once it passed).
    pub fn last_handover_gap(&self) -> Option<Duration> {
        self.last_gap
    }

    /// The current episode (from the task the shell follows).
    pub fn set_episode(&mut self, episode: u64) {
        self.episode = Some(episode);
    }

    /// The current episode.
    pub fn episode(&self) -> Option<u64> {
        self.episode
    }

    /// The hold for a second publisher, if one is on.
    pub fn hold(&self) -> Option<SourceHold> {
        self.hold
    }

    /// The counters.
    pub fn counters(&self) -> GateCounters {
        self.counters
    }

    /// Origins seen within the timeout before `now`.
    fn active(&self, now: Duration) -> usize {
        self.sources
            .iter()
            .filter(|s| now.saturating_sub(s.at) < self.timeout)
            .count()
    }

    /// Lets a command with header `h` from `origin` through at monotonic
    /// `now` and wall time `wall_ns`, or says why not (and counts it).
    pub fn admit(
        &mut self,
        now: Duration,
        wall_ns: u64,
        origin: Option<Origin>,
        h: &Header,
    ) -> Result<(), Refused> {
        let r = self.check(now, wall_ns, origin, h);
        let c = &mut self.counters;
        match r {
            Ok(()) => {}
            Err(Refused::NoOrigin) => c.dropped_no_origin += 1,
            Err(Refused::NoEpisode) => c.dropped_no_episode += 1,
            Err(Refused::OtherEpisode { .. }) => c.dropped_other_episode += 1,
            Err(Refused::Stale { .. }) => c.dropped_stale += 1,
            Err(Refused::Replayed { .. }) => c.dropped_replayed += 1,
            Err(Refused::SecondSource { .. }) => c.dropped_second_source += 1,
            Err(Refused::Standby) => c.dropped_standby += 1,
            Err(Refused::Retired) => c.dropped_retired += 1,
        }
        if r.is_ok() {
            if let (Some((to, before)), Some(o)) = (self.switch, origin)
                && o == to
            {
                self.last_gap = before.map(|b| now.saturating_sub(b));
                self.switch = None;
            }
            self.last_pass = Some(now);
        }
        r
    }

    fn check(
        &mut self,
        now: Duration,
        wall_ns: u64,
        origin: Option<Origin>,
        h: &Header,
    ) -> Result<(), Refused> {
        let origin = origin.ok_or(Refused::NoOrigin)?;
        if self.retired.contains(&origin) {
            return Err(Refused::Retired);
        }
        if self.expected == Some(origin) {
            return Err(Refused::Standby);
        }
        let current = self.episode.ok_or(Refused::NoEpisode)?;
        if h.episode_id != current {
            return Err(Refused::OtherEpisode {
                got: h.episode_id,
                current,
            });
        }
        let age_ns = i128::from(wall_ns) - i128::from(h.capture_ns);
        if age_ns.unsigned_abs() > self.timeout.as_nanos() {
            return Err(Refused::Stale {
                age_ms: (age_ns / 1_000_000).clamp(i64::MIN.into(), i64::MAX.into()) as i64,
                limit_ms: self.timeout.as_millis() as u64,
            });
        }
        match self.sources.iter_mut().find(|s| s.origin == origin) {
            Some(s) if h.seq <= s.seq => {
                return Err(Refused::Replayed {
                    seq: h.seq,
                    last: s.seq,
                });
            }
            Some(s) => {
                s.seq = h.seq;
                s.at = now;
            }
            None => {
                if self.sources.len() >= MAX_SOURCES
                    && let Some(i) = (0..self.sources.len()).min_by_key(|&i| self.sources[i].at)
                {
                    self.sources.swap_remove(i);
                }
                self.sources.push(Seen {
                    origin,
                    seq: h.seq,
                    at: now,
                });
            }
        }
        let sources = self.active(now);
        if sources > 1 {
            match &mut self.hold {
                Some(hold) => hold.sources = sources,
                None => {
                    self.hold = Some(SourceHold {
                        since: now,
                        sources,
                    });
                    self.counters.source_holds += 1;
                }
            }
            return Err(Refused::SecondSource { sources });
        }
        self.hold = None;
        Ok(())
    }

    /// Advances time: ends the hold once at most one origin has been seen
    /// within the timeout. True when the hold ended just now.
    pub fn tick(&mut self, now: Duration) -> bool {
        let sources = self.active(now);
        let Some(hold) = &mut self.hold else {
            return false;
        };
        if sources > 1 {
            hold.sources = sources;
            return false;
        }
        self.hold = None;
        true
    }
}
