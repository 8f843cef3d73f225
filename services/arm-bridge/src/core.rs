//! The arm bridge's service core: motor commands and ticks in, SSC-32
//! bytes to a [`ByteSink`] and [`ArmState`]s out, latencies kept. No zenoh
//! and no clock reads: the shell passes a monotonic `now` (for the
//! watchdog and the speed budget), the wall time in ns since the Unix epoch
//! (for freshness and latency) and each command's [`Origin`] in.

use crate::SERVICE;
use crate::gate::{Gate, GateCounters, Refused, SourceHold};
use asor_proto::{ArmState, ConfidenceGate, Header, MotorCommand, Origin, WatchdogState};
use asor_ssc32::{
    Bridge, BridgeConfig, BridgeCounters, ByteSink, Dropped, GroupMove, WatchdogAction,
};
use serde::Serialize;
use std::time::Duration;

/// Joint angles in radians (gripper: opening fraction) of servo pulses: the
/// authors' servo formulas (the simulator's `Pulses::to_joints`; a test
/// checks they agree, the bridge does not link the simulator).
pub fn joints_from_pulses(p: [u16; 6]) -> [f32; 6] {
    let p = p.map(f32::from);
    [
        ((1500.0 - p[0]) / 11.11).to_radians(),
        (90.0 + (p[1] - 1500.0) / 6.6).to_radians(),
        (90.0 - (p[2] - 1250.0) / 6.6).to_radians(),
        ((p[3] - 1500.0) / 11.11 - 90.0).to_radians(),
        ((p[4] - 1350.0) / 11.11).to_radians(),
        (2400.0 - p[5]) / 1400.0,
    ]
}

fn wire_state(s: asor_ssc32::WatchdogState) -> WatchdogState {
    match s {
        asor_ssc32::WatchdogState::Waiting => WatchdogState::Waiting,
        asor_ssc32::WatchdogState::Running => WatchdogState::Running,
        asor_ssc32::WatchdogState::Holding => WatchdogState::Holding,
    }
}

/// Capture-to-command latencies of the executed commands.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Latencies {
    ns: Vec<u64>,
}

/// What `{run_dir}/latency.json` holds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LatencySummary {
    /// Executed commands measured.
    pub frames: u64,
    /// Median in ms.
    pub p50_ms: f64,
    /// 99th percentile in ms.
    pub p99_ms: f64,
    /// Largest in ms.
    pub max_ms: f64,
}

impl Latencies {
    /// Most latencies kept (about a day at 10 Hz); older ones are dropped.
    pub const MAX: usize = 1 << 20;

    /// Records one latency.
    pub fn push(&mut self, ns: u64) {
        if self.ns.len() >= Self::MAX {
            self.ns.remove(0);
        }
        self.ns.push(ns);
    }

    /// Nearest-rank percentiles (zeros when none was measured).
    pub fn summary(&self) -> LatencySummary {
        let mut v = self.ns.clone();
        v.sort_unstable();
        let ms = |ns: u64| ns as f64 / 1e6;
        let rank = |q: f64| {
            let i = (q * v.len() as f64).ceil() as usize;
            v.get(i.saturating_sub(1)).copied().map_or(0.0, ms)
        };
        LatencySummary {
            frames: v.len() as u64,
            p50_ms: rank(0.50),
            p99_ms: rank(0.99),
            max_ms: v.last().copied().map_or(0.0, ms),
        }
    }
}

/// The outcome of a command or a tick: the state to publish, and the write
/// error if the sink failed (the targets have moved on regardless).
#[derive(Debug)]
pub struct Report {
    /// The arm state after it.
    pub state: ArmState,
    /// Whether the watchdog tripped just now (the targets were re-sent).
    pub held: bool,
    /// The sink's error, if writing failed.
    pub write_error: Option<std::io::Error>,
}

