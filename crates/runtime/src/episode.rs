//! Which episode a stage is in: the task messages it has seen decide, and
//! the frames, latents and commands of other episodes are not its business.

use crate::Dropped;
use asor_proto::{Header, TaskMsg, TaskSpec};

/// The current (episode id, task) of a stage.
///
/// Tasks are republished while an episode runs (so a restarted stage learns
/// it); only a change of episode id or task starts a new episode.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct TaskTracker {
    current: Option<(u64, TaskSpec)>,
    /// The newest frame id taken in the current episode.
    last_frame: Option<u64>,
}

/// What a task message meant to the stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TaskChange {
    /// A new episode (or a new task in the same episode): reset per-episode state.
    Started(u64, TaskSpec),
    /// The task the stage already runs.
    Same,
}

impl TaskTracker {
    /// No task yet.
    pub fn new() -> TaskTracker {
        TaskTracker::default()
    }

    /// The current episode and task.
    pub fn current(&self) -> Option<(u64, TaskSpec)> {
        self.current
    }

    /// Takes in a task message.
    pub fn update(&mut self, m: &TaskMsg) -> TaskChange {
        let next = (m.header.episode_id, m.task);
        if self.current == Some(next) {
            TaskChange::Same
        } else {
            self.current = Some(next);
            self.last_frame = None;
            TaskChange::Started(next.0, next.1)
        }
    }

    /// Lets an input of `episode` through to the stage, or says why not.
    pub fn admit(&self, episode: u64) -> Result<(), Dropped> {
        match self.current {
            None => Err(Dropped::NoTask),
            Some((current, _)) if current != episode => Err(Dropped::OtherEpisode {
                got: episode,
                current,
            }),
            Some(_) => Ok(()),
        }
    }

    /// Lets frame `frame` of the current episode through once: a frame id
    /// not above the newest one taken is a duplicate (two upstream
    /// instances side by side) or out of date. Frame id 0 (none) always
    /// passes.
    pub fn admit_frame(&mut self, frame: u64) -> Result<(), Dropped> {
        if frame == 0 {
            return Ok(());
        }
        match self.last_frame {
            Some(last) if frame <= last => Err(Dropped::Duplicate { frame, last }),
            _ => {
                self.last_frame = Some(frame);
                Ok(())
            }
        }
    }

    /// Whether a message of the episode in `h` belongs to the current one.
    pub fn accepts(&self, h: &Header) -> bool {
        self.current.is_some_and(|(e, _)| e == h.episode_id)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn msg(episode: u64, task: &str) -> TaskMsg {
        TaskMsg {
            header: Header {
                episode_id: episode,
                ..Header::new("task")
            },
            task: task.parse().unwrap(),
        }
    }

    #[test]
    fn only_a_new_episode_or_task_restarts() {
        let mut t = TaskTracker::new();
        let h = |e| Header {
            episode_id: e,
            ..Header::new("camera")
        };
        assert!(!t.accepts(&h(1)));
        let bowl: TaskSpec = "pick up the red bowl".parse().unwrap();
        assert_eq!(
            t.update(&msg(1, "pick up the red bowl")),
            TaskChange::Started(1, bowl)
        );
        assert_eq!(t.update(&msg(1, "pick up the red bowl")), TaskChange::Same);
        assert!(t.accepts(&h(1)) && !t.accepts(&h(2)));
        assert!(matches!(
            t.update(&msg(1, "push the blue ring")),
            TaskChange::Started(1, _)
        ));
        assert!(matches!(
            t.update(&msg(2, "push the blue ring")),
            TaskChange::Started(2, _)
        ));
        assert!(t.accepts(&h(2)) && !t.accepts(&h(1)));
        assert!(t.admit(2).is_ok());
        assert!(matches!(
            t.admit(1),
            Err(Dropped::OtherEpisode { got: 1, current: 2 })
        ));
        assert!(matches!(TaskTracker::new().admit(0), Err(Dropped::NoTask)));
    }
}
