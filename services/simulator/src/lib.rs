//! `asor-sim`: the simulator process of the pipeline. It plays the camera
//! (raw frames on `sim/frame`) and the SSC-32 board (the bytes on
//! `arm/ssc32`), runs one episode per task (`task/spec`) and judges it
//! (`sim/episode`).
//!
//! The pure core is [`Core`]; its [`Stage`] declaration is the rest, which
//! [`asor_runtime::serve`] runs.

mod core;
#[cfg(test)]
mod tests;

pub use crate::core::{Advance, Clock, Core, CoreConfig, SimError, episode_text};

use asor_proto::keys::{self, Service};
use asor_proto::{ArmState, Episode, Frame, Header, TaskSpec};
use asor_runtime::{
    Delivery, Dropped, Node, Now, Ports, Publisher, RawSubscriber, RuntimeError, ServeArgs,
    Shutdown, Stage, Stats, Subscriber, Viz, Wake,
};
use asor_world::Clutter;

/// The service's names.
pub const SERVICE: Service = keys::SIM;
/// What `--help` says the binary does.
pub const ABOUT: &str = "The simulated AL5D, its camera and its servo controller, on the bus";

/// Flags of `asor-sim`.
#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// Distractors per scene: `none`, `N` or `N-M` (as `asor eval --clutter`).
    #[arg(long, default_value = "2-3")]
    pub clutter: Clutter,
    /// Master seed: episode `i` of a task is trial `i` of `asor eval --seed`.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Side of the rendered frame in pixels.
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u32).range(8..=1024))]
    pub camera_size: u32,
    /// A frame every this many control steps of 0.1 s.
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..))]
    pub frame_every: u32,
    /// Episode time limit in seconds.
    #[arg(long, default_value_t = 60.0)]
    pub max_seconds: f32,
    /// Timing of control steps.
    #[arg(long, value_enum, default_value = "lockstep")]
    pub clock: Clock,
    /// Lockstep: longest wait for the arm's answer to a frame.
    #[arg(long, default_value_t = 3000)]
    pub lockstep_timeout_ms: u64,
    #[command(flatten)]
    pub serve: ServeArgs,
}

impl Args {
    /// The core's settings, validated.
    pub fn core_config(&self) -> anyhow::Result<CoreConfig> {
        anyhow::ensure!(
            self.max_seconds.is_finite() && self.max_seconds >= 0.1,
            "--max-seconds must be at least one control step (0.1 s), got {}",
            self.max_seconds
        );
        Ok(CoreConfig {
            clutter: self.clutter,
            seed: self.seed,
            camera_size: self.camera_size,
            frame_every: self.frame_every,
            max_seconds: self.max_seconds,
            clock: self.clock,
            lockstep_timeout_ns: self.lockstep_timeout_ms.saturating_mul(1_000_000),
        })
    }
}

/// The simulator stage: the core and the count of finished episodes.
pub struct Simulator {
    core: Core,
    episodes: u64,
    late_frames_last: u64,
}

/// One input of the simulator.
pub enum Input {
    /// Bytes of the serial line.
    Serial(Vec<u8>),
    /// An arm state's header (its frame id answers a frame in lockstep).
    Arm(Header),
}

/// What the simulator publishes.
pub enum Output {
    /// A rendered frame.
    Frame(Frame),
    /// An episode that ended (or was aborted by a new task).
    Episode(Episode),
}

/// The simulator's ports: the serial line and the arm state in, frames and
/// episodes out.
pub struct Bus {
    serial: RawSubscriber,
    arm: Subscriber<ArmState>,
    frames: Publisher<Frame>,
    episodes: Publisher<Episode>,
}

impl Ports for Bus {
    type Input = Input;
    type Output = Output;

    fn episode(_: &Input) -> Option<u64> {
        // The simulator makes the episodes: every input is its business.
        None
    }

