//! The distributed pipeline, as real processes on loopback Zenoh: `asor up`
//! with the single-host profile (simulator, camera, augmentor, attention,
//! vision, motor, arm bridge) and the shipped checkpoint. The test joins the
//! bus as one more peer to watch and to misbehave. Every wait is bounded.

use asor_proto::keys::{self, Name};
use asor_proto::*;
use asor_runtime::{Delivery, Node, RuntimeConfig};
use asor_tests::{asor, free_port, scratch};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

const PROFILE: &str = "deploy/profiles/single-host.json5";
/// The profile's robot name.
const ROBOT: &str = "al5d";

pub(crate) fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// A running `asor up`, stopped (and its children with it) when dropped.
pub(crate) struct Up {
    child: Option<Child>,
    pub(crate) router: String,
    pub(crate) run_dir: PathBuf,
    plain_tcp: bool,
}

impl Up {
    /// Each test has its own router port, so its processes meet only each other.
    pub(crate) fn start(name: &str, extra: &[&str]) -> Up {
        let run_dir = scratch(name);
        let router = format!("tcp/127.0.0.1:{}", free_port());
        let mut args = vec![
            "up",
            PROFILE,
            "--router",
            &router,
            "--run-dir",
            run_dir.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let child = asor(&args)
            .current_dir(repo())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawning asor up");
        let plain_tcp = extra.contains(&"--plain-tcp");
        if !plain_tcp {
            // The launcher makes the run's CA before its router starts.
            let ca = run_dir.join("certs/ca.pem");
            assert!(
                asor_tests::eventually(Duration::from_secs(30), || ca.is_file()),
                "no {} after 30 s",
                ca.display()
            );
        }
        Up {
            child: Some(child),
            router,
            run_dir,
            plain_tcp,
        }
    }

    /// The test's session: under the profile's TLS it presents the
    /// operator's certificate of the run's CA (so it may watch everything
    /// and send tasks, not commands); with `--plain-tcp`, no certificate.
    pub(crate) fn bus(&self) -> RuntimeConfig {
        let certs = self.run_dir.join("certs");
        let tls = !self.plain_tcp;
        RuntimeConfig {
            connect: vec![self.router.clone()],
            tls_dir: tls.then_some(certs),
            tls_identity: tls.then(|| "operator".to_owned()),
            ..RuntimeConfig::loopback(ROBOT)
        }
    }

    /// Waits for the launcher to exit by itself and returns its stdout.
    pub(crate) fn wait(mut self, timeout: Duration) -> (bool, String, String) {
        let child = self.child.take().unwrap();
        let out = asor_tests::wait_with_deadline(child, timeout);
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stdout).into_owned(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    }
}

impl Drop for Up {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            // SIGTERM so the launcher stops its children in order.
            let _ = std::process::Command::new("kill")
                .args(["-TERM", &c.id().to_string()])
                .status();
            let deadline = Instant::now() + Duration::from_secs(20);
            while Instant::now() < deadline {
                if let Ok(Some(_)) = c.try_wait() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(50));
            }
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

pub(crate) fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
}

async fn within<F: std::future::Future>(what: &str, d: Duration, f: F) -> F::Output {
    tokio::time::timeout(d, f)
        .await
        .unwrap_or_else(|_| panic!("timed out after {d:?}: {what}"))
}

/// The newest health report of every service, listened to for `d`.
async fn health(node: &Node, d: Duration) -> BTreeMap<String, Health> {
    let sub = node
        .subscriber_at(keys::health_all(node.robot()))
        .await
        .unwrap();
    let mut out = BTreeMap::new();
    let end = tokio::time::Instant::now() + d;
    while let Ok(Ok(h)) = tokio::time::timeout_at(end, sub.recv()).await {
        out.insert(h.service.clone(), h);
    }
    out
}

const SERVICES: [&str; 7] = [
    "sim",
    "camera",
    "augmentor",
    "attention",
    "vision",
    "motor",
    "arm",
];

/// Waits until every service of the profile reports health.
async fn all_up(node: &Node, timeout: Duration) -> BTreeMap<String, Health> {
    let start = Instant::now();
    loop {
        let h = health(node, Duration::from_millis(1500)).await;
        if SERVICES.iter().all(|s| h.contains_key(*s)) {
            return h;
        }
        assert!(
            start.elapsed() < timeout,
            "services never all reported health; got {:?}",
            h.keys().collect::<Vec<_>>()
        );
    }
}

fn task_msg(episode: u64, task: &str) -> TaskMsg {
    TaskMsg {
        header: Header {
            episode_id: episode,
            ..Header::new("test")
        },
        task: task.parse().unwrap(),
    }
}

