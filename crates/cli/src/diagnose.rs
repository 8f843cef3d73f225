//! `asor diagnose`: what ASOR is supposed to change, measured offline on
//! held-out scenes in minutes, before any closed-loop run.
//!
//! Every scene here is drawn afresh from the simulator with a seed of its
//! own (`--seed`, never a training seed), rendered with per-pixel object
//! ids, so nothing is read from the training data but the cut-out library
//! for pasted clutter.
//!
//! * **Attention** (explicit attention only), on O_RC scenes (3–5 objects
//!   anywhere, the target among them) and on the evaluation's cluttered
//!   scenes: the attention classifier's shape / colour accuracy, the share
//!   of the target's pixels inside the open mask (upsampled value > 0.5),
//!   and the share of the distractors' pixels outside it.
//! * **Invariance**: for a clean frame (the expert approaching the target
//!   of an evaluation scene, distractors removed), the latent distance to
//!   the same frame with clutter, pasted (cut-outs, as ASOR trains) and
//!   rendered (the scene's own 2–3 distractors put back, same arm pose,
//!   same look), divided by the mean distance between different clean
//!   frames of the same task. 0 is perfect invariance; 1 means clutter
//!   moves the latent as far as a different scene does.
//! * **Motor**: the motor network's mean negative log-likelihood of the
//!   expert's next command on held-out clean demonstrations, run from a
//!   reset state over whole episodes as at run time.

use std::fs;
use std::path::Path;

use anyhow::{Context, Result};
use asor_augment::{LiveClutter, Preprocess, chw_to_rgb};
use asor_data::CutoutLibrary;
use asor_model::layers::resize;
use asor_model::{AsorModel, Mode, checkpoint, task_tensors};
use asor_proto::TaskSpec;
use asor_world::expert::{Expert, run_episode};
use asor_world::render::Frame;
use asor_world::view::{ARM_ID, OBJECT_ID0};
use asor_world::{Clutter, Rng, SceneSpec, Sim, SimConfig};
use candle_core::{DType, Device, Tensor};
use image::RgbImage;
use serde::Serialize;

use crate::frames;
use crate::rrd::APP_ID;

/// What to measure.
#[derive(Debug, Clone)]
pub struct DiagnosePlan {
    /// Held-out seed of every scene.
    pub seed: u64,
    /// O_RC scenes for the attention figures.
    pub rc_scenes: usize,
    /// Evaluation scenes per task for the invariance (and attention) figures.
    pub scenes_per_task: usize,
    /// Approach frames taken from each scene.
    pub frames_per_scene: usize,
    /// Held-out clean demonstrations per task for the motor NLL.
    pub demos_per_task: usize,
    /// Examples of each kind logged as pictures.
    pub pictures: usize,
    /// Run the networks with batch statistics (training-mode batch norm,
    /// over chunks of up to 32 frames of one kind) instead of the running
    /// averages, for the attention and invariance figures: tells a
    /// batch-norm gap between training and run time from an untrained mask.
    pub batch_stats: bool,
}

impl Default for DiagnosePlan {
    fn default() -> DiagnosePlan {
        DiagnosePlan {
            seed: 9_001,
            rc_scenes: 200,
            scenes_per_task: 6,
            frames_per_scene: 3,
            demos_per_task: 3,
            pictures: 6,
            batch_stats: false,
        }
    }
}

/// Attention figures over a set of frames.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct AttentionFigures {
    /// Frames measured.
    pub frames: usize,
    /// Shape classified right.
    pub shape_accuracy: f64,
    /// Colour classified right.
    pub colour_accuracy: f64,
    /// Both right.
    pub both_accuracy: f64,
    /// Share of the target's pixels inside the open mask.
    pub target_inside: f64,
    /// Share of the distractors' pixels outside the open mask.
    pub distractors_outside: f64,
    /// Share of all pixels inside the open mask.
    pub open_share: f64,
    /// Mean mask value over the target's pixels (the up-sampled mask as the
    /// masked frame uses it, not thresholded: cells next to an open one
    /// let part of their pixels through).
    #[serde(default)]
    pub target_weight: f64,
    /// Mean mask value over the distractors' pixels.
    #[serde(default)]
    pub distractor_weight: f64,
    /// Mean mask value over all pixels.
    #[serde(default)]
    pub mean_weight: f64,
    /// Mean mask value over the arm's pixels: the motor network reads the
    /// arm's pose from the masked frame only (there is no proprioception).
    #[serde(default)]
    pub arm_weight: f64,
}

