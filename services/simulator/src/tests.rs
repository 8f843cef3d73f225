use crate::*;
use asor_proto::{Header, Outcome, TaskSpec};
use asor_ssc32::GroupMove;
use asor_world::Expert;

const MS: u64 = 1_000_000;

fn cfg() -> CoreConfig {
    CoreConfig {
        clutter: Clutter::NONE,
        seed: 7,
        camera_size: 16,
        frame_every: 5,
        max_seconds: 2.0,
        clock: Clock::Lockstep,
        lockstep_timeout_ns: 3000 * MS,
    }
}

fn answer(frame: &asor_proto::Frame) -> Header {
    Header {
        frame_id: frame.header.frame_id,
        episode_id: frame.header.episode_id,
        ..Header::new("arm")
    }
}

/// Runs the episode to its end, answering every frame with `act`.
fn drive(
    core: &mut Core,
    mut act: impl FnMut(&mut Core, &asor_proto::Frame),
) -> asor_proto::Episode {
    let mut now = 1_000 * MS;
    for _ in 0..100_000 {
        let a = core.advance(now);
        if let Some(e) = a.episode {
            return e;
        }
        if let Some(f) = a.frame {
            act(core, &f);
        }
        now += MS;
    }
    panic!("the episode never ended");
}

#[test]
fn an_episode_starts_on_a_new_id_and_not_on_a_repeated_one() {
    let task = TaskSpec::PAPER[0];
    let mut core = Core::new(cfg());
    assert_eq!(core.advance(0).next, Wake::Idle);
    assert!(core.start_episode(task, 3, 0).unwrap().is_none());
    assert_eq!(core.episode_id(), Some(3));
    let first = core.advance(0).frame.expect("a frame at step 0");
    assert_eq!((first.header.episode_id, first.header.frame_id), (3, 1));
    assert_eq!((first.width, first.height), (16, 16));
    // The republished task is a no-op: nothing restarts or aborts.
    assert!(core.start_episode(task, 3, 10).unwrap().is_none());
    assert!(
        core.advance(20).frame.is_none(),
        "still waiting for the arm"
    );
    // A new id aborts the running episode and starts the next.
    let aborted = core.start_episode(task, 4, 30).unwrap().expect("aborted");
    assert_eq!(aborted.outcome, Outcome::Aborted);
    assert_eq!((aborted.header.episode_id, aborted.frames), (3, 1));
    let f = core.advance(40).frame.unwrap();
    assert_eq!((f.header.episode_id, f.header.frame_id), (4, 2));
    // The same id and task is the pipeline's scene of `asor eval`'s trial.
    let seed = asor_eval::trial_seed(7, &task, Clutter::NONE, 4);
    let (_, drawn) = asor_eval::scene_for_trial(task, Clutter::NONE, seed).unwrap();
    assert_eq!(core.episode_seed(), Some(drawn));
}

#[test]
fn an_unplaceable_task_is_an_error_once_and_nothing_runs() {
    let bad = TaskSpec::new(
        asor_proto::Action::PickUp,
        asor_proto::Shape::Ring,
        asor_proto::Colour::Red,
    );
    let mut core = Core::new(cfg());
    assert!(core.start_episode(bad, 1, 0).is_err());
    assert!(core.start_episode(bad, 1, 0).unwrap().is_none());
    assert_eq!(core.advance(0).next, Wake::Idle);
}

#[test]
fn serial_bytes_move_the_arm_and_malformed_lines_are_counted() {
    let mut core = Core::new(cfg());
    core.start_episode(TaskSpec::PAPER[0], 1, 0).unwrap();
    let f = core.advance(0).frame.unwrap();
    let before = core.sim().unwrap().target();
    assert_eq!(core.on_serial(b"#0P9999\rgarbage\r#1P1500Tx\r"), 0);
    assert_eq!(core.serial_malformed(), 3);
    // Split across two payloads, as a serial line may be.
    assert_eq!(core.on_serial(b"#0P1700#2P14"), 0);
    assert_eq!(core.on_serial(b"00T400\r"), 1);
    assert_eq!(core.serial_pulses()[0], 1700);
    assert!(core.on_arm_state(&answer(&f)));
    core.advance(1);
    let after = core.sim().unwrap().target();
    assert_ne!(before.base, after.base, "the base target moved");
    assert_eq!(
        core.sim().unwrap().target().to_pulses().0[0],
        1700,
        "the world took the pulse"
    );
    assert_eq!(core.serial_malformed(), 3);
}

