//! The episode loop and the worker pool.

use crate::rrd::TrialRecorder;
use crate::{
    BatchPolicy, CellResult, EvalConfig, EvalError, EvalReport, Observation, Policy, PolicyAction,
    Tally, TrialResult, wilson,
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

/// What [`Episode::poll`] found.
enum Poll {
    /// The policy must act on the frame now held.
    Act,
    /// The trial is over.
    Done,
}

/// One trial as a state machine, so that a worker can interleave many:
/// [`Episode::poll`] steps the simulator until the policy has to act (or
/// the trial ends), [`Episode::apply`] hands it the command. The episode
/// rules of the crate docs live here and only here.
struct Episode {
    task: TaskSpec,
    clutter: Clutter,
    trial: usize,
    seed: u64,
    clutter_count: usize,
    sim: Sim,
    dt: f32,
    max_steps: u32,
    period: u32,
    size: u32,
    k: u32,
    bad_rows: u64,
    policy_steps: u64,
    gate_held_steps: u64,
    low_confidence_steps: u64,
    travel: f32,
    tool: [f32; 3],
    /// The frame of step `k` while the episode waits for a command.
    frame: Option<RgbImage>,
    /// The policy has acted at step `k` (the next poll steps the simulator).
    acted: bool,
    end: Option<(bool, &'static str)>,
}

impl Episode {
    /// The scene of the trial and a fresh simulator; `period` and `size` are
    /// the policy's (checked here).
    fn new(
        name: &str,
        (task, clutter, trial): (TaskSpec, Clutter, usize),
        (spec, seed): (SceneSpec, u64),
        max_seconds: f32,
        period: u32,
        size: u32,
    ) -> Result<Episode, EvalError> {
        if period == 0 {
            return Err(EvalError::Policy(format!(
                "{name}: period_steps must be at least 1"
            )));
        }
        if size == 0 {
            return Err(EvalError::Policy(format!(
                "{name}: input_size must be at least 1"
            )));
        }
        // The harness counts control steps itself; the simulator's own limit
        // gets a margin so that drift in its float clock never vetoes a success.
        let sim_cfg = SimConfig {
            time_limit: max_seconds + 1.0,
            ..SimConfig::default()
        };
        let dt = sim_cfg.control_period;
        let max_steps = (max_seconds / dt).round() as u32;
        let sim = Sim::new(&spec, sim_cfg);
        let tool = sim.joints().forward().tool;
        Ok(Episode {
            task,
            clutter,
            trial,
            seed,
            clutter_count: spec.objects.len().saturating_sub(1),
            sim,
            dt,
            max_steps,
            period,
            size,
            k: 0,
            bad_rows: 0,
            policy_steps: 0,
            gate_held_steps: 0,
            low_confidence_steps: 0,
            travel: 0.0,
            tool,
            frame: None,
            acted: false,
            end: None,
        })
    }

    fn log_task(&self, name: &str, rec: &mut TrialRecorder) -> Result<(), EvalError> {
        let (task, clutter, trial, seed) = (self.task, self.clutter, self.trial, self.seed);
        rec.log_task(&format!(
            "{task}\npolicy {name}, clutter {clutter} ({} distractors), trial {trial}, seed {seed}",
            self.clutter_count
        ))
    }

    /// Steps the simulator until the policy has to act on a new frame
    /// ([`Poll::Act`], the frame is rendered) or the trial is over.
    fn poll(&mut self) -> Poll {
        loop {
            if self.frame.is_some() {
                return Poll::Act;
            }
            if self.end.is_some() {
                return Poll::Done;
            }
            if self.k >= self.max_steps {
                self.end = Some((false, "timeout"));
                return Poll::Done;
            }
            if self.k.is_multiple_of(self.period) && !self.acted {
                self.frame = Some(rgb(&self.sim.render(self.size)));
                return Poll::Act;
            }
            self.acted = false;
            self.sim.step();
            self.k += 1;
            let now = self.sim.joints().forward().tool;
            self.travel += distance(self.tool, now);
            self.tool = now;
            let o = self.sim.outcome();
            if o.success {
                self.end = Some((true, "success"));
            } else if target_fell(&o) {
                self.end = Some((false, "target off table"));
            }
        }
    }

    /// What the policy sees (after [`Poll::Act`]).
    fn observation(&self) -> Option<Observation<'_>> {
        Some(Observation {
            frame: self.frame.as_ref()?,
            sim: &self.sim,
            step: self.k,
        })
    }

    /// Executes the policy's command for the frame of step `k`.
    fn apply(
        &mut self,
        action: &PolicyAction,
        recorder: Option<&mut TrialRecorder>,
    ) -> Result<(), EvalError> {
        let Some(frame) = self.frame.take() else {
            return Err(EvalError::Policy(
                "internal: a command without a frame".to_owned(),
            ));
        };
        self.policy_steps += 1;
        if action
            .confidence
            .and_then(|c| c.margin)
            .is_some_and(|m| m < 0.0)
        {
            self.low_confidence_steps += 1;
        }
        if action.hold {
            // The arm bridge's hold: the servos stay where they are.
            self.gate_held_steps += 1;
            let here = self.sim.joints().to_pulses();
            self.sim.command(&here);
        } else {
            match Pulses::from_dataset_row(&action.row) {
                Some(p) => {
                    self.sim.command(&p);
                }
                None => self.bad_rows += 1,
            }
        }
        self.acted = true;
        if let Some(rec) = recorder {
            rec.log_step(self.k, &frame, action, &self.sim.outcome())?;
        }
        Ok(())
    }

    /// The result (after [`Poll::Done`]).
    fn result(&self) -> TrialResult {
        let (success, reason) = self.end.unwrap_or((false, "timeout"));
        let o = self.sim.outcome();
        TrialResult {
            task: self.task,
            clutter: self.clutter.to_string(),
            clutter_count: self.clutter_count,
            trial: self.trial,
            seed: self.seed,
            success,
            seconds: self.k as f32 * self.dt,
            reason: reason.to_owned(),
            rejected_commands: self.bad_rows + self.sim.rejected_commands(),
            policy_steps: self.policy_steps,
            tool_travel_m: self.travel,
            lift_m: o.lift,
            dx_m: o.dx,
            held: o.held,
            gate_held_steps: self.gate_held_steps,
            low_confidence_steps: self.low_confidence_steps,
        }
    }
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
    let scene = scene_for_trial(task, clutter, seed)?;
    let seed = scene.1;
    policy.reset(task, seed)?;
    let name = policy.name();
    let mut ep = Episode::new(
        &name,
        (task, clutter, trial),
        scene,
        max_seconds,
        policy.period_steps(),
        policy.input_size(),
    )?;
    if let Some(rec) = recorder.as_deref_mut() {
        ep.log_task(&name, rec)?;
    }
    while let Poll::Act = ep.poll() {
        let action = match ep.observation() {
            Some(obs) => policy.act(&obs)?,
            None => break,
        };
        ep.apply(&action, recorder.as_deref_mut())?;
    }
    let result = ep.result();
    if let Some(rec) = recorder {
        rec.log_outcome(ep.k, &result)?;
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

/// A [`Policy`] as a one-lane [`BatchPolicy`]: [`evaluate`] runs plain
/// policies through it.
pub struct Solo<P>(pub P);

impl<P: Policy> BatchPolicy for Solo<P> {
    fn name(&self) -> String {
        self.0.name()
    }
    fn input_size(&self) -> u32 {
        self.0.input_size()
    }
    fn period_steps(&self) -> u32 {
        self.0.period_steps()
    }
    fn lanes(&self) -> usize {
        1
    }
    fn reset_lane(
        &mut self,
        _lane: usize,
        task: TaskSpec,
        trial_seed: u64,
    ) -> Result<(), EvalError> {
        self.0.reset(task, trial_seed)
    }
    fn act_lanes(
        &mut self,
        steps: &[(usize, Observation<'_>)],
    ) -> Result<Vec<PolicyAction>, EvalError> {
        steps.iter().map(|(_, obs)| self.0.act(obs)).collect()
    }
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
    evaluate_batched(cfg, || make_policy().map(Solo), progress)
}

/// [`evaluate`] for a [`BatchPolicy`]: each worker thread runs up to
/// `lanes()` trials in lockstep and asks the policy for all their commands
/// in one call, so that it can batch its forward passes. A trial's course
/// is the same as under [`run_trial`]; which trials share a call depends on
/// timing, so the results are independent of the thread and lane counts
/// exactly when the policy's command for a lane depends on that lane's
/// episode only (the contract of [`BatchPolicy::act_lanes`]).
///
/// Each worker thread is the single thread of its own rayon pool, so a
/// policy's data-parallel kernels (rayon, `asor-kernels`) run on the
/// worker's thread: the workers are the parallelism, one per core.
pub fn evaluate_batched<B: BatchPolicy, F: Fn() -> Result<B, EvalError> + Sync>(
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
    // No worker takes more trials at once than its share.
    let share = total.div_ceil(threads.max(1));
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
                // The worker runs as the one thread of its own rayon pool:
                // data-parallel kernels inside the policy then run on it,
                // inline, instead of handing every layer to the global
                // pool that all workers share (measured: three times the
                // CPU time on two cores, most of it spinning), and their
                // results do not depend on the number of cores.
                let one = match worker_pool() {
                    Ok(p) => p,
                    Err(e) => {
                        abort.store(true, Ordering::SeqCst);
                        let _ = tx.send(Msg::Failed(e));
                        return;
                    }
                };
                one.install(|| {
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
                    let pool = Pool {
                        cfg,
                        jobs,
                        next,
                        abort,
                        tx: &tx,
                    };
                    pool.work(&mut policy, share);
                });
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

fn worker_pool() -> Result<rayon::ThreadPool, EvalError> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .thread_name(|i| format!("asor-eval-{i}"))
        .build()
        .map_err(|e| EvalError::Config(format!("worker thread pool: {e}")))
}

/// Runs `f` as an evaluation worker runs a policy: on the one thread of a
/// fresh rayon pool, so that data-parallel kernels inside run inline and
/// see one thread (their results can depend on the thread count).
pub fn as_worker<R: Send>(f: impl FnOnce() -> R + Send) -> Result<R, EvalError> {
    Ok(worker_pool()?.install(f))
}

/// A trial in a lane.
struct Running {
    job: usize,
    ep: Episode,
    recorder: Option<TrialRecorder>,
}

/// What the workers share.
struct Pool<'a> {
    cfg: &'a EvalConfig,
    jobs: &'a [(usize, usize, usize)],
    next: &'a AtomicUsize,
    abort: &'a AtomicBool,
    tx: &'a mpsc::Sender<Msg>,
}

impl Pool<'_> {
    fn aborted(&self) -> bool {
        self.abort.load(Ordering::SeqCst)
    }

    fn fail(&self, job: usize, e: EvalError) {
        self.abort.store(true, Ordering::SeqCst);
        let _ = self.tx.send(Msg::Done(job, Box::new(Err(e))));
    }

    /// One worker: keeps up to `lanes()` (at most `share`) trials running,
    /// steps each until its policy step, then asks for all commands at once.
    fn work<B: BatchPolicy>(&self, policy: &mut B, share: usize) {
        let lanes = policy.lanes().min(share);
        if lanes == 0 {
            self.abort.store(true, Ordering::SeqCst);
            let _ = self.tx.send(Msg::Failed(EvalError::Policy(format!(
                "{}: lanes must be at least 1",
                policy.name()
            ))));
            return;
        }
        let mut slots: Vec<Option<Running>> = (0..lanes).map(|_| None).collect();
        loop {
            for (lane, slot) in slots.iter_mut().enumerate() {
                loop {
                    if slot.is_none() {
                        if self.aborted() {
                            return;
                        }
                        let i = self.next.fetch_add(1, Ordering::SeqCst);
                        let Some(&job) = self.jobs.get(i) else {
                            break;
                        };
                        match self.start(policy, lane, i, job) {
                            Ok(r) => *slot = Some(r),
                            Err(e) => return self.fail(i, e),
                        }
                    }
                    let Some(r) = slot.as_mut() else { break };
                    if let Poll::Act = r.ep.poll() {
                        break;
                    }
                    let Some(r) = slot.take() else { break };
                    let job = r.job;
                    let result = finish(r);
                    let failed = result.is_err();
                    if failed {
                        self.abort.store(true, Ordering::SeqCst);
                    }
                    if self.tx.send(Msg::Done(job, Box::new(result))).is_err() || failed {
                        return;
                    }
                }
            }
            if self.aborted() {
                return;
            }
            let active: Vec<usize> = (0..lanes).filter(|&l| slots[l].is_some()).collect();
            let Some(first) = active
                .first()
                .and_then(|&l| slots[l].as_ref())
                .map(|r| r.job)
            else {
                return;
            };
            let actions = {
                let steps: Vec<(usize, Observation<'_>)> = active
                    .iter()
                    .filter_map(|&l| {
                        let obs = slots[l].as_ref()?.ep.observation()?;
                        Some((l, obs))
                    })
                    .collect();
                match policy.act_lanes(&steps) {
                    Ok(a) if a.len() == steps.len() && steps.len() == active.len() => a,
                    Ok(a) => {
                        return self.fail(
                            first,
                            EvalError::Policy(format!(
                                "{}: {} commands for {} lanes",
                                policy.name(),
                                a.len(),
                                steps.len()
                            )),
                        );
                    }
                    Err(e) => return self.fail(first, e),
                }
            };
            for (&l, action) in active.iter().zip(&actions) {
                let Some(r) = slots[l].as_mut() else { continue };
                if let Err(e) = r.ep.apply(action, r.recorder.as_mut()) {
                    return self.fail(r.job, e);
                }
            }
        }
    }

    /// Starts job `i` (`(task, clutter, trial)` indices) in `lane`.
    fn start<B: BatchPolicy>(
        &self,
        policy: &mut B,
        lane: usize,
        i: usize,
        (t, c, trial): (usize, usize, usize),
    ) -> Result<Running, EvalError> {
        let cfg = self.cfg;
        let (task, clutter) = (cfg.tasks[t], cfg.clutter[c]);
        let name = policy.name();
        let mut recorder = match &cfg.rrd_dir {
            Some(dir) if trial < cfg.rrd_trials => {
                let path = dir.join(format!(
                    "{}_{}_{trial:03}.rrd",
                    task.slug(),
                    clutter.to_string().replace('-', "to")
                ));
                let id = format!("eval-{name}-{}-{clutter}-{trial}", task.slug());
                Some(TrialRecorder::create(&path, &id)?)
            }
            _ => None,
        };
        let scene = scene_for_trial(task, clutter, trial_seed(cfg.seed, &task, clutter, trial))?;
        policy.reset_lane(lane, task, scene.1)?;
        let ep = Episode::new(
            &name,
            (task, clutter, trial),
            scene,
            cfg.max_seconds,
            policy.period_steps(),
            policy.input_size(),
        )?;
        if let Some(rec) = recorder.as_mut() {
            ep.log_task(&name, rec)?;
        }
        Ok(Running {
            job: i,
            ep,
            recorder,
        })
    }
}

/// The result of a finished trial, its recording closed.
fn finish(r: Running) -> Result<TrialResult, EvalError> {
    let result = r.ep.result();
    if let Some(mut rec) = r.recorder {
        rec.log_outcome(r.ep.k, &result)?;
        rec.finish()?;
    }
    Ok(result)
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
