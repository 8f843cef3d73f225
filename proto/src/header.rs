//! The header every message carries: identity and time of validity.

use crate::PROTOCOL_VERSION;
use crate::codec::{DecodeError, Reader, Writer};

/// Identity and time of validity of a message.
///
/// `frame_id` and `capture_ns` travel down the pipeline unchanged: a motor
/// command carries the id and capture time of the camera frame it answers, so
/// the arm bridge can measure capture-to-command latency and a consumer can
/// match messages of one frame.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Header {
    /// Protocol version; [`PROTOCOL_VERSION`] for every message this build writes.
    pub version: u16,
    /// Per-publisher sequence number, incremented by one for every message;
    /// consumers must tolerate gaps.
    pub seq: u64,
    /// Capture time of the frame this message derives from, in nanoseconds
    /// since the Unix epoch (or since the start of a simulated run).
    pub capture_ns: u64,
    /// Id of the camera frame this message derives from.
    pub frame_id: u64,
    /// Episode id; a new id means a new task, and consumers reset their state.
    pub episode_id: u64,
    /// Id of the checkpoint whose networks made this message (or the input
    /// it derives from): a stage that runs a checkpoint stamps its own
    /// ([`model_id`]), a derived header keeps its parent's, 0 means none.
    /// A stage that runs a checkpoint takes no input stamped by another,
    /// so a frame is never processed by a mixed pair (during `asor
    /// replace`, two checkpoints' stages run side by side).
    pub model: u64,
    /// Name of the publishing service (at most [`crate::codec::MAX_NAME`] bytes).
    pub source: String,
}

impl Header {
    /// A header of this protocol version with everything else zero.
    pub fn new(source: impl Into<String>) -> Header {
        Header {
            version: PROTOCOL_VERSION,
            seq: 0,
            capture_ns: 0,
            frame_id: 0,
            episode_id: 0,
            model: 0,
            source: source.into(),
        }
    }

    /// A header for a message derived from `parent`: same frame, capture time,
    /// episode and model, with this publisher's source and sequence number.
    pub fn derived(parent: &Header, source: impl Into<String>, seq: u64) -> Header {
        Header {
            version: PROTOCOL_VERSION,
            seq,
            capture_ns: parent.capture_ns,
            frame_id: parent.frame_id,
            episode_id: parent.episode_id,
            model: parent.model,
            source: source.into(),
        }
    }

    pub(crate) fn encode(&self, w: &mut Writer) {
        w.u64(self.seq);
        w.u64(self.capture_ns);
        w.u64(self.frame_id);
        w.u64(self.episode_id);
        w.u64(self.model);
        w.str(&self.source);
    }

    pub(crate) fn decode(r: &mut Reader<'_>, version: u16) -> Result<Header, DecodeError> {
        Ok(Header {
            version,
            seq: r.u64()?,
            capture_ns: r.u64()?,
            frame_id: r.u64()?,
            episode_id: r.u64()?,
            model: r.u64()?,
            source: r.str()?.to_owned(),
        })
    }
}

/// The id of a checkpoint in [`Header::model`]: FNV-1a (64 bit) over its
/// files' bytes in the order given (`config.json`, then the weights), never
/// 0 (0 means no checkpoint).
pub fn model_id<'a>(files: impl IntoIterator<Item = &'a [u8]>) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for f in files {
        for &b in f {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
        // A file boundary, so moving bytes between files changes the id.
        h ^= 0xff;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h.max(1)
}

/// Who published a message: the publishing session's id, 16 bytes (Zenoh's
/// session id, unique per process run).
///
/// It travels beside the message, not in it: the runtime's typed publisher
/// attaches it to every sample (a Zenoh attachment of exactly [`Origin::LEN`]
/// bytes) and its subscriber hands it to the stage with the message, so two
/// processes publishing on one key are told apart, and a restarted process
/// is a new origin. The layout of the messages is unchanged by it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Origin(pub [u8; Origin::LEN]);

impl Origin {
    /// Length of an origin on the wire.
    pub const LEN: usize = 16;

    /// The origin in an attachment: exactly [`Origin::LEN`] bytes.
    pub fn from_bytes(b: &[u8]) -> Result<Origin, DecodeError> {
        let a: [u8; Origin::LEN] = b.try_into().map_err(|_| DecodeError::BadValue {
            what: "origin length",
            value: b.len().min(u32::MAX as usize) as u32,
        })?;
        Ok(Origin(a))
    }

    /// The origin of a session id as Zenoh prints it (hex, most
    /// significant digit first, at most 32 digits): what `--instance` takes.
    pub fn from_hex(s: &str) -> Option<Origin> {
        if s.is_empty() || s.len() > 32 || !s.bytes().all(|b| b.is_ascii_hexdigit()) {
            return None;
        }
        u128::from_str_radix(s, 16)
            .ok()
            .map(|v| Origin(v.to_le_bytes()))
    }
}

impl std::fmt::Display for Origin {
    /// Lower-case hex, most significant byte first (as Zenoh prints its ids).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s = self.0.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
        if s == 0 {
            return write!(f, "0");
        }
        for b in self.0[..s].iter().rev() {
            write!(f, "{b:02x}")?;
        }
        Ok(())
    }
}
