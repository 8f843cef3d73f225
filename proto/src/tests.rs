//! Round trips of every message, every decode error, every truncation, and
//! random bytes.

use crate::codec::{self, ENVELOPE_LEN, MAX_IMAGE_SIDE, MAX_NAME, Reader, Writer};
use crate::keys::{self, Name, NameError};
use crate::*;

fn header(source: &str, seq: u64) -> Header {
    Header {
        version: PROTOCOL_VERSION,
        seq,
        capture_ns: 1_700_000_000_123_456_789,
        frame_id: 42 + seq,
        episode_id: 7,
        model: 0x0123_4567_89ab_cdef,
        source: source.to_owned(),
    }
}

fn handover(from: Option<Origin>) -> Handover {
    Handover {
        header: header("launcher", 4),
        stage: HandoverStage::Switch,
        from,
        to: Origin([7; Origin::LEN]),
    }
}

fn replace_request() -> ReplaceRequest {
    ReplaceRequest {
        header: header("replace", 1),
        request: 99,
        services: vec!["vision".into(), "motor".into()],
        set: vec![
            "checkpoint=models/no-attention-cpu".into(),
            "motor.confidence-min=-1".into(),
        ],
    }
}

fn replace_report() -> ReplaceReport {
    ReplaceReport {
        header: header("launcher", 5),
        request: 99,
        done: true,
        ok: true,
        here: true,
        text: "replaced vision, motor: gap 12 ms\n".repeat(20),
    }
}

fn frame() -> Frame {
    let (w, h) = (4, 3);
    Frame {
        header: header("camera", 1),
        width: w,
        height: h,
        rgb: (0..w * h * 3).map(|i| i as u8).collect(),
    }
}

fn attention() -> Attention {
    let map: Vec<f32> = (0..16).map(|i| i as f32 / 16.0).collect();
    let masked: Vec<f32> = (0..3 * 2 * 2).map(|i| -1.0 + i as f32 / 6.0).collect();
    Attention {
        header: header("attention", 2),
        map: Tensor::from_f32(&[4, 4], &map),
        masked: Tensor::from_f32(&[3, 2, 2], &masked),
    }
}

fn latent() -> Latent {
    Latent {
        header: header("vision", 3),
        z: vec![0.5, -1.25, 3.0],
        mean: vec![0.25, -1.0, 2.5],
        logstd: vec![-2.0, -1.5, -3.0],
        input_error: 0.0,
    }
}

fn reconstruction() -> Reconstruction {
    Reconstruction {
        header: header("vision", 4),
        image: Tensor::from_u8(&[2, 2, 3], (0..12).collect()),
    }
}

fn motor() -> MotorCommand {
    MotorCommand {
        header: header("motor", 5),
        row: [1.0, 0.75, 0.8, 0.625, 0.75, 0.675, 0.0],
        confidence: Default::default(),
    }
}

fn arm_state(latency: Option<u64>) -> ArmState {
    ArmState {
        header: header("arm", 6),
        pulses: [1500, 1600, 1400, 1500, 1450, 1400],
        joints: [0.0, 1.8, 1.4, -0.1, 0.05, 0.7],
        held: latency.is_none(),
        watchdog: if latency.is_some() {
            WatchdogState::Running
        } else {
            WatchdogState::Holding
        },
        latency_ns: latency,
    }
}

fn health() -> Health {
    Health {
        header: header("motor", 8),
        service: "motor".into(),
        uptime_ns: 5_000_000_000,
        in_hz: 9.5,
        out_hz: 9.25,
        counters: Counters {
            received: 100,
            published: 99,
            dropped_malformed: 1,
            dropped_stale: 2,
            dropped_unsafe: 3,
            clamped: 4,
        },
        extra: vec![("lstm_resets".into(), 2)],
        labels: vec![("checkpoint".into(), "models/asor-ea-cpu".into())],
    }
}

fn episode() -> Episode {
    Episode {
        header: header("sim", 10),
        task: "push the blue ring".parse().unwrap(),
        outcome: Outcome::TargetFell,
        seconds: 12.5,
        frames: 25,
        late_frames: 1,
        seed: 0xdead_beef,
        start_distance_m: 0.25,
        min_distance_m: 0.03,
    }
}

