//! The scripted expert: does each task the way a teleoperating human would,
//! commanding at 10 Hz like the original recordings.
//!
//! It moves the grasp point in straight lines at a per-episode speed, with
//! small tremor, hesitations at phase changes, and closed-loop corrections
//! (it re-reads the target's pose every step, retries a failed grasp and
//! steers a push back onto the object). It sees the true object poses: it
//! plays the human demonstrator, not a policy.

use crate::arm::{DOWN, Joints, Pulses, ToolPose};
use crate::physics::yaw_of;
use crate::rng::Rng;
use crate::scene::Placement;
use crate::sim::Sim;
use asor_proto::{Action, Shape, TaskSpec};
use std::f32::consts::PI;

/// One command of the expert.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Act {
    /// Servo pulses to send.
    pub pulses: Pulses,
    /// The gripper flag as recorded in the dataset (1 open, 0 closed).
    pub open: f32,
    /// The expert considers the task finished (or given up).
    pub done: bool,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Approach,
    Descend,
    Close(u32),
    Lift,
    Hold(u32),
    Backoff,
    PushApproach,
    PushDescend,
    Sweep,
    Retreat,
    Done,
}

/// Height of the grasp point while travelling over the table.
const TRAVEL_HEIGHT: f32 = 0.13;

/// Wrist-rotate limits in radians (from the safe pulse range 600..2400 about 1350).
const ROLL_MIN: f32 = -67.0 * PI / 180.0;
const ROLL_MAX: f32 = 94.0 * PI / 180.0;

/// Maps a closing-line yaw (defined mod π) and the base yaw to a wrist roll in range.
fn roll_for(closing_yaw: f32, base: f32) -> f32 {
    let mut r = closing_yaw + base;
    r = (r + PI / 2.0).rem_euclid(PI) - PI / 2.0;
    for cand in [r, r + PI, r - PI] {
        if (ROLL_MIN..=ROLL_MAX).contains(&cand) {
            return cand;
        }
    }
    r.clamp(ROLL_MIN, ROLL_MAX)
}

fn round_object(shape: Shape) -> bool {
    matches!(shape, Shape::Plate | Shape::Bowl | Shape::Ring)
}

/// Grasp point and closing-line yaw for an object at `(x, y, z_center)` with `yaw`.
fn grasp_at(p: &Placement, z_center: f32) -> ([f32; 3], f32) {
    let g = p.kind.grasp();
    if round_object(p.kind.shape) {
        // Take the rim at a side of the object as seen from the base, so the
        // fingers close across the wall with the wrist near its centre roll.
        let rho = -g.point[0];
        let b = p.x.atan2(p.y);
        let theta = [-b, std::f32::consts::PI - b]
            .into_iter()
            .min_by(|a, c| {
                (p.x + rho * a.cos())
                    .abs()
                    .total_cmp(&(p.x + rho * c.cos()).abs())
            })
            .unwrap_or(-b);
        (
            [
                p.x + rho * theta.cos(),
                p.y + rho * theta.sin(),
                z_center + g.point[2],
            ],
            theta,
        )
    } else {
        let (s, c) = p.yaw.sin_cos();
        (
            [
                p.x + c * g.point[0] - s * g.point[1],
                p.y + s * g.point[0] + c * g.point[1],
                z_center + g.point[2],
            ],
            p.yaw + g.closing_yaw,
        )
    }
}

/// Where the expert closes the gripper on an object at its initial placement.
pub fn grasp_point(p: &Placement) -> [f32; 3] {
    grasp_at(p, p.kind.half_extents()[2]).0
}

/// The grasp point and the closing line's yaw (the fingers close along it)
/// for an object at its initial placement.
pub fn grasp_line(p: &Placement) -> ([f32; 3], f32) {
    grasp_at(p, p.kind.half_extents()[2])
}

/// How far from the grasp point, along the closing line, the open
/// fingers' outer faces reach (half the widest gap plus a finger).
pub const FINGER_REACH: f32 = crate::arm::MAX_GAP / 2.0 + 0.008;
/// Half the width of a finger, across the closing line.
pub const FINGER_HALF_WIDTH: f32 = 0.012;
/// How far left of a pushed object's edge the fingers come down.
pub const PUSH_APPROACH: f32 = 0.035 + 0.012;
/// How far right the expert pushes an object at most.
pub const PUSH_TRAVEL: f32 = 0.18;

fn push_height(p: &Placement) -> f32 {
    let h = 2.0 * p.kind.half_extents()[2];
    (h * 0.42).clamp(0.009, 0.025)
}

