//! Loopback tests: two sessions on 127.0.0.1, multicast scouting off, every
//! wait bounded by a timeout.

use crate::*;
use asor_proto::*;
use std::fmt::Debug;
use std::future::Future;
use std::sync::atomic::Ordering;
use std::time::Duration;

const T: Duration = Duration::from_secs(10);

async fn within<F: Future>(what: &str, f: F) -> F::Output {
    tokio::time::timeout(T, f)
        .await
        .unwrap_or_else(|_| panic!("timed out: {what}"))
}

/// Polls `cond` until it holds, within the test timeout.
async fn until(what: &str, mut cond: impl FnMut() -> bool) {
    within(what, async {
        while !cond() {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    })
    .await
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// Two nodes of one robot: `a` listens, `b` dials it.
async fn pair(robot: &str) -> (Node, Node) {
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let a = RuntimeConfig {
        listen: vec![ep.clone()],
        connect: vec!["none".into()],
        ..RuntimeConfig::loopback(robot)
    };
    let b = RuntimeConfig {
        listen: vec!["none".into()],
        connect: vec![ep],
        ..RuntimeConfig::loopback(robot)
    };
    let a = within("open a", Node::open(&a, "alpha")).await.unwrap();
    let b = within("open b", Node::open(&b, "beta")).await.unwrap();
    (a, b)
}

async fn wait_matched<M: Message>(p: &Publisher<M>) {
    within("a subscriber to match", async {
        while !p.has_subscribers().await.unwrap() {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    })
    .await
}

async fn round_trip<M: Message + PartialEq + Debug>(
    a: &Node,
    b: &Node,
    topic: keys::Topic<M>,
    m: M,
) {
    let sub = b.subscriber(topic).await.unwrap();
    let publisher = a.publisher(topic, Delivery::Reliable).await.unwrap();
    wait_matched(&publisher).await;
    publisher.put(&m).await.unwrap();
    let got = within(topic.topic, sub.recv()).await.unwrap();
    assert_eq!(got, m);
}

fn header(source: &str) -> Header {
    Header {
        seq: 3,
        capture_ns: 123,
        frame_id: 9,
        episode_id: 2,
        ..Header::new(source)
    }
}

fn frame(seq: u64) -> Frame {
    Frame {
        header: Header {
            seq,
            ..header("camera")
        },
        width: 64,
        height: 64,
        rgb: vec![seq as u8; 64 * 64 * 3],
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_message_type_crosses_the_bus() {
    let (a, b) = pair("rt1").await;
    round_trip(&a, &b, keys::CAMERA_FRAME, frame(1)).await;
    round_trip(&a, &b, keys::AUGMENTOR_FRAME, frame(2)).await;
    round_trip(
        &a,
        &b,
        keys::TASK_SPEC,
        TaskMsg {
            header: header("task"),
            task: TaskSpec::PAPER[3],
        },
    )
    .await;
    round_trip(
        &a,
        &b,
        keys::ATTENTION_MAP,
        Attention {
            header: header("attention"),
            map: Tensor::from_f32(&[16, 16], &[0.25; 256]),
            masked: Tensor::from_f32(&[3, 8, 8], &[-0.5; 192]),
        },
    )
    .await;
    round_trip(
        &a,
        &b,
        keys::VISION_LATENT,
        Latent {
            header: header("vision"),
            z: vec![0.1; 64],
            mean: vec![0.2; 64],
            logstd: vec![-1.0; 64],
            input_error: 0.0,
        },
    )
    .await;
    round_trip(
        &a,
        &b,
        keys::VISION_RECONSTRUCTION,
        Reconstruction {
            header: header("vision"),
            image: Tensor::from_u8(&[128, 128, 3], vec![7; 128 * 128 * 3]),
        },
    )
    .await;
    round_trip(
        &a,
        &b,
        keys::MOTOR_COMMAND,
        MotorCommand {
            header: header("motor"),
            row: [1.0, 0.75, 0.8, 0.7, 0.75, 0.725, 0.0],
            confidence: Default::default(),
        },
    )
    .await;
    round_trip(
        &a,
        &b,
        keys::ARM_STATE,
        ArmState {
            header: header("arm"),
            pulses: [1500, 1600, 1400, 1500, 1450, 1400],
            joints: [0.0, 1.6, 1.9, -1.5, 0.1, 0.7],
            held: false,
            watchdog: WatchdogState::Running,
            latency_ns: Some(4_000_000),
        },
    )
    .await;
    assert_eq!(b.stats().counters().received, 8);
    assert_eq!(a.stats().counters().published, 8);
    a.close().await.unwrap();
    b.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn garbage_is_counted_as_malformed_and_the_subscriber_goes_on() {
    let (a, b) = pair("rt2").await;
    let sub = b.subscriber(keys::MOTOR_COMMAND).await.unwrap();
    let p = a
        .publisher(keys::MOTOR_COMMAND, Delivery::Reliable)
        .await
        .unwrap();
    wait_matched(&p).await;
    let good = MotorCommand {
        header: header("motor"),
        row: [0.0, 0.75, 0.75, 0.625, 0.75, 0.675, 0.0],
        confidence: Default::default(),
    };
    let mut nan = good.clone();
    nan.row[2] = f32::NAN;
    p.put_raw(b"not a message".to_vec()).await.unwrap();
    p.put(&nan).await.unwrap();
    p.put_raw(encode(&frame(0))).await.unwrap(); // right bytes, wrong kind
    p.put(&good).await.unwrap();
    let got = within("the good command", sub.recv()).await.unwrap();
    assert_eq!(got, good);
    let c = b.stats().counters();
    assert_eq!((c.dropped_malformed, c.received), (3, 1));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn latest_only_drops_stale_frames() {
    let (a, b) = pair("rt3").await;
    let latest = b.latest(keys::CAMERA_FRAME).await.unwrap();
    // Reliable here so that every frame arrives and the count is exact.
    let p = a
        .publisher(keys::CAMERA_FRAME, Delivery::Reliable)
        .await
        .unwrap();
    wait_matched(&p).await;
    for seq in 0..5 {
        p.put(&frame(seq)).await.unwrap();
    }
    let stats = b.stats().clone();
    until("four stale frames", || {
        stats.dropped_stale.load(Ordering::Relaxed) == 4
    })
    .await;
    let f = within("the newest frame", latest.recv()).await;
    assert_eq!(f.header.seq, 4);
    assert!(latest.try_recv().is_none());
    // A malformed newest payload is counted and skipped; the next good one arrives.
    p.put_raw(vec![0xAB; 10]).await.unwrap();
    until("the garbage", || {
        stats.dropped_stale.load(Ordering::Relaxed) == 4
            && latest.try_recv().is_none()
            && stats.dropped_malformed.load(Ordering::Relaxed) == 1
    })
    .await;
    p.put(&frame(5)).await.unwrap();
    assert_eq!(within("frame 5", latest.recv()).await.header.seq, 5);
    assert_eq!(stats.counters().received, 2);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn recent_keeps_the_newest_few_oldest_first() {
    let (a, b) = pair("rt3r").await;
    let recent = b.recent(keys::CAMERA_FRAME, 3).await.unwrap();
    let p = a
        .publisher(keys::CAMERA_FRAME, Delivery::Reliable)
        .await
        .unwrap();
    wait_matched(&p).await;
    for seq in 0..5 {
        p.put(&frame(seq)).await.unwrap();
    }
    let stats = b.stats().clone();
    until("two stale frames", || {
        stats.dropped_stale.load(Ordering::Relaxed) == 2
    })
    .await;
    for want in 2..5 {
        assert_eq!(within("a kept frame", recent.recv()).await.header.seq, want);
    }
    assert!(recent.try_recv().is_none());
    // A malformed one among them is counted and skipped.
    p.put(&frame(5)).await.unwrap();
    p.put_raw(vec![0xAB; 10]).await.unwrap();
    p.put(&frame(6)).await.unwrap();
    assert_eq!(within("frame 5", recent.recv()).await.header.seq, 5);
    assert_eq!(within("frame 6", recent.recv()).await.header.seq, 6);
    assert_eq!(stats.dropped_malformed.load(Ordering::Relaxed), 1);
}

/// Publishes up to `n` 192 KiB frames to a subscriber that never reads, for
/// at most 8 s: how many puts returned, and the longest one.
async fn puts_beside_a_stuck_reader(robot: &str, delivery: Delivery, n: u64) -> (u64, Duration) {
    let (a, b) = pair(robot).await;
    // Declared and never read: its queue fills, then zenoh's receive path
    // for that session stops, and the link backs up to the publisher.
    let stuck = b.subscriber(keys::CAMERA_FRAME).await.unwrap();
    let p = a.publisher(keys::CAMERA_FRAME, delivery).await.unwrap();
    wait_matched(&p).await;
    let big = Frame {
        width: 256,
        height: 256,
        rgb: vec![7; 256 * 256 * 3],
        ..frame(0)
    };
    let mut done = 0;
    let mut longest = Duration::ZERO;
    let _ = tokio::time::timeout(Duration::from_secs(8), async {
        for _ in 0..n {
            let t = std::time::Instant::now();
            p.put(&big).await.unwrap();
            longest = longest.max(t.elapsed());
            done += 1;
        }
    })
    .await;
    drop(stuck);
    (done, longest)
}

/// `arm/state` is published with [`Delivery::Latest`] so that a peer that
/// subscribes and never reads cannot stall the arm bridge's loop, whose ticks
/// run the watchdog. Reliable (blocking) puts wait for the stuck queue, up to
/// zenoh's `wait_before_close` (5 s) before it drops the link; `Latest` ones
/// wait at most `wait_before_drop` (50 ms for a fragmented message).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_reader_that_never_reads_blocks_reliable_puts_but_not_latest_ones() {
    let (done, longest) = puts_beside_a_stuck_reader("rt7", Delivery::Latest, 2_000).await;
    assert_eq!(done, 2_000, "Latest puts blocked behind a stuck reader");
    assert!(
        longest < Duration::from_millis(500),
        "a Latest put took {longest:?}"
    );
    let (_, longest) = puts_beside_a_stuck_reader("rt8", Delivery::Reliable, 2_000).await;
    assert!(
        longest > Duration::from_secs(1),
        "reliable puts did not block ({longest:?} at most): the set-up does not congest the link"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_liveliness_and_shutdown() {
    let (a, b) = pair("rt4").await;
    let a = Arc::new(a);
    let robot = b.robot().clone();
    let health = b.subscriber_at(keys::health_all(&robot)).await.unwrap();
    let (trigger, shut) = shutdown();
    let task = a
        .spawn_health(Duration::from_millis(20), shut.clone())
        .await
        .unwrap();
    let h = within("a health report", health.recv()).await.unwrap();
    assert_eq!(h.service, "alpha");
    assert_eq!(h.header.source, "alpha");

    // a's token is visible from b.
    let replies = b
        .session()
        .liveliness()
        .get(keys::alive_all(&robot))
        .await
        .unwrap();
    let mut alive = Vec::new();
    while let Ok(r) = within("liveliness replies", replies.recv_async()).await {
        if let Ok(s) = r.result() {
            alive.push(s.key_expr().as_str().to_owned());
        }
    }
    alive.sort();
    // One token per instance, named by the session's origin.
    assert_eq!(
        alive,
        vec![
            keys::alive(
                &robot,
                &asor_proto::keys::Name::new("alpha").unwrap(),
                &a.origin()
            ),
            keys::alive(
                &robot,
                &asor_proto::keys::Name::new("beta").unwrap(),
                &b.origin()
            ),
        ]
    );

    // A service loop stops when its shutdown fires.
    let mut s = shut.clone();
    let service = tokio::spawn(async move {
        let mut n = 0u32;
        loop {
            tokio::select! {
                () = s.wait() => break n,
                _ = tokio::time::sleep(Duration::from_millis(1)) => n += 1,
            }
        }
    });
    assert!(!shut.is_fired());
    trigger.fire();
    assert!(shut.is_fired());
    within("the service loop to stop", service).await.unwrap();
    within("the health task to stop", task).await.unwrap();
}

#[test]
fn configs_stay_on_loopback_and_read_json5_files() {
    let c = RuntimeConfig::loopback("al5d").to_zenoh().unwrap();
    let j = format!("{c}");
    assert!(j.contains("tcp/127.0.0.1:0"), "{j}");
    assert!(!j.contains("[::]"), "{j}");

    let dir = std::env::temp_dir().join(format!("asor-rt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("router.json5");
    std::fs::write(
        &path,
        r#"{ mode: "router", listen: { endpoints: ["tcp/127.0.0.1:17999"] },
             scouting: { multicast: { enabled: false } } }"#,
    )
    .unwrap();
    let cfg = RuntimeConfig {
        zenoh_config: Some(path.clone()),
        ..RuntimeConfig::loopback("al5d")
    };
    let j = format!("{}", cfg.to_zenoh().unwrap());
    assert!(j.contains("17999"), "{j}");
    let bad = RuntimeConfig {
        zenoh_config: Some(dir.join("missing.json5")),
        ..RuntimeConfig::loopback("al5d")
    };
    assert!(matches!(bad.to_zenoh(), Err(RuntimeError::Config { .. })));
    assert!(matches!(
        RuntimeConfig::loopback("a/b").robot(),
        Err(RuntimeError::Name(_))
    ));
    std::fs::remove_dir_all(&dir).ok();
    init_tracing();
    init_tracing();
}

#[test]
fn the_deploy_configs_parse() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/zenoh");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "json5") {
            let cfg = RuntimeConfig {
                zenoh_config: Some(path.clone()),
                ..RuntimeConfig::loopback("al5d")
            };
            let j = format!("{}", cfg.to_zenoh().unwrap());
            assert!(j.contains("127.0.0.1"), "{}: {j}", path.display());
            n += 1;
        }
    }
    assert!(n >= 2);
}

#[test]
fn flags_parse_into_a_runtime_config() {
    use clap::Parser;
    #[derive(Parser)]
    struct Args {
        #[command(flatten)]
        rt: RuntimeConfig,
    }
    let a = Args::parse_from([
        "svc",
        "--robot",
        "arm-2",
        "--mode",
        "client",
        "--connect",
        "tcp/127.0.0.1:7448,tcp/127.0.0.1:7449",
    ]);
    assert_eq!(a.rt.robot, "arm-2");
    assert_eq!(a.rt.mode, Some(Mode::Client));
    assert_eq!(a.rt.connect.len(), 2);
    let j = format!("{}", a.rt.to_zenoh().unwrap());
    assert!(j.contains("7449") && j.contains("client"), "{j}");
    let d = Args::parse_from(["svc"]);
    assert_eq!(d.rt, RuntimeConfig::loopback("al5d"));
}

/// A stage that passes frames on under a new header, and counts its tasks.
struct Echo {
    tasks: u64,
}

/// A stage of checkpoint 7 (for the shell's model and frame checks).
struct Model7;

impl Stage for Model7 {
    const SERVICE: keys::Service = keys::VISION;
    type Ports = Pipe<Frame, Frame>;

    async fn ports(&mut self, node: &Node) -> anyhow::Result<Self::Ports> {
        let (input, output) = (keys::CAMERA_FRAME, keys::AUGMENTOR_FRAME);
        Ok(Pipe::every(node, input, output, Delivery::Reliable).await?)
    }

    fn model(&self) -> u64 {
        7
    }

    fn on_input(&mut self, _: Now, f: Frame) -> Result<Option<Frame>, Dropped> {
        Ok(Some(f))
    }
}

#[test]
fn the_shell_keeps_other_models_and_repeated_frames_from_the_stage() {
    let viz = Viz::open(
        &VizArgs {
            rerun: VizTarget::Off,
            ..VizArgs::default()
        },
        "vision",
    )
    .unwrap();
    let mut tracker = TaskTracker::new();
    let mut st = Model7;
    let now = Now {
        since_start: Duration::ZERO,
        wall_ns: 1,
    };
    let task = TaskMsg {
        header: Header {
            episode_id: 2,
            ..Header::new("driver")
        },
        task: "pick up the red bowl".parse().unwrap(),
    };
    let mut go = |f: Frame, tracker: &mut TaskTracker| {
        crate::stage::dispatch(&mut st, tracker, &viz, now, crate::stage::Event::Input(f))
    };
    crate::stage::dispatch(
        &mut Model7,
        &mut tracker,
        &viz,
        now,
        crate::stage::Event::Task(task.clone()),
    )
    .unwrap();
    let of = |frame: u64, model: u64| {
        let mut f = frame_of(2, frame);
        f.header.model = model;
        f
    };
    // Its own checkpoint's input and one of no checkpoint pass ...
    assert!(go(of(1, 7), &mut tracker).unwrap().is_some());
    assert!(go(of(2, 0), &mut tracker).unwrap().is_some());
    // ... another checkpoint's does not, nor a frame already taken or older.
    assert!(matches!(
        go(of(3, 8), &mut tracker),
        Err(Dropped::OtherModel { got: 8, mine: 7 })
    ));
    assert!(matches!(
        go(of(2, 7), &mut tracker),
        Err(Dropped::Duplicate { frame: 2, last: 2 })
    ));
    assert!(matches!(
        go(of(1, 7), &mut tracker),
        Err(Dropped::Duplicate { .. })
    ));
    assert!(go(of(3, 7), &mut tracker).unwrap().is_some());
    // Frame id 0 (none) always passes; a new episode starts the count again.
    assert!(go(of(0, 7), &mut tracker).unwrap().is_some());
    let next = TaskMsg {
        header: Header {
            episode_id: 3,
            ..Header::new("driver")
        },
        ..task
    };
    crate::stage::dispatch(
        &mut Model7,
        &mut tracker,
        &viz,
        now,
        crate::stage::Event::Task(next),
    )
    .unwrap();
    let mut f = of(1, 7);
    f.header.episode_id = 3;
    assert!(go(f, &mut tracker).unwrap().is_some());
    // The drops are counted where `asor status` shows them.
    let stats = Stats::default();
    Dropped::OtherModel { got: 8, mine: 7 }.count(&stats);
    Dropped::Duplicate { frame: 1, last: 1 }.count(&stats);
    Dropped::Duplicate { frame: 1, last: 1 }.count(&stats);
    let e = stats.extra();
    assert!(
        e.contains(&(crate::DROPPED_OTHER_MODEL.to_owned(), 1)),
        "{e:?}"
    );
    assert!(
        e.contains(&(crate::DROPPED_DUPLICATE.to_owned(), 2)),
        "{e:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_instance_id_is_the_origin_and_names_the_token() {
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let cfg = RuntimeConfig {
        listen: vec![ep],
        connect: vec!["none".into()],
        instance: Some("a1b2c3d4e5f60718293a4b5c6d7e8f90".into()),
        ..RuntimeConfig::loopback("inst")
    };
    let n = within("open", Node::open(&cfg, "motor")).await.unwrap();
    assert_eq!(n.origin().to_string(), "a1b2c3d4e5f60718293a4b5c6d7e8f90");
    let replies = n
        .session()
        .liveliness()
        .get(keys::alive_all(n.robot()))
        .await
        .unwrap();
    let r = within("the token", replies.recv_async()).await.unwrap();
    assert_eq!(
        keys::parse_alive(r.result().unwrap().key_expr().as_str()),
        Some(("motor", "a1b2c3d4e5f60718293a4b5c6d7e8f90"))
    );
    let bad = RuntimeConfig {
        instance: Some("0abc".into()),
        ..RuntimeConfig::loopback("inst")
    };
    assert!(bad.to_zenoh().is_err());
}

impl Stage for Echo {
    const SERVICE: keys::Service = keys::AUGMENTOR;
    type Ports = Pipe<Frame, Frame>;

    async fn ports(&mut self, node: &Node) -> anyhow::Result<Self::Ports> {
        let (input, output) = (keys::CAMERA_FRAME, keys::AUGMENTOR_FRAME);
        Ok(Pipe::every(node, input, output, Delivery::Reliable).await?)
    }

    fn on_task(&mut self, _: Now, _: u64, _: TaskSpec) -> Result<Option<Frame>, Dropped> {
        self.tasks += 1;
        Ok(None)
    }

    fn on_input(&mut self, now: Now, f: Frame) -> Result<Option<Frame>, Dropped> {
        assert!(now.wall_ns > 0);
        let header = Header {
            source: "echo".into(),
            ..f.header.clone()
        };
        Ok(Some(Frame { header, ..f }))
    }

    fn report(&self, stats: &Stats) {
        stats.set_extra("tasks", self.tasks);
    }
}

fn frame_of(episode_id: u64, frame_id: u64) -> Frame {
    Frame {
        header: Header {
            episode_id,
            frame_id,
            ..Header::new("camera")
        },
        width: 1,
        height: 1,
        rgb: vec![1, 2, 3],
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn serve_passes_only_the_current_episode_and_stops_on_shutdown() {
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let here = RuntimeConfig {
        listen: vec![ep.clone()],
        connect: vec!["none".into()],
        ..RuntimeConfig::loopback("serve")
    };
    let args = ServeArgs {
        bus: RuntimeConfig {
            listen: vec!["none".into()],
            connect: vec![ep],
            ..RuntimeConfig::loopback("serve")
        },
        viz: VizArgs {
            rerun: VizTarget::Off,
            ..VizArgs::default()
        },
    };
    let driver = within("open", Node::open(&here, "driver")).await.unwrap();
    let out = driver.subscriber(keys::AUGMENTOR_FRAME).await.unwrap();
    let health = driver
        .subscriber_at(keys::health_all(driver.robot()))
        .await
        .unwrap();
    let frames = driver
        .publisher(keys::CAMERA_FRAME, Delivery::Reliable)
        .await
        .unwrap();
    let tasks = driver
        .publisher(keys::TASK_SPEC, Delivery::Reliable)
        .await
        .unwrap();
    let (trigger, shutdown) = crate::shutdown();
    let served = tokio::spawn(async move { serve(Echo { tasks: 0 }, &args, shutdown).await });
    wait_matched(&frames).await;
    wait_matched(&tasks).await;
    // Before any task nothing passes; then only the task's episode does,
    // and a republished task is no new episode.
    frames.put(&frame_of(1, 1)).await.unwrap();
    let task = TaskMsg {
        header: Header {
            episode_id: 2,
            ..Header::new("driver")
        },
        task: "pick up the red bowl".parse().unwrap(),
    };
    tasks.put(&task).await.unwrap();
    tasks.put(&task).await.unwrap();
    frames.put(&frame_of(1, 2)).await.unwrap();
    frames.put(&frame_of(2, 3)).await.unwrap();
    let got = within("an echoed frame", out.recv()).await.unwrap();
    assert_eq!((got.header.episode_id, got.header.frame_id), (2, 3));
    assert_eq!(got.header.source, "echo");
    let h = within("a health report", async {
        loop {
            let h = health.recv().await.unwrap();
            if h.service == "augmentor" && h.counters.dropped_stale == 2 {
                break h;
            }
        }
    })
    .await;
    assert!(h.extra.contains(&("tasks".to_owned(), 1)), "{:?}", h.extra);
    trigger.fire();
    within("serve to stop", served).await.unwrap().unwrap();
}