fn task() -> TaskMsg {
    TaskMsg {
        header: header("task", 9),
        task: "pick up the red bowl".parse().unwrap(),
    }
}

/// Decodes bytes and checks them against the encoded message.
type Check = Box<dyn Fn(&[u8]) -> Result<(), DecodeError>>;

/// Every message, encoded, with a decoder that checks the round trip.
fn samples() -> Vec<(Kind, Vec<u8>, Check)> {
    fn rt<M: Message + PartialEq + std::fmt::Debug + 'static>(m: M) -> (Kind, Vec<u8>, Check) {
        let bytes = encode(&m);
        let check = Box::new(move |b: &[u8]| {
            let back: M = decode(b)?;
            assert_eq!(back, m);
            Ok(())
        });
        (M::KIND, bytes, check)
    }
    vec![
        rt(frame()),
        rt(task()),
        rt(attention()),
        rt(latent()),
        rt(reconstruction()),
        rt(motor()),
        rt(arm_state(Some(12_345_678))),
        rt(arm_state(None)),
        rt(health()),
        rt(episode()),
        rt(handover(Some(Origin([3; Origin::LEN])))),
        rt(handover(None)),
        rt(replace_request()),
        rt(replace_report()),
    ]
}

#[test]
fn an_origin_prints_as_the_hex_it_parses_from() {
    // Ids of an even number of digits, the first not 0 (what the launcher
    // gives its children, 32 digits), print back as they were given.
    for s in [
        "ab",
        "f00dfeed00000000000000000000000a",
        "10000000000000000000000000000000",
    ] {
        assert_eq!(Origin::from_hex(s).unwrap().to_string(), s);
    }
    assert_eq!(
        Origin::from_hex("abc").unwrap(),
        Origin::from_hex("0abc").unwrap()
    );
    for bad in ["", "xyz", "100000000000000000000000000000000", "-1", "+1"] {
        assert_eq!(Origin::from_hex(bad), None, "{bad}");
    }
}

#[test]
fn a_bad_handover_stage_or_flag_is_refused() {
    let mut b = encode(&handover(None));
    let at = b.len() - Origin::LEN - 2;
    b[at] = 9;
    assert!(matches!(
        decode::<Handover>(&b),
        Err(DecodeError::BadValue {
            what: "handover stage",
            value: 9
        })
    ));
    let mut b = encode(&handover(None));
    let at = b.len() - Origin::LEN - 1;
    b[at] = 2;
    assert!(matches!(
        decode::<Handover>(&b),
        Err(DecodeError::BadValue { .. })
    ));
}

#[test]
fn a_text_over_the_limit_is_cut_on_write_and_refused_on_read() {
    let long = "é".repeat(codec::MAX_TEXT);
    let mut w = Writer::default();
    w.text(&long);
    let b = w.into_inner();
    let mut r = Reader::new(&b);
    let t = r.text().unwrap();
    assert!(t.len() <= codec::MAX_TEXT && long.starts_with(t));
    let mut w = Writer::default();
    w.u32(codec::MAX_TEXT as u32 + 1);
    let b = w.into_inner();
    assert!(matches!(
        Reader::new(&b).text(),
        Err(DecodeError::TooLarge { .. })
    ));
}

#[test]
fn the_model_id_depends_on_every_byte_and_the_file_boundary_and_is_never_0() {
    let a = model_id([b"{}".as_slice(), b"weights".as_slice()]);
    assert_eq!(a, model_id([b"{}".as_slice(), b"weights".as_slice()]));
    assert_ne!(a, model_id([b"{}".as_slice(), b"weightt".as_slice()]));
    assert_ne!(a, model_id([b"{}w".as_slice(), b"eights".as_slice()]));
    assert_ne!(model_id(std::iter::empty()), 0);
}

