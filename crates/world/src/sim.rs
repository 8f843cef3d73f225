//! The simulator: a scene, its physics, the servo model and the grasp rule.
//!
//! ## Grasp rule
//! While the gripper is closing (commanded closed and its fingers still
//! moving together) and no object is held, an object is grasped when **both**
//! fingers are in contact with it. Closed fingers pushing an object never
//! grasp it. From then on the fingers stop
//! at their current gap (the servo stalls on the object, as the real one
//! does), and the object is carried rigidly with the gripper (it becomes a
//! kinematic body following the palm). Commanding the gripper to open by more
//! than a small margin releases it, and it falls free again. A gripper that
//! closes on only one side of an object pushes it instead.
//!
//! ## Servos
//! Commands are SSC-32 pulse widths. A channel whose target is outside its
//! safe range keeps its previous target (the authors' driver rule). Joints
//! slew toward their targets at [`crate::arm::MAX_SPEED`]. A motion that would
//! put the fingertips into the table top is not executed (the arm stalls).

use crate::arm::{CHANNELS, Joints, Pulses, SAFE_RANGE};
use crate::objects::ObjectKind;
use crate::physics::{self, LinkPoses, Physics, TABLE_MAX, TABLE_MIN, link_poses, links};
use crate::render::{self, Material, Mesh, Pose, Renderer};
use crate::scene::SceneSpec;
use crate::view::{self, ArmMeshes};
use asor_proto::{Action, TaskSpec};
use serde::{Deserialize, Serialize};

/// Simulator settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SimConfig {
    /// Physics steps per second.
    pub physics_hz: u32,
    /// Camera / command period in seconds (the recordings are 10 Hz).
    pub control_period: f32,
    /// Episode time limit in seconds (the paper's 2 minutes).
    pub time_limit: f32,
}

