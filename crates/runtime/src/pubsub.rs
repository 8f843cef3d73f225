//! Typed publishers and subscribers over the proto codec.

use crate::{RuntimeError, Stats, zerr};
use asor_proto::keys::Key;
use asor_proto::{Message, Origin, decode_segments, encode};
use std::collections::VecDeque;
use std::marker::PhantomData;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use tokio::sync::Notify;
use zenoh::bytes::ZBytes;
use zenoh::qos::{CongestionControl, Priority};

/// How a publisher hands messages to the network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Delivery {
    /// Reliable, and `put` waits when the network is congested: tensors,
    /// commands, state. Nothing is dropped on the way.
    Reliable,
    /// Dropped under congestion and sent at once: camera frames, displays,
    /// health. Pair with a [`Latest`] subscriber.
    Latest,
}

/// The origin of a session's samples: its Zenoh id.
pub(crate) fn origin_of(session: &zenoh::Session) -> Origin {
    Origin(session.zid().to_le_bytes())
}

/// Publishes messages of type `M` on one key; every sample carries the
/// session's [`Origin`] as its attachment.
pub struct Publisher<M> {
    inner: zenoh::pubsub::Publisher<'static>,
    origin: Origin,
    stats: Arc<Stats>,
    seq: AtomicU64,
    _m: PhantomData<fn(M)>,
}

impl<M> std::fmt::Debug for Publisher<M> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Publisher")
            .field("key", &self.inner.key_expr().as_str())
            .finish()
    }
}

impl<M: Message> Publisher<M> {
    pub(crate) async fn declare(
        session: &zenoh::Session,
        key: Key<M>,
        delivery: Delivery,
        stats: Arc<Stats>,
    ) -> Result<Publisher<M>, RuntimeError> {
        let b = session.declare_publisher(key.as_str().to_owned());
        let b = match delivery {
            Delivery::Reliable => b
                .congestion_control(CongestionControl::Block)
                .priority(Priority::Data),
            Delivery::Latest => b
                .congestion_control(CongestionControl::Drop)
                .priority(Priority::Data)
                .express(true),
        };
        Ok(Publisher {
            inner: b.await.map_err(zerr)?,
            origin: origin_of(session),
            stats,
            seq: AtomicU64::new(0),
            _m: PhantomData,
        })
    }

    /// The key.
    pub fn key(&self) -> &str {
        self.inner.key_expr().as_str()
    }

    /// The next sequence number for this publisher's headers (0, 1, 2, …).
    pub fn next_seq(&self) -> u64 {
        self.seq.fetch_add(1, Ordering::Relaxed)
    }

    /// Encodes and publishes one message, with the session's [`Origin`].
    pub async fn put(&self, m: &M) -> Result<(), RuntimeError> {
        self.inner
            .put(encode(m))
            .attachment(self.origin.0)
            .await
            .map_err(zerr)?;
        Stats::add(&self.stats.published, 1);
        Ok(())
    }

    /// Publishes bytes that are not a valid message (tests of the receivers).
    #[doc(hidden)]
    pub async fn put_raw(&self, bytes: Vec<u8>) -> Result<(), RuntimeError> {
        self.inner
            .put(bytes)
            .attachment(self.origin.0)
            .await
            .map_err(zerr)
    }

    /// The origin its samples carry.
    pub fn origin(&self) -> Origin {
        self.origin
    }

    /// Whether any subscriber matches this publisher now (to wait for one
    /// before publishing, instead of sleeping).
    pub async fn has_subscribers(&self) -> Result<bool, RuntimeError> {
        Ok(self.inner.matching_status().await.map_err(zerr)?.matching())
    }
}

/// Decodes a payload straight from the pieces Zenoh reassembled it in (a
/// large frame arrives as one piece per transport batch), so its pixels are
/// copied once, into the message, and never first joined into one buffer.
fn decode_counted<M: Message>(stats: &Stats, key: &str, payload: &ZBytes) -> Option<M> {
    // A message under Zenoh's batch size arrives as one slice: decode it
    // without collecting the pieces into a `Vec`.
    let mut slices = payload.slices();
    let first = slices.next().unwrap_or(&[]);
    let decoded = match slices.next() {
        None => decode_segments::<M>(&[first]),
        Some(second) => {
            let pieces: Vec<&[u8]> = [first, second].into_iter().chain(slices).collect();
            decode_segments::<M>(&pieces)
        }
    };
    match decoded {
        Ok(m) => {
            Stats::add(&stats.received, 1);
            Some(m)
        }
        Err(e) => {
            Stats::add(&stats.dropped_malformed, 1);
            tracing::warn!(key, error = %e, len = payload.len(), "dropped a malformed message");
            None
        }
    }
}

/// Receives every message of type `M` on a key, in order; reliable, and it
/// applies back-pressure when the service falls behind (Zenoh's FIFO of 256).
pub struct Subscriber<M> {
    inner: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    stats: Arc<Stats>,
    _m: PhantomData<fn() -> M>,
}

impl<M> std::fmt::Debug for Subscriber<M> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Subscriber")
            .field("key", &self.inner.key_expr().as_str())
            .finish()
    }
}

