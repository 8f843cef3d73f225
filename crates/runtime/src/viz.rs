//! The Rerun side of a service: one recording stream per process, all
//! processes of a run under one recording id, so the viewer shows one
//! timeline.
//!
//! Every stage logs under its own entity path (`camera/…`, `attention/…`,
//! …) on the `frame` timeline (the frame id that travels through every
//! stage), `capture_time` (the camera's timestamp) and `episode`. Each call
//! sets the time and logs in one synchronous step, so an async task that
//! moves between threads never logs at another frame's time.
//!
//! Logging never fails a service: an error is reported once and the stream
//! goes on (or stays silent).

use crate::RuntimeError;
use asor_proto::Header;
use rerun::RecordingStream;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

/// Application id of every recording the project writes.
pub const APP_ID: &str = "asor";

/// Where a service's log goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, clap::ValueEnum)]
pub enum VizTarget {
    /// An `.rrd` file per process in the run directory (the default: needs no viewer).
    #[default]
    Save,
    /// Start a viewer (`rerun` on the PATH) or join the one already running.
    Spawn,
    /// Stream to a running viewer at `--rerun-url`.
    Connect,
    /// No logging.
    Off,
}

/// Rerun flags every service takes.
#[derive(Debug, Clone, PartialEq, Eq, clap::Args)]
pub struct VizArgs {
    /// Where the log goes.
    #[arg(long, value_enum, default_value = "save")]
    pub rerun: VizTarget,
    /// The viewer's gRPC address for `--rerun connect`.
    #[arg(long, default_value = "rerun+http://127.0.0.1:9876/proxy")]
    pub rerun_url: String,
    /// The run directory: `--rerun save` writes `{run_dir}/{service}.rrd`.
    #[arg(long, default_value = "runs/latest")]
    pub run_dir: PathBuf,
    /// The recording id shared by every process of one run.
    #[arg(long, default_value = "asor")]
    pub recording_id: String,
    /// Log images only for every n-th frame (scalars and text always), so a
    /// long run does not exhaust the viewer's memory.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    pub image_every: u64,
}

impl Default for VizArgs {
    fn default() -> Self {
        VizArgs {
            rerun: VizTarget::Save,
            rerun_url: "rerun+http://127.0.0.1:9876/proxy".into(),
            run_dir: PathBuf::from("runs/latest"),
            recording_id: "asor".into(),
            image_every: 1,
        }
    }
}

impl VizArgs {
    /// The file `--rerun save` writes for `service`.
    pub fn rrd_path(&self, service: &str) -> PathBuf {
        self.run_dir.join(format!("{service}.rrd"))
    }
}

/// A service's recording stream (or none).
pub struct Viz {
    rec: Option<RecordingStream>,
    image_every: u64,
    warned: AtomicBool,
}

impl std::fmt::Debug for Viz {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Viz")
            .field("enabled", &self.rec.is_some())
            .field("image_every", &self.image_every)
            .finish()
    }
}

fn viz_err(what: &str, e: impl std::fmt::Display) -> RuntimeError {
    RuntimeError::Config {
        what: what.to_owned(),
        why: e.to_string(),
    }
}

impl Viz {
    /// Opens the stream of `service` as `args` say. The layout
    /// ([`blueprint`]) is sent as the default.
    pub fn open(args: &VizArgs, service: &str) -> Result<Viz, RuntimeError> {
        let builder = rerun::RecordingStreamBuilder::new(APP_ID)
            .recording_id(args.recording_id.clone())
            .with_default_blueprint(blueprint());
        let rec = match args.rerun {
            VizTarget::Off => None,
            VizTarget::Save => {
                let path = args.rrd_path(service);
                if let Some(dir) = path.parent() {
                    std::fs::create_dir_all(dir)
                        .map_err(|e| viz_err(&format!("creating {}", dir.display()), e))?;
                }
                Some(
                    builder
                        .save(&path)
                        .map_err(|e| viz_err(&format!("opening {}", path.display()), e))?,
                )
            }
            VizTarget::Spawn => Some(
                builder
                    .spawn()
                    .map_err(|e| viz_err("spawning the Rerun viewer", e))?,
            ),
            VizTarget::Connect => Some(
                builder
                    .connect_grpc_opts(args.rerun_url.clone())
                    .map_err(|e| viz_err(&format!("connecting to {}", args.rerun_url), e))?,
            ),
        };
        Ok(Viz {
            rec,
            image_every: args.image_every.max(1),
            warned: AtomicBool::new(false),
        })
    }

    /// A stream that logs nothing.
    pub fn off() -> Viz {
        Viz {
            rec: None,
            image_every: 1,
            warned: AtomicBool::new(false),
        }
    }

    /// The underlying stream, for what this type does not wrap.
    pub fn recording(&self) -> Option<&RecordingStream> {
        self.rec.as_ref()
    }

    /// Whether images of the frame of `h` are logged (see `--image-every`).
    pub fn image_due(&self, h: &Header) -> bool {
        self.rec.is_some() && h.frame_id.is_multiple_of(self.image_every)
    }

