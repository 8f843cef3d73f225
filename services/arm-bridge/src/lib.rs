//! `asor-arm-bridge`: motor commands (`motor/command`) to the SSC-32, on a
//! serial port (`--backend ssc32`) or as the exact bytes on the simulator's
//! line `arm/ssc32` (`--backend sim`); the arm state (`arm/state`) after
//! every command and on a 100 ms tick, with the watchdog's state.
//!
//! The pure core is [`ArmCore`]; [`run`] is the thin shell over the bus.

mod core;
#[cfg(test)]
mod tests;

pub use crate::core::{ArmCore, Latencies, LatencySummary, Report, joints_from_pulses};

use anyhow::Context as _;
use asor_proto::keys;
use asor_runtime::{Delivery, Node, RawPublisher, RuntimeConfig, Shutdown, Stats, Viz, VizArgs};
use asor_ssc32::{BridgeConfig, BridgeCounters, ByteSink, Calibration, SerialSink};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// The zenoh service name.
pub const SERVICE: &str = "arm";

/// Period of the state report and watchdog tick.
pub const TICK: Duration = Duration::from_millis(100);

/// Where the bytes go.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, clap::ValueEnum)]
pub enum Backend {
    /// The simulator's serial line on the bus (`arm/ssc32`).
    #[default]
    Sim,
    /// A real SSC-32 on a serial port.
    Ssc32,
}

/// Servo offsets on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, clap::ValueEnum)]
pub enum CalibrationArg {
    /// No offsets (the simulator).
    #[default]
    None,
    /// The authors' offsets of their arm.
    Authors,
}

/// Flags of `asor-arm-bridge`.
#[derive(Debug, Clone, clap::Parser)]
#[command(
    name = "asor-arm-bridge",
    about = "Motor commands to the AL5D's SSC-32 (or the simulator's line)"
)]
pub struct Args {
    /// Where the bytes go.
    #[arg(long, value_enum, default_value = "sim")]
    pub backend: Backend,
    /// Serial port of the SSC-32 (`--backend ssc32`).
    #[arg(long, default_value = "/dev/ttyUSB0")]
    pub port: String,
    /// Baud rate of the port.
    #[arg(long, default_value_t = asor_ssc32::BAUD)]
    pub baud: u32,
    /// Hold the arm when no valid command arrives for this long.
    #[arg(long, default_value_t = 500)]
    pub watchdog_ms: u64,
    /// `T` of every move in ms.
    #[arg(long, default_value_t = 400)]
    pub move_time_ms: u16,
    /// Servo offsets on the wire.
    #[arg(long, value_enum, default_value = "none")]
    pub calibration: CalibrationArg,
    #[command(flatten)]
    pub bus: RuntimeConfig,
    #[command(flatten)]
    pub viz: VizArgs,
}

impl Args {
    /// The bridge core's settings.
    pub fn bridge_config(&self) -> BridgeConfig {
        BridgeConfig {
            calibration: match self.calibration {
                CalibrationArg::None => Calibration::NONE,
                CalibrationArg::Authors => Calibration::AUTHORS,
            },
            move_time_ms: self.move_time_ms,
            watchdog_timeout: Duration::from_millis(self.watchdog_ms),
            ..BridgeConfig::default()
        }
    }
}

/// Bytes kept for the bus (the `sim` backend): the shell publishes them
/// after each call, before the arm state, so the simulator has them when the
/// state releases its frame.
#[derive(Debug, Clone, Default)]
pub struct SharedBuf(Arc<Mutex<Vec<u8>>>);

impl SharedBuf {
    /// Takes what was written.
    pub fn take(&self) -> Vec<u8> {
        std::mem::take(&mut *self.0.lock().unwrap_or_else(|p| p.into_inner()))
    }
}

impl ByteSink for SharedBuf {
    fn send(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        self.0
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .extend_from_slice(bytes);
        Ok(())
    }
}

/// The serial line of either backend.
enum Line {
    Bus { buf: SharedBuf, raw: RawPublisher },
    Port,
}

impl Line {
    async fn flush(&self) {
        if let Line::Bus { buf, raw } = self {
            let b = buf.take();
            if !b.is_empty()
                && let Err(e) = raw.put(&b).await
            {
                tracing::warn!(error = %e, "serial bytes not published");
            }
        }
    }
}

fn wall_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

fn report_counters(stats: &Stats, c: &BridgeCounters) {
    let s = |a: &std::sync::atomic::AtomicU64, v| a.store(v, Ordering::Relaxed);
    s(
        &stats.dropped_unsafe,
        c.dropped_unsafe + c.dropped_nonfinite + c.dropped_malformed,
    );
    s(&stats.clamped, c.clamped);
    for (name, v) in [
        ("executed", c.executed),
        ("dropped_nonfinite", c.dropped_nonfinite),
        ("dropped_bad_row", c.dropped_malformed),
        ("dropped_all_unsafe", c.dropped_unsafe),
        ("refused_channels", c.refused_channels),
        ("holds", c.holds),
        ("sink_errors", c.sink_errors),
    ] {
        stats.set_extra(name, v);
    }
}

