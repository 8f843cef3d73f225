//! `asor-sim`: the simulator process of the pipeline. It plays the camera
//! (raw frames on `sim/frame`) and the SSC-32 board (the bytes on
//! `arm/ssc32`), runs one episode per task (`task/spec`) and judges it
//! (`sim/episode`).
//!
//! The pure core is [`SimCore`]; [`run`] is the thin shell over the bus.

mod core;
#[cfg(test)]
mod tests;

pub use crate::core::{Advance, Clock, CoreConfig, Next, SimCore, SimError, episode_text};

use anyhow::Context as _;
use asor_proto::keys;
use asor_runtime::{Delivery, Node, RuntimeConfig, Shutdown, Viz, VizArgs};
use asor_world::Clutter;
use std::sync::Arc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// The zenoh service name.
pub const SERVICE: &str = "sim";

/// Flags of `asor-sim`.
#[derive(Debug, Clone, clap::Parser)]
#[command(
    name = "asor-sim",
    about = "The simulated AL5D, its camera and its servo controller, on the bus"
)]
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
    pub bus: RuntimeConfig,
    #[command(flatten)]
    pub viz: VizArgs,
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

/// Wall time in ns since the Unix epoch.
pub fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// Runs the simulator until `shutdown`.
pub async fn run(args: Args, mut shutdown: Shutdown) -> anyhow::Result<()> {
    let cfg = args.core_config()?;
    let viz = Viz::open(&args.viz, SERVICE).context("opening the Rerun stream")?;
    let node = Arc::new(
        Node::open(&args.bus, SERVICE)
            .await
            .context("joining the bus")?,
    );
    let frames = node.publisher(keys::SIM_FRAME, Delivery::Latest).await?;
    let episodes = node
        .publisher(keys::SIM_EPISODE, Delivery::Reliable)
        .await?;
    let tasks = node.subscriber(keys::TASK_SPEC).await?;
    let arm = node.subscriber(keys::ARM_STATE).await?;
    let serial = node.raw_subscriber(keys::arm_serial(node.robot())).await?;
    let health = node
        .spawn_health(Duration::from_secs(1), shutdown.clone())
        .await?;
    tracing::info!(
        clutter = %cfg.clutter,
        seed = cfg.seed,
        clock = ?cfg.clock,
        "simulator ready, waiting for a task"
    );
    let mut core = SimCore::new(cfg);
    let stats = node.stats().clone();
    let mut next = Next::Idle;
    let mut done = 0u64;
    loop {
        let wait = async move {
            match next {
                Next::Now => {}
                Next::At(t) => {
                    let d = Duration::from_nanos(t.saturating_sub(now_ns()));
                    tokio::time::sleep(d).await;
                }
                Next::Idle => std::future::pending().await,
            }
        };
        // Serial bytes first: the bridge sends a command's bytes before the
        // arm state that answers the frame, and they must be applied in the
        // step that frame releases.
        tokio::select! {
            biased;
            () = shutdown.wait() => break,
            b = serial.recv() => {
                core.on_serial(&b?);
                stats.set_extra("serial_malformed", core.serial_malformed());
                continue;
            }
            m = tasks.recv() => {
                let m = m?;
                match core.start_episode(m.task, m.header.episode_id, now_ns()) {
                    Ok(aborted) => {
                        if let Some(e) = aborted {
                            publish_episode(&episodes, &viz, &e).await?;
                        }
                        if core.episode_id() == Some(m.header.episode_id) {
                            tracing::info!(episode = m.header.episode_id, task = %m.task, "episode started");
                            viz.text(&m.header, "task", &format!("**{}**\n\nepisode {}", m.task, m.header.episode_id));
                        }
                    }
                    Err(e) => tracing::error!(error = %e, "episode not started"),
                }
            }
            s = arm.recv() => {
                core.on_arm_state(&s?.header);
            }
            () = wait => {}
        }
        let a = core.advance(now_ns());
        next = a.next;
        if let Some(f) = a.frame {
            viz.rgb(&f.header, "sim/frame", f.width, f.height, &f.rgb);
            if let Err(e) = frames.put(&f).await {
                tracing::warn!(error = %e, "frame not published");
            }
        }
        if let Some(e) = a.episode {
            done += 1;
            stats.set_extra("episodes", done);
            stats.set_extra("late_frames_last", e.late_frames);
            publish_episode(&episodes, &viz, &e).await?;
        }
        if next == Next::Now {
            // Steps between frames run at once; let the other tasks in.
            tokio::task::yield_now().await;
        }
    }
    health.await.ok();
    viz.flush();
    drop((frames, episodes, tasks, arm, serial));
    if let Ok(node) = Arc::try_unwrap(node) {
        node.close().await?;
    }
    Ok(())
}

async fn publish_episode(
    publisher: &asor_runtime::Publisher<asor_proto::Episode>,
    viz: &Viz,
    e: &asor_proto::Episode,
) -> anyhow::Result<()> {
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
    if let Err(err) = publisher.put(e).await {
        tracing::warn!(error = %err, "episode not published");
    }
    Ok(())
}