impl Default for SimConfig {
    fn default() -> SimConfig {
        SimConfig {
            physics_hz: 60,
            control_period: 0.1,
            time_limit: 120.0,
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Held {
    object: usize,
    rel: Pose,
    gap_grip: f32,
}

/// Result of an episode for its task.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Outcome {
    /// The task's success rule holds.
    pub success: bool,
    /// Height of the target's lowest point above the table (m).
    pub lift: f32,
    /// Displacement of the target along +x since the start (m).
    pub dx: f32,
    /// Whether the target is resting on the table (not fallen off).
    pub on_table: bool,
    /// Whether the target is held by the gripper.
    pub held: bool,
    /// Simulated time (s).
    pub time: f32,
}

/// Pick-up succeeds when the target is held at least this high (m).
pub const LIFT_SUCCESS: f32 = 0.05;
/// Push succeeds when the target moved at least this far right (m).
pub const PUSH_SUCCESS: f32 = 0.10;

/// A running simulation.
pub struct Sim {
    cfg: SimConfig,
    spec: SceneSpec,
    physics: Physics,
    joints: Joints,
    target: Joints,
    held: Option<Held>,
    time: f32,
    frames_rendered: u64,
    start: Vec<Pose>,
    arm_meshes: ArmMeshes,
    meshes: Vec<Mesh>,
    materials: Vec<Material>,
    rejected_commands: u64,
    renderer: Renderer,
}

impl Sim {
    /// Builds the scene.
    pub fn new(spec: &SceneSpec, cfg: SimConfig) -> Sim {
        let poses: Vec<Pose> = spec
            .objects
            .iter()
            .map(|p| {
                let hz = p.kind.half_extents()[2];
                physics::planar_pose(p.x, p.y, p.yaw, hz + 0.0005)
            })
            .collect();
        let kinds: Vec<(ObjectKind, Pose)> = spec
            .objects
            .iter()
            .map(|p| p.kind)
            .zip(poses.iter().copied())
            .collect();
        let physics = Physics::new(&kinds, &spec.arm.forward(), 1.0 / cfg.physics_hz as f32);
        Sim {
            cfg,
            physics,
            joints: spec.arm,
            target: spec.arm,
            held: None,
            time: 0.0,
            frames_rendered: 0,
            start: poses,
            arm_meshes: ArmMeshes::new(),
            meshes: spec.objects.iter().map(|p| p.kind.mesh()).collect(),
            materials: spec.objects.iter().map(|p| p.kind.material()).collect(),
            rejected_commands: 0,
            renderer: Renderer::new(),
            spec: spec.clone(),
        }
    }

    /// The scene this simulation was built from.
    pub fn spec(&self) -> &SceneSpec {
        &self.spec
    }

    /// Settings.
    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    /// Sets new servo targets. Channels outside their safe range keep their
    /// previous target; returns how many channels were refused.
    pub fn command(&mut self, pulses: &Pulses) -> usize {
        let old = self.target.to_pulses().0;
        let mut cur = old;
        let mut refused = 0;
        for ch in 0..CHANNELS {
            let (lo, _, hi) = SAFE_RANGE[ch];
            if (lo..=hi).contains(&pulses.0[ch]) {
                cur[ch] = pulses.0[ch];
            } else {
                refused += 1;
            }
        }
        if refused > 0 {
            self.rejected_commands += 1;
        }
        let next = Pulses(cur).to_joints();
        // Keep exact angles for channels that did not change, so repeated
        // commands do not drift by rounding.
        let mut t = self.target.to_array();
        let n = next.to_array();
        for ch in 0..CHANNELS {
            if cur[ch] != old[ch] {
                t[ch] = n[ch];
            }
        }
        self.target = Joints::from_array(t);
        refused
    }

    /// Current joint state.
    pub fn joints(&self) -> Joints {
        self.joints
    }

    /// Current servo targets.
    pub fn target(&self) -> Joints {
        self.target
    }

    /// Simulated time in seconds.
    pub fn time(&self) -> f32 {
        self.time
    }

    /// Whether the time limit has passed.
    pub fn timed_out(&self) -> bool {
        self.time >= self.cfg.time_limit
    }

    /// Index of the held object, if any.
    pub fn held(&self) -> Option<usize> {
        self.held.map(|h| h.object)
    }

    /// Number of objects.
    pub fn object_count(&self) -> usize {
        self.start.len()
    }

    /// World pose of object `i`.
    pub fn object_pose(&self, i: usize) -> Pose {
        self.physics.object_pose(i)
    }

    /// Lowest point of object `i` above the table top.
    pub fn object_lift(&self, i: usize) -> f32 {
        self.physics.object_min_z(i)
    }

    /// Poses of the arm's links now.
    pub fn link_poses(&self) -> LinkPoses {
        link_poses(&self.joints.forward())
    }

    /// Advances one control period.
    pub fn step(&mut self) {
        let n = (self.cfg.control_period * self.cfg.physics_hz as f32)
            .round()
            .max(1.0) as usize;
        for _ in 0..n {
            self.substep();
        }
    }

    fn substep(&mut self) {
        let dt = 1.0 / self.cfg.physics_hz as f32;
        let mut next = self.joints.slew_toward(&self.target, dt);
        if let Some(h) = self.held {
            next.grip = next.grip.max(h.gap_grip);
        }
        let f = next.forward();
        let lowest_tip = f.tool[2] - links::FINGERTIP_BEYOND * (-f.gripper_pitch.sin()).max(0.0);
        if lowest_tip >= 0.0005 && f.wrist[2] > 0.01 && f.elbow[2] > 0.01 {
            self.joints = next;
        } else {
            // Only the gripper may still move while the arm stalls on the table.
            self.joints.grip = next.grip;
        }
        let poses = link_poses(&self.joints.forward());
        self.physics.drive_arm(&poses);
        if let Some(h) = self.held {
            self.physics
                .drive_object(h.object, &physics::compose(&poses.palm, &h.rel));
        }
        self.physics.step();
        self.time += dt;
        self.update_grasp(&poses);
    }

    fn update_grasp(&mut self, poses: &LinkPoses) {
        match self.held {
            None if self.target.grip < 0.5 && self.joints.grip > self.target.grip + 1e-4 => {
                if let Some(i) = (0..self.start.len()).find(|&i| self.physics.pinched(i)) {
                    let rel = physics::compose(
                        &physics::inverse(&poses.palm),
                        &self.physics.object_pose(i),
                    );
                    self.physics.set_held(i, true);
                    self.held = Some(Held {
                        object: i,
                        rel,
                        gap_grip: self.joints.grip,
                    });
                }
            }
            Some(h) if self.target.grip > h.gap_grip + 0.08 => {
                self.physics.set_held(h.object, false);
                self.held = None;
            }
            _ => {}
        }
    }

    /// Renders the camera image at `size`² with the episode's look.
    pub fn render(&mut self, size: u32) -> render::Frame {
        // Taken out for the draw (an empty renderer allocates nothing) and
        // put back with its buffers.
        let mut renderer = std::mem::take(&mut self.renderer);
        let frame = self.draw(&mut renderer, size);
        self.renderer = renderer;
        self.frames_rendered += 1;
        frame
    }

    /// What each pixel of [`Sim::render`] at `size`² shows now
    /// ([`render::Frame::ids`]), drawn with a renderer of its own so that a
    /// caller holding the simulator shared can ask (the evaluation's camera
    /// faults); the simulator's frame count and buffers are untouched.
    pub fn render_ids(&self, size: u32) -> Vec<u16> {
        self.draw(&mut Renderer::new(), size).ids
    }

    /// The scene as it is now, drawn by `renderer` with the sensor noise of
    /// the next frame.
    fn draw(&self, renderer: &mut Renderer, size: u32) -> render::Frame {
        let poses = self.link_poses();
        let objects: Vec<Pose> = (0..self.start.len()).map(|i| self.object_pose(i)).collect();
        view::draw(
            renderer,
            size,
            &self.spec.look,
            &self.arm_meshes,
            Some(&poses),
            &self.meshes,
            &self.materials,
            &objects,
            self.frames_rendered,
        )
    }

    /// Whether object `i` rests on the table top (not fallen off).
    pub fn on_table(&self, i: usize) -> bool {
        let p = self.object_pose(i).translation;
        p[0] > TABLE_MIN[0]
            && p[0] < TABLE_MAX[0]
            && p[1] > TABLE_MIN[1]
            && p[1] < TABLE_MAX[1]
            && self.object_lift(i) > -0.01
    }

    /// The task's success rule, evaluated now (`seed-code`-independent: the
    /// paper's rules). Pick up: the target is held at least 5 cm above the
    /// table. Push: the target moved at least 10 cm to the right (+x) and is
    /// still on the table, not held. Both only within the time limit.
    pub fn outcome(&self) -> Outcome {
        let Some(i) = self.spec.target else {
            return Outcome {
                success: false,
                lift: 0.0,
                dx: 0.0,
                on_table: true,
                held: false,
                time: self.time,
            };
        };
        let lift = self.object_lift(i);
        let dx = self.object_pose(i).translation[0] - self.start[i].translation[0];
        let held = self.held() == Some(i);
        let on_table = self.on_table(i);
        let in_time = self.time <= self.cfg.time_limit + 1e-3;
        let success = in_time
            && match self.spec.task.map(|t| t.action) {
                Some(Action::PickUp) => held && lift >= LIFT_SUCCESS,
                Some(Action::Push) => !held && on_table && dx >= PUSH_SUCCESS,
                None => false,
            };
        Outcome {
            success,
            lift,
            dx,
            on_table,
            held,
            time: self.time,
        }
    }

    /// The task of the scene, if any.
    pub fn task(&self) -> Option<TaskSpec> {
        self.spec.task
    }

    /// Count of commands that had a channel refused for being out of range.
    pub fn rejected_commands(&self) -> u64 {
        self.rejected_commands
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::expert::{Expert, run_episode};
    use crate::scene::Clutter;

    fn record(seed: u64) -> (Vec<u8>, Vec<Pulses>, Outcome) {
        let task = TaskSpec::PAPER[9];
        let spec = SceneSpec::for_task(task, Clutter::PAPER, seed).unwrap();
        let mut sim = Sim::new(&spec, SimConfig::default());
        let mut expert = Expert::new(task, seed);
        let mut bytes = Vec::new();
        let mut cmds = Vec::new();
        let out = run_episode(&mut sim, &mut expert, |sim, act| {
            bytes.extend(sim.render(32).rgb);
            cmds.push(act.pulses);
        });
        (bytes, cmds, out)
    }

    #[test]
    fn same_seed_same_bytes_and_commands() {
        let a = record(5);
        let b = record(5);
        assert_eq!(a.0, b.0, "frames differ between identical runs");
        assert_eq!(a.1, b.1);
        assert_eq!(a.2, b.2);
        assert!(a.2.success);
        let c = record(6);
        assert_ne!(a.0, c.0);
    }

    #[test]
    fn an_idle_arm_succeeds_at_nothing_and_bad_pulses_are_refused() {
        for task in [TaskSpec::PAPER[0], TaskSpec::PAPER[6]] {
            let spec = SceneSpec::for_task(task, Clutter::NONE, 1).unwrap();
            let mut sim = Sim::new(&spec, SimConfig::default());
            let before = sim.target();
            // Channel 0 below its safe range, the others valid: only channel 0 is refused.
            let mut p = before.to_pulses();
            p.0[0] = 100;
            p.0[5] = 1000;
            assert_eq!(sim.command(&p), 1);
            assert_eq!(sim.target().to_pulses().0[0], before.to_pulses().0[0]);
            assert_eq!(sim.target().to_pulses().0[5], 1000);
            for _ in 0..30 {
                sim.step();
            }
            let o = sim.outcome();
            assert!(!o.success, "{task}: {o:?}");
            assert!(
                o.on_table && !o.held && o.dx.abs() < 0.01 && o.lift.abs() < 0.005,
                "{o:?}"
            );
        }
    }

    #[test]
    fn a_grasped_object_rises_with_the_gripper() {
        let task = TaskSpec::PAPER[1];
        let spec = SceneSpec::for_task(task, Clutter::NONE, 3).unwrap();
        let mut sim = Sim::new(&spec, SimConfig::default());
        let mut expert = Expert::new(task, 3);
        let out = run_episode(&mut sim, &mut expert, |_, _| {});
        assert!(
            out.success && out.held && out.lift >= LIFT_SUCCESS,
            "{out:?}"
        );
        // Opening the gripper drops it back onto the table.
        let mut p = sim.target().to_pulses();
        p.0[5] = 1000;
        let refused = sim.command(&p);
        for _ in 0..20 {
            sim.step();
        }
        assert_eq!(
            sim.held(),
            None,
            "refused {refused}, target {:?}, joints {:?}",
            sim.target(),
            sim.joints()
        );
        assert!(sim.object_lift(0) < 0.01, "lift {}", sim.object_lift(0));
    }
}