/// Why a command was not executed: the gate refused it, or the bridge
/// dropped its row. Either way nothing was written.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rejected {
    /// Not fresh, not of this episode, replayed, or a second publisher's.
    Gate(Refused),
    /// Malformed, non-finite or wholly unsafe.
    Row(Dropped),
    /// The confidence gate holds the arm ([`ConfidenceGate`]).
    LowConfidence {
        /// The command's margin (`None`: uncalibrated, refused only while a hold lasts).
        margin: Option<f32>,
        /// The gate's threshold.
        min: f32,
    },
}

impl std::fmt::Display for Rejected {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Rejected::Gate(r) => r.fmt(f),
            Rejected::Row(d) => d.fmt(f),
            Rejected::LowConfidence { margin, min } => match margin {
                Some(m) => write!(
                    f,
                    "holding for low confidence: margin {m:.3} (the gate moves again after enough at or above {min})"
                ),
                None => write!(
                    f,
                    "holding for low confidence (this command carries no margin)"
                ),
            },
        }
    }
}

/// The arm bridge without its I/O.
#[derive(Debug)]
pub struct Core<S> {
    gate: Gate,
    confidence: ConfidenceGate,
    hold_write_errors: u64,
    bridge: Bridge,
    sink: S,
    last: Header,
    seq: u64,
    latencies: Latencies,
    last_latency: Option<u64>,
    /// The announced new motor's newest command (refused until the
    /// switch), with its origin.
    standby: Option<(MotorCommand, Origin)>,
}

impl<S: ByteSink> Core<S> {
    /// A bridge writing to `sink`; call [`Core::init`] first.
    pub fn new(cfg: BridgeConfig, sink: S) -> Core<S> {
        Core {
            gate: Gate::new(cfg.watchdog_timeout),
            confidence: ConfidenceGate::new(0.0, 0),
            hold_write_errors: 0,
            bridge: Bridge::new(cfg),
            sink,
            last: Header::new(SERVICE.name),
            seq: 0,
            latencies: Latencies::default(),
            last_latency: None,
            standby: None,
        }
    }

    /// The core of the protocol.
    pub fn bridge(&self) -> &Bridge {
        &self.bridge
    }

    /// The sink.
    pub fn sink(&self) -> &S {
        &self.sink
    }

    /// The sink, to drain a buffer.
    pub fn sink_mut(&mut self) -> &mut S {
        &mut self.sink
    }

    /// The bridge's counters.
    pub fn counters(&self) -> BridgeCounters {
        self.bridge.counters()
    }

    /// The gate's counters.
    pub fn gate_counters(&self) -> GateCounters {
        self.gate.counters()
    }

    /// The hold for a second motor publisher, if one is on.
    pub fn source_hold(&self) -> Option<SourceHold> {
        self.gate.hold()
    }

    /// The launcher's hand-over from one motor instance to another
    /// ([`Gate::handover`]). At the switch, the new motor's newest command
    /// runs at once if it answers a frame after the last one executed (the
    /// old motor may not answer it now): the arm does not wait a frame.
    /// It still passes every check of the gate (fresh, this episode, in
    /// sequence) and the confidence gate.
    pub fn handover(
        &mut self,
        now: Duration,
        wall_ns: u64,
        h: &asor_proto::Handover,
    ) -> Option<Result<Report, Rejected>> {
        self.gate.handover(now, h);
        if h.stage != asor_proto::HandoverStage::Switch {
            if h.stage == asor_proto::HandoverStage::Cancel {
                self.standby = None;
            }
            return None;
        }
        let (cmd, origin) = self.standby.take()?;
        let newer = cmd.header.episode_id != self.last.episode_id
            || cmd.header.frame_id > self.last.frame_id;
        (origin == h.to && newer).then(|| self.command(now, wall_ns, Some(origin), &cmd))
    }

    /// The gate, for what it reports.
    pub fn gate(&self) -> &Gate {
        &self.gate
    }

    /// A new episode (or task): commands of other episodes are refused,
    /// and a hold for low confidence ends.
    pub fn set_episode(&mut self, episode: u64) {
        if self.gate.episode() != Some(episode) {
            self.confidence.reset();
        }
        self.gate.set_episode(episode);
    }

