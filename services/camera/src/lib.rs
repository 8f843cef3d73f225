//! `asor-camera`: the camera stage. Frames from the simulator
//! (`sim/frame`), a recorded episode, or a V4L2 camera (cargo feature
//! `v4l2`), preprocessed once to the model's input side and published on
//! `camera/frame`.
//!
//! The pure core is [`CameraCore`]; [`run`] is the thin shell over the bus.

mod core;
#[cfg(test)]
mod tests;
#[cfg(feature = "v4l2")]
mod v4l2;

pub use crate::core::{CameraCore, yuyv_to_rgb};

use anyhow::Context as _;
use asor_proto::{Frame, keys};
use asor_runtime::{Delivery, Node, Publisher, RuntimeConfig, Shutdown, Subscriber, Viz, VizArgs};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// The zenoh service name.
pub const SERVICE: &str = "camera";

/// Where frames come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, clap::ValueEnum)]
pub enum Source {
    /// The simulator's raw frames (`sim/frame`, latest only).
    #[default]
    Sim,
    /// A recorded episode of an `asor-data` dataset, at `--fps`, looped.
    Replay,
    /// A Video4Linux2 camera (built with the cargo feature `v4l2`).
    V4l2,
}

/// Flags of `asor-camera`.
#[derive(Debug, Clone, clap::Parser)]
#[command(
    name = "asor-camera",
    about = "Camera frames, preprocessed to the model's input size"
)]
pub struct Args {
    /// Where frames come from.
    #[arg(long, value_enum, default_value = "sim")]
    pub source: Source,
    /// Side of the output frames (the model's input side).
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u32).range(8..=1024))]
    pub size: u32,
    /// Frames per second (replay and v4l2).
    #[arg(long, default_value_t = 2.0)]
    pub fps: f64,
    /// Dataset directory (replay).
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    /// Episode index in the dataset (replay).
    #[arg(long, default_value_t = 0)]
    pub episode: usize,
    /// Video device (v4l2).
    #[arg(long, default_value = "/dev/video0")]
    pub device: PathBuf,
    /// Capture resolution WIDTHxHEIGHT (v4l2).
    #[arg(long, default_value = "640x480")]
    pub resolution: String,
    #[command(flatten)]
    pub bus: RuntimeConfig,
    #[command(flatten)]
    pub viz: VizArgs,
}

/// Wall time in ns since the Unix epoch.
pub fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// `WIDTHxHEIGHT`.
pub fn parse_resolution(s: &str) -> anyhow::Result<(u32, u32)> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .with_context(|| format!("resolution {s:?}: expected WIDTHxHEIGHT"))?;
    let w: u32 = w
        .trim()
        .parse()
        .with_context(|| format!("resolution {s:?}"))?;
    let h: u32 = h
        .trim()
        .parse()
        .with_context(|| format!("resolution {s:?}"))?;
    anyhow::ensure!(w > 0 && h > 0, "resolution {s:?}: a side is zero");
    Ok((w, h))
}

struct Shell {
    viz: Viz,
    out: Publisher<Frame>,
    core: CameraCore,
}

impl Shell {
    async fn publish(&self, f: &Frame) {
        self.viz
            .rgb(&f.header, "camera/frame", f.width, f.height, &f.rgb);
        if let Err(e) = self.out.put(f).await {
            tracing::warn!(error = %e, "frame not published");
        }
    }

    fn on_task(&mut self, m: asor_proto::TaskMsg) {
        if self.core.on_task(&m) {
            tracing::info!(episode = m.header.episode_id, task = %m.task, "task");
        }
    }
}

/// Runs the camera until `shutdown`.
pub async fn run(args: Args, shutdown: Shutdown) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.fps.is_finite() && args.fps > 0.0 && args.fps <= 1000.0,
        "--fps must be in (0, 1000], got {}",
        args.fps
    );
    // Sources are checked before joining the bus: a bad flag fails at once.
    let replay = match args.source {
        Source::Replay => {
            let dir = args
                .dataset
                .as_ref()
                .context("--source replay needs --dataset DIR")?;
            let ds = asor_data::Dataset::open(dir)
                .with_context(|| format!("opening the dataset {}", dir.display()))?;
            let n = ds.len();
            let ep = ds.episode(args.episode).cloned().with_context(|| {
                format!(
                    "--episode {}: the dataset {} has {n} episodes",
                    args.episode,
                    dir.display()
                )
            })?;
            Some(ep)
        }
        _ => None,
    };
    #[cfg(not(feature = "v4l2"))]
    if args.source == Source::V4l2 {
        anyhow::bail!(
            "--source v4l2: this asor-camera was built without the cargo feature `v4l2` \
             (rebuild with `--features asor-camera/v4l2`)"
        );
    }
    let viz = Viz::open(&args.viz, SERVICE).context("opening the Rerun stream")?;
    let node = Arc::new(
        Node::open(&args.bus, SERVICE)
            .await
            .context("joining the bus")?,
    );
    let out = node.publisher(keys::CAMERA_FRAME, Delivery::Latest).await?;
    let tasks = node.subscriber(keys::TASK_SPEC).await?;
    let health = node
        .spawn_health(Duration::from_secs(1), shutdown.clone())
        .await?;
    let mut shell = Shell {
        viz,
        out,
        core: CameraCore::new(args.size),
    };
    tracing::info!(source = ?args.source, size = args.size, "camera ready");
    let result = match (args.source, replay) {
        (Source::Replay, Some(ep)) => {
            serve_replay(&mut shell, &tasks, &ep, args.fps, shutdown).await
        }
        #[cfg(feature = "v4l2")]
        (Source::V4l2, _) => {
            let res = parse_resolution(&args.resolution)?;
            v4l2::serve(&mut shell, &tasks, &args.device, res, args.fps, shutdown).await
        }
        _ => serve_sim(&node, &mut shell, &tasks, shutdown).await,
    };
    health.await.ok();
    shell.viz.flush();
    drop((shell, tasks));
    if let Ok(node) = Arc::try_unwrap(node) {
        node.close().await?;
    }
    result
}

type Tasks = Subscriber<asor_proto::TaskMsg>;

async fn serve_sim(
    node: &Node,
    shell: &mut Shell,
    tasks: &Tasks,
    mut shutdown: Shutdown,
) -> anyhow::Result<()> {
    let raw = node.latest(keys::SIM_FRAME).await?;
    loop {
        tokio::select! {
            () = shutdown.wait() => return Ok(()),
            m = tasks.recv() => shell.on_task(m?),
            f = raw.recv() => {
                if let Some(out) = shell.core.from_sim(&f) {
                    shell.publish(&out).await;
                }
            }
        }
    }
}

async fn serve_replay(
    shell: &mut Shell,
    tasks: &Tasks,
    ep: &asor_data::Episode,
    fps: f64,
    mut shutdown: Shutdown,
) -> anyhow::Result<()> {
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / fps));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut i = 0usize;
    loop {
        tokio::select! {
            () = shutdown.wait() => return Ok(()),
            m = tasks.recv() => shell.on_task(m?),
            _ = tick.tick() => {
                match ep.frame(i) {
                    Ok(img) => {
                        let f = shell.core.from_capture(&img, now_ns());
                        shell.publish(&f).await;
                    }
                    // A damaged file is skipped, the replay goes on.
                    Err(e) => tracing::warn!(frame = i, error = %e, "replay frame not read"),
                }
                i = (i + 1) % ep.len().max(1);
            }
        }
    }
}