/// Attention figures of one task's evaluation scenes.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TaskAttention {
    /// The task's name.
    pub task: String,
    /// On its clean frames.
    pub clean: AttentionFigures,
    /// On the same frames with rendered clutter.
    pub cluttered: AttentionFigures,
}

/// Latent invariance figures.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct Invariance {
    /// (clean, cluttered) frame pairs.
    pub pairs: usize,
    /// Mean latent distance between different clean frames of a task.
    pub between_frames: f64,
    /// Mean distance clean → pasted clutter.
    pub pasted: f64,
    /// Mean distance clean → rendered clutter.
    pub rendered: f64,
    /// `pasted / between_frames`.
    pub pasted_ratio: f64,
    /// `rendered / between_frames`.
    pub rendered_ratio: f64,
    /// Explicit attention: the mean |clean mask − rendered-clutter mask|
    /// (up-sampled) over the pixels the distractors leave as they were,
    /// over the mean clean mask there. 0: the clutter changes the mask only
    /// where it stands; large: the mask moves about the scene, and the
    /// masked frame with it.
    pub mask_shift_rendered: Option<f64>,
}

/// Motor figures.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct MotorFigures {
    /// Held-out demonstrations.
    pub episodes: usize,
    /// Predicted commands.
    pub steps: usize,
    /// Mean negative log-likelihood per predicted command.
    pub nll: f64,
}

/// Everything `asor diagnose` measures for one checkpoint.
#[derive(Debug, Clone, Serialize)]
pub struct Diagnosis {
    /// The method.
    pub method: String,
    /// The checkpoint directory.
    pub checkpoint: String,
    /// Held-out seed.
    pub seed: u64,
    /// Attention on O_RC scenes (explicit attention only).
    pub attention_rc: Option<AttentionFigures>,
    /// Attention on the evaluation's cluttered scenes (explicit attention only).
    pub attention_eval: Option<AttentionFigures>,
    /// Attention on the same scenes' clean frames (explicit attention only).
    #[serde(default)]
    pub attention_clean: Option<AttentionFigures>,
    /// Per task (in [`TaskSpec::PAPER`] order): attention on the clean and
    /// the cluttered frames of its evaluation scenes, so a task whose target
    /// the mask covers least shows up beside its closed-loop success.
    #[serde(default)]
    pub attention_by_task: Vec<TaskAttention>,
    /// Latent invariance.
    pub invariance: Invariance,
    /// Motor NLL.
    pub motor: MotorFigures,
}

