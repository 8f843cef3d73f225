//! Service health. Published by every service on its own `health` key.

use crate::codec::{DecodeError, Kind, Message, Reader, Writer};
use crate::header::Header;

/// Most named extra counters in one [`Health`].
pub const MAX_EXTRA: usize = 32;

/// Counters every service keeps, since it started.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
pub struct Counters {
    /// Messages received and decoded.
    pub received: u64,
    /// Messages published.
    pub published: u64,
    /// Payloads that did not decode, dropped.
    pub dropped_malformed: u64,
    /// Messages dropped because a newer one replaced them (latest-only queues).
    pub dropped_stale: u64,
    /// Commands dropped as unsafe (non-finite, or malformed at the protocol level).
    pub dropped_unsafe: u64,
    /// Commands executed after clamping to a joint or speed limit.
    pub clamped: u64,
}

/// A periodic health report.
///
/// QoS: best effort; one per second or so. The service's liveliness token,
/// not this message, says whether it is alive.
#[derive(Debug, Clone, PartialEq)]
pub struct Health {
    /// Identity; `seq` counts reports.
    pub header: Header,
    /// Service name (the key chunk of its publisher).
    pub service: String,
    /// Nanoseconds since the service started.
    pub uptime_ns: u64,
    /// Input messages per second over the last report period.
    pub in_hz: f32,
    /// Output messages per second over the last report period.
    pub out_hz: f32,
    /// The common counters.
    pub counters: Counters,
    /// Service-specific counters by name (at most [`MAX_EXTRA`]).
    pub extra: Vec<(String, u64)>,
    /// What the instance runs, by name (at most [`MAX_EXTRA`]): e.g.
    /// `checkpoint` (its directory) and `model` (its id, hex).
    pub labels: Vec<(String, String)>,
}

impl Message for Health {
    const KIND: Kind = Kind::Health;

    fn header(&self) -> &Header {
        &self.header
    }

    fn encode_body(&self, w: &mut Writer) {
        w.str(&self.service);
        w.u64(self.uptime_ns);
        w.f32(self.in_hz);
        w.f32(self.out_hz);
        let c = &self.counters;
        for v in [
            c.received,
            c.published,
            c.dropped_malformed,
            c.dropped_stale,
            c.dropped_unsafe,
            c.clamped,
        ] {
            w.u64(v);
        }
        let extra = &self.extra[..self.extra.len().min(MAX_EXTRA)];
        w.u8(extra.len() as u8);
        for (name, v) in extra {
            w.str(name);
            w.u64(*v);
        }
        let labels = &self.labels[..self.labels.len().min(MAX_EXTRA)];
        w.u8(labels.len() as u8);
        for (name, v) in labels {
            w.str(name);
            w.text(v);
        }
    }

    fn decode_body(r: &mut Reader<'_>, header: Header) -> Result<Self, DecodeError> {
        let service = r.str()?.to_owned();
        let uptime_ns = r.u64()?;
        let in_hz = r.f32("health in_hz")?;
        let out_hz = r.f32("health out_hz")?;
        let counters = Counters {
            received: r.u64()?,
            published: r.u64()?,
            dropped_malformed: r.u64()?,
            dropped_stale: r.u64()?,
            dropped_unsafe: r.u64()?,
            clamped: r.u64()?,
        };
        let n = r.u8()? as usize;
        if n > MAX_EXTRA {
            return Err(DecodeError::TooLarge {
                what: "extra counters",
                got: n as u64,
                max: MAX_EXTRA as u64,
            });
        }
        let mut extra = Vec::with_capacity(n);
        for _ in 0..n {
            let name = r.str()?.to_owned();
            extra.push((name, r.u64()?));
        }
        let n = r.u8()? as usize;
        if n > MAX_EXTRA {
            return Err(DecodeError::TooLarge {
                what: "labels",
                got: n as u64,
                max: MAX_EXTRA as u64,
            });
        }
        let mut labels = Vec::with_capacity(n);
        for _ in 0..n {
            let name = r.str()?.to_owned();
            labels.push((name, r.text()?.to_owned()));
        }
        Ok(Health {
            header,
            service,
            uptime_ns,
            in_hz,
            out_hz,
            counters,
            extra,
            labels,
        })
    }
}
