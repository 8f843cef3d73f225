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
            source: source.into(),
        }
    }

    /// A header for a message derived from `parent`: same frame, capture time
    /// and episode, with this publisher's source and sequence number.
    pub fn derived(parent: &Header, source: impl Into<String>, seq: u64) -> Header {
        Header {
            version: PROTOCOL_VERSION,
            seq,
            capture_ns: parent.capture_ns,
            frame_id: parent.frame_id,
            episode_id: parent.episode_id,
            source: source.into(),
        }
    }

    pub(crate) fn encode(&self, w: &mut Writer) {
        w.u64(self.seq);
        w.u64(self.capture_ns);
        w.u64(self.frame_id);
        w.u64(self.episode_id);
        w.str(&self.source);
    }

    pub(crate) fn decode(r: &mut Reader<'_>, version: u16) -> Result<Header, DecodeError> {
        Ok(Header {
            version,
            seq: r.u64()?,
            capture_ns: r.u64()?,
            frame_id: r.u64()?,
            episode_id: r.u64()?,
            source: r.str()?.to_owned(),
        })
    }
}
