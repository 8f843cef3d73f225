use crate::limits::{self, GRIPPER_CLOSED, GRIPPER_OPEN, RowError};
use crate::protocol::{INIT_PULSES, LineDecoder, MAX_LINE, ParseError};
use crate::*;
use std::io::Read;
use std::time::Duration;

fn ms(n: u64) -> Duration {
    Duration::from_millis(n)
}

/// A row asking for `pulses` (channels 0..4) with the gripper flag `open`.
fn row(p: [u16; 5], open: f32) -> [f32; 7] {
    let j = p.map(|v| f32::from(v) / 2000.0);
    [open, j[0], j[1], j[2], j[3], j[4], 0.0]
}

#[test]
fn formats_group_moves_and_the_init_string() {
    assert_eq!(
        GroupMove::new([(5, 1500)], Some(1000)).format(),
        "#5P1500T1000\r"
    );
    assert_eq!(
        GroupMove::new([(0, 1534), (3, 900)], None).format(),
        "#0P1534#3P900\r"
    );
    assert_eq!(GroupMove::init().format(), INIT);
    assert_eq!(Bridge::new(BridgeConfig::default()).init(), INIT.as_bytes());
}

#[test]
fn parses_what_it_formats_and_the_board_syntax() {
    for g in [
        GroupMove::init(),
        GroupMove::new([(5, 1500)], Some(1000)),
        GroupMove::new([(0, 600), (1, 2200), (31, 2500)], Some(65535)),
    ] {
        assert_eq!(GroupMove::parse(g.format().as_bytes()), Ok(g));
    }
    // The guide's example: spaces and lower case are fine.
    let g = GroupMove::parse(b"#5 P1600 #10 p750 t2500\r").unwrap();
    assert_eq!(g, GroupMove::new([(5, 1600), (10, 750)], Some(2500)));
    assert_eq!(g.apply([1; 6]), [1, 1, 1, 1, 1, 1600]);
}

#[test]
fn the_parser_is_strict() {
    use ParseError::*;
    let cases: &[(&[u8], ParseError)] = &[
        (b"#0P1500", NoTerminator),
        (b"#0P1500\r\r", Unexpected { at: 7, found: '\r' }),
        (b"\r", Empty),
        (b"T400\r", Unexpected { at: 0, found: 'T' }),
        (b"#0P1500\x1b\r", Cancelled),
        (b"#32P1500\r", BadChannel(32)),
        (b"#0P2501\r", BadPulse(2501)),
        (b"#0P499\r", BadPulse(499)),
        (b"#0P\r", BadNumber(3)),
        (b"#P1500\r", BadNumber(1)),
        (b"#0P150000\r", BadNumber(3)),
        (b"#0\r", BadNumber(2)),
        (b"#0Q1500\r", Unexpected { at: 2, found: 'Q' }),
        (b"#0P1500#0P1600\r", Duplicate(0)),
        (b"#0P1500T70000\r", BadValue(70000)),
        (b"#0P1500T400#1P1500\r", Unexpected { at: 11, found: '#' }),
        (b"#0P1500T400T400\r", Unexpected { at: 11, found: 'T' }),
        (b"#0P1500S\r", BadNumber(8)),
        (b"#0P1500x\r", Unexpected { at: 7, found: 'X' }),
        (b"#0P1500\xff\r", Unexpected { at: 7, found: '\0' }),
        (b"#0P-150\r", BadNumber(3)),
    ];
    for (line, want) in cases {
        assert_eq!(
            GroupMove::parse(line).as_ref(),
            Err(want),
            "{:?}",
            String::from_utf8_lossy(line)
        );
    }
    let long = [b"#0P1500".as_slice(), &[b' '; MAX_LINE], b"\r"].concat();
    assert_eq!(GroupMove::parse(&long), Err(TooLong));
}

