//! Scenes: which objects stand where, the task, the arm's start and the
//! episode's appearance, all drawn from one seed.

use crate::arm::{DOWN, Joints, ToolPose};
use crate::expert;
use crate::objects::ObjectKind;
use crate::rng::Rng;
use crate::view::Look;
use asor_proto::TaskSpec;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// How many distractors stand beside the target, and how close.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Clutter {
    /// Fewest distractors.
    pub min: u8,
    /// Most distractors.
    pub max: u8,
    /// Distractors may stand close to the target: only the expert's swept
    /// grasp or push path plus [`NEAR_CLEARANCE`] is kept free (written
    /// `near:N-M`). Otherwise they keep well away, as a demonstrator would
    /// set a scene up.
    #[serde(default)]
    pub near: bool,
}

/// Clearance between a near distractor and the expert's swept path (m).
pub const NEAR_CLEARANCE: f32 = 0.02;

impl Clutter {
    /// Only the target.
    pub const NONE: Clutter = Clutter {
        min: 0,
        max: 0,
        near: false,
    };
    /// The paper's cluttered condition: 2–3 other objects.
    pub const PAPER: Clutter = Clutter {
        min: 2,
        max: 3,
        near: false,
    };

    /// Exactly `n` distractors, kept well away.
    pub const fn exactly(n: u8) -> Clutter {
        Clutter {
            min: n,
            max: n,
            near: false,
        }
    }
}

impl fmt::Display for Clutter {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.near && self.max > 0 {
            write!(f, "near:")?;
        }
        match (self.min, self.max) {
            (0, 0) => write!(f, "none"),
            (a, b) if a == b => write!(f, "{a}"),
            (a, b) => write!(f, "{a}-{b}"),
        }
    }
}

/// A clutter level that did not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("bad clutter {0:?}: expected none, N, N-M or near:N-M with 0 <= N <= M <= 7")]
pub struct ParseClutterError(String);

impl FromStr for Clutter {
    type Err = ParseClutterError;
    fn from_str(s: &str) -> Result<Clutter, ParseClutterError> {
        let err = || ParseClutterError(s.to_owned());
        let (near, rest) = match s.trim().strip_prefix("near:") {
            Some(r) => (true, r),
            None => (false, s),
        };
        let (min, max) = match rest.trim() {
            "none" | "0" => (0, 0),
            t => match t.split_once('-') {
                Some((a, b)) => (
                    a.trim().parse().map_err(|_| err())?,
                    b.trim().parse().map_err(|_| err())?,
                ),
                None => {
                    let n = t.parse().map_err(|_| err())?;
                    (n, n)
                }
            },
        };
        if min > max || max > 7 || (near && max == 0) {
            return Err(err());
        }
        Ok(Clutter { min, max, near })
    }
}

/// One object on the table.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Placement {
    /// Which object.
    pub kind: ObjectKind,
    /// Centre x in metres.
    pub x: f32,
    /// Centre y in metres.
    pub y: f32,
    /// Yaw about Z in radians.
    pub yaw: f32,
}

/// Everything needed to rebuild a scene exactly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneSpec {
    /// The seed it was drawn from.
    pub seed: u64,
    /// The task, if the scene has one.
    pub task: Option<TaskSpec>,
    /// Objects on the table.
    pub objects: Vec<Placement>,
    /// Index of the target in `objects`.
    pub target: Option<usize>,
    /// Start pose of the arm.
    pub arm: Joints,
    /// Appearance of the episode.
    pub look: Look,
}

/// Why no scene could be drawn.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SceneError {
    /// The task's object is not in the set.
    #[error("no object in the set is a {0}")]
    UnknownObject(String),
    /// Placement kept failing.
    #[error("could not place {0} objects without overlap after many tries")]
    Crowded(usize),
}

/// Region where object centres may stand (metres).
pub const REGION_X: [f32; 2] = [-0.22, 0.22];
/// See [`REGION_X`].
pub const REGION_Y: [f32; 2] = [0.10, 0.38];

fn overlaps(a: &Placement, b: &Placement, margin: f32) -> bool {
    let d = (a.x - b.x).hypot(a.y - b.y);
    d < a.kind.footprint_radius() + b.kind.footprint_radius() + margin
}

