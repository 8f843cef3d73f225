//! `asor-arm-bridge`: motor commands (`motor/command`) to the SSC-32, on a
//! serial port (`--backend ssc32`) or as the exact bytes on the simulator's
//! line `arm/ssc32` (`--backend sim`); the arm state (`arm/state`) after
//! every command and on a 100 ms tick, with the watchdog's state.
//!
//! Only a fresh command of the current episode, in sequence, from the one
//! motor publishing is executed ([`gate`]); each channel moves within its
//! speed limit over time ([`asor_ssc32::SpeedBudget`]).
//!
//! The pure core is [`Core`]; its [`Stage`] declaration is the rest, which
//! [`asor_runtime::serve`] runs.

mod core;
pub mod gate;
#[cfg(test)]
mod tests;

pub use crate::core::{Core, Latencies, LatencySummary, Rejected, Report, joints_from_pulses};
pub use crate::gate::{Gate, GateCounters, Refused, SourceHold};

use anyhow::Context as _;
use asor_proto::keys::{self, Service};
use asor_proto::{ArmState, Handover, MotorCommand, Origin};
use asor_runtime::{
    Delivery, Node, Now, Ports, Publisher, RawPublisher, RuntimeError, ServeArgs, Shutdown, Stage,
    Stats, Subscriber, Viz,
};
use asor_ssc32::{ArmClock, BridgeConfig, BridgeCounters, ByteSink, Calibration, SerialSink};
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// The service's names.
pub const SERVICE: Service = keys::ARM;
/// What `--help` says the binary does.
pub const ABOUT: &str = "Motor commands to the AL5D's SSC-32 (or the simulator's line)";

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

