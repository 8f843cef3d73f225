//! The commands a real `asor-arm-bridge` accepts: the test joins its bus as
//! the task driver and as two motors, and watches the serial line
//! (`arm/ssc32`), the arm state and the bridge's health. Replayed, stale,
//! future and other-episode commands, and a second motor's, are never
//! written; they are counted, and the second motor's hold shows in `asor
//! status`. Every wait is bounded.

use asor_proto::keys::{self, Name};
use asor_proto::*;
use asor_runtime::{Delivery, Node, Publisher, RuntimeConfig, wall_ns};
use asor_tests::{bin, free_port, scratch};
use std::process::{Child, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

const ROBOT: &str = "armgate";
pub(crate) const EPISODE: u64 = 7;
/// The rows the legitimate motor sends: the base to 1520 µs (from 1500),
/// the other joints where the init line put them.
pub(crate) const GOOD_BASE: f32 = 0.76;
/// Every rogue row asks the base for 1200 µs: a written one shows as a base
/// pulse on the line other than 1500 (init) or 1520.
pub(crate) const ROGUE_BASE: f32 = 0.6;

/// The base pulses (`#0P<pulse>`) of the SSC-32 lines in `bytes`.
pub(crate) fn base_pulses(bytes: &[u8]) -> Vec<u32> {
    let s = String::from_utf8_lossy(bytes);
    s.split('#')
        .filter_map(|t| t.strip_prefix("0P"))
        .map(|t| {
            let digits: String = t.chars().take_while(char::is_ascii_digit).collect();
            digits.parse().unwrap_or(u32::MAX)
        })
        .collect()
}

/// The bridge process, killed when dropped.
struct Bridge {
    child: Child,
    endpoint: String,
}

impl Drop for Bridge {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn start_bridge() -> Bridge {
    let dir = scratch("armgate");
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let log = std::fs::File::create(dir.join("arm.log")).unwrap();
    let child = std::process::Command::new(bin("asor-arm-bridge"))
        .args(["--robot", ROBOT, "--listen", &endpoint, "--connect", "none"])
        .args(["--rerun", "off", "--run-dir", dir.to_str().unwrap()])
        .args(["--watchdog-ms", "500"])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .expect("spawning asor-arm-bridge");
    Bridge { child, endpoint }
}

fn bus(endpoint: &str) -> RuntimeConfig {
    RuntimeConfig {
        connect: vec![endpoint.to_owned()],
        ..RuntimeConfig::loopback(ROBOT)
    }
}

pub(crate) async fn within<F: std::future::Future>(what: &str, d: Duration, f: F) -> F::Output {
    tokio::time::timeout(d, f)
        .await
        .unwrap_or_else(|_| panic!("timed out after {d:?}: {what}"))
}

fn row(base: f32) -> [f32; 7] {
    [1.0, base, 0.8, 0.7, 0.75, 0.725, 0.0]
}

pub(crate) fn command(seq: u64, capture_ns: u64, episode_id: u64, base: f32) -> MotorCommand {
    MotorCommand {
        header: Header {
            seq,
            capture_ns,
            frame_id: seq,
            episode_id,
            ..Header::new("motor")
        },
        row: row(base),
        confidence: Default::default(),
    }
}

pub(crate) async fn matched<M: Message>(p: &Publisher<M>) {
    within(
        "a subscriber for the publisher",
        Duration::from_secs(20),
        async {
            while !p.has_subscribers().await.unwrap() {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        },
    )
    .await;
}

pub(crate) fn extra(h: &Health, name: &str) -> Option<u64> {
    h.extra.iter().find(|(k, _)| k == name).map(|(_, v)| *v)
}

/// Waits for a health report of the bridge that satisfies `ok`.
pub(crate) async fn health_until(node: &Node, what: &str, ok: impl Fn(&Health) -> bool) -> Health {
    let sub = node
        .subscriber_at(keys::health_all(node.robot()))
        .await
        .unwrap();
    within(what, Duration::from_secs(15), async {
        loop {
            let h = sub.recv().await.unwrap();
            if h.service == "arm" && ok(&h) {
                return h;
            }
        }
    })
    .await
}

/// The tests' runtime (Zenoh needs a multi-thread one).
pub(crate) fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
}

/// A session on the bridge's bus as `service`.
pub(crate) async fn join(cfg: &RuntimeConfig, service: &str) -> Node {
    within(
        "joining the bus",
        Duration::from_secs(30),
        Node::open(cfg, service),
    )
    .await
    .unwrap()
}

/// The task of episode [`EPISODE`], republished every 300 ms as the
/// launcher's driver does, until aborted.
pub(crate) async fn drive_task(node: &Node) -> tokio::task::JoinHandle<()> {
    let tasks = node
        .publisher(keys::TASK_SPEC, Delivery::Reliable)
        .await
        .unwrap();
    matched(&tasks).await;
    tokio::spawn(async move {
        let t = TaskMsg {
            header: Header {
                episode_id: EPISODE,
                ..Header::new("test")
            },
            task: "pick up the red bowl".parse().unwrap(),
        };
        loop {
            let _ = tasks.put(&t).await;
            tokio::time::sleep(Duration::from_millis(300)).await;
        }
    })
}

/// A motor-command publisher the bridge has matched.
pub(crate) async fn motor_publisher(node: &Node) -> Publisher<MotorCommand> {
    let p = node
        .publisher(keys::MOTOR_COMMAND, Delivery::Reliable)
        .await
        .unwrap();
    matched(&p).await;
    p
}

/// The motor that drives the episode: one fresh command every 100 ms, with
/// its own increasing sequence numbers, until aborted.
pub(crate) fn legitimate_motor(
    p: Arc<Publisher<MotorCommand>>,
    first_seq: u64,
) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let mut seq = first_seq;
        loop {
            let _ = p.put(&command(seq, wall_ns(), EPISODE, GOOD_BASE)).await;
            seq += 1;
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    })
}

