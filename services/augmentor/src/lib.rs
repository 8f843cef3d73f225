//! `asor-augmentor`: the augmentor stage. Camera frames (`camera/frame`,
//! latest only) in; the same frames, or the frames with synthetic clutter
//! pasted by the training code's [`LiveClutter`], out on `augmentor/frame`.
//!
//! The pure core is [`Core`]; its [`Stage`] declaration is the rest, which
//! [`asor_runtime::serve`] runs.

#[cfg(test)]
mod tests;

use anyhow::Context as _;
use asor_augment::LiveClutter;
use asor_data::CutoutLibrary;
use asor_proto::keys::{self, Service};
use asor_proto::{Frame, Header, TaskSpec};
use asor_runtime::{Delivery, Dropped, Node, Now, Pipe, ServeArgs, Shutdown, Stage, Viz};
use asor_world::Rng;
use image::RgbImage;
use std::path::PathBuf;

/// The service's names.
pub const SERVICE: Service = keys::AUGMENTOR;
/// What `--help` says the binary does.
pub const ABOUT: &str = "Synthetic clutter pasted into the camera stream";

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
#[derive(Debug, Clone, clap::Args)]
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
    pub serve: ServeArgs,
}

struct Clutter {
    library: CutoutLibrary,
    count: Count,
    seed: u64,
    /// The layout of the current (episode, task), once a frame asked for it.
    live: Option<((u64, Option<TaskSpec>), LiveClutter)>,
}

/// The augmentor without its I/O.
pub struct Core {
    clutter: Option<Clutter>,
    task: Option<(u64, TaskSpec)>,
    seq: u64,
}

impl Core {
    /// Frames pass through unchanged (new header only).
    pub fn passthrough() -> Core {
        Core {
            clutter: None,
            task: None,
            seq: 0,
        }
    }

    /// Frames get `count` cut-outs of `library`; the layout is drawn per
    /// (episode, task) from `seed` and the episode id, never the target.
    pub fn clutter(library: CutoutLibrary, count: Count, seed: u64) -> Core {
        Core {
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

    /// The current episode's task (its target is kept free of clutter).
    pub fn start(&mut self, episode: u64, task: TaskSpec) {
        self.task = Some((episode, task));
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
        let header = Header::derived(&f.header, SERVICE.name, self.seq);
        self.seq += 1;
        Some(Frame {
            header,
            width: f.width,
            height: f.height,
            rgb: img.into_raw(),
        })
    }
}

impl Stage for Core {
    const SERVICE: Service = SERVICE;
    type Ports = Pipe<Frame, Frame>;

    async fn ports(&mut self, node: &Node) -> anyhow::Result<Self::Ports> {
        let out = keys::AUGMENTOR_FRAME;
        Ok(Pipe::latest(node, keys::CAMERA_FRAME, out, Delivery::Latest).await?)
    }

    fn on_task(&mut self, _: Now, episode: u64, task: TaskSpec) -> Result<Option<Frame>, Dropped> {
        self.start(episode, task);
        Ok(None)
    }

    fn on_input(&mut self, _: Now, f: Frame) -> Result<Option<Frame>, Dropped> {
        self.augment(&f)
            .map(Some)
            .ok_or_else(|| Dropped::Mismatch("frame bytes do not fill width x height".into()))
    }

    fn log(&self, viz: &Viz, a: &Frame) {
        viz.rgb(&a.header, "augmentor/frame", a.width, a.height, &a.rgb);
    }
}

/// Runs the augmentor until `shutdown`.
pub async fn run(args: Args, shutdown: Shutdown) -> anyhow::Result<()> {
    let core = match args.mode {
        Mode::Passthrough => Core::passthrough(),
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
            Core::clutter(lib, args.count, args.seed)
        }
    };
    tracing::info!(mode = ?args.mode, "augmentor");
    asor_runtime::serve(core, &args.serve, shutdown).await
}
