//! Recording the simulated datasets: O_D demonstrations, O_E arm-only
//! frames, the cut-out library and O_RC real-clutter frames.

use crate::expert_check::episode_seed;
use crate::frames;
use anyhow::{Context, Result, bail};
use asor_data::{
    Cutout, CutoutWriter, DatasetKind, DatasetWriter, EpisodeMeta, ManifestHeader, SceneObject,
    Step, StillLabel, StillsWriter,
};
use asor_proto::TaskSpec;
use asor_world::expert::{Expert, Perturbation, run_episode_with};
use asor_world::objects::ObjectKind;
use asor_world::scene::Placement;
use asor_world::view::OBJECT_ID0;
use asor_world::{Clutter, Rng, SIM_VERSION, SceneSpec, Sim, SimConfig};
use std::path::Path;

/// Reports progress: called with (done, total).
pub type Progress<'a> = &'a mut dyn FnMut(u64, u64);

/// What to record for O_D.
#[derive(Debug, Clone)]
pub struct DemoPlan {
    /// Tasks to demonstrate.
    pub tasks: Vec<TaskSpec>,
    /// Episodes per task.
    pub episodes: usize,
    /// Clutter level.
    pub clutter: Clutter,
    /// Image size (square).
    pub size: u32,
    /// Master seed.
    pub seed: u64,
    /// Keep episodes in which the expert failed (default: retry with a new seed).
    pub keep_failures: bool,
    /// Disturbances of the executed command, (σ metres, chance per step):
    /// see [`Perturbation`].
    pub perturb: Option<(f32, f32)>,
    /// The command line, for the manifest.
    pub command_line: String,
}

/// Summary of a recording.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Summary {
    /// Episodes (or frames, for still sets) written.
    pub written: usize,
    /// Frames written.
    pub frames: usize,
    /// Expert episodes that failed (and were retried unless kept).
    pub failures: usize,
}

impl Summary {
    /// A still set of `count` frames.
    fn stills(count: usize) -> Summary {
        Summary {
            written: count,
            frames: count,
            failures: 0,
        }
    }
}

fn objects_of(spec: &SceneSpec) -> Vec<SceneObject> {
    spec.objects.iter().map(scene_object).collect()
}

fn scene_object(p: &Placement) -> SceneObject {
    SceneObject {
        shape: p.kind.shape,
        colour: p.kind.colour,
        x: p.x,
        y: p.y,
        yaw: p.yaw,
    }
}

fn header(
    kind: DatasetKind,
    size: u32,
    seed: u64,
    clutter: String,
    command_line: &str,
) -> ManifestHeader {
    let mut h = ManifestHeader::new(kind, size, size);
    h.seed = seed;
    h.simulator = SIM_VERSION.to_owned();
    h.clutter = clutter;
    h.command_line = command_line.to_owned();
    h
}

/// The dataset row of an expert command.
pub fn step_row(timestamp: u64, task: &TaskSpec, pulses: &asor_world::Pulses, open: f32) -> Step {
    let r = pulses.to_dataset_row(open);
    Step {
        timestamp,
        task: task.action.code(),
        user: 0,
        gripper: r[0],
        joints: [r[1], r[2], r[3], r[4], r[5], r[6]],
    }
}

/// Records O_D: `plan.episodes` expert demonstrations of every task.
pub fn record_demos(out: &Path, plan: &DemoPlan, progress: Progress<'_>) -> Result<Summary> {
    let mut h = header(
        DatasetKind::Demos,
        plan.size,
        plan.seed,
        plan.clutter.to_string(),
        &plan.command_line,
    );
    h.tasks = plan.tasks.clone();
    let mut writer = DatasetWriter::create(out, h)?;
    let total = (plan.tasks.len() * plan.episodes) as u64;
    let mut summary = Summary::default();
    let cfg = SimConfig::default();
    for (ti, task) in plan.tasks.iter().enumerate() {
        for i in 0..plan.episodes {
            let mut attempt = 0u64;
            loop {
                let seed = episode_seed(plan.seed, task, plan.clutter, i)
                    ^ attempt.wrapping_mul(0xA076_1D64_78BD_642F);
                let spec = SceneSpec::for_task(*task, plan.clutter, seed)?;
                let mut sim = Sim::new(&spec, cfg);
                let mut expert = Expert::new(*task, seed);
                let mut meta = EpisodeMeta::new(*task, seed);
                meta.clutter = (spec.objects.len() - 1) as u32;
                meta.objects = objects_of(&spec);
                meta.step_period_s = f64::from(cfg.control_period);
                let mut ep = writer.begin_episode(meta)?;
                let mut k = 0u64;
                let mut err = None;
                let mut perturb = plan
                    .perturb
                    .map(|(sigma, rate)| Perturbation::new(sigma, rate, seed));
                let outcome =
                    run_episode_with(&mut sim, &mut expert, perturb.as_mut(), |sim, act| {
                        if err.is_some() {
                            return;
                        }
                        let frame = frames::rgb(&sim.render(plan.size));
                        if let Err(e) = ep.push(&frame, step_row(k, task, &act.pulses, act.open)) {
                            err = Some(e);
                        }
                        k += 1;
                    });
                if let Some(e) = err {
                    return Err(e.into());
                }
                ep.meta_mut().success = Some(outcome.success);
                ep.meta_mut().extra = serde_json::json!({
                    "outcome": { "lift_m": outcome.lift, "dx_m": outcome.dx, "held": outcome.held, "on_table": outcome.on_table, "sim_seconds": outcome.time },
                    "scene": serde_json::to_value(&spec).unwrap_or_default(),
                    "attempt": attempt,
                    "perturb": plan.perturb.map(|(sigma, rate)| serde_json::json!({ "sigma_m": sigma, "rate": rate })),
                });
                if outcome.success || plan.keep_failures {
                    let meta = ep.finish()?;
                    summary.frames += meta.steps;
                    summary.written += 1;
                    if !outcome.success {
                        summary.failures += 1;
                    }
                    break;
                }
                // Dropping the episode writer leaves nothing behind.
                drop(ep);
                summary.failures += 1;
                attempt += 1;
                if attempt > 20 {
                    bail!("the expert failed {task} 20 times in a row (seed {seed})");
                }
            }
            progress((ti * plan.episodes + i + 1) as u64, total);
        }
    }
    Ok(summary)
}

