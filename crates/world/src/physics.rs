//! The rapier3d world: a fixed table, dynamic objects, and the arm's links as
//! kinematic bodies driven from the joint state.
//!
//! rapier speaks glam; everything leaving this module is plain arrays.

use crate::arm::{ArmFrames, BASE_HEIGHT};
use crate::objects::{ObjectKind, Part};
use crate::render::Pose;
use rapier3d::prelude::*;

/// The table top: x, y extents and thickness. The top surface is z = 0.
pub const TABLE_MIN: [f32; 2] = [-0.40, -0.12];
/// See [`TABLE_MIN`].
pub const TABLE_MAX: [f32; 2] = [0.40, 0.48];
/// Thickness of the table slab.
pub const TABLE_THICKNESS: f32 = 0.04;
/// The floor an object lands on when it falls off the table.
pub const FLOOR_Z: f32 = -0.75;

/// Distance at which a finger counts as touching an object (m).
pub const TOUCH_DISTANCE: f32 = 0.003;

/// Fastest an object may move (m/s), see [`Physics::step`].
pub const MAX_OBJECT_SPEED: f32 = 0.6;
/// Fastest an object may spin (rad/s).
pub const MAX_OBJECT_SPIN: f32 = 12.0;

/// Dimensions of the arm's links as boxes (half extents, link frame: X = joint
/// axis or closing direction, Y = along the link, Z = normal).
pub mod links {
    /// Base turret radius and height.
    pub const BASE_RADIUS: f32 = 0.048;
    /// Humerus half extents.
    pub const HUMERUS_HALF: [f32; 3] = [0.016, 0.073, 0.010];
    /// Ulna half extents.
    pub const ULNA_HALF: [f32; 3] = [0.013, 0.094, 0.010];
    /// Palm (gripper body between wrist and fingers) half extents.
    pub const PALM_HALF: [f32; 3] = [0.048, 0.022, 0.012];
    /// Finger half extents.
    pub const FINGER_HALF: [f32; 3] = [0.004, 0.022, 0.007];
    /// How far the fingertips reach beyond the grasp point.
    pub const FINGERTIP_BEYOND: f32 = 0.006;
}

/// Rigid bodies of the arm.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ArmBodies {
    pub base: RigidBodyHandle,
    pub humerus: RigidBodyHandle,
    pub ulna: RigidBodyHandle,
    pub palm: RigidBodyHandle,
    pub finger_l: RigidBodyHandle,
    pub finger_r: RigidBodyHandle,
    pub finger_l_col: ColliderHandle,
    pub finger_r_col: ColliderHandle,
}

/// World poses of the arm's links, computed from [`ArmFrames`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkPoses {
    /// Base turret (centre of the cylinder).
    pub base: Pose,
    /// Humerus box centre.
    pub humerus: Pose,
    /// Ulna box centre.
    pub ulna: Pose,
    /// Palm box centre.
    pub palm: Pose,
    /// Left finger box centre.
    pub finger_l: Pose,
    /// Right finger box centre.
    pub finger_r: Pose,
}

fn v3(a: [f32; 3]) -> Vector {
    Vector::new(a[0], a[1], a[2])
}

/// Plain-array pose → rapier pose.
pub(crate) fn to_rapier(p: &Pose) -> rapier3d::math::Pose {
    let [x, y, z, w] = p.rotation;
    rapier3d::math::Pose::from_parts(
        v3(p.translation),
        Rotation::from_xyzw(x, y, z, w).normalize(),
    )
}

/// Rapier pose → plain-array pose.
pub(crate) fn from_rapier(p: &rapier3d::math::Pose) -> Pose {
    Pose {
        rotation: p.rotation.to_array(),
        translation: p.translation.to_array(),
    }
}

fn frame_pose(center: Vector, x: Vector, y: Vector, z: Vector) -> Pose {
    let m = rapier3d::glamx::Mat3::from_cols(x, y, z);
    Pose {
        rotation: Rotation::from_mat3(&m).normalize().to_array(),
        translation: center.to_array(),
    }
}