#[test]
fn every_message_round_trips() {
    let s = samples();
    let mut kinds: Vec<Kind> = s.iter().map(|(k, _, _)| *k).collect();
    kinds.dedup();
    assert_eq!(kinds, Kind::ALL, "a message kind has no round-trip sample");
    for (kind, bytes, check) in &s {
        check(bytes).unwrap_or_else(|e| panic!("{kind:?}: {e}"));
        let (k, h) = peek(bytes).unwrap();
        assert_eq!(k, *kind);
        assert_eq!(h.version, PROTOCOL_VERSION);
        assert_eq!(h.episode_id, 7);
    }
}

#[test]
fn layout_of_the_envelope_is_stable() {
    let b = encode(&motor());
    assert_eq!(&b[..4], b"ASOR");
    assert_eq!(u16::from_le_bytes([b[4], b[5]]), PROTOCOL_VERSION);
    assert_eq!(b[6], Kind::MotorCommand as u8);
    // Header: 5 x u64 + u16 length + "motor"; body: 7 x f32, then the
    // confidence: spread and input error (2 x f32) and the margin's flag
    // (no margin: nothing after it).
    assert_eq!(b.len(), ENVELOPE_LEN + 40 + 2 + 5 + 28 + 8 + 1);
}

#[test]
fn every_truncation_is_an_error_and_never_a_panic() {
    for (kind, bytes, check) in samples() {
        for n in 0..bytes.len() {
            let e = check(&bytes[..n]).expect_err("a prefix decoded");
            match e {
                DecodeError::Truncated { .. } => {}
                // A cut inside the magic reads as "not ours".
                DecodeError::BadMagic if n < 4 && n > 0 => {}
                e => panic!("{kind:?} cut at {n}: unexpected {e:?}"),
            }
        }
    }
    assert!(matches!(
        decode::<Frame>(&[]),
        Err(DecodeError::Truncated { at: 0, need: 4 })
    ));
}

#[test]
fn trailing_bytes_are_an_error() {
    for (_, mut bytes, check) in samples() {
        bytes.push(0);
        assert_eq!(check(&bytes), Err(DecodeError::Trailing(1)));
    }
}

#[test]
fn bad_magic_wrong_version_unknown_and_wrong_kind() {
    let mut b = encode(&motor());
    b[0] = b'X';
    assert_eq!(decode::<MotorCommand>(&b), Err(DecodeError::BadMagic));

    let mut m = motor();
    m.header.version = PROTOCOL_VERSION + 1;
    assert_eq!(
        decode::<MotorCommand>(&encode(&m)),
        Err(DecodeError::WrongVersion {
            got: PROTOCOL_VERSION + 1,
            want: PROTOCOL_VERSION
        })
    );

    let mut b = encode(&motor());
    b[6] = 200;
    assert_eq!(
        decode::<MotorCommand>(&b),
        Err(DecodeError::UnknownKind(200))
    );

    assert_eq!(
        decode::<Frame>(&encode(&motor())),
        Err(DecodeError::WrongKind {
            got: Kind::MotorCommand,
            want: Kind::Frame
        })
    );
}

#[test]
fn non_finite_values_are_rejected() {
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let mut m = motor();
        m.row[3] = bad;
        assert_eq!(
            decode::<MotorCommand>(&encode(&m)),
            Err(DecodeError::NonFinite("motor command row"))
        );
        let mut l = latent();
        l.logstd[1] = bad;
        assert_eq!(
            decode::<Latent>(&encode(&l)),
            Err(DecodeError::NonFinite("latent logstd"))
        );
        let mut a = attention();
        a.map.data[4..8].copy_from_slice(&bad.to_le_bytes());
        assert_eq!(
            decode::<Attention>(&encode(&a)),
            Err(DecodeError::NonFinite("tensor"))
        );
        let mut s = arm_state(None);
        s.joints[0] = bad;
        assert!(matches!(
            decode::<ArmState>(&encode(&s)),
            Err(DecodeError::NonFinite(_))
        ));
        let mut h = health();
        h.in_hz = bad;
        assert!(matches!(
            decode::<Health>(&encode(&h)),
            Err(DecodeError::NonFinite(_))
        ));
    }
}

