//! The AL5D's channels, safe ranges, speed limits and calibration, and the
//! conversion from the authors' command row to pulses.
//!
//! Channels: 0 base, 1 shoulder, 2 elbow, 3 wrist, 4 wrist rotate, 5 gripper.
//! The safe ranges are `asor_world::SAFE_RANGE` (`seed-code.md` §5); they are
//! repeated here so that the arm bridge does not link the simulator, and a
//! test checks that both agree.

use serde::{Deserialize, Serialize};

/// Number of servo channels of the AL5D.
pub const CHANNELS: usize = 6;

/// Safe pulse ranges (min, centre, max) in µs by channel; a target outside
/// its range leaves that servo where it is.
pub const SAFE_RANGE: [(u16, u16, u16); CHANNELS] = [
    (600, 1500, 2400),
    (600, 1500, 2200),
    (600, 1250, 2200),
    (600, 1500, 2400),
    (600, 1350, 2400),
    (600, 1600, 2400),
];

/// Maximum servo speeds in µs per second by channel.
///
/// These are `asor_world::MAX_SPEED` (rad/s, and opening fraction per second
/// for the gripper) through the authors' pulse formulas: 11.11 µs/° for base,
/// wrist and wrist rotate, 6.6 µs/° for shoulder and elbow, 1400 µs per full
/// opening for the gripper, rounded down.
pub const MAX_SPEED: [u32; CHANNELS] = [1145, 529, 605, 1400, 1655, 1680];

/// Gripper pulse when fully open (`2400 − open · 1400` with open = 1).
pub const GRIPPER_OPEN: u16 = 1000;
/// Gripper pulse when closed (open = 0).
pub const GRIPPER_CLOSED: u16 = 2400;

/// Per-channel offsets in µs added to every pulse on the wire.
///
/// The authors' driver adds +50 / −90 / +68 µs to channels 0 / 1 / 2 of their
/// arm ([`Calibration::AUTHORS`]); the simulator needs none
/// ([`Calibration::NONE`]). Safe ranges and speed limits apply to the pulses
/// before the offsets, so a pulse means the same pose on both backends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Calibration {
    /// Offset by channel in µs.
    pub offsets: [i16; CHANNELS],
}

impl Calibration {
    /// No offsets: the simulator.
    pub const NONE: Calibration = Calibration {
        offsets: [0; CHANNELS],
    };
    /// The authors' arm.
    pub const AUTHORS: Calibration = Calibration {
        offsets: [50, -90, 68, 0, 0, 0],
    };

    /// The wire pulse of a logical pulse on `channel`, kept inside the
    /// board's pulse range.
    pub fn apply(&self, channel: usize, pulse: u16) -> u16 {
        let off = self.offsets.get(channel).copied().unwrap_or(0);
        let (lo, hi) = crate::protocol::PULSE_RANGE;
        (i32::from(pulse) + i32::from(off)).clamp(i32::from(lo), i32::from(hi)) as u16
    }

    /// The logical pulse of a wire pulse on `channel` (inverse of [`Calibration::apply`]
    /// inside the range).
    pub fn remove(&self, channel: usize, pulse: u16) -> u16 {
        let off = self.offsets.get(channel).copied().unwrap_or(0);
        (i32::from(pulse) - i32::from(off)).clamp(0, i32::from(u16::MAX)) as u16
    }
}

impl Default for Calibration {
    fn default() -> Self {
        Calibration::NONE
    }
}

/// Why a command row cannot become pulses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum RowError {
    /// Not 7 values.
    #[error("command row has {0} values, expected 7")]
    Length(usize),
    /// A NaN or infinity.
    #[error("non-finite value in column {0}")]
    NonFinite(usize),
}

/// The pulses of the authors' command row `[open, j1..j5 (pulse / 2000), 0]`.
///
/// Channels 0..4 are `round(j · 2000)` (saturating to `u16`, so an absurd
/// value becomes an out-of-range pulse that the safe-range check refuses);
/// the gripper flag is thresholded at 0.5, as the demonstrations' gripper is
/// binary: at least 0.5 gives [`GRIPPER_OPEN`], less gives
/// [`GRIPPER_CLOSED`] (the authors' `2400 − open · 1400` at 1 and 0). The last
/// column is ignored.
///
/// This is the same rule as `asor_world::Pulses::from_dataset_row`, which
/// the offline evaluation uses, so the simulated pipeline and `asor eval`
/// move the arm identically; an integration test checks the two agree.
pub fn pulses_from_row(row: &[f32]) -> Result<[u16; CHANNELS], RowError> {
    if row.len() != 7 {
        return Err(RowError::Length(row.len()));
    }
    if let Some(i) = row.iter().position(|v| !v.is_finite()) {
        return Err(RowError::NonFinite(i));
    }
    let mut p = [0u16; CHANNELS];
    for ch in 0..5 {
        p[ch] = (row[1 + ch] * 2000.0)
            .round()
            .clamp(0.0, f32::from(u16::MAX)) as u16;
    }
    p[5] = if row[0] >= 0.5 {
        GRIPPER_OPEN
    } else {
        GRIPPER_CLOSED
    };
    Ok(p)
}

