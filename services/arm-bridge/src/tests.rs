use crate::*;
use asor_proto::{Header, MotorCommand, Origin, WatchdogState};
use asor_ssc32::{GroupMove, LineDecoder};
use std::io::Read;
use std::time::Duration;

const MS: Duration = Duration::from_millis(1);
const MS_NS: u64 = 1_000_000;

fn ms(n: u64) -> Duration {
    Duration::from_millis(n)
}
/// The motor of the tests, and a second one.
const A: Option<Origin> = Some(Origin([1; 16]));
const B: Option<Origin> = Some(Origin([2; 16]));

/// A command of episode 4 answering frame `frame_id`, with sequence number `frame_id`.
fn cmd(frame_id: u64, capture_ns: u64, row: [f32; 7]) -> MotorCommand {
    MotorCommand {
        header: Header {
            seq: frame_id,
            frame_id,
            capture_ns,
            episode_id: 4,
            ..Header::new("motor")
        },
        row,
        confidence: Default::default(),
    }
}

/// A core in episode 4 after its init line, with an empty sink.
fn core() -> Core<Vec<u8>> {
    let mut core = Core::new(BridgeConfig::default(), Vec::new());
    core.init().unwrap();
    core.sink_mut().clear();
    core.set_episode(4);
    core
}

/// The authors' init pose as a row, nudged on the base.
fn row(base: f32) -> [f32; 7] {
    [1.0, base, 0.8, 0.7, 0.75, 0.725, 0.0]
}

#[test]
fn joints_agree_with_the_simulator() {
    for p in [
        [1500, 1600, 1400, 1500, 1450, 1400],
        [600, 900, 2200, 2400, 1350, 1000],
    ] {
        let want = asor_world::Pulses(p).to_joints().to_array();
        let got = joints_from_pulses(p);
        for (a, b) in got.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{got:?} vs {want:?}");
        }
    }
}

#[test]
fn a_command_is_written_measured_and_reported() {
    let mut core = Core::new(BridgeConfig::default(), Vec::new());
    core.init().unwrap();
    assert_eq!(core.sink().as_slice(), asor_ssc32::INIT.as_bytes());
    core.sink_mut().clear();
    core.set_episode(4);
    let r = core
        .command(10 * MS, 5_000_000 + 1_000, A, &cmd(7, 1_000, row(0.76)))
        .unwrap();
    let s = r.state;
    assert_eq!((s.header.frame_id, s.header.episode_id), (7, 4));
    assert_eq!(s.header.source, "arm");
    assert_eq!(s.latency_ns, Some(5_000_000));
    assert_eq!(s.watchdog, WatchdogState::Running);
    assert!(!s.held);
    assert_eq!(s.pulses[0], 1520);
    let g = GroupMove::parse(core.sink()).unwrap();
    let moved: Vec<(u8, u16)> = g.targets.iter().map(|t| (t.channel, t.pulse)).collect();
    assert_eq!(
        moved,
        [(0, 1520), (5, 1000)],
        "only the base and the opened gripper"
    );
    let l = core.latencies().summary();
    assert_eq!(l.frames, 1);
    assert!((l.p50_ms - 5.0).abs() < 1e-9 && (l.max_ms - 5.0).abs() < 1e-9);
}

#[test]
fn a_nan_row_is_dropped_and_nothing_is_written() {
    let mut core = core();
    let mut bad = row(0.76);
    bad[3] = f32::NAN;
    assert!(core.command(MS, 0, A, &cmd(1, 0, bad)).is_err());
    assert!(
        core.command(MS, 0, A, &cmd(2, 0, [f32::INFINITY; 7]))
            .is_err()
    );
    assert!(core.sink().is_empty());
    assert_eq!(core.counters().dropped_nonfinite, 2);
    assert_eq!(core.latencies().summary().frames, 0);
    assert_eq!(core.bridge().watchdog(), asor_ssc32::WatchdogState::Waiting);
}

