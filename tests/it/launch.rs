//! `asor up` / `down` / `status` against stand-in services
//! (`asor-fake-service`): real processes, a real router, deadlines.

use asor_tests::{asor, bin, eventually, free_port, run, scratch, wait_with_deadline};
use rerun::external::re_log_encoding::DecoderApp;
use rerun::log::{Chunk, LogMsg};
use std::collections::BTreeSet;
use std::path::Path;
use std::process::Stdio;
use std::time::Duration;

fn write_profile(dir: &Path, services: &[(&str, &[&str], f64)]) -> std::path::PathBuf {
    let fake = bin("asor-fake-service");
    let list: Vec<String> = services
        .iter()
        .map(|(name, args, ready)| {
            let mut a: Vec<String> = args.iter().map(|s| (*s).to_owned()).collect();
            if !a.iter().any(|s| s == "--service") {
                a.extend(["--service".to_owned(), (*name).to_owned()]);
            }
            format!(
                "{{ name: {name:?}, bin: {:?}, args: {a:?}, ready_timeout_s: {ready}, hang_timeout_s: 5 }}",
                fake.display().to_string()
            )
        })
        .collect();
    let text = format!(
        "{{ name: \"test\", robot: \"it{}\", router: \"tcp/127.0.0.1:7447\", plain_tcp: true, services: [{}] }}",
        std::process::id(),
        list.join(", ")
    );
    let path = dir.join("profile.json5");
    std::fs::write(&path, text).unwrap();
    path
}

fn entity_paths(rrd: &Path) -> BTreeSet<String> {
    let reader = std::io::BufReader::new(std::fs::File::open(rrd).unwrap());
    let mut paths = BTreeSet::new();
    for msg in DecoderApp::decode_lazy(reader) {
        if let LogMsg::ArrowMsg(_, arrow) = msg.unwrap() {
            let chunk = Chunk::from_arrow_msg(&arrow).unwrap();
            if !chunk.is_static() {
                paths.insert(chunk.entity_path().to_string());
            }
        }
    }
    paths
}

/// Whether `asor status` on `router` lists every one of `names` as alive.
fn status_shows(robot: &str, router: &str, names: &[&str]) -> bool {
    let o = run(
        asor(&[
            "status",
            "--robot",
            robot,
            "--connect",
            router,
            "--seconds",
            "0.5",
        ]),
        Duration::from_secs(30),
    );
    let t = String::from_utf8_lossy(&o.stdout).to_string();
    o.status.success()
        && names
            .iter()
            .all(|n| t.lines().any(|l| l.starts_with(n) && l.contains(" yes ")))
}

/// `asor up PROFILE` on `router` into `run_dir`, without Rerun, its output piped.
fn spawn_up(profile: &Path, router: &str, run_dir: &Path) -> std::process::Child {
    asor(&[
        "up",
        profile.to_str().unwrap(),
        "--router",
        router,
        "--run-dir",
        run_dir.to_str().unwrap(),
        "--rerun",
        "off",
    ])
    .stdout(Stdio::piped())
    .stderr(Stdio::piped())
    .spawn()
    .unwrap()
}

/// `asor down` of `robot` on `router`, waiting up to 30 s.
fn down(robot: &str, router: &str) -> std::process::Output {
    run(
        asor(&[
            "down",
            "--robot",
            robot,
            "--connect",
            router,
            "--wait",
            "30",
        ]),
        Duration::from_secs(60),
    )
}

/// Episodes end to end: the driver publishes each task until the stand-in
/// simulator reports it, prints the table, writes summary.json, passes the
/// simulator flags on, and merges every service's recording.
#[test]
fn up_runs_episodes_and_merges_the_recordings() {
    let dir = scratch("launch-episodes");
    let profile = write_profile(&dir, &[("sim", &["--sim"], 20.0), ("arm", &[], 20.0)]);
    let run_dir = dir.join("run");
    let router = format!("tcp/127.0.0.1:{}", free_port());
    let o = run(
        asor(&[
            "up",
            profile.to_str().unwrap(),
            "--router",
            &router,
            "--run-dir",
            run_dir.to_str().unwrap(),
            "--episodes",
            "2",
            "--task",
            "pick up the red bowl",
            "--clutter",
            "2-3",
            "--seed",
            "7",
        ]),
        Duration::from_secs(90),
    );
    let (stdout, stderr) = (
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr),
    );
    assert!(o.status.success(), "stdout: {stdout}\nstderr: {stderr}");
    assert!(stdout.contains("success 2/2"), "{stdout}");
    assert!(stdout.contains("over 6 frames"), "{stdout}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary["successes"], 2);
    assert_eq!(summary["rows"][1]["seed"], 7);
    assert_eq!(summary["latency"]["max_ms"], 3.0);
    let sim_log = std::fs::read_to_string(run_dir.join("logs/sim.log")).unwrap();
    assert!(
        sim_log.contains("--clutter 2-3") && sim_log.contains("--seed 7"),
        "{sim_log}"
    );
    assert!(
        sim_log.contains(&format!("--connect {router}")),
        "{sim_log}"
    );
    let paths = entity_paths(&run_dir.join("pipeline.rrd"));
    assert!(
        paths.contains("/fake/sim") && paths.contains("/fake/arm"),
        "{paths:?}"
    );
}

