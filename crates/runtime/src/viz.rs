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
    /// Serve the Rerun web viewer (shipped inside the `rerun` crate) and its
    /// gRPC feed from this process, at `--rerun-bind` / `--rerun-web-port` /
    /// `--rerun-grpc-port`; open the printed URL in a browser.
    Web,
    /// No logging.
    Off,
}

/// Where `--rerun web` serves the viewer and the log feed.
#[derive(Debug, Clone, PartialEq, Eq, clap::Args)]
pub struct WebArgs {
    /// Address the web viewer and its gRPC feed bind to under `--rerun web`:
    /// loopback by default, `0.0.0.0` to watch from another machine.
    #[arg(long, default_value = "127.0.0.1")]
    pub rerun_bind: String,
    /// HTTP port of the web viewer under `--rerun web`.
    #[arg(long, default_value_t = 9090)]
    pub rerun_web_port: u16,
    /// gRPC port the web viewer reads the log from under `--rerun web`.
    #[arg(long, default_value_t = 9876)]
    pub rerun_grpc_port: u16,
}

impl Default for WebArgs {
    fn default() -> Self {
        WebArgs {
            rerun_bind: "127.0.0.1".into(),
            rerun_web_port: 9090,
            rerun_grpc_port: 9876,
        }
    }
}

impl WebArgs {
    /// The host a browser or a service dials: the bind address, or loopback
    /// for an unspecified one (`0.0.0.0`, `::`).
    fn dial_host(&self) -> String {
        match self.rerun_bind.parse::<std::net::IpAddr>() {
            Ok(ip) if ip.is_unspecified() => "127.0.0.1".into(),
            Ok(std::net::IpAddr::V6(ip)) => format!("[{ip}]"),
            _ => self.rerun_bind.clone(),
        }
    }

    /// The gRPC address other processes stream to (`--rerun connect --rerun-url …`).
    pub fn grpc_url(&self) -> String {
        self.feed_url(&self.dial_host())
    }

    /// The gRPC feed's address on `host`.
    fn feed_url(&self, host: &str) -> String {
        format!("rerun+http://{host}:{}/proxy", self.rerun_grpc_port)
    }

    /// The host a browser on another machine reaches: the bind address, or
    /// this machine's name when bound to every interface.
    fn public_host(&self) -> String {
        match self.rerun_bind.parse::<std::net::IpAddr>() {
            Ok(ip) if ip.is_unspecified() => std::fs::read_to_string("/proc/sys/kernel/hostname")
                .ok()
                .map(|h| h.trim().to_owned())
                .filter(|h| !h.is_empty())
                .unwrap_or_else(|| "localhost".into()),
            _ => self.dial_host(),
        }
    }

    /// The page to open: the web viewer, told where the log feed is (both
    /// at the address a browser reaches, [`WebArgs::public_host`]).
    pub fn viewer_url(&self) -> String {
        let host = self.public_host();
        format!(
            "http://{host}:{}/?url={}",
            self.rerun_web_port,
            percent_encode(&self.feed_url(&host))
        )
    }

    /// The server's settings: history bounded to a quarter of the memory
    /// (the oldest data goes first), and, when bound beyond loopback, pages
    /// of this viewer on any host allowed to read the feed.
    fn server_options(&self) -> rerun::ServerOptions {
        let mut o = rerun::ServerOptions {
            memory_limit: rerun::MemoryLimit::from_fraction_of_total(0.25),
            ..Default::default()
        };
        let loopback = self
            .rerun_bind
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback());
        if !loopback {
            o.cors_allowed_origins
                .push(format!("http://*:{}", self.rerun_web_port));
        }
        o
    }
}

/// Percent-encodes what is not unreserved in a URL query value (RFC 3986).
fn percent_encode(s: &str) -> String {
    let mut out = String::with_capacity(s.len() * 3);
    for b in s.bytes() {
        if b.is_ascii_alphanumeric() || matches!(b, b'-' | b'_' | b'.' | b'~') {
            out.push(b as char);
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}

/// The web viewer and its gRPC feed, served while this value lives; other
/// processes stream to [`WebArgs::grpc_url`].
pub struct WebViewer {
    rec: RecordingStream,
    /// The page to open.
    pub url: String,
}

impl std::fmt::Debug for WebViewer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WebViewer").field("url", &self.url).finish()
    }
}

