//! One stage of the pipeline, and the one shell that runs every stage.
//!
//! A service is a [`Stage`]: its pure core (inputs and time as arguments,
//! no bus, no clock) plus a short declaration of what it subscribes to and
//! publishes, its [`Ports`]. [`serve`] does the rest, the same way for every
//! service: it opens the Rerun stream and the [`Node`], declares the ports,
//! follows `task/spec` with one [`TaskTracker`], keeps inputs of other
//! episodes from the core, counts every [`Dropped`] input, publishes
//! health, reads the one [`Clock`], and on shutdown stops the health task,
//! flushes [`Viz`] and closes the session.

use crate::{
    Clock, Delivery, Latest, Node, Publisher, RuntimeConfig, RuntimeError, Shutdown, Stats,
    Subscriber, TaskChange, TaskTracker, Viz, VizArgs,
};
use anyhow::Context as _;
use asor_proto::keys::{Service, TASK_SPEC, Topic};
use asor_proto::{Header, Message, TaskMsg, TaskSpec};
use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

pub use crate::clock::Now;

/// How often every service publishes its health.
pub const HEALTH_PERIOD: Duration = Duration::from_secs(1);

/// Why a stage did not process an input. Nothing is published for it and
/// the service goes on.
#[derive(Debug, thiserror::Error)]
pub enum Dropped {
    /// No task is known yet (the episode driver republishes it every second).
    #[error("no task yet")]
    NoTask,
    /// The input belongs to another episode than the current task's.
    #[error("input of episode {got}, the current episode is {current}")]
    OtherEpisode {
        /// The input's episode.
        got: u64,
        /// The stage's episode.
        current: u64,
    },
    /// The input decoded but does not fit this stage (sizes, shapes).
    #[error("input does not fit: {0}")]
    Mismatch(String),
    /// The model refused or failed on the input.
    #[error("model: {0}")]
    Model(String),
    /// A command refused as unsafe (the stage reports its own counters).
    #[error("unsafe: {0}")]
    Unsafe(String),
    /// Refused while the stage holds (the arm bridge with two motors): the
    /// stage counts it and logs the hold once, not every input.
    #[error("held: {0}")]
    Held(String),
    /// The input was made by another checkpoint's networks than this
    /// stage's (two checkpoints run side by side during `asor replace`):
    /// no frame goes through a mixed pair.
    #[error("input of model {got:016x}, this stage runs {mine:016x}")]
    OtherModel {
        /// The input's model id.
        got: u64,
        /// The stage's.
        mine: u64,
    },
    /// A frame this stage already took in this episode, or an older one (a
    /// second upstream instance during `asor replace`).
    #[error("frame {frame} again (the last taken is {last})")]
    Duplicate {
        /// The input's frame id.
        frame: u64,
        /// The newest frame id taken.
        last: u64,
    },
}

/// The health extra counting inputs of another checkpoint ([`Dropped::OtherModel`]).
pub const DROPPED_OTHER_MODEL: &str = "dropped_other_model";
/// The health extra counting repeated or older frames ([`Dropped::Duplicate`]).
pub const DROPPED_DUPLICATE: &str = "dropped_duplicate_frame";

impl Dropped {
    /// Counts the drop in `stats` (stale for episode mismatches, unsafe for
    /// refused commands, malformed otherwise) and logs it at a level that
    /// fits: a missing task or an old episode is routine, the rest is not.
    pub fn count(&self, stats: &Stats) {
        match self {
            Dropped::NoTask | Dropped::OtherEpisode { .. } => {
                Stats::add(&stats.dropped_stale, 1);
                tracing::debug!(reason = %self, "input dropped");
            }
            Dropped::Unsafe(_) => {
                Stats::add(&stats.dropped_unsafe, 1);
                tracing::warn!(reason = %self, "input dropped");
            }
            Dropped::Held(_) => tracing::debug!(reason = %self, "input dropped"),
            Dropped::OtherModel { .. } => {
                stats.add_extra(DROPPED_OTHER_MODEL, 1);
                tracing::debug!(reason = %self, "input dropped");
            }
            Dropped::Duplicate { .. } => {
                stats.add_extra(DROPPED_DUPLICATE, 1);
                tracing::debug!(reason = %self, "input dropped");
            }
            Dropped::Mismatch(_) | Dropped::Model(_) => {
                Stats::add(&stats.dropped_malformed, 1);
                tracing::warn!(reason = %self, "input dropped");
            }
        }
    }
}