#[test]
fn the_line_decoder_splits_a_stream_and_recovers() {
    let mut d = LineDecoder::new();
    assert!(d.push(b"#0P15").is_empty());
    let out = d.push(b"00T400\r#1P9999\r#2P1400");
    assert_eq!(out.len(), 2);
    assert_eq!(out[0], Ok(GroupMove::new([(0, 1500)], Some(400))));
    assert_eq!(out[1], Err(ParseError::BadPulse(9999)));
    let out = d.push(b"\r");
    assert_eq!(out, vec![Ok(GroupMove::new([(2, 1400)], None))]);
    // An overlong line is reported once, then skipped to its end.
    let mut junk = vec![b'#'; MAX_LINE + 100];
    junk.extend_from_slice(b"\r#3P1500\r");
    let out = d.push(&junk);
    assert_eq!(
        out,
        vec![
            Err(ParseError::TooLong),
            Ok(GroupMove::new([(3, 1500)], None))
        ]
    );
}

#[test]
fn the_parser_never_panics_on_noise() {
    let mut x: u64 = 0x5EED;
    let alphabet = b"#PSTpst0123456789 \r\x1b-";
    for _ in 0..20_000 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        let n = (x % 24) as usize;
        let line: Vec<u8> = (0..n)
            .map(|i| {
                let r = x.rotate_left(i as u32 * 5);
                if r.is_multiple_of(11) {
                    r as u8
                } else {
                    alphabet[(r % alphabet.len() as u64) as usize]
                }
            })
            .collect();
        if let Ok(g) = GroupMove::parse(&line) {
            // Whatever parses, formats back to something that parses the same.
            assert_eq!(GroupMove::parse(g.format().as_bytes()), Ok(g));
        }
        LineDecoder::new().push(&line);
    }
}

#[test]
fn constants_agree_with_the_simulator() {
    assert_eq!(SAFE_RANGE, asor_world::arm::SAFE_RANGE);
    assert_eq!(CHANNELS, asor_world::arm::CHANNELS);
    let per_unit = [11.11, 6.6, 6.6, 11.11, 11.11];
    for ch in 0..5 {
        let us = asor_world::arm::MAX_SPEED[ch].to_degrees() * per_unit[ch];
        assert_eq!(MAX_SPEED[ch], us as u32, "channel {ch}");
    }
    assert_eq!(
        MAX_SPEED[5],
        (asor_world::arm::MAX_SPEED[5] * 1400.0).round() as u32
    );
    assert_eq!(
        asor_world::Joints::home().to_pulses().0,
        protocol::INIT_PULSES
    );
}

/// The bridge and the offline evaluation (`asor_world::Pulses::from_dataset_row`)
/// turn a policy's row into the same pulses, gripper threshold included, so
/// the simulated pipeline moves the arm exactly as `asor eval` does.
#[test]
fn bridge_and_world_agree_on_every_row() {
    let mut rng = asor_world::Rng::new(7);
    for i in 0..5000 {
        let mut r = [0f32; 7];
        for v in &mut r {
            *v = rng.range(-0.2, 1.4);
        }
        if i % 7 == 0 {
            r[0] = [0.4999, 0.5, 0.5001, -3.0, 9.0][i % 5];
        }
        let world = asor_world::Pulses::from_dataset_row(&r).map(|p| p.0);
        assert_eq!(pulses_from_row(&r).ok(), world, "{r:?}");
    }
}

#[test]
fn rows_become_pulses_as_the_simulator_writes_them() {
    for (pulses, open) in [
        ([1534, 1500, 1250, 1500, 1350, GRIPPER_OPEN], 1.0),
        ([600, 2200, 600, 2400, 600, GRIPPER_CLOSED], 0.0),
        ([1500, 1600, 1400, 1500, 1450, GRIPPER_OPEN], 1.0),
    ] {
        let r = asor_world::Pulses(pulses).to_dataset_row(open);
        assert_eq!(pulses_from_row(&r), Ok(pulses));
    }
    assert_eq!(pulses_from_row(&[0.0; 6]), Err(RowError::Length(6)));
    let mut r = row([1500; 5], 1.0);
    r[2] = f32::NAN;
    assert_eq!(pulses_from_row(&r), Err(RowError::NonFinite(2)));
    // The gripper flag is clamped; absurd joints saturate (then are refused).
    let r = [7.0, 1e9, -1.0, 0.75, 0.75, 0.75, 0.0];
    assert_eq!(
        pulses_from_row(&r),
        Ok([u16::MAX, 0, 1500, 1500, 1500, GRIPPER_OPEN])
    );
}

