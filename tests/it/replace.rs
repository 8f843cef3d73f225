//! `asor replace` on a running pipeline: real processes, episodes running,
//! the test watching the bus as an operator. Every wait is bounded.

use crate::pipeline::{Up, repo, rt};
use asor_proto::keys;
use asor_proto::{ArmState, Episode, Latent, MotorCommand, Origin};
use asor_runtime::{Node, Subscriber};
use asor_tests::{asor, run};
use std::collections::{BTreeMap, BTreeSet};
use std::time::Duration;

const OLD: &str = "models/asor-ea-cpu";
const NEW: &str = "models/no-attention-cpu";

/// Everything the test saw on the bus: commands with their publisher,
/// latents, arm states answering commands, and episode reports, each with
/// the order it came in.
#[derive(Default)]
struct Seen {
    commands: Vec<(usize, MotorCommand, Option<Origin>)>,
    latents: BTreeSet<(u64, u64, u64)>,
    states: Vec<(usize, ArmState)>,
    episodes: Vec<(usize, Episode)>,
    n: usize,
}

/// The test's subscriptions.
struct Subs {
    commands: Subscriber<MotorCommand>,
    latents: Subscriber<Latent>,
    states: Subscriber<ArmState>,
    episodes: Subscriber<Episode>,
}

/// Takes in what comes until `stop`.
async fn collect(subs: &Subs, seen: &mut Seen, stop: tokio::time::Instant) {
    loop {
        seen.n += 1;
        let n = seen.n;
        tokio::select! {
            c = subs.commands.recv_from() => {
                let (c, o) = c.unwrap();
                seen.commands.push((n, c, o));
            }
            l = subs.latents.recv() => {
                let l = l.unwrap();
                seen.latents.insert((l.header.episode_id, l.header.frame_id, l.header.model));
            }
            s = subs.states.recv() => {
                let s = s.unwrap();
                if s.latency_ns.is_some() {
                    seen.states.push((n, s));
                }
            }
            e = subs.episodes.recv() => seen.episodes.push((n, e.unwrap())),
            () = tokio::time::sleep_until(stop) => break,
        }
    }
}