/// `asor up … --episodes 2`: two episodes of a task in clutter run through
/// every process; the arm moves toward the target; the launcher prints the
/// success and latency summary, writes it, merges the `.rrd` files, and
/// stops everything.
#[test]
fn episodes_run_through_every_process_and_the_arm_moves_toward_the_target() {
    let up = Up::start(
        "pipeline-episodes",
        &[
            "--episodes",
            "2",
            "--task",
            "push the red bowl from left to right",
            "--clutter",
            "2-3",
            "--seed",
            "1",
            "--max-seconds",
            "12",
        ],
    );
    let run_dir = up.run_dir.clone();
    let (ok, stdout, stderr) = up.wait(Duration::from_secs(600));
    assert!(ok, "asor up failed\nstdout:\n{stdout}\nstderr:\n{stderr}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("summary.json")).unwrap())
            .unwrap();
    let episodes = summary["rows"].as_array().expect("episode rows in summary");
    assert_eq!(episodes.len(), 2, "{summary}");
    for e in episodes {
        let frames = e["frames"].as_u64().unwrap();
        assert!(frames >= 3, "an episode saw {frames} frames: {e}");
        let start = e["start_distance_m"].as_f64().unwrap();
        let min = e["min_distance_m"].as_f64().unwrap();
        assert!(
            min < start - 0.02,
            "the arm did not move toward the target: start {start} m, closest {min} m"
        );
    }
    let lat = &summary["latency"];
    assert!(lat["frames"].as_u64().unwrap() >= 6, "{summary}");
    let p50 = lat["p50_ms"].as_f64().unwrap();
    let p99 = lat["p99_ms"].as_f64().unwrap();
    assert!(p50 > 0.0 && p99 >= p50, "{lat}");
    assert!(
        stdout.contains("p50"),
        "no latency summary printed:\n{stdout}"
    );

    // One recording with every stage's entities.
    let rrd = run_dir.join("pipeline.rrd");
    let paths = crate::rrd::entity_paths(&rrd);
    for want in [
        "sim/frame",
        "camera/frame",
        "attention/overlay/map",
        "attention/masked",
        "vision/reconstruction",
        "motor/command/joint1",
        "arm/latency/capture_to_command",
    ] {
        assert!(
            paths.iter().any(|p| p.trim_start_matches('/') == want),
            "{want} missing from {}: {paths:?}",
            rrd.display()
        );
    }
}

/// Killing the motor process: the arm bridge holds within its watchdog
/// time, the launcher restarts the motor, and the arm runs again.
#[test]
fn a_killed_motor_makes_the_bridge_hold_and_is_restarted() {
    let up = Up::start("pipeline-kill", &["--set", "sim.max-seconds=600"]);
    let rt = rt();
    rt.block_on(async {
        let node = within(
            "joining the bus",
            Duration::from_secs(30),
            Node::open(&up.bus(), "test"),
        )
        .await
        .unwrap();
        let h = all_up(&node, Duration::from_secs(180)).await;
        let motor_pid = h["motor"]
            .extra
            .iter()
            .find(|(k, _)| k == "pid")
            .map(|(_, v)| *v);
        let tasks = node
            .publisher(keys::TASK_SPEC, Delivery::Reliable)
            .await
            .unwrap();
        let states = node.subscriber(keys::ARM_STATE).await.unwrap();
        // Drive an episode: the task is republished every second, as the driver does.
        let t = task_msg(1, "pick up the red bowl");
        let drive = {
            let t = t.clone();
            tokio::spawn(async move {
                loop {
                    let _ = tasks.put(&t).await;
                    tokio::time::sleep(Duration::from_secs(1)).await;
                }
            })
        };
        within("commands reach the arm", Duration::from_secs(120), async {
            loop {
                let s = states.recv().await.unwrap();
                if s.watchdog == WatchdogState::Running && s.latency_ns.is_some() {
                    break;
                }
            }
        })
        .await;
        let pid = motor_pid.expect("the motor reports its pid in health");
        let killed = Instant::now();
        assert!(
            std::process::Command::new("kill")
                .args(["-KILL", &pid.to_string()])
                .status()
                .unwrap()
                .success()
        );
        within("the bridge holds", Duration::from_secs(10), async {
            loop {
                let s = states.recv().await.unwrap();
                if s.watchdog == WatchdogState::Holding {
                    break;
                }
            }
        })
        .await;
        let held_after = killed.elapsed();
        // 500 ms watchdog, a 100 ms tick, and the bus: well under 2 s.
        assert!(
            held_after < Duration::from_secs(2),
            "held only after {held_after:?}"
        );
        within(
            "the motor is restarted and the arm runs again",
            Duration::from_secs(120),
            async {
                loop {
                    let s = states.recv().await.unwrap();
                    if s.watchdog == WatchdogState::Running && s.latency_ns.is_some() {
                        break;
                    }
                }
            },
        )
        .await;
        let h = health(&node, Duration::from_millis(2500)).await;
        let new_pid = h["motor"]
            .extra
            .iter()
            .find(|(k, _)| k == "pid")
            .map(|(_, v)| *v);
        assert!(
            new_pid.is_some() && new_pid != Some(pid),
            "motor pid {new_pid:?} after killing {pid}"
        );
        drive.abort();
        // Teardown of the test's own observer session: every assertion has
        // run. Its close can time out while the launcher's router is busy
        // stopping seven processes (seen once in CI); that is not the subject.
        if let Err(e) = node.close().await {
            eprintln!("observer session close: {e}");
        }
    });
    drop(up);
}

fn encoded_garbage() -> Vec<(&'static str, Vec<u8>)> {
    let frame = Frame {
        header: Header::new("test"),
        width: 4,
        height: 4,
        rgb: vec![0; 48],
    };
    let mut wrong_version = encode(&frame);
    wrong_version[4] = 0x7f;
    let nan_cmd = encode(&MotorCommand {
        header: Header::new("test"),
        row: [0.5, f32::NAN, 0.7, 0.7, 0.7, 0.7, 0.0],
        confidence: Default::default(),
    });
    let nan_latent = encode(&Latent {
        header: Header::new("test"),
        z: vec![f32::NAN; 32],
        mean: vec![0.0; 32],
        logstd: vec![0.0; 32],
        input_error: 0.0,
    });
    let mut truncated = encode(&frame);
    truncated.truncate(20);
    vec![
        (
            "random bytes",
            (0..200u32).map(|i| (i * 37 % 251) as u8).collect(),
        ),
        ("wrong version", wrong_version),
        ("NaN command", nan_cmd),
        ("NaN latent", nan_latent),
        ("truncated", truncated),
        ("empty", Vec::new()),
    ]
}

/// Garbage, wrong-version, truncated and NaN payloads on every topic are
/// dropped and counted by every service; none crashes and the arm never
/// moves for them.
#[test]
fn garbage_on_every_topic_is_dropped_and_counted() {
    // The test plays a rogue that reaches every topic: on plain TCP, as the
    // router's access control would refuse it everything under TLS
    // (`secure.rs` tests that).
    let up = Up::start("pipeline-garbage", &["--plain-tcp"]);
    let rt = rt();
    rt.block_on(async {
        let node = within(
            "joining the bus",
            Duration::from_secs(30),
            Node::open(&up.bus(), "test"),
        )
        .await
        .unwrap();
        let before = all_up(&node, Duration::from_secs(180)).await;
        let r = Name::new(ROBOT).unwrap();
        let topics = [
            keys::SIM_FRAME.at(&r).to_string(),
            keys::CAMERA_FRAME.at(&r).to_string(),
            keys::AUGMENTOR_FRAME.at(&r).to_string(),
            keys::ATTENTION_MAP.at(&r).to_string(),
            keys::VISION_LATENT.at(&r).to_string(),
            keys::MOTOR_COMMAND.at(&r).to_string(),
            keys::ARM_STATE.at(&r).to_string(),
            keys::TASK_SPEC.at(&r).to_string(),
        ];
        let garbage = encoded_garbage();
        for key in &topics {
            let p = node.raw_publisher(key.clone()).await.unwrap();
            for (_, bytes) in &garbage {
                p.put(bytes).await.unwrap();
            }
        }
        // The serial line gets lines that are not SSC-32.
        let serial = node.raw_publisher(keys::arm_serial(&r)).await.unwrap();
        serial.put(b"#0P99999T1\r#x\rhello\r").await.unwrap();
        // Every service that reads one of these topics counts what it dropped.
        let readers = [
            "sim",
            "camera",
            "augmentor",
            "attention",
            "vision",
            "motor",
            "arm",
        ];
        let start = Instant::now();
        let after = loop {
            let h = health(&node, Duration::from_millis(1500)).await;
            let counted = readers.iter().all(|s| {
                h.get(*s).is_some_and(|x| {
                    x.counters.dropped_malformed > before[*s].counters.dropped_malformed
                })
            });
            if counted {
                break h;
            }
            assert!(
                start.elapsed() < Duration::from_secs(30),
                "not every service counted the garbage: {:?}",
                h.iter()
                    .map(|(k, v)| (k, v.counters.dropped_malformed))
                    .collect::<Vec<_>>()
            );
        };
        for s in readers {
            assert!(
                after[s].uptime_ns > before[s].uptime_ns,
                "{s} restarted: it crashed on garbage"
            );
        }
        let arm = &after["arm"];
        let executed = arm
            .extra
            .iter()
            .find(|(k, _)| k == "executed")
            .map(|(_, v)| *v);
        assert_eq!(
            executed.unwrap_or(0),
            0,
            "the arm executed a garbage command"
        );
        // Teardown of the test's own observer session: every assertion has
        // run. Its close can time out while the launcher's router is busy
        // stopping seven processes (seen once in CI); that is not the subject.
        if let Err(e) = node.close().await {
            eprintln!("observer session close: {e}");
        }
    });
    drop(up);
}

/// `GET /` of `port` on loopback: the status line and the body.
fn http_get(port: u16) -> Option<String> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    write!(
        s,
        "GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n"
    )
    .ok()?;
    let mut body = String::new();
    s.read_to_string(&mut body).ok()?;
    Some(body)
}

