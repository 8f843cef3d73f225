//! Trials run in lockstep ([`evaluate_batched`]) are the same trials as one
//! at a time ([`evaluate`] / [`run_trial`]): same outcome, same seconds,
//! same everything, whatever the lane and thread counts; and the harness
//! checks what a batched policy hands back.

use asor_eval::{
    BatchPolicy, EvalConfig, EvalError, ExpertPolicy, Observation, Policy, PolicyAction, PolicyViz,
    evaluate, evaluate_batched, run_trial, trial_seed,
};
use asor_proto::TaskSpec;
use asor_world::{Clutter, Rng};
use std::sync::Mutex;

/// One pick-up and one push.
const TASKS: [TaskSpec; 2] = [TaskSpec::PAPER[0], TaskSpec::PAPER[8]];

fn config(trials: usize, max_seconds: f32, threads: usize) -> EvalConfig {
    EvalConfig {
        tasks: TASKS.to_vec(),
        clutter: vec![Clutter::NONE, Clutter::PAPER],
        trials,
        seed: 11,
        max_seconds,
        threads,
        rrd_dir: None,
        rrd_trials: 0,
    }
}

fn no_progress(_: usize, _: usize) {}

/// A random walk seeded by the trial seed that also reads the frame, so
/// that any mix-up of frames, lanes or steps between trials shows.
#[derive(Clone)]
struct Walk {
    rng: Rng,
    row: [f32; 7],
}

impl Walk {
    fn new() -> Walk {
        Walk {
            rng: Rng::new(0),
            row: [0.0; 7],
        }
    }
}

impl Policy for Walk {
    fn name(&self) -> String {
        "walk".into()
    }
    fn input_size(&self) -> u32 {
        20
    }
    fn period_steps(&self) -> u32 {
        3
    }
    fn reset(&mut self, _: TaskSpec, trial_seed: u64) -> Result<(), EvalError> {
        self.rng = Rng::new(trial_seed);
        self.row = [f32::NAN; 7];
        Ok(())
    }
    fn act(&mut self, obs: &Observation) -> Result<PolicyAction, EvalError> {
        if obs.step == 0 {
            self.row = obs.sim.joints().to_pulses().to_dataset_row(1.0);
        }
        // The frame steers the walk: mean red of the image, in [0, 1].
        let raw = obs.frame.as_raw();
        let red = raw.iter().step_by(3).map(|&v| f32::from(v)).sum::<f32>()
            / (255.0 * (raw.len() / 3) as f32);
        for v in &mut self.row[1..6] {
            *v += self.rng.range(-0.01, 0.01) + 0.004 * (red - 0.5);
        }
        self.row[0] = f32::from(u8::from(self.rng.chance(0.5)));
        Ok(PolicyAction {
            row: self.row,
            viz: PolicyViz::default(),
            ..PolicyAction::default()
        })
    }
}

/// Any [`Policy`] as a batched one: one copy per lane. Logs the size of
/// every call, to show that calls really were batched.
struct Many<P> {
    lanes: Vec<P>,
    calls: &'static Mutex<Vec<usize>>,
}

