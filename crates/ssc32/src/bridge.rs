//! The arm bridge's core: command rows in, SSC-32 bytes out, through one
//! [`ByteSink`]. The serial port and the simulator differ only in the sink.

use crate::limits::{self, ArmClock, CHANNELS, Calibration, Limited, RowError, SpeedBudget};
use crate::protocol::{GroupMove, INIT_PULSES, INIT_SPEEDS, ServoTarget};
use crate::sink::ByteSink;
use crate::watchdog::{self, Watchdog, WatchdogAction, WatchdogEvent, WatchdogState};
use serde::{Deserialize, Serialize};
use std::time::Duration;

/// Settings of the bridge core.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BridgeConfig {
    /// Offsets added on the wire ([`Calibration::AUTHORS`] on the real arm).
    pub calibration: Calibration,
    /// `T` of every move in ms (the authors use 400); also one step of the
    /// speed budget, the most one command may move a channel after a pause.
    pub move_time_ms: u16,
    /// Hold the arm when no valid command arrives for this long.
    #[serde(with = "millis")]
    pub watchdog_timeout: Duration,
    /// Speed limits by channel in µs/s, over time: see [`SpeedBudget`].
    pub max_speed: [u32; CHANNELS],
    /// Whose time the speed budget counts: the wall clock (a real arm) or
    /// executed moves (the lockstep simulator).
    #[serde(default)]
    pub arm_clock: ArmClock,
}

impl Default for BridgeConfig {
    fn default() -> Self {
        BridgeConfig {
            calibration: Calibration::NONE,
            move_time_ms: 400,
            watchdog_timeout: watchdog::DEFAULT_TIMEOUT,
            max_speed: limits::MAX_SPEED,
            arm_clock: ArmClock::Wall,
        }
    }
}

mod millis {
    use serde::{Deserialize, Deserializer, Serializer};
    use std::time::Duration;

    pub(super) fn serialize<S: Serializer>(d: &Duration, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_u64(d.as_millis() as u64)
    }

    pub(super) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Duration, D::Error> {
        Ok(Duration::from_millis(u64::deserialize(d)?))
    }
}

/// What the bridge counted since it started.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
pub struct BridgeCounters {
    /// Command rows received.
    pub received: u64,
    /// Commands executed (possibly clamped, possibly with no servo changing).
    pub executed: u64,
    /// Rows dropped for a NaN or infinity.
    pub dropped_nonfinite: u64,
    /// Rows dropped for a wrong length.
    pub dropped_malformed: u64,
    /// Rows dropped because every joint (channels 0..4) was out of its safe range.
    pub dropped_unsafe: u64,
    /// Channel requests refused as out of range (that channel kept its target).
    pub refused_channels: u64,
    /// Commands cut to a channel's speed budget.
    pub clamped: u64,
    /// Watchdog holds.
    pub holds: u64,
    /// Writes to the sink that failed.
    pub sink_errors: u64,
}

/// Why a row was not executed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Dropped {
    /// The row is malformed or non-finite.
    #[error(transparent)]
    Row(#[from] RowError),
    /// Every joint (channels 0..4) is out of its safe range.
    #[error("every joint out of its safe range")]
    Unsafe,
}

/// An executed command.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Executed {
    /// The targets after limiting (before calibration).
    pub limited: Limited,
    /// The bytes written, empty when no servo changed.
    pub wire: Vec<u8>,
    /// Whether this command ended a watchdog hold.
    pub resumed: bool,
}

/// The arm's joints, channels 0..4 (channel 5 is the gripper).
const JOINTS: usize = 5;

/// The pure core: limits, watchdog and formatting, no I/O.
#[derive(Debug, Clone)]
pub struct Bridge {
    cfg: BridgeConfig,
    target: [u16; CHANNELS],
    budget: SpeedBudget,
    watchdog: Watchdog,
    counters: BridgeCounters,
}

impl Bridge {
    /// A bridge whose arm is at the authors' init pose.
    pub fn new(cfg: BridgeConfig) -> Bridge {
        Bridge {
            watchdog: Watchdog::new(cfg.watchdog_timeout),
            budget: SpeedBudget::new(cfg.max_speed, cfg.move_time_ms),
            cfg,
            target: INIT_PULSES,
            counters: BridgeCounters::default(),
        }
    }

    /// The settings.
    pub fn config(&self) -> &BridgeConfig {
        &self.cfg
    }

    /// The current servo targets (before calibration).
    pub fn target(&self) -> [u16; CHANNELS] {
        self.target
    }

    /// Each channel's speed budget.
    pub fn budget(&self) -> &SpeedBudget {
        &self.budget
    }

    /// The watchdog's state.
    pub fn watchdog(&self) -> WatchdogState {
        self.watchdog.state()
    }

    /// The counters.
    pub fn counters(&self) -> BridgeCounters {
        BridgeCounters {
            holds: self.watchdog.holds(),
            ..self.counters
        }
    }

