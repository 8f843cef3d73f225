//! The simulator's pure core: episodes, the serial line, the control clock.
//!
//! No zenoh and no clock reads: the shell passes the wall time in
//! nanoseconds since the Unix epoch, and publishes what [`Core::advance`]
//! returns. The episode loop mirrors `asor_eval::run_trial` step for step, so
//! a pipeline episode of a task and seed is the scene `asor eval` draws.

use crate::SERVICE;
use asor_eval::{EvalError, scene_for_trial, target_fell, trial_seed};
use asor_proto::{Episode, Frame, Header, Outcome, TaskSpec};
use asor_runtime::Wake;
use asor_ssc32::protocol::INIT_PULSES;
use asor_ssc32::{Calibration, Receiver};
use asor_world::{Clutter, Pulses, Sim, SimConfig};

/// How control steps are timed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, clap::ValueEnum)]
pub enum Clock {
    /// After each frame, wait for the arm's answer (an `ArmState` of that
    /// frame or later), up to the lockstep timeout; steps between frames run
    /// at once.
    #[default]
    Lockstep,
    /// Every control step takes 100 ms of wall time; the newest servo
    /// targets are applied, whatever has arrived.
    Realtime,
}

/// Settings of the core.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoreConfig {
    /// Distractors per scene.
    pub clutter: Clutter,
    /// Master seed (as `asor eval --seed`).
    pub seed: u64,
    /// Side of the rendered frame.
    pub camera_size: u32,
    /// A frame every this many control steps.
    pub frame_every: u32,
    /// Episode time limit in seconds.
    pub max_seconds: f32,
    /// Timing of control steps.
    pub clock: Clock,
    /// Longest wait for the arm in lockstep, in ns.
    pub lockstep_timeout_ns: u64,
}

impl Default for CoreConfig {
    fn default() -> Self {
        CoreConfig {
            clutter: Clutter::PAPER,
            seed: 0,
            camera_size: 64,
            frame_every: 5,
            max_seconds: 60.0,
            clock: Clock::Lockstep,
            lockstep_timeout_ns: 3_000_000_000,
        }
    }
}

/// Why an episode could not start.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The scene generator cannot place this task.
    #[error("episode {episode_id} ({task}): {source}")]
    Scene {
        /// The episode.
        episode_id: u64,
        /// Its task.
        task: TaskSpec,
        /// Why.
        source: EvalError,
    },
}

/// What one [`Core::advance`] produced.
#[derive(Debug, Clone, PartialEq)]
pub struct Advance {
    /// A rendered frame to publish.
    pub frame: Option<Frame>,
    /// An episode that ended.
    pub episode: Option<Episode>,
    /// When to call again.
    pub next: Wake,
}

struct Run {
    id: u64,
    task: TaskSpec,
    seed: u64,
    sim: Sim,
    /// Control steps taken.
    k: u32,
    max_steps: u32,
    frames: u64,
    late_frames: u64,
    /// Whether the frame of step `k` is out.
    published: bool,
    /// Lockstep: the frame awaiting the arm's answer and when it went out.
    awaiting: Option<(u64, u64)>,
    /// Realtime: when the next control step is due.
    due_ns: u64,
    /// Gripper–target distance at the start and the smallest since (m).
    start_distance: f32,
    min_distance: f32,
}

/// Distance from the grasp point to the target's centre (m); 0 without a target.
fn tool_to_target(sim: &Sim) -> f32 {
    let Some(i) = sim.spec().target else {
        return 0.0;
    };
    let t = sim.joints().forward().tool;
    let p = sim.object_pose(i).translation;
    ((t[0] - p[0]).powi(2) + (t[1] - p[1]).powi(2) + (t[2] - p[2]).powi(2)).sqrt()
}

/// The simulator process without its I/O.
pub struct Core {
    cfg: CoreConfig,
    receiver: Receiver,
    /// Serial lines arrived since targets were last applied.
    fresh: bool,
    run: Option<Run>,
    /// The (episode id, task) of the last task that started (or failed to start) an episode.
    last_task: Option<(u64, TaskSpec)>,
    next_frame_id: u64,
    frame_seq: u64,
    episode_seq: u64,
}

impl std::fmt::Debug for Core {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Core")
            .field("cfg", &self.cfg)
            .field("episode", &self.run.as_ref().map(|r| r.id))
            .finish_non_exhaustive()
    }
}

