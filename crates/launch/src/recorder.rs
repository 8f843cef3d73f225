//! The pure core of the input recorder: the frames the policy read, the
//! commands the pipeline answered them with and the tasks of the episodes
//! in; rows of episodes out, one row per answered frame. No bus, no clock,
//! no files ([`crate::inputs`] is the shell).
//!
//! A command answers the frame whose `frame_id` (and episode) its header
//! carries. The rows of an episode are the motor's commands in the order it
//! sent them, each with its frame: the sequence the motor's recurrent state
//! stepped through, which `asor replay` steps a checkpoint through again.
//! Episodes follow the commands: the motor runs one episode at a time, so a
//! command of another episode than the current one's ends the current
//! episode (as does a new task for the current episode id, which resets the
//! stages too). What cannot be matched is dropped and counted, never
//! guessed: a frame no command answered (a stage dropped it, or the
//! episode ended first), a command whose frame the recorder never saw, and
//! the gaps in either stream's sequence numbers (messages the recorder
//! missed, e.g. a latest-only slot overwritten before it was read).

use asor_proto::episode::Outcome;
use asor_proto::{Episode, Frame, MotorCommand, TaskMsg, TaskSpec};
use serde::Serialize;
use std::collections::{BTreeMap, VecDeque};

/// Frames held for their command at most; the oldest goes beyond that (the
/// pipeline answers a frame within a few frames' time, or never).
pub const MAX_PENDING: usize = 64;
/// Rows held at most while their episode's task is not known yet.
pub const MAX_WAITING: usize = 1024;
/// Episodes whose task and end are remembered at most.
const MAX_EPISODES: usize = 64;

/// What the recorder counted, for one episode or a whole run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Counts {
    /// Frames received.
    pub frames: u64,
    /// Commands received.
    pub commands: u64,
    /// Rows: frames with their command.
    pub rows: u64,
    /// Frames the recorder never saw: gaps in the frames' sequence numbers.
    pub frames_missed: u64,
    /// Commands the recorder never saw: gaps in the commands' sequence numbers.
    pub commands_missed: u64,
    /// Frames no command answered (dropped by a stage, or the episode ended).
    pub frames_unanswered: u64,
    /// Commands whose frame the recorder does not hold.
    pub commands_unmatched: u64,
    /// Commands with a non-finite value (the arm bridge refuses them too).
    pub commands_malformed: u64,
    /// Rows dropped because their episode's task never became known in time.
    pub rows_without_task: u64,
}

impl Counts {
    fn add(&mut self, o: &Counts) {
        self.frames += o.frames;
        self.commands += o.commands;
        self.rows += o.rows;
        self.frames_missed += o.frames_missed;
        self.commands_missed += o.commands_missed;
        self.frames_unanswered += o.frames_unanswered;
        self.commands_unmatched += o.commands_unmatched;
        self.commands_malformed += o.commands_malformed;
        self.rows_without_task += o.rows_without_task;
    }

    /// Whether the rows are every command the motor sent in the episode,
    /// each with its frame (so a replay steps the motor state as the
    /// pipeline did).
    pub fn complete(&self) -> bool {
        self.commands_missed == 0 && self.commands_unmatched == 0 && self.rows_without_task == 0
    }
}

/// One recorded row: a frame as the policy read it and the command that
/// answered it.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    /// The recorder's number of the episode the row belongs to (0, 1, …).
    pub segment: u64,
    /// The pipeline's episode id.
    pub episode: u64,
    /// The episode's task.
    pub task: TaskSpec,
    /// The frame's id.
    pub frame_id: u64,
    /// The frame's capture time (ns).
    pub capture_ns: u64,
    /// Frame width.
    pub width: u32,
    /// Frame height.
    pub height: u32,
    /// RGB8 bytes, row-major.
    pub rgb: Vec<u8>,
    /// The command row `[gripper, joint1..joint6]`.
    pub command: [f32; 7],
}

/// How the simulator judged an episode (`sim/episode`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct End {
    /// How it ended.
    pub outcome: Outcome,
    /// The scene's seed.
    pub seed: u64,
    /// Simulated seconds.
    pub seconds: f32,
}

/// The end of a recorded episode: no more rows come for it.
#[derive(Debug, Clone, PartialEq)]
pub struct Closed {
    /// The recorder's number of the episode.
    pub segment: u64,
    /// The pipeline's episode id.
    pub episode: u64,
    /// The task, if it became known.
    pub task: Option<TaskSpec>,
    /// The simulator's judgement, if it came.
    pub end: Option<End>,
    /// What was counted in the episode.
    pub counts: Counts,
}

/// What the recorder hands on.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// A row of the current episode (its first row opens it).
    Row(Row),
    /// The episode is complete.
    Closed(Closed),
}

