//! The Lynxmotion AL5D arm: geometry, servo pulse mapping, forward and
//! inverse kinematics, joint limits.
//!
//! Link lengths and the pulse formulas for base, shoulder, elbow and gripper
//! are the authors' (`leap_al5d.cpp`, `seed-code.md` §5). The wrist and
//! wrist-rotate formulas are not in the released code; we use 11.11 µs per
//! degree (the base's rate, the classic AL5D IK convention) with the wrist
//! centred so that 1500 µs holds the gripper at a right angle below the ulna,
//! which keeps every down-pointing grasp on the table inside the servo's
//! range, and wrist rotate centred on its safe-range centre (1350 µs).
//!
//! Conventions, world frame Z up, metres, the base axis at the origin:
//! * `base` = yaw, `atan2(x, y)`: 0 points along +Y, positive turns toward +X.
//! * `shoulder` = elevation of the humerus above the horizontal (π/2 = upright).
//! * `elbow` = interior angle between humerus and ulna (π = straight).
//! * `wrist` = gripper pitch relative to the ulna; the gripper's absolute
//!   pitch is `shoulder + elbow − π + wrist` (−π/2 points straight down).
//! * `wrist_rotate` = roll of the gripper about its own axis.
//! * `grip` = opening fraction, 0 closed … 1 fully open.

use serde::{Deserialize, Serialize};
use std::f32::consts::{FRAC_PI_2, PI};

/// Height of the shoulder axis above the table (BASE_HGT).
pub const BASE_HEIGHT: f32 = 0.067_31;
/// Shoulder to elbow (HUMERUS).
pub const HUMERUS: f32 = 0.146_05;
/// Elbow to wrist (ULNA).
pub const ULNA: f32 = 0.187_325;
/// Wrist axis to the grasp point between the fingertips (GRIPPER).
pub const GRIPPER: f32 = 0.100;
/// Finger gap when the gripper is fully open. The real AL5D opens about
/// 32 mm; the simulated gripper opens 80 mm because its rigid stand-ins for
/// towel and bubble wrap cannot be pinched the way cloth can.
pub const MAX_GAP: f32 = 0.080;

/// Number of servo channels: base, shoulder, elbow, wrist, wrist rotate, gripper.
pub const CHANNELS: usize = 6;

/// Safe pulse ranges (min, centre, max) in µs per channel (`seed-code.md` §5).
/// A target outside its range leaves that servo where it is.
pub const SAFE_RANGE: [(u16, u16, u16); CHANNELS] = [
    (600, 1500, 2400),
    (600, 1500, 2200),
    (600, 1250, 2200),
    (600, 1500, 2400),
    (600, 1350, 2400),
    (600, 1600, 2400),
];

/// Maximum joint speeds in rad/s (and opening fraction per second for the
/// gripper). The AL5D's servos are faster unloaded; these match the smooth
/// motions of the teleoperated demonstrations.
pub const MAX_SPEED: [f32; CHANNELS] = [1.8, 1.4, 1.6, 2.2, 2.6, 1.2];

/// Joint state in radians (and the gripper opening fraction).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Joints {
    /// Base yaw.
    pub base: f32,
    /// Humerus elevation.
    pub shoulder: f32,
    /// Interior elbow angle.
    pub elbow: f32,
    /// Gripper pitch relative to the ulna.
    pub wrist: f32,
    /// Gripper roll.
    pub wrist_rotate: f32,
    /// Opening fraction, 0 closed, 1 open.
    pub grip: f32,
}

/// Servo pulse widths in µs, by channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Pulses(pub [u16; CHANNELS]);

/// A Cartesian target for the grasp point between the fingertips.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ToolPose {
    /// Grasp point in the world frame.
    pub position: [f32; 3],
    /// Absolute gripper pitch (−π/2 = pointing down).
    pub pitch: f32,
    /// Roll of the gripper about its axis, relative to the base yaw.
    pub roll: f32,
}

/// Why an inverse-kinematics request has no solution.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum IkError {
    /// The wrist point is farther than humerus + ulna, or too close.
    #[error("target out of reach (wrist distance {0:.3} m)")]
    OutOfReach(f32),
    /// A joint would leave its safe servo range.
    #[error("joint {0} would leave its safe range")]
    JointLimit(usize),
    /// Non-finite input.
    #[error("non-finite target")]
    NotFinite,
}

fn deg(r: f32) -> f32 {
    r.to_degrees()
}

impl Joints {
    /// The pose of the authors' init command (`#0P1500#1P1600#2P1400#3P1500#4P1450#5P1400`).
    pub fn home() -> Joints {
        Pulses([1500, 1600, 1400, 1500, 1450, 1400]).to_joints()
    }