#[test]
fn the_watchdog_holds_and_resends_the_targets() {
    let mut core = core();
    core.command(Duration::ZERO, 0, A, &cmd(3, 0, row(0.76)))
        .unwrap();
    core.sink_mut().clear();
    let r = core.tick(100 * MS);
    assert!(!r.held && core.sink().is_empty());
    assert_eq!(r.state.latency_ns, None);
    assert_eq!(
        r.state.header.frame_id, 3,
        "ticks carry the last command's frame"
    );
    let r = core.tick(600 * MS);
    assert!(r.held);
    assert_eq!(r.state.watchdog, WatchdogState::Holding);
    assert!(r.state.held);
    let g = GroupMove::parse(core.sink()).unwrap();
    assert_eq!(
        g.apply([0; 6]),
        r.state.pulses,
        "every channel at its target"
    );
    core.sink_mut().clear();
    assert!(!core.tick(700 * MS).held, "held once");
    assert!(core.sink().is_empty());
    assert_eq!(core.counters().holds, 1);
}

#[test]
fn percentiles_are_nearest_rank() {
    let mut l = Latencies::default();
    assert_eq!(l.summary().frames, 0);
    for ms in 1..=100u64 {
        l.push(ms * 1_000_000);
    }
    let s = l.summary();
    assert_eq!(s.frames, 100);
    assert_eq!((s.p50_ms, s.p99_ms, s.max_ms), (50.0, 99.0, 100.0));
    let dir = std::env::temp_dir().join(format!("asor-arm-latency-{}", std::process::id()));
    write_summary(&dir, &s).unwrap();
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("latency.json")).unwrap()).unwrap();
    assert_eq!(v["frames"], 100);
    assert_eq!(v["p99_ms"], 99.0);
    std::fs::remove_dir_all(dir).ok();
}

/// Reads from `port` until `want` complete lines arrived or 2 s passed.
fn read_lines(port: &mut serialport::TTYPort, want: usize) -> Vec<GroupMove> {
    use serialport::SerialPort as _;
    port.set_timeout(Duration::from_millis(200)).unwrap();
    let mut dec = LineDecoder::new();
    let mut out = Vec::new();
    let deadline = std::time::Instant::now() + Duration::from_secs(2);
    let mut buf = [0u8; 256];
    while out.len() < want && std::time::Instant::now() < deadline {
        match port.read(&mut buf) {
            Ok(n) => out.extend(dec.push(&buf[..n]).into_iter().map(|r| r.unwrap())),
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
            Err(e) => panic!("read: {e}"),
        }
    }
    out
}

#[test]
fn the_ssc32_backend_writes_group_moves_to_a_pseudo_terminal() {
    let (mut board, bridge_end) = serialport::TTYPort::pair().expect("a pseudo-terminal pair");
    let sink = asor_ssc32::SerialSink::from_port(Box::new(bridge_end));
    let mut core = Core::new(
        BridgeConfig {
            calibration: asor_ssc32::Calibration::AUTHORS,
            ..BridgeConfig::default()
        },
        sink,
    );
    core.init().unwrap();
    core.set_episode(4);
    let mut nan = row(0.76);
    nan[0] = f32::NAN;
    assert!(core.command(MS, 0, A, &cmd(1, 0, nan)).is_err());
    core.command(2 * MS, 0, A, &cmd(2, 0, row(0.76))).unwrap();
    let lines = read_lines(&mut board, 3);
    assert_eq!(
        lines.len(),
        2,
        "the init line and one move, nothing for the NaN row: {lines:?}"
    );
    assert_eq!(lines[0].targets.len(), 6);
    assert_eq!(
        lines[0].targets[0].pulse, 1550,
        "init with the authors' offset"
    );
    let moved: Vec<(u8, u16)> = lines[1]
        .targets
        .iter()
        .map(|t| (t.channel, t.pulse))
        .collect();
    assert_eq!(moved, [(0, 1570), (5, 1000)]);
    assert_eq!(lines[1].time_ms, Some(400));
}

/// The watchdog trips at `at` (nothing fed it since its last command).
fn holds_at(core: &mut Core<Vec<u8>>, at: Duration) -> bool {
    core.tick(at).held
}