impl<M: Message> Subscriber<M> {
    pub(crate) async fn declare(
        session: &zenoh::Session,
        key: Key<M>,
        stats: Arc<Stats>,
    ) -> Result<Subscriber<M>, RuntimeError> {
        let inner = session
            .declare_subscriber(key.as_str().to_owned())
            .await
            .map_err(zerr)?;
        Ok(Subscriber {
            inner,
            stats,
            _m: PhantomData,
        })
    }

    /// The next message that decodes; malformed payloads are dropped and
    /// counted on the way. Errors only when the session closes.
    pub async fn recv(&self) -> Result<M, RuntimeError> {
        self.recv_from().await.map(|(m, _)| m)
    }

    /// The next message that decodes, with the [`Origin`] of its publisher:
    /// `None` when the sample carries no attachment or one that is not an
    /// origin (a publisher outside the runtime).
    pub async fn recv_from(&self) -> Result<(M, Option<Origin>), RuntimeError> {
        loop {
            let s = self
                .inner
                .recv_async()
                .await
                .map_err(|_| RuntimeError::Closed)?;
            if let Some(m) = decode_counted(&self.stats, s.key_expr().as_str(), s.payload()) {
                let origin = s
                    .attachment()
                    .and_then(|a| Origin::from_bytes(&a.to_bytes()).ok());
                return Ok((m, origin));
            }
        }
    }
}

#[derive(Debug)]
struct Slot {
    /// Unread payloads with their keys, oldest first, at most `capacity`.
    unread: Mutex<VecDeque<(String, ZBytes)>>,
    capacity: usize,
    notify: Notify,
}

/// Receives only the newest messages on a key: by default the newest one
/// (one that is not read before the next arrives is dropped, not decoded,
/// and counted as stale), or the newest `capacity` ([`Latest::recv`] hands
/// them on oldest first). For camera frames, where an old frame is worse
/// than none, and for readers that must never hold up a publisher: the
/// callback never blocks, whatever the reader does.
pub struct Latest<M> {
    _inner: zenoh::pubsub::Subscriber<()>,
    slot: Arc<Slot>,
    stats: Arc<Stats>,
    _m: PhantomData<fn() -> M>,
}

impl<M> std::fmt::Debug for Latest<M> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Latest")
            .field("key", &self._inner.key_expr().as_str())
            .field("capacity", &self.slot.capacity)
            .finish()
    }
}

impl<M: Message> Latest<M> {
    pub(crate) async fn declare(
        session: &zenoh::Session,
        key: Key<M>,
        capacity: usize,
        stats: Arc<Stats>,
    ) -> Result<Latest<M>, RuntimeError> {
        let capacity = capacity.max(1);
        let slot = Arc::new(Slot {
            unread: Mutex::new(VecDeque::with_capacity(capacity)),
            capacity,
            notify: Notify::new(),
        });
        let (s, st) = (slot.clone(), stats.clone());
        // The callback runs on Zenoh's thread: it only keeps the payload (a
        // reference to Zenoh's buffers, not a copy) in the slot and wakes the
        // reader, never blocks and never calls Zenoh.
        let inner = session
            .declare_subscriber(key.as_str().to_owned())
            .callback(move |sample| {
                let bytes = sample.payload().clone();
                let key = sample.key_expr().as_str().to_owned();
                let mut unread = s.unread.lock().unwrap_or_else(|p| p.into_inner());
                if unread.len() >= s.capacity {
                    unread.pop_front();
                    Stats::add(&st.dropped_stale, 1);
                }
                unread.push_back((key, bytes));
                drop(unread);
                s.notify.notify_one();
            })
            .await
            .map_err(zerr)?;
        Ok(Latest {
            _inner: inner,
            slot,
            stats,
            _m: PhantomData,
        })
    }

    /// The oldest unread message that decodes, waiting for one if none is
    /// unread (with capacity 1: the newest).
    pub async fn recv(&self) -> M {
        loop {
            if let Some(m) = self.try_recv() {
                return m;
            }
            self.slot.notify.notified().await;
        }
    }

    /// The oldest unread message if one arrived since the last read and
    /// decodes (malformed ones are dropped and counted on the way).
    pub fn try_recv(&self) -> Option<M> {
        loop {
            let taken = self
                .slot
                .unread
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .pop_front();
            let (key, bytes) = taken?;
            if let Some(m) = decode_counted(&self.stats, &key, &bytes) {
                return Some(m);
            }
        }
    }
}

/// Publishes raw bytes (no codec envelope) on one key: the simulated serial
/// line and control signals. Reliable and blocking.
pub struct RawPublisher {
    inner: zenoh::pubsub::Publisher<'static>,
    stats: Arc<Stats>,
}

impl std::fmt::Debug for RawPublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RawPublisher")
            .field("key", &self.inner.key_expr().as_str())
            .finish()
    }
}