    /// The init command on the wire: the authors' string with calibration
    /// applied (exactly [`crate::INIT`] under [`Calibration::NONE`]). Resets
    /// the targets to the init pose.
    pub fn init(&mut self) -> Vec<u8> {
        self.target = INIT_PULSES;
        let g = GroupMove {
            targets: (0..CHANNELS)
                .map(|ch| ServoTarget {
                    channel: ch as u8,
                    pulse: self.cfg.calibration.apply(ch, INIT_PULSES[ch]),
                    speed: Some(INIT_SPEEDS[ch]),
                })
                .collect(),
            time_ms: None,
        };
        g.format().into_bytes()
    }

    /// Handles one command row at time `now`.
    pub fn command(&mut self, now: Duration, row: &[f32]) -> Result<Executed, Dropped> {
        self.counters.received += 1;
        let request = match limits::pulses_from_row(row) {
            Ok(p) => p,
            Err(e) => {
                match e {
                    RowError::Length(_) => self.counters.dropped_malformed += 1,
                    RowError::NonFinite(_) => self.counters.dropped_nonfinite += 1,
                }
                return Err(e.into());
            }
        };
        self.command_pulses(now, request)
    }

    /// Handles a request already in pulses (before calibration).
    ///
    /// Channels out of their safe range keep their targets; a request whose
    /// five joints are all out of range is dropped whole (its gripper bit
    /// alone is not a command), does not feed the watchdog and spends no
    /// budget. The rest moves within each channel's [`SpeedBudget`].
    pub fn command_pulses(
        &mut self,
        now: Duration,
        request: [u16; CHANNELS],
    ) -> Result<Executed, Dropped> {
        match self.cfg.arm_clock {
            ArmClock::Wall => self.budget.refill(now),
            ArmClock::Moves => self
                .budget
                .advance(Duration::from_millis(u64::from(self.cfg.move_time_ms))),
        }
        let limited = limits::limit(self.target, request, self.budget.allowed());
        if (0..JOINTS).all(|ch| !limits::is_safe(ch, request[ch])) {
            self.counters.dropped_unsafe += 1;
            self.counters.refused_channels += u64::from(limited.refused);
            return Err(Dropped::Unsafe);
        }
        self.budget.spend(self.target, limited.pulses);
        self.counters.refused_channels += u64::from(limited.refused);
        if limited.clamped > 0 {
            self.counters.clamped += 1;
        }
        self.counters.executed += 1;
        let resumed = self.watchdog.step(now, WatchdogEvent::Command) == WatchdogAction::Resume;
        let changed: Vec<(u8, u16)> = (0..CHANNELS)
            .filter(|&ch| limited.pulses[ch] != self.target[ch])
            .map(|ch| (ch as u8, self.cfg.calibration.apply(ch, limited.pulses[ch])))
            .collect();
        self.target = limited.pulses;
        let wire = if changed.is_empty() {
            Vec::new()
        } else {
            GroupMove::new(changed, Some(self.cfg.move_time_ms))
                .format()
                .into_bytes()
        };
        Ok(Executed {
            limited,
            wire,
            resumed,
        })
    }

    /// Advances the watchdog to `now`; [`WatchdogAction::Hold`] once when it
    /// trips. Holding sends nothing: the servos stay at the last target.
    pub fn tick(&mut self, now: Duration) -> WatchdogAction {
        self.watchdog.step(now, WatchdogEvent::Tick)
    }
}

/// A [`Bridge`] writing to a [`ByteSink`].
#[derive(Debug)]
pub struct Arm<S> {
    /// The core.
    pub bridge: Bridge,
    sink: S,
}

impl<S: ByteSink> Arm<S> {
    /// An arm on `sink`.
    pub fn new(cfg: BridgeConfig, sink: S) -> Arm<S> {
        Arm {
            bridge: Bridge::new(cfg),
            sink,
        }
    }

    /// The sink.
    pub fn sink(&self) -> &S {
        &self.sink
    }

    /// Sends the init command.
    pub fn init(&mut self) -> std::io::Result<()> {
        let b = self.bridge.init();
        self.write(&b)
    }

    /// Handles one command row and writes what it produces. A sink error is
    /// counted and returned; the targets have moved on regardless, as the
    /// next command will be limited from them.
    pub fn command(&mut self, now: Duration, row: &[f32]) -> Result<Executed, ArmError> {
        let e = self.bridge.command(now, row)?;
        if !e.wire.is_empty() {
            self.write(&e.wire)?;
        }
        Ok(e)
    }

    /// Advances the watchdog.
    pub fn tick(&mut self, now: Duration) -> WatchdogAction {
        self.bridge.tick(now)
    }

    fn write(&mut self, b: &[u8]) -> std::io::Result<()> {
        self.sink.send(b).inspect_err(|_| {
            self.bridge.counters.sink_errors += 1;
        })
    }
}

/// Why [`Arm::command`] did not complete.
#[derive(Debug, thiserror::Error)]
pub enum ArmError {
    /// The command was dropped, nothing was written.
    #[error("command dropped: {0}")]
    Dropped(#[from] Dropped),
    /// Writing to the sink failed.
    #[error("write to the arm failed: {0}")]
    Sink(#[from] std::io::Error),
}
