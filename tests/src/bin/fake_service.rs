//! A stand-in pipeline service for the launcher's tests: takes the common
//! flags every service takes, joins the bus under `--service`, reports
//! health, logs one scalar to its `.rrd`, and can crash once, hang once,
//! ignore SIGTERM, play the simulator (answer each new task with a finished
//! episode and a few arm states with latencies), or play the motor (fresh
//! commands of one episode at 10 Hz).

use asor_proto::keys;
use asor_proto::{ArmState, Episode, Header, MotorCommand, Outcome, WatchdogState};
use asor_runtime::{Delivery, Node, RuntimeConfig, Viz, VizArgs, wall_ns};
use clap::Parser;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

#[derive(Debug, Parser)]
struct Args {
    #[command(flatten)]
    bus: RuntimeConfig,
    #[command(flatten)]
    viz: VizArgs,
    /// Service name on the bus.
    #[arg(long, default_value = "fake")]
    service: String,
    /// Exit with status 3 shortly after joining, the first time only (this marker file remembers).
    #[arg(long)]
    crash_once: Option<PathBuf>,
    /// Do not stop on SIGTERM (only SIGKILL ends it).
    #[arg(long)]
    ignore_term: bool,
    /// Answer tasks as the simulator would.
    #[arg(long)]
    sim: bool,
    /// Publish fresh motor commands of this episode every 100 ms, as the
    /// motor service would.
    #[arg(long)]
    motor: Option<u64>,
    /// Hang this long after joining, the first time only (this marker file
    /// remembers): stuck on one event as a stage whose core never returns
    /// (busy in its health reports, token and reports alive).
    #[arg(long, num_args = 2, value_names = ["SECONDS", "MARKER"])]
    hang_once: Vec<String>,
    /// Simulator flags the launcher passes through (recorded in the log).
    #[arg(long)]
    clutter: Option<String>,
    #[arg(long)]
    seed: Option<u64>,
    #[arg(long)]
    max_seconds: Option<f64>,
}

#[tokio::main(flavor = "multi_thread")]
async fn main() -> anyhow::Result<()> {
    let argv: Vec<String> = std::env::args().skip(1).collect();
    println!("argv: {}", argv.join(" "));
    let args = Args::parse();
    println!(
        "sim flags: clutter {:?}, seed {:?}, max seconds {:?}",
        args.clutter, args.seed, args.max_seconds
    );
    asor_runtime::init_tracing();
    let mut shutdown = asor_runtime::shutdown_on_signal();
    let node = Arc::new(Node::open(&args.bus, &args.service).await?);
    let viz = Viz::open(&args.viz, &args.service)?;
    viz.scalar(
        &Header::new(args.service.as_str()),
        &format!("fake/{}", args.service),
        1.0,
    );
    viz.flush();
    let _health = node
        .spawn_health(Duration::from_millis(200), shutdown.clone())
        .await?;
    if let Some(marker) = &args.crash_once
        && !marker.exists()
    {
        std::fs::write(marker, b"crashed once")?;
        tokio::time::sleep(Duration::from_millis(300)).await;
        eprintln!("crashing on purpose");
        std::process::exit(3);
    }
    if let [after, marker] = &args.hang_once[..]
        && !std::path::Path::new(marker).exists()
    {
        std::fs::write(marker, b"hung once")?;
        tokio::time::sleep(Duration::from_secs_f64(after.parse()?)).await;
        eprintln!("hanging on purpose");
        node.stats().set_busy(true);
        std::future::pending::<()>().await;
    }
    if args.sim {
        let tasks = node.subscriber(keys::TASK_SPEC).await?;
        let episodes = node
            .publisher(keys::SIM_EPISODE, Delivery::Reliable)
            .await?;
        let states = node.publisher(keys::ARM_STATE, Delivery::Reliable).await?;
        let mut last = 0;
        loop {
            tokio::select! {
                () = shutdown.wait(), if !args.ignore_term => break,
                t = tasks.recv() => {
                    let t = t?;
                    if t.header.episode_id == last {
                        continue;
                    }
                    last = t.header.episode_id;
                    for f in 0..3u64 {
                        let st = ArmState {
                            header: Header { frame_id: f, episode_id: last, ..node.header(states.next_seq()) },
                            pulses: [1500; 6],
                            joints: [0.0; 6],
                            held: false,
                            watchdog: WatchdogState::Running,
                            latency_ns: Some((f + 1) * 1_000_000),
                        };
                        states.put(&st).await?;
                    }
                    let ep = Episode {
                        header: Header { episode_id: last, ..node.header(episodes.next_seq()) },
                        task: t.task,
                        outcome: Outcome::Success,
                        seconds: 1.5,
                        frames: 3,
                        late_frames: 0,
                        seed: args.seed.unwrap_or(0),
                        start_distance_m: 0.3,
                        min_distance_m: 0.1,
                    };
                    episodes.put(&ep).await?;
                }
            }
        }
    } else if let Some(episode_id) = args.motor {
        let commands = node
            .publisher(keys::MOTOR_COMMAND, Delivery::Reliable)
            .await?;
        let mut tick = tokio::time::interval(Duration::from_millis(100));
        loop {
            tokio::select! {
                () = shutdown.wait() => break,
                _ = tick.tick() => {
                    let seq = commands.next_seq();
                    let cmd = MotorCommand {
                        header: Header {
                            capture_ns: wall_ns(),
                            episode_id,
                            ..node.header(seq)
                        },
                        row: [1.0, 0.76, 0.8, 0.7, 0.75, 0.725, 0.0],
                        confidence: Default::default(),
                    };
                    commands.put(&cmd).await?;
                }
            }
        }
    } else if args.ignore_term {
        std::future::pending::<()>().await;
    } else {
        shutdown.wait().await;
    }
    viz.flush();
    if let Ok(n) = Arc::try_unwrap(node) {
        n.close().await?;
    }
    Ok(())
}
