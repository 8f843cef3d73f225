//! SSC-32 command strings: formatting and a strict parser.
//!
//! A group move is `#<ch>P<pulse>[S<speed>]…[T<ms>]\r`: channel 0–31, pulse
//! width 500–2500 µs, optional per-servo speed in µs/s, optional move time in
//! ms for the whole group (up to 65535), ended by a carriage return
//! (`tech.md` §5, `seed-code.md` §5). The board ignores spaces and case; the
//! parser does too, and rejects everything else.

use std::fmt::Write as _;

/// Highest channel number of the board.
pub const MAX_CHANNEL: u8 = 31;
/// Pulse widths the board accepts, in µs.
pub const PULSE_RANGE: (u16, u16) = (500, 2500);
/// Longest line the parser accepts, in bytes (32 servos with speed plus `T`
/// fit in about 450).
pub const MAX_LINE: usize = 512;
/// The authors' init command: every servo to its start pose at a gentle speed.
pub const INIT: &str = "#0P1500S200#1P1600S200#2P1400S200#3P1500S200#4P1450S200#5P1400S250\r";
/// The start pose of the authors' init command, by channel.
pub const INIT_PULSES: [u16; 6] = [1500, 1600, 1400, 1500, 1450, 1400];
/// The speeds of the authors' init command, by channel, in µs/s.
pub const INIT_SPEEDS: [u16; 6] = [200, 200, 200, 200, 200, 250];

/// One servo of a group move.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ServoTarget {
    /// Channel, 0 ..= [`MAX_CHANNEL`].
    pub channel: u8,
    /// Pulse width in µs, inside [`PULSE_RANGE`].
    pub pulse: u16,
    /// Speed in µs per second, if limited.
    pub speed: Option<u16>,
}

/// A group move: servos that start and end together.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct GroupMove {
    /// The servos, each channel at most once.
    pub targets: Vec<ServoTarget>,
    /// Move time of the whole group in ms.
    pub time_ms: Option<u16>,
}

/// Why a line is not a valid group move.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ParseError {
    /// The line does not end with `\r`.
    #[error("line does not end with a carriage return")]
    NoTerminator,
    /// The line is longer than [`MAX_LINE`].
    #[error("line longer than {MAX_LINE} bytes")]
    TooLong,
    /// The line was cancelled with ESC, as the board does.
    #[error("line cancelled with ESC")]
    Cancelled,
    /// A byte that has no place at this position.
    #[error("unexpected {found:?} at byte {at}")]
    Unexpected {
        /// Offset in the line.
        at: usize,
        /// The character found (or `\0` for a non-ASCII byte).
        found: char,
    },
    /// A letter without digits, or a number too long.
    #[error("bad number at byte {0}")]
    BadNumber(usize),
    /// A channel over [`MAX_CHANNEL`].
    #[error("channel {0} out of range")]
    BadChannel(u32),
    /// A pulse outside [`PULSE_RANGE`].
    #[error("pulse {0} out of range")]
    BadPulse(u32),
    /// A speed or time over 65535.
    #[error("value {0} out of range")]
    BadValue(u32),
    /// A channel named twice in one group.
    #[error("channel {0} named twice")]
    Duplicate(u8),
    /// No servo in the group.
    #[error("no servo in the group")]
    Empty,
}

impl GroupMove {
    /// A group that moves the given `(channel, pulse)` pairs in `time_ms`.
    pub fn new(targets: impl IntoIterator<Item = (u8, u16)>, time_ms: Option<u16>) -> GroupMove {
        GroupMove {
            targets: targets
                .into_iter()
                .map(|(channel, pulse)| ServoTarget {
                    channel,
                    pulse,
                    speed: None,
                })
                .collect(),
            time_ms,
        }
    }

