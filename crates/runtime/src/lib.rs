//! What every ASOR service shares: its Zenoh session, typed publishers and
//! subscribers over the `asor-proto` codec, a liveliness token, a health
//! report, tracing and shutdown.
//!
//! A service is a [`Stage`] (a pure core and the declaration of its
//! [`Ports`]) that [`serve`] runs; see [`stage`].
//!
//! A service opens one [`Node`] and asks it for [`Publisher`]s,
//! [`Subscriber`]s (reliable, every message) and [`Latest`] subscribers
//! (latest-only, for camera frames). No service formats a key or calls the
//! codec itself. Payloads that do not decode are dropped, logged and counted
//! in [`Stats`]; they never end a service.
//!
//! Zenoh needs a multi-thread tokio runtime (it panics on a current-thread
//! one): `#[tokio::main]` and `#[tokio::test(flavor = "multi_thread")]`.

mod checkpoint;
mod clock;
pub mod config;
pub mod episode;
mod pubsub;
mod shutdown;
pub mod stage;
pub mod tls;
pub mod viz;

#[cfg(test)]
mod tests;

pub use checkpoint::{CheckpointArgs, model_id_of};
pub use clock::{Clock, Now, wall_ns};
pub use config::{Mode, RuntimeConfig};
pub use episode::{TaskChange, TaskTracker};
pub use pubsub::{Delivery, Latest, Publisher, RawPublisher, RawSink, RawSubscriber, Subscriber};
pub use shutdown::{PARENT_PIPE_ENV, Shutdown, ShutdownTrigger, shutdown, shutdown_on_signal};
pub use stage::{
    DROPPED_DUPLICATE, DROPPED_OTHER_MODEL, Dropped, Pipe, Ports, ServeArgs, Stage, Wake, main,
    serve, serve_labelled,
};
pub use viz::{Viz, VizArgs, VizTarget, WebArgs, WebViewer};

use asor_proto::keys::{self, Key, Name, NameError, Topic};
use asor_proto::{Counters, Header, Health, Message};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// Why the runtime could not do what was asked.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// A robot or service name that would break a key.
    #[error("invalid name: {0}")]
    Name(#[from] NameError),
    /// The session settings are invalid.
    #[error("zenoh config, {what}: {why}")]
    Config {
        /// What was being done.
        what: String,
        /// Zenoh's reason.
        why: String,
    },
    /// A Zenoh operation failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The subscriber's session is closed.
    #[error("subscriber closed")]
    Closed,
}

pub(crate) fn zerr(e: zenoh::Error) -> RuntimeError {
    RuntimeError::Zenoh(e.to_string())
}

/// The health extra that says how long a service has been on its current
/// event, in ms (0: idle).
pub const BUSY_MS: &str = "busy_ms";

/// Counters of one service, shared by all its publishers and subscribers.
#[derive(Debug, Default)]
pub struct Stats {
    /// Messages received and decoded.
    pub received: AtomicU64,
    /// Messages published.
    pub published: AtomicU64,
    /// Payloads that did not decode.
    pub dropped_malformed: AtomicU64,
    /// Messages replaced by a newer one before they were read.
    pub dropped_stale: AtomicU64,
    /// Commands dropped as unsafe (set by the service).
    pub dropped_unsafe: AtomicU64,
    /// Commands clamped (set by the service).
    pub clamped: AtomicU64,
    /// Service-specific counters, reported in [`Health::extra`].
    extra: std::sync::Mutex<std::collections::BTreeMap<String, u64>>,
    /// What the instance runs, reported in [`Health::labels`].
    labels: std::sync::Mutex<std::collections::BTreeMap<String, String>>,
    /// Since when the service has been on its current event (`None`:
    /// waiting for one); reported as `busy_ms`, so the launcher tells a
    /// hung stage from an idle one.
    busy_since: std::sync::Mutex<Option<Instant>>,
}

impl Stats {
    /// A snapshot in the wire's form.
    pub fn counters(&self) -> Counters {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        Counters {
            received: g(&self.received),
            published: g(&self.published),
            dropped_malformed: g(&self.dropped_malformed),
            dropped_stale: g(&self.dropped_stale),
            dropped_unsafe: g(&self.dropped_unsafe),
            clamped: g(&self.clamped),
        }
    }

    /// Sets a service-specific counter (reported in [`Health::extra`]).
    pub fn set_extra(&self, name: &str, value: u64) {
        self.extra
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(name.to_owned(), value);
    }

    /// Sets a label (reported in [`Health::labels`]), e.g. the checkpoint.
    pub fn set_label(&self, name: &str, value: &str) {
        self.labels
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(name.to_owned(), value.to_owned());
    }

    /// The labels.
    pub fn labels(&self) -> Vec<(String, String)> {
        self.labels
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect()
    }

    /// Adds `n` to a service-specific counter.
    pub fn add_extra(&self, name: &str, n: u64) {
        *self
            .extra
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .entry(name.to_owned())
            .or_default() += n;
    }