impl Diagnosis {
    /// The figures as a short text table.
    pub fn table(&self) -> String {
        let mut s = format!("{} ({})\n", self.method, self.checkpoint);
        let att = |name: &str, a: &Option<AttentionFigures>| match a {
            Some(a) => format!(
                "  attention on {name:<12} {:>4} frames: shape {:5.1} %, colour {:5.1} %, both {:5.1} %; target inside mask {:5.1} %, distractors outside {:5.1} %, open {:5.1} %; mean mask on target {:.3}, on distractors {:.3}, on the arm {:.3}, overall {:.3}\n",
                a.frames,
                100.0 * a.shape_accuracy,
                100.0 * a.colour_accuracy,
                100.0 * a.both_accuracy,
                100.0 * a.target_inside,
                100.0 * a.distractors_outside,
                100.0 * a.open_share,
                a.target_weight,
                a.distractor_weight,
                a.arm_weight,
                a.mean_weight
            ),
            None => format!("  attention on {name:<12} (no attention network)\n"),
        };
        s.push_str(&att("O_RC", &self.attention_rc));
        s.push_str(&att("eval clutter", &self.attention_eval));
        s.push_str(&att("eval clean", &self.attention_clean));
        if !self.attention_by_task.is_empty() {
            s.push_str(
                "  per task, mean mask (clean | clutter): target, arm, overall; target inside mask\n",
            );
        }
        for t in &self.attention_by_task {
            let (c, r) = (&t.clean, &t.cluttered);
            s.push_str(&format!(
                "    {:<42} {:.3} {:.3} {:.3} {:5.1} % | {:.3} {:.3} {:.3} {:5.1} %\n",
                t.task,
                c.target_weight,
                c.arm_weight,
                c.mean_weight,
                100.0 * c.target_inside,
                r.target_weight,
                r.arm_weight,
                r.mean_weight,
                100.0 * r.target_inside
            ));
        }
        let v = &self.invariance;
        s.push_str(&format!(
            "  invariance over {} pairs: between frames {:.3}; pasted {:.3} (ratio {:.3}); rendered {:.3} (ratio {:.3})\n",
            v.pairs, v.between_frames, v.pasted, v.pasted_ratio, v.rendered, v.rendered_ratio
        ));
        if let Some(m) = v.mask_shift_rendered {
            s.push_str(&format!(
                "  mask shift under rendered clutter (off the distractors, over the clean mask): {m:.3}\n"
            ));
        }
        s.push_str(&format!(
            "  motor NLL on {} held-out demos ({} commands): {:.3}\n",
            self.motor.episodes, self.motor.steps, self.motor.nll
        ));
        s
    }
}

/// A rendered frame with what each pixel shows.
struct Shot {
    rgb: RgbImage,
    frame: Frame,
    target_id: u16,
    task: TaskSpec,
}

fn shot(spec: &SceneSpec, size: u32) -> Shot {
    let mut sim = Sim::new(spec, SimConfig::default());
    let frame = sim.render(size);
    Shot {
        rgb: frames::rgb(&frame),
        target_id: OBJECT_ID0 + spec.target.unwrap_or(0) as u16,
        task: spec.task.expect("diagnosis scenes have a task"),
        frame,
    }
}

/// The networks' view of a batch of frames.
struct Seen {
    /// Encoder means `[n][dz]`.
    z: Vec<Vec<f32>>,
    /// Upsampled masks `[n][s·s]` (explicit attention).
    masks: Option<Vec<Vec<f32>>>,
    /// Predicted (shape, colour) classes.
    classes: Option<Vec<(usize, usize)>>,
    /// Masked frames and reconstructions `[n][3·s·s]`, for pictures.
    masked: Option<Vec<Vec<f32>>>,
    recon: Vec<Vec<f32>>,
}

impl Seen {
    /// The masks and classes of frames `idx` (what [`attention_figures`] reads).
    fn subset(&self, idx: &[usize]) -> Seen {
        let pick = |v: &Vec<Vec<f32>>| idx.iter().map(|&i| v[i].clone()).collect();
        Seen {
            z: Vec::new(),
            masks: self.masks.as_ref().map(pick),
            classes: self
                .classes
                .as_ref()
                .map(|c| idx.iter().map(|&i| c[i]).collect()),
            masked: None,
            recon: Vec::new(),
        }
    }
}

fn argmax(v: &[f32]) -> usize {
    v.iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map_or(0, |(i, _)| i)
}

/// How [`look`] runs the networks.
#[derive(Debug, Clone, Copy)]
struct How {
    /// The attention classifier reads the masked frame (as the run trained
    /// it, `--att-classify-masked`).
    masked_cls: bool,
    /// Batch-norm mode.
    mode: Mode,
}