#[test]
fn a_replayed_command_is_dropped_counted_and_does_not_feed_the_watchdog() {
    let mut core = core();
    core.command(Duration::ZERO, 0, A, &cmd(5, 0, row(0.76)))
        .unwrap();
    core.sink_mut().clear();
    for (t, seq) in [(100u64, 5u64), (200, 3), (300, 0)] {
        let r = core.command(ms(t), t * MS_NS, A, &cmd(seq, t * MS_NS, row(0.8)));
        assert_eq!(
            r.unwrap_err(),
            Rejected::Gate(Refused::Replayed { seq, last: 5 }),
            "seq {seq}"
        );
    }
    assert!(core.sink().is_empty(), "a replayed command wrote bytes");
    assert_eq!(core.bridge().target()[0], 1520);
    assert!(holds_at(&mut core, ms(501)), "replays fed the watchdog");
    let g = core.gate_counters();
    assert_eq!(g.dropped_replayed, 3);
    assert_eq!(core.counters().executed, 1);
    // Gaps are fine: the next greater number runs.
    let r = core.command(ms(600), 600 * MS_NS, A, &cmd(9, 600 * MS_NS, row(0.78)));
    assert!(r.is_ok(), "{r:?}");
}

#[test]
fn a_stale_or_future_command_is_dropped_and_does_not_feed_the_watchdog() {
    let mut core = core();
    let wall = 10_000 * MS_NS;
    core.command(
        Duration::ZERO,
        wall,
        A,
        &cmd(1, wall - 499 * MS_NS, row(0.76)),
    )
    .unwrap();
    core.sink_mut().clear();
    let old = core.command(ms(100), wall, A, &cmd(2, wall - 501 * MS_NS, row(0.8)));
    assert!(
        matches!(
            old,
            Err(Rejected::Gate(Refused::Stale {
                age_ms: 501,
                limit_ms: 500
            }))
        ),
        "{old:?}"
    );
    let ahead = core.command(ms(200), wall, A, &cmd(3, wall + 600 * MS_NS, row(0.8)));
    assert!(
        matches!(
            ahead,
            Err(Rejected::Gate(Refused::Stale { age_ms: -600, .. }))
        ),
        "{ahead:?}"
    );
    let zero = core.command(ms(300), wall, A, &cmd(4, 0, row(0.8)));
    assert!(matches!(zero, Err(Rejected::Gate(Refused::Stale { .. }))));
    assert!(core.sink().is_empty());
    assert!(holds_at(&mut core, ms(501)));
    assert_eq!(core.gate_counters().dropped_stale, 3);
    // A stale command's number is not taken: the same number, fresh, runs.
    let r = core.command(ms(600), wall, A, &cmd(2, wall, row(0.8)));
    assert!(r.is_ok(), "{r:?}");
}

#[test]
fn only_commands_of_the_current_episode_run() {
    let mut core = Core::new(BridgeConfig::default(), Vec::new());
    core.init().unwrap();
    core.sink_mut().clear();
    let mut c = cmd(1, 0, row(0.76));
    assert_eq!(
        core.command(Duration::ZERO, 0, A, &c).unwrap_err(),
        Rejected::Gate(Refused::NoEpisode)
    );
    core.set_episode(5);
    c.header.seq = 2;
    assert_eq!(
        core.command(MS, 0, A, &c).unwrap_err(),
        Rejected::Gate(Refused::OtherEpisode { got: 4, current: 5 })
    );
    assert!(core.sink().is_empty());
    assert_eq!(core.bridge().watchdog(), asor_ssc32::WatchdogState::Waiting);
    c.header.episode_id = 5;
    c.header.seq = 3;
    assert!(core.command(ms(2), 0, A, &c).is_ok());
    // The next episode: the last one's commands stop.
    core.set_episode(6);
    c.header.seq = 4;
    assert!(core.command(ms(3), 0, A, &c).is_err());
    let g = core.gate_counters();
    assert_eq!((g.dropped_no_episode, g.dropped_other_episode), (1, 2));
}

#[test]
fn a_command_without_an_origin_is_refused() {
    let mut core = core();
    assert_eq!(
        core.command(Duration::ZERO, 0, None, &cmd(1, 0, row(0.76)))
            .unwrap_err(),
        Rejected::Gate(Refused::NoOrigin)
    );
    assert!(core.sink().is_empty());
    assert_eq!(core.gate_counters().dropped_no_origin, 1);
}