#[test]
fn impossible_shapes_are_rejected() {
    // Frame: length disagrees with the sides.
    let mut f = frame();
    f.rgb.pop();
    assert!(matches!(
        decode::<Frame>(&encode(&f)),
        Err(DecodeError::BadShape(_))
    ));
    // Frame: a zero side.
    let mut f = frame();
    f.width = 0;
    f.rgb.clear();
    assert!(matches!(
        decode::<Frame>(&encode(&f)),
        Err(DecodeError::BadShape(_))
    ));
    // Attention map not square.
    let mut a = attention();
    a.map = Tensor::from_f32(&[2, 8], &[0.0; 16]);
    assert!(matches!(
        decode::<Attention>(&encode(&a)),
        Err(DecodeError::BadShape(_))
    ));
    // Masked frame not rank 3.
    let mut a = attention();
    a.masked = Tensor::from_f32(&[12], &[0.0; 12]);
    assert!(matches!(
        decode::<Attention>(&encode(&a)),
        Err(DecodeError::BadShape(_))
    ));
    // Tensor byte length disagrees with its shape.
    let mut r = reconstruction();
    r.image.shape = vec![2, 2, 2];
    assert!(matches!(
        decode::<Reconstruction>(&encode(&r)),
        Err(DecodeError::BadShape(_))
    ));
    // A zero dimension.
    let mut r = reconstruction();
    r.image.shape = vec![0, 2, 3];
    assert!(matches!(
        decode::<Reconstruction>(&encode(&r)),
        Err(DecodeError::BadShape(_))
    ));
    // Latent vectors of different lengths, and empty ones.
    let mut l = latent();
    l.mean.pop();
    assert!(matches!(
        decode::<Latent>(&encode(&l)),
        Err(DecodeError::BadShape(_))
    ));
    let l = Latent {
        header: header("vision", 0),
        z: vec![],
        mean: vec![],
        logstd: vec![],
        input_error: 0.0,
    };
    assert!(matches!(
        decode::<Latent>(&encode(&l)),
        Err(DecodeError::BadShape(_))
    ));
}

#[test]
fn oversized_payloads_are_rejected_before_allocating() {
    // A frame claiming 4097 x 1: rejected from the header, no data needed.
    let mut w = Writer::default();
    w.bytes(&codec::MAGIC);
    w.u16(PROTOCOL_VERSION);
    w.u8(Kind::Frame as u8);
    let mut h = Writer::default();
    for _ in 0..5 {
        h.u64(0);
    }
    h.str("camera");
    let head = [w.into_inner(), h.into_inner()].concat();

    let mut b = head.clone();
    b.extend_from_slice(&(MAX_IMAGE_SIDE + 1).to_le_bytes());
    b.extend_from_slice(&1u32.to_le_bytes());
    assert!(matches!(
        decode::<Frame>(&b),
        Err(DecodeError::TooLarge {
            what: "image side",
            ..
        })
    ));

    // A tensor claiming 2^32-1 x 2^32-1 elements: no overflow, no allocation.
    let mut b = head.clone();
    b[6] = Kind::Reconstruction as u8;
    b.push(DType::F32 as u8);
    b.push(3);
    for _ in 0..3 {
        b.extend_from_slice(&u32::MAX.to_le_bytes());
    }
    assert!(matches!(
        decode::<Reconstruction>(&b),
        Err(DecodeError::TooLarge {
            what: "tensor elements",
            ..
        })
    ));

    // Rank over the limit.
    let mut b = head.clone();
    b[6] = Kind::Reconstruction as u8;
    b.push(DType::U8 as u8);
    b.push(200);
    assert!(matches!(
        decode::<Reconstruction>(&b),
        Err(DecodeError::TooLarge {
            what: "tensor rank",
            ..
        })
    ));

    // A latent claiming 2^32-1 floats.
    let mut b = head.clone();
    b[6] = Kind::Latent as u8;
    b.extend_from_slice(&u32::MAX.to_le_bytes());
    assert!(matches!(
        decode::<Latent>(&b),
        Err(DecodeError::TooLarge { .. })
    ));

    // A whole message over the limit.
    let big = vec![0u8; codec::MAX_MESSAGE + 1];
    assert!(matches!(
        decode::<Frame>(&big),
        Err(DecodeError::TooLarge {
            what: "message",
            ..
        })
    ));

    // A string length over the limit.
    let mut b = head[..ENVELOPE_LEN + 40].to_vec();
    b.extend_from_slice(&((MAX_NAME + 1) as u16).to_le_bytes());
    assert!(matches!(
        decode::<Frame>(&b),
        Err(DecodeError::TooLarge { what: "string", .. })
    ));
}