    /// As an array in channel order.
    pub fn to_array(self) -> [f32; CHANNELS] {
        [
            self.base,
            self.shoulder,
            self.elbow,
            self.wrist,
            self.wrist_rotate,
            self.grip,
        ]
    }

    /// From an array in channel order.
    pub fn from_array(a: [f32; CHANNELS]) -> Joints {
        Joints {
            base: a[0],
            shoulder: a[1],
            elbow: a[2],
            wrist: a[3],
            wrist_rotate: a[4],
            grip: a[5],
        }
    }

    /// Servo pulses, rounded to whole µs and clamped to the u16 range (not to
    /// the safe ranges: callers check those with [`Pulses::is_safe`]).
    pub fn to_pulses(self) -> Pulses {
        let p = [
            1500.0 - deg(self.base) * 11.11,
            1500.0 + (deg(self.shoulder) - 90.0) * 6.6,
            1250.0 - (deg(self.elbow) - 90.0) * 6.6,
            1500.0 + (deg(self.wrist) + 90.0) * 11.11,
            1350.0 + deg(self.wrist_rotate) * 11.11,
            2400.0 - self.grip * 1400.0,
        ];
        Pulses(p.map(|v| v.round().clamp(0.0, u16::MAX as f32) as u16))
    }

    /// Absolute pitch of the gripper axis.
    pub fn gripper_pitch(&self) -> f32 {
        self.shoulder + self.elbow - PI + self.wrist
    }

    /// Finger gap in metres.
    pub fn gap(&self) -> f32 {
        self.grip.clamp(0.0, 1.0) * MAX_GAP
    }

    /// Forward kinematics: the frames of the arm in the world.
    pub fn forward(&self) -> ArmFrames {
        let (sb, cb) = self.base.sin_cos();
        // Unit vector of the arm's vertical plane, pointing outward.
        let out = [sb, cb, 0.0];
        let plane = |r: f32, z: f32| [out[0] * r, out[1] * r, z];
        let shoulder = [0.0, 0.0, BASE_HEIGHT];
        let (s_sin, s_cos) = self.shoulder.sin_cos();
        let er = HUMERUS * s_cos;
        let ez = BASE_HEIGHT + HUMERUS * s_sin;
        let ulna_angle = self.shoulder + self.elbow - PI;
        let (u_sin, u_cos) = ulna_angle.sin_cos();
        let wr = er + ULNA * u_cos;
        let wz = ez + ULNA * u_sin;
        let g = self.gripper_pitch();
        let (g_sin, g_cos) = g.sin_cos();
        let tr = wr + GRIPPER * g_cos;
        let tz = wz + GRIPPER * g_sin;
        ArmFrames {
            base_yaw: self.base,
            shoulder,
            elbow: plane(er, ez),
            wrist: plane(wr, wz),
            tool: plane(tr, tz),
            humerus_pitch: self.shoulder,
            ulna_pitch: ulna_angle,
            gripper_pitch: g,
            roll: self.wrist_rotate,
            gap: self.gap(),
        }
    }

    /// Inverse kinematics for a tool pose, elbow up. The gripper opening is
    /// taken from `grip`.
    pub fn inverse(tool: &ToolPose, grip: f32) -> Result<Joints, IkError> {
        let [x, y, z] = tool.position;
        if !(x.is_finite() && y.is_finite() && z.is_finite() && tool.pitch.is_finite()) {
            return Err(IkError::NotFinite);
        }
        let base = x.atan2(y);
        let r = x.hypot(y);
        let (g_sin, g_cos) = tool.pitch.sin_cos();
        let wr = r - GRIPPER * g_cos;
        let wz = z - GRIPPER * g_sin - BASE_HEIGHT;
        let d = wr.hypot(wz);
        if d > HUMERUS + ULNA - 1e-4 || d < (ULNA - HUMERUS).abs() + 1e-4 {
            return Err(IkError::OutOfReach(d));
        }
        let a1 = wz.atan2(wr);
        let a2 = ((HUMERUS * HUMERUS + d * d - ULNA * ULNA) / (2.0 * HUMERUS * d))
            .clamp(-1.0, 1.0)
            .acos();
        let shoulder = a1 + a2;
        let elbow = ((HUMERUS * HUMERUS + ULNA * ULNA - d * d) / (2.0 * HUMERUS * ULNA))
            .clamp(-1.0, 1.0)
            .acos();
        let wrist = tool.pitch - (shoulder + elbow - PI);
        let j = Joints {
            base,
            shoulder,
            elbow,
            wrist,
            wrist_rotate: tool.roll,
            grip,
        };
        if let Some(ch) = j.to_pulses().first_unsafe() {
            return Err(IkError::JointLimit(ch));
        }
        Ok(j)
    }