/// `asor up --rerun web`: the launcher serves the Rerun web viewer (the
/// wasm build inside the `rerun` crate) and the services stream to it. The
/// page is served over HTTP; where Debian's `chromium` and Python's
/// `websocket-client` are installed, a headless browser opens it while the
/// pipeline runs, and the page must read the recording itself from the gRPC
/// feed (≥ 100 kB, not only the viewer's files); its screenshot is kept in
/// the run directory. Without a browser that part says so and is skipped.
#[test]
fn the_web_viewer_is_served_and_a_browser_reads_the_live_recording() {
    let (web, grpc) = (free_port(), free_port());
    let (web_s, grpc_s) = (web.to_string(), grpc.to_string());
    let mut up = Up::start(
        "pipeline-web",
        &[
            "--rerun",
            "web",
            "--rerun-web-port",
            &web_s,
            "--rerun-grpc-port",
            &grpc_s,
            "--episodes",
            "2",
            "--task",
            "push the red bowl from left to right",
            "--clutter",
            "2-3",
            "--max-seconds",
            "12",
        ],
    );
    let stdout = up.child.as_mut().unwrap().stdout.take().unwrap();
    let stderr = up.child.as_mut().unwrap().stderr.take().unwrap();
    std::thread::spawn(move || std::io::copy(&mut { stderr }, &mut std::io::sink()));
    let lines = std::sync::Arc::new(std::sync::Mutex::new(Vec::<String>::new()));
    let sink = lines.clone();
    std::thread::spawn(move || {
        use std::io::BufRead;
        for l in std::io::BufReader::new(stdout)
            .lines()
            .map_while(Result::ok)
        {
            sink.lock().unwrap().push(l);
        }
    });
    let printed = |what: &str| lines.lock().unwrap().iter().any(|l| l.contains(what));
    let url =
        format!("http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy");
    assert!(
        asor_tests::eventually(Duration::from_secs(60), || printed(&url)),
        "the launcher did not print {url}: {:?}",
        lines.lock().unwrap()
    );
    let page = http_get(web).unwrap_or_default();
    assert!(
        page.starts_with("HTTP/1.1 200") && page.contains("re_viewer"),
        "the viewer page: {}",
        &page[..page.len().min(300)]
    );
    assert!(
        asor_tests::eventually(Duration::from_secs(120), || printed("services alive")),
        "the services did not come up: {:?}",
        lines.lock().unwrap()
    );

    let script = repo().join("tests/browser/live_view.py");
    let have = |cmd: &str, arg: &str| {
        std::process::Command::new(cmd)
            .arg(arg)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    };
    if !have("chromium", "--version") || !have("python3", "--version") {
        eprintln!("SKIPPED the browser part: Debian's `chromium` is not installed");
    } else if !std::process::Command::new("python3")
        .args(["-c", "import websocket"])
        .status()
        .is_ok_and(|s| s.success())
    {
        eprintln!("SKIPPED the browser part: Python's `websocket-client` is not installed");
    } else {
        let shot = up.run_dir.join("web-viewer.png");
        let out = asor_tests::run(
            {
                let mut c = std::process::Command::new("python3");
                c.arg(&script).arg(&url).arg(&grpc_s).arg(&shot).arg("25");
                c
            },
            Duration::from_secs(120),
        );
        let report = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "the page did not read the recording: {report}\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        eprintln!("browser: {report}screenshot: {}", shot.display());
    }
    // The episodes end; the viewer stays up until a signal.
    assert!(
        asor_tests::eventually(Duration::from_secs(300), || printed("stays up")),
        "{:?}",
        lines.lock().unwrap()
    );
    assert!(http_get(web).is_some_and(|p| p.starts_with("HTTP/1.1 200")));
}