/// Whether `pulse` lies inside the safe range of `channel`.
pub fn is_safe(channel: usize, pulse: u16) -> bool {
    let (lo, _, hi) = SAFE_RANGE[channel];
    (lo..=hi).contains(&pulse)
}

/// The result of limiting one command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limited {
    /// The targets to send.
    pub pulses: [u16; CHANNELS],
    /// Channels whose request was out of its safe range and kept the previous target.
    pub refused: u8,
    /// Channels whose step was cut to the speed limit.
    pub clamped: u8,
}

/// Applies the safe ranges and per-channel step limits to a request, from
/// the previous targets `prev`.
///
/// A channel out of range keeps its previous target, as the simulator and
/// the authors' driver do. A channel in range moves toward the request by at
/// most `max_step[ch]` µs (what its [`SpeedBudget`] allows now).
pub fn limit(
    prev: [u16; CHANNELS],
    request: [u16; CHANNELS],
    max_step: [u32; CHANNELS],
) -> Limited {
    let mut out = prev;
    let (mut refused, mut clamped) = (0, 0);
    for ch in 0..CHANNELS {
        if !is_safe(ch, request[ch]) {
            refused += 1;
            continue;
        }
        let max_step = i64::from(max_step[ch]);
        let step = i64::from(request[ch]) - i64::from(prev[ch]);
        let cut = step.clamp(-max_step, max_step);
        if cut != step {
            clamped += 1;
        }
        out[ch] = (i64::from(prev[ch]) + cut) as u16;
    }
    Limited {
        pulses: out,
        refused,
        clamped,
    }
}

/// Whose time the speed budget counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ArmClock {
    /// The monotonic clock: a real arm moves in real time.
    #[default]
    Wall,
    /// One move of `move_time_ms` per executed command: the lockstep
    /// simulator advances its world by one frame per command it answers,
    /// however long that took in real time, so its arm's time is counted
    /// in moves.
    Moves,
}

/// Budget units per µs: a budget is kept in µs · 10⁻⁹ so that a speed in
/// µs/s times an interval in ns is exact.
const UNITS_PER_US: u64 = 1_000_000_000;

/// Speed over time, not per command: each channel's allowance of movement.
///
/// The allowance refills at the channel's speed limit and holds at most one
/// step (`max_speed · step_ms`, the move a single command may make after a
/// pause); every executed move spends what it moved. So over any interval
/// `d`, a channel's target moves at most `max_speed · d + one step`, however
/// many commands arrive in it. Integer arithmetic throughout; a time earlier
/// than the last refill (a clock step back) counts as no time passed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SpeedBudget {
    max_speed: [u32; CHANNELS],
    cap: [u64; CHANNELS],
    left: [u64; CHANNELS],
    at: Option<std::time::Duration>,
}

impl SpeedBudget {
    /// A full budget: `max_speed` in µs/s, one step of `step_ms`.
    pub fn new(max_speed: [u32; CHANNELS], step_ms: u16) -> SpeedBudget {
        let cap = max_speed.map(|v| u64::from(v) * u64::from(step_ms) * (UNITS_PER_US / 1000));
        SpeedBudget {
            max_speed,
            cap,
            left: cap,
            at: None,
        }
    }

    /// Refills every channel for the time since the last refill.
    pub fn refill(&mut self, now: std::time::Duration) {
        let Some(at) = self.at else {
            self.at = Some(now);
            return;
        };
        if now <= at {
            return;
        }
        self.advance(now - at);
        self.at = Some(now);
    }

    /// Refills every channel for `dt` of the arm's time, whatever the
    /// clock says ([`ArmClock::Moves`]).
    pub fn advance(&mut self, dt: std::time::Duration) {
        let dt = dt.as_nanos();
        for ch in 0..CHANNELS {
            let add = u128::from(self.max_speed[ch]) * dt;
            let room = u128::from(self.cap[ch] - self.left[ch]);
            self.left[ch] += add.min(room) as u64;
        }
    }

    /// What each channel may move now, in whole µs.
    pub fn allowed(&self) -> [u32; CHANNELS] {
        self.left.map(|l| (l / UNITS_PER_US) as u32)
    }

    /// Spends the moves from `prev` to `next` (each within [`SpeedBudget::allowed`]).
    pub fn spend(&mut self, prev: [u16; CHANNELS], next: [u16; CHANNELS]) {
        for ch in 0..CHANNELS {
            let moved = u64::from(prev[ch].abs_diff(next[ch])) * UNITS_PER_US;
            self.left[ch] = self.left[ch].saturating_sub(moved);
        }
    }
}