    // Serial bytes first: the bridge sends a command's bytes before the arm
    // state that answers the frame, and they must be applied in the step
    // that frame releases.
    async fn recv(&mut self) -> Result<Input, RuntimeError> {
        tokio::select! {
            biased;
            b = self.serial.recv() => b.map(Input::Serial),
            s = self.arm.recv() => s.map(|s| Input::Arm(s.header)),
        }
    }

    async fn send(&mut self, o: &Output) -> Result<(), RuntimeError> {
        match o {
            Output::Frame(f) => self.frames.put(f).await,
            Output::Episode(e) => self.episodes.put(e).await,
        }
    }
}

impl Stage for Simulator {
    const SERVICE: Service = SERVICE;
    // The serial bytes of a step go before a new task resets the line.
    const TASKS_FIRST: bool = false;
    type Ports = Bus;

    async fn ports(&mut self, node: &Node) -> anyhow::Result<Bus> {
        Ok(Bus {
            serial: node.raw_subscriber(keys::arm_serial(node.robot())).await?,
            arm: node.subscriber(keys::ARM_STATE).await?,
            frames: node.publisher(keys::SIM_FRAME, Delivery::Latest).await?,
            episodes: node
                .publisher(keys::SIM_EPISODE, Delivery::Reliable)
                .await?,
        })
    }

    fn on_task(
        &mut self,
        now: Now,
        episode: u64,
        task: TaskSpec,
    ) -> Result<Option<Output>, Dropped> {
        match self.core.start_episode(task, episode, now.wall_ns) {
            Ok(aborted) => Ok(aborted.map(Output::Episode)),
            Err(e) => {
                tracing::error!(error = %e, "episode not started");
                Ok(None)
            }
        }
    }

    fn on_input(&mut self, _: Now, i: Input) -> Result<Option<Output>, Dropped> {
        match i {
            Input::Serial(b) => {
                self.core.on_serial(&b);
            }
            Input::Arm(h) => {
                self.core.on_arm_state(&h);
            }
        }
        Ok(None)
    }

    fn advance(&mut self, now: Now) -> (Option<Output>, Wake) {
        let a = self.core.advance(now.wall_ns);
        if let Some(e) = &a.episode {
            self.episodes += 1;
            self.late_frames_last = e.late_frames;
        }
        let out = match (a.frame, a.episode) {
            (Some(f), _) => Some(Output::Frame(f)),
            (None, e) => e.map(Output::Episode),
        };
        (out, a.next)
    }

    fn log(&self, viz: &Viz, o: &Output) {
        match o {
            Output::Frame(f) => viz.rgb(&f.header, "sim/frame", f.width, f.height, &f.rgb),
            Output::Episode(e) => {
                tracing::info!(
                    episode = e.header.episode_id,
                    task = %e.task,
                    outcome = e.outcome.name(),
                    seconds = e.seconds,
                    frames = e.frames,
                    late = e.late_frames,
                    "episode ended"
                );
                viz.text(&e.header, "sim/episode", &episode_text(e));
            }
        }
    }

    fn log_task(&self, viz: &Viz, h: &Header, episode: u64, task: TaskSpec) {
        if self.core.episode_id() == Some(episode) {
            viz.text(h, "task", &format!("**{task}**\n\nepisode {episode}"));
        }
    }

    fn report(&self, stats: &Stats) {
        stats.set_extra("serial_malformed", self.core.serial_malformed());
        if self.episodes > 0 {
            stats.set_extra("episodes", self.episodes);
            stats.set_extra("late_frames_last", self.late_frames_last);
        }
    }
}

/// Runs the simulator until `shutdown`.
pub async fn run(args: Args, shutdown: Shutdown) -> anyhow::Result<()> {
    let cfg = args.core_config()?;
    tracing::info!(
        clutter = %cfg.clutter,
        seed = cfg.seed,
        clock = ?cfg.clock,
        "simulator, waiting for a task"
    );
    let sim = Simulator {
        core: Core::new(cfg),
        episodes: 0,
        late_frames_last: 0,
    };
    asor_runtime::serve(sim, &args.serve, shutdown).await
}