fn look(model: &AsorModel, how: How, images: &[&RgbImage], tasks: &[TaskSpec]) -> Result<Seen> {
    let cfg = model.config();
    let s = cfg.size;
    let dev = model.device().clone();
    let pre = Preprocess { size: s as u32 };
    let mut seen = Seen {
        z: Vec::new(),
        masks: cfg.method.explicit_attention().then(Vec::new),
        classes: cfg.method.explicit_attention().then(Vec::new),
        masked: cfg.method.explicit_attention().then(Vec::new),
        recon: Vec::new(),
    };
    for (imgs, tks) in images.chunks(32).zip(tasks.chunks(32)) {
        let n = imgs.len();
        let mut x = Vec::with_capacity(n * 3 * s * s);
        for im in imgs {
            x.extend(pre.chw(im, (0, 0)));
        }
        let xt = Tensor::from_vec(x, (n, 3, s, s), &dev)?;
        let (t13, _) = task_tensors(tks, &dev)?;
        let zeros = Tensor::zeros((n, cfg.dz), DType::F32, &dev)?;
        let input = match model.attend(&xt, &t13, how.mode)? {
            Some((att, masked)) => {
                let a = cfg.att_side();
                let up = resize(&att.mask.reshape((n, a, a))?, s, s)?;
                let up: Vec<Vec<f32>> = up.reshape((n, s * s))?.to_vec2()?;
                let local = match &model.attention {
                    Some(net) => net.classify_local(&xt, &att.mask, how.mode)?,
                    None => None,
                };
                let (sh, co) = match (local, &model.attention, how.masked_cls) {
                    (Some(l), _, _) => l,
                    (None, Some(net), true) => net.classify_masked(&masked, &att.mask, how.mode)?,
                    _ => (att.shape_logits.clone(), att.colour_logits.clone()),
                };
                let sh: Vec<Vec<f32>> = sh.to_vec2()?;
                let co: Vec<Vec<f32>> = co.to_vec2()?;
                if let Some(m) = seen.masks.as_mut() {
                    m.extend(up);
                }
                if let Some(c) = seen.classes.as_mut() {
                    c.extend(sh.iter().zip(&co).map(|(a, b)| (argmax(a), argmax(b))));
                }
                if let Some(m) = seen.masked.as_mut() {
                    m.extend(masked.reshape((n, 3 * s * s))?.to_vec2::<f32>()?);
                }
                masked
            }
            None => xt,
        };
        let e = model.encode(&input, &t13, &zeros, how.mode)?;
        let g = model.generator.fwd(&e.mean, how.mode)?.narrow(1, 0, 3)?;
        seen.recon
            .extend(g.reshape((n, 3 * s * s))?.to_vec2::<f32>()?);
        seen.z.extend(e.mean.to_vec2::<f32>()?);
    }
    Ok(seen)
}

fn attention_figures(shots: &[&Shot], seen: &Seen) -> Option<AttentionFigures> {
    let (masks, classes) = (seen.masks.as_ref()?, seen.classes.as_ref()?);
    let mut f = AttentionFigures {
        frames: shots.len(),
        ..AttentionFigures::default()
    };
    let (mut t_in, mut t_n, mut d_out, mut d_n, mut open, mut all) =
        (0f64, 0f64, 0f64, 0f64, 0f64, 0f64);
    let (mut t_w, mut d_w, mut all_w) = (0f64, 0f64, 0f64);
    let (mut a_w, mut a_n) = (0f64, 0f64);
    for ((shot, mask), &(sh, co)) in shots.iter().zip(masks).zip(classes) {
        let shape_ok = sh == shot.task.shape.index() + 1;
        let colour_ok = co == shot.task.colour.index() + 1;
        f.shape_accuracy += f64::from(u8::from(shape_ok));
        f.colour_accuracy += f64::from(u8::from(colour_ok));
        f.both_accuracy += f64::from(u8::from(shape_ok && colour_ok));
        for (&id, &m) in shot.frame.ids.iter().zip(mask) {
            let inside = m > 0.5;
            open += f64::from(u8::from(inside));
            all += 1.0;
            all_w += f64::from(m);
            if id == ARM_ID {
                a_w += f64::from(m);
                a_n += 1.0;
            }
            if id == shot.target_id {
                t_in += f64::from(u8::from(inside));
                t_n += 1.0;
                t_w += f64::from(m);
            } else if id >= OBJECT_ID0 && id != asor_world::render::NO_ID {
                d_out += f64::from(u8::from(!inside));
                d_n += 1.0;
                d_w += f64::from(m);
            }
        }
    }
    let n = shots.len().max(1) as f64;
    f.shape_accuracy /= n;
    f.colour_accuracy /= n;
    f.both_accuracy /= n;
    f.target_inside = t_in / t_n.max(1.0);
    f.distractors_outside = d_out / d_n.max(1.0);
    f.open_share = open / all.max(1.0);
    f.target_weight = t_w / t_n.max(1.0);
    f.distractor_weight = d_w / d_n.max(1.0);
    f.mean_weight = all_w / all.max(1.0);
    f.arm_weight = a_w / a_n.max(1.0);
    Some(f)
}

