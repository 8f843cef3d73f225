//! Deny by default: `asor up` with TLS hosts a router that speaks mutual
//! TLS only and enforces who may publish what, by certificate name. The
//! real motor's commands reach the serial line; a session with another
//! service's certificate, one with a certificate of another CA and one
//! without TLS publish well-formed commands, raw SSC-32 lines, a task and
//! a stop request: none reaches the line, the bridge or the launcher, and
//! the router counts the refusals. Every wait is bounded.

use crate::armgate::{
    EPISODE, ROGUE_BASE, base_pulses, command, drive_task, extra, health_until, legitimate_motor,
    motor_publisher, runtime, within,
};
use asor_proto::keys::{self, Name};
use asor_proto::*;
use asor_runtime::{Delivery, Mode, Node, RuntimeConfig, wall_ns};
use asor_tests::{asor, free_port, run, scratch};
use std::path::Path;
use std::process::Child;
use std::sync::{Arc, Mutex};
use std::time::Duration;

const ROBOT: &str = "secure";

/// `asor up`, killed when dropped (its children follow: they watch its pipe).
struct Up(Child);

impl Drop for Up {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn certs(dir: &Path) {
    let o = run(
        asor(&["certs", "init", dir.to_str().unwrap()]),
        Duration::from_secs(30),
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// A client session of the router at `port` presenting `identity` from
/// `dir`, or plain TCP without a directory. `None` if it cannot join.
async fn session(port: u16, tls: Option<(&Path, &str)>, service: &str) -> Option<Node> {
    let cfg = RuntimeConfig {
        mode: Some(Mode::Client),
        connect: vec![format!("tcp/127.0.0.1:{port}")],
        tls_dir: tls.map(|(d, _)| d.to_owned()),
        tls_identity: tls.map(|(_, who)| who.to_owned()),
        ..RuntimeConfig::loopback(ROBOT)
    };
    tokio::time::timeout(Duration::from_secs(20), Node::open(&cfg, service))
        .await
        .ok()
        .and_then(Result::ok)
}

/// Publishes for 1.5 s what a rogue would: fresh commands of the current
/// episode, raw SSC-32 lines, another task, a stop request.
async fn rogue(node: &Node) {
    let robot = node.robot().clone();
    let cmds = node
        .publisher(keys::MOTOR_COMMAND, Delivery::Reliable)
        .await
        .unwrap();
    let raw = node.raw_publisher(keys::arm_serial(&robot)).await.unwrap();
    let task = node
        .publisher(keys::TASK_SPEC, Delivery::Reliable)
        .await
        .unwrap();
    let down = node
        .raw_publisher(keys::launcher_down(&robot))
        .await
        .unwrap();
    for i in 0..15u64 {
        let _ = cmds
            .put(&command(1_000_000 + i, wall_ns(), EPISODE, ROGUE_BASE))
            .await;
        let _ = raw.put(b"#0P1200 T100\r").await;
        let t = TaskMsg {
            header: Header {
                episode_id: 99,
                ..Header::new("rogue")
            },
            task: "push the white plate from left to right".parse().unwrap(),
        };
        let _ = task.put(&t).await;
        let _ = down.put(&[]).await;
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// The latest health report of `service`.
async fn health_of(node: &Node, service: &str) -> Health {
    let sub = node
        .subscriber_at(keys::health_all(node.robot()))
        .await
        .unwrap();
    within(
        &format!("a health report of {service}"),
        Duration::from_secs(15),
        async {
            loop {
                let h = sub.recv().await.unwrap();
                if h.service == service {
                    return h;
                }
            }
        },
    )
    .await
}

#[test]
fn only_certified_identities_move_task_or_stop_the_arm() {
    let dir = scratch("secure");
    let (ours, foreign) = (dir.join("certs"), dir.join("foreign"));
    certs(&ours);
    certs(&foreign);
    let port = free_port();
    let profile = dir.join("p.json5");
    std::fs::write(
        &profile,
        format!(
            "{{ name: \"secure\", robot: \"{ROBOT}\", router: \"tcp/127.0.0.1:{port}\", tls: {:?}, services: [ \
             {{ name: \"arm\", bin: \"asor-arm-bridge\", args: [\"--backend\", \"sim\", \"--watchdog-ms\", \"500\"] }} ] }}",
            ours.display().to_string()
        ),
    )
    .unwrap();
    let log = std::fs::File::create(dir.join("up.log")).unwrap();
    let mut up = Up(asor(&["up", profile.to_str().unwrap()])
        .args([
            "--run-dir",
            dir.join("run").to_str().unwrap(),
            "--rerun",
            "off",
        ])
        .stdout(log.try_clone().unwrap())
        .stderr(log)
        .spawn()
        .expect("spawning asor up"));
    runtime().block_on(async {
        // The operator watches the line, the task and the stop key.
        let op = within("the operator joins", Duration::from_secs(40), async {
            loop {
                if let Some(n) = session(port, Some((&ours, "operator")), "watch").await {
                    return n;
                }
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
        })
        .await;
        let robot = Name::new(ROBOT).unwrap();
        let serial = op.raw_subscriber(keys::arm_serial(&robot)).await.unwrap();
        let pulses = Arc::new(Mutex::new(Vec::new()));
        let reader = {
            let pulses = pulses.clone();
            tokio::spawn(async move {
                while let Ok(bytes) = serial.recv().await {
                    pulses.lock().unwrap().extend(base_pulses(&bytes));
                }
            })
        };
        let tasks = op.subscriber(keys::TASK_SPEC).await.unwrap();
        let downs = op
            .raw_subscriber(keys::launcher_down(&robot))
            .await
            .unwrap();
        within(
            "the bridge is up",
            Duration::from_secs(30),
            health_until(&op, "the bridge reports", |_| true),
        )
        .await;
        let driver = drive_task(&op).await;

        // The real motor, with the motor's certificate, runs the arm.
        let m = session(port, Some((&ours, "motor")), "motor")
            .await
            .expect("the motor joins");
        let p = Arc::new(motor_publisher(&m).await);
        let motor = legitimate_motor(p, 1);
        let h = health_until(&op, "the motor's commands run", |h| {
            extra(h, "executed").unwrap_or(0) >= 3
        })
        .await;
        assert!(
            pulses.lock().unwrap().contains(&1520),
            "the motor's moves reach the line: {h:?}"
        );
        motor.abort();
        let _ = motor.await;
        let _ = m.close().await;
        tokio::time::sleep(Duration::from_millis(300)).await;
        let before = health_until(&op, "a report after the motor stopped", |_| true).await;
        let denied_before = extra(&health_of(&op, "launcher").await, "acl_denied").unwrap();

        // Another service's certificate: joins, but may not say any of it.
        let cam = session(port, Some((&ours, "camera")), "motor")
            .await
            .expect("the camera certificate joins");
        rogue(&cam).await;
        // A motor certificate of another CA, and plain TCP: no link at all.
        for (who, tls) in [
            ("foreign motor", Some((foreign.as_path(), "motor"))),
            ("plain TCP", None),
        ] {
            if let Some(n) = session(port, tls, "motor").await {
                rogue(&n).await;
                let alive = n
                    .session()
                    .liveliness()
                    .get(keys::alive_all(&robot))
                    .await
                    .unwrap();
                let mut seen = 0;
                while let Ok(Ok(_)) =
                    tokio::time::timeout(Duration::from_secs(2), alive.recv_async()).await
                {
                    seen += 1;
                }
                assert_eq!(
                    seen, 0,
                    "{who}: a session without a valid certificate sees the bus"
                );
            }
        }
        tokio::time::sleep(Duration::from_millis(500)).await;

        let after = health_until(&op, "a report after the rogues", |_| true).await;
        for counter in [
            "executed",
            "dropped_replayed",
            "dropped_stale_capture",
            "dropped_other_episode",
            "second_motor_holds",
        ] {
            assert_eq!(
                extra(&after, counter),
                extra(&before, counter),
                "{counter}: {after:?}"
            );
        }
        let rogue_pulses: Vec<u32> = pulses
            .lock()
            .unwrap()
            .iter()
            .copied()
            .filter(|&p| p == 1200)
            .collect();
        assert!(
            rogue_pulses.is_empty(),
            "rogue lines on the serial line: {rogue_pulses:?}"
        );
        let mut rogue_tasks = 0;
        while let Ok(Ok(t)) = tokio::time::timeout(Duration::from_millis(50), tasks.recv()).await {
            rogue_tasks += usize::from(t.header.episode_id == 99);
        }
        assert_eq!(rogue_tasks, 0, "a rogue task reached the bus");
        assert!(
            tokio::time::timeout(Duration::from_millis(50), downs.recv())
                .await
                .is_err(),
            "a rogue stop request reached the launcher's key"
        );
        let denied = extra(&health_of(&op, "launcher").await, "acl_denied").unwrap();
        assert!(
            denied > denied_before,
            "the router counts what it refused: {denied_before} -> {denied}"
        );
        driver.abort();
        reader.abort();
        let _ = op.close().await;
    });
    assert!(
        up.0.try_wait().unwrap().is_none(),
        "the launcher still runs after the rogue stop requests"
    );

    // The operator's certificate stops it.
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut down = asor(&[
        "down",
        "--robot",
        ROBOT,
        "--connect",
        &endpoint,
        "--wait",
        "30",
    ]);
    down.args(["--tls-dir", ours.to_str().unwrap()]);
    let o = run(down, Duration::from_secs(60));
    assert!(
        o.status.success(),
        "asor down: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let _ = std::fs::remove_dir_all(&dir);
}
