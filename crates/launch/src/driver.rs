//! The episode driver's decisions and its report, with no bus and no clock.
//!
//! For episode k = 1..=N the driver publishes the task with
//! `header.episode_id = k` and republishes it every second (a restarted
//! stage learns it that way) until the simulator's `Episode` with that id
//! arrives, or the episode's timeout passes; then it moves to k + 1.

use asor_proto::{Episode, TaskSpec};
use serde::Serialize;
use std::time::{Duration, Instant};

/// How often the current task is republished.
pub const REPUBLISH: Duration = Duration::from_secs(1);

/// The wall-clock timeout of one episode: three times its simulated limit
/// (lock-step runs slower than real time on a loaded host) plus a minute.
pub fn episode_timeout(max_seconds: f64) -> Duration {
    Duration::from_secs_f64(max_seconds.max(0.0) * 3.0 + 60.0)
}

/// What the driver wants done now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    /// Publish the task of episode `k`.
    Publish(u64),
    /// Nothing until [`Driver::next_deadline`].
    Wait,
    /// Every episode ended.
    Done,
}

/// How one episode ended, as the driver saw it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeRow {
    /// Episode id (1-based).
    pub episode: u64,
    /// `success`, `timeout`, `target off table`, `aborted`, or `no answer`
    /// when the simulator never reported it.
    pub outcome: String,
    /// Whether it succeeded.
    pub success: bool,
    /// Simulated seconds (the simulator's count), or the wall seconds waited.
    pub seconds: f64,
    /// Frames published.
    pub frames: u64,
    /// Frames whose command came late.
    pub late_frames: u64,
    /// The scene seed.
    pub seed: u64,
    /// Gripper–target distance at the start (m).
    pub start_distance_m: f64,
    /// The closest the gripper came to the target (m).
    pub min_distance_m: f64,
}

/// The driver's state.
#[derive(Debug, Clone)]
pub struct Driver {
    episodes: u64,
    timeout: Duration,
    current: u64,
    started: Option<Instant>,
    last_publish: Option<Instant>,
    rows: Vec<EpisodeRow>,
}

impl Driver {
    /// `episodes` episodes, each with `timeout`.
    pub fn new(episodes: u64, timeout: Duration) -> Driver {
        Driver {
            episodes,
            timeout,
            current: 1,
            started: None,
            last_publish: None,
            rows: Vec::new(),
        }
    }

    /// The episode running now (1-based), if any is left.
    pub fn current(&self) -> Option<u64> {
        (self.current <= self.episodes).then_some(self.current)
    }

    /// What to do at `now`.
    pub fn poll(&mut self, now: Instant) -> Step {
        let Some(k) = self.current() else {
            return Step::Done;
        };
        let started = *self.started.get_or_insert(now);
        if now.duration_since(started) >= self.timeout {
            self.rows.push(EpisodeRow {
                episode: k,
                outcome: "no answer".into(),
                success: false,
                seconds: now.duration_since(started).as_secs_f64(),
                frames: 0,
                late_frames: 0,
                seed: 0,
                start_distance_m: 0.0,
                min_distance_m: 0.0,
            });
            self.advance();
            return self.poll(now);
        }
        match self.last_publish {
            Some(t) if now.duration_since(t) < REPUBLISH => Step::Wait,
            _ => {
                self.last_publish = Some(now);
                Step::Publish(k)
            }
        }
    }

    fn advance(&mut self) {
        self.current += 1;
        self.started = None;
        self.last_publish = None;
    }

    /// An episode report arrived; reports of other episodes are ignored.
    /// Returns whether it ended the current episode.
    pub fn on_episode(&mut self, ep: &Episode) -> bool {
        if self.current() != Some(ep.header.episode_id) {
            return false;
        }
        self.rows.push(EpisodeRow {
            episode: ep.header.episode_id,
            outcome: ep.outcome.name().to_owned(),
            success: ep.success(),
            seconds: f64::from(ep.seconds),
            frames: ep.frames,
            late_frames: ep.late_frames,
            seed: ep.seed,
            start_distance_m: f64::from(ep.start_distance_m),
            min_distance_m: f64::from(ep.min_distance_m),
        });
        self.advance();
        true
    }

    /// When [`Self::poll`] next has something to do.
    pub fn next_deadline(&self) -> Option<Instant> {
        self.current()?;
        let republish = self.last_publish.map(|t| t + REPUBLISH);
        let timeout = self.started.map(|t| t + self.timeout);
        match (republish, timeout) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }

    /// The episodes that ended, in order.
    pub fn rows(&self) -> &[EpisodeRow] {
        &self.rows
    }
}

/// p50, p99 and max of latencies in ns, in milliseconds (nearest rank).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Latency {
    /// Frames measured.
    pub frames: usize,
    /// Median, ms.
    pub p50_ms: f64,
    /// 99th percentile, ms.
    pub p99_ms: f64,
    /// Largest, ms.
    pub max_ms: f64,
}

/// Latency statistics of `ns` (sorted in place); `None` for no frames.
pub fn latency(ns: &mut [u64]) -> Option<Latency> {
    if ns.is_empty() {
        return None;
    }
    ns.sort_unstable();
    let rank = |p: f64| ns[((p * ns.len() as f64).ceil() as usize).clamp(1, ns.len()) - 1];
    let ms = |v: u64| v as f64 / 1e6;
    Some(Latency {
        frames: ns.len(),
        p50_ms: ms(rank(0.50)),
        p99_ms: ms(rank(0.99)),
        max_ms: ms(ns[ns.len() - 1]),
    })
}