/// Link poses for an arm configuration.
pub fn link_poses(f: &ArmFrames) -> LinkPoses {
    let (sb, cb) = f.base_yaw.sin_cos();
    let out = Vector::new(sb, cb, 0.0);
    let axis = Vector::new(cb, -sb, 0.0);
    let up = Vector::Z;
    let dir = |p: f32| out * p.cos() + up * p.sin();
    let nrm = |p: f32| -out * p.sin() + up * p.cos();
    let seg =
        |a: [f32; 3], b: [f32; 3], p: f32| frame_pose((v3(a) + v3(b)) * 0.5, axis, dir(p), nrm(p));
    let g_dir = dir(f.gripper_pitch);
    let g_nrm = nrm(f.gripper_pitch);
    let (sr, cr) = f.roll.sin_cos();
    let close = axis * cr + g_nrm * sr;
    let g_z = -axis * sr + g_nrm * cr;
    let tool = v3(f.tool);
    let finger_c = tool - g_dir * (links::FINGER_HALF[1] - links::FINGERTIP_BEYOND);
    let off = f.gap / 2.0 + links::FINGER_HALF[0];
    let palm_c = finger_c - g_dir * (links::FINGER_HALF[1] + links::PALM_HALF[1]);
    LinkPoses {
        base: frame_pose(Vector::new(0.0, 0.0, BASE_HEIGHT / 2.0), axis, out, up),
        humerus: seg(f.shoulder, f.elbow, f.humerus_pitch),
        ulna: seg(f.elbow, f.wrist, f.ulna_pitch),
        palm: frame_pose(palm_c, close, g_dir, g_z),
        finger_l: frame_pose(finger_c - close * off, close, g_dir, g_z),
        finger_r: frame_pose(finger_c + close * off, close, g_dir, g_z),
    }
}

/// Builds the collider of an object from its convex parts.
fn object_collider(kind: &ObjectKind) -> ColliderBuilder {
    let y_to_z = Rotation::from_rotation_x(std::f32::consts::FRAC_PI_2);
    let shapes = kind
        .parts()
        .into_iter()
        .map(|p| match p {
            Part::Cuboid { half, pose } => (
                to_rapier(&pose),
                SharedShape::cuboid(half[0], half[1], half[2]),
            ),
            Part::Cylinder {
                radius,
                half_height,
                pose,
            } => {
                let mut rp = to_rapier(&pose);
                rp.rotation = (rp.rotation * y_to_z).normalize();
                (rp, SharedShape::cylinder(half_height, radius))
            }
        })
        .collect();
    ColliderBuilder::compound(shapes)
        .mass(kind.mass())
        .friction(kind.friction())
        .restitution(0.05)
}

/// The physics world of one scene.
pub(crate) struct Physics {
    pub world: PhysicsWorld,
    pub arm: ArmBodies,
    pub objects: Vec<(RigidBodyHandle, ColliderHandle)>,
}

impl Physics {
    /// A table, the given objects at their poses, and the arm at `frames`.
    pub fn new(objects: &[(ObjectKind, Pose)], frames: &ArmFrames, dt: f32) -> Physics {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(0.0, 0.0, -9.81);
        world.integration_parameters.dt = dt;
        // rapier's default 2 cm contact prediction lets a closing finger act
        // on an object it has not reached yet; tabletop speeds need far less.
        world.integration_parameters.normalized_prediction_distance = 0.003;
        let hx = (TABLE_MAX[0] - TABLE_MIN[0]) / 2.0;
        let hy = (TABLE_MAX[1] - TABLE_MIN[1]) / 2.0;
        world.insert(
            RigidBodyBuilder::fixed().translation(Vector::new(
                (TABLE_MAX[0] + TABLE_MIN[0]) / 2.0,
                (TABLE_MAX[1] + TABLE_MIN[1]) / 2.0,
                -TABLE_THICKNESS / 2.0,
            )),
            ColliderBuilder::cuboid(hx, hy, TABLE_THICKNESS / 2.0).friction(0.7),
        );
        world.insert(
            RigidBodyBuilder::fixed().translation(Vector::new(0.0, 0.0, FLOOR_Z - 0.05)),
            ColliderBuilder::cuboid(5.0, 5.0, 0.05),
        );
        let objects = objects
            .iter()
            .map(|(kind, pose)| {
                world.insert(
                    RigidBodyBuilder::dynamic()
                        .pose(to_rapier(pose))
                        .can_sleep(false)
                        .linear_damping(0.3)
                        .angular_damping(kind.angular_damping()),
                    object_collider(kind),
                )
            })
            .collect();
        let poses = link_poses(frames);
        let kin = |p: &Pose| RigidBodyBuilder::kinematic_position_based().pose(to_rapier(p));
        let (base, _) =
            world.insert(
                kin(&poses.base),
                ColliderBuilder::cylinder(BASE_HEIGHT / 2.0, links::BASE_RADIUS)
                    .rotation(Vector::new(std::f32::consts::FRAC_PI_2, 0.0, 0.0)),
            );
        let bx = |h: [f32; 3]| ColliderBuilder::cuboid(h[0], h[1], h[2]).friction(1.0);
        let (humerus, _) = world.insert(kin(&poses.humerus), bx(links::HUMERUS_HALF));
        let (ulna, _) = world.insert(kin(&poses.ulna), bx(links::ULNA_HALF));
        let (palm, _) = world.insert(kin(&poses.palm), bx(links::PALM_HALF));
        let (finger_l, finger_l_col) = world.insert(kin(&poses.finger_l), bx(links::FINGER_HALF));
        let (finger_r, finger_r_col) = world.insert(kin(&poses.finger_r), bx(links::FINGER_HALF));
        Physics {
            world,
            arm: ArmBodies {
                base,
                humerus,
                ulna,
                palm,
                finger_l,
                finger_r,
                finger_l_col,
                finger_r_col,
            },
            objects,
        }
    }