    /// Marks the start (`true`) or the end of work on one event.
    pub fn set_busy(&self, busy: bool) {
        *self.busy_since.lock().unwrap_or_else(|p| p.into_inner()) = busy.then(Instant::now);
    }

    /// How long the service has been on its current event (zero when idle).
    pub fn busy_for(&self) -> Duration {
        self.busy_since
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .map_or(Duration::ZERO, |t| t.elapsed())
    }

    /// Removes a service-specific counter (a condition that ended).
    pub fn remove_extra(&self, name: &str) {
        self.extra
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .remove(name);
    }

    /// The service-specific counters.
    pub fn extra(&self) -> Vec<(String, u64)> {
        self.extra
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .iter()
            .map(|(k, v)| (k.clone(), *v))
            .collect()
    }

    /// Adds `n` to one of the counters.
    pub fn add(a: &AtomicU64, n: u64) {
        a.fetch_add(n, Ordering::Relaxed);
    }
}

/// One service on the bus: its session, names, counters and liveliness token.
///
/// Dropping the node undeclares its token; [`Node::close`] also closes the
/// session, so peers see the service leave at once.
pub struct Node {
    session: zenoh::Session,
    robot: Name,
    service: Name,
    stats: Arc<Stats>,
    /// This session is a router that enforces access control: its health
    /// reports carry `acl_denied`.
    enforces_acl: bool,
    started: Instant,
    _token: zenoh::liveliness::LivelinessToken,
}

impl std::fmt::Debug for Node {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Node")
            .field("robot", &self.robot)
            .field("service", &self.service)
            .finish_non_exhaustive()
    }
}

impl Node {
    /// Opens a session for `service` and declares its liveliness token at
    /// `asor/@v2/{robot}/{service}/alive`.
    pub async fn open(cfg: &RuntimeConfig, service: &str) -> Result<Node, RuntimeError> {
        let robot = cfg.robot()?;
        let service = Name::new(service)?;
        let session = zenoh::open(cfg.to_zenoh_as(service.as_str())?)
            .await
            .map_err(zerr)?;
        let token = session
            .liveliness()
            .declare_token(keys::alive(&robot, &service, &pubsub::origin_of(&session)))
            .await
            .map_err(zerr)?;
        tracing::info!(robot = %robot, service = %service, zid = %session.zid(), "joined the bus");
        let stats = Arc::new(Stats::default());
        // The process id, so an operator (or a test) can find the process
        // behind a health report.
        stats.set_extra("pid", u64::from(std::process::id()));
        Ok(Node {
            session,
            robot,
            service,
            stats,
            enforces_acl: cfg.acl.is_some(),
            started: Instant::now(),
            _token: token,
        })
    }

    /// The robot name.
    pub fn robot(&self) -> &Name {
        &self.robot
    }

    /// The service name.
    pub fn service(&self) -> &Name {
        &self.service
    }

    /// The service's counters.
    pub fn stats(&self) -> &Arc<Stats> {
        &self.stats
    }

    /// The Zenoh session, for what this crate does not wrap (queries, liveliness watches).
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    /// The origin this node's typed messages carry (its session's id).
    pub fn origin(&self) -> asor_proto::Origin {
        pubsub::origin_of(&self.session)
    }

    /// A header from this service with sequence number `seq`.
    pub fn header(&self, seq: u64) -> Header {
        Header {
            seq,
            ..Header::new(self.service.as_str())
        }
    }

    /// A publisher on a topic of this robot.
    pub async fn publisher<M: Message>(
        &self,
        topic: Topic<M>,
        delivery: Delivery,
    ) -> Result<Publisher<M>, RuntimeError> {
        self.publisher_at(topic.at(&self.robot), delivery).await
    }

    /// A publisher on a key built by [`asor_proto::keys`].
    pub async fn publisher_at<M: Message>(
        &self,
        key: Key<M>,
        delivery: Delivery,
    ) -> Result<Publisher<M>, RuntimeError> {
        Publisher::declare(&self.session, key, delivery, self.stats.clone()).await
    }

    /// A reliable subscriber that yields every message in order.
    pub async fn subscriber<M: Message>(
        &self,
        topic: Topic<M>,
    ) -> Result<Subscriber<M>, RuntimeError> {
        self.subscriber_at(topic.at(&self.robot)).await
    }

    /// A reliable subscriber on a key (possibly a wildcard) built by [`asor_proto::keys`].
    pub async fn subscriber_at<M: Message>(
        &self,
        key: Key<M>,
    ) -> Result<Subscriber<M>, RuntimeError> {
        Subscriber::declare(&self.session, key, self.stats.clone()).await
    }

    /// A publisher of raw bytes on a key built by [`asor_proto::keys`]
    /// (the simulated serial line, control signals).
    pub async fn raw_publisher(&self, key: String) -> Result<RawPublisher, RuntimeError> {
        RawPublisher::declare(&self.session, key, self.stats.clone()).await
    }