#[test]
fn calibration_is_applied_on_the_wire_only() {
    let cfg = BridgeConfig {
        calibration: Calibration::AUTHORS,
        ..BridgeConfig::default()
    };
    let mut b = Bridge::new(cfg);
    assert_eq!(
        String::from_utf8(b.init()).unwrap(),
        "#0P1550S200#1P1510S200#2P1468S200#3P1500S200#4P1450S200#5P1400S250\r"
    );
    let e = b
        .command(ms(0), &row([1600, 1600, 1400, 1500, 1450], 0.0))
        .unwrap();
    // Base moved by 100 µs (inside 1145 µs/s · 0.4 s), gripper closed by
    // 1000 µs, cut to 1680 · 0.4 = 672 µs.
    assert_eq!(b.target(), [1600, 1600, 1400, 1500, 1450, 1400 + 672]);
    assert_eq!(e.wire, b"#0P1650#5P2072T400\r");
    assert_eq!(Calibration::AUTHORS.remove(1, 1510), 1600);
    assert_eq!(Calibration::AUTHORS.apply(1, 500), 500);
}

#[test]
fn out_of_range_channels_keep_their_target_and_speed_is_limited() {
    let mut b = Bridge::new(BridgeConfig::default());
    // Shoulder 2300 is over its 2200 maximum: it keeps 1600. The base jump of
    // 800 µs is cut to 458.
    let e = b
        .command(ms(0), &row([2300, 2300, 1400, 1500, 1450], 0.0))
        .unwrap();
    assert_eq!(e.limited.refused, 1);
    assert_eq!(e.limited.clamped, 2);
    assert_eq!(b.target()[0], 1500 + 458);
    assert_eq!(b.target()[1], 1600);
    let c = b.counters();
    assert_eq!((c.refused_channels, c.clamped, c.executed), (1, 1, 1));
    // Every joint out of range: dropped whole, though a row cannot ask for
    // an unsafe gripper pulse (its gripper bit alone is not a command).
    let before = b.target();
    assert_eq!(
        b.command(ms(50), &[5.0, 0.1, 0.1, 0.1, 0.1, 0.1, 0.0]),
        Err(Dropped::Unsafe)
    );
    // Every channel out of range: dropped, nothing sent.
    assert_eq!(b.command_pulses(ms(100), [0; 6]), Err(Dropped::Unsafe));
    assert_eq!(b.target(), before);
    assert_eq!(b.counters().dropped_unsafe, 2);
    assert_eq!(b.counters().executed, 1);
    // A request equal to the target sends nothing.
    let t = b.target();
    let e = b.command_pulses(ms(200), t).unwrap();
    assert!(e.wire.is_empty());
}

#[test]
fn malformed_and_non_finite_rows_are_dropped_and_counted() {
    let mut arm = Arm::new(BridgeConfig::default(), Vec::new());
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let mut r = row([1500; 5], 1.0);
        r[4] = bad;
        assert!(matches!(
            arm.command(ms(0), &r),
            Err(ArmError::Dropped(Dropped::Row(RowError::NonFinite(4))))
        ));
    }
    assert!(arm.command(ms(0), &[0.5; 3]).is_err());
    assert!(arm.sink().is_empty(), "a dropped command wrote bytes");
    let c = arm.bridge.counters();
    assert_eq!(
        (
            c.received,
            c.dropped_nonfinite,
            c.dropped_malformed,
            c.executed
        ),
        (4, 3, 1, 0)
    );
    assert_eq!(arm.bridge.watchdog(), WatchdogState::Waiting);
}

