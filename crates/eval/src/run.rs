//! The episode loop and the worker pool.

use crate::rrd::TrialRecorder;
use crate::{
    CellResult, EvalConfig, EvalError, EvalReport, Observation, Policy, Tally, TrialResult, wilson,
};
use asor_proto::TaskSpec;
use asor_world::scene::SceneError;
use asor_world::{Clutter, Outcome, Pulses, Rng, SIM_VERSION, SceneSpec, Sim, SimConfig};
use image::RgbImage;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc;
use std::time::Instant;

/// Mixed into every trial seed so that evaluation scenes never reuse the
/// recorder's demonstration seeds (`asor sim record` derives those from its
/// master seed linearly).
const EVAL_SALT: u64 = 0x6576_616c_5f61_736f; // "eval_aso"

/// The recorder's redraw rule: attempt `a` uses `seed ^ a · this`.
const REDRAW: u64 = 0xA076_1D64_78BD_642F;

/// A target whose lowest point is this far below the table top (m) and that
/// `Outcome::on_table` says is off the table has fallen: the floor is 0.75 m
/// down. `on_table` alone is not used: its −1 cm threshold flickers while a
/// tilted compound object (dumbbell, bowl) is grasped or pushed, because its
/// bounding box dips just below it (measured: −0.0101 m under the expert).
pub const FELL_BELOW: f32 = -0.05;

/// Whether the target has fallen off the table (the early-termination rule):
/// `!on_table` and its lowest point below [`FELL_BELOW`].
pub fn target_fell(o: &Outcome) -> bool {
    !o.on_table && o.lift < FELL_BELOW
}

/// Redraws allowed for a layout the scene generator cannot place.
const MAX_REDRAWS: u64 = 20;

/// The seed of trial `trial` of `task` at `clutter` under master seed `seed`:
/// a hash of the four, so every trial is independent of the others, of the
/// thread that runs it and of the order in which trials run.
pub fn trial_seed(seed: u64, task: &TaskSpec, clutter: Clutter, trial: usize) -> u64 {
    let t = (task.action.index() * 64 + task.shape.index() * 8 + task.colour.index()) as u64;
    let key = (((t << 8) | u64::from(clutter.min)) << 8 | u64::from(clutter.max)) << 32
        | (trial as u64 & 0xFFFF_FFFF);
    Rng::derive(seed ^ EVAL_SALT, key).next_u64()
}

/// The scene of a trial: `SceneSpec::for_task(task, clutter, seed)`, and when
/// the generator cannot place that layout (`SceneError::Crowded`), the
/// recorder's redraw `seed ^ attempt · 0xA0761D6478BD642F` for attempts 1…20.
/// Returns the scene and the seed it was drawn from. Only unplaceable
/// layouts are redrawn, never a trial the policy failed.
pub fn scene_for_trial(
    task: TaskSpec,
    clutter: Clutter,
    seed: u64,
) -> Result<(SceneSpec, u64), EvalError> {
    let mut attempt = 0u64;
    loop {
        let s = seed ^ attempt.wrapping_mul(REDRAW);
        match SceneSpec::for_task(task, clutter, s) {
            Ok(spec) => return Ok((spec, s)),
            Err(e @ SceneError::Crowded(_)) if attempt >= MAX_REDRAWS => {
                return Err(scene_error(task, clutter, s, e));
            }
            Err(SceneError::Crowded(_)) => attempt += 1,
            Err(e) => return Err(scene_error(task, clutter, s, e)),
        }
    }
}

fn scene_error(task: TaskSpec, clutter: Clutter, seed: u64, source: SceneError) -> EvalError {
    EvalError::Scene {
        task,
        clutter: clutter.to_string(),
        seed,
        source,
    }
}

fn rgb(frame: &asor_world::render::Frame) -> RgbImage {
    RgbImage::from_raw(frame.width, frame.height, frame.rgb.clone())
        .unwrap_or_else(|| RgbImage::new(frame.width, frame.height))
}