/// Keep-out test for near clutter: would a distractor at `p` stand within
/// [`NEAR_CLEARANCE`] of what the expert sweeps? For a pick-up that is the
/// open gripper coming straight down over the grasp point (its fingers span
/// [`expert::FINGER_REACH`] either side) and the target itself; for a push,
/// the band the pushed target sweeps to its goal and the fingers' approach
/// from its left.
pub fn near_path_of(target: &Placement, task: &TaskSpec, p: &Placement) -> bool {
    let r = p.kind.footprint_radius();
    let rt = target.kind.footprint_radius();
    let c = NEAR_CLEARANCE;
    match task.action {
        asor_proto::Action::PickUp => {
            let (g, yaw) = expert::grasp_line(target);
            let (dx, dy) = (
                yaw.cos() * expert::FINGER_REACH,
                yaw.sin() * expert::FINGER_REACH,
            );
            let fingers =
                segment_distance([p.x, p.y], [g[0] - dx, g[1] - dy], [g[0] + dx, g[1] + dy]);
            fingers < r + expert::FINGER_HALF_WIDTH + c
                || (p.x - target.x).hypot(p.y - target.y) < r + rt + c
        }
        asor_proto::Action::Push => {
            let x0 = target.x - rt - expert::PUSH_APPROACH - c;
            let x1 = target.x + rt + expert::PUSH_TRAVEL + c;
            let half_w = rt + c;
            p.x + r > x0 && p.x - r < x1 && (p.y - target.y).abs() < half_w + r
        }
    }
}