#[test]
fn the_watchdog_holds_and_resumes() {
    let mut w = Watchdog::new(ms(500));
    assert_eq!(
        w.step(ms(10_000), WatchdogEvent::Tick),
        WatchdogAction::None
    );
    assert_eq!(w.state(), WatchdogState::Waiting);
    assert_eq!(
        w.step(ms(0), WatchdogEvent::Command),
        WatchdogAction::Forward
    );
    assert_eq!(w.step(ms(500), WatchdogEvent::Tick), WatchdogAction::None);
    assert_eq!(w.step(ms(501), WatchdogEvent::Tick), WatchdogAction::Hold);
    assert_eq!(w.state(), WatchdogState::Holding);
    // Reported once.
    assert_eq!(w.step(ms(900), WatchdogEvent::Tick), WatchdogAction::None);
    assert_eq!(
        w.step(ms(950), WatchdogEvent::Command),
        WatchdogAction::Resume
    );
    assert_eq!(
        w.step(ms(1000), WatchdogEvent::Command),
        WatchdogAction::Forward
    );
    // A clock step back counts as no time passed.
    assert_eq!(w.step(ms(10), WatchdogEvent::Tick), WatchdogAction::None);
    assert_eq!(w.holds(), 1);
    assert_eq!(Watchdog::default().timeout(), ms(500));
}

#[test]
fn the_bridge_holds_when_commands_stop() {
    let mut arm = Arm::new(BridgeConfig::default(), Vec::new());
    arm.init().unwrap();
    arm.command(ms(0), &row([1550, 1600, 1400, 1500, 1450], 1.0))
        .unwrap();
    assert_eq!(arm.tick(ms(400)), WatchdogAction::None);
    assert_eq!(arm.tick(ms(600)), WatchdogAction::Hold);
    let n = arm.sink().len();
    // Ticks while holding write nothing.
    assert_eq!(arm.tick(ms(700)), WatchdogAction::None);
    assert_eq!(arm.sink().len(), n);
    let e = arm
        .command(ms(800), &row([1600, 1600, 1400, 1500, 1450], 1.0))
        .unwrap();
    assert!(e.resumed);
    assert_eq!(arm.bridge.counters().holds, 1);
    let written = String::from_utf8(arm.sink().clone()).unwrap();
    assert_eq!(
        written,
        format!("{INIT}#0P1550#5P1000T400\r#0P1600T400\r"),
        "init, then the first command (gripper open), then the resume"
    );
    // Everything the bridge wrote parses back.
    let out = LineDecoder::new().push(written.as_bytes());
    assert_eq!(out.len(), 3);
    assert!(out.iter().all(Result::is_ok));
}