/// When a stage wants [`Stage::advance`] called again (besides after every event).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Wake {
    /// At once, after the other tasks had a turn.
    Now,
    /// At this wall time (ns), or earlier on an event.
    At(u64),
    /// Only after the next event.
    #[default]
    Idle,
}

/// The bus side of a stage: its subscriptions and publishers, I/O only.
pub trait Ports: Send {
    /// One input of the stage (an enum when it has several sources).
    type Input: Send;
    /// What the stage publishes for one event.
    type Output: Send + Sync;

    /// The episode an input belongs to; inputs of another episode than the
    /// current task's (or before any task) never reach [`Stage::on_input`].
    /// `None`: the input belongs to no episode.
    fn episode(input: &Self::Input) -> Option<u64>;

    /// The header of a pipeline input, for the shell's two other checks:
    /// an input made by another checkpoint than the stage's
    /// ([`Stage::model`]) is dropped, and so is a frame (by id, within the
    /// episode) the stage already took or one older than it. `None`: no
    /// such checks (inputs that are no frame's, or that the stage checks
    /// itself).
    fn header(_input: &Self::Input) -> Option<&Header> {
        None
    }

    /// The next input. Cancel-safe: it races the task, the timer and shutdown.
    fn recv(&mut self) -> impl Future<Output = Result<Self::Input, RuntimeError>> + Send;

    /// Publishes one output.
    fn send(&mut self, out: &Self::Output)
    -> impl Future<Output = Result<(), RuntimeError>> + Send;
}

/// An input of stage `S`.
pub type In<S> = <<S as Stage>::Ports as Ports>::Input;
/// An output of stage `S`.
pub type Out<S> = <<S as Stage>::Ports as Ports>::Output;

/// One stage: a pure core and its declaration. Only [`Stage::ports`]
/// touches the bus; every other method is pure and takes the time in.
pub trait Stage: Send {
    /// Who the stage is on the bus.
    const SERVICE: Service;
    /// Whether the stage follows `task/spec` (every pipeline stage does; the
    /// arm bridge to know which episode's commands to run).
    const FOLLOWS_TASKS: bool = true;
    /// Whether a waiting task message goes before a waiting input (so the
    /// first frame of an episode finds its task). The simulator takes its
    /// serial bytes first: they belong to the step they were sent for.
    const TASKS_FIRST: bool = true;
    /// Its subscriptions and publishers.
    type Ports: Ports;

    /// The id of the checkpoint the stage runs ([`asor_proto::model_id`]),
    /// 0 for none. The stage stamps it in its outputs' headers, and the
    /// shell keeps inputs stamped with another one from it.
    fn model(&self) -> u64 {
        0
    }

    /// Declares the ports on `node` (and does what must happen before the
    /// first event, such as the arm bridge's init line).
    fn ports(&mut self, node: &Node) -> impl Future<Output = anyhow::Result<Self::Ports>> + Send;

    /// A new episode or task (republished tasks never reach the stage).
    fn on_task(
        &mut self,
        _now: Now,
        _episode: u64,
        _task: TaskSpec,
    ) -> Result<Option<Out<Self>>, Dropped> {
        Ok(None)
    }

    /// One input of the current episode (or of none).
    fn on_input(&mut self, now: Now, input: In<Self>) -> Result<Option<Out<Self>>, Dropped>;

    /// Time-driven work, after every event and when [`Wake`] says.
    fn advance(&mut self, _now: Now) -> (Option<Out<Self>>, Wake) {
        (None, Wake::Idle)
    }

    /// Logs a published output to Rerun.
    fn log(&self, _viz: &Viz, _out: &Out<Self>) {}

    /// Logs a new task to Rerun (`header` is the task message's).
    fn log_task(&self, _viz: &Viz, _header: &Header, _episode: u64, _task: TaskSpec) {}

    /// Sets the stage's own counters, after every event.
    fn report(&self, _stats: &Stats) {}

    /// Runs once after the loop, before the session closes.
    fn finish(&mut self) -> anyhow::Result<()> {
        Ok(())
    }
}