impl Core {
    /// A core with no episode running. The serial line starts at the
    /// authors' init pose (what the bridge's init line sets).
    pub fn new(cfg: CoreConfig) -> Core {
        Core {
            cfg: CoreConfig {
                frame_every: cfg.frame_every.max(1),
                camera_size: cfg.camera_size.max(1),
                ..cfg
            },
            receiver: Receiver::new(Calibration::NONE, INIT_PULSES),
            fresh: false,
            run: None,
            last_task: None,
            // Frame ids start at 1, so an arm state about no frame (id 0)
            // never answers one.
            next_frame_id: 1,
            frame_seq: 0,
            episode_seq: 0,
        }
    }

    /// The settings.
    pub fn config(&self) -> &CoreConfig {
        &self.cfg
    }

    /// The running episode's id.
    pub fn episode_id(&self) -> Option<u64> {
        self.run.as_ref().map(|r| r.id)
    }

    /// The running episode's simulation.
    pub fn sim(&self) -> Option<&Sim> {
        self.run.as_ref().map(|r| &r.sim)
    }

    /// The seed the running episode's scene was drawn from.
    pub fn episode_seed(&self) -> Option<u64> {
        self.run.as_ref().map(|r| r.seed)
    }

    /// Serial lines that did not parse, since the start.
    pub fn serial_malformed(&self) -> u64 {
        self.receiver.malformed()
    }

    /// The servo targets of the serial line now.
    pub fn serial_pulses(&self) -> [u16; 6] {
        self.receiver.pulses()
    }

    /// A task arrived. A new (episode id, task) starts an episode (aborting
    /// the running one, which is returned); a republished one does nothing.
    /// On an unplaceable scene no episode runs and the error is returned
    /// (once: the republished task is then a no-op too).
    pub fn start_episode(
        &mut self,
        task: TaskSpec,
        episode_id: u64,
        now_ns: u64,
    ) -> Result<Option<Episode>, SimError> {
        if self.last_task == Some((episode_id, task)) {
            return Ok(None);
        }
        self.last_task = Some((episode_id, task));
        let aborted = self
            .run
            .take()
            .map(|r| self.finish(r, Outcome::Aborted, now_ns));
        let seed = trial_seed(self.cfg.seed, &task, self.cfg.clutter, episode_id as usize);
        let (spec, seed) =
            scene_for_trial(task, self.cfg.clutter, seed).map_err(|source| SimError::Scene {
                episode_id,
                task,
                source,
            })?;
        // As in `run_trial`: the harness counts steps, the simulator's own
        // limit has a margin.
        let sim_cfg = SimConfig {
            time_limit: self.cfg.max_seconds + 1.0,
            ..SimConfig::default()
        };
        let max_steps = (self.cfg.max_seconds / sim_cfg.control_period).round() as u32;
        // Lines from before the episode do not move its arm.
        self.fresh = false;
        let sim = Sim::new(&spec, sim_cfg);
        let d0 = tool_to_target(&sim);
        self.run = Some(Run {
            id: episode_id,
            task,
            seed,
            sim,
            k: 0,
            max_steps,
            frames: 0,
            late_frames: 0,
            published: false,
            awaiting: None,
            due_ns: now_ns,
            start_distance: d0,
            min_distance: d0,
        });
        Ok(aborted)
    }

    /// Bytes from the serial line; malformed lines are counted and ignored.
    /// Returns how many lines parsed.
    pub fn on_serial(&mut self, bytes: &[u8]) -> usize {
        let n = self.receiver.push(bytes).len();
        if n > 0 {
            self.fresh = true;
        }
        n
    }

    /// The arm reported its state: in lockstep, an answer to the awaited
    /// frame (same episode, frame id at least the awaited one) releases it.
    /// Returns whether it did.
    pub fn on_arm_state(&mut self, h: &Header) -> bool {
        let Some(run) = &mut self.run else {
            return false;
        };
        match run.awaiting {
            Some((f, _)) if h.episode_id == run.id && h.frame_id >= f => {
                run.awaiting = None;
                true
            }
            _ => false,
        }
    }

    fn apply_serial(&mut self) {
        if let Some(run) = &mut self.run
            && self.fresh
        {
            run.sim.command(&Pulses(self.receiver.pulses()));
            self.fresh = false;
        }
    }

