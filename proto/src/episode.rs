//! The end of an episode, as the simulator (or an operator) judges it.

use crate::codec::{DecodeError, Kind, Message, Reader, Writer};
use crate::header::Header;
use crate::task::TaskMsg;

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Outcome {
    /// The task's success rule held.
    Success = 0,
    /// The time limit passed first.
    Timeout = 1,
    /// The target fell off the table.
    TargetFell = 2,
    /// The episode was replaced by a newer task before it ended.
    Aborted = 3,
}

impl Outcome {
    fn from_tag(v: u8) -> Option<Outcome> {
        [
            Outcome::Success,
            Outcome::Timeout,
            Outcome::TargetFell,
            Outcome::Aborted,
        ]
        .into_iter()
        .find(|o| *o as u8 == v)
    }

    /// A short name for logs and tables.
    pub fn name(self) -> &'static str {
        match self {
            Outcome::Success => "success",
            Outcome::Timeout => "timeout",
            Outcome::TargetFell => "target off table",
            Outcome::Aborted => "aborted",
        }
    }
}

/// One finished episode: `header.episode_id` names it, `task` repeats the
/// task it ran.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// Header; `frame_id` is the last frame of the episode.
    pub header: Header,
    /// The task (with the header of the task message that started it).
    pub task: crate::TaskSpec,
    /// How it ended.
    pub outcome: Outcome,
    /// Simulated (or wall) seconds from start to end.
    pub seconds: f32,
    /// Frames published during the episode.
    pub frames: u64,
    /// Frames whose command had not arrived when the next control step was due.
    pub late_frames: u64,
    /// Seed the scene was drawn from (0 on a real robot).
    pub seed: u64,
    /// Distance from the gripper to the target at the start (m; NaN-free,
    /// 0 where unknown, as on a real robot).
    pub start_distance_m: f32,
    /// The smallest gripper–target distance during the episode (m).
    pub min_distance_m: f32,
}

impl Episode {
    /// Whether the task succeeded.
    pub fn success(&self) -> bool {
        self.outcome == Outcome::Success
    }
}

impl Message for Episode {
    const KIND: Kind = Kind::Episode;

    fn header(&self) -> &Header {
        &self.header
    }

    fn encode_body(&self, w: &mut Writer) {
        TaskMsg::encode_spec(&self.task, w);
        w.u8(self.outcome as u8);
        w.f32(self.seconds);
        w.u64(self.frames);
        w.u64(self.late_frames);
        w.u64(self.seed);
        w.f32(self.start_distance_m);
        w.f32(self.min_distance_m);
    }

    fn decode_body(r: &mut Reader<'_>, header: Header) -> Result<Self, DecodeError> {
        let task = TaskMsg::decode_spec(r)?;
        let tag = r.u8()?;
        let outcome = Outcome::from_tag(tag).ok_or(DecodeError::BadValue {
            what: "episode outcome",
            value: tag.into(),
        })?;
        let seconds = r.f32("episode seconds")?;
        if seconds < 0.0 {
            return Err(DecodeError::BadValue {
                what: "episode seconds",
                value: 0,
            });
        }
        Ok(Episode {
            header,
            task,
            outcome,
            seconds,
            frames: r.u64()?,
            late_frames: r.u64()?,
            seed: r.u64()?,
            start_distance_m: r.f32("episode start distance")?,
            min_distance_m: r.f32("episode min distance")?,
        })
    }
}