#[test]
fn a_second_motor_holds_the_arm_until_one_alone_publishes_for_the_watchdog_time() {
    let mut core = core();
    let at = |t: u64| (ms(t), t * MS_NS);
    let send = |core: &mut Core<Vec<u8>>, ms: u64, o, seq, base| {
        let (now, wall) = at(ms);
        core.command(now, wall, o, &cmd(seq, wall, row(base)))
    };
    assert!(send(&mut core, 0, A, 1, 0.76).is_ok());
    assert!(send(&mut core, 100, A, 2, 0.77).is_ok());
    let target = core.bridge().target();
    core.sink_mut().clear();
    // B joins at 150 ms: its command and every one after it are refused.
    assert_eq!(
        send(&mut core, 150, B, 1, 0.9).unwrap_err(),
        Rejected::Gate(Refused::SecondSource { sources: 2 })
    );
    let hold = core.source_hold().expect("a hold");
    assert_eq!((hold.since, hold.sources), (ms(150), 2));
    let r = core.tick(ms(160));
    assert!(r.state.held, "the arm state says it holds");
    assert_eq!(r.state.watchdog, WatchdogState::Running);
    // Both go on until 400 ms, then B stops; A goes on alone.
    for (seq, t) in (3..).zip((200..=1000).step_by(100)) {
        core.tick(ms(t));
        let r = send(&mut core, t, A, seq, 0.78);
        // B's last command came at 450 ms: A is alone from 950 ms on.
        assert_eq!(r.is_ok(), t >= 1000, "A's command at {t} ms: {r:?}");
        if t <= 400 {
            assert!(send(&mut core, t + 50, B, seq, 0.9).is_err());
        }
    }
    assert!(core.source_hold().is_none());
    // Nothing moved during the hold but the watchdog's re-sent targets.
    let lines: Vec<GroupMove> = LineDecoder::new()
        .push(core.sink())
        .into_iter()
        .map(|l| l.unwrap())
        .collect();
    assert_eq!(lines.len(), 2, "{lines:?}");
    assert_eq!(lines[0].apply([0; 6]), target, "the watchdog's hold line");
    assert_eq!(
        lines[1].targets[0].pulse, 1560,
        "A's first command after the hold"
    );
    let g = core.gate_counters();
    assert_eq!((g.source_holds, g.dropped_second_source), (1, 1 + 3 + 8));
    assert_eq!(core.counters().holds, 1, "the watchdog held too, unfed");
}

#[test]
fn a_source_hold_ends_on_a_tick_once_every_motor_is_silent() {
    let mut core = core();
    core.command(Duration::ZERO, 0, A, &cmd(1, 0, row(0.76)))
        .unwrap();
    assert!(
        core.command(ms(10), 10 * MS_NS, B, &cmd(1, 10 * MS_NS, row(0.8)))
            .is_err()
    );
    assert!(core.tick(ms(400)).state.held);
    assert!(core.source_hold().is_some(), "both seen within 500 ms");
    // At 505 ms only B was seen in the last 500 ms.
    core.tick(ms(505));
    assert!(core.source_hold().is_none());
    // B alone now: its next command runs.
    let r = core.command(ms(600), 600 * MS_NS, B, &cmd(2, 600 * MS_NS, row(0.8)));
    assert!(r.is_ok(), "{r:?}");
}

#[test]
fn the_gate_remembers_a_bounded_number_of_publishers() {
    let mut g = Gate::new(ms(500));
    g.set_episode(4);
    let h = |seq| Header {
        seq,
        episode_id: 4,
        ..Header::new("motor")
    };
    // A hundred publishers, one at a time: each alone, each runs.
    for i in 0..100u8 {
        let r = g.admit(ms(u64::from(i) * 1000), 0, Some(Origin([i; 16])), &h(1));
        assert!(r.is_ok(), "{i}: {r:?}");
    }
    // A hundred at once: one hold, and at most MAX_SOURCES remembered.
    for i in 0..100u8 {
        let t = ms(200_000 + u64::from(i));
        let r = g.admit(t, 0, Some(Origin([i; 16])), &h(2));
        assert_eq!(r.is_ok(), i == 0, "{i}: {r:?}");
    }
    assert_eq!(g.counters().source_holds, 1);
    assert_eq!(g.hold().unwrap().sources, gate::MAX_SOURCES);
}