/// A crashing service is restarted; `asor status` sees both; `asor down`
/// stops the launcher, which kills a child that ignores SIGTERM.
#[test]
fn up_restarts_a_crash_and_stops_on_down() {
    let dir = scratch("launch-down");
    let marker = dir.join("crashed");
    let profile = write_profile(
        &dir,
        // The flaky one starts last, so its crash (300 ms after its token)
        // comes after start-up, where exits are restarted, not fatal.
        &[
            ("stubborn", &["--ignore-term"], 20.0),
            ("flaky", &["--crash-once", marker.to_str().unwrap()], 20.0),
        ],
    );
    let run_dir = dir.join("run");
    let port = free_port();
    let router = format!("tcp/127.0.0.1:{port}");
    let robot = format!("it{}", std::process::id());
    let child = spawn_up(&profile, &router, &run_dir);
    let log = run_dir.join("logs/flaky.log");
    let restarted = eventually(Duration::from_secs(60), || {
        std::fs::read_to_string(&log).is_ok_and(|t| t.matches("=== asor up: start").count() >= 2)
    });
    let status_ok = restarted
        && eventually(Duration::from_secs(30), || {
            status_shows(&robot, &router, &["flaky", "stubborn"])
        });
    let down = down(&robot, &router);
    let o = wait_with_deadline(child, Duration::from_secs(60));
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(restarted, "no restart; stderr: {stderr}");
    assert!(status_ok, "status never showed both; stderr: {stderr}");
    assert!(
        down.status.success(),
        "down: {}",
        String::from_utf8_lossy(&down.stderr)
    );
    assert!(o.status.success(), "{stderr}");
    assert!(stderr.contains("exited; restarting"), "{stderr}");
    assert!(
        stderr.contains("WARNING: plain TCP: no TLS, no authentication"),
        "plain TCP is announced: {stderr}"
    );
    assert!(stderr.contains("killing it"), "{stderr}");
}

/// A service that stays alive but is stuck on one event (busy in its
/// health reports) is killed after its `hang_timeout_s` and restarted.
#[test]
fn a_hung_service_is_killed_and_restarted() {
    let dir = scratch("launch-hang");
    let marker = dir.join("hung");
    let profile = write_profile(
        &dir,
        &[
            ("steady", &[], 20.0),
            (
                "stuck",
                &["--hang-once", "1", marker.to_str().unwrap()],
                20.0,
            ),
        ],
    );
    let run_dir = dir.join("run");
    let router = format!("tcp/127.0.0.1:{}", free_port());
    let robot = format!("it{}", std::process::id());
    let child = spawn_up(&profile, &router, &run_dir);
    let log = run_dir.join("logs/stuck.log");
    let restarted = eventually(Duration::from_secs(60), || {
        std::fs::read_to_string(&log).is_ok_and(|t| {
            t.contains("hanging on purpose") && t.matches("=== asor up: start").count() >= 2
        })
    });
    let up_again = restarted
        && eventually(Duration::from_secs(30), || {
            status_shows(&robot, &router, &["stuck", "steady"])
        });
    let down = down(&robot, &router);
    let o = wait_with_deadline(child, Duration::from_secs(60));
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(restarted, "the hung service was not restarted: {stderr}");
    assert!(up_again, "not alive again after the restart: {stderr}");
    assert!(down.status.success() && o.status.success(), "{stderr}");
    assert!(stderr.contains("hung: killing it"), "{stderr}");
    assert!(stderr.contains("busy on one event for"), "{stderr}");
    let steady = std::fs::read_to_string(run_dir.join("logs/steady.log")).unwrap();
    assert_eq!(
        steady.matches("=== asor up: start").count(),
        1,
        "only the hung one restarts"
    );
}