#[test]
fn the_config_reads_from_json() {
    let c: BridgeConfig = serde_json::from_str(
        r#"{"calibration": {"offsets": [50, -90, 68, 0, 0, 0]}, "watchdog_timeout": 250}"#,
    )
    .unwrap();
    assert_eq!(c.calibration, Calibration::AUTHORS);
    assert_eq!(c.watchdog_timeout, ms(250));
    assert_eq!(c.move_time_ms, 400);
    assert!(serde_json::from_str::<BridgeConfig>(r#"{"watchdog": 1}"#).is_err());
}

#[test]
fn the_serial_sink_writes_exact_bytes_to_a_pseudo_terminal() {
    use serialport::SerialPort;
    let (mut master, slave) = serialport::TTYPort::pair().expect("pty pair");
    let path = slave.name().expect("pty name");
    let sink = SerialSink::open(&path, BAUD).expect("open the pty as a serial port");
    assert_eq!(sink.port().baud_rate().unwrap(), 9600);
    assert_eq!(
        sink.port().data_bits().unwrap(),
        serialport::DataBits::Eight
    );
    assert_eq!(sink.port().parity().unwrap(), serialport::Parity::None);
    assert_eq!(sink.port().stop_bits().unwrap(), serialport::StopBits::One);
    assert_eq!(
        sink.port().flow_control().unwrap(),
        serialport::FlowControl::None
    );
    let mut arm = Arm::new(
        BridgeConfig {
            calibration: Calibration::AUTHORS,
            ..BridgeConfig::default()
        },
        sink,
    );
    arm.init().unwrap();
    arm.command(ms(0), &row([1600, 1600, 1400, 1500, 1450], 1.0))
        .unwrap();
    let want = "#0P1550S200#1P1510S200#2P1468S200#3P1500S200#4P1450S200#5P1400S250\r\
                #0P1650#5P1000T400\r";
    master.set_timeout(ms(2000)).unwrap();
    let mut got = vec![0u8; want.len()];
    master
        .read_exact(&mut got)
        .expect("read from the pty master");
    assert_eq!(String::from_utf8(got).unwrap(), want);
    drop(slave);
}

#[test]
fn limit_is_symmetric_and_stays_in_range() {
    let budget = SpeedBudget::new(MAX_SPEED, 400);
    let max = budget.allowed();
    assert_eq!(
        max,
        MAX_SPEED.map(|v| v * 400 / 1000),
        "a full budget is one step"
    );
    let l = limits::limit(INIT_PULSES, [600, 600, 600, 600, 600, 600], max);
    for ch in 0..CHANNELS {
        let step = i32::from(INIT_PULSES[ch]) - i32::from(l.pulses[ch]);
        assert!(step >= 0 && step as u32 <= max[ch]);
        assert!(limits::is_safe(ch, l.pulses[ch]));
    }
    let l0 = limits::limit(INIT_PULSES, [2400; 6], [0; CHANNELS]);
    assert_eq!(l0.pulses, INIT_PULSES, "no budget moves nothing");
    assert_eq!(SpeedBudget::new(MAX_SPEED, 0).allowed(), [0; CHANNELS]);
}

/// Today's motor at 10 Hz is the slow case; a flood is the one that matters.
#[test]
fn a_flood_of_commands_moves_no_faster_than_the_speed_limit() {
    let mut b = Bridge::new(BridgeConfig::default());
    let start = b.target();
    // 100 commands in 10 ms, each asking the base for its far end.
    for i in 0..100u64 {
        b.command_pulses(
            Duration::from_micros(100 * i),
            [2400, 1600, 1400, 1500, 1450, 1600],
        )
        .unwrap();
    }
    let moved = u32::from(b.target()[0] - start[0]);
    // One step (1145 · 0.4 = 458 µs) plus 1145 µs/s over 9.9 ms.
    assert!(moved <= 458 + 12, "the base moved {moved} µs in 10 ms");
    assert!(moved >= 458, "a full budget is spent at once: {moved}");
    // A step back of the clock refills nothing; time forward does.
    let t = b.target()[0];
    b.command_pulses(ms(5), [2400, 1600, 1400, 1500, 1450, 1600])
        .unwrap();
    assert_eq!(b.target()[0], t, "no time passed, no budget");
    b.command_pulses(ms(110), [2400, 1600, 1400, 1500, 1450, 1600])
        .unwrap();
    assert_eq!(b.target()[0], t + 114, "1145 µs/s over 100 ms");
}

/// The lockstep simulator's clock: each executed command is one move of
/// the arm's time, whatever the wall clock did between them, and no more.
#[test]
fn with_the_moves_clock_each_command_may_move_one_step_and_no_more() {
    let cfg = BridgeConfig {
        arm_clock: ArmClock::Moves,
        ..BridgeConfig::default()
    };
    let mut b = Bridge::new(cfg);
    let mut to = |t: Duration, base: u16| {
        b.command_pulses(t, [base, 1600, 1400, 1500, 1450, 1600])
            .unwrap();
        b.target()[0]
    };
    // One step is 1145 µs/s · 0.4 s = 458 µs; the base starts at 1500.
    assert_eq!(to(ms(7), 2400), 1958, "one step");
    assert_eq!(to(ms(7), 600), 1500, "another step at the same instant");
    assert_eq!(
        to(Duration::from_secs(60), 600),
        1042,
        "one step after a pause"
    );
}

/// The property, over random command timings and requests: over any
/// interval `d` between two commands (or from before the first), every
/// channel's target moves at most `max_speed · d + one step`.
#[test]
fn over_any_interval_a_target_moves_at_most_speed_times_interval_plus_one_step() {
    for seed in 0..20u64 {
        let mut rng = asor_world::Rng::new(seed);
        let cfg = BridgeConfig::default();
        // One step, max_speed · move_time, in µs · 10⁻⁹ (not rounded).
        let step_units =
            |ch: usize| u128::from(cfg.max_speed[ch]) * u128::from(cfg.move_time_ms) * 1_000_000;
        let mut b = Bridge::new(cfg.clone());
        // (time in ns, targets) after every executed command.
        let mut t_ns = rng.int_inclusive(0, 1_000_000_000) as u64;
        let mut seen = vec![(t_ns, b.target())];
        for _ in 0..400 {
            // Bursts (0-1 ms apart), the motor's 100 ms, and pauses.
            t_ns += match rng.below(3) {
                0 => rng.int_inclusive(0, 1_000_000),
                1 => rng.int_inclusive(50_000_000, 150_000_000),
                _ => rng.int_inclusive(0, 2_000_000_000),
            } as u64;
            let mut req = [0u16; CHANNELS];
            for (ch, r) in req.iter_mut().enumerate() {
                let (lo, _, hi) = SAFE_RANGE[ch];
                // Now and then out of range (that channel keeps its target).
                *r = rng.int_inclusive(i64::from(lo) - 100, i64::from(hi) + 100) as u16;
            }
            if b.command_pulses(Duration::from_nanos(t_ns), req).is_ok() {
                seen.push((t_ns, b.target()));
            }
        }
        assert!(seen.len() > 300, "seed {seed}: too few executed");
        for i in 0..seen.len() {
            for j in i + 1..seen.len() {
                let (ti, pi) = seen[i];
                let (tj, pj) = seen[j];
                for ch in 0..CHANNELS {
                    let moved = u128::from(pi[ch].abs_diff(pj[ch]));
                    let bound_units =
                        u128::from(cfg.max_speed[ch]) * u128::from(tj - ti) + step_units(ch);
                    assert!(
                        moved * 1_000_000_000 <= bound_units,
                        "seed {seed}, channel {ch}: {moved} µs in {} ns",
                        tj - ti
                    );
                }
            }
        }
    }
}

#[test]
fn a_row_whose_joints_are_all_refused_does_not_feed_the_watchdog() {
    let mut arm = Arm::new(BridgeConfig::default(), Vec::new());
    arm.init().unwrap();
    arm.command(ms(0), &row([1550, 1600, 1400, 1500, 1450], 1.0))
        .unwrap();
    let n = arm.sink().len();
    let target = arm.bridge.target();
    for t in (100..=600).step_by(100) {
        // Joints far out of range, a valid gripper flag.
        assert!(matches!(
            arm.command(ms(t), &[0.0, 5.0, 0.1, 0.1, 5.0, 0.1, 0.0]),
            Err(ArmError::Dropped(Dropped::Unsafe))
        ));
        let a = arm.tick(ms(t));
        assert_eq!(a == WatchdogAction::Hold, t == 600, "at {t} ms");
    }
    assert_eq!(arm.sink().len(), n, "nothing written for them");
    assert_eq!(arm.bridge.target(), target);
    assert_eq!(arm.bridge.counters().dropped_unsafe, 6);
}

#[test]
fn the_receiver_reads_back_what_the_arm_writes() {
    for cal in [Calibration::NONE, Calibration::AUTHORS] {
        let cfg = BridgeConfig {
            calibration: cal,
            ..BridgeConfig::default()
        };
        let mut arm = Arm::new(cfg, Vec::new());
        let mut rx = protocol::Receiver::new(cal, [1500; 6]);
        arm.init().unwrap();
        let mut t = 0;
        for p in [
            [1550, 1650, 1450, 1400, 1500],
            [2400, 2300, 700, 900, 2400],
            [600, 600, 600, 600, 600],
        ] {
            for open in [1.0, 0.0] {
                t += 100;
                arm.command(ms(t), &row(p, open)).unwrap();
            }
        }
        let moves = rx.push(arm.sink());
        assert_eq!(moves.len() as u64, arm.bridge.counters().executed + 1);
        assert_eq!(moves[0].pulses, INIT_PULSES);
        assert_eq!(moves[0].time_ms, None);
        assert_eq!(rx.pulses(), arm.bridge.target(), "{cal:?}");
        assert_eq!(moves.last().unwrap().time_ms, Some(400));
        assert_eq!(rx.malformed(), 0);
    }
    let mut rx = protocol::Receiver::new(Calibration::NONE, INIT_PULSES);
    assert!(rx.push(b"#0P99999\r#9P1500\r").len() == 1);
    assert_eq!(rx.malformed(), 1);
    assert_eq!(rx.pulses(), INIT_PULSES, "channel 9 is not an arm servo");
}