impl RawPublisher {
    pub(crate) async fn declare(
        session: &zenoh::Session,
        key: String,
        stats: Arc<Stats>,
    ) -> Result<RawPublisher, RuntimeError> {
        let inner = session
            .declare_publisher(key)
            .congestion_control(CongestionControl::Block)
            .priority(Priority::Data)
            .await
            .map_err(zerr)?;
        Ok(RawPublisher { inner, stats })
    }

    /// The key.
    pub fn key(&self) -> &str {
        self.inner.key_expr().as_str()
    }

    /// Publishes `bytes` as they are.
    pub async fn put(&self, bytes: &[u8]) -> Result<(), RuntimeError> {
        self.inner.put(bytes.to_vec()).await.map_err(zerr)?;
        Stats::add(&self.stats.published, 1);
        Ok(())
    }

    /// Whether any subscriber matches this publisher now.
    pub async fn has_subscribers(&self) -> Result<bool, RuntimeError> {
        Ok(self.inner.matching_status().await.map_err(zerr)?.matching())
    }

    /// A [`std::io::Write`]-like sink for blocking code: bytes are handed to
    /// an unbounded queue and published in order by a task on the runtime.
    pub fn into_sink(self) -> RawSink {
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<Vec<u8>>();
        let task = tokio::spawn(async move {
            while let Some(b) = rx.recv().await {
                if let Err(e) = self.put(&b).await {
                    tracing::warn!(key = self.key(), error = %e, "raw bytes not sent");
                }
            }
        });
        RawSink { tx, _task: task }
    }
}

/// Bytes queued for a [`RawPublisher`]; see [`RawPublisher::into_sink`].
#[derive(Debug)]
pub struct RawSink {
    tx: tokio::sync::mpsc::UnboundedSender<Vec<u8>>,
    _task: tokio::task::JoinHandle<()>,
}

impl RawSink {
    /// Queues `bytes`; fails only when the publishing task has ended.
    pub fn send(&self, bytes: &[u8]) -> std::io::Result<()> {
        self.tx
            .send(bytes.to_vec())
            .map_err(|_| std::io::Error::new(std::io::ErrorKind::BrokenPipe, "bus closed"))
    }
}

/// Receives raw bytes on a key (possibly a wildcard), in order, reliably.
pub struct RawSubscriber {
    inner: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    stats: Arc<Stats>,
}

impl std::fmt::Debug for RawSubscriber {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RawSubscriber")
            .field("key", &self.inner.key_expr().as_str())
            .finish()
    }
}

impl RawSubscriber {
    pub(crate) async fn declare(
        session: &zenoh::Session,
        key: String,
        stats: Arc<Stats>,
    ) -> Result<RawSubscriber, RuntimeError> {
        let inner = session.declare_subscriber(key).await.map_err(zerr)?;
        Ok(RawSubscriber { inner, stats })
    }

    /// The next payload. Errors only when the session closes.
    pub async fn recv(&self) -> Result<Vec<u8>, RuntimeError> {
        let s = self
            .inner
            .recv_async()
            .await
            .map_err(|_| RuntimeError::Closed)?;
        Stats::add(&self.stats.received, 1);
        Ok(s.payload().to_bytes().into_owned())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use asor_proto::{Frame, Header};
    use std::sync::atomic::Ordering;

    fn frame() -> Frame {
        Frame {
            header: Header::new("camera"),
            width: 640,
            height: 480,
            rgb: (0..640 * 480 * 3).map(|i| (i % 251) as u8).collect(),
        }
    }

    /// The bytes in pieces of `n` bytes, appended without copying, as Zenoh
    /// hands over a message that spanned several batches.
    fn in_pieces(bytes: &[u8], n: usize) -> ZBytes {
        let mut w = ZBytes::writer();
        for piece in bytes.chunks(n) {
            w.append(ZBytes::from(piece.to_vec()));
        }
        w.finish()
    }

    #[test]
    fn one_slice_and_many_pieces_decode_alike_and_count() {
        let stats = Stats::default();
        let f = frame();
        let bytes = asor_proto::encode(&f);
        let whole = ZBytes::from(bytes.clone());
        assert_eq!(whole.slices().count(), 1);
        let pieces = in_pieces(&bytes, 65_000);
        assert!(pieces.slices().count() > 1);
        assert_eq!(
            decode_counted::<Frame>(&stats, "k", &whole),
            Some(f.clone())
        );
        assert_eq!(decode_counted::<Frame>(&stats, "k", &pieces), Some(f));
        assert_eq!(stats.received.load(Ordering::Relaxed), 2);

        // Damaged, whole or in pieces: dropped and counted, never decoded.
        let cut = &bytes[..bytes.len() - 7];
        assert_eq!(
            decode_counted::<Frame>(&stats, "k", &ZBytes::from(cut.to_vec())),
            None
        );
        assert_eq!(
            decode_counted::<Frame>(&stats, "k", &in_pieces(cut, 4_093)),
            None
        );
        assert_eq!(decode_counted::<Frame>(&stats, "k", &ZBytes::new()), None);
        assert_eq!(stats.dropped_malformed.load(Ordering::Relaxed), 3);
        assert_eq!(stats.received.load(Ordering::Relaxed), 2);
    }
}
