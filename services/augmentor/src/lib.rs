//! `asor-augmentor`: the augmentor stage. Camera frames (`camera/frame`,
//! latest only) in; the same frames, or the frames with synthetic clutter
//! pasted by the training code's [`LiveClutter`], out on `augmentor/frame`.
//!
//! The pure core is [`AugmentorCore`]; [`run`] is the thin shell.

#[cfg(test)]
mod tests;

use anyhow::Context as _;
use asor_augment::LiveClutter;
use asor_data::CutoutLibrary;
use asor_proto::{Frame, Header, TaskMsg, TaskSpec, keys};
use asor_runtime::{Delivery, Node, RuntimeConfig, Shutdown, Viz, VizArgs};
use asor_world::Rng;
use image::RgbImage;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

/// The zenoh service name.
pub const SERVICE: &str = "augmentor";

/// What the augmentor does to a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, clap::ValueEnum)]
pub enum Mode {
    /// Nothing: the frame goes on as it came.
    #[default]
    Passthrough,
    /// Paste synthetic clutter from a cut-out library.
    Clutter,
}

/// How many cut-outs to paste: `N` or `N-M`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Count(pub usize, pub usize);

impl std::str::FromStr for Count {
    type Err = String;
    fn from_str(s: &str) -> Result<Count, String> {
        let err = || format!("bad count {s:?}: expected N or N-M with N <= M <= 16");
        let n = |t: &str| t.trim().parse::<usize>().map_err(|_| err());
        let (a, b) = match s.split_once('-') {
            Some((a, b)) => (n(a)?, n(b)?),
            None => (n(s)?, n(s)?),
        };
        if a > b || b > 16 {
            return Err(err());
        }
        Ok(Count(a, b))
    }
}

/// Flags of `asor-augmentor`.
#[derive(Debug, Clone, clap::Parser)]
#[command(
    name = "asor-augmentor",
    about = "Synthetic clutter pasted into the camera stream"
)]
pub struct Args {
    /// What to do to frames.
    #[arg(long, value_enum, default_value = "passthrough")]
    pub mode: Mode,
    /// The cut-out library (`asor sim record` writes it; `--mode clutter`).
    #[arg(long)]
    pub cutouts: Option<PathBuf>,
    /// Cut-outs per frame: `N` or `N-M`, a new draw each episode.
    #[arg(long, default_value = "2-3")]
    pub count: Count,
    /// Seed of the layouts (episode `e` always gets the same one).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub bus: RuntimeConfig,
    #[command(flatten)]
    pub viz: VizArgs,
}

struct Clutter {
    library: CutoutLibrary,
    count: Count,
    seed: u64,
    /// The layout of the current (episode, task), once a frame asked for it.
    live: Option<((u64, Option<TaskSpec>), LiveClutter)>,
}

/// The augmentor without its I/O.
pub struct AugmentorCore {
    clutter: Option<Clutter>,
    task: Option<(u64, TaskSpec)>,
    seq: u64,
}

impl std::fmt::Debug for AugmentorCore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AugmentorCore")
            .field("clutter", &self.clutter.is_some())
            .field("task", &self.task)
            .finish_non_exhaustive()
    }
}

impl AugmentorCore {
    /// Frames pass through unchanged (new header only).
    pub fn passthrough() -> AugmentorCore {
        AugmentorCore {
            clutter: None,
            task: None,
            seq: 0,
        }
    }

    /// Frames get `count` cut-outs of `library`; the layout is drawn per
    /// (episode, task) from `seed` and the episode id, never the target.
    pub fn clutter(library: CutoutLibrary, count: Count, seed: u64) -> AugmentorCore {
        AugmentorCore {
            clutter: Some(Clutter {
                library,
                count,
                seed,
                live: None,
            }),
            task: None,
            seq: 0,
        }
    }

    /// The latest task (its target is kept free of clutter).
    pub fn on_task(&mut self, m: &TaskMsg) {
        self.task = Some((m.header.episode_id, m.task));
    }

    /// The augmented frame, with a derived header. `None` if the frame's
    /// bytes do not make an image (the codec already checks this).
    pub fn augment(&mut self, f: &Frame) -> Option<Frame> {
        let mut img = RgbImage::from_raw(f.width, f.height, f.rgb.clone())?;
        if let Some(c) = &mut self.clutter {
            let episode = f.header.episode_id;
            let task = self.task.and_then(|(id, t)| (id == episode).then_some(t));
            let key = (episode, task);
            let stale = c.live.as_ref().is_none_or(|(k, _)| *k != key);
            if stale {
                let seed = Rng::derive(c.seed, episode).next_u64();
                let mut live = LiveClutter::new(c.library.clone(), (c.count.0, c.count.1), seed);
                live.new_layout(task);
                c.live = Some((key, live));
            }
            if let Some((_, live)) = &c.live {
                live.apply(&mut img);
            }
        }
        let header = Header::derived(&f.header, SERVICE, self.seq);
        self.seq += 1;
        Some(Frame {
            header,
            width: f.width,
            height: f.height,
            rgb: img.into_raw(),
        })
    }
}

/// Runs the augmentor until `shutdown`.
pub async fn run(args: Args, mut shutdown: Shutdown) -> anyhow::Result<()> {
    let mut core = match args.mode {
        Mode::Passthrough => AugmentorCore::passthrough(),
        Mode::Clutter => {
            let dir = args
                .cutouts
                .as_ref()
                .context("--mode clutter needs --cutouts DIR")?;
            let lib = CutoutLibrary::open(dir)
                .with_context(|| format!("opening the cut-out library {}", dir.display()))?;
            anyhow::ensure!(
                !lib.is_empty(),
                "the cut-out library {} is empty",
                dir.display()
            );
            AugmentorCore::clutter(lib, args.count, args.seed)
        }
    };
    let viz = Viz::open(&args.viz, SERVICE).context("opening the Rerun stream")?;
    let node = Arc::new(
        Node::open(&args.bus, SERVICE)
            .await
            .context("joining the bus")?,
    );
    let out = node
        .publisher(keys::AUGMENTOR_FRAME, Delivery::Latest)
        .await?;
    let frames = node.latest(keys::CAMERA_FRAME).await?;
    let tasks = node.subscriber(keys::TASK_SPEC).await?;
    let health = node
        .spawn_health(Duration::from_secs(1), shutdown.clone())
        .await?;
    tracing::info!(mode = ?args.mode, "augmentor ready");
    loop {
        tokio::select! {
            () = shutdown.wait() => break,
            m = tasks.recv() => core.on_task(&m?),
            f = frames.recv() => {
                let Some(a) = core.augment(&f) else { continue };
                viz.rgb(&a.header, "augmentor/frame", a.width, a.height, &a.rgb);
                if let Err(e) = out.put(&a).await {
                    tracing::warn!(error = %e, "frame not published");
                }
            }
        }
    }
    health.await.ok();
    viz.flush();
    drop((out, frames, tasks));
    if let Ok(node) = Arc::try_unwrap(node) {
        node.close().await?;
    }
    Ok(())
}