/// Records O_E: `count` frames of the arm alone in random poses.
pub fn record_empty(
    out: &Path,
    count: usize,
    size: u32,
    seed: u64,
    command_line: &str,
    progress: Progress<'_>,
) -> Result<Summary> {
    let mut w = StillsWriter::create(
        out,
        header(DatasetKind::Empty, size, seed, "none".into(), command_line),
    )?;
    for i in 0..count {
        let spec = SceneSpec::empty(seed.wrapping_mul(7_919).wrapping_add(i as u64));
        let mut sim = Sim::new(&spec, SimConfig::default());
        let frame = frames::rgb(&sim.render(size));
        w.push(&frame, &label(None, &sim, &spec))?;
        progress(i as u64 + 1, count as u64);
    }
    w.finish()?;
    Ok(Summary::stills(count))
}

fn label(task: Option<TaskSpec>, sim: &Sim, spec: &SceneSpec) -> StillLabel {
    let r = sim.joints().to_pulses().to_dataset_row(sim.joints().grip);
    StillLabel {
        task,
        gripper: r[0],
        joints: [r[1], r[2], r[3], r[4], r[5], r[6]],
        objects: objects_of(spec),
    }
}

/// Records O_RC: `count` frames of 3–5 random objects at random places, the
/// target of a random paper task among them, the arm in a random pose.
/// `(out, twins)`: with `twins`, also writes there each still's clean twin: the same scene
/// (arm pose, look, target) with the target alone, still `i` of one set
/// the twin of still `i` of the other. The O_RC stills are the same with
/// or without twins.
pub fn record_real_clutter(
    (out, twins): (&Path, Option<&Path>),
    tasks: &[TaskSpec],
    count: usize,
    size: u32,
    seed: u64,
    command_line: &str,
    progress: Progress<'_>,
) -> Result<Summary> {
    let mut h = header(
        DatasetKind::RealClutter,
        size,
        seed,
        "3-5".into(),
        command_line,
    );
    h.tasks = tasks.to_vec();
    let mut twin_writer = match twins {
        Some(dir) => {
            let mut th = h.clone();
            th.clutter = "none".into();
            Some(StillsWriter::create(dir, th)?)
        }
        None => None,
    };
    let mut w = StillsWriter::create(out, h)?;
    let mut rng = Rng::derive(seed, 77);
    for i in 0..count {
        let task = tasks[rng.below(tasks.len())];
        let n = 3 + rng.below(3);
        let spec = SceneSpec::real_clutter(task, n, rng.next_u64())?;
        let mut sim = Sim::new(&spec, SimConfig::default());
        let frame = frames::rgb(&sim.render(size));
        w.push(&frame, &label(Some(task), &sim, &spec))?;
        if let Some(tw) = twin_writer.as_mut() {
            let clean = spec.target_alone();
            let mut sim = Sim::new(&clean, SimConfig::default());
            let frame = frames::rgb(&sim.render(size));
            tw.push(&frame, &label(Some(task), &sim, &clean))?;
        }
        progress(i as u64 + 1, count as u64);
    }
    w.finish()?;
    if let Some(tw) = twin_writer {
        tw.finish()?;
    }
    Ok(Summary::stills(count))
}

/// Renders the cut-out of `kind` at grid cell `cell`: the object alone under
/// the studio look (fixed light, no shadow, no noise, aliased edges), cut
/// along its hard id mask.
pub fn render_cutout(kind: ObjectKind, cell: u8, size: u32) -> Option<Cutout> {
    let spec = SceneSpec::cutout(kind, cell);
    let mut sim = Sim::new(&spec, SimConfig::default());
    let frame = sim.render(size);
    Cutout::from_frame(
        kind.shape,
        kind.colour,
        cell,
        &frames::alpha_cut(&frame, OBJECT_ID0),
    )
}

/// Records the cut-out library: every object at each of the 16 grid cells.
pub fn record_cutouts(
    out: &Path,
    size: u32,
    command_line: &str,
    progress: Progress<'_>,
) -> Result<Summary> {
    let mut w = CutoutWriter::create(
        out,
        header(DatasetKind::Cutouts, size, 0, "none".into(), command_line),
    )?;
    let total = (ObjectKind::ALL.len() * 16) as u64;
    let mut n = 0;
    for kind in ObjectKind::ALL {
        for cell in 1..=16u8 {
            let c = render_cutout(kind, cell, size)
                .with_context(|| format!("{} is not visible at cell {cell}", kind.slug()))?;
            w.add(&c)?;
            n += 1;
            progress(n, total);
        }
    }
    w.finish()?;
    Ok(Summary {
        written: n as usize,
        frames: n as usize,
        failures: 0,
    })
}