    /// The authors' init command as a group (formats to [`INIT`]).
    pub fn init() -> GroupMove {
        GroupMove {
            targets: (0..6)
                .map(|ch| ServoTarget {
                    channel: ch as u8,
                    pulse: INIT_PULSES[ch],
                    speed: Some(INIT_SPEEDS[ch]),
                })
                .collect(),
            time_ms: None,
        }
    }

    /// The command string, ending in `\r`.
    pub fn format(&self) -> String {
        let mut s = String::with_capacity(12 * self.targets.len() + 8);
        for t in &self.targets {
            // Writing to a String cannot fail.
            let _ = write!(s, "#{}P{}", t.channel, t.pulse);
            if let Some(sp) = t.speed {
                let _ = write!(s, "S{sp}");
            }
        }
        if let Some(t) = self.time_ms {
            let _ = write!(s, "T{t}");
        }
        s.push('\r');
        s
    }

    /// Parses one line, which must end with `\r` and hold nothing else.
    pub fn parse(line: &[u8]) -> Result<GroupMove, ParseError> {
        if line.len() > MAX_LINE {
            return Err(ParseError::TooLong);
        }
        let Some((&b'\r', body)) = line.split_last() else {
            return Err(ParseError::NoTerminator);
        };
        if body.contains(&0x1B) {
            return Err(ParseError::Cancelled);
        }
        let mut p = Cursor { s: body, at: 0 };
        let mut targets: Vec<ServoTarget> = Vec::new();
        let mut time_ms = None;
        while let Some((at, c)) = p.letter() {
            match c {
                b'#' if time_ms.is_none() => {
                    let ch = p.number()?;
                    if ch > u32::from(MAX_CHANNEL) {
                        return Err(ParseError::BadChannel(ch));
                    }
                    let channel = ch as u8;
                    if targets.iter().any(|t| t.channel == channel) {
                        return Err(ParseError::Duplicate(channel));
                    }
                    match p.letter() {
                        Some((_, b'P')) => {}
                        Some((at, c)) => return Err(unexpected(at, c)),
                        None => return Err(ParseError::BadNumber(p.at)),
                    }
                    let pw = p.number()?;
                    if !(u32::from(PULSE_RANGE.0)..=u32::from(PULSE_RANGE.1)).contains(&pw) {
                        return Err(ParseError::BadPulse(pw));
                    }
                    let speed = if p.peek_letter() == Some(b'S') {
                        p.letter();
                        Some(u16_value(p.number()?)?)
                    } else {
                        None
                    };
                    targets.push(ServoTarget {
                        channel,
                        pulse: pw as u16,
                        speed,
                    });
                }
                b'T' if time_ms.is_none() && !targets.is_empty() => {
                    time_ms = Some(u16_value(p.number()?)?);
                }
                c => return Err(unexpected(at, c)),
            }
        }
        if targets.is_empty() {
            return Err(ParseError::Empty);
        }
        Ok(GroupMove { targets, time_ms })
    }

    /// The pulses after this move of a six-channel arm that was at `current`:
    /// channels not in the group keep their pulse, channels over 5 are ignored.
    pub fn apply(&self, current: [u16; 6]) -> [u16; 6] {
        let mut out = current;
        for t in &self.targets {
            if let Some(p) = out.get_mut(t.channel as usize) {
                *p = t.pulse;
            }
        }
        out
    }
}

fn unexpected(at: usize, c: u8) -> ParseError {
    ParseError::Unexpected {
        at,
        found: if c.is_ascii() { c as char } else { '\0' },
    }
}

fn u16_value(v: u32) -> Result<u16, ParseError> {
    u16::try_from(v).map_err(|_| ParseError::BadValue(v))
}

struct Cursor<'a> {
    s: &'a [u8],
    at: usize,
}

