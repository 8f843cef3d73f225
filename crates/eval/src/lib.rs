//! Closed-loop evaluation of a visuomotor policy in the simulated AL5D
//! tabletop: the paper's trial protocol (a task, a scene with or without
//! clutter, two minutes to succeed), success rates with Wilson intervals,
//! Markdown / CSV / JSON reports, a PNG chart and per-trial Rerun recordings.
//!
//! A policy implements [`Policy`]: it is reset at the start of each trial and
//! asked for a command every [`Policy::period_steps`] control steps (0.1 s
//! each), seeing the camera frame rendered at [`Policy::input_size`]. Its
//! command is the authors' dataset row, converted to servo pulses with
//! [`asor_world::Pulses::from_dataset_row`] and held until the next policy
//! step. [`evaluate`] runs every (task, clutter, trial) of an [`EvalConfig`]
//! on worker threads and returns an [`EvalReport`].
//!
//! A [`BatchPolicy`] runs several trials ("lanes") at once: each worker of
//! [`evaluate_batched`] steps its lanes' simulators in lockstep and asks for
//! all their commands in one call, so that a network can batch its forward
//! passes. Every trial still follows the rules below on its own.
//!
//! ## Speed
//! `asor eval` of the shipped `asor-ea-cpu` checkpoint (10 tasks × 2 clutter
//! conditions, 120 s limit, ~180 policy steps a trial) on this 2-core
//! machine: 124 trials a minute against 110 before its candle ops ran on the
//! workers' threads (1.13×; 4 × 60 trials each, alternated, results
//! identical, load average 3.3–5.3 from a training run and builds, so the
//! evaluation had about one core), 0.48 CPU s a trial against 0.54. On two
//! idle cores that is ~250 trials a minute (computed from the CPU time, not
//! measured). 88 % of the CPU time is the policy's forward passes, most of
//! it convolutions; see `asor-cli`'s `policy` module for the split.
//!
//! ## Episode rules
//! * The scene is `SceneSpec::for_task(task, clutter, trial_seed)` with the
//!   trial seed from [`trial_seed`]; a layout the generator cannot place is
//!   redrawn with the recorder's attempt rule (see [`scene_for_trial`]).
//! * After every control step the harness reads `Sim::outcome()`: success
//!   ends the trial at once; a target that fell off the table ends it as a
//!   failure (`target off table`: `!on_table` and its lowest point more than
//!   [`FELL_BELOW`] below the table top; neither task can succeed any more);
//!   otherwise it ends after `max_seconds` of simulated time (`timeout`).
//! * A row with a non-finite value is a rejected command: nothing is sent and
//!   the arm keeps its previous targets. A row whose pulses leave a servo's
//!   safe range is sent; the simulator refuses those channels (they keep
//!   their targets) and the command also counts as rejected.

mod chart;
mod expert;
mod font;
mod report;
mod rrd;
mod run;
mod stats;

pub use chart::{ChartSeries, comparison_chart_png, grouped_bar_chart};
pub use expert::ExpertPolicy;
pub use report::{CELLS_HEADER, TRIALS_HEADER, comparison_markdown};
pub use rrd::TrialRecorder;
pub use run::{
    FELL_BELOW, Solo, as_worker, evaluate, evaluate_batched, run_trial, scene_for_trial,
    target_fell, trial_seed,
};
pub use stats::wilson;

use asor_proto::TaskSpec;
use asor_world::Clutter;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Why an evaluation could not run or finish.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// The policy failed (model error, bad input, used before `reset`).
    #[error("policy error: {0}")]
    Policy(String),
    /// The configuration cannot be run.
    #[error("bad evaluation config: {0}")]
    Config(String),
    /// No scene could be drawn for a trial.
    #[error("no scene for {task} at clutter {clutter} (seed {seed}): {source}")]
    Scene {
        /// The task.
        task: TaskSpec,
        /// The clutter level.
        clutter: String,
        /// The last seed tried.
        seed: u64,
        /// The generator's error.
        source: asor_world::scene::SceneError,
    },
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Writing a Rerun recording failed.
    #[error("rerun recording {path}: {message}")]
    Rerun {
        /// The `.rrd` file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// Encoding an image failed.
    #[error("image {path}: {message}")]
    Image {
        /// The image file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// A worker thread panicked.
    #[error("an evaluation worker panicked")]
    WorkerPanicked,
}

/// What a policy sees each policy step. Learned policies must read only
/// `frame`; `sim` is there for privileged baselines (the scripted expert) and
/// for tests.
pub struct Observation<'a> {
    /// The camera frame, `input_size()`² RGB, rendered with the episode's look.
    pub frame: &'a image::RgbImage,
    /// The simulator (privileged state; learned policies must not read it).
    pub sim: &'a asor_world::Sim,
    /// Control steps (0.1 s each) taken since the start of the trial: the
    /// frame shows the scene at `step · 0.1` s. With `period_steps() = p` the
    /// policy sees steps 0, p, 2p, …
    pub step: u32,
}