#[test]
fn bad_utf8_and_bad_enum_values_are_rejected() {
    let mut b = encode(&motor());
    let at = ENVELOPE_LEN + 40 + 2; // first byte of "motor"
    b[at] = 0xFF;
    assert_eq!(decode::<MotorCommand>(&b), Err(DecodeError::BadUtf8));

    let mut b = encode(&task());
    let n = b.len();
    b[n - 1] = 99; // colour index
    assert!(matches!(
        decode::<TaskMsg>(&b),
        Err(DecodeError::BadValue {
            what: "task colour",
            ..
        })
    ));
    let mut b = encode(&task());
    b[n - 4] = 0; // action code low byte -> 4864, not a task
    assert!(matches!(
        decode::<TaskMsg>(&b),
        Err(DecodeError::BadValue {
            what: "task action",
            ..
        })
    ));

    let mut b = encode(&arm_state(None));
    let n = b.len();
    b[n - 10] = 7; // watchdog state
    assert!(matches!(
        decode::<ArmState>(&b),
        Err(DecodeError::BadValue {
            what: "watchdog state",
            ..
        })
    ));
    let mut b = encode(&arm_state(None));
    b[n - 11] = 2; // held flag
    assert!(matches!(
        decode::<ArmState>(&b),
        Err(DecodeError::BadValue {
            what: "held flag",
            ..
        })
    ));
}

#[test]
fn names_longer_than_the_limit_are_cut_on_a_char_boundary() {
    let mut h = health();
    h.service = "é".repeat(MAX_NAME); // 2 bytes per char
    let back: Health = decode(&encode(&h)).unwrap();
    assert_eq!(back.service, "é".repeat(MAX_NAME / 2));
}