impl Cursor<'_> {
    fn skip_spaces(&mut self) {
        while self.s.get(self.at) == Some(&b' ') {
            self.at += 1;
        }
    }

    /// The next non-space byte, upper-cased, with its offset.
    fn letter(&mut self) -> Option<(usize, u8)> {
        self.skip_spaces();
        let c = *self.s.get(self.at)?;
        self.at += 1;
        Some((self.at - 1, c.to_ascii_uppercase()))
    }

    fn peek_letter(&mut self) -> Option<u8> {
        self.skip_spaces();
        self.s.get(self.at).map(u8::to_ascii_uppercase)
    }

    /// A decimal number of 1 to 5 digits (spaces before it are skipped).
    fn number(&mut self) -> Result<u32, ParseError> {
        self.skip_spaces();
        let start = self.at;
        while self.s.get(self.at).is_some_and(u8::is_ascii_digit) {
            self.at += 1;
        }
        let digits = &self.s[start..self.at];
        if digits.is_empty() || digits.len() > 5 {
            return Err(ParseError::BadNumber(start));
        }
        Ok(digits
            .iter()
            .fold(0u32, |n, d| n * 10 + u32::from(d - b'0')))
    }
}

/// Splits a byte stream into lines at `\r` and parses each, for the
/// simulator process and tests. A line over [`MAX_LINE`] is reported once and
/// skipped up to its `\r`.
#[derive(Debug, Default)]
pub struct LineDecoder {
    buf: Vec<u8>,
    overlong: bool,
}

impl LineDecoder {
    /// An empty decoder.
    pub fn new() -> LineDecoder {
        LineDecoder::default()
    }

    /// Feeds bytes; returns the parse result of every line they complete.
    pub fn push(&mut self, bytes: &[u8]) -> Vec<Result<GroupMove, ParseError>> {
        let mut out = Vec::new();
        for &b in bytes {
            if self.overlong {
                if b == b'\r' {
                    self.overlong = false;
                }
                continue;
            }
            self.buf.push(b);
            if b == b'\r' {
                out.push(GroupMove::parse(&self.buf));
                self.buf.clear();
            } else if self.buf.len() >= MAX_LINE {
                out.push(Err(ParseError::TooLong));
                self.buf.clear();
                self.overlong = true;
            }
        }
        out
    }
}

/// One move the receiving end executed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Received {
    /// The six servo targets after the move, calibration removed.
    pub pulses: [u16; 6],
    /// The move time, if the line gave one.
    pub time_ms: Option<u16>,
}

/// The board's end of the line, for the simulator process: bytes in, servo
/// targets out. It reads exactly what [`crate::Arm`] writes to a serial port.
#[derive(Debug)]
pub struct Receiver {
    decoder: LineDecoder,
    calibration: crate::Calibration,
    pulses: [u16; 6],
    malformed: u64,
}

impl Receiver {
    /// A receiver whose servos start at `start` (logical pulses), undoing
    /// `calibration` (the sender's) on every pulse it reads.
    pub fn new(calibration: crate::Calibration, start: [u16; 6]) -> Receiver {
        Receiver {
            decoder: LineDecoder::new(),
            calibration,
            pulses: start,
            malformed: 0,
        }
    }

    /// The current targets.
    pub fn pulses(&self) -> [u16; 6] {
        self.pulses
    }

    /// Lines that did not parse, since the start.
    pub fn malformed(&self) -> u64 {
        self.malformed
    }

    /// Feeds bytes; returns every move they complete, in order. Malformed
    /// lines are counted and skipped, as the board ignores them.
    pub fn push(&mut self, bytes: &[u8]) -> Vec<Received> {
        let mut out = Vec::new();
        for line in self.decoder.push(bytes) {
            match line {
                Ok(g) => {
                    for t in &g.targets {
                        let ch = t.channel as usize;
                        if let Some(p) = self.pulses.get_mut(ch) {
                            *p = self.calibration.remove(ch, t.pulse);
                        }
                    }
                    out.push(Received {
                        pulses: self.pulses,
                        time_ms: g.time_ms,
                    });
                }
                Err(_) => self.malformed += 1,
            }
        }
        out
    }
}