fn push_offset(p: &Placement) -> f32 {
    p.kind.half_extents()[0].max(p.kind.half_extents()[1]) + 0.035
}

/// Whether the expert can reach everything a task at this placement needs.
pub fn feasible(task: &TaskSpec, p: &Placement) -> bool {
    let reach = |pos: [f32; 3]| {
        Joints::inverse(
            &ToolPose {
                position: pos,
                pitch: DOWN,
                roll: 0.0,
            },
            1.0,
        )
        .is_ok()
    };
    match task.action {
        Action::PickUp => {
            let g = grasp_point(p);
            reach(g) && reach([g[0], g[1], g[2] + 0.09]) && reach([g[0], g[1], 0.18])
        }
        Action::Push => {
            let z = push_height(p);
            let x0 = p.x - push_offset(p);
            reach([x0, p.y, z])
                && reach([x0, p.y, 0.10])
                && reach([p.x + 0.19, p.y, z])
                && reach([p.x + 0.19, p.y, 0.10])
        }
    }
}

/// The scripted demonstrator.
#[derive(Debug, Clone)]
pub struct Expert {
    task: TaskSpec,
    rng: Rng,
    phase: Phase,
    cmd: Option<ToolPose>,
    grip: f32,
    speed: f32,
    hover: f32,
    lift_to: f32,
    hold_steps: u32,
    pause: u32,
    retries: u32,
    push_goal_x: f32,
    jitter: [f32; 2],
    retreat_to: Option<[f32; 3]>,
    last: Option<Pulses>,
    last_ok: Option<ToolPose>,
    blocked: u32,
    phase_steps: u32,
}

impl Expert {
    /// An expert for `task` with its own variability seed.
    pub fn new(task: TaskSpec, seed: u64) -> Expert {
        let mut rng = Rng::derive(seed, 10);
        let phase = match task.action {
            Action::PickUp => Phase::Approach,
            Action::Push => Phase::PushApproach,
        };
        Expert {
            task,
            phase,
            cmd: None,
            grip: if task.action == Action::PickUp {
                1.0
            } else {
                0.0
            },
            speed: rng.range(0.09, 0.15),
            hover: rng.range(0.05, 0.08),
            lift_to: rng.range(0.13, 0.17),
            hold_steps: rng.range(8.0, 15.0) as u32,
            pause: 0,
            retries: 0,
            push_goal_x: rng.range(0.15, 0.18),
            jitter: [rng.range(-0.003, 0.003), rng.range(-0.003, 0.003)],
            retreat_to: None,
            last: None,
            last_ok: None,
            blocked: 0,
            phase_steps: 0,
            rng,
        }
    }

    /// The task being demonstrated.
    pub fn task(&self) -> TaskSpec {
        self.task
    }

    /// Whether the expert has finished.
    pub fn done(&self) -> bool {
        self.phase == Phase::Done
    }

    fn target_state(&self, sim: &Sim) -> Option<(Placement, f32)> {
        let i = sim.spec().target?;
        let pose = sim.object_pose(i);
        let kind = sim.spec().objects[i].kind;
        let p = Placement {
            kind,
            x: pose.translation[0],
            y: pose.translation[1],
            yaw: yaw_of(&pose),
        };
        Some((p, pose.translation[2]))
    }

    /// Moves the commanded tool toward `goal` by at most `speed · dt`; true when there.
    fn move_toward(&mut self, goal: [f32; 3], speed: f32, dt: f32) -> bool {
        // A goal beyond reach: stop where the arm can still go, as a human
        // at the end of the joystick's travel would.
        if self.blocked >= 3 {
            self.blocked = 0;
            return true;
        }
        let Some(cmd) = self.cmd.as_mut() else {
            return false;
        };
        let d = [
            goal[0] - cmd.position[0],
            goal[1] - cmd.position[1],
            goal[2] - cmd.position[2],
        ];
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let step = speed * dt;
        if n <= step {
            cmd.position = goal;
            return true;
        }
        for (p, dv) in cmd.position.iter_mut().zip(d) {
            *p += dv / n * step;
        }
        false
    }

    fn arm_caught_up(&self, sim: &Sim) -> bool {
        // The arm may stall (on the table, on an object): don't wait forever.
        if self.phase_steps > 40 {
            return true;
        }
        let Some(cmd) = self.cmd else { return false };
        let t = sim.joints().forward().tool;
        let e = (t[0] - cmd.position[0])
            .hypot(t[1] - cmd.position[1])
            .hypot(t[2] - cmd.position[2]);
        e < 0.004 && (sim.joints().wrist_rotate - sim.target().wrist_rotate).abs() < 0.05
    }