/// Distance from point `p` to the segment `a`–`b` in the table plane.
fn segment_distance(p: [f32; 2], a: [f32; 2], b: [f32; 2]) -> f32 {
    let (ux, uy) = (b[0] - a[0], b[1] - a[1]);
    let len2 = ux * ux + uy * uy;
    let t = if len2 > 0.0 {
        (((p[0] - a[0]) * ux + (p[1] - a[1]) * uy) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p[0] - a[0] - t * ux).hypot(p[1] - a[1] - t * uy)
}

/// Keep-out test: would a distractor at `p` get in the expert's way?
fn in_workspace_of(target: &Placement, task: &TaskSpec, p: &Placement) -> bool {
    let r = p.kind.footprint_radius();
    let rt = target.kind.footprint_radius();
    match task.action {
        asor_proto::Action::PickUp => {
            let g = expert::grasp_point(target);
            (p.x - g[0]).hypot(p.y - g[1]) < r + 0.07
                || (p.x - target.x).hypot(p.y - target.y) < r + rt + 0.04
        }
        asor_proto::Action::Push => {
            let x0 = target.x - rt - 0.09;
            let x1 = target.x + rt + 0.24;
            let half_w = rt + 0.05;
            p.x + r > x0 && p.x - r < x1 && (p.y - target.y).abs() < half_w + r
        }
    }
}

fn random_arm(rng: &mut Rng) -> Joints {
    loop {
        let tool = ToolPose {
            position: [
                rng.range(-0.18, 0.18),
                rng.range(0.10, 0.30),
                rng.range(0.08, 0.22),
            ],
            pitch: DOWN + rng.range(-0.5, 0.4),
            roll: rng.range(-0.8, 0.8),
        };
        if let Ok(j) = Joints::inverse(&tool, rng.range(0.0, 1.0)) {
            return j;
        }
    }
}

fn start_arm(rng: &mut Rng) -> Joints {
    // The demonstrations start from a raised pose near the base, as the
    // teleoperation script's start position.
    let tool = ToolPose {
        position: [
            rng.range(-0.03, 0.03),
            rng.range(0.12, 0.16),
            rng.range(0.16, 0.20),
        ],
        pitch: DOWN + rng.range(-0.1, 0.1),
        roll: 0.0,
    };
    Joints::inverse(&tool, 1.0).unwrap_or_else(|_| Joints::home())
}

fn random_placement(rng: &mut Rng, kind: ObjectKind) -> Placement {
    Placement {
        kind,
        x: rng.range(REGION_X[0], REGION_X[1]),
        y: rng.range(REGION_Y[0], REGION_Y[1]),
        yaw: rng.range(-std::f32::consts::PI, std::f32::consts::PI),
    }
}

impl SceneSpec {
    /// A demonstration scene for `task`: the target where the expert can do
    /// the task, plus `clutter` distinct other objects that stay out of the
    /// expert's way (as a demonstrator would set the scene up), without overlap.
    pub fn for_task(task: TaskSpec, clutter: Clutter, seed: u64) -> Result<SceneSpec, SceneError> {
        let kind = ObjectKind::find(task.shape, task.colour).ok_or_else(|| {
            SceneError::UnknownObject(format!("{} {}", task.colour.name(), task.shape.name()))
        })?;
        let mut rng = Rng::derive(seed, 1);
        let n = clutter.min as usize + rng.below((clutter.max - clutter.min) as usize + 1);
        let mut others: Vec<ObjectKind> =
            ObjectKind::ALL.into_iter().filter(|k| *k != kind).collect();
        rng.shuffle(&mut others);
        let mut found = None;
        'attempt: for _ in 0..200 {
            let target = (0..10_000)
                .map(|_| {
                    let mut p = random_placement(&mut rng, kind);
                    if task.action == asor_proto::Action::Push {
                        p.x = rng.range(-0.13, -0.02);
                        p.y = rng.range(0.15, 0.27);
                    }
                    p
                })
                .find(|p| expert::feasible(&task, p))
                .ok_or(SceneError::Crowded(1))?;
            let mut objects = vec![target];
            for &k in others.iter().take(n) {
                let placed = (0..500).map(|_| random_placement(&mut rng, k)).find(|p| {
                    !objects.iter().any(|o| overlaps(o, p, 0.015))
                        && if clutter.near {
                            !near_path_of(&target, &task, p)
                        } else {
                            !in_workspace_of(&target, &task, p)
                        }
                });
                match placed {
                    Some(p) => objects.push(p),
                    None => continue 'attempt,
                }
            }
            found = Some(objects);
            break;
        }
        let objects = found.ok_or(SceneError::Crowded(n + 1))?;
        let arm = start_arm(&mut rng);
        Ok(SceneSpec {
            seed,
            task: Some(task),
            objects,
            target: Some(0),
            arm,
            look: Look::random(&mut Rng::derive(seed, 2)),
        })
    }

    /// O_E: the arm alone in a random pose.
    pub fn empty(seed: u64) -> SceneSpec {
        let mut rng = Rng::derive(seed, 3);
        SceneSpec {
            seed,
            task: None,
            objects: Vec::new(),
            target: None,
            arm: random_arm(&mut rng),
            look: Look::random(&mut Rng::derive(seed, 2)),
        }
    }

    /// The same scene (arm, look, task) with every object but the target
    /// removed: a cluttered scene's clean twin. A scene without a target
    /// loses all its objects.
    pub fn target_alone(&self) -> SceneSpec {
        let mut s = self.clone();
        match self.target.and_then(|i| self.objects.get(i)) {
            Some(t) => {
                s.objects = vec![*t];
                s.target = Some(0);
            }
            None => {
                s.objects.clear();
                s.target = None;
            }
        }
        s
    }

    /// O_RC: `count` random objects at random places, the target of `task`
    /// among them, the arm in a random pose.
    pub fn real_clutter(task: TaskSpec, count: usize, seed: u64) -> Result<SceneSpec, SceneError> {
        let kind = ObjectKind::find(task.shape, task.colour).ok_or_else(|| {
            SceneError::UnknownObject(format!("{} {}", task.colour.name(), task.shape.name()))
        })?;
        let mut rng = Rng::derive(seed, 4);
        let mut kinds: Vec<ObjectKind> =
            ObjectKind::ALL.into_iter().filter(|k| *k != kind).collect();
        rng.shuffle(&mut kinds);
        kinds.truncate(count.saturating_sub(1));
        kinds.insert(rng.below(kinds.len() + 1), kind);
        let mut objects: Vec<Placement> = Vec::new();
        for &k in &kinds {
            let placed = (0..2_000)
                .map(|_| random_placement(&mut rng, k))
                .find(|p| !objects.iter().any(|o| overlaps(o, p, 0.01)));
            objects.push(placed.ok_or(SceneError::Crowded(kinds.len()))?);
        }
        let target = objects.iter().position(|p| p.kind == kind);
        Ok(SceneSpec {
            seed,
            task: Some(task),
            objects,
            target,
            arm: random_arm(&mut rng),
            look: Look::random(&mut Rng::derive(seed, 2)),
        })
    }

    /// One object alone at the centre of grid cell `cell` (1..=16, row-major
    /// over the visible workspace, like the authors' `objects_grid`), the arm
    /// parked out of the way, under the fixed studio look.
    pub fn cutout(kind: ObjectKind, cell: u8) -> SceneSpec {
        let c = cell.clamp(1, 16) - 1;
        let (col, row) = (f32::from(c % 4), f32::from(c / 4));
        let x = REGION_X[0] + (col + 0.5) / 4.0 * (REGION_X[1] - REGION_X[0]);
        // Row 0 is the top of the image, the far side of the table.
        let y = REGION_Y[1] - (row + 0.5) / 4.0 * (REGION_Y[1] - REGION_Y[0]);
        SceneSpec {
            seed: 0,
            task: None,
            objects: vec![Placement {
                kind,
                x,
                y,
                yaw: 0.0,
            }],
            target: Some(0),
            arm: Joints::home(),
            look: Look::studio(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clutter_parses() {
        assert_eq!("none".parse::<Clutter>().unwrap(), Clutter::NONE);
        assert_eq!("2-3".parse::<Clutter>().unwrap(), Clutter::PAPER);
        assert_eq!("2".parse::<Clutter>().unwrap(), Clutter::exactly(2));
        assert!("3-2".parse::<Clutter>().is_err());
        assert!("lots".parse::<Clutter>().is_err());
        assert!("near:none".parse::<Clutter>().is_err());
        assert_eq!(Clutter::PAPER.to_string(), "2-3");
        let near: Clutter = "near:2-3".parse().unwrap();
        assert_eq!(
            near,
            Clutter {
                near: true,
                ..Clutter::PAPER
            }
        );
        assert_eq!(near.to_string(), "near:2-3");
        assert_eq!(near.to_string().parse::<Clutter>().unwrap(), near);
    }

    #[test]
    fn near_clutter_keeps_the_path_clear_and_stands_closer_than_wide_clutter() {
        let near: Clutter = "near:2-3".parse().unwrap();
        let mut closer = 0;
        let mut total = 0;
        for task in TaskSpec::PAPER {
            for seed in 0..30 {
                let a = SceneSpec::for_task(task, near, seed).unwrap();
                assert!((3..=4).contains(&a.objects.len()), "{task} seed {seed}");
                let target = a.objects[0];
                for (i, o) in a.objects.iter().enumerate().skip(1) {
                    assert!(
                        !near_path_of(&target, &task, o),
                        "{task} seed {seed}: {o:?}"
                    );
                    for other in &a.objects[..i] {
                        assert!(!overlaps(other, o, 0.015), "{task} seed {seed}");
                    }
                    closer += usize::from(in_workspace_of(&target, &task, o));
                    total += 1;
                }
            }
        }
        // Near clutter really is near: many distractors stand where the
        // demonstrator's set-up rule would not have put them.
        assert!(
            closer * 5 > total,
            "{closer} of {total} inside the wide keep-out"
        );
    }

    #[test]
    fn scenes_are_seeded_and_never_overlap() {
        for task in TaskSpec::PAPER {
            for seed in 0..20 {
                let a = SceneSpec::for_task(task, Clutter::PAPER, seed).unwrap();
                assert_eq!(a, SceneSpec::for_task(task, Clutter::PAPER, seed).unwrap());
                assert!((3..=4).contains(&a.objects.len()));
                assert_eq!(a.objects[0].kind.shape, task.shape);
                for i in 0..a.objects.len() {
                    for j in i + 1..a.objects.len() {
                        assert!(
                            !overlaps(&a.objects[i], &a.objects[j], 0.0),
                            "{task} seed {seed}"
                        );
                        assert_ne!(a.objects[i].kind, a.objects[j].kind);
                    }
                }
            }
        }
        let clean = SceneSpec::for_task(TaskSpec::PAPER[0], Clutter::NONE, 1).unwrap();
        assert_eq!(clean.objects.len(), 1);
    }

    #[test]
    fn the_clean_twin_keeps_the_target_arm_and_look() {
        let s = SceneSpec::real_clutter(TaskSpec::PAPER[2], 5, 4).unwrap();
        let t = s.target_alone();
        assert_eq!(t.objects, vec![s.objects[s.target.unwrap()]]);
        assert_eq!(t.target, Some(0));
        assert_eq!(
            (t.arm, t.look.clone(), t.task),
            (s.arm, s.look.clone(), s.task)
        );
        let mut none = s.clone();
        none.target = None;
        assert!(none.target_alone().objects.is_empty());
    }

    #[test]
    fn real_clutter_holds_the_target() {
        let t = TaskSpec::PAPER[3];
        let s = SceneSpec::real_clutter(t, 4, 9).unwrap();
        assert_eq!(s.objects.len(), 4);
        let i = s.target.unwrap();
        assert_eq!(
            (s.objects[i].kind.shape, s.objects[i].kind.colour),
            (t.shape, t.colour)
        );
    }
}