    /// Moves every joint toward `target` by at most its speed limit over `dt`.
    pub fn slew_toward(&self, target: &Joints, dt: f32) -> Joints {
        let cur = self.to_array();
        let tgt = target.to_array();
        let mut next = cur;
        for i in 0..CHANNELS {
            let max = MAX_SPEED[i] * dt;
            next[i] = cur[i] + (tgt[i] - cur[i]).clamp(-max, max);
        }
        Joints::from_array(next)
    }
}

impl Pulses {
    /// The channel of the first pulse outside its safe range, if any.
    pub fn first_unsafe(&self) -> Option<usize> {
        self.0
            .iter()
            .zip(SAFE_RANGE)
            .position(|(&p, (lo, _, hi))| p < lo || p > hi)
    }

    /// Whether every pulse is inside its safe range.
    pub fn is_safe(&self) -> bool {
        self.first_unsafe().is_none()
    }

    /// Joint angles for these pulses (exact inverse of [`Joints::to_pulses`] up to rounding).
    pub fn to_joints(&self) -> Joints {
        let p = self.0.map(f32::from);
        Joints {
            base: ((1500.0 - p[0]) / 11.11).to_radians(),
            shoulder: (90.0 + (p[1] - 1500.0) / 6.6).to_radians(),
            elbow: (90.0 - (p[2] - 1250.0) / 6.6).to_radians(),
            wrist: ((p[3] - 1500.0) / 11.11 - 90.0).to_radians(),
            wrist_rotate: ((p[4] - 1350.0) / 11.11).to_radians(),
            grip: (2400.0 - p[5]) / 1400.0,
        }
    }

    /// The dataset encoding of the authors: `[gripper open flag, joint1..joint6]`
    /// with joints as pulse / 2000 and joint6 = 0. `open` is the commanded
    /// gripper state.
    pub fn to_dataset_row(&self, open: f32) -> [f32; 7] {
        let j = self.0.map(|p| f32::from(p) / 2000.0);
        [open, j[0], j[1], j[2], j[3], j[4], 0.0]
    }

    /// Gripper pulse the expert commands when open (grip 1.0).
    pub const GRIPPER_OPEN: u16 = 1000;
    /// Gripper pulse the expert commands when closed (grip 0.0).
    pub const GRIPPER_CLOSED: u16 = 2400;

    /// The inverse of [`Pulses::to_dataset_row`]: servo pulses from the
    /// authors' row `[open flag, joint1..joint6]` as a policy predicts it.
    ///
    /// Joints 1–5 become `round(value · 2000)` µs (clamped to the `u16`
    /// range; the simulator refuses channels outside their safe range).
    /// The open flag is thresholded at 0.5, as the expert's gripper is
    /// binary: at least 0.5 gives [`Pulses::GRIPPER_OPEN`] (1000 µs, grip 1),
    /// less gives [`Pulses::GRIPPER_CLOSED`] (2400 µs, grip 0). joint6 is
    /// ignored (always 0 in the data). Returns `None` when any of the seven
    /// values is not finite.
    pub fn from_dataset_row(row: &[f32; 7]) -> Option<Pulses> {
        if !row.iter().all(|v| v.is_finite()) {
            return None;
        }
        let j = |v: f32| (v * 2000.0).round().clamp(0.0, f32::from(u16::MAX)) as u16;
        let gripper = if row[0] >= 0.5 {
            Pulses::GRIPPER_OPEN
        } else {
            Pulses::GRIPPER_CLOSED
        };
        Some(Pulses([
            j(row[1]),
            j(row[2]),
            j(row[3]),
            j(row[4]),
            j(row[5]),
            gripper,
        ]))
    }
}

/// World-frame positions and orientations of the arm's links.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmFrames {
    /// Base yaw.
    pub base_yaw: f32,
    /// Shoulder axis centre.
    pub shoulder: [f32; 3],
    /// Elbow axis centre.
    pub elbow: [f32; 3],
    /// Wrist axis centre.
    pub wrist: [f32; 3],
    /// Grasp point between the fingertips.
    pub tool: [f32; 3],
    /// Pitch of the humerus.
    pub humerus_pitch: f32,
    /// Pitch of the ulna.
    pub ulna_pitch: f32,
    /// Pitch of the gripper.
    pub gripper_pitch: f32,
    /// Roll of the gripper.
    pub roll: f32,
    /// Finger gap.
    pub gap: f32,
}