/// `cmd` with a confidence margin.
fn sure(frame_id: u64, margin: f32) -> MotorCommand {
    let mut c = cmd(
        frame_id,
        frame_id * 100 * MS_NS,
        row(0.76 + frame_id as f32 * 0.001),
    );
    c.confidence = asor_proto::Confidence {
        spread: 0.01,
        input_error: 0.01,
        margin: Some(margin),
    };
    c
}

#[test]
fn low_confidence_holds_the_arm_where_it_is_and_confident_commands_move_it_again() {
    let mut core = core();
    core.set_confidence_gate(0.0, 3);
    let at = |k: u64| (ms(k * 100), k * 100 * MS_NS + MS_NS);
    let (t, w) = at(1);
    core.command(t, w, A, &sure(1, 1.0)).unwrap();
    let before = core.bridge().target();
    core.sink_mut().clear();
    // Two unsure commands still move the arm; the third starts the hold:
    // refused, and the current targets are written again.
    for k in 2..=3 {
        let (t, w) = at(k);
        core.command(t, w, A, &sure(k, -0.2)).unwrap();
    }
    core.sink_mut().clear();
    let held_at = core.bridge().target();
    let (t, w) = at(4);
    let e = core.command(t, w, A, &sure(4, -0.2)).unwrap_err();
    assert!(matches!(e, Rejected::LowConfidence { .. }), "{e}");
    assert!(e.to_string().contains("low confidence"), "{e}");
    let g = GroupMove::parse(core.sink()).unwrap();
    let line: Vec<u16> = g.targets.iter().map(|t| t.pulse).collect();
    assert_eq!(line, held_at.to_vec(), "the hold line repeats the targets");
    assert_ne!(held_at, before, "the first two unsure commands did move it");
    assert!(core.confidence_gate().holding());
    let (t, _) = at(5);
    assert!(core.tick(t).state.held, "the state says held");
    // Confident commands: the first two are still refused, the third moves.
    for k in 6..=7 {
        let (t, w) = at(k);
        assert!(core.command(t, w, A, &sure(k, 0.5)).is_err());
    }
    assert_eq!(core.bridge().target(), held_at);
    let (t, w) = at(8);
    core.command(t, w, A, &sure(8, 0.5)).unwrap();
    assert_ne!(core.bridge().target(), held_at);
    let g = core.confidence_gate();
    assert_eq!((g.holds, g.refused), (1, 3));
    // A new episode ends a hold at once.
    for k in 9..=11 {
        let (t, w) = at(k);
        let _ = core.command(t, w, A, &sure(k, -1.0));
    }
    assert!(core.confidence_gate().holding());
    core.set_episode(5);
    assert!(!core.confidence_gate().holding());
}

#[test]
fn the_confidence_gate_is_off_by_default_in_the_core_and_uncalibrated_commands_pass() {
    let mut core = core();
    for k in 1..=5u64 {
        core.command(ms(k * 100), k * 100 * MS_NS + MS_NS, A, &sure(k, -5.0))
            .unwrap();
    }
    core.set_confidence_gate(0.0, 3);
    for k in 6..=10u64 {
        let c = cmd(k, k * 100 * MS_NS, row(0.76));
        core.command(ms(k * 100), k * 100 * MS_NS + MS_NS, A, &c)
            .unwrap();
    }
    assert_eq!(core.confidence_gate().uncalibrated, 5);
}

fn handover(
    stage: asor_proto::HandoverStage,
    from: Option<Origin>,
    to: Option<Origin>,
) -> asor_proto::Handover {
    asor_proto::Handover {
        header: Header::new("launcher"),
        stage,
        from,
        to: to.unwrap(),
    }
}