    /// Sets where the arm's links go during the next step.
    pub fn drive_arm(&mut self, poses: &LinkPoses) {
        let a = self.arm;
        for (h, p) in [
            (a.base, &poses.base),
            (a.humerus, &poses.humerus),
            (a.ulna, &poses.ulna),
            (a.palm, &poses.palm),
            (a.finger_l, &poses.finger_l),
            (a.finger_r, &poses.finger_r),
        ] {
            self.world.bodies[h].set_next_kinematic_position(to_rapier(p));
        }
    }

    /// Pose of object `i`.
    pub fn object_pose(&self, i: usize) -> Pose {
        from_rapier(self.world.bodies[self.objects[i].0].position())
    }

    /// Whether both fingers touch object `i`.
    pub fn pinched(&self, i: usize) -> bool {
        let obj = self.objects[i].1;
        // rapier reports contacts up to its prediction distance (2 cm);
        // touching means within a millimetre.
        let touching = |f: ColliderHandle| {
            self.world
                .narrow_phase
                .contact_pair(f, obj)
                .and_then(|p| p.find_deepest_contact())
                .is_some_and(|(_, c)| c.dist <= TOUCH_DISTANCE)
        };
        touching(self.arm.finger_l_col) && touching(self.arm.finger_r_col)
    }

    /// Makes object `i` follow the gripper (kinematic) or fall free (dynamic).
    pub fn set_held(&mut self, i: usize, held: bool) {
        let body = &mut self.world.bodies[self.objects[i].0];
        if held {
            body.set_body_type(RigidBodyType::KinematicPositionBased, true);
        } else {
            body.set_body_type(RigidBodyType::Dynamic, true);
            body.set_linvel(Vector::ZERO, true);
            body.set_angvel(Vector::ZERO, true);
        }
    }

    /// Moves a held (kinematic) object during the next step.
    pub fn drive_object(&mut self, i: usize, pose: &Pose) {
        self.world.bodies[self.objects[i].0].set_next_kinematic_position(to_rapier(pose));
    }

    /// Lowest point of object `i`'s collider.
    pub fn object_min_z(&self, i: usize) -> f32 {
        self.world.colliders[self.objects[i].1]
            .compute_aabb()
            .mins
            .z
    }

    /// Advances physics by one step.
    ///
    /// Object speeds are capped at [`MAX_OBJECT_SPEED`]: a tabletop object
    /// pushed by a servo arm never moves faster, and the cap keeps a solver
    /// blow-up (an object wedged between a kinematic link and the table) from
    /// launching it across the room.
    pub fn step(&mut self) {
        self.world.step();
        for &(h, _) in &self.objects {
            let b = &mut self.world.bodies[h];
            if !b.is_dynamic() {
                continue;
            }
            let v = b.linvel();
            if v.length() > MAX_OBJECT_SPEED {
                b.set_linvel(v * (MAX_OBJECT_SPEED / v.length()), false);
            }
            let w = b.angvel();
            if w.length() > MAX_OBJECT_SPIN {
                b.set_angvel(w * (MAX_OBJECT_SPIN / w.length()), false);
            }
        }
    }
}

/// Composes two poses: `a ∘ b` (apply `b`, then `a`).
pub fn compose(a: &Pose, b: &Pose) -> Pose {
    from_rapier(&(to_rapier(a) * to_rapier(b)))
}

/// Inverse of a pose.
pub fn inverse(a: &Pose) -> Pose {
    from_rapier(&to_rapier(a).inverse())
}

/// Transforms a point by a pose.
pub fn transform_point(a: &Pose, p: [f32; 3]) -> [f32; 3] {
    to_rapier(a).transform_point(v3(p)).to_array()
}

/// Pose from a planar position and yaw, resting with its bottom at `z_bottom`.
pub fn planar_pose(x: f32, y: f32, yaw: f32, z_center: f32) -> Pose {
    let q = Rotation::from_rotation_z(yaw);
    Pose {
        rotation: q.to_array(),
        translation: [x, y, z_center],
    }
}

/// Yaw of a pose's local X axis in the world XY plane.
pub fn yaw_of(p: &Pose) -> f32 {
    let x = to_rapier(p).rotation * Vector::X;
    x.y.atan2(x.x)
}
