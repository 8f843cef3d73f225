//! The two-host profiles for real: two network namespaces joined by a veth
//! pair, the robot host (sim, camera, arm bridge, its router) in one and the
//! compute host (augmentor, attention, vision, motor, its router dialling the
//! robot's) in the other. Episodes run across the link; then the link is cut
//! (the arm bridge must hold on its watchdog) and restored (commands must
//! flow again, with no service restarted).
//!
//! The test joins the robot host's bus as a client through a copy of this
//! test binary started inside the robot namespace (`bus_watcher`), which
//! drives the episodes and prints what the arm does, one line per event.
//! Every address is inside the namespaces the test creates (10.203.0.1/24 and
//! 10.203.0.2/24 on the veth pair, loopback in each); a guard deletes them,
//! also when the test fails. Without root or `ip`, the test says so and
//! returns.

use asor_proto::keys;
use asor_proto::{Header, TaskMsg, WatchdogState};
use asor_runtime::{Delivery, Mode, Node, RuntimeConfig};
use asor_tests::{asor_bin, eventually, scratch};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant, SystemTime};

const ROBOT_ADDR: &str = "10.203.0.1";
const COMPUTE_ADDR: &str = "10.203.0.2";
/// Both launchers host their router here, each in its own namespace.
const LOCAL_ROUTER: &str = "tcp/127.0.0.1:7447";
/// The deployment's certificates (`asor certs init`), made by the test:
/// both hosts' launchers, `asor status` and the watcher use them.
static CERTS: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
const ROBOT: &str = "al5d";
const TASK: &str = "push the red bowl from left to right";
const EPISODES: u64 = 2;
/// The watcher's switch: set, `bus_watcher` runs; unset, it returns at once.
const WATCHER_ENV: &str = "ASOR_TWOHOST_WATCHER";
const NS_PREFIX: &str = "asor-it2h-";
/// Longer than Zenoh's 10 s lease, so the routers drop the link and the
/// compute router has to dial again.
const CUT: Duration = Duration::from_secs(13);

const ROBOT_SERVICES: [&str; 3] = ["sim", "camera", "arm"];
const COMPUTE_SERVICES: [&str; 4] = ["augmentor", "attention", "vision", "motor"];

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

fn ip(args: &[&str]) -> Result<(), String> {
    let o = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("running ip: {e}"))?;
    if o.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&o.stderr).trim()
        ))
    }
}

/// The two namespaces and the veth pair between them; deleted on drop
/// (deleting a namespace deletes the veth end inside it).
struct Net {
    robot: String,
    compute: String,
}

impl Net {
    /// Why the namespaces cannot be made, if they cannot.
    fn create() -> Result<Net, String> {
        let uid = Command::new("id")
            .arg("-u")
            .output()
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_owned())
            .unwrap_or_default();
        if uid != "0" {
            return Err(format!(
                "not root (uid {uid:?}): network namespaces need CAP_SYS_ADMIN"
            ));
        }
        if Command::new("ip").arg("-V").output().is_err() {
            return Err("no `ip` (iproute2) on PATH".into());
        }
        remove_stale_namespaces();
        let pid = std::process::id();
        let net = Net {
            robot: format!("{NS_PREFIX}{pid}-r"),
            compute: format!("{NS_PREFIX}{pid}-c"),
        };
        ip(&["netns", "add", &net.robot])?;
        ip(&["netns", "add", &net.compute])?;
        let (r, c) = (net.robot.as_str(), net.compute.as_str());
        let (ra, ca) = (format!("{ROBOT_ADDR}/24"), format!("{COMPUTE_ADDR}/24"));
        // The pair is made inside the robot namespace with its peer end
        // straight in the compute one: nothing appears in the host's.
        for args in [
            vec![
                "netns", "exec", r, "ip", "link", "add", "veth-r", "type", "veth", "peer", "name",
                "veth-c", "netns", c,
            ],
            vec!["-n", r, "addr", "add", &ra, "dev", "veth-r"],
            vec!["-n", c, "addr", "add", &ca, "dev", "veth-c"],
            vec!["-n", r, "link", "set", "lo", "up"],
            vec!["-n", c, "link", "set", "lo", "up"],
            vec!["-n", r, "link", "set", "veth-r", "up"],
            vec!["-n", c, "link", "set", "veth-c", "up"],
        ] {
            ip(&args)?;
        }
        Ok(net)
    }

    /// Takes the robot end of the link down or up.
    fn link(&self, up: bool) {
        ip(&[
            "-n",
            &self.robot,
            "link",
            "set",
            "veth-r",
            if up { "up" } else { "down" },
        ])
        .unwrap();
    }

    /// `program args…` inside namespace `ns`.
    fn exec(ns: &str, program: &Path, args: &[&str]) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", ns])
            .arg(program)
            .args(args)
            .current_dir(repo());
        c
    }
}