#[test]
fn a_handover_switches_motors_without_a_hold_and_never_runs_the_old_one_after_it() {
    use asor_proto::HandoverStage::{Cancel, Expect, Switch};
    let mut core = core();
    // Command `seq` of origin `o` answers frame `frame` at `t` ms.
    let send = |core: &mut Core<Vec<u8>>, t: u64, o, seq, frame| {
        let wall = t * MS_NS;
        let mut c = cmd(seq, wall, row(0.76));
        c.header.frame_id = frame;
        core.command(ms(t), wall, o, &c)
    };
    assert!(send(&mut core, 0, A, 1, 1).is_ok());
    // B is announced: its commands are refused, and the arm does not hold.
    assert!(
        core.handover(ms(10), 10 * MS_NS, &handover(Expect, A, B))
            .is_none()
    );
    assert_eq!(
        send(&mut core, 20, B, 1, 2).unwrap_err(),
        Rejected::Gate(Refused::Standby)
    );
    assert!(send(&mut core, 30, A, 2, 2).is_ok());
    assert!(core.source_hold().is_none());
    // B answers frame 3 first; A has not yet.
    assert!(send(&mut core, 35, B, 2, 3).is_err());
    // The switch runs B's waiting answer to frame 3 at once: no frame lost.
    let ran = core.handover(ms(40), 40 * MS_NS, &handover(Switch, A, B));
    let r = ran
        .expect("B's waiting command")
        .expect("it passes the gate");
    assert_eq!(r.state.header.frame_id, 3);
    // The gap: from A's last command that ran (30 ms) to B's first (40 ms).
    assert_eq!(core.gate().last_handover_gap(), Some(ms(10)));
    // A is retired for good; B runs on.
    assert_eq!(
        send(&mut core, 50, A, 3, 3).unwrap_err(),
        Rejected::Gate(Refused::Retired)
    );
    assert!(send(&mut core, 130, B, 3, 4).is_ok());
    assert_eq!(
        send(&mut core, 240, A, 4, 5).unwrap_err(),
        Rejected::Gate(Refused::Retired)
    );
    assert!(core.source_hold().is_none());
    let g = core.gate_counters();
    assert_eq!(
        (g.dropped_standby, g.dropped_retired, g.handovers),
        (2, 2, 1)
    );
    assert_eq!((g.dropped_second_source, g.source_holds), (0, 0));
    // A third motor nobody announced still holds the arm.
    let c = Some(Origin([3; 16]));
    assert_eq!(
        send(&mut core, 300, c, 1, 6).unwrap_err(),
        Rejected::Gate(Refused::SecondSource { sources: 2 })
    );

    // A waiting answer to a frame the old motor already answered does not run.
    let mut core = self::core();
    assert!(send(&mut core, 0, A, 1, 1).is_ok());
    core.handover(ms(5), 5 * MS_NS, &handover(Expect, A, B));
    assert!(send(&mut core, 6, B, 1, 1).is_err());
    assert!(
        core.handover(ms(7), 7 * MS_NS, &handover(Switch, A, B))
            .is_none()
    );
    assert!(send(&mut core, 20, B, 2, 2).is_ok());

    // A cancelled newcomer is refused, should it publish after all.
    let mut core = self::core();
    assert!(send(&mut core, 0, A, 1, 1).is_ok());
    core.handover(ms(5), 5 * MS_NS, &handover(Expect, A, B));
    core.handover(ms(6), 6 * MS_NS, &handover(Cancel, None, B));
    assert_eq!(
        send(&mut core, 10, B, 1, 2).unwrap_err(),
        Rejected::Gate(Refused::Retired)
    );
    assert!(send(&mut core, 20, A, 2, 2).is_ok());
}

#[test]
fn a_switch_ends_a_hold_for_the_motor_it_switches_to() {
    use asor_proto::HandoverStage::Switch;
    let mut core = core();
    let send = |core: &mut Core<Vec<u8>>, t: u64, o, seq| {
        let wall = t * MS_NS;
        core.command(ms(t), wall, o, &cmd(seq, wall, row(0.76)))
    };
    assert!(send(&mut core, 0, A, 1).is_ok());
    // B starts unannounced (a launcher that sent no Expect): the arm holds.
    assert!(send(&mut core, 10, B, 1).is_err());
    assert!(core.source_hold().is_some());
    core.handover(ms(20), 20 * MS_NS, &handover(Switch, A, B));
    assert!(core.source_hold().is_none());
    assert!(send(&mut core, 30, B, 2).is_ok());
}