    fn next_phase(&mut self, phase: Phase) {
        self.phase = phase;
        self.phase_steps = 0;
        if self.rng.chance(0.35) {
            self.pause = self.rng.range(1.0, 5.0) as u32;
        }
    }

    /// The next command, given the simulator's current state.
    pub fn act(&mut self, sim: &Sim) -> Act {
        let dt = sim.config().control_period;
        if self.cmd.is_none() {
            let j = sim.joints();
            self.cmd = Some(ToolPose {
                position: j.forward().tool,
                pitch: j.gripper_pitch(),
                roll: j.wrist_rotate,
            });
        }
        let target = self.target_state(sim);
        self.phase_steps += 1;
        if self.pause > 0 {
            self.pause -= 1;
        } else if let Some((p, zc)) = target {
            self.plan(sim, &p, zc, dt);
        } else {
            self.phase = Phase::Done;
        }
        // Bring the pitch to straight down gradually.
        if let Some(cmd) = self.cmd.as_mut() {
            cmd.pitch += (DOWN - cmd.pitch).clamp(-0.3 * dt * 10.0, 0.3 * dt * 10.0);
        }
        let mut tool = self.cmd.unwrap_or(ToolPose {
            position: [0.0, 0.15, 0.18],
            pitch: DOWN,
            roll: 0.0,
        });
        // Hand tremor: a millimetre or so.
        tool.position[0] += self.rng.normal() * 0.0006;
        tool.position[1] += self.rng.normal() * 0.0006;
        let pulses = match Joints::inverse(&tool, self.grip) {
            Ok(j) => {
                self.last_ok = self.cmd;
                self.blocked = 0;
                j.to_pulses()
            }
            Err(_) => {
                self.blocked += 1;
                if let Some(ok) = self.last_ok {
                    self.cmd = Some(ok);
                }
                self.last.unwrap_or_else(|| sim.target().to_pulses())
            }
        };
        self.last = Some(pulses);
        Act {
            pulses,
            open: if self.grip > 0.5 { 1.0 } else { 0.0 },
            done: self.phase == Phase::Done,
        }
    }

    fn plan(&mut self, sim: &Sim, p: &Placement, zc: f32, dt: f32) {
        let (grasp, closing) = grasp_at(p, zc);
        let base = grasp[0].atan2(grasp[1]);
        let v = self.speed;
        match self.phase {
            Phase::Approach => {
                self.grip = 1.0;
                if let Some(c) = self.cmd.as_mut() {
                    c.roll = roll_for(closing, base);
                }
                // Travel high over the clutter, then come down over the target.
                let (gx, gy) = (grasp[0] + self.jitter[0], grasp[1] + self.jitter[1]);
                let far = self
                    .cmd
                    .is_some_and(|c| (c.position[0] - gx).hypot(c.position[1] - gy) > 0.015);
                let z = grasp[2] + self.hover;
                let goal = [gx, gy, if far { z.max(TRAVEL_HEIGHT) } else { z }];
                if self.move_toward(goal, v, dt) && !far && self.arm_caught_up(sim) {
                    self.next_phase(Phase::Descend);
                }
            }
            Phase::Descend => {
                if let Some(c) = self.cmd.as_mut() {
                    c.roll = roll_for(closing, base);
                }
                let goal = grasp;
                if self.move_toward(goal, v * 0.5, dt) && self.arm_caught_up(sim) {
                    self.next_phase(Phase::Close(0));
                }
            }
            Phase::Close(n) => {
                self.grip = 0.0;
                if sim.held() == sim.spec().target && sim.held().is_some() {
                    self.next_phase(Phase::Lift);
                } else if n > 14 {
                    self.next_phase(Phase::Backoff);
                } else {
                    self.phase = Phase::Close(n + 1);
                }
            }
            Phase::Lift => {
                let Some(c) = self.cmd else { return };
                let goal = [c.position[0], c.position[1], self.lift_to];
                if sim.held().is_none() {
                    self.next_phase(Phase::Backoff);
                } else if self.move_toward(goal, v * 0.8, dt) && self.arm_caught_up(sim) {
                    let lifted = sim
                        .held()
                        .is_some_and(|i| sim.object_lift(i) > crate::sim::LIFT_SUCCESS + 0.01);
                    self.next_phase(if lifted {
                        Phase::Hold(0)
                    } else {
                        Phase::Backoff
                    });
                }
            }
            Phase::Hold(n) => {
                if n >= self.hold_steps {
                    self.phase = Phase::Done;
                } else {
                    self.phase = Phase::Hold(n + 1);
                }
            }
            Phase::Backoff => {
                self.grip = 1.0;
                let Some(c) = self.cmd else { return };
                let goal = [c.position[0], c.position[1], grasp[2] + self.hover];
                if self.move_toward(goal, v, dt) && self.arm_caught_up(sim) {
                    self.retries += 1;
                    if self.retries > 3 {
                        self.phase = Phase::Done;
                    } else {
                        self.jitter = [0.0, 0.0];
                        self.next_phase(Phase::Approach);
                    }
                }
            }
            Phase::PushApproach => {
                self.grip = 0.0;
                if let Some(c) = self.cmd.as_mut() {
                    c.roll = roll_for(PI / 2.0, base);
                }
                let goal = [p.x - push_offset(p), p.y + self.jitter[1], 0.10];
                if self.move_toward(goal, v, dt) && self.arm_caught_up(sim) {
                    self.next_phase(Phase::PushDescend);
                }
            }
            Phase::PushDescend => {
                let Some(c) = self.cmd else { return };
                let goal = [c.position[0], p.y, push_height(p)];
                if self.move_toward(goal, v * 0.6, dt) && self.arm_caught_up(sim) {
                    self.push_goal_x += sim.spec().objects[sim.spec().target.unwrap_or(0)].x;
                    self.next_phase(Phase::Sweep);
                }
            }
            Phase::Sweep => {
                let Some(c) = self.cmd else { return };
                // Steer toward the object's centre line while sweeping right.
                let y = c.position[1] + (p.y - c.position[1]).clamp(-0.004, 0.004);
                let goal = [self.push_goal_x, y, push_height(p)];
                if let Some(cm) = self.cmd.as_mut() {
                    cm.position[1] = y;
                }
                if self.move_toward(goal, v * 0.6, dt) && self.arm_caught_up(sim) {
                    self.next_phase(Phase::Retreat);
                }
            }
            Phase::Retreat => {
                let Some(c) = self.cmd else { return };
                let goal =
                    *self
                        .retreat_to
                        .get_or_insert([c.position[0] - 0.02, c.position[1], 0.10]);
                if self.move_toward(goal, v, dt) && self.arm_caught_up(sim) {
                    self.phase = Phase::Done;
                }
            }
            Phase::Done => {}
        }
    }
}