#[test]
fn replayed_stale_and_second_motor_commands_never_reach_the_line() {
    let bridge = start_bridge();
    runtime().block_on(async {
        let cfg = bus(&bridge.endpoint);
        let (a, b) = (join(&cfg, "motor").await, join(&cfg, "motor").await);
        assert_ne!(a.origin(), b.origin(), "two sessions, two origins");
        let robot = Name::new(ROBOT).unwrap();

        // The base pulse of every move the bridge writes on the serial line.
        let serial = a.raw_subscriber(keys::arm_serial(&robot)).await.unwrap();
        let lines = Arc::new(Mutex::new(Vec::new()));
        let reader = {
            let lines = lines.clone();
            tokio::spawn(async move {
                while let Ok(bytes) = serial.recv().await {
                    lines.lock().unwrap().extend(base_pulses(&bytes));
                }
            })
        };
        let rogue_written = || {
            lines
                .lock()
                .unwrap()
                .iter()
                .any(|&p| p != 1500 && p != 1520)
        };

        // The task, republished as the launcher's driver does.
        let driver = drive_task(&a).await;

        // The legitimate motor runs the arm.
        let pa = Arc::new(motor_publisher(&a).await);
        let motor = legitimate_motor(pa.clone(), 1);
        let h = health_until(&a, "the legitimate motor's commands run", |h| {
            extra(h, "executed").unwrap_or(0) >= 3
        })
        .await;
        assert_eq!(extra(&h, "dropped_replayed"), Some(0), "{h:?}");
        motor.abort();
        let _ = motor.await;
        tokio::time::sleep(Duration::from_millis(200)).await;
        let before = health_until(&a, "a report after the motor paused", |_| true).await;
        let executed = extra(&before, "executed").unwrap();

        // Replays of that motor's numbers, a stale and a future capture
        // time, and another episode: all rogue rows, all fresh otherwise.
        let now = wall_ns();
        for c in [
            command(1, now, EPISODE, ROGUE_BASE),
            command(0, now, EPISODE, ROGUE_BASE),
            command(1_000, now - 2_000_000_000, EPISODE, ROGUE_BASE),
            command(1_001, now + 2_000_000_000, EPISODE, ROGUE_BASE),
            command(1_002, now, EPISODE - 1, ROGUE_BASE),
        ] {
            pa.put(&c).await.unwrap();
        }
        let h = health_until(&a, "the refused commands are counted", |h| {
            extra(h, "dropped_replayed") >= Some(2)
                && extra(h, "dropped_stale_capture") >= Some(2)
                && extra(h, "dropped_other_episode") >= Some(1)
        })
        .await;
        assert_eq!(extra(&h, "executed"), Some(executed), "{h:?}");
        assert_eq!(extra(&h, "dropped_replayed"), Some(2), "{h:?}");
        assert_eq!(extra(&h, "dropped_stale_capture"), Some(2), "{h:?}");
        assert!(!rogue_written(), "a refused command was written");

        // A second motor joins while the first goes on: the bridge holds.
        // The first must be running again before the second speaks: to the
        // bridge the first voice after a quiet spell is the motor.
        let motor = legitimate_motor(pa.clone(), 2_000);
        health_until(&a, "the first motor runs again", |h| {
            extra(h, "executed") > Some(executed)
        })
        .await;
        let pb = motor_publisher(&b).await;
        // It publishes until told to stop, after `asor status` was read.
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let rogue = {
            let stop = stop.clone();
            tokio::spawn(async move {
                let mut seq = 1;
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    let _ = pb.put(&command(seq, wall_ns(), EPISODE, ROGUE_BASE)).await;
                    seq += 1;
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
                (pb, seq - 1)
            })
        };
        let h = health_until(&a, "the bridge holds for the second motor", |h| {
            extra(h, "hold:second_motor_publishing") == Some(2)
        })
        .await;
        assert!(extra(&h, "second_motor_holds") >= Some(1), "{h:?}");
        let during = extra(&h, "executed").unwrap();
        let out = asor_tests::run(
            {
                let mut c = std::process::Command::new(bin("asor"));
                c.args(["status", "--robot", ROBOT, "--connect", &bridge.endpoint])
                    .args(["--seconds", "1.5"]);
                c
            },
            Duration::from_secs(30),
        );
        let status = String::from_utf8_lossy(&out.stdout);
        let arm_row = status.lines().find(|l| l.starts_with("arm ")).unwrap_or("");
        assert!(
            arm_row.contains("hold:second_motor_publishing=2"),
            "asor status does not show the hold:\n{status}\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        // The second motor stops; the hold ends once the first has been
        // alone for the watchdog time, and its commands run again.
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        let (pb, sent) = within("the second motor's run", Duration::from_secs(20), rogue)
            .await
            .unwrap();
        let stopped = Instant::now();
        let h = health_until(&a, "the hold ends", |h| {
            extra(h, "hold:second_motor_publishing").is_none()
                && extra(h, "executed") > Some(during)
        })
        .await;
        assert!(
            stopped.elapsed() < Duration::from_secs(5),
            "the hold lasted {:?} after the second motor stopped",
            stopped.elapsed()
        );
        assert!(extra(&h, "dropped_second_motor") >= Some(sent), "{h:?}");
        motor.abort();
        driver.abort();
        drop(pb);
        tokio::time::sleep(Duration::from_millis(300)).await;
        assert!(
            !rogue_written(),
            "a rogue row reached the line: {:?}",
            lines.lock().unwrap()
        );
        assert!(
            !lines.lock().unwrap().is_empty(),
            "the legitimate motor's commands were written"
        );
        reader.abort();
        let _ = a.close().await;
        let _ = b.close().await;
    });
    drop(bridge);
}

/// Peak resident memory of `pid` in KiB (`VmHWM`).
fn peak_rss_kib(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    s.lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmHWM in /proc/PID/status")
}

/// A peer publishing a 200 MiB payload on the motor's key: Zenoh drops it
/// on arrival (`MAX_ZENOH_MESSAGE`), the bridge's state reports keep their
/// 100 ms pace, its watchdog never holds, and its memory stays bounded.
#[test]
fn a_200_mib_payload_delays_neither_the_ticks_nor_the_watchdog() {
    let bridge = start_bridge();
    let pid = bridge.child.id();
    runtime().block_on(async {
        let cfg = bus(&bridge.endpoint);
        let (a, rogue) = (join(&cfg, "motor").await, join(&cfg, "rogue").await);
        let driver = drive_task(&a).await;
        let pa = Arc::new(motor_publisher(&a).await);
        let motor = legitimate_motor(pa.clone(), 1);
        let h = health_until(&a, "the motor's commands run", |h| {
            extra(h, "executed").unwrap_or(0) >= 3
        })
        .await;
        let holds = extra(&h, "holds").unwrap();
        // Every arm state's arrival time.
        let states = a.subscriber(keys::ARM_STATE).await.unwrap();
        let seen = Arc::new(Mutex::new(Vec::<Instant>::new()));
        let watcher = {
            let seen = seen.clone();
            tokio::spawn(async move {
                while states.recv().await.is_ok() {
                    seen.lock().unwrap().push(Instant::now());
                }
            })
        };
        let before_kib = peak_rss_kib(pid);
        let big = motor_publisher(&rogue).await;
        let t0 = Instant::now();
        within(
            "sending 200 MiB",
            Duration::from_secs(60),
            big.put_raw(vec![0x5a; 200 << 20]),
        )
        .await
        .unwrap();
        let sent = t0.elapsed();
        // Two more seconds of the bridge's life after the payload.
        tokio::time::sleep(Duration::from_secs(2)).await;
        let h = health_until(&a, "a report after the payload", |_| true).await;
        motor.abort();
        driver.abort();
        watcher.abort();
        let times: Vec<Instant> = seen
            .lock()
            .unwrap()
            .iter()
            .copied()
            .filter(|t| *t >= t0)
            .collect();
        let worst = times
            .windows(2)
            .map(|w| w[1] - w[0])
            .max()
            .unwrap_or(Duration::MAX);
        let first = times.first().map_or(Duration::MAX, |t| *t - t0);
        let after_kib = peak_rss_kib(pid);
        assert!(
            times.len() >= 15,
            "only {} arm states in the {:?} after the payload started (sent in {sent:?})",
            times.len(),
            t0.elapsed()
        );
        assert!(
            worst < Duration::from_millis(400) && first < Duration::from_millis(400),
            "arm states stalled: longest gap {worst:?}, first after {first:?} (sent in {sent:?})"
        );
        assert_eq!(extra(&h, "holds"), Some(holds), "the watchdog held: {h:?}");
        assert!(
            after_kib < 150 * 1024,
            "the bridge's peak memory grew from {before_kib} KiB to {after_kib} KiB"
        );
        let _ = a.close().await;
        let _ = rogue.close().await;
    });
}

/// A motor process (the stand-in service's `--motor`) on the bridge's bus.
fn spawn_motor(endpoint: &str, log: &std::path::Path) -> Child {
    std::process::Command::new(bin("asor-fake-service"))
        .args(["--service", "motor", "--robot", ROBOT])
        .args(["--connect", endpoint, "--rerun", "off"])
        .args(["--motor", &EPISODE.to_string()])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(log).unwrap())
        .spawn()
        .expect("spawning the stand-in motor")
}