/// While the pipeline runs episodes, `asor replace motor --set
/// checkpoint=NEW` starts the new checkpoint's attention, vision and motor
/// beside the old ones, hands the arm over and stops the old ones: the
/// episodes go on and keep being reported, no other process restarts, no
/// command of the old motor reaches the arm after the new one's first, no
/// frame goes through a mixed pair (every command's checkpoint id is its
/// latent's), `asor status` shows the new instances' checkpoint, and the
/// swap gap the bridge measured is reported.
#[test]
fn replace_swaps_the_checkpoint_while_episodes_run() {
    let up = Up::start(
        "replace-live",
        &[
            // More than run in the test's time: it stops the launcher.
            "--episodes",
            "1000",
            "--task",
            "push the red bowl from left to right",
            "--max-seconds",
            "20",
            "--rerun",
            "off",
            "--no-record",
            // The confidence gate's holds would slow the lockstep episodes
            // to one frame per lockstep timeout; the swap is the subject.
            "--set",
            "arm.confidence-frames=0",
        ],
    );
    let old_id = asor_runtime::model_id_of(&repo().join(OLD)).unwrap();
    let new_id = asor_runtime::model_id_of(&repo().join(NEW)).unwrap();
    assert_ne!(old_id, new_id);
    let certs = up.run_dir.join("certs");
    let rt = rt();
    let (seen, replace_out, status_out) = rt.block_on(async {
        let node = tokio::time::timeout(Duration::from_secs(30), Node::open(&up.bus(), "watch"))
            .await
            .expect("joining")
            .unwrap();
        let subs = Subs {
            commands: node.subscriber(keys::MOTOR_COMMAND).await.unwrap(),
            latents: node.subscriber(keys::VISION_LATENT).await.unwrap(),
            states: node.subscriber(keys::ARM_STATE).await.unwrap(),
            episodes: node.subscriber(keys::SIM_EPISODE).await.unwrap(),
        };
        let mut seen = Seen::default();
        // The old checkpoint drives the arm first.
        let t = tokio::time::Instant::now() + Duration::from_secs(180);
        while !seen.states.iter().any(|(_, s)| s.header.model == old_id) {
            assert!(tokio::time::Instant::now() < t, "the arm never moved");
            collect(&subs, &mut seen, tokio::time::Instant::now() + Duration::from_millis(200)).await;
        }
        let before = {
            let (router, certs_s) = (up.router.clone(), certs.to_str().unwrap().to_owned());
            tokio::task::spawn_blocking(move || status(&router, &certs_s)).await.unwrap()
        };
        let router = up.router.clone();
        let certs_s = certs.to_str().unwrap().to_owned();
        let replace = tokio::task::spawn_blocking(move || {
            let mut cmd = asor(&[
                "replace",
                "motor",
                "--set",
                &format!("checkpoint={NEW}"),
                "--connect",
                &router,
                "--tls-dir",
                &certs_s,
            ]);
            cmd.current_dir(repo());
            run(cmd, Duration::from_secs(240))
        });
        let mut replace = Box::pin(replace);
        let out = loop {
            tokio::select! {
                o = &mut replace => break o.unwrap(),
                () = collect(&subs, &mut seen, tokio::time::Instant::now() + Duration::from_millis(200)) => {}
            }
        };
        // Watch on for a while after the swap, then ask for the status.
        collect(&subs, &mut seen, tokio::time::Instant::now() + Duration::from_secs(8)).await;
        let router = up.router.clone();
        let certs_s = certs.to_str().unwrap().to_owned();
        let status = tokio::task::spawn_blocking(move || status(&router, &certs_s))
            .await
            .unwrap();
        let _ = node.close().await;
        (seen, out, (before, status))
    });
    let (before, status_out) = status_out;
    let stdout = String::from_utf8_lossy(&replace_out.stdout).into_owned();
    assert!(
        replace_out.status.success(),
        "asor replace failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&replace_out.stderr)
    );
    eprintln!("asor replace said:\n{stdout}");
    assert!(
        stdout.contains("attention, vision run the same checkpoint"),
        "{stdout}"
    );
    let gap_line = stdout
        .lines()
        .find(|l| l.starts_with("swap gap at the arm: ") && l.ends_with("new one's first"))
        .unwrap_or_else(|| panic!("no measured swap gap:\n{stdout}"));
    let gap_ms: u64 = gap_line["swap gap at the arm: ".len()..]
        .split(' ')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    assert!(gap_ms < 5_000, "{gap_line}");

    // The arm: the old checkpoint, then the new one, never back.
    let first_new = seen
        .states
        .iter()
        .position(|(_, s)| s.header.model == new_id)
        .expect("no arm state answered a command of the new checkpoint");
    assert!(
        seen.states[..first_new]
            .iter()
            .all(|(_, s)| s.header.model == old_id)
    );
    let after: Vec<u64> = seen.states[first_new..]
        .iter()
        .map(|(_, s)| s.header.model)
        .collect();
    assert!(
        after.iter().all(|&m| m == new_id),
        "an old command ran after the switch: {after:?}"
    );
    assert!(
        after.len() >= 5,
        "too few moves after the switch: {}",
        after.len()
    );
    // Episodes kept being reported after the switch.
    let at = seen.states[first_new].0;
    assert!(
        seen.episodes.iter().any(|(n, _)| *n > at),
        "no episode ended after the switch ({} before it)",
        seen.episodes.len()
    );
    // No mixed pair: every command comes from a latent of its own checkpoint.
    let mut by_origin: BTreeMap<Origin, BTreeSet<u64>> = BTreeMap::new();
    for (_, c, o) in &seen.commands {
        let h = &c.header;
        assert!(h.model == old_id || h.model == new_id, "{h:?}");
        assert!(
            seen.latents.contains(&(h.episode_id, h.frame_id, h.model)),
            "command of frame {} with model {:016x} has no latent of that model",
            h.frame_id,
            h.model
        );
        by_origin.entry(o.unwrap()).or_default().insert(h.model);
    }
    assert_eq!(by_origin.len(), 2, "two motors published: {by_origin:?}");
    assert!(
        by_origin.values().all(|m| m.len() == 1),
        "a motor changed checkpoint: {by_origin:?}"
    );

    let status = String::from_utf8_lossy(&status_out.stdout).into_owned();
    assert!(status_out.status.success(), "{status}");
    for s in ["attention", "vision", "motor"] {
        let row = status
            .lines()
            .find(|l| l.starts_with(s) && l.contains(" yes "))
            .unwrap_or_else(|| panic!("no live {s} in:\n{status}"));
        assert!(row.contains(&format!("checkpoint={NEW}")), "{row}");
        let rows = status.lines().filter(|l| l.starts_with(s)).count();
        assert_eq!(rows, 1, "the old {s} is still listed:\n{status}");
    }
    // No other process restarted: the same pids before and after.
    let before = String::from_utf8_lossy(&before.stdout).into_owned();
    for s in ["sim", "camera", "augmentor", "arm"] {
        assert_eq!(
            pid_of(&before, s),
            pid_of(&status, s),
            "{s} restarted:\n{before}\n{status}"
        );
        assert!(pid_of(&status, s).is_some(), "{s} has no pid in:\n{status}");
    }
    let arm = status.lines().find(|l| l.starts_with("arm")).unwrap();
    assert!(
        arm.contains("handovers=1") && arm.contains("dropped_second_motor=0"),
        "{arm}"
    );
    drop(up);
}