/// Runs the expert on a scene until it is done or time runs out, calling
/// `observe(sim, act)` before each command is applied (that is where a
/// recorder renders the frame and writes the row).
pub fn run_episode(
    sim: &mut Sim,
    expert: &mut Expert,
    observe: impl FnMut(&mut Sim, &Act),
) -> crate::sim::Outcome {
    run_episode_with(sim, expert, None, observe)
}

/// [`run_episode`], with the executed command disturbed by `perturb`
/// (the recorded [`Act`] stays the expert's own).
pub fn run_episode_with(
    sim: &mut Sim,
    expert: &mut Expert,
    mut perturb: Option<&mut Perturbation>,
    mut observe: impl FnMut(&mut Sim, &Act),
) -> crate::sim::Outcome {
    loop {
        let act = expert.act(sim);
        observe(sim, &act);
        if act.done || sim.timed_out() {
            break;
        }
        let sent = match perturb.as_deref_mut() {
            Some(p) => p.apply(&act.pulses),
            None => act.pulses,
        };
        sim.command(&sent);
        sim.step();
    }
    sim.outcome()
}

/// Disturbances of the executed command while the expert demonstrates
/// (DART, Laskey et al. 2017): now and then the arm is sent the expert's
/// tool pose plus an offset that swells and fades over about a second,
/// while the recorded row stays the expert's command. The demonstrations
/// then hold states off the expert's path with the command that corrects
/// them, and a grasp disturbed into a miss shows the expert's retry.
#[derive(Debug, Clone)]
pub struct Perturbation {
    rng: Rng,
    sigma: f32,
    rate: f32,
    burst: Option<([f32; 3], u32, u32)>,
}

impl Perturbation {
    /// Offsets of standard deviation `sigma_m` metres (horizontal; half
    /// that, upward only, vertically), a burst starting with probability
    /// `rate` per control step.
    pub fn new(sigma_m: f32, rate: f32, seed: u64) -> Perturbation {
        Perturbation {
            rng: Rng::derive(seed, 0x6461_7274),
            sigma: sigma_m.max(0.0),
            rate: rate.clamp(0.0, 1.0),
            burst: None,
        }
    }