fn distance(a: [f32; 3], b: [f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Runs one trial of `policy` (see the crate docs for the rules), logging to
/// `recorder` when given. `seed` is the trial's seed (see [`trial_seed`]).
pub fn run_trial<P: Policy + ?Sized>(
    policy: &mut P,
    task: TaskSpec,
    clutter: Clutter,
    trial: usize,
    seed: u64,
    max_seconds: f32,
    mut recorder: Option<&mut TrialRecorder>,
) -> Result<TrialResult, EvalError> {
    let (spec, seed) = scene_for_trial(task, clutter, seed)?;
    // The harness counts control steps itself; the simulator's own limit gets
    // a margin so that drift in its float clock never vetoes a success.
    let sim_cfg = SimConfig {
        time_limit: max_seconds + 1.0,
        ..SimConfig::default()
    };
    let dt = sim_cfg.control_period;
    let max_steps = (max_seconds / dt).round() as u32;
    let mut sim = Sim::new(&spec, sim_cfg);
    policy.reset(task, seed)?;
    let period = policy.period_steps();
    if period == 0 {
        return Err(EvalError::Policy(format!(
            "{}: period_steps must be at least 1",
            policy.name()
        )));
    }
    let clutter_count = spec.objects.len().saturating_sub(1);
    if let Some(rec) = recorder.as_deref_mut() {
        rec.log_task(&format!(
            "{task}\npolicy {}, clutter {clutter} ({clutter_count} distractors), trial {trial}, seed {seed}",
            policy.name()
        ))?;
    }
    let mut k = 0u32;
    let mut bad_rows = 0u64;
    let mut policy_steps = 0u64;
    let mut travel = 0.0f32;
    let mut tool = sim.joints().forward().tool;
    let (success, reason) = loop {
        if k >= max_steps {
            break (false, "timeout");
        }
        if k.is_multiple_of(period) {
            let size = policy.input_size();
            if size == 0 {
                return Err(EvalError::Policy(format!(
                    "{}: input_size must be at least 1",
                    policy.name()
                )));
            }
            let frame = rgb(&sim.render(size));
            let action = policy.act(&Observation {
                frame: &frame,
                sim: &sim,
                step: k,
            })?;
            policy_steps += 1;
            match Pulses::from_dataset_row(&action.row) {
                Some(p) => {
                    sim.command(&p);
                }
                None => bad_rows += 1,
            }
            if let Some(rec) = recorder.as_deref_mut() {
                rec.log_step(k, &frame, &action, &sim.outcome())?;
            }
        }
        sim.step();
        k += 1;
        let now = sim.joints().forward().tool;
        travel += distance(tool, now);
        tool = now;
        let o = sim.outcome();
        if o.success {
            break (true, "success");
        }
        if target_fell(&o) {
            break (false, "target off table");
        }
    };
    let o = sim.outcome();
    let result = TrialResult {
        task,
        clutter: clutter.to_string(),
        clutter_count,
        trial,
        seed,
        success,
        seconds: k as f32 * dt,
        reason: reason.to_owned(),
        rejected_commands: bad_rows + sim.rejected_commands(),
        policy_steps,
        tool_travel_m: travel,
        lift_m: o.lift,
        dx_m: o.dx,
        held: o.held,
    };
    if let Some(rec) = recorder {
        rec.log_outcome(k, &result)?;
    }
    Ok(result)
}

fn validate(cfg: &EvalConfig) -> Result<(), EvalError> {
    let bad = |m: &str| Err(EvalError::Config(m.to_owned()));
    if cfg.tasks.is_empty() {
        return bad("no tasks");
    }
    if cfg.clutter.is_empty() {
        return bad("no clutter conditions");
    }
    if cfg.trials == 0 {
        return bad("trials must be at least 1");
    }
    if !(cfg.max_seconds.is_finite() && cfg.max_seconds >= 0.1) {
        return bad("max_seconds must be at least one control step (0.1 s)");
    }
    for (i, t) in cfg.tasks.iter().enumerate() {
        if cfg.tasks[..i].contains(t) {
            return Err(EvalError::Config(format!("task {t} listed twice")));
        }
    }
    for (i, c) in cfg.clutter.iter().enumerate() {
        if cfg.clutter[..i].contains(c) {
            return Err(EvalError::Config(format!("clutter {c} listed twice")));
        }
    }
    Ok(())
}

enum Msg {
    Started {
        name: String,
        input_size: u32,
        period_steps: u32,
    },
    Done(usize, Box<Result<TrialResult, EvalError>>),
    Failed(EvalError),
}

/// Runs every (task, clutter, trial) of `cfg` independently: the scene and
/// everything random in a trial come from (seed, task, clutter, trial) only
/// (see [`trial_seed`]), so the same config gives the same results whatever
/// the thread count or order. `make_policy` builds one policy per worker
/// thread (policies are never shared between threads). `progress(done,
/// total)` is called on the calling thread after each trial.
///
/// The first error (a policy error, an unplaceable scene, a failed
/// recording) stops the evaluation and is returned.
pub fn evaluate<P: Policy, F: Fn() -> Result<P, EvalError> + Sync>(
    cfg: &EvalConfig,
    make_policy: F,
    progress: &dyn Fn(usize, usize),
) -> Result<EvalReport, EvalError> {
    validate(cfg)?;
    let start = Instant::now();
    let jobs: Vec<(usize, usize, usize)> = (0..cfg.tasks.len())
        .flat_map(|t| {
            (0..cfg.clutter.len()).flat_map(move |c| (0..cfg.trials).map(move |i| (t, c, i)))
        })
        .collect();
    let total = jobs.len();
    let threads = match cfg.threads {
        0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
        n => n,
    }
    .min(total);
    if let Some(dir) = &cfg.rrd_dir
        && cfg.rrd_trials > 0
    {
        std::fs::create_dir_all(dir).map_err(|source| EvalError::Io {
            path: dir.clone(),
            source,
        })?;
    }
    let next = AtomicUsize::new(0);
    let abort = AtomicBool::new(false);
    let mut results: Vec<Option<TrialResult>> = vec![None; total];
    let mut info: Option<(String, u32, u32)> = None;
    let mut first_error: Option<EvalError> = None;
    let mut panicked = false;
    std::thread::scope(|s| {
        let (tx, rx) = mpsc::channel::<Msg>();
        let mut handles = Vec::with_capacity(threads);
        for _ in 0..threads {
            let tx = tx.clone();
            let (next, abort, jobs, make_policy) = (&next, &abort, &jobs, &make_policy);
            handles.push(s.spawn(move || {
                let mut policy = match make_policy() {
                    Ok(p) => p,
                    Err(e) => {
                        abort.store(true, Ordering::SeqCst);
                        let _ = tx.send(Msg::Failed(e));
                        return;
                    }
                };
                let _ = tx.send(Msg::Started {
                    name: policy.name(),
                    input_size: policy.input_size(),
                    period_steps: policy.period_steps(),
                });
                while !abort.load(Ordering::SeqCst) {
                    let i = next.fetch_add(1, Ordering::SeqCst);
                    let Some(&(t, c, trial)) = jobs.get(i) else {
                        break;
                    };
                    let r = one_trial(&mut policy, cfg, t, c, trial);
                    if r.is_err() {
                        abort.store(true, Ordering::SeqCst);
                    }
                    if tx.send(Msg::Done(i, Box::new(r))).is_err() {
                        break;
                    }
                }
            }));
        }
        drop(tx);
        let mut done = 0;
        for msg in rx {
            match msg {
                Msg::Started {
                    name,
                    input_size,
                    period_steps,
                } => {
                    info.get_or_insert((name, input_size, period_steps));
                }
                Msg::Done(i, r) => match *r {
                    Ok(t) => {
                        results[i] = Some(t);
                        done += 1;
                        progress(done, total);
                    }
                    Err(e) => {
                        first_error.get_or_insert(e);
                    }
                },
                Msg::Failed(e) => {
                    first_error.get_or_insert(e);
                }
            }
        }
        for h in handles {
            panicked |= h.join().is_err();
        }
    });
    if let Some(e) = first_error {
        return Err(e);
    }
    if panicked {
        return Err(EvalError::WorkerPanicked);
    }
    let trials: Vec<TrialResult> = results.into_iter().flatten().collect();
    if trials.len() != total {
        return Err(EvalError::WorkerPanicked);
    }
    let (policy, input_size, period_steps) = info.unwrap_or_default();
    let mut report = EvalReport {
        policy,
        input_size,
        period_steps,
        config: cfg.clone(),
        simulator: SIM_VERSION.to_owned(),
        cells: Vec::new(),
        overall: Vec::new(),
        trials,
        wall_seconds: 0.0,
    };
    report.summarise();
    report.wall_seconds = start.elapsed().as_secs_f64();
    Ok(report)
}

fn one_trial<P: Policy>(
    policy: &mut P,
    cfg: &EvalConfig,
    t: usize,
    c: usize,
    trial: usize,
) -> Result<TrialResult, EvalError> {
    let (task, clutter) = (cfg.tasks[t], cfg.clutter[c]);
    let seed = trial_seed(cfg.seed, &task, clutter, trial);
    let mut recorder = match &cfg.rrd_dir {
        Some(dir) if trial < cfg.rrd_trials => {
            let path = dir.join(format!(
                "{}_{}_{trial:03}.rrd",
                task.slug(),
                clutter.to_string().replace('-', "to")
            ));
            let id = format!("eval-{}-{}-{clutter}-{trial}", policy.name(), task.slug());
            Some(TrialRecorder::create(&path, &id)?)
        }
        _ => None,
    };
    let r = run_trial(
        policy,
        task,
        clutter,
        trial,
        seed,
        cfg.max_seconds,
        recorder.as_mut(),
    )?;
    if let Some(rec) = recorder {
        rec.finish()?;
    }
    Ok(r)
}

impl EvalReport {
    /// Recomputes `cells` and `overall` from `trials` (config order).
    pub fn summarise(&mut self) {
        let mut cells = Vec::new();
        let mut overall = Vec::new();
        for clutter in &self.config.clutter {
            let name = clutter.to_string();
            let of = |t: &TrialResult| t.clutter == name;
            let n = self.trials.iter().filter(|t| of(t)).count();
            let k = self.trials.iter().filter(|t| of(t) && t.success).count();
            overall.push((name.clone(), Tally::new(k, n)));
        }
        for task in &self.config.tasks {
            for clutter in &self.config.clutter {
                let name = clutter.to_string();
                let of = |t: &TrialResult| t.task == *task && t.clutter == name;
                let n = self.trials.iter().filter(|t| of(t)).count();
                let k = self.trials.iter().filter(|t| of(t) && t.success).count();
                cells.push(CellResult {
                    task: *task,
                    clutter: name,
                    successes: k,
                    trials: n,
                    rate: Tally::new(k, n).rate,
                    wilson95: wilson(k, n, 1.96),
                });
            }
        }
        self.cells = cells;
        self.overall = overall;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_real_fall_ends_a_trial() {
        let o = |on_table, lift| Outcome {
            success: false,
            lift,
            dx: 0.0,
            on_table,
            held: false,
            time: 1.0,
        };
        // The bounding box of a tilted dumbbell dips past on_table's -1 cm.
        assert!(!target_fell(&o(false, -0.0101)));
        assert!(!target_fell(&o(true, -0.2)));
        assert!(target_fell(&o(false, -0.06)));
        assert!(target_fell(&o(false, -0.70)));
    }

    #[test]
    fn unplaceable_tasks_are_errors_and_scenes_are_seeded() {
        let t = TaskSpec::PAPER[2];
        let (a, sa) = scene_for_trial(t, Clutter::PAPER, 42).unwrap();
        let (b, sb) = scene_for_trial(t, Clutter::PAPER, 42).unwrap();
        assert_eq!((&a, sa), (&b, sb));
        assert_eq!(sa, 42, "a placeable layout is not redrawn");
        // No object in the set is a red ring.
        let bad = TaskSpec::new(t.action, t.shape, asor_proto::Colour::Red);
        assert!(matches!(
            scene_for_trial(bad, Clutter::NONE, 1),
            Err(EvalError::Scene { .. })
        ));
    }
}