impl Drop for Net {
    fn drop(&mut self) {
        for ns in [&self.robot, &self.compute] {
            if let Err(e) = ip(&["netns", "del", ns]) {
                eprintln!("twohost: cleaning up: {e}");
            }
        }
    }
}

/// Namespaces of earlier runs whose test process is gone (killed before its
/// guard ran).
fn remove_stale_namespaces() {
    let Ok(o) = Command::new("ip").args(["netns", "list"]).output() else {
        return;
    };
    for line in String::from_utf8_lossy(&o.stdout).lines() {
        let name = line.split_whitespace().next().unwrap_or_default();
        let Some(pid) = name
            .strip_prefix(NS_PREFIX)
            .and_then(|r| r.split('-').next())
        else {
            continue;
        };
        if !Path::new("/proc").join(pid).exists() {
            let _ = ip(&["netns", "del", name]);
        }
    }
}

/// A process of the test (a launcher, the watcher): SIGTERM on drop, so a
/// launcher stops its services, then SIGKILL after a grace period.
struct Proc {
    name: &'static str,
    child: Child,
}

impl Proc {
    fn running(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if !self.running() {
            return;
        }
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let stopped = eventually(Duration::from_secs(20), || {
            matches!(self.child.try_wait(), Ok(Some(_)))
        });
        if !stopped {
            eprintln!("twohost: {} did not stop; killing it", self.name);
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// `asor up PROFILE` in namespace `ns`, its output in `dir/{name}.out`.
fn launcher(name: &'static str, ns: &str, dir: &Path, args: &[&str]) -> Proc {
    let out = std::fs::File::create(dir.join(format!("{name}.out"))).unwrap();
    let child = Net::exec(ns, &asor_bin(), args)
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(out.try_clone().unwrap())
        .stderr(out)
        .spawn()
        .expect("spawning asor up");
    Proc { name, child }
}

/// `asor status` on one host's router: the services listed as alive.
fn alive_on(ns: &str) -> (Vec<String>, String) {
    let o = Net::exec(
        ns,
        &asor_bin(),
        &[
            "status",
            "--mode",
            "client",
            "--connect",
            LOCAL_ROUTER,
            "--robot",
            ROBOT,
            "--seconds",
            "1.5",
        ],
    )
    .env("RUST_LOG", "warn")
    .env("ASOR_TLS_DIR", CERTS.get().expect("certificates made"))
    .output()
    .unwrap();
    let text = String::from_utf8_lossy(&o.stdout).into_owned();
    let alive = text
        .lines()
        .filter_map(|l| {
            let mut w = l.split_whitespace();
            // service, instance, alive, ...
            let (name, _instance, yes) = (w.next()?, w.next()?, w.next()?);
            (yes == "yes").then(|| name.to_owned())
        })
        .collect();
    (alive, text)
}

fn all_services_on(ns: &str) -> Result<String, String> {
    let (alive, text) = alive_on(ns);
    let missing: Vec<&str> = ROBOT_SERVICES
        .iter()
        .chain(&COMPUTE_SERVICES)
        .copied()
        .filter(|s| !alive.iter().any(|a| a == s))
        .collect();
    if missing.is_empty() {
        Ok(text)
    } else {
        Err(format!("missing {missing:?} in:\n{text}"))
    }
}

/// One line of the watcher, with the time it arrived here.
#[derive(Debug, Clone)]
enum Event {
    /// An executed command (an arm state with a latency).
    Command,
    /// The watchdog's state changed.
    Watchdog(String),
    /// The simulator ended an episode: id, outcome, frames, start and
    /// closest distance to the target.
    Episode {
        id: u64,
        outcome: String,
        frames: u64,
        start_m: f64,
        min_m: f64,
    },
}

fn parse_event(line: &str) -> Option<Event> {
    let w: Vec<&str> = line.strip_prefix("@twohost ")?.split(' ').collect();
    match w[..] {
        ["command"] => Some(Event::Command),
        ["watchdog", s] => Some(Event::Watchdog(s.to_owned())),
        ["episode", id, outcome, frames, start_m, min_m] => Some(Event::Episode {
            id: id.parse().ok()?,
            outcome: outcome.to_owned(),
            frames: frames.parse().ok()?,
            start_m: start_m.parse().ok()?,
            min_m: min_m.parse().ok()?,
        }),
        _ => None,
    }
}

/// The watcher's events as they arrive.
struct Events {
    rx: mpsc::Receiver<(Instant, Event)>,
    seen: Vec<(Instant, Event)>,
}

impl Events {
    /// The time of the next event that `want` accepts, within `d`.
    fn wait_for(&mut self, d: Duration, want: impl FnMut(&Event) -> bool) -> Option<Instant> {
        self.wait_after(Instant::now() - Duration::from_secs(3600), d, want)
    }

    /// Like [`Events::wait_for`], for events that arrived at `after` or later.
    fn wait_after(
        &mut self,
        after: Instant,
        d: Duration,
        mut want: impl FnMut(&Event) -> bool,
    ) -> Option<Instant> {
        let end = Instant::now() + d;
        loop {
            let left = end.checked_duration_since(Instant::now())?;
            let (t, e) = self.rx.recv_timeout(left).ok()?;
            self.seen.push((t, e.clone()));
            if t >= after && want(&e) {
                return Some(t);
            }
        }
    }

    fn since(&self, t: Instant) -> impl Iterator<Item = &Event> {
        self.seen
            .iter()
            .filter(move |(at, _)| *at >= t)
            .map(|(_, e)| e)
    }
}

fn read_file(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_default()
}

/// Every log of a run directory and the launcher's output, for failures.
fn logs(dir: &Path) -> String {
    let mut s = String::new();
    for side in ["robot", "compute"] {
        s += &format!(
            "--- {side} launcher:\n{}\n",
            read_file(&dir.join(format!("{side}.out")))
        );
        if let Ok(rd) = std::fs::read_dir(dir.join(side).join("logs")) {
            for e in rd.flatten() {
                let t = read_file(&e.path());
                let tail: Vec<&str> = t.lines().rev().take(15).collect();
                s += &format!("--- {}:\n", e.path().display());
                for l in tail.into_iter().rev() {
                    s += l;
                    s.push('\n');
                }
            }
        }
    }
    s
}

/// Episodes across the veth link, a cut (the arm holds), a restore (the
/// commands flow again), every service still its first start.
#[test]
fn twohost_profiles_run_episodes_across_a_link_and_survive_a_cut() {
    // Build (or find) the binaries before the namespaces exist.
    asor_tests::build_bins();
    let net = match Net::create() {
        Ok(n) => n,
        Err(why) => {
            eprintln!("SKIPPED twohost: cannot create network namespaces: {why}");
            return;
        }
    };
    let t_start = Instant::now();
    let dir = scratch("twohost");
    let robot_run = dir.join("robot");
    let compute_run = dir.join("compute");
    let robot_profile = repo().join("deploy/profiles/two-host/robot.json5");
    let compute_profile = repo().join("deploy/profiles/two-host/compute.json5");
    let listen = format!("tcp/{ROBOT_ADDR}:7447");
    // One CA for both hosts; the robot's router certificate names the
    // address the compute host dials.
    let certs = dir.join("certs");
    let o = asor_tests::run(
        asor_tests::asor(&[
            "certs",
            "init",
            certs.to_str().unwrap(),
            "--host",
            &format!("robot={ROBOT_ADDR}"),
            "--host",
            "compute",
        ]),
        Duration::from_secs(30),
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let _ = CERTS.set(certs.clone());

    // The compute host first: its router keeps dialling until the robot's listens.
    let mut compute = launcher(
        "compute",
        &net.compute,
        &dir,
        &[
            "up",
            compute_profile.to_str().unwrap(),
            "--router-connect",
            &listen,
            "--tls",
            certs.to_str().unwrap(),
            "--run-dir",
            compute_run.to_str().unwrap(),
            "--rerun",
            "off",
        ],
    );
    let mut robot = launcher(
        "robot",
        &net.robot,
        &dir,
        &[
            "up",
            robot_profile.to_str().unwrap(),
            "--router-listen",
            &listen,
            "--tls",
            certs.to_str().unwrap(),
            "--run-dir",
            robot_run.to_str().unwrap(),
            "--rerun",
            "off",
            "--clutter",
            "2-3",
            "--seed",
            "1",
            "--max-seconds",
            "8",
        ],
    );

    // `asor status` on either host lists the services of both.
    let mut last = String::new();
    let both = eventually(Duration::from_secs(240), || {
        assert!(robot.running(), "robot launcher exited:\n{}", logs(&dir));
        assert!(
            compute.running(),
            "compute launcher exited:\n{}",
            logs(&dir)
        );
        match all_services_on(&net.robot).and_then(|_| all_services_on(&net.compute)) {
            Ok(_) => true,
            Err(e) => {
                last = e;
                std::thread::sleep(Duration::from_millis(500));
                false
            }
        }
    });
    assert!(
        both,
        "status never listed both hosts: {last}\n{}",
        logs(&dir)
    );
    let status_robot = all_services_on(&net.robot).unwrap();
    let status_compute = all_services_on(&net.compute).unwrap();
    eprintln!(
        "twohost: every service alive on both hosts after {:.1} s\nrobot host:\n{status_robot}compute host:\n{status_compute}",
        t_start.elapsed().as_secs_f64()
    );

    // The watcher inside the robot namespace drives the episodes.
    // This very executable, even if a rebuild has replaced the file since.
    let exe = PathBuf::from(format!("/proc/{}/exe", std::process::id()));
    let mut watcher_child = Net::exec(
        &net.robot,
        &exe,
        &[
            "twohost::bus_watcher",
            "--exact",
            "--ignored",
            "--nocapture",
            "--test-threads=1",
        ],
    )
    .env(WATCHER_ENV, "1")
    .env("ASOR_TLS_DIR", &certs)
    .env("RUST_LOG", "warn")
    .stdin(Stdio::null())
    .stdout(Stdio::piped())
    .stderr(Stdio::inherit())
    .spawn()
    .unwrap();
    let stdout = watcher_child.stdout.take().unwrap();
    let mut watcher = Proc {
        name: "watcher",
        child: watcher_child,
    };
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines() {
            let Ok(line) = line else { break };
            if let Some(e) = parse_event(&line) {
                let _ = tx.send((Instant::now(), e));
            }
        }
    });
    let mut events = Events {
        rx,
        seen: Vec::new(),
    };

    // Episodes across the link.
    let t_episodes = Instant::now();
    let mut rows = Vec::new();
    for k in 1..=EPISODES {
        let got = events.wait_for(
            Duration::from_secs(240),
            |e| matches!(e, Event::Episode { id, .. } if *id == k),
        );
        assert!(
            got.is_some(),
            "episode {k} never ended (watcher running: {})\n{}",
            watcher.running(),
            logs(&dir)
        );
        rows.push(events.seen.last().unwrap().1.clone());
        eprintln!(
            "twohost: episode {k} ended {:.1} s after the watcher started",
            t_episodes.elapsed().as_secs_f64()
        );
    }
    let episodes_s = t_episodes.elapsed().as_secs_f64();
    let commands = events
        .seen
        .iter()
        .filter(|(_, e)| matches!(e, Event::Command))
        .count();
    let mut successes = 0;
    for r in &rows {
        let Event::Episode {
            id,
            outcome,
            frames,
            start_m,
            min_m,
        } = r
        else {
            unreachable!()
        };
        eprintln!(
            "twohost: episode {id}: {outcome}, {frames} frames, {start_m:.3} m -> closest {min_m:.3} m"
        );
        successes += usize::from(outcome == "success");
        assert!(*frames >= 3, "episode {id} saw {frames} frames");
        assert!(
            *min_m < start_m - 0.02,
            "episode {id}: the arm did not move toward the target ({start_m} m, closest {min_m} m)"
        );
    }
    assert!(commands > 0, "no command crossed the link");

    // Commands flow now (episode 3 runs); cut the link.
    assert!(
        events
            .wait_for(Duration::from_secs(60), |e| matches!(e, Event::Command))
            .is_some(),
        "no command after the episodes\n{}",
        logs(&dir)
    );
    let t_cut = Instant::now();
    net.link(false);
    let held = events.wait_after(
        t_cut,
        Duration::from_secs(10),
        |e| matches!(e, Event::Watchdog(s) if s == "holding"),
    );
    let Some(held) = held else {
        net.link(true);
        panic!(
            "the arm did not hold within 10 s of the cut\n{}",
            logs(&dir)
        );
    };
    let hold_after = held - t_cut;
    // Keep it cut past the lease; nothing may be executed meanwhile.
    let restore_at = t_cut + CUT;
    let during = events.wait_after(
        held,
        restore_at.saturating_duration_since(Instant::now()),
        |e| matches!(e, Event::Command),
    );
    assert!(
        during.is_none(),
        "a command was executed while the link was cut"
    );
    let t_restore = Instant::now();
    net.link(true);
    let flowing = events.wait_after(t_restore, Duration::from_secs(60), |e| {
        matches!(e, Event::Command)
    });
    let Some(flowing) = flowing else {
        panic!(
            "no command within 60 s of restoring the link\n{}",
            logs(&dir)
        );
    };
    let flow_after = flowing - t_restore;
    let running = events.wait_for(
        Duration::from_secs(10),
        |e| matches!(e, Event::Watchdog(s) if s == "running"),
    );
    let resumed = running.is_some()
        || events
            .since(t_restore)
            .any(|e| matches!(e, Event::Watchdog(s) if s == "running"));
    assert!(resumed, "the watchdog never ran again after the restore");
    // Both hosts see each other again.
    let again = eventually(Duration::from_secs(60), || {
        all_services_on(&net.robot).is_ok() && all_services_on(&net.compute).is_ok()
    });
    assert!(
        again,
        "status lost a host after the restore\n{}",
        logs(&dir)
    );

    // No service was restarted, and no peer chased another host's loopback.
    assert!(robot.running() && compute.running(), "{}", logs(&dir));
    for (run, services) in [
        (&robot_run, &ROBOT_SERVICES[..]),
        (&compute_run, &COMPUTE_SERVICES[..]),
    ] {
        for s in services {
            let log = read_file(&run.join("logs").join(format!("{s}.log")));
            assert_eq!(
                log.matches("=== asor up: start").count(),
                1,
                "service {s} was started more than once:\n{log}"
            );
            assert!(
                !log.contains("scouted peer"),
                "service {s} chased a scouted peer:\n{log}"
            );
        }
    }
    drop(watcher);
    eprintln!(
        "twohost: {EPISODES} episodes across the link in {episodes_s:.1} s ({successes} successes, {commands} commands); \
         cut: held after {:.2} s; restored after {:.0} s cut: commands again after {:.2} s; total {:.1} s",
        hold_after.as_secs_f64(),
        CUT.as_secs_f64(),
        flow_after.as_secs_f64(),
        t_start.elapsed().as_secs_f64()
    );
    drop(robot);
    drop(compute);
    drop(net);
}

fn unix_ns() -> u64 {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// Not a test by itself: the bus side of the test above, started by it
/// inside the robot namespace (with `ASOR_TWOHOST_WATCHER` set). A client of
/// the robot host's router that publishes the task of episode 1, 2, … (each
/// republished every second until the simulator ends it) and prints one
/// `@twohost …` line per executed command, watchdog change and episode.
#[test]
#[ignore = "started by twohost_profiles_run_episodes_across_a_link_and_survive_a_cut"]
fn bus_watcher() {
    if std::env::var_os(WATCHER_ENV).is_none() {
        return;
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let bus = RuntimeConfig {
            mode: Some(Mode::Client),
            connect: vec![LOCAL_ROUTER.to_owned()],
            tls_dir: std::env::var_os("ASOR_TLS_DIR").map(PathBuf::from),
            tls_identity: Some("operator".to_owned()),
            ..RuntimeConfig::loopback(ROBOT)
        };
        let node = Node::open(&bus, "it-watch").await.unwrap();
        let tasks = node
            .publisher(keys::TASK_SPEC, Delivery::Reliable)
            .await
            .unwrap();
        let episodes = node.subscriber(keys::SIM_EPISODE).await.unwrap();
        let states = node.subscriber(keys::ARM_STATE).await.unwrap();
        let mut episode = 1;
        let mut watchdog = None;
        let mut tick = tokio::time::interval(Duration::from_secs(1));
        loop {
            tokio::select! {
                _ = tick.tick() => {
                    let msg = TaskMsg {
                        header: Header {
                            episode_id: episode,
                            capture_ns: unix_ns(),
                            ..node.header(tasks.next_seq())
                        },
                        task: TASK.parse().unwrap(),
                    };
                    tasks.put(&msg).await.unwrap();
                }
                s = states.recv() => {
                    let s = s.unwrap();
                    if s.latency_ns.is_some() {
                        println!("@twohost command");
                    }
                    if watchdog != Some(s.watchdog) {
                        watchdog = Some(s.watchdog);
                        let name = match s.watchdog {
                            WatchdogState::Waiting => "waiting",
                            WatchdogState::Running => "running",
                            WatchdogState::Holding => "holding",
                        };
                        println!("@twohost watchdog {name}");
                    }
                }
                e = episodes.recv() => {
                    let e = e.unwrap();
                    if e.header.episode_id == episode {
                        println!(
                            "@twohost episode {} {} {} {} {}",
                            episode,
                            e.outcome.name().replace(' ', "_"),
                            e.frames,
                            e.start_distance_m,
                            e.min_distance_m
                        );
                        episode += 1;
                        tick.reset_immediately();
                    }
                }
            }
        }
    });
}