/// Whose time the speed budget counts ([`asor_ssc32::ArmClock`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, clap::ValueEnum)]
pub enum ArmClockArg {
    /// The monotonic clock.
    #[default]
    Wall,
    /// One move per executed command.
    Moves,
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
    /// Whose time the speed limits count: `wall` for a real arm (and the
    /// simulator in real time), `moves` (one `--move-time-ms` per executed
    /// command) for the lockstep simulator, whose world moves one frame per
    /// command however fast it runs.
    #[arg(long, value_enum, default_value = "wall")]
    pub arm_clock: ArmClockArg,
    /// Hold the arm when this many commands in a row carry a confidence
    /// margin below `--confidence-min` (and move again after as many at or
    /// above it); 0 turns the gate off. Commands of an uncalibrated
    /// checkpoint (no margin) pass.
    #[arg(long, default_value_t = 3)]
    pub confidence_frames: u32,
    /// The confidence gate's threshold on the margin. 0: the 1st
    /// percentile of in-distribution frames of the checkpoint's
    /// calibration (`asor calibrate`).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub confidence_min: f32,
    #[command(flatten)]
    pub serve: ServeArgs,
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
            arm_clock: match self.arm_clock {
                ArmClockArg::Wall => ArmClock::Wall,
                ArmClockArg::Moves => ArmClock::Moves,
            },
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

/// The extra counter that names a hold for a second motor publisher while
/// it lasts (its value: publishers seen within the watchdog time); `asor
/// status` shows it among the bridge's extras.
pub const SOURCE_HOLD_EXTRA: &str = "hold:second_motor_publishing";

/// The extra counter of motor hand-overs (`asor replace`).
pub const HANDOVERS_EXTRA: &str = "handovers";

/// The extra that gives the last hand-over's gap: from the last command of
/// the old motor that reached the arm to the first of the new one, in ms.
pub const HANDOVER_GAP_EXTRA: &str = "handover_gap_ms";

/// The extra counter that names a hold for low confidence while it lasts
/// (its value: low-confidence commands in a row); `asor status` shows it.
pub const CONFIDENCE_HOLD_EXTRA: &str = "hold:low_confidence";

fn report_confidence(stats: &Stats, g: &asor_proto::ConfidenceGate, write_errors: u64) {
    if g.holding() {
        stats.set_extra(CONFIDENCE_HOLD_EXTRA, u64::from(g.low_run()));
    } else {
        stats.remove_extra(CONFIDENCE_HOLD_EXTRA);
    }
    for (name, v) in [
        ("confidence_holds", g.holds),
        ("dropped_low_confidence", g.refused),
        ("commands_without_confidence", g.uncalibrated),
        ("confidence_hold_write_errors", write_errors),
    ] {
        stats.set_extra(name, v);
    }
}

fn report_counters(stats: &Stats, c: &BridgeCounters, g: &GateCounters, hold: Option<SourceHold>) {
    let s = |a: &std::sync::atomic::AtomicU64, v| a.store(v, Ordering::Relaxed);
    s(
        &stats.dropped_unsafe,
        c.dropped_unsafe + c.dropped_nonfinite + c.dropped_malformed + g.dropped_no_origin,
    );
    s(
        &stats.dropped_stale,
        g.dropped_no_episode + g.dropped_other_episode + g.dropped_stale + g.dropped_replayed,
    );
    s(&stats.clamped, c.clamped);
    match hold {
        Some(h) => stats.set_extra(SOURCE_HOLD_EXTRA, h.sources as u64),
        None => stats.remove_extra(SOURCE_HOLD_EXTRA),
    }
    for (name, v) in [
        ("dropped_no_origin", g.dropped_no_origin),
        ("dropped_no_episode", g.dropped_no_episode),
        ("dropped_other_episode", g.dropped_other_episode),
        ("dropped_stale_capture", g.dropped_stale),
        ("dropped_replayed", g.dropped_replayed),
        ("dropped_second_motor", g.dropped_second_source),
        ("second_motor_holds", g.source_holds),
        ("dropped_standby_motor", g.dropped_standby),
        ("dropped_retired_motor", g.dropped_retired),
        (HANDOVERS_EXTRA, g.handovers),
    ] {
        stats.set_extra(name, v);
    }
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

/// The bridge stage: the core over either backend's sink.
pub struct ArmBridge {
    core: Core<Box<dyn ByteSink + Send>>,
    /// The `sim` backend's bytes, published on `arm/ssc32`.
    buf: Option<SharedBuf>,
    run_dir: PathBuf,
    watchdog_ms: u64,
}

/// One input of the bridge.
pub enum Input {
    /// A motor command and its publisher's origin.
    Command(MotorCommand, Option<Origin>),
    /// The launcher hands the arm from one motor instance to another.
    Handover(Handover),
    /// The state report and watchdog tick.
    Tick,
}

/// The bridge's ports: commands and the tick in, the serial line and the
/// arm state out.
pub struct Bus {
    commands: Subscriber<MotorCommand>,
    handovers: Subscriber<Handover>,
    tick: tokio::time::Interval,
    line: Line,
    states: Publisher<ArmState>,
}

impl Ports for Bus {
    type Input = Input;
    type Output = ArmState;

    // The core's gate refuses commands of other episodes itself, and counts
    // them with its other refusals.
    fn episode(_: &Input) -> Option<u64> {
        None
    }

    async fn recv(&mut self) -> Result<Input, RuntimeError> {
        tokio::select! {
            m = self.commands.recv_from() => m.map(|(m, o)| Input::Command(m, o)),
            h = self.handovers.recv() => h.map(Input::Handover),
            _ = self.tick.tick() => Ok(Input::Tick),
        }
    }

    // The command's bytes go out before the state that answers its frame.
    async fn send(&mut self, s: &ArmState) -> Result<(), RuntimeError> {
        self.line.flush().await;
        self.states.put(s).await
    }
}

impl Stage for ArmBridge {
    const SERVICE: Service = SERVICE;
    // The task says which episode's commands the gate lets through.
    type Ports = Bus;

    async fn ports(&mut self, node: &Node) -> anyhow::Result<Bus> {
        let line = match &self.buf {
            Some(buf) => Line::Bus {
                buf: buf.clone(),
                raw: node.raw_publisher(keys::arm_serial(node.robot())).await?,
            },
            None => Line::Port,
        };
        // Dropped on congestion: a peer that subscribes and never reads must
        // not stall this loop, whose ticks run the watchdog (a lost state
        // costs the lockstep simulator one wait; runtime test
        // `a_reader_that_never_reads_blocks_reliable_puts_but_not_latest_ones`).
        let states = node.publisher(keys::ARM_STATE, Delivery::Latest).await?;
        let commands = node.subscriber(keys::MOTOR_COMMAND).await?;
        let handovers = node
            .subscriber_at(keys::launcher_handover(node.robot()))
            .await?;
        self.core.init().context("sending the init line")?;
        line.flush().await;
        let mut tick = tokio::time::interval(TICK);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        Ok(Bus {
            commands,
            handovers,
            tick,
            line,
            states,
        })
    }

    fn on_task(
        &mut self,
        _now: Now,
        episode: u64,
        _task: asor_proto::TaskSpec,
    ) -> Result<Option<ArmState>, asor_runtime::Dropped> {
        self.core.set_episode(episode);
        Ok(None)
    }

    fn on_input(&mut self, now: Now, i: Input) -> Result<Option<ArmState>, asor_runtime::Dropped> {
        let was_held = self.core.source_hold().is_some();
        let report = match i {
            Input::Command(m, origin) => {
                let r = self.core.command(now.since_start, now.wall_ns, origin, &m);
                self.log_source_hold(was_held, origin);
                r.map_err(|e| rejected(&m, origin, e))?
            }
            Input::Handover(h) => {
                tracing::info!(
                    stage = ?h.stage,
                    from = %h.from.map_or("-".into(), |o| o.to_string()),
                    to = %h.to,
                    "motor hand-over"
                );
                let ran = self.core.handover(now.since_start, now.wall_ns, &h);
                self.log_source_hold(was_held, None);
                match ran {
                    // The new motor's command that waited for the switch.
                    Some(Ok(r)) => r,
                    Some(Err(e)) => {
                        tracing::info!(error = %e, "the new motor's waiting command did not run");
                        return Ok(None);
                    }
                    None => return Ok(None),
                }
            }
            Input::Tick => {
                let r = self.core.tick(now.since_start);
                self.log_source_hold(was_held, None);
                r
            }
        };
        if let Some(e) = &report.write_error {
            tracing::warn!(error = %e, "write to the arm failed");
        }
        if report.held {
            tracing::warn!(
                watchdog_ms = self.watchdog_ms,
                "no valid command in time: holding the arm"
            );
        }
        Ok(Some(report.state))
    }

    fn log(&self, viz: &Viz, s: &ArmState) {
        log_state(viz, s);
    }

    fn report(&self, stats: &Stats) {
        report_counters(
            stats,
            &self.core.counters(),
            &self.core.gate_counters(),
            self.core.source_hold(),
        );
        match self.core.gate().last_handover_gap() {
            Some(gap) => stats.set_extra(HANDOVER_GAP_EXTRA, gap.as_millis() as u64),
            None => stats.remove_extra(HANDOVER_GAP_EXTRA),
        }
        report_confidence(
            stats,
            self.core.confidence_gate(),
            self.core.hold_write_errors(),
        );
    }

    fn finish(&mut self) -> anyhow::Result<()> {
        let summary = self.core.latencies().summary();
        tracing::info!(
            frames = summary.frames,
            p50_ms = summary.p50_ms,
            p99_ms = summary.p99_ms,
            max_ms = summary.max_ms,
            "capture-to-command latency"
        );
        write_summary(&self.run_dir, &summary)
    }
}

impl ArmBridge {
    fn log_source_hold(&self, was_held: bool, origin: Option<Origin>) {
        match (was_held, self.core.source_hold()) {
            (false, Some(h)) => tracing::warn!(
                publishers = h.sources,
                new = %origin.map_or("-".into(), |o| o.to_string()),
                "a second motor is publishing: holding the arm until one alone \
                 has published for the watchdog time"
            ),
            (true, None) => tracing::warn!("one motor publishing again: the hold ends"),
            _ => {}
        }
    }
}

/// A refused command as the shell counts and logs it.
fn rejected(m: &MotorCommand, origin: Option<Origin>, e: Rejected) -> asor_runtime::Dropped {
    use asor_runtime::Dropped as D;
    let what = || {
        format!(
            "command seq {} of frame {} from {}: {e}",
            m.header.seq,
            m.header.frame_id,
            origin.map_or("-".into(), |o| o.to_string())
        )
    };
    match e {
        Rejected::Gate(Refused::NoEpisode) => D::NoTask,
        Rejected::Gate(Refused::OtherEpisode { got, current }) => D::OtherEpisode { got, current },
        Rejected::Gate(Refused::SecondSource { .. } | Refused::Standby | Refused::Retired)
        | Rejected::LowConfidence { .. } => D::Held(what()),
        Rejected::Gate(_) | Rejected::Row(_) => D::Unsafe(what()),
    }
}

/// Runs the bridge until `shutdown`.
pub async fn run(args: Args, shutdown: Shutdown) -> anyhow::Result<()> {
    let cfg = args.bridge_config();
    let (sink, buf): (Box<dyn ByteSink + Send>, _) = match args.backend {
        Backend::Ssc32 => {
            let sink = SerialSink::open(&args.port, args.baud).with_context(|| {
                format!("opening the SSC-32 on {} at {} baud", args.port, args.baud)
            })?;
            (Box::new(sink), None)
        }
        Backend::Sim => {
            let buf = SharedBuf::default();
            (Box::new(buf.clone()), Some(buf))
        }
    };
    tracing::info!(
        backend = ?args.backend,
        confidence_frames = args.confidence_frames,
        confidence_min = args.confidence_min,
        "arm bridge"
    );
    let mut core = Core::new(cfg, sink);
    core.set_confidence_gate(args.confidence_min, args.confidence_frames);
    let bridge = ArmBridge {
        core,
        buf,
        run_dir: args.serve.viz.run_dir.clone(),
        watchdog_ms: args.watchdog_ms,
    };
    asor_runtime::serve(bridge, &args.serve, shutdown).await
}

/// Writes `{run_dir}/latency.json`.
pub fn write_summary(run_dir: &std::path::Path, s: &LatencySummary) -> anyhow::Result<()> {
    std::fs::create_dir_all(run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let path = run_dir.join("latency.json");
    let json = serde_json::to_string_pretty(s)?;
    std::fs::write(&path, json + "\n").with_context(|| format!("writing {}", path.display()))
}