    /// The offset of this step, advancing the burst.
    pub fn offset(&mut self) -> [f32; 3] {
        if self.burst.is_none() && self.sigma > 0.0 && self.rng.chance(self.rate) {
            let peak = [
                self.rng.normal() * self.sigma,
                self.rng.normal() * self.sigma,
                self.rng.normal().abs() * self.sigma * 0.5,
            ];
            let len = self.rng.range(6.0, 15.0) as u32;
            self.burst = Some((peak, 0, len));
        }
        let Some((peak, i, len)) = self.burst else {
            return [0.0; 3];
        };
        let w = (PI * (i + 1) as f32 / (len + 1) as f32).sin();
        self.burst = (i + 1 < len).then_some((peak, i + 1, len));
        [peak[0] * w, peak[1] * w, peak[2] * w]
    }

    /// The pulses to send for the expert's `pulses`: the same joints with
    /// the tool moved by this step's offset, or the expert's own where the
    /// offset pose is out of reach.
    pub fn apply(&mut self, pulses: &Pulses) -> Pulses {
        let d = self.offset();
        if d == [0.0; 3] {
            return *pulses;
        }
        let j = pulses.to_joints();
        let t = j.forward().tool;
        let pose = ToolPose {
            position: [t[0] + d[0], t[1] + d[1], t[2] + d[2]],
            pitch: j.gripper_pitch(),
            roll: j.wrist_rotate,
        };
        match Joints::inverse(&pose, j.grip) {
            Ok(moved) => moved.to_pulses(),
            Err(_) => *pulses,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{Clutter, SceneSpec};
    use crate::sim::SimConfig;

    #[test]
    fn a_perturbation_swells_and_fades_and_is_off_at_zero_sigma() {
        let mut off = Perturbation::new(0.0, 1.0, 1);
        let p = Joints::home().to_pulses();
        for _ in 0..50 {
            assert_eq!(off.offset(), [0.0; 3]);
            assert_eq!(off.apply(&p), p);
        }
        let mut on = Perturbation::new(0.01, 0.05, 2);
        let (mut bursts, mut quiet, mut prev_zero) = (0, 0, true);
        for _ in 0..2000 {
            let d = on.offset();
            let zero = d == [0.0; 3];
            if prev_zero && !zero {
                bursts += 1;
            }
            quiet += usize::from(zero);
            prev_zero = zero;
            // Vertical offsets only lift the tool; nothing is far beyond 5 σ.
            assert!(d[2] >= 0.0 && d.iter().all(|v| v.abs() < 0.05), "{d:?}");
        }
        assert!(
            bursts > 20 && quiet > 500,
            "{bursts} bursts, {quiet} quiet steps"
        );
    }

    #[test]
    fn the_expert_succeeds_in_near_clutter() {
        // The near condition keeps only the expert's swept path clear; the
        // expert must still do the task (1 000 episodes: 99.6 %).
        let near: Clutter = "near:2-3".parse().unwrap();
        let mut wins = 0;
        let mut total = 0;
        for task in TaskSpec::PAPER {
            for seed in 0..3 {
                let spec = SceneSpec::for_task(task, near, 500 + seed).unwrap();
                let mut sim = Sim::new(&spec, SimConfig::default());
                let mut expert = Expert::new(task, 500 + seed);
                wins += usize::from(run_episode(&mut sim, &mut expert, |_, _| {}).success);
                total += 1;
            }
        }
        assert!(wins * 100 >= total * 95, "{wins} of {total}");
    }

    #[test]
    fn a_disturbed_expert_still_succeeds_and_its_rows_are_its_own() {
        let mut wins = 0;
        let mut moved = 0;
        let tasks = [TaskSpec::PAPER[0], TaskSpec::PAPER[3], TaskSpec::PAPER[8]];
        for (i, task) in tasks.into_iter().enumerate() {
            let seed = 40 + i as u64;
            let spec = SceneSpec::for_task(task, Clutter::NONE, seed).unwrap();
            let mut sim = Sim::new(&spec, SimConfig::default());
            let mut expert = Expert::new(task, seed);
            let mut perturb = Perturbation::new(0.01, 0.08, seed);
            let mut last: Option<Pulses> = None;
            let out = run_episode_with(&mut sim, &mut expert, Some(&mut perturb), |sim, act| {
                // The arm was sent something other than the recorded row.
                if let Some(p) = last {
                    let sent = sim.target().to_pulses();
                    let far = sent.0.iter().zip(p.0).any(|(a, b)| a.abs_diff(b) > 5);
                    moved += usize::from(far);
                }
                last = Some(act.pulses);
            });
            wins += usize::from(out.success);
        }
        assert!(moved > 0, "no command was disturbed");
        assert!(wins >= 2, "the disturbed expert won {wins} of 3");
    }
}
