//! The launcher's control messages: replacing services while the robot
//! runs (`asor replace`), and the hand-over of the arm from one motor
//! instance to another.
//!
//! An operator asks with a [`ReplaceRequest`] on `launcher/replace`; the
//! launcher answers with [`ReplaceReport`]s on `launcher/replace/report`
//! (progress lines, then one with `done`). While the new instances start it
//! tells the arm bridge on `launcher/handover` ([`Handover`]) which motor
//! to expect, then to switch to it.

use crate::codec::{DecodeError, Kind, Message, Reader, Writer};
use crate::header::{Header, Origin};

/// Most services or overrides in one request.
pub const MAX_ITEMS: usize = 32;

/// The step of a hand-over.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum HandoverStage {
    /// A new instance `to` is starting: its commands are refused (and
    /// counted) without holding the arm, until the switch.
    Expect = 1,
    /// From now on only `to`'s commands reach the arm; `from`'s are refused.
    Switch = 2,
    /// The new instance `to` did not come up: forget it.
    Cancel = 3,
}

impl HandoverStage {
    fn from_tag(t: u8) -> Result<HandoverStage, DecodeError> {
        match t {
            1 => Ok(HandoverStage::Expect),
            2 => Ok(HandoverStage::Switch),
            3 => Ok(HandoverStage::Cancel),
            v => Err(DecodeError::BadValue {
                what: "handover stage",
                value: u32::from(v),
            }),
        }
    }
}

/// The launcher to the arm bridge: a motor instance is replaced.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Handover {
    /// Identity; `seq` counts the launcher's hand-overs.
    pub header: Header,
    /// Which step.
    pub stage: HandoverStage,
    /// The instance being replaced (none when the launcher knows of none).
    pub from: Option<Origin>,
    /// The new instance.
    pub to: Origin,
}

impl Message for Handover {
    const KIND: Kind = Kind::Handover;

    fn header(&self) -> &Header {
        &self.header
    }

    fn encode_body(&self, w: &mut Writer) {
        w.u8(self.stage as u8);
        match &self.from {
            Some(o) => {
                w.u8(1);
                w.bytes(&o.0);
            }
            None => w.u8(0),
        }
        w.bytes(&self.to.0);
    }

    fn decode_body(r: &mut Reader<'_>, header: Header) -> Result<Self, DecodeError> {
        let stage = HandoverStage::from_tag(r.u8()?)?;
        let from = match r.u8()? {
            0 => None,
            1 => Some(Origin::from_bytes(r.take(Origin::LEN)?)?),
            v => {
                return Err(DecodeError::BadValue {
                    what: "handover from flag",
                    value: u32::from(v),
                });
            }
        };
        let to = Origin::from_bytes(r.take(Origin::LEN)?)?;
        Ok(Handover {
            header,
            stage,
            from,
            to,
        })
    }
}

/// An operator to the launcher: replace these services, with these flags
/// changed (`asor replace`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReplaceRequest {
    /// Identity.
    pub header: Header,
    /// Chosen by the operator; the reports carry it back.
    pub request: u64,
    /// The services, by their names in the profile.
    pub services: Vec<String>,
    /// Flag overrides, `FLAG=VALUE` (for every named service that takes
    /// the flag) or `SERVICE.FLAG=VALUE`.
    pub set: Vec<String>,
}

fn write_list(w: &mut Writer, items: &[String]) {
    let items = &items[..items.len().min(MAX_ITEMS)];
    w.u8(items.len() as u8);
    for i in items {
        w.text(i);
    }
}

fn read_list(r: &mut Reader<'_>, what: &'static str) -> Result<Vec<String>, DecodeError> {
    let n = r.u8()? as usize;
    if n > MAX_ITEMS {
        return Err(DecodeError::TooLarge {
            what,
            got: n as u64,
            max: MAX_ITEMS as u64,
        });
    }
    (0..n).map(|_| Ok(r.text()?.to_owned())).collect()
}

impl Message for ReplaceRequest {
    const KIND: Kind = Kind::Replace;

    fn header(&self) -> &Header {
        &self.header
    }

    fn encode_body(&self, w: &mut Writer) {
        w.u64(self.request);
        write_list(w, &self.services);
        write_list(w, &self.set);
    }

    fn decode_body(r: &mut Reader<'_>, header: Header) -> Result<Self, DecodeError> {
        Ok(ReplaceRequest {
            header,
            request: r.u64()?,
            services: read_list(r, "services")?,
            set: read_list(r, "overrides")?,
        })
    }
}

/// The launcher's answer to a [`ReplaceRequest`]: one line of progress, or
/// (with `done`) the outcome.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReplaceReport {
    /// Identity.
    pub header: Header,
    /// The request answered.
    pub request: u64,
    /// The last report of the request.
    pub done: bool,
    /// Whether the request succeeded (meaningful with `done`).
    pub ok: bool,
    /// Whether this launcher runs any of the named services. On several
    /// hosts every launcher hears a request; one that runs none of its
    /// services says so (`done`, not `ok`, not `here`) and another's answer
    /// counts.
    pub here: bool,
    /// What happened, for a person.
    pub text: String,
}

impl Message for ReplaceReport {
    const KIND: Kind = Kind::ReplaceReport;

    fn header(&self) -> &Header {
        &self.header
    }

    fn encode_body(&self, w: &mut Writer) {
        w.u64(self.request);
        w.bool(self.done);
        w.bool(self.ok);
        w.bool(self.here);
        w.text(&self.text);
    }

    fn decode_body(r: &mut Reader<'_>, header: Header) -> Result<Self, DecodeError> {
        Ok(ReplaceReport {
            header,
            request: r.u64()?,
            done: r.bool("report done")?,
            ok: r.bool("report ok")?,
            here: r.bool("report here")?,
            text: r.text()?.to_owned(),
        })
    }
}