fn dist(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| f64::from(x - y).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// A scene of the evaluation's primary clutter condition and the clean
/// frames of the expert approaching its target, distractors removed.
struct Pair {
    clean: Shot,
    rendered: Shot,
    pasted: RgbImage,
}

fn pairs_for(
    task: TaskSpec,
    seed: u64,
    size: u32,
    frames_per_scene: usize,
    clutter: &mut LiveClutter,
) -> Result<Vec<Pair>> {
    let cluttered = SceneSpec::for_task(task, Clutter::PAPER, seed)?;
    let mut clean_spec = cluttered.clone();
    clean_spec.objects.truncate(1);
    clean_spec.target = Some(0);
    // The expert's approach: arm poses while the target has not moved yet.
    let mut sim = Sim::new(&clean_spec, SimConfig::default());
    let start = sim.object_pose(0).translation;
    let mut expert = Expert::new(task, seed);
    let mut poses = Vec::new();
    run_episode(&mut sim, &mut expert, |sim, _| {
        let p = sim.object_pose(0).translation;
        let moved = (p[0] - start[0])
            .hypot(p[1] - start[1])
            .hypot(p[2] - start[2]);
        if moved < 0.002 && sim.held().is_none() {
            poses.push(sim.joints());
        }
    });
    let mut out = Vec::new();
    for k in 0..frames_per_scene.min(poses.len()) {
        let j = poses[(k * poses.len()) / frames_per_scene.max(1)];
        let (mut c, mut r) = (clean_spec.clone(), cluttered.clone());
        c.arm = j;
        r.arm = j;
        let clean = shot(&c, size);
        let rendered = shot(&r, size);
        clutter.new_layout(Some(task));
        let mut pasted = clean.rgb.clone();
        clutter.apply(&mut pasted);
        out.push(Pair {
            clean,
            rendered,
            pasted,
        });
    }
    Ok(out)
}

fn invariance(pairs: &[Pair], clean: &Seen, pasted: &Seen, rendered: &Seen) -> Invariance {
    let mut v = Invariance {
        pairs: pairs.len(),
        ..Invariance::default()
    };
    let n = pairs.len().max(1) as f64;
    for i in 0..pairs.len() {
        v.pasted += dist(&clean.z[i], &pasted.z[i]) / n;
        v.rendered += dist(&clean.z[i], &rendered.z[i]) / n;
    }
    let (mut sum, mut count) = (0f64, 0f64);
    for i in 0..pairs.len() {
        for j in i + 1..pairs.len() {
            if pairs[i].clean.task == pairs[j].clean.task {
                sum += dist(&clean.z[i], &clean.z[j]);
                count += 1.0;
            }
        }
    }
    v.between_frames = sum / count.max(1.0);
    let d = v.between_frames.max(1e-12);
    v.pasted_ratio = v.pasted / d;
    v.rendered_ratio = v.rendered / d;
    if let (Some(mc), Some(mr)) = (&clean.masks, &rendered.masks) {
        let (mut diff, mut base) = (0f64, 0f64);
        for (i, p) in pairs.iter().enumerate() {
            for (k, &id) in p.rendered.frame.ids.iter().enumerate() {
                let distractor = id >= OBJECT_ID0
                    && id != asor_world::render::NO_ID
                    && id != p.rendered.target_id;
                if !distractor {
                    diff += f64::from((mc[i][k] - mr[i][k]).abs());
                    base += f64::from(mc[i][k]);
                }
            }
        }
        v.mask_shift_rendered = Some(diff / base.max(1e-12));
    }
    v
}

fn motor_nll(model: &AsorModel, plan: &DiagnosePlan, size: u32) -> Result<MotorFigures> {
    let cfg = model.config();
    let dev = model.device().clone();
    let step = cfg.step_size;
    let mut fig = MotorFigures::default();
    let mut total = 0f64;
    for (ti, task) in TaskSpec::PAPER.iter().enumerate() {
        for d in 0..plan.demos_per_task {
            let seed = Rng::derive(plan.seed ^ 0x6d6f_746f, (ti * 1000 + d) as u64).next_u64();
            let Ok(spec) = SceneSpec::for_task(*task, Clutter::NONE, seed) else {
                continue;
            };
            let mut sim = Sim::new(&spec, SimConfig::default());
            let mut expert = Expert::new(*task, seed);
            let mut images = Vec::new();
            let mut rows = Vec::new();
            let out = run_episode(&mut sim, &mut expert, |sim, act| {
                images.push(frames::rgb(&sim.render(size)));
                rows.push(act.pulses.to_dataset_row(act.open));
            });
            if !out.success || images.len() < 2 * step {
                continue;
            }
            let refs: Vec<&RgbImage> = images.iter().collect();
            let seen = look(model, EVAL, &refs, &vec![*task; refs.len()])?;
            let (_, t17) = task_tensors(&[*task], &dev)?;
            let mut state = model.motor.zero_state(1, &dev)?;
            let mut r = 0;
            while r + step < rows.len() {
                let z = Tensor::from_slice(&seen.z[r], (1, cfg.dz), &dev)?;
                let y = Tensor::from_slice(&rows[r + step], (1, 7), &dev)?;
                let mix = model.motor.step(&t17, &z, &mut state)?;
                total += f64::from(mix.nll_rows(&y)?.sum_all()?.to_scalar::<f32>()?);
                fig.steps += 1;
                r += step;
            }
            fig.episodes += 1;
        }
    }
    fig.nll = total / fig.steps.max(1) as f64;
    Ok(fig)
}

fn image_of(chw: &[f32], s: usize) -> rerun::Image {
    rerun::Image::from_rgb24(chw_to_rgb(chw, s), [s as u32, s as u32])
}

fn rgb_image(im: &RgbImage) -> rerun::Image {
    rerun::Image::from_rgb24(im.as_raw().clone(), [im.width(), im.height()])
}

fn mask_image(mask: &[f32], s: usize) -> rerun::Image {
    let bytes: Vec<u8> = mask
        .iter()
        .map(|v| (v.clamp(0.0, 1.0) * 255.0) as u8)
        .collect();
    rerun::Image::from_l8(bytes, [s as u32, s as u32])
}

fn log_seen(
    rec: &rerun::RecordingStream,
    path: &str,
    input: &RgbImage,
    seen: &Seen,
    i: usize,
    s: usize,
) -> Result<()> {
    rec.log(format!("{path}/frame"), &rgb_image(input))?;
    rec.log(
        format!("{path}/reconstruction"),
        &image_of(&seen.recon[i], s),
    )?;
    if let (Some(m), Some(x)) = (&seen.masks, &seen.masked) {
        rec.log(format!("{path}/attention"), &mask_image(&m[i], s))?;
        rec.log(format!("{path}/masked"), &image_of(&x[i], s))?;
    }
    Ok(())
}

/// One picture of what the networks saw: frame | mask | masked frame |
/// reconstruction, side by side, 4× (nearest), as `dir/{name}.png`.
fn save_sheet(
    dir: &Path,
    name: &str,
    input: &RgbImage,
    seen: &Seen,
    i: usize,
    s: usize,
) -> Result<()> {
    let mut panels = vec![input.clone()];
    let from_chw = |v: &[f32]| RgbImage::from_raw(s as u32, s as u32, chw_to_rgb(v, s));
    if let (Some(m), Some(x)) = (&seen.masks, &seen.masked) {
        let grey: Vec<u8> = m[i]
            .iter()
            .flat_map(|v| [(v.clamp(0.0, 1.0) * 255.0) as u8; 3])
            .collect();
        panels.extend(RgbImage::from_raw(s as u32, s as u32, grey));
        panels.extend(from_chw(&x[i]));
    }
    panels.extend(from_chw(&seen.recon[i]));
    let k = 4;
    let (w, h) = (input.width(), input.height());
    let mut sheet = RgbImage::new(w * k * panels.len() as u32, h * k);
    for (p, im) in panels.iter().enumerate() {
        for (x, y, px) in im.enumerate_pixels() {
            for dy in 0..k {
                for dx in 0..k {
                    sheet.put_pixel((p as u32 * w + x) * k + dx, y * k + dy, *px);
                }
            }
        }
    }
    fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let file = dir.join(format!("{name}.png"));
    sheet
        .save(&file)
        .with_context(|| format!("writing {}", file.display()))
}

/// The networks as at run time (the motor NLL always runs so).
const EVAL: How = How {
    masked_cls: false,
    mode: Mode::Eval,
};

/// Whether the run's plan (`trainer.json` beside the weights, if any) had
/// the attention classifier read the masked frame.
fn trained_on_masked_frames(ck: &Path) -> bool {
    [
        ck.join("trainer.json"),
        ck.join("checkpoint").join("trainer.json"),
    ]
    .iter()
    .find_map(|p| fs::read_to_string(p).ok())
    .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
    .and_then(|v| v["plan"]["att_classify_masked"].as_bool())
    .unwrap_or(false)
}

/// Measures the checkpoint in `ck` (cut-outs for pasted clutter from
/// `data/cutouts`), writes `out/diagnose.json`, `out/diagnose.rrd` and
/// picture sheets under `out/pictures/`.
pub fn diagnose(ck: &Path, data: &Path, out: &Path, plan: &DiagnosePlan) -> Result<Diagnosis> {
    let model =
        checkpoint::load(ck, &Device::Cpu).with_context(|| format!("loading {}", ck.display()))?;
    let cfg = model.config().clone();
    let how = How {
        masked_cls: trained_on_masked_frames(ck),
        mode: if plan.batch_stats {
            Mode::Batch
        } else {
            Mode::Eval
        },
    };
    let size = cfg.size as u32;
    let s = cfg.size;
    let cutouts = CutoutLibrary::open(data.join("cutouts"))
        .with_context(|| format!("opening {}", data.join("cutouts").display()))?;
    fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let rec = rerun::RecordingStreamBuilder::new(APP_ID)
        .recording_id(format!("diagnose-{}-{}", cfg.method, plan.seed))
        .save(out.join("diagnose.rrd"))
        .context("opening diagnose.rrd")?;

    let pics = out.join("pictures");
    // Attention on held-out O_RC scenes.
    let mut rng = Rng::derive(plan.seed, 0x7263);
    let mut rc = Vec::new();
    for i in 0..plan.rc_scenes {
        let task = TaskSpec::PAPER[i % TaskSpec::PAPER.len()];
        let n = 3 + rng.below(3);
        let spec = SceneSpec::real_clutter(task, n, rng.next_u64())?;
        rc.push(shot(&spec, size));
    }
    let rc_seen = look(
        &model,
        how,
        &rc.iter().map(|s| &s.rgb).collect::<Vec<_>>(),
        &rc.iter().map(|s| s.task).collect::<Vec<_>>(),
    )?;
    let attention_rc = attention_figures(&rc.iter().collect::<Vec<_>>(), &rc_seen);
    for (i, shot) in rc.iter().enumerate().take(plan.pictures) {
        rec.set_time_sequence("example", i as i64);
        log_seen(&rec, "diagnose/rc", &shot.rgb, &rc_seen, i, s)?;
        save_sheet(&pics, &format!("rc-{i}"), &shot.rgb, &rc_seen, i, s)?;
    }

    // Invariance on the evaluation's scenes.
    let mut clutter = LiveClutter::new(cutouts, (2, 3), plan.seed ^ 0x7061_7374);
    let mut pairs = Vec::new();
    for (ti, task) in TaskSpec::PAPER.iter().enumerate() {
        for k in 0..plan.scenes_per_task {
            let seed = Rng::derive(plan.seed ^ 0x6576_616c, (ti * 1000 + k) as u64).next_u64();
            match pairs_for(*task, seed, size, plan.frames_per_scene, &mut clutter) {
                Ok(p) => pairs.extend(p),
                Err(e) => tracing::debug!("scene {task} {seed}: {e}"),
            }
        }
    }
    let tasks: Vec<TaskSpec> = pairs.iter().map(|p| p.clean.task).collect();
    let clean = look(
        &model,
        how,
        &pairs.iter().map(|p| &p.clean.rgb).collect::<Vec<_>>(),
        &tasks,
    )?;
    let rendered = look(
        &model,
        how,
        &pairs.iter().map(|p| &p.rendered.rgb).collect::<Vec<_>>(),
        &tasks,
    )?;
    let pasted = look(
        &model,
        how,
        &pairs.iter().map(|p| &p.pasted).collect::<Vec<_>>(),
        &tasks,
    )?;
    let invariance = invariance(&pairs, &clean, &pasted, &rendered);
    let attention_eval = attention_figures(
        &pairs.iter().map(|p| &p.rendered).collect::<Vec<_>>(),
        &rendered,
    );
    let attention_clean =
        attention_figures(&pairs.iter().map(|p| &p.clean).collect::<Vec<_>>(), &clean);
    let attention_by_task = if attention_clean.is_some() {
        TaskSpec::PAPER
            .iter()
            .filter_map(|task| {
                let idx: Vec<usize> = (0..pairs.len()).filter(|&i| tasks[i] == *task).collect();
                let sub = |seen: &Seen| seen.subset(&idx);
                Some(TaskAttention {
                    task: task.to_string(),
                    clean: attention_figures(
                        &idx.iter().map(|&i| &pairs[i].clean).collect::<Vec<_>>(),
                        &sub(&clean),
                    )?,
                    cluttered: attention_figures(
                        &idx.iter().map(|&i| &pairs[i].rendered).collect::<Vec<_>>(),
                        &sub(&rendered),
                    )?,
                })
            })
            .collect()
    } else {
        Vec::new()
    };
    let step = (pairs.len() / plan.pictures.max(1)).max(1);
    for (k, i) in (0..pairs.len())
        .step_by(step)
        .take(plan.pictures)
        .enumerate()
    {
        rec.set_time_sequence("example", k as i64);
        for (kind, input, seen) in [
            ("clean", &pairs[i].clean.rgb, &clean),
            ("rendered", &pairs[i].rendered.rgb, &rendered),
            ("pasted", &pairs[i].pasted, &pasted),
        ] {
            log_seen(&rec, &format!("diagnose/pair/{kind}"), input, seen, i, s)?;
            save_sheet(&pics, &format!("{kind}-{k}"), input, seen, i, s)?;
        }
    }

    let motor = motor_nll(&model, plan, size)?;
    let d = Diagnosis {
        method: cfg.method.to_string(),
        checkpoint: ck.display().to_string(),
        seed: plan.seed,
        attention_rc,
        attention_eval,
        attention_clean,
        attention_by_task,
        invariance,
        motor,
    };
    rec.log("diagnose/summary", &rerun::TextDocument::new(d.table()))?;
    rec.flush_blocking().context("flushing diagnose.rrd")?;
    fs::write(out.join("diagnose.json"), serde_json::to_vec_pretty(&d)?)
        .with_context(|| format!("writing {}", out.join("diagnose.json").display()))?;
    Ok(d)
}