#[test]
fn lockstep_waits_for_the_arm_and_counts_a_timeout_as_late() {
    let mut core = Core::new(CoreConfig {
        lockstep_timeout_ns: 100 * MS,
        ..cfg()
    });
    core.start_episode(TaskSpec::PAPER[0], 9, 0).unwrap();
    let f = core.advance(0).frame.unwrap();
    assert_eq!(f.header.capture_ns, 0);
    // No answer yet: no step, wait until the deadline.
    let a = core.advance(50 * MS);
    assert_eq!(a.next, Wake::At(100 * MS));
    assert_eq!(core.sim().unwrap().time(), 0.0);
    // An answer from another episode, or about an older frame, does not count.
    let mut other = answer(&f);
    other.episode_id = 8;
    assert!(!core.on_arm_state(&other));
    let mut old = answer(&f);
    old.frame_id -= 1;
    assert!(!core.on_arm_state(&old));
    assert_eq!(core.advance(60 * MS).next, Wake::At(100 * MS));
    // The right answer releases the frame: the steps to the next frame run.
    assert!(core.on_arm_state(&answer(&f)));
    for _ in 0..5 {
        assert_eq!(core.advance(70 * MS).next, Wake::Now);
    }
    let g = core.advance(70 * MS).frame.expect("the frame of step 5");
    assert_eq!(g.header.frame_id, f.header.frame_id + 1);
    // This one is never answered: the timeout steps anyway and counts it.
    assert!(matches!(core.advance(80 * MS).next, Wake::At(_)));
    assert_eq!(core.advance(170 * MS + 1).next, Wake::Now);
    let e = drive(&mut core, |_, _| {});
    assert_eq!(e.outcome, Outcome::Timeout);
    assert_eq!(e.frames, 4, "steps 0, 5, 10, 15 of 20");
    assert_eq!(e.late_frames, 3);
}

#[test]
fn realtime_paces_steps_at_100_ms() {
    let mut core = Core::new(CoreConfig {
        clock: Clock::Realtime,
        ..cfg()
    });
    core.start_episode(TaskSpec::PAPER[0], 1, 0).unwrap();
    assert!(core.advance(0).frame.is_some());
    assert_eq!(
        core.advance(0).next,
        Wake::At(100 * MS),
        "step 0 runs at once"
    );
    assert_eq!(core.advance(50 * MS).next, Wake::At(100 * MS));
    assert!(core.sim().unwrap().time() > 0.0);
    let t = core.sim().unwrap().time();
    assert_eq!(core.advance(100 * MS).next, Wake::At(200 * MS));
    assert!(core.sim().unwrap().time() > t);
}

#[test]
fn an_episode_ends_with_timeout_and_then_idles() {
    let mut core = Core::new(cfg());
    core.start_episode(TaskSpec::PAPER[6], 2, 0).unwrap();
    let e = drive(&mut core, |core, f| {
        core.on_arm_state(&answer(f));
    });
    assert_eq!(e.outcome, Outcome::Timeout);
    assert_eq!(e.header.episode_id, 2);
    assert!((e.seconds - 2.0).abs() < 1e-4);
    assert_eq!((e.frames, e.late_frames), (4, 0));
    assert!(episode_text(&e).contains("timeout"));
    assert_eq!(core.advance(0).next, Wake::Idle);
    // The republished task does not start it again.
    assert!(
        core.start_episode(TaskSpec::PAPER[6], 2, 0)
            .unwrap()
            .is_none()
    );
    assert_eq!(core.advance(0).next, Wake::Idle);
}

#[test]
fn the_expert_over_the_serial_line_succeeds() {
    let task = TaskSpec::PAPER[0];
    let mut core = Core::new(CoreConfig {
        frame_every: 1,
        max_seconds: 60.0,
        ..cfg()
    });
    core.start_episode(task, 0, 0).unwrap();
    let mut expert = Expert::new(task, core.episode_seed().unwrap());
    let e = drive(&mut core, |core, f| {
        let act = expert.act(core.sim().unwrap());
        let line = GroupMove::new((0..6).map(|ch| (ch as u8, act.pulses.0[ch])), Some(100));
        core.on_serial(line.format().as_bytes());
        core.on_arm_state(&answer(f));
    });
    assert_eq!(e.outcome, Outcome::Success, "{}", episode_text(&e));
    assert_eq!(e.late_frames, 0);
}