/// Pids of the live (not zombie) children of `parent`, from /proc.
fn children_of(parent: u32) -> Vec<u32> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
            continue;
        };
        // "pid (comm) state ppid ...": comm may hold spaces, so split after ')'.
        let Some(rest) = stat.rsplit_once(')').map(|(_, r)| r) else {
            continue;
        };
        let f: Vec<&str> = rest.split_whitespace().collect();
        if f.len() > 1 && f[1] == parent.to_string() && f[0] != "Z" {
            out.push(pid);
        }
    }
    out
}

fn alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| {
        s.rsplit_once(')')
            .is_some_and(|(_, r)| !r.trim_start().starts_with('Z'))
    })
}

/// `kill -9` of the launcher: every child ends within 2 s (each watches the
/// pipe the launcher holds), and a fresh `asor up` then starts cleanly.
#[test]
fn children_end_when_the_launcher_is_killed_and_a_fresh_up_starts() {
    let dir = scratch("launch-kill9");
    let profile = write_profile(&dir, &[("one", &[], 20.0), ("two", &[], 20.0)]);
    let port = free_port();
    let router = format!("tcp/127.0.0.1:{port}");
    let robot = format!("it{}", std::process::id());
    let up = |run_dir: &Path| spawn_up(&profile, &router, run_dir);
    let both_alive = || status_shows(&robot, &router, &["one", "two"]);
    let mut first = up(&dir.join("run1"));
    let launcher = first.id();
    assert!(eventually(Duration::from_secs(60), both_alive), "never up");
    let kids = children_of(launcher);
    assert_eq!(kids.len(), 2, "children of the launcher: {kids:?}");
    first.kill().unwrap();
    first.wait().unwrap();
    let t = std::time::Instant::now();
    let gone = eventually(Duration::from_secs(2), || !kids.iter().any(|&p| alive(p)));
    let left: Vec<u32> = kids.iter().copied().filter(|&p| alive(p)).collect();
    for &p in &left {
        let _ = std::process::Command::new("kill")
            .args(["-9", &p.to_string()])
            .status();
    }
    assert!(
        gone,
        "still running {:?} after the launcher's SIGKILL: {left:?}",
        t.elapsed()
    );
    // A fresh launch on the same router port and names.
    let second = up(&dir.join("run2"));
    let ok = eventually(Duration::from_secs(60), both_alive);
    let down = down(&robot, &router);
    let o = wait_with_deadline(second, Duration::from_secs(60));
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(ok, "the fresh launch never came up: {stderr}");
    assert!(down.status.success() && o.status.success(), "{stderr}");
}

/// A service that never declares its token fails the launch with its log.
#[test]
fn up_fails_clearly_when_a_service_is_never_alive() {
    let dir = scratch("launch-ready");
    // The stand-in joins as `other`, so `silent` is never alive.
    let profile = write_profile(&dir, &[("silent", &["--service", "other"], 1.0)]);
    let router = format!("tcp/127.0.0.1:{}", free_port());
    let run_dir = dir.join("run");
    let o = run(
        asor(&[
            "up",
            profile.to_str().unwrap(),
            "--router",
            &router,
            "--run-dir",
            run_dir.to_str().unwrap(),
        ]),
        Duration::from_secs(60),
    );
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        stderr.contains("service `silent` was not alive within 1 s"),
        "{stderr}"
    );
    assert!(
        stderr.contains("argv: "),
        "the log's tail is shown: {stderr}"
    );
}

/// Bad profiles and flags are refused before anything starts.
#[test]
fn up_refuses_a_bad_profile() {
    let dir = scratch("launch-bad");
    let p = dir.join("bad.json5");
    std::fs::write(
        &p,
        r#"{ name: "x", router: "tcp/127.0.0.1:7447", services: [{ name: "motor", bin: "asor-motr" }] }"#,
    )
    .unwrap();
    let o = run(asor(&["up", p.to_str().unwrap()]), Duration::from_secs(30));
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(stderr.contains("unknown bin \"asor-motr\""), "{stderr}");
    let shipped =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/profiles/single-host.json5");
    let o = run(
        asor(&["up", shipped.to_str().unwrap(), "--set", "nope.x=1"]),
        Duration::from_secs(30),
    );
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("no service `nope`"));
}