/// `asor status` of the test's pipeline.
fn status(router: &str, certs: &str) -> std::process::Output {
    run(
        asor(&[
            "status",
            "--connect",
            router,
            "--tls-dir",
            certs,
            "--seconds",
            "2",
        ]),
        Duration::from_secs(60),
    )
}

/// The pid a status table gives service `s` (its one live row).
fn pid_of(table: &str, s: &str) -> Option<String> {
    table
        .lines()
        .find(|l| l.split_whitespace().next() == Some(s))?
        .split_whitespace()
        .find_map(|w| w.strip_prefix("pid=").map(str::to_owned))
}

/// A request that cannot be done is refused with the reason, and the
/// pipeline runs on as it was.
#[test]
fn replace_refuses_a_bad_request_and_changes_nothing() {
    let up = Up::start("replace-bad", &["--rerun", "off", "--no-record"]);
    let certs = up.run_dir.join("certs");
    let certs = certs.to_str().unwrap();
    let ask = |args: &[&str]| {
        let mut a = vec!["replace"];
        a.extend_from_slice(args);
        a.extend_from_slice(&["--connect", &up.router, "--tls-dir", certs, "--wait", "120"]);
        let mut cmd = asor(&a);
        cmd.current_dir(repo());
        run(cmd, Duration::from_secs(150))
    };
    // A service no launcher runs: the launcher says it runs none of it.
    let o = ask(&["planner"]);
    let text = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(!o.status.success());
    assert!(text.contains("runs none of planner"), "{text}");
    // Wait for the pipeline (the launcher plans only once it runs); one
    // of its services with one it does not run is refused with the reason.
    let t = std::time::Instant::now();
    let o = loop {
        let o = ask(&["motor", "planner"]);
        let text = String::from_utf8_lossy(&o.stdout).into_owned();
        if !text.contains("still starting") || t.elapsed() > Duration::from_secs(120) {
            break o;
        }
        std::thread::sleep(Duration::from_millis(500));
    };
    let text = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(!o.status.success());
    assert!(text.contains("no service `planner`"), "{text}");
    let o = ask(&["motor", "--set", "checkpoint=models/none-such"]);
    let text = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(!o.status.success());
    assert!(
        text.contains("exited during start-up") && text.contains("the old instances run on"),
        "{text}"
    );
    drop(up);
}