/// What `{run_dir}/summary.json` holds.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// Profile name.
    pub profile: String,
    /// The task sentence.
    pub task: String,
    /// Recording id of the run.
    pub recording_id: String,
    /// Successful episodes.
    pub successes: usize,
    /// Episodes asked for.
    pub episodes: u64,
    /// One row per episode.
    pub rows: Vec<EpisodeRow>,
    /// Capture-to-command latency over every executed command.
    pub latency: Option<Latency>,
}

impl Summary {
    /// The summary of a driver's run.
    pub fn new(
        profile: &str,
        task: &TaskSpec,
        recording_id: &str,
        episodes: u64,
        rows: &[EpisodeRow],
        latency: Option<Latency>,
    ) -> Summary {
        Summary {
            profile: profile.to_owned(),
            task: task.to_string(),
            recording_id: recording_id.to_owned(),
            successes: rows.iter().filter(|r| r.success).count(),
            episodes,
            rows: rows.to_vec(),
            latency,
        }
    }

    /// The table printed at the end of `asor up --episodes`.
    pub fn table(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let _ = writeln!(s, "task: {}", self.task);
        let _ = writeln!(
            s,
            "{:>7}  {:<16} {:>8} {:>7} {:>6}",
            "episode", "outcome", "seconds", "frames", "late"
        );
        for r in &self.rows {
            let _ = writeln!(
                s,
                "{:>7}  {:<16} {:>8.1} {:>7} {:>6}",
                r.episode, r.outcome, r.seconds, r.frames, r.late_frames
            );
        }
        let _ = writeln!(s, "success {}/{}", self.successes, self.episodes);
        match &self.latency {
            Some(l) => {
                let _ = writeln!(
                    s,
                    "capture -> command latency over {} frames: p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms",
                    l.frames, l.p50_ms, l.p99_ms, l.max_ms
                );
            }
            None => {
                let _ = writeln!(s, "capture -> command latency: no command executed");
            }
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use asor_proto::{Header, Outcome};

    const S: Duration = Duration::from_secs(1);

    fn episode(id: u64, outcome: Outcome) -> Episode {
        Episode {
            header: Header {
                episode_id: id,
                ..Header::new("sim")
            },
            task: "pick up the red bowl".parse().unwrap(),
            outcome,
            seconds: 12.5,
            frames: 25,
            late_frames: 1,
            seed: 99,
            start_distance_m: 0.3,
            min_distance_m: 0.1,
        }
    }

    #[test]
    fn republishes_every_second_until_the_episode_ends() {
        let t0 = Instant::now();
        let mut d = Driver::new(2, 100 * S);
        assert_eq!(d.poll(t0), Step::Publish(1));
        assert_eq!(d.poll(t0 + S / 2), Step::Wait);
        assert_eq!(d.next_deadline(), Some(t0 + S));
        assert_eq!(d.poll(t0 + S), Step::Publish(1));
        assert!(
            !d.on_episode(&episode(7, Outcome::Success)),
            "another id is ignored"
        );
        assert!(d.on_episode(&episode(1, Outcome::Success)));
        assert_eq!(d.poll(t0 + S), Step::Publish(2), "the next at once");
        assert!(d.on_episode(&episode(2, Outcome::Timeout)));
        assert_eq!(d.poll(t0 + 2 * S), Step::Done);
        assert_eq!(d.next_deadline(), None);
        let r = d.rows();
        assert_eq!(r.len(), 2);
        assert!(r[0].success && !r[1].success);
        assert_eq!((r[0].frames, r[0].late_frames, r[0].seed), (25, 1, 99));
        assert_eq!(r[1].outcome, "timeout");
    }

    #[test]
    fn an_unanswered_episode_times_out_and_the_next_starts() {
        let t0 = Instant::now();
        let mut d = Driver::new(2, 10 * S);
        assert_eq!(d.poll(t0), Step::Publish(1));
        assert_eq!(d.poll(t0 + 10 * S), Step::Publish(2));
        assert_eq!(d.rows()[0].outcome, "no answer");
        assert_eq!(d.poll(t0 + 20 * S), Step::Done);
        assert_eq!(d.rows().len(), 2);
        assert_eq!(episode_timeout(60.0), Duration::from_secs(240));
    }

    #[test]
    fn latency_percentiles_by_nearest_rank() {
        assert_eq!(latency(&mut []), None);
        let mut v: Vec<u64> = (1..=100).rev().map(|ms| ms * 1_000_000).collect();
        let l = latency(&mut v).unwrap();
        assert_eq!(
            (l.frames, l.p50_ms, l.p99_ms, l.max_ms),
            (100, 50.0, 99.0, 100.0)
        );
        let l = latency(&mut [3_000_000]).unwrap();
        assert_eq!((l.p50_ms, l.p99_ms, l.max_ms), (3.0, 3.0, 3.0));
    }

    #[test]
    fn summary_counts_successes_and_prints_a_table() {
        let t0 = Instant::now();
        let mut d = Driver::new(2, 10 * S);
        d.poll(t0);
        d.on_episode(&episode(1, Outcome::Success));
        d.poll(t0);
        d.on_episode(&episode(2, Outcome::TargetFell));
        let task: TaskSpec = "pick up the red bowl".parse().unwrap();
        let s = Summary::new(
            "p",
            &task,
            "rec",
            2,
            d.rows(),
            latency(&mut [1_000_000, 2_000_000]),
        );
        assert_eq!(s.successes, 1);
        let t = s.table();
        assert!(t.contains("success 1/2"), "{t}");
        assert!(t.contains("target off table"), "{t}");
        assert!(t.contains("p50 1.0 ms"), "{t}");
        let json = serde_json::to_value(&s).unwrap();
        assert_eq!(json["rows"][0]["outcome"], "success");
        assert_eq!(json["latency"]["frames"], 2);
    }
}