/// The episode whose commands arrive now.
#[derive(Debug)]
struct Current {
    segment: u64,
    episode: u64,
    /// The task, once known: rows are handed on only then.
    task: Option<TaskSpec>,
    /// Rows held until the task is known.
    waiting: Vec<Row>,
    counts: Counts,
}

/// The recorder's state.
#[derive(Debug, Default)]
pub struct Recorder {
    tasks: BTreeMap<u64, TaskSpec>,
    ends: BTreeMap<u64, End>,
    /// Frames waiting for their command, oldest first.
    pending: VecDeque<Frame>,
    current: Option<Current>,
    next_segment: u64,
    last_frame_seq: Option<u64>,
    last_command_seq: Option<u64>,
    /// Counted outside any episode (before the first command).
    loose: Counts,
    /// Every closed episode's counts.
    closed: Counts,
}

/// Messages missed between sequence numbers `last` and `seq` (a publisher
/// that restarted counts from 0 again: no gap).
fn gap(last: &mut Option<u64>, seq: u64) -> u64 {
    let missed = match *last {
        Some(l) if seq > l => seq - l - 1,
        _ => 0,
    };
    *last = Some(seq);
    missed
}

fn remember<V>(map: &mut BTreeMap<u64, V>, k: u64, v: V) {
    map.insert(k, v);
    while map.len() > MAX_EPISODES {
        map.pop_first();
    }
}

impl Recorder {
    /// A recorder that has seen nothing.
    pub fn new() -> Recorder {
        Recorder::default()
    }

    fn counts(&mut self) -> &mut Counts {
        match &mut self.current {
            Some(c) => &mut c.counts,
            None => &mut self.loose,
        }
    }

    /// Everything counted so far, the current episode included.
    pub fn totals(&self) -> Counts {
        let mut t = self.closed;
        t.add(&self.loose);
        if let Some(c) = &self.current {
            t.add(&c.counts);
        }
        t
    }

    /// A task message: remembered for its episode; a new task for the
    /// current episode id ends the current episode (the stages restart).
    pub fn on_task(&mut self, m: &TaskMsg) -> Vec<Event> {
        let (episode, task) = (m.header.episode_id, m.task);
        remember(&mut self.tasks, episode, task);
        let mut out = Vec::new();
        let Some(c) = &mut self.current else {
            return out;
        };
        if c.episode != episode {
            return out;
        }
        match c.task {
            None => {
                c.task = Some(task);
                for mut r in std::mem::take(&mut c.waiting) {
                    r.task = task;
                    out.push(Event::Row(r));
                }
            }
            Some(t) if t != task => {
                out.extend(self.close());
                self.open(episode);
            }
            Some(_) => {}
        }
        out
    }

    /// The simulator's report of an ended episode.
    pub fn on_end(&mut self, e: &Episode) {
        let end = End {
            outcome: e.outcome,
            seed: e.seed,
            seconds: e.seconds,
        };
        remember(&mut self.ends, e.header.episode_id, end);
    }

    /// A frame the policy reads: held until its command comes.
    pub fn on_frame(&mut self, f: Frame) {
        let missed = gap(&mut self.last_frame_seq, f.header.seq);
        let counts = self.counts();
        counts.frames += 1;
        counts.frames_missed += missed;
        self.pending.push_back(f);
        if self.pending.len() > MAX_PENDING {
            self.pending.pop_front();
            self.counts().frames_unanswered += 1;
        }
    }

    /// A command: its frame makes a row of the episode it belongs to.
    pub fn on_command(&mut self, c: &MotorCommand) -> Vec<Event> {
        let mut out = Vec::new();
        let (episode, frame_id) = (c.header.episode_id, c.header.frame_id);
        if self
            .current
            .as_ref()
            .is_none_or(|cur| cur.episode != episode)
        {
            out.extend(self.close());
            self.open(episode);
        }
        let missed = gap(&mut self.last_command_seq, c.header.seq);
        let counts = self.counts();
        counts.commands += 1;
        counts.commands_missed += missed;
        if c.row.iter().any(|v| !v.is_finite()) {
            counts.commands_malformed += 1;
            return out;
        }
        // Frames of this episode before the answered one were never
        // answered: commands come in frame order.
        let mut unanswered = 0;
        let mut frame = None;
        self.pending.retain_mut(|f| {
            let h = &f.header;
            if h.episode_id != episode || h.frame_id > frame_id {
                return true;
            }
            if h.frame_id == frame_id && frame.is_none() {
                frame = Some(Frame {
                    header: h.clone(),
                    width: f.width,
                    height: f.height,
                    rgb: std::mem::take(&mut f.rgb),
                });
            } else {
                unanswered += 1;
            }
            false
        });
        let Some(cur) = &mut self.current else {
            return out;
        };
        cur.counts.frames_unanswered += unanswered;
        let Some(f) = frame else {
            cur.counts.commands_unmatched += 1;
            return out;
        };
        let row = Row {
            segment: cur.segment,
            episode,
            task: cur.task.unwrap_or(TaskSpec::PAPER[0]),
            frame_id,
            capture_ns: f.header.capture_ns,
            width: f.width,
            height: f.height,
            rgb: f.rgb,
            command: c.row,
        };
        cur.counts.rows += 1;
        if cur.task.is_some() {
            out.push(Event::Row(row));
        } else if cur.waiting.len() < MAX_WAITING {
            cur.waiting.push(row);
        } else {
            cur.counts.rows -= 1;
            cur.counts.rows_without_task += 1;
        }
        out
    }