/// Pitch that points the gripper straight down.
pub const DOWN: f32 = -FRAC_PI_2;

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: [f32; 3], b: [f32; 3]) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-4)
    }

    #[test]
    fn ik_then_fk_reaches_the_target() {
        for &(x, y, z) in &[
            (0.0, 0.2, 0.02),
            (-0.12, 0.16, 0.05),
            (0.14, 0.28, 0.01),
            (0.05, 0.22, 0.15),
        ] {
            let tool = ToolPose {
                position: [x, y, z],
                pitch: DOWN,
                roll: 0.3,
            };
            let j = Joints::inverse(&tool, 0.5).unwrap();
            let f = j.forward();
            assert!(close(f.tool, [x, y, z]), "{:?} vs {:?}", f.tool, (x, y, z));
            assert!((f.gripper_pitch - DOWN).abs() < 1e-5);
            assert!(j.to_pulses().is_safe());
        }
    }

    #[test]
    fn unreachable_targets_are_refused() {
        let far = ToolPose {
            position: [0.0, 0.6, 0.0],
            pitch: DOWN,
            roll: 0.0,
        };
        assert!(matches!(
            Joints::inverse(&far, 0.0),
            Err(IkError::OutOfReach(_))
        ));
        let nan = ToolPose {
            position: [f32::NAN, 0.2, 0.0],
            pitch: DOWN,
            roll: 0.0,
        };
        assert_eq!(Joints::inverse(&nan, 0.0), Err(IkError::NotFinite));
    }

    #[test]
    fn pulses_round_trip_and_match_the_authors_formulas() {
        let p = Pulses([1500, 1600, 1400, 1500, 1450, 1400]);
        assert_eq!(p.to_joints().to_pulses(), p);
        let j = Joints {
            base: 10f32.to_radians(),
            shoulder: 100f32.to_radians(),
            elbow: 80f32.to_radians(),
            wrist: -FRAC_PI_2,
            wrist_rotate: 0.0,
            grip: 1.0,
        };
        // base 1500 - 10*11.11, shoulder 1500 + 10*6.6, elbow 1250 + 10*6.6, gripper 2400-1400
        assert_eq!(j.to_pulses().0, [1389, 1566, 1316, 1500, 1350, 1000]);
        assert_eq!(
            Pulses([1534, 1500, 1250, 1500, 1350, 2400]).to_dataset_row(1.0),
            [1.0, 0.767, 0.75, 0.625, 0.75, 0.675, 0.0]
        );
        assert_eq!(
            Pulses([599, 1500, 1250, 1500, 1350, 2400]).first_unsafe(),
            Some(0)
        );
    }

    #[test]
    fn dataset_rows_round_trip_to_pulses() {
        // Every pulse a servo can take, with the expert's two gripper states.
        for p in 0..=3000u16 {
            for (open, grip) in [(1.0, 1.0f32), (0.0, 0.0)] {
                let g = Joints {
                    grip,
                    ..Joints::home()
                }
                .to_pulses()
                .0[5];
                assert_eq!(
                    g,
                    if open > 0.5 {
                        Pulses::GRIPPER_OPEN
                    } else {
                        Pulses::GRIPPER_CLOSED
                    }
                );
                let pulses = Pulses([p, 1500, 3000 - p, p / 2 + 600, 2400 - p / 3, g]);
                let row = pulses.to_dataset_row(open);
                assert_eq!(Pulses::from_dataset_row(&row), Some(pulses), "{row:?}");
            }
        }
        // The open flag is thresholded; out-of-range joints pass through for the sim to refuse.
        let p = Pulses::from_dataset_row(&[0.49, 0.75, 0.75, 0.625, 0.75, 0.675, 0.0]).unwrap();
        assert_eq!(p.0, [1500, 1500, 1250, 1500, 1350, Pulses::GRIPPER_CLOSED]);
        let p = Pulses::from_dataset_row(&[0.5, -1.0, 40.0, 0.0, 1.2, 0.3, 9.0]).unwrap();
        assert_eq!(p.0, [0, u16::MAX, 0, 2400, 600, Pulses::GRIPPER_OPEN]);
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            for i in 0..7 {
                let mut row = [1.0, 0.75, 0.75, 0.625, 0.75, 0.675, 0.0];
                row[i] = bad;
                assert_eq!(Pulses::from_dataset_row(&row), None);
            }
        }
    }

    #[test]
    fn slew_respects_speed_limits() {
        let a = Joints::home();
        let mut b = a;
        b.base += 1.0;
        b.grip = 0.0;
        let n = a.slew_toward(&b, 0.1);
        assert!((n.base - a.base - MAX_SPEED[0] * 0.1).abs() < 1e-6);
        assert!(n.grip < a.grip && n.grip >= a.grip - MAX_SPEED[5] * 0.1 - 1e-6);
        assert_eq!(n.shoulder, a.shoulder);
    }
}