#[test]
fn tensor_views_borrow_and_round_trip() {
    let t = Tensor::from_f32(&[2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    let bytes = t.to_bytes();
    let v = TensorView::parse(&bytes).unwrap();
    // The view's data lies inside the encoded buffer: no copy was made.
    let range = bytes.as_ptr_range();
    assert!(range.contains(&v.data.as_ptr()));
    assert_eq!(v.shape, vec![2, 3]);
    assert_eq!(v.numel(), 6);
    assert_eq!(
        v.f32_iter().unwrap().collect::<Vec<_>>(),
        vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    );
    assert!(v.as_u8().is_none());
    assert_eq!(v.to_owned(), t);
    assert_eq!(t.to_f32_vec().unwrap()[5], 6.0);
    let mut long = bytes.clone();
    long.push(1);
    assert_eq!(TensorView::parse(&long), Err(DecodeError::Trailing(1)));
    let mut r = Reader::new(&bytes[..bytes.len() - 1]);
    assert!(matches!(
        r.tensor_view(),
        Err(DecodeError::Truncated { .. })
    ));
    assert!(tensor::check_shape(&[2048, 2048, 3]).is_ok());
    assert!(tensor::check_shape(&[4096, 4096, 4096]).is_err());
    assert!(tensor::check_shape(&[2, 0]).is_err());
}

/// A small seeded generator (xorshift64*), so the property test is the same
/// in every run.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

fn decode_any(b: &[u8]) -> Result<(), DecodeError> {
    let (kind, _) = peek(b)?;
    match kind {
        Kind::Frame => decode::<Frame>(b).map(drop),
        Kind::Task => decode::<TaskMsg>(b).map(drop),
        Kind::Attention => decode::<Attention>(b).map(drop),
        Kind::Latent => decode::<Latent>(b).map(drop),
        Kind::Reconstruction => decode::<Reconstruction>(b).map(drop),
        Kind::MotorCommand => decode::<MotorCommand>(b).map(drop),
        Kind::ArmState => decode::<ArmState>(b).map(drop),
        Kind::Health => decode::<Health>(b).map(drop),
        Kind::Episode => decode::<Episode>(b).map(drop),
        Kind::Handover => decode::<crate::Handover>(b).map(drop),
        Kind::Replace => decode::<crate::ReplaceRequest>(b).map(drop),
        Kind::ReplaceReport => decode::<crate::ReplaceReport>(b).map(drop),
    }
}

#[test]
fn random_bytes_and_mutations_never_panic() {
    let mut rng = Rng(0x5EED_A50C);
    let seeds: Vec<Vec<u8>> = samples().into_iter().map(|(_, b, _)| b).collect();
    let mut decoded = 0;
    for i in 0..20_000 {
        let bytes = if i % 4 == 0 {
            // Pure noise, sometimes behind a valid envelope.
            let n = rng.below(96);
            let mut b: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
            if i % 8 == 0 && b.len() >= ENVELOPE_LEN {
                b[..4].copy_from_slice(b"ASOR");
                b[4..6].copy_from_slice(&PROTOCOL_VERSION.to_le_bytes());
                b[6] = 1 + rng.below(Kind::ALL.len()) as u8;
            }
            b
        } else {
            // A valid message with a few bytes flipped, cut or appended.
            let mut b = seeds[rng.below(seeds.len())].clone();
            for _ in 0..1 + rng.below(4) {
                let at = rng.below(b.len());
                b[at] = rng.next() as u8;
            }
            match rng.below(4) {
                0 => b.truncate(rng.below(b.len() + 1)),
                1 => b.push(rng.next() as u8),
                _ => {}
            }
            b
        };
        if decode_any(&bytes).is_ok() {
            decoded += 1;
        }
    }
    // Flipping a byte of a float or counter often still decodes: that is
    // fine; what matters is that nothing panicked.
    assert!(decoded > 0);
}

#[test]
fn keys_are_built_in_one_place() {
    let robot = Name::new("al5d-1").unwrap();
    assert_eq!(
        keys::CAMERA_FRAME.at(&robot).as_str(),
        "asor/@v3/al5d-1/camera/frame"
    );
    assert_eq!(
        keys::MOTOR_COMMAND.at(&robot).to_string(),
        "asor/@v3/al5d-1/motor/command"
    );
    let motor = Name::new("motor").unwrap();
    assert_eq!(
        keys::health(&robot, &motor).as_str(),
        "asor/@v3/al5d-1/motor/health"
    );
    let me = Origin([0xab; Origin::LEN]);
    assert_eq!(
        keys::alive(&robot, &motor, &me),
        format!("asor/@v3/al5d-1/motor/alive/{}", "ab".repeat(Origin::LEN))
    );
    assert_eq!(keys::alive_all(&robot), "asor/@v3/al5d-1/*/alive/*");
    assert_eq!(
        keys::alive_of(&robot, &motor),
        "asor/@v3/al5d-1/motor/alive/*"
    );
    assert_eq!(
        keys::launcher_replace(&robot).as_str(),
        "asor/@v3/al5d-1/launcher/replace"
    );
    assert_eq!(keys::robot_all(&robot), "asor/@v3/al5d-1/**");
    assert_eq!(keys::arm_serial(&robot), "asor/@v3/al5d-1/arm/ssc32");

    let all = [
        keys::CAMERA_FRAME.at(&robot).to_string(),
        keys::AUGMENTOR_FRAME.at(&robot).to_string(),
        keys::ATTENTION_MAP.at(&robot).to_string(),
        keys::VISION_LATENT.at(&robot).to_string(),
        keys::VISION_RECONSTRUCTION.at(&robot).to_string(),
        keys::MOTOR_COMMAND.at(&robot).to_string(),
        keys::ARM_STATE.at(&robot).to_string(),
        keys::TASK_SPEC.at(&robot).to_string(),
        keys::arm_serial(&robot),
        keys::health(&robot, &motor).to_string(),
        keys::launcher_handover(&robot).to_string(),
        keys::launcher_replace(&robot).to_string(),
    ];
    let mut unique = all.to_vec();
    unique.sort();
    unique.dedup();
    assert_eq!(unique.len(), all.len(), "two topics share a key");
    for k in &all {
        assert!(k.starts_with("asor/@v3/al5d-1/"));
        assert_eq!(k.split('/').count(), 5, "{k}");
    }
}

#[test]
fn services_have_valid_unique_names_and_their_tokens_parse_back() {
    let robot = Name::new("al5d").unwrap();
    let mut names: Vec<&str> = keys::SERVICES.iter().map(|s| s.name).collect();
    for s in keys::SERVICES {
        let name = Name::new(s.name).unwrap();
        assert!(s.bin.starts_with("asor-"), "{}", s.bin);
        let me = Origin([1; Origin::LEN]);
        assert_eq!(
            keys::parse_alive(&keys::alive(&robot, &name, &me)),
            Some((s.name, me.to_string().as_str()))
        );
    }
    names.sort_unstable();
    names.dedup();
    assert_eq!(names.len(), keys::SERVICES.len());
    assert_eq!(keys::service_of_alive("asor/@v3/al5d/motor/health"), None);
    assert_eq!(keys::service_of_alive("asor/@v3/al5d/motor/alive"), None);
    assert_eq!(
        keys::service_of_alive("asor/@v3/al5d/motor/alive/x/y"),
        None
    );
    assert_eq!(
        keys::service_of_alive("asor/@v3/al5d/motor/alive/x"),
        Some("motor")
    );
    assert_eq!(keys::service_of_alive("other/al5d/motor/alive/x"), None);
}

#[test]
fn names_that_would_break_a_key_are_refused() {
    assert_eq!(Name::new(""), Err(NameError::Empty));
    for (s, c) in [
        ("a/b", '/'),
        ("a*", '*'),
        ("$x", '$'),
        ("a#", '#'),
        ("a?b", '?'),
        ("@v2", '@'),
        ("a b", ' '),
    ] {
        assert_eq!(Name::new(s), Err(NameError::BadChar(c)), "{s}");
    }
    assert_eq!(Name::new(&"x".repeat(65)), Err(NameError::TooLong));
    assert!("arm_bridge-2".parse::<Name>().is_ok());
}

fn conf(margin: Option<f32>) -> crate::Confidence {
    crate::Confidence {
        spread: 0.01,
        input_error: 0.02,
        margin,
    }
}

#[test]
fn the_confidence_gate_holds_after_n_low_margins_and_moves_after_n_high_ones() {
    let mut g = crate::ConfidenceGate::new(0.0, 3);
    let low = conf(Some(-0.5));
    let high = conf(Some(0.5));
    // Two low ones pass; the third starts the hold and is refused.
    assert!(g.admit(&low) && g.admit(&low));
    assert!(!g.admit(&low));
    assert!(g.holding());
    assert_eq!((g.holds, g.refused), (1, 1));
    // One high one in between does not end it, nor does a run of two.
    assert!(!g.admit(&high) && !g.admit(&high));
    assert!(!g.admit(&low));
    assert!(!g.admit(&high) && !g.admit(&high));
    assert!(
        g.admit(&high),
        "the third confident command in a row moves the arm"
    );
    assert!(!g.holding());
    assert_eq!((g.holds, g.refused), (1, 6));
    // Uncalibrated commands pass (and are counted), but not through a hold.
    assert!(g.admit(&conf(None)));
    assert_eq!(g.uncalibrated, 1);
    for _ in 0..3 {
        g.admit(&low);
    }
    assert!(g.holding() && !g.admit(&conf(None)));
    // A new episode ends the hold.
    g.reset();
    assert!(!g.holding() && g.admit(&low));
    // frames 0: off.
    let mut off = crate::ConfidenceGate::new(0.0, 0);
    assert!((0..10).all(|_| off.admit(&low)));
}

#[test]
fn the_margin_is_the_weaker_signal_against_its_quantile() {
    let c = crate::Confidence::calibrated(0.02, 0.01, 0.01, 0.04);
    // spread twice its quantile: −ln 2; error a quarter: +ln 4.
    let m = c.margin.unwrap();
    assert!((m + 2f32.ln()).abs() < 1e-6, "{m}");
    assert!(
        crate::Confidence::calibrated(0.0, 0.0, 0.01, 0.04)
            .margin
            .unwrap()
            > 50.0
    );
}

#[test]
fn a_command_carries_its_confidence_and_bad_confidence_is_refused() {
    for margin in [Some(-1.25), None] {
        let mut m = motor();
        m.confidence = conf(margin);
        let back: MotorCommand = decode(&encode(&m)).unwrap();
        assert_eq!(back, m);
    }
    let mut m = motor();
    m.confidence.spread = -1.0;
    assert!(matches!(
        decode::<MotorCommand>(&encode(&m)),
        Err(DecodeError::BadShape(_))
    ));
    m.confidence.spread = f32::NAN;
    assert!(matches!(
        decode::<MotorCommand>(&encode(&m)),
        Err(DecodeError::NonFinite(_))
    ));
}

/// Cuts `b` into pieces at random points, empty pieces included.
fn pieces<'a>(rng: &mut Rng, b: &'a [u8]) -> Vec<&'a [u8]> {
    let mut cuts: Vec<usize> = (0..rng.below(6)).map(|_| rng.below(b.len() + 1)).collect();
    cuts.push(0);
    cuts.push(b.len());
    cuts.sort_unstable();
    cuts.windows(2).map(|w| &b[w[0]..w[1]]).collect()
}