    /// Holds the arm after `frames` commands in a row whose confidence
    /// margin is below `min` ([`ConfidenceGate`]; `frames == 0`: off, the
    /// default).
    pub fn set_confidence_gate(&mut self, min: f32, frames: u32) {
        self.confidence = ConfidenceGate::new(min, frames);
    }

    /// The confidence gate (its counters, and whether it holds).
    pub fn confidence_gate(&self) -> &ConfidenceGate {
        &self.confidence
    }

    /// Hold lines for low confidence that the sink failed to take.
    pub fn hold_write_errors(&self) -> u64 {
        self.hold_write_errors
    }

    /// The latencies measured so far.
    pub fn latencies(&self) -> &Latencies {
        &self.latencies
    }

    /// Writes the init line (the authors' pose and speeds).
    pub fn init(&mut self) -> std::io::Result<()> {
        let b = self.bridge.init();
        self.sink.send(&b)
    }

    fn state(&mut self, latency_ns: Option<u64>) -> ArmState {
        let pulses = self.bridge.target();
        let watchdog = wire_state(self.bridge.watchdog());
        let header = Header::derived(&self.last, SERVICE.name, self.seq);
        self.seq += 1;
        ArmState {
            header,
            pulses,
            joints: joints_from_pulses(pulses),
            held: watchdog != WatchdogState::Running
                || self.gate.hold().is_some()
                || self.confidence.holding(),
            watchdog,
            latency_ns,
        }
    }

    /// Executes one command from `origin` at monotonic `now`, received at
    /// wall time `wall_ns`, if the [`Gate`] lets it through. A refused
    /// command, or a malformed, non-finite or wholly unsafe row, is dropped:
    /// counted, nothing written, no state, the watchdog not fed.
    pub fn command(
        &mut self,
        now: Duration,
        wall_ns: u64,
        origin: Option<Origin>,
        cmd: &MotorCommand,
    ) -> Result<Report, Rejected> {
        if let Err(e) = self.gate.admit(now, wall_ns, origin, &cmd.header) {
            if let (Refused::Standby, Some(o)) = (e, origin) {
                self.standby = Some((cmd.clone(), o));
            }
            return Err(Rejected::Gate(e));
        }
        let was_holding = self.confidence.holding();
        if !self.confidence.admit(&cmd.confidence) {
            if !was_holding {
                // The hold starts: the servos settle where they are now.
                if self.hold_line().is_some() {
                    self.hold_write_errors += 1;
                }
            }
            return Err(Rejected::LowConfidence {
                margin: cmd.confidence.margin,
                min: self.confidence.min(),
            });
        }
        let e = self.bridge.command(now, &cmd.row).map_err(Rejected::Row)?;
        let write_error = if e.wire.is_empty() {
            None
        } else {
            self.sink.send(&e.wire).err()
        };
        let latency = wall_ns.saturating_sub(cmd.header.capture_ns);
        self.latencies.push(latency);
        self.last_latency = Some(latency);
        self.last = cmd.header.clone();
        Ok(Report {
            state: self.state(Some(latency)),
            held: false,
            write_error,
        })
    }

    /// The periodic tick: advances the watchdog; when it trips, the current
    /// targets are sent again (every channel, the configured move time), so
    /// the servos settle where the last safe command put them.
    pub fn tick(&mut self, now: Duration) -> Report {
        self.gate.tick(now);
        let action = self.bridge.tick(now);
        let held = action == WatchdogAction::Hold;
        let write_error = if held { self.hold_line() } else { None };
        Report {
            state: self.state(None),
            held,
            write_error,
        }
    }

    /// Sends the current targets again (every channel, the configured move
    /// time), so the servos settle where the last safe command put them.
    fn hold_line(&mut self) -> Option<std::io::Error> {
        let cfg = self.bridge.config();
        let target = self.bridge.target();
        let line = GroupMove::new(
            (0..target.len()).map(|ch| (ch as u8, cfg.calibration.apply(ch, target[ch]))),
            Some(cfg.move_time_ms),
        );
        self.sink.send(line.format().as_bytes()).err()
    }

    /// The latency of the last executed command.
    pub fn last_latency(&self) -> Option<u64> {
        self.last_latency
    }
}