/// Where a [`Pipe`] reads.
enum Source<M> {
    Every(Subscriber<M>),
    Latest(Latest<M>),
}

/// The ports of most stages: one topic in, one out. Inputs belong to the
/// episode in their header.
pub struct Pipe<I, O> {
    input: Source<I>,
    out: Publisher<O>,
}

impl<I: Message, O: Message> Pipe<I, O> {
    /// Every message of `input` in, in order; `output` out.
    pub async fn every(
        node: &Node,
        input: Topic<I>,
        output: Topic<O>,
        delivery: Delivery,
    ) -> Result<Pipe<I, O>, RuntimeError> {
        Ok(Pipe {
            input: Source::Every(node.subscriber(input).await?),
            out: node.publisher(output, delivery).await?,
        })
    }

    /// The newest message of `input` in (older unread ones are stale);
    /// `output` out.
    pub async fn latest(
        node: &Node,
        input: Topic<I>,
        output: Topic<O>,
        delivery: Delivery,
    ) -> Result<Pipe<I, O>, RuntimeError> {
        Ok(Pipe {
            input: Source::Latest(node.latest(input).await?),
            out: node.publisher(output, delivery).await?,
        })
    }
}

impl<I, O> Ports for Pipe<I, O>
where
    I: Message + Send + 'static,
    O: Message + Send + Sync + 'static,
{
    type Input = I;
    type Output = O;

    fn episode(i: &I) -> Option<u64> {
        Some(i.header().episode_id)
    }

    fn header(i: &I) -> Option<&Header> {
        Some(i.header())
    }

    async fn recv(&mut self) -> Result<I, RuntimeError> {
        match &self.input {
            Source::Every(s) => s.recv().await,
            Source::Latest(l) => Ok(l.recv().await),
        }
    }

    async fn send(&mut self, o: &O) -> Result<(), RuntimeError> {
        self.out.put(o).await
    }
}

/// The `main` of every service: tracing, its flags `A` under its binary's
/// name and `about` line, a multi-thread runtime (Zenoh panics on a
/// current-thread one), then `run` until SIGINT or SIGTERM.
pub fn main<A, F>(
    service: Service,
    about: &'static str,
    run: impl FnOnce(A, Shutdown) -> F,
) -> anyhow::Result<()>
where
    A: clap::Args + clap::FromArgMatches,
    F: Future<Output = anyhow::Result<()>>,
{
    crate::init_tracing();
    // `about` last: the flags' doc comment would otherwise stand in for it.
    let cmd = A::augment_args(clap::Command::new(service.bin)).about(about);
    let args = A::from_arg_matches(&cmd.get_matches()).unwrap_or_else(|e| e.exit());
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?
        .block_on(async { run(args, crate::shutdown_on_signal()).await })
}

/// The flags every service takes: its Zenoh session and its Rerun stream.
#[derive(Debug, Clone, clap::Args)]
pub struct ServeArgs {
    /// Zenoh session.
    #[command(flatten)]
    pub bus: RuntimeConfig,
    /// Rerun logging.
    #[command(flatten)]
    pub viz: VizArgs,
}

/// One event of a stage's loop.
#[derive(Debug)]
pub enum Event<I> {
    /// A task message (republished or new).
    Task(TaskMsg),
    /// An input from the stage's ports.
    Input(I),
    /// The time the stage asked for came.
    Wake,
}

/// The task subscription of a stage that follows tasks; never resolves otherwise.
async fn next_task(tasks: &Option<crate::Subscriber<TaskMsg>>) -> Result<TaskMsg, RuntimeError> {
    match tasks {
        Some(t) => t.recv().await,
        None => std::future::pending().await,
    }
}

async fn wake_at(clock: Clock, wake: Wake) {
    match wake {
        Wake::Now => {}
        Wake::At(t) => {
            let d = Duration::from_nanos(t.saturating_sub(clock.now().wall_ns));
            tokio::time::sleep(d).await;
        }
        Wake::Idle => std::future::pending().await,
    }
}