    /// The end of the recording: the current episode closes.
    pub fn finish(&mut self) -> Vec<Event> {
        let unanswered = self.pending.len() as u64;
        self.pending.clear();
        self.counts().frames_unanswered += unanswered;
        self.close().into_iter().collect()
    }

    fn open(&mut self, episode: u64) {
        let task = self.tasks.get(&episode).copied();
        self.current = Some(Current {
            segment: self.next_segment,
            episode,
            task,
            waiting: Vec::new(),
            counts: Counts::default(),
        });
        self.next_segment += 1;
    }

    fn close(&mut self) -> Option<Event> {
        let mut c = self.current.take()?;
        // Rows whose task never came are not an episode.
        c.counts.rows_without_task += c.waiting.len() as u64;
        c.counts.rows -= c.waiting.len() as u64;
        self.closed.add(&c.counts);
        Some(Event::Closed(Closed {
            segment: c.segment,
            episode: c.episode,
            task: c.task,
            end: self.ends.get(&c.episode).copied(),
            counts: c.counts,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use asor_proto::Header;

    fn header(seq: u64, episode: u64, frame_id: u64) -> Header {
        Header {
            seq,
            episode_id: episode,
            frame_id,
            capture_ns: 1000 * frame_id,
            ..Header::new("test")
        }
    }

    fn frame(seq: u64, episode: u64, id: u64) -> Frame {
        Frame {
            header: header(seq, episode, id),
            width: 2,
            height: 1,
            rgb: vec![id as u8; 6],
        }
    }

    fn command(seq: u64, episode: u64, id: u64) -> MotorCommand {
        MotorCommand {
            header: header(seq, episode, id),
            row: [id as f32, 0.5, 0.5, 0.5, 0.5, 0.5, 0.0],
            confidence: Default::default(),
        }
    }

    fn task(episode: u64, s: &str) -> TaskMsg {
        TaskMsg {
            header: Header {
                episode_id: episode,
                ..Header::new("launcher")
            },
            task: s.parse().unwrap(),
        }
    }

    fn rows(ev: &[Event]) -> Vec<(u64, u64, u64)> {
        ev.iter()
            .filter_map(|e| match e {
                Event::Row(r) => Some((r.segment, r.episode, r.frame_id)),
                Event::Closed(_) => None,
            })
            .collect()
    }

    fn closed(ev: &[Event]) -> Vec<&Closed> {
        ev.iter()
            .filter_map(|e| match e {
                Event::Closed(c) => Some(c),
                Event::Row(_) => None,
            })
            .collect()
    }

    #[test]
    fn commands_take_their_frames_and_episodes_follow_the_commands() {
        let mut r = Recorder::new();
        let mut ev = r.on_task(&task(1, "pick up the red bowl"));
        ev.extend(r.on_task(&task(2, "push the red bowl from left to right")));
        // Frame 2 is answered late, frame 3 never (the stage dropped it).
        for (s, id) in [(0, 1), (1, 2), (2, 3), (3, 4)] {
            r.on_frame(frame(s, 1, id));
        }
        ev.extend(r.on_command(&command(0, 1, 1)));
        ev.extend(r.on_command(&command(1, 1, 2)));
        ev.extend(r.on_command(&command(2, 1, 4)));
        r.on_frame(frame(4, 2, 5));
        ev.extend(r.on_command(&command(3, 2, 5)));
        ev.extend(r.finish());
        assert_eq!(rows(&ev), [(0, 1, 1), (0, 1, 2), (0, 1, 4), (1, 2, 5)]);
        let c = closed(&ev);
        assert_eq!(c.len(), 2);
        assert_eq!(c[0].episode, 1);
        assert_eq!(c[0].task, Some("pick up the red bowl".parse().unwrap()));
        assert_eq!(c[0].counts.rows, 3);
        assert_eq!(c[0].counts.frames_unanswered, 1);
        assert!(c[0].counts.complete());
        assert_eq!(c[1].episode, 2);
        assert_eq!(r.totals().rows, 4);
        assert_eq!(r.totals().frames, 5);
        // The row holds the frame's bytes and the command.
        let Event::Row(first) = &ev[0] else {
            panic!("{ev:?}")
        };
        assert_eq!((first.width, first.height, first.rgb.len()), (2, 1, 6));
        assert_eq!(first.command[0], 1.0);
        assert_eq!(first.capture_ns, 1000);
    }

    #[test]
    fn rows_wait_for_their_task_and_missing_ones_are_counted() {
        let mut r = Recorder::new();
        r.on_frame(frame(0, 7, 1));
        let ev = r.on_command(&command(0, 7, 1));
        assert!(rows(&ev).is_empty(), "no task yet: {ev:?}");
        let ev = r.on_task(&task(7, "pick up the white towel"));
        assert_eq!(rows(&ev), [(0, 7, 1)]);
        // A frame and a command the recorder missed (sequence gaps), and a
        // command whose frame it never saw.
        r.on_frame(frame(2, 7, 3));
        let ev = r.on_command(&command(2, 7, 3));
        assert_eq!(rows(&ev), [(0, 7, 3)]);
        let ev = r.on_command(&command(3, 7, 4));
        assert!(rows(&ev).is_empty());
        let mut bad = command(4, 7, 5);
        bad.row[2] = f32::NAN;
        r.on_frame(frame(3, 7, 5));
        assert!(rows(&r.on_command(&bad)).is_empty());
        let ev = r.finish();
        let c = closed(&ev)[0];
        assert_eq!(c.counts.frames_missed, 1);
        assert_eq!(c.counts.commands_missed, 1);
        assert_eq!(c.counts.commands_unmatched, 1);
        assert_eq!(c.counts.commands_malformed, 1);
        assert_eq!(c.counts.frames_unanswered, 1, "frame 5 of the bad command");
        assert!(!c.counts.complete());
    }

    #[test]
    fn a_new_task_for_the_same_episode_id_starts_a_new_episode() {
        let mut r = Recorder::new();
        r.on_task(&task(1, "pick up the red bowl"));
        r.on_frame(frame(0, 1, 1));
        let mut ev = r.on_command(&command(0, 1, 1));
        // Republished: nothing changes.
        ev.extend(r.on_task(&task(1, "pick up the red bowl")));
        ev.extend(r.on_task(&task(1, "pick up the blue ring")));
        r.on_frame(frame(1, 1, 2));
        ev.extend(r.on_command(&command(1, 1, 2)));
        ev.extend(r.finish());
        assert_eq!(rows(&ev), [(0, 1, 1), (1, 1, 2)]);
        let c = closed(&ev);
        assert_eq!(c.len(), 2);
        assert_eq!(c[1].task, Some("pick up the blue ring".parse().unwrap()));
    }

    #[test]
    fn an_episode_whose_task_never_comes_is_dropped_and_counted() {
        let mut r = Recorder::new();
        r.on_frame(frame(0, 3, 1));
        assert!(r.on_command(&command(0, 3, 1)).is_empty());
        let ev = r.finish();
        let c = closed(&ev)[0];
        assert_eq!(c.task, None);
        assert_eq!((c.counts.rows, c.counts.rows_without_task), (0, 1));
    }

    #[test]
    fn pending_frames_are_bounded() {
        let mut r = Recorder::new();
        r.on_task(&task(1, "pick up the red bowl"));
        for i in 0..(MAX_PENDING as u64 + 10) {
            r.on_frame(frame(i, 1, i + 1));
        }
        assert_eq!(r.totals().frames_unanswered, 10);
        let ev = r.on_command(&command(0, 1, MAX_PENDING as u64 + 10));
        assert_eq!(rows(&ev).len(), 1);
        assert_eq!(r.totals().frames_unanswered, MAX_PENDING as u64 + 9);
    }

    #[test]
    fn the_simulators_judgement_goes_with_the_episode() {
        let mut r = Recorder::new();
        r.on_task(&task(1, "pick up the red bowl"));
        r.on_frame(frame(0, 1, 1));
        r.on_command(&command(0, 1, 1));
        r.on_end(&Episode {
            header: header(0, 1, 1),
            task: "pick up the red bowl".parse().unwrap(),
            outcome: Outcome::Success,
            seconds: 3.5,
            frames: 1,
            late_frames: 0,
            seed: 42,
            start_distance_m: 0.2,
            min_distance_m: 0.01,
        });
        let ev = r.finish();
        let end = closed(&ev)[0].end.unwrap();
        assert_eq!((end.outcome, end.seed), (Outcome::Success, 42));
    }
}