fn percentile(v: &[Duration], p: f64) -> Duration {
    let mut v = v.to_vec();
    v.sort();
    v[((p * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1]
}

/// The motor process killed with SIGKILL 20 times while it drives the arm,
/// and started again each time: the bridge holds within its watchdog time
/// (500 ms, a 100 ms tick, the bus) after every kill, and executes the new
/// motor's commands again once it alone publishes. Prints the hold latency
/// and the time until commands flow, p50 / p99 (nearest rank).
#[test]
fn hold_latency_and_resume_time_over_twenty_upstream_kills() {
    const KILLS: usize = 20;
    let bridge = start_bridge();
    let dir = scratch("armgate-kills");
    let cfg = bus(&bridge.endpoint);
    let rt = runtime();
    let (holds, resumes) = rt.block_on(async {
        let driver = join(&cfg, "launcher").await;
        let drive = drive_task(&driver).await;
        let states = driver.subscriber(keys::ARM_STATE).await.unwrap();
        let (mut holds, mut resumes) = (Vec::new(), Vec::new());
        for i in 0..KILLS {
            let started = Instant::now();
            let mut motor = spawn_motor(&bridge.endpoint, &dir.join(format!("motor-{i}.log")));
            within(
                &format!("cycle {i}: the new motor's commands run"),
                Duration::from_secs(30),
                async {
                    loop {
                        let s = states.recv().await.unwrap();
                        if s.watchdog == WatchdogState::Running && !s.held && s.latency_ns.is_some()
                        {
                            break;
                        }
                    }
                },
            )
            .await;
            resumes.push(started.elapsed());
            let killed = Instant::now();
            motor.kill().unwrap(); // SIGKILL on Unix
            motor.wait().unwrap();
            within(
                &format!("cycle {i}: the bridge holds"),
                Duration::from_secs(10),
                async {
                    loop {
                        let s = states.recv().await.unwrap();
                        if s.watchdog == WatchdogState::Holding {
                            break;
                        }
                    }
                },
            )
            .await;
            holds.push(killed.elapsed());
        }
        drive.abort();
        let _ = driver.close().await;
        (holds, resumes)
    });
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    println!(
        "{KILLS} upstream kills: hold latency p50 {:.0} ms, p99 {:.0} ms, max {:.0} ms; \
         commands flow again {:.0} ms p50, {:.0} ms p99 after the new motor starts",
        ms(percentile(&holds, 0.5)),
        ms(percentile(&holds, 0.99)),
        ms(*holds.iter().max().unwrap()),
        ms(percentile(&resumes, 0.5)),
        ms(percentile(&resumes, 0.99)),
    );
    assert!(
        percentile(&holds, 1.0) < Duration::from_millis(1500),
        "a hold came late: {holds:?}"
    );
    drop(bridge);
}