/// What the stage makes of one event. The episode gate and the task
/// tracker live here, apart from the bus, so they are tested without one.
pub fn dispatch<S: Stage>(
    stage: &mut S,
    tracker: &mut TaskTracker,
    viz: &Viz,
    now: Now,
    event: Event<In<S>>,
) -> Result<Option<Out<S>>, Dropped> {
    match event {
        Event::Task(m) => match tracker.update(&m) {
            TaskChange::Same => Ok(None),
            TaskChange::Started(episode, task) => {
                tracing::info!(service = S::SERVICE.name, episode, %task, "new episode");
                let out = stage.on_task(now, episode, task)?;
                stage.log_task(viz, &m.header, episode, task);
                Ok(out)
            }
        },
        Event::Input(i) => {
            if let Some(e) = S::Ports::episode(&i) {
                tracker.admit(e)?;
            }
            if let Some(h) = S::Ports::header(&i) {
                let mine = stage.model();
                if h.model != 0 && mine != 0 && h.model != mine {
                    return Err(Dropped::OtherModel { got: h.model, mine });
                }
                tracker.admit_frame(h.frame_id)?;
            }
            stage.on_input(now, i)
        }
        Event::Wake => Ok(None),
    }
}

async fn emit<S: Stage>(stage: &S, ports: &mut S::Ports, viz: &Viz, out: Option<Out<S>>) {
    let Some(out) = out else { return };
    if let Err(e) = ports.send(&out).await {
        tracing::warn!(error = %e, "output not published");
    }
    stage.log(viz, &out);
}

/// Runs `stage` as its service until `shutdown`.
pub async fn serve<S: Stage>(stage: S, args: &ServeArgs, shutdown: Shutdown) -> anyhow::Result<()> {
    serve_labelled(stage, args, &[], shutdown).await
}

/// [`serve`], with labels (name, value) in every health report (what the
/// instance runs, e.g. its checkpoint).
pub async fn serve_labelled<S: Stage>(
    mut stage: S,
    args: &ServeArgs,
    labels: &[(String, String)],
    mut shutdown: Shutdown,
) -> anyhow::Result<()> {
    let name = S::SERVICE.name;
    let viz = Viz::open(&args.viz, name).context("opening the Rerun stream")?;
    let node = Arc::new(
        Node::open(&args.bus, name)
            .await
            .context("joining the bus")?,
    );
    for (k, v) in labels {
        node.stats().set_label(k, v);
    }
    let mut ports = stage.ports(&node).await?;
    let tasks = match S::FOLLOWS_TASKS {
        true => Some(node.subscriber(TASK_SPEC).await?),
        false => None,
    };
    let health = node.spawn_health(HEALTH_PERIOD, shutdown.clone()).await?;
    let stats = node.stats().clone();
    let clock = Clock::start();
    let mut tracker = TaskTracker::new();
    let mut wake = Wake::Idle;
    tracing::info!(service = name, "ready");
    let result: anyhow::Result<()> = loop {
        let event = tokio::select! {
            biased;
            () = shutdown.wait() => break Ok(()),
            t = next_task(&tasks), if S::TASKS_FIRST => match t {
                Ok(t) => Event::Task(t),
                Err(e) => break Err(e.into()),
            },
            i = ports.recv() => match i {
                Ok(i) => Event::Input(i),
                Err(e) => break Err(e.into()),
            },
            t = next_task(&tasks), if !S::TASKS_FIRST => match t {
                Ok(t) => Event::Task(t),
                Err(e) => break Err(e.into()),
            },
            () = wake_at(clock, wake) => Event::Wake,
        };
        // Busy until the event's outputs are out: a stage stuck in its core
        // or on a blocked publisher shows as busy in its health reports.
        stats.set_busy(true);
        // A core may compute for a while (the networks): off the async worker.
        let done = tokio::task::block_in_place(|| {
            dispatch(&mut stage, &mut tracker, &viz, clock.now(), event)
        });
        match done {
            Ok(out) => emit(&stage, &mut ports, &viz, out).await,
            Err(d) => d.count(&stats),
        }
        let (out, next) = stage.advance(clock.now());
        wake = next;
        emit(&stage, &mut ports, &viz, out).await;
        stage.report(&stats);
        stats.set_busy(false);
        if wake == Wake::Now {
            // Work due at once (the simulator's steps between frames):
            // let the other tasks in first.
            tokio::task::yield_now().await;
        }
    };
    let finished = stage.finish();
    health.abort();
    viz.flush();
    drop(ports);
    node.close_shared().await?;
    result.and(finished)
}
