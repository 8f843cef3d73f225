use crate::*;
use asor_proto::{Header, MotorCommand, WatchdogState};
use asor_ssc32::{GroupMove, LineDecoder};
use std::io::Read;
use std::time::Duration;

const MS: Duration = Duration::from_millis(1);

fn cmd(frame_id: u64, capture_ns: u64, row: [f32; 7]) -> MotorCommand {
    MotorCommand {
        header: Header {
            frame_id,
            capture_ns,
            episode_id: 4,
            ..Header::new("motor")
        },
        row,
    }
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
    let r = core
        .command(10 * MS, 5_000_000 + 1_000, &cmd(7, 1_000, row(0.76)))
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
    let mut core = Core::new(BridgeConfig::default(), Vec::new());
    core.init().unwrap();
    core.sink_mut().clear();
    let mut bad = row(0.76);
    bad[3] = f32::NAN;
    assert!(core.command(MS, 0, &cmd(1, 0, bad)).is_err());
    assert!(core.command(MS, 0, &cmd(1, 0, [f32::INFINITY; 7])).is_err());
    assert!(core.sink().is_empty());
    assert_eq!(core.counters().dropped_nonfinite, 2);
    assert_eq!(core.latencies().summary().frames, 0);
    assert_eq!(core.bridge().watchdog(), asor_ssc32::WatchdogState::Waiting);
}

#[test]
fn the_watchdog_holds_and_resends_the_targets() {
    let mut core = Core::new(BridgeConfig::default(), Vec::new());
    core.init().unwrap();
    core.command(Duration::ZERO, 0, &cmd(3, 0, row(0.76)))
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
    let mut nan = row(0.76);
    nan[0] = f32::NAN;
    assert!(core.command(MS, 0, &cmd(1, 0, nan)).is_err());
    core.command(2 * MS, 0, &cmd(2, 0, row(0.76))).unwrap();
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
