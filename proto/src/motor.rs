//! Motor commands. Published by `motor`.

use crate::codec::{DecodeError, Kind, Message, Reader, Writer};
use crate::header::Header;

/// Length of the authors' command row.
pub const ROW_LEN: usize = 7;

/// One arm command in the authors' dataset encoding.
///
/// `row = [open, j1, j2, j3, j4, j5, 0]`: the gripper flag (1 open, 0 closed)
/// and the pulses of channels 0..4 (base, shoulder, elbow, wrist, wrist
/// rotate) divided by 2000. `header.frame_id` and `header.capture_ns` are
/// those of the camera frame the command answers.
///
/// QoS: reliable, blocking. The arm bridge holds the arm if none arrives
/// within its watchdog time, and clamps what does arrive. It also holds
/// while [`Confidence::margin`] stays low (see [`ConfidenceGate`]).
#[derive(Debug, Clone, PartialEq)]
pub struct MotorCommand {
    /// Identity; the answered frame's id and capture time.
    pub header: Header,
    /// The command row; every value finite.
    pub row: [f32; ROW_LEN],
    /// How sure the policy is of this command.
    pub confidence: Confidence,
}

/// How sure the policy is of one command: two raw signals and their
/// calibrated margin.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Confidence {
    /// The spread of the motor network's mixture: the root mean square of
    /// its standard deviation over the row's entries (row units; × 2000 for
    /// µs). Finite, ≥ 0.
    pub spread: f32,
    /// The generator's mean squared error on the frame it encoded (the
    /// masked frame with explicit attention), in the [-1, 1] pixel scale.
    /// Finite, ≥ 0.
    pub input_error: f32,
    /// The calibrated margin: `min(ln(q_spread / spread), ln(q_error /
    /// input_error))`, where `q_*` are the checkpoint's 99th percentiles of
    /// each signal on held-out demonstrations. Below 0 the command is less
    /// sure than 99 % of in-distribution frames by at least one signal.
    /// `None`: the checkpoint carries no calibration.
    pub margin: Option<f32>,
}

impl Confidence {
    /// The margin of `spread` and `input_error` against the calibration
    /// quantiles `q_spread`, `q_error` (both > 0).
    pub fn calibrated(spread: f32, input_error: f32, q_spread: f32, q_error: f32) -> Confidence {
        let m = |q: f32, v: f32| (q.max(f32::MIN_POSITIVE) / v.max(f32::MIN_POSITIVE)).ln();
        let margin = m(q_spread, spread).min(m(q_error, input_error));
        Confidence {
            spread,
            input_error,
            margin: margin.is_finite().then_some(margin),
        }
    }
}

/// The arm bridge's rule for low confidence, pure so that the closed-loop
/// evaluation applies exactly the same one: after `frames` commands in a row
/// whose margin is below `min` the arm holds, and it moves again after
/// `frames` commands in a row at or above it. Commands without a margin
/// (an uncalibrated checkpoint) pass and are counted. `frames == 0` turns
/// the gate off.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfidenceGate {
    min: f32,
    frames: u32,
    low: u32,
    high: u32,
    holding: bool,
    /// Holds started so far.
    pub holds: u64,
    /// Commands refused while holding.
    pub refused: u64,
    /// Commands that carried no margin.
    pub uncalibrated: u64,
}

impl ConfidenceGate {
    /// A gate holding after `frames` margins below `min` in a row.
    pub fn new(min: f32, frames: u32) -> ConfidenceGate {
        ConfidenceGate {
            min,
            frames,
            low: 0,
            high: 0,
            holding: false,
            holds: 0,
            refused: 0,
            uncalibrated: 0,
        }
    }

    /// Whether the arm is held for low confidence.
    pub fn holding(&self) -> bool {
        self.holding
    }

    /// Low-confidence commands in a row so far.
    pub fn low_run(&self) -> u32 {
        self.low
    }

    /// The threshold.
    pub fn min(&self) -> f32 {
        self.min
    }

    /// A new episode: the runs start again and a hold ends.
    pub fn reset(&mut self) {
        self.low = 0;
        self.high = 0;
        self.holding = false;
    }

    /// One command's confidence: `true` if it may move the arm.
    pub fn admit(&mut self, c: &Confidence) -> bool {
        if self.frames == 0 {
            return true;
        }
        let Some(m) = c.margin else {
            self.uncalibrated += 1;
            return !self.holding;
        };
        if m < self.min {
            self.low += 1;
            self.high = 0;
            if !self.holding && self.low >= self.frames {
                self.holding = true;
                self.holds += 1;
            }
        } else {
            self.high += 1;
            self.low = 0;
            if self.holding && self.high >= self.frames {
                self.holding = false;
            }
        }
        if self.holding {
            self.refused += 1;
        }
        !self.holding
    }
}

impl Message for MotorCommand {
    const KIND: Kind = Kind::MotorCommand;

    fn header(&self) -> &Header {
        &self.header
    }

    fn encode_body(&self, w: &mut Writer) {
        for v in self.row {
            w.f32(v);
        }
        let c = &self.confidence;
        w.f32(c.spread);
        w.f32(c.input_error);
        w.bool(c.margin.is_some());
        if let Some(m) = c.margin {
            w.f32(m);
        }
    }

    fn decode_body(r: &mut Reader<'_>, header: Header) -> Result<Self, DecodeError> {
        let mut row = [0.0; ROW_LEN];
        for v in &mut row {
            *v = r.f32("motor command row")?;
        }
        let spread = r.f32("confidence spread")?;
        let input_error = r.f32("confidence input error")?;
        if spread < 0.0 || input_error < 0.0 {
            return Err(DecodeError::BadShape(
                "confidence spread and input error must not be negative",
            ));
        }
        let margin = if r.bool("confidence margin flag")? {
            Some(r.f32("confidence margin")?)
        } else {
            None
        };
        Ok(MotorCommand {
            header,
            row,
            confidence: Confidence {
                spread,
                input_error,
                margin,
            },
        })
    }
}