/// Decodes `b` as every kind of message, whole and in `parts`, and checks
/// both give the same message or the same error.
fn same_whole_and_in_pieces(b: &[u8], parts: &[&[u8]]) {
    fn one<M: Message + std::fmt::Debug>(b: &[u8], parts: &[&[u8]]) {
        let whole = format!("{:?}", decode::<M>(b));
        let split = format!("{:?}", crate::decode_segments::<M>(parts));
        assert_eq!(whole, split, "{:?} in {} pieces", M::KIND, parts.len());
    }
    one::<Frame>(b, parts);
    one::<TaskMsg>(b, parts);
    one::<Attention>(b, parts);
    one::<Latent>(b, parts);
    one::<Reconstruction>(b, parts);
    one::<MotorCommand>(b, parts);
    one::<ArmState>(b, parts);
    one::<Health>(b, parts);
    one::<Episode>(b, parts);
    one::<crate::Handover>(b, parts);
    one::<crate::ReplaceRequest>(b, parts);
    one::<crate::ReplaceReport>(b, parts);
}

#[test]
fn a_message_in_pieces_decodes_as_it_does_whole_errors_included() {
    let mut rng = Rng(0x0913_5CE5);
    let seeds: Vec<Vec<u8>> = samples().into_iter().map(|(_, b, _)| b).collect();
    for i in 0..3_000 {
        let mut b = seeds[i % seeds.len()].clone();
        // Every third one damaged: a flipped byte, a cut or an extra byte.
        if i % 3 == 0 {
            let at = rng.below(b.len());
            b[at] = rng.next() as u8;
            match rng.below(3) {
                0 => b.truncate(rng.below(b.len() + 1)),
                1 => b.push(rng.next() as u8),
                _ => {}
            }
        }
        let parts = pieces(&mut rng, &b);
        same_whole_and_in_pieces(&b, &parts);
    }
    // Every single cut point of one small message, one byte at a time.
    let b = encode(&motor());
    for at in 0..=b.len() {
        same_whole_and_in_pieces(&b, &[&b[..at], &b[at..]]);
    }
    let bytes: Vec<&[u8]> = b.chunks(1).collect();
    same_whole_and_in_pieces(&b, &bytes);
}

#[test]
fn a_camera_frame_in_transport_fragments_is_copied_once_not_joined() {
    let f = Frame {
        header: header("camera", 7),
        width: 640,
        height: 480,
        rgb: (0..640 * 480 * 3).map(|i| (i % 251) as u8).collect(),
    };
    let b = encode(&f);
    // Zenoh's TCP batches are at most 64 KiB: a frame comes in ~15 pieces,
    // and the cuts fall inside the pixels, at odd offsets too.
    for size in [65_000, 65_535, 4_093] {
        let parts: Vec<&[u8]> = b.chunks(size).collect();
        let (back, joined) = crate::codec::decode_segments_joined::<Frame>(&parts);
        assert_eq!(back.as_ref(), Ok(&f));
        assert!(!joined, "pieces of {size} bytes were joined");
    }
}