/// Optional pictures a policy can return for the per-trial Rerun recording.
#[derive(Debug, Clone, Default)]
pub struct PolicyViz {
    /// The attention map (logged at `/policy/attention`).
    pub attention: Option<image::GrayImage>,
    /// The attention-masked input (logged at `/policy/masked`).
    pub masked: Option<image::RgbImage>,
    /// The generator's reconstruction (logged at `/policy/reconstruction`).
    pub reconstruction: Option<image::RgbImage>,
}

/// A policy's command for the next `period_steps()` control steps.
#[derive(Debug, Clone, Default)]
pub struct PolicyAction {
    /// The authors' dataset row `[open flag, joint1..joint5 as pulse / 2000, 0]`
    /// (see [`asor_world::Pulses::from_dataset_row`] for the conversion).
    pub row: [f32; 7],
    /// Pictures for the recording (ignored when the trial is not recorded).
    pub viz: PolicyViz,
    /// The confidence gate holds the arm: the row is not executed, the arm
    /// is commanded to stay where it is (what the arm bridge does).
    pub hold: bool,
    /// The policy's confidence in the row, if it measures one.
    pub confidence: Option<asor_proto::Confidence>,
}

/// A closed-loop controller of the arm.
pub trait Policy {
    /// A name for reports (e.g. `asor-ea`, `expert`).
    fn name(&self) -> String;
    /// Side of the square frames the policy reads; frames are rendered at this size.
    fn input_size(&self) -> u32;
    /// Control steps (0.1 s each) between policy steps; the command is held
    /// in between. Must be at least 1.
    fn period_steps(&self) -> u32;
    /// Starts a new episode of `task`; `trial_seed` is the seed the scene was
    /// drawn from (a stochastic policy may seed its sampling from it).
    fn reset(&mut self, task: TaskSpec, trial_seed: u64) -> Result<(), EvalError>;
    /// The command for the current observation.
    fn act(&mut self, obs: &Observation) -> Result<PolicyAction, EvalError>;
}

impl<P: Policy + ?Sized> Policy for Box<P> {
    fn name(&self) -> String {
        (**self).name()
    }
    fn input_size(&self) -> u32 {
        (**self).input_size()
    }
    fn period_steps(&self) -> u32 {
        (**self).period_steps()
    }
    fn reset(&mut self, task: TaskSpec, trial_seed: u64) -> Result<(), EvalError> {
        (**self).reset(task, trial_seed)
    }
    fn act(&mut self, obs: &Observation) -> Result<PolicyAction, EvalError> {
        (**self).act(obs)
    }
}