    /// Moves the episode on as far as it can at `now_ns`: publishes the
    /// frame due, waits for the arm (lockstep) or the wall clock (realtime),
    /// or takes one control step and judges it.
    pub fn advance(&mut self, now_ns: u64) -> Advance {
        let idle = Advance {
            frame: None,
            episode: None,
            next: Wake::Idle,
        };
        let Some(run) = &mut self.run else {
            return idle;
        };
        if run.k >= run.max_steps {
            return self.end(Outcome::Timeout, now_ns);
        }
        let frame_due = run.k.is_multiple_of(self.cfg.frame_every) && !run.published;
        if frame_due {
            run.published = true;
            run.frames += 1;
            let frame_id = self.next_frame_id;
            self.next_frame_id += 1;
            let r = run.sim.render(self.cfg.camera_size);
            let frame = Frame {
                header: Header {
                    seq: self.frame_seq,
                    capture_ns: now_ns,
                    frame_id,
                    episode_id: run.id,
                    ..Header::new(SERVICE.name)
                },
                width: r.width,
                height: r.height,
                rgb: r.rgb,
            };
            self.frame_seq += 1;
            let next = match self.cfg.clock {
                Clock::Lockstep => {
                    run.awaiting = Some((frame_id, now_ns));
                    Wake::At(now_ns.saturating_add(self.cfg.lockstep_timeout_ns))
                }
                Clock::Realtime => Wake::Now,
            };
            return Advance {
                frame: Some(frame),
                episode: None,
                next,
            };
        }
        match self.cfg.clock {
            Clock::Lockstep => {
                if let Some((_, sent)) = run.awaiting {
                    let deadline = sent.saturating_add(self.cfg.lockstep_timeout_ns);
                    if now_ns < deadline {
                        return Advance {
                            frame: None,
                            episode: None,
                            next: Wake::At(deadline),
                        };
                    }
                    run.late_frames += 1;
                    run.awaiting = None;
                }
            }
            Clock::Realtime => {
                if now_ns < run.due_ns {
                    return Advance {
                        frame: None,
                        episode: None,
                        next: Wake::At(run.due_ns),
                    };
                }
                // Paced from the schedule, not from now, so the rate holds;
                // a step more than one period late restarts the schedule.
                run.due_ns = run.due_ns.saturating_add(100_000_000).max(now_ns);
            }
        }
        self.apply_serial();
        let Some(run) = &mut self.run else {
            return idle;
        };
        run.sim.step();
        run.k += 1;
        run.published = false;
        run.min_distance = run.min_distance.min(tool_to_target(&run.sim));
        let o = run.sim.outcome();
        if o.success {
            return self.end(Outcome::Success, now_ns);
        }
        if target_fell(&o) {
            return self.end(Outcome::TargetFell, now_ns);
        }
        let next = match (self.cfg.clock, self.run.as_ref()) {
            (Clock::Realtime, Some(r)) => Wake::At(r.due_ns),
            _ => Wake::Now,
        };
        Advance {
            frame: None,
            episode: None,
            next,
        }
    }

    fn end(&mut self, outcome: Outcome, now_ns: u64) -> Advance {
        let episode = self.run.take().map(|r| self.finish(r, outcome, now_ns));
        Advance {
            frame: None,
            episode,
            next: Wake::Idle,
        }
    }

    fn finish(&mut self, run: Run, outcome: Outcome, now_ns: u64) -> Episode {
        let dt = run.sim.config().control_period;
        let e = Episode {
            header: Header {
                seq: self.episode_seq,
                capture_ns: now_ns,
                frame_id: self.next_frame_id - 1,
                episode_id: run.id,
                ..Header::new(SERVICE.name)
            },
            task: run.task,
            outcome,
            seconds: run.k as f32 * dt,
            frames: run.frames,
            late_frames: run.late_frames,
            seed: run.seed,
            start_distance_m: run.start_distance,
            min_distance_m: run.min_distance,
        };
        self.episode_seq += 1;
        e
    }
}

/// The Markdown the simulator logs for an ended episode.
pub fn episode_text(e: &Episode) -> String {
    format!(
        "**episode {}**: {}\n\n{} after {:.1} s, {} frames ({} late), seed {}",
        e.header.episode_id,
        e.task,
        e.outcome.name(),
        e.seconds,
        e.frames,
        e.late_frames,
        e.seed
    )
}