    /// A subscriber of raw bytes on a key built by [`asor_proto::keys`].
    pub async fn raw_subscriber(&self, key: String) -> Result<RawSubscriber, RuntimeError> {
        RawSubscriber::declare(&self.session, key, self.stats.clone()).await
    }

    /// A latest-only subscriber: a message not read before the next one
    /// arrives is dropped and counted as stale.
    pub async fn latest<M: Message>(&self, topic: Topic<M>) -> Result<Latest<M>, RuntimeError> {
        self.recent(topic, 1).await
    }

    /// A subscriber that keeps the newest `capacity` unread messages (at
    /// least 1) and hands them on oldest first: older unread ones are
    /// dropped and counted as stale. Like [`Node::latest`] it never holds
    /// up a publisher, and it rides out a reader's pause of a few messages.
    pub async fn recent<M: Message>(
        &self,
        topic: Topic<M>,
        capacity: usize,
    ) -> Result<Latest<M>, RuntimeError> {
        Latest::declare(
            &self.session,
            topic.at(&self.robot),
            capacity,
            self.stats.clone(),
        )
        .await
    }

    /// This service's health report now; `in_hz` and `out_hz` are the rates
    /// since `last` (counters and time of the previous report).
    pub fn health(&self, seq: u64, last: &mut (Counters, Instant)) -> Health {
        let now = Instant::now();
        let c = self.stats.counters();
        let dt = now.duration_since(last.1).as_secs_f32().max(1e-3);
        let h = Health {
            header: self.header(seq),
            service: self.service.to_string(),
            uptime_ns: now.duration_since(self.started).as_nanos() as u64,
            in_hz: (c.received - last.0.received) as f32 / dt,
            out_hz: (c.published - last.0.published) as f32 / dt,
            counters: c,
            extra: {
                let mut e = self.stats.extra();
                e.push((BUSY_MS.to_owned(), self.stats.busy_for().as_millis() as u64));
                e
            },
            labels: self.stats.labels(),
        };
        *last = (c, now);
        h
    }

    /// Publishes this service's [`Health`] every `period` until `shutdown`.
    pub async fn spawn_health(
        self: &Arc<Self>,
        period: Duration,
        mut shutdown: Shutdown,
    ) -> Result<tokio::task::JoinHandle<()>, RuntimeError> {
        let key = keys::health(&self.robot, &self.service);
        // Health reports are not counted as the service's output.
        let publisher =
            Publisher::declare(&self.session, key, Delivery::Latest, Arc::default()).await?;
        let node = Arc::clone(self);
        Ok(tokio::spawn(async move {
            let mut tick = tokio::time::interval(period);
            let mut last = (node.stats.counters(), Instant::now());
            let mut seq = 0;
            loop {
                tokio::select! {
                    _ = tick.tick() => {}
                    () = shutdown.wait() => break,
                }
                if node.enforces_acl {
                    node.stats.set_extra("acl_denied", tls::acl_denied());
                }
                let h = node.health(seq, &mut last);
                seq += 1;
                if let Err(e) = publisher.put(&h).await {
                    tracing::warn!(error = %e, "health report not sent");
                }
            }
        }))
    }

    /// Closes the session: the token and every declaration go at once.
    pub async fn close(self) -> Result<(), RuntimeError> {
        self.session.close().await.map_err(zerr)
    }

    /// Closes a shared node's session (the health task holds a clone until
    /// its shutdown fires; other clones still alive keep nothing open).
    pub async fn close_shared(self: Arc<Self>) -> Result<(), RuntimeError> {
        self.session.close().await.map_err(zerr)
    }
}

/// Sets up tracing once per process: `RUST_LOG` chooses the levels (default
/// `info`, with Zenoh at `warn`). Later calls do nothing.
pub fn init_tracing() {
    use tracing_subscriber::EnvFilter;
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        use tracing_subscriber::Layer;
        use tracing_subscriber::layer::SubscriberExt;
        use tracing_subscriber::util::SubscriberInitExt;
        let filter = EnvFilter::try_from_default_env()
            .unwrap_or_else(|_| EnvFilter::new("info,zenoh=warn,zenoh_transport=warn"));
        // Zenoh reports each access-control refusal at trace level only:
        // a second layer counts them ([`tls::acl_denied`]) whatever the
        // printed levels are.
        let denials = tracing_subscriber::filter::Targets::new()
            .with_target(tls::ACL_TARGET, tracing::Level::TRACE);
        // Another subscriber (a test harness) may be set already: keep it.
        tracing_subscriber::registry()
            .with(
                tracing_subscriber::fmt::layer()
                    .with_writer(std::io::stderr)
                    .with_filter(filter),
            )
            .with(tls::DenialCounter.with_filter(denials))
            .try_init()
            .ok();
    });
}
