//! The AL5D's SSC-32 servo controller protocol, pure core plus serial edge.
//!
//! - [`protocol`]: command strings (`#<ch>P<pulse>…T<ms>\r`), their strict
//!   parser and a line decoder for byte streams, the authors' init string.
//! - [`limits`]: channels, safe ranges, speed limits over time
//!   ([`SpeedBudget`]), calibration offsets and the authors' command row →
//!   pulses.
//! - [`watchdog`]: the pure hold-on-silence state machine.
//! - [`bridge`]: the arm bridge's core ([`Bridge`]) and its writer over a
//!   [`ByteSink`] ([`Arm`]).
//! - [`sink`]: [`ByteSink`], the serial port ([`SerialSink`]) and helpers.
//!
//! The real arm and the simulator share everything but the sink: the
//! simulator process reads the same bytes with [`Receiver`].

pub mod bridge;
pub mod limits;
pub mod protocol;
pub mod sink;
pub mod watchdog;

#[cfg(test)]
mod tests;

pub use bridge::{Arm, ArmError, Bridge, BridgeConfig, BridgeCounters, Dropped, Executed};
pub use limits::{
    ArmClock, CHANNELS, Calibration, MAX_SPEED, SAFE_RANGE, SpeedBudget, pulses_from_row,
};
pub use protocol::{GroupMove, INIT, LineDecoder, ParseError, Received, Receiver, ServoTarget};
pub use sink::{BAUD, ByteSink, FnSink, SerialSink};
pub use watchdog::{Watchdog, WatchdogAction, WatchdogEvent, WatchdogState};