impl<P: Policy> BatchPolicy for Many<P> {
    fn name(&self) -> String {
        self.lanes[0].name()
    }
    fn input_size(&self) -> u32 {
        self.lanes[0].input_size()
    }
    fn period_steps(&self) -> u32 {
        self.lanes[0].period_steps()
    }
    fn lanes(&self) -> usize {
        self.lanes.len()
    }
    fn reset_lane(&mut self, lane: usize, task: TaskSpec, seed: u64) -> Result<(), EvalError> {
        self.lanes[lane].reset(task, seed)
    }
    fn act_lanes(
        &mut self,
        steps: &[(usize, Observation<'_>)],
    ) -> Result<Vec<PolicyAction>, EvalError> {
        self.calls.lock().unwrap().push(steps.len());
        steps
            .iter()
            .map(|(l, obs)| self.lanes[*l].act(obs))
            .collect()
    }
}

#[test]
fn lockstep_trials_are_the_trials_run_one_at_a_time() {
    static CALLS: Mutex<Vec<usize>> = Mutex::new(Vec::new());
    let cfg = config(5, 8.0, 1);
    let alone = evaluate(&cfg, || Ok(Walk::new()), &no_progress).unwrap();
    for (lanes, threads) in [(1, 1), (3, 1), (4, 2), (16, 2)] {
        CALLS.lock().unwrap().clear();
        let batched = evaluate_batched(
            &EvalConfig {
                threads,
                ..cfg.clone()
            },
            || {
                Ok(Many {
                    lanes: vec![Walk::new(); lanes],
                    calls: &CALLS,
                })
            },
            &no_progress,
        )
        .unwrap();
        assert_eq!(
            batched.trials, alone.trials,
            "{lanes} lanes, {threads} threads"
        );
        assert_eq!(batched.cells, alone.cells);
        let calls = CALLS.lock().unwrap();
        let widest = calls.iter().copied().max().unwrap_or(0);
        // 20 trials: each of the threads keeps its share (at most `lanes`) running.
        assert_eq!(widest, lanes.min(20usize.div_ceil(threads)), "{calls:?}");
    }
    // The same trial through run_trial.
    let t = &alone.trials[7];
    let task = t.task;
    let clutter = cfg.clutter[usize::from(t.clutter != "none")];
    let mut walk = Walk::new();
    let seed = trial_seed(cfg.seed, &task, clutter, t.trial);
    let r = run_trial(
        &mut walk,
        task,
        clutter,
        t.trial,
        seed,
        cfg.max_seconds,
        None,
    )
    .unwrap();
    assert_eq!(&r, t);
    assert!(alone.trials.iter().all(|t| t.tool_travel_m > 0.0));
}

#[test]
fn the_expert_in_lockstep_succeeds_in_the_same_trials() {
    static CALLS: Mutex<Vec<usize>> = Mutex::new(Vec::new());
    let cfg = config(2, 40.0, 2);
    let alone = evaluate(&cfg, || Ok(ExpertPolicy::new(16)), &no_progress).unwrap();
    let batched = evaluate_batched(
        &cfg,
        || {
            Ok(Many {
                lanes: vec![ExpertPolicy::new(16); 3],
                calls: &CALLS,
            })
        },
        &no_progress,
    )
    .unwrap();
    assert_eq!(batched.trials, alone.trials);
    // Trials end at different times, and finished lanes take the next trial.
    let seconds: Vec<f32> = alone.trials.iter().map(|t| t.seconds).collect();
    assert!(seconds.iter().any(|&s| s != seconds[0]), "{seconds:?}");
    assert!(alone.trials.iter().filter(|t| t.success).count() >= 6);
}

/// Hands back one command too few.
struct Short;

impl BatchPolicy for Short {
    fn name(&self) -> String {
        "short".into()
    }
    fn input_size(&self) -> u32 {
        8
    }
    fn period_steps(&self) -> u32 {
        1
    }
    fn lanes(&self) -> usize {
        2
    }
    fn reset_lane(&mut self, _: usize, _: TaskSpec, _: u64) -> Result<(), EvalError> {
        Ok(())
    }
    fn act_lanes(
        &mut self,
        steps: &[(usize, Observation<'_>)],
    ) -> Result<Vec<PolicyAction>, EvalError> {
        Ok(vec![PolicyAction::default(); steps.len().saturating_sub(1)])
    }
}

/// Claims to run no episodes at all.
struct NoLanes;

impl BatchPolicy for NoLanes {
    fn name(&self) -> String {
        "none".into()
    }
    fn input_size(&self) -> u32 {
        8
    }
    fn period_steps(&self) -> u32 {
        1
    }
    fn lanes(&self) -> usize {
        0
    }
    fn reset_lane(&mut self, _: usize, _: TaskSpec, _: u64) -> Result<(), EvalError> {
        Ok(())
    }
    fn act_lanes(
        &mut self,
        _: &[(usize, Observation<'_>)],
    ) -> Result<Vec<PolicyAction>, EvalError> {
        Ok(Vec::new())
    }
}

#[test]
fn a_batched_policy_that_breaks_its_contract_is_an_error() {
    let cfg = config(2, 1.0, 1);
    let e = evaluate_batched(&cfg, || Ok(Short), &no_progress).unwrap_err();
    assert!(
        matches!(&e, EvalError::Policy(m) if m.contains("commands for")),
        "{e}"
    );
    let e = evaluate_batched(&cfg, || Ok(NoLanes), &no_progress).unwrap_err();
    assert!(
        matches!(&e, EvalError::Policy(m) if m.contains("lanes must be")),
        "{e}"
    );
}
