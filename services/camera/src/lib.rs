//! `asor-camera`: the camera stage. Frames from the simulator
//! (`sim/frame`), a recorded episode, or a V4L2 camera (cargo feature
//! `v4l2`), preprocessed once to the model's input side and published on
//! `camera/frame`.
//!
//! The pure core is [`Core`]; its [`Stage`] declaration is the rest, which
//! [`asor_runtime::serve`] runs.

mod core;
#[cfg(test)]
mod tests;
#[cfg(feature = "v4l2")]
mod v4l2;

pub use crate::core::{Core, yuyv_to_rgb};

use anyhow::Context as _;
use asor_proto::keys::{self, Service};
use asor_proto::{Frame, TaskSpec};
use asor_runtime::{
    Delivery, Dropped, Latest, Node, Now, Ports, Publisher, RuntimeError, ServeArgs, Shutdown,
    Stage, Viz,
};
use image::RgbImage;
use std::path::PathBuf;
use std::time::Duration;

/// The service's names.
pub const SERVICE: Service = keys::CAMERA;
/// What `--help` says the binary does.
pub const ABOUT: &str = "Camera frames, preprocessed to the model's input size";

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
#[derive(Debug, Clone, clap::Args)]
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
    pub serve: ServeArgs,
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

/// Where the frames of a camera come from, before its ports are declared.
enum Feed {
    Sim,
    Replay(Box<asor_data::Episode>, f64),
    #[cfg(feature = "v4l2")]
    V4l2(PathBuf, (u32, u32), f64),
}

/// The camera stage: the core and its source.
pub struct Camera {
    core: Core,
    feed: Option<Feed>,
}

/// One input of the camera.
pub enum Input {
    /// A raw frame of the simulator.
    Raw(Frame),
    /// An image of a real or replayed camera, and when it was captured
    /// (`None`: when the stage sees it).
    Captured(RgbImage, Option<u64>),
}

/// The frames of the camera's source.
enum Frames {
    Sim(Latest<Frame>),
    Replay {
        tick: tokio::time::Interval,
        episode: Box<asor_data::Episode>,
        next: usize,
    },
    #[cfg(feature = "v4l2")]
    V4l2(tokio::sync::mpsc::Receiver<(RgbImage, u64)>),
}

/// The camera's ports: its source in, frames out (latest only).
pub struct Bus {
    source: Frames,
    out: Publisher<Frame>,
}

impl Ports for Bus {
    type Input = Input;
    type Output = Frame;

    fn episode(i: &Input) -> Option<u64> {
        match i {
            Input::Raw(f) => Some(f.header.episode_id),
            Input::Captured(..) => None,
        }
    }

    fn header(i: &Input) -> Option<&asor_proto::Header> {
        match i {
            Input::Raw(f) => Some(&f.header),
            Input::Captured(..) => None,
        }
    }

    async fn recv(&mut self) -> Result<Input, RuntimeError> {
        match &mut self.source {
            Frames::Sim(raw) => Ok(Input::Raw(raw.recv().await)),
            Frames::Replay {
                tick,
                episode,
                next,
            } => loop {
                tick.tick().await;
                let i = *next;
                *next = (i + 1) % episode.len().max(1);
                match episode.frame(i) {
                    Ok(img) => return Ok(Input::Captured(img, None)),
                    // A damaged file is skipped, the replay goes on.
                    Err(e) => tracing::warn!(frame = i, error = %e, "replay frame not read"),
                }
            },
            #[cfg(feature = "v4l2")]
            Frames::V4l2(rx) => match rx.recv().await {
                Some((img, t)) => Ok(Input::Captured(img, Some(t))),
                None => {
                    tracing::error!("the capture thread ended");
                    Err(RuntimeError::Closed)
                }
            },
        }
    }

    async fn send(&mut self, f: &Frame) -> Result<(), RuntimeError> {
        self.out.put(f).await
    }
}

impl Stage for Camera {
    const SERVICE: Service = SERVICE;
    type Ports = Bus;

    async fn ports(&mut self, node: &Node) -> anyhow::Result<Bus> {
        let source = match self.feed.take().unwrap_or(Feed::Sim) {
            Feed::Sim => Frames::Sim(node.latest(keys::SIM_FRAME).await?),
            Feed::Replay(episode, fps) => {
                let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / fps));
                tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
                Frames::Replay {
                    tick,
                    episode,
                    next: 0,
                }
            }
            #[cfg(feature = "v4l2")]
            Feed::V4l2(device, res, fps) => Frames::V4l2(v4l2::start(&device, res, fps).await?),
        };
        Ok(Bus {
            source,
            out: node.publisher(keys::CAMERA_FRAME, Delivery::Latest).await?,
        })
    }

    fn on_task(&mut self, _: Now, episode: u64, _: TaskSpec) -> Result<Option<Frame>, Dropped> {
        self.core.start(episode);
        Ok(None)
    }

    fn on_input(&mut self, now: Now, i: Input) -> Result<Option<Frame>, Dropped> {
        match i {
            Input::Raw(f) => {
                self.core.from_sim(&f).map(Some).ok_or_else(|| {
                    Dropped::Mismatch("frame bytes do not fill width x height".into())
                })
            }
            Input::Captured(img, t) => {
                Ok(Some(self.core.from_capture(&img, t.unwrap_or(now.wall_ns))))
            }
        }
    }

    fn log(&self, viz: &Viz, f: &Frame) {
        viz.rgb(&f.header, "camera/frame", f.width, f.height, &f.rgb);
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
    let feed = match args.source {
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
            Feed::Replay(Box::new(ep), args.fps)
        }
        #[cfg(feature = "v4l2")]
        Source::V4l2 => Feed::V4l2(
            args.device.clone(),
            parse_resolution(&args.resolution)?,
            args.fps,
        ),
        #[cfg(not(feature = "v4l2"))]
        Source::V4l2 => anyhow::bail!(
            "--source v4l2: this asor-camera was built without the cargo feature `v4l2` \
             (rebuild with `--features asor-camera/v4l2`)"
        ),
        Source::Sim => Feed::Sim,
    };
    tracing::info!(source = ?args.source, size = args.size, "camera");
    let camera = Camera {
        core: Core::new(args.size),
        feed: Some(feed),
    };
    asor_runtime::serve(camera, &args.serve, shutdown).await
}