impl WebViewer {
    /// Starts serving; fails when a port is taken.
    pub fn serve(web: &WebArgs, recording_id: &str, name: &str) -> Result<WebViewer, RuntimeError> {
        // Active, not only the default: the feed's first message, so a page
        // opened at any time shows the shipped layout, not a heuristic one.
        let rec = builder(recording_id, name)
            .with_blueprint(blueprint())
            .buffered()
            .map_err(|e| viz_err("opening the web viewer's stream", e))?;
        let sink = rerun::web_viewer::new_sink(
            false,
            &web.rerun_bind,
            web.rerun_web_port.into(),
            None,
            web.rerun_grpc_port,
            web.server_options(),
        )
        .map_err(|e| {
            viz_err(
                &format!(
                    "serving the web viewer on {}:{} (gRPC {})",
                    web.rerun_bind, web.rerun_web_port, web.rerun_grpc_port
                ),
                e,
            )
        })?;
        rec.set_sink(sink);
        Ok(WebViewer {
            rec,
            url: web.viewer_url(),
        })
    }

    /// The stream the server itself logs on.
    pub fn recording(&self) -> &RecordingStream {
        &self.rec
    }
}

/// The builder of every stream of one run: one application, one recording
/// id, a name the viewer lists, and the shipped layout as the default.
fn builder(recording_id: &str, name: &str) -> rerun::RecordingStreamBuilder {
    rerun::RecordingStreamBuilder::new(APP_ID)
        .recording_id(recording_id.to_owned())
        .recording_name(name.to_owned())
        // An explicit id turns the properties (the name) off; every process
        // sends the same ones.
        .send_properties(true)
        .with_default_blueprint(blueprint())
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
    /// Where `--rerun web` serves.
    #[command(flatten)]
    pub web: WebArgs,
    /// The recording's name in the viewer (default: the recording id).
    #[arg(long)]
    pub recording_name: Option<String>,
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
    /// Appended to the `.rrd` file's name, so an instance started in place
    /// of another (`asor replace`) does not overwrite its recording.
    #[arg(long, default_value = "")]
    pub rrd_suffix: String,
}

impl Default for VizArgs {
    fn default() -> Self {
        VizArgs {
            rerun: VizTarget::Save,
            rerun_url: "rerun+http://127.0.0.1:9876/proxy".into(),
            web: WebArgs::default(),
            recording_name: None,
            run_dir: PathBuf::from("runs/latest"),
            recording_id: "asor".into(),
            image_every: 1,
            rrd_suffix: String::new(),
        }
    }
}

impl VizArgs {
    /// The file `--rerun save` writes for `service`.
    pub fn rrd_path(&self, service: &str) -> PathBuf {
        self.run_dir
            .join(format!("{service}{}.rrd", self.rrd_suffix))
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
        let name = args
            .recording_name
            .clone()
            .unwrap_or_else(|| args.recording_id.clone());
        let builder = builder(&args.recording_id, &name);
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
            VizTarget::Web => {
                let w = WebViewer::serve(&args.web, &args.recording_id, &name)?;
                tracing::info!(url = %w.url, "Rerun web viewer");
                Some(w.rec)
            }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_web_viewer_url_carries_the_encoded_feed_address() {
        let w = WebArgs::default();
        assert_eq!(w.grpc_url(), "rerun+http://127.0.0.1:9876/proxy");
        assert_eq!(
            w.viewer_url(),
            "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876%2Fproxy"
        );
        assert!(w.server_options().cors_allowed_origins.is_empty());
        let any = WebArgs {
            rerun_bind: "0.0.0.0".into(),
            rerun_web_port: 9100,
            rerun_grpc_port: 9200,
        };
        // Services on this host dial loopback; other hosts' pages may read.
        assert_eq!(any.grpc_url(), "rerun+http://127.0.0.1:9200/proxy");
        assert_eq!(any.server_options().cors_allowed_origins, ["http://*:9100"]);
        let lan = WebArgs {
            rerun_bind: "10.0.0.2".into(),
            ..WebArgs::default()
        };
        assert!(
            lan.viewer_url()
                .starts_with("http://10.0.0.2:9090/?url=rerun%2Bhttp%3A%2F%2F10.0.0.2%3A9876")
        );
    }

    #[test]
    fn a_taken_port_is_a_clear_error() {
        let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let port = taken.local_addr().unwrap().port();
        let free = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let grpc = free.local_addr().unwrap().port();
        drop(free);
        let w = WebArgs {
            rerun_web_port: port,
            rerun_grpc_port: grpc,
            ..WebArgs::default()
        };
        let e = WebViewer::serve(&w, "t", "t").unwrap_err().to_string();
        assert!(e.contains(&format!("127.0.0.1:{port}")), "{e}");
    }
}