fn log_state(viz: &Viz, s: &asor_proto::ArmState) {
    let names = ["ch0", "ch1", "ch2", "ch3", "ch4", "ch5"];
    let values: Vec<(&str, f64)> = names
        .iter()
        .zip(s.pulses)
        .map(|(n, p)| (*n, f64::from(p)))
        .collect();
    viz.scalars(&s.header, "arm/pulses", &values);
    viz.scalar(&s.header, "arm/watchdog", f64::from(s.watchdog as u8));
    if let Some(l) = s.latency_ns {
        viz.scalar(&s.header, "arm/latency/capture_to_command", l as f64 / 1e6);
    }
}

/// Runs the bridge until `shutdown`.
pub async fn run(args: Args, shutdown: Shutdown) -> anyhow::Result<()> {
    let cfg = args.bridge_config();
    match args.backend {
        Backend::Ssc32 => {
            let sink = SerialSink::open(&args.port, args.baud).with_context(|| {
                format!("opening the SSC-32 on {} at {} baud", args.port, args.baud)
            })?;
            let core = ArmCore::new(cfg, Box::new(sink) as Box<dyn ByteSink + Send>);
            serve(&args, core, None, shutdown).await
        }
        Backend::Sim => {
            let buf = SharedBuf::default();
            let core = ArmCore::new(cfg, Box::new(buf.clone()) as Box<dyn ByteSink + Send>);
            serve(&args, core, Some(buf), shutdown).await
        }
    }
}

async fn serve(
    args: &Args,
    mut core: ArmCore<Box<dyn ByteSink + Send>>,
    buf: Option<SharedBuf>,
    mut shutdown: Shutdown,
) -> anyhow::Result<()> {
    let viz = Viz::open(&args.viz, SERVICE).context("opening the Rerun stream")?;
    let node = Arc::new(
        Node::open(&args.bus, SERVICE)
            .await
            .context("joining the bus")?,
    );
    let line = match buf {
        Some(buf) => Line::Bus {
            buf,
            raw: node.raw_publisher(keys::arm_serial(node.robot())).await?,
        },
        None => Line::Port,
    };
    let states = node.publisher(keys::ARM_STATE, Delivery::Reliable).await?;
    let commands = node.subscriber(keys::MOTOR_COMMAND).await?;
    let health = node
        .spawn_health(Duration::from_secs(1), shutdown.clone())
        .await?;
    let stats = node.stats().clone();
    core.init().context("sending the init line")?;
    line.flush().await;
    tracing::info!(backend = ?args.backend, "arm bridge ready");
    let start = Instant::now();
    let mut tick = tokio::time::interval(TICK);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        let report = tokio::select! {
            () = shutdown.wait() => break,
            m = commands.recv() => {
                let m = m?;
                match core.command(start.elapsed(), wall_ns(), &m) {
                    Ok(r) => r,
                    Err(e) => {
                        tracing::warn!(frame = m.header.frame_id, error = %e, "command dropped");
                        report_counters(&stats, &core.counters());
                        continue;
                    }
                }
            }
            _ = tick.tick() => core.tick(start.elapsed()),
        };
        if let Some(e) = &report.write_error {
            tracing::warn!(error = %e, "write to the arm failed");
        }
        if report.held {
            tracing::warn!(
                watchdog_ms = args.watchdog_ms,
                "no valid command in time: holding the arm"
            );
        }
        line.flush().await;
        report_counters(&stats, &core.counters());
        log_state(&viz, &report.state);
        if let Err(e) = states.put(&report.state).await {
            tracing::warn!(error = %e, "arm state not published");
        }
    }
    let summary = core.latencies().summary();
    tracing::info!(
        frames = summary.frames,
        p50_ms = summary.p50_ms,
        p99_ms = summary.p99_ms,
        max_ms = summary.max_ms,
        "capture-to-command latency"
    );
    write_summary(&args.viz.run_dir, &summary)?;
    health.await.ok();
    viz.flush();
    drop((states, commands, line));
    if let Ok(node) = Arc::try_unwrap(node) {
        node.close().await?;
    }
    Ok(())
}

/// Writes `{run_dir}/latency.json`.
pub fn write_summary(run_dir: &std::path::Path, s: &LatencySummary) -> anyhow::Result<()> {
    std::fs::create_dir_all(run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let path = run_dir.join("latency.json");
    let json = serde_json::to_string_pretty(s)?;
    std::fs::write(&path, json + "\n").with_context(|| format!("writing {}", path.display()))
}