    fn with(
        &self,
        h: Option<&Header>,
        f: impl FnOnce(&RecordingStream) -> rerun::RecordingStreamResult<()>,
    ) {
        let Some(rec) = &self.rec else { return };
        if let Some(h) = h {
            rec.set_time_sequence("frame", h.frame_id as i64);
            rec.set_time_sequence("episode", h.episode_id as i64);
            rec.set_timestamp_nanos_since_epoch("capture_time", h.capture_ns as i64);
        }
        if let Err(e) = f(rec)
            && !self.warned.swap(true, Ordering::Relaxed)
        {
            tracing::warn!(error = %e, "Rerun logging failed (reported once)");
        }
    }

    /// An RGB image (`w·h·3` bytes), if its frame is due.
    pub fn rgb(&self, h: &Header, path: &str, width: u32, height: u32, rgb: &[u8]) {
        if !self.image_due(h) || rgb.len() != (width * height * 3) as usize {
            return;
        }
        self.with(Some(h), |rec| {
            rec.log(
                path,
                &rerun::Image::from_rgb24(rgb.to_vec(), [width, height]),
            )
        });
    }

    /// An RGBA image (`w·h·4` bytes) drawn over what is below it at the same
    /// space, if its frame is due.
    pub fn rgba(&self, h: &Header, path: &str, width: u32, height: u32, rgba: &[u8]) {
        if !self.image_due(h) || rgba.len() != (width * height * 4) as usize {
            return;
        }
        self.with(Some(h), |rec| {
            rec.log(
                path,
                &rerun::Image::from_rgba32(rgba.to_vec(), [width, height]).with_draw_order(10.0),
            )
        });
    }

    /// Scalars, each at `{path}/{name}`.
    pub fn scalars(&self, h: &Header, path: &str, values: &[(&str, f64)]) {
        self.with(Some(h), |rec| {
            for (name, v) in values {
                rec.log(format!("{path}/{name}"), &rerun::Scalars::single(*v))?;
            }
            Ok(())
        });
    }

    /// One scalar.
    pub fn scalar(&self, h: &Header, path: &str, v: f64) {
        self.with(Some(h), |rec| rec.log(path, &rerun::Scalars::single(v)));
    }

    /// Markdown text.
    pub fn text(&self, h: &Header, path: &str, text: &str) {
        self.with(Some(h), |rec| {
            rec.log(
                path,
                &rerun::TextDocument::new(text).with_media_type(rerun::MediaType::markdown()),
            )
        });
    }

    /// A line in the text log at `path`.
    pub fn log_line(&self, h: &Header, path: &str, text: &str) {
        self.with(Some(h), |rec| rec.log(path, &rerun::TextLog::new(text)));
    }

    /// Flushes what is buffered (call before the process ends).
    pub fn flush(&self) {
        if let Some(rec) = &self.rec
            && let Err(e) = rec.flush_blocking()
        {
            tracing::warn!(error = %e, "flushing the Rerun stream failed");
        }
    }
}

/// The shipped layout: the images of every stage side by side on top
/// (camera, augmented, attention over the frame, masked, reconstruction),
/// the commands, arm state, latency and latent statistics as time series
/// below, the task as text.
pub fn blueprint() -> rerun::blueprint::Blueprint {
    use rerun::blueprint::{
        Blueprint, Horizontal, Spatial2DView, TextDocumentView, TimeSeriesView, Vertical,
    };
    let images = Horizontal::new([
        Spatial2DView::new("camera").with_origin("camera").into(),
        Spatial2DView::new("augmented")
            .with_origin("augmentor")
            .into(),
        Spatial2DView::new("attention over frame")
            .with_origin("attention/overlay")
            .into(),
        Spatial2DView::new("masked")
            .with_origin("attention/masked")
            .into(),
        Spatial2DView::new("reconstruction")
            .with_origin("vision/reconstruction")
            .into(),
    ]);
    let series = Horizontal::new([
        TimeSeriesView::new("motor command")
            .with_origin("motor/command")
            .into(),
        TimeSeriesView::new("arm pulses")
            .with_origin("arm/pulses")
            .into(),
        TimeSeriesView::new("latency (ms)")
            .with_origin("arm/latency")
            .into(),
        TimeSeriesView::new("latent")
            .with_origin("vision/latent")
            .into(),
    ]);
    let side = Vertical::new([
        TextDocumentView::new("task").with_origin("task").into(),
        TextDocumentView::new("episode")
            .with_origin("sim/episode")
            .into(),
    ]);
    Blueprint::new(
        Horizontal::new([
            Vertical::new([images.into(), series.into()])
                .with_row_shares([3.0, 2.0])
                .into(),
            side.into(),
        ])
        .with_column_shares([5.0, 1.0]),
    )
}

/// Whether `path` looks like a recording this module writes.
pub fn is_rrd(path: &Path) -> bool {
    path.extension().is_some_and(|e| e == "rrd")
}