/// A closed-loop controller of several independent episodes at once
/// ("lanes"), so that their forward passes can share one batch.
///
/// The contract that keeps trials independent: the command for a lane
/// depends only on that lane's episode (its task, its trial seed, the
/// observations since its last [`BatchPolicy::reset_lane`]), never on which
/// other lanes are in the same call or what they hold. Then
/// [`evaluate_batched`] gives the same results whatever the thread count,
/// lane count and order.
pub trait BatchPolicy {
    /// A name for reports.
    fn name(&self) -> String;
    /// Side of the square frames the policy reads.
    fn input_size(&self) -> u32;
    /// Control steps between policy steps (at least 1).
    fn period_steps(&self) -> u32;
    /// How many episodes it runs at once (at least 1).
    fn lanes(&self) -> usize;
    /// Starts a new episode of `task` in `lane` (`< lanes()`); the other
    /// lanes are untouched.
    fn reset_lane(&mut self, lane: usize, task: TaskSpec, trial_seed: u64)
    -> Result<(), EvalError>;
    /// One command per `(lane, observation)`, in the same order; each lane
    /// appears at most once.
    fn act_lanes(
        &mut self,
        steps: &[(usize, Observation<'_>)],
    ) -> Result<Vec<PolicyAction>, EvalError>;
}

/// What to evaluate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalConfig {
    /// Tasks, in report order.
    pub tasks: Vec<TaskSpec>,
    /// Clutter conditions, in report order (e.g. `[Clutter::NONE, Clutter::PAPER]`).
    pub clutter: Vec<Clutter>,
    /// Trials per (task, clutter) cell.
    pub trials: usize,
    /// Master seed; every trial's randomness derives from it (see [`trial_seed`]).
    pub seed: u64,
    /// Time limit of a trial in simulated seconds (the paper's 2 minutes: 120).
    pub max_seconds: f32,
    /// Worker threads (0: one per available core). Results do not depend on it.
    pub threads: usize,
    /// Where to write per-trial `.rrd` recordings, if anywhere.
    pub rrd_dir: Option<PathBuf>,
    /// Record the first this-many trials of every cell (when `rrd_dir` is set).
    pub rrd_trials: usize,
}

impl EvalConfig {
    /// The paper's protocol for `tasks`: clean and 2–3 distractors, 120 s,
    /// no recordings, all cores.
    pub fn paper(tasks: Vec<TaskSpec>, trials: usize, seed: u64) -> EvalConfig {
        EvalConfig {
            tasks,
            clutter: vec![Clutter::NONE, Clutter::PAPER],
            trials,
            seed,
            max_seconds: 120.0,
            threads: 0,
            rrd_dir: None,
            rrd_trials: 0,
        }
    }
}

/// The result of one trial.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrialResult {
    /// The task.
    pub task: TaskSpec,
    /// The clutter condition (`Clutter`'s display form: `none`, `2-3`, …).
    pub clutter: String,
    /// Distractors actually in the scene.
    pub clutter_count: usize,
    /// Trial index within its cell.
    pub trial: usize,
    /// Seed of the scene (and of the policy's reset).
    pub seed: u64,
    /// The task's success rule held before the time limit.
    pub success: bool,
    /// Simulated seconds until the trial ended.
    pub seconds: f32,
    /// Why it ended: `success`, `timeout` or `target off table`.
    pub reason: String,
    /// Commands not executed in full: non-finite rows plus rows with a
    /// channel outside its safe range.
    pub rejected_commands: u64,
    /// Policy steps (calls to `act`).
    pub policy_steps: u64,
    /// Path length of the grasp point over the trial (m); 0 for an arm that never moved.
    pub tool_travel_m: f32,
    /// Final height of the target's lowest point above the table (m).
    pub lift_m: f32,
    /// Final displacement of the target along +x (m).
    pub dx_m: f32,
    /// Whether the gripper held the target at the end.
    pub held: bool,
    /// Policy steps the confidence gate held the arm.
    #[serde(default)]
    pub gate_held_steps: u64,
    /// Policy steps whose confidence margin was below 0 (the 1st
    /// percentile of the calibration frames), held or not.
    #[serde(default)]
    pub low_confidence_steps: u64,
}

/// Success counts of one (task, clutter) cell.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CellResult {
    /// The task.
    pub task: TaskSpec,
    /// The clutter condition.
    pub clutter: String,
    /// Trials that succeeded.
    pub successes: usize,
    /// Trials run.
    pub trials: usize,
    /// `successes / trials`.
    pub rate: f64,
    /// Wilson score interval at 95 % (z = 1.96).
    pub wilson95: (f64, f64),
}

/// Success counts pooled over tasks (the overall row of a clutter condition).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tally {
    /// Trials that succeeded.
    pub successes: usize,
    /// Trials run.
    pub trials: usize,
    /// `successes / trials`.
    pub rate: f64,
    /// Wilson score interval at 95 % (z = 1.96).
    pub wilson95: (f64, f64),
}

impl Tally {
    /// Counts with their rate and 95 % Wilson interval.
    pub fn new(successes: usize, trials: usize) -> Tally {
        Tally {
            successes,
            trials,
            rate: if trials == 0 {
                0.0
            } else {
                successes as f64 / trials as f64
            },
            wilson95: wilson(successes, trials, 1.96),
        }
    }
}

/// Everything an evaluation measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// The policy's name.
    pub policy: String,
    /// The policy's input size.
    pub input_size: u32,
    /// The policy's period in control steps.
    pub period_steps: u32,
    /// The configuration that was run.
    pub config: EvalConfig,
    /// The simulator version (`asor_world::SIM_VERSION`).
    pub simulator: String,
    /// Every trial, sorted by (task, clutter, trial) in config order.
    pub trials: Vec<TrialResult>,
    /// One cell per (task, clutter), in config order.
    pub cells: Vec<CellResult>,
    /// Per clutter condition (config order), all tasks pooled.
    pub overall: Vec<(String, Tally)>,
    /// Wall-clock seconds the evaluation took.
    pub wall_seconds: f64,
}
