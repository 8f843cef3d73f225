//! Arm state. Published by `arm` (the arm bridge) or `sim`.

use crate::codec::{DecodeError, Kind, Message, Reader, Writer};
use crate::header::Header;

/// Number of servo channels of the AL5D.
pub const CHANNELS: usize = 6;

/// Where the arm bridge's watchdog stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum WatchdogState {
    /// No valid command has arrived yet; the arm sits at its init pose.
    Waiting = 0,
    /// Valid commands arrive in time; targets are forwarded.
    Running = 1,
    /// No valid command within the timeout; the arm holds its last safe target.
    Holding = 2,
}

impl WatchdogState {
    fn from_tag(v: u8) -> Option<WatchdogState> {
        match v {
            0 => Some(WatchdogState::Waiting),
            1 => Some(WatchdogState::Running),
            2 => Some(WatchdogState::Holding),
            _ => None,
        }
    }
}

/// The arm's state after the bridge handled a command or a watchdog tick.
///
/// QoS: reliable, blocking; published at the command rate and on every
/// watchdog transition.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmState {
    /// Identity; `frame_id` and `capture_ns` of the last executed command.
    pub header: Header,
    /// Servo targets in µs by channel (base, shoulder, elbow, wrist, wrist
    /// rotate, gripper), before calibration offsets.
    pub pulses: [u16; CHANNELS],
    /// Joint angles in radians (gripper: opening fraction), from `pulses`.
    pub joints: [f32; CHANNELS],
    /// Whether the arm is holding still (watchdog, or no command yet).
    pub held: bool,
    /// The watchdog's state.
    pub watchdog: WatchdogState,
    /// Capture-to-command latency of the last executed command in ns.
    pub latency_ns: Option<u64>,
}

impl Message for ArmState {
    const KIND: Kind = Kind::ArmState;

    fn header(&self) -> &Header {
        &self.header
    }

    fn encode_body(&self, w: &mut Writer) {
        for p in self.pulses {
            w.u16(p);
        }
        for j in self.joints {
            w.f32(j);
        }
        w.bool(self.held);
        w.u8(self.watchdog as u8);
        w.bool(self.latency_ns.is_some());
        w.u64(self.latency_ns.unwrap_or(0));
    }

    fn decode_body(r: &mut Reader<'_>, header: Header) -> Result<Self, DecodeError> {
        let mut pulses = [0; CHANNELS];
        for p in &mut pulses {
            *p = r.u16()?;
        }
        let mut joints = [0.0; CHANNELS];
        for j in &mut joints {
            *j = r.f32("arm joints")?;
        }
        let held = r.bool("held flag")?;
        let tag = r.u8()?;
        let watchdog = WatchdogState::from_tag(tag).ok_or(DecodeError::BadValue {
            what: "watchdog state",
            value: tag.into(),
        })?;
        let has_latency = r.bool("latency flag")?;
        let latency = r.u64()?;
        if !has_latency && latency != 0 {
            return Err(DecodeError::BadValue {
                what: "absent latency",
                value: 1,
            });
        }
        Ok(ArmState {
            header,
            pulses,
            joints,
            held,
            watchdog,
            latency_ns: has_latency.then_some(latency),
        })
    }
}
