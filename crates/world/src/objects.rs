//! The paper's eight objects at realistic sizes: their geometry (one
//! description feeds both the renderer's mesh and the physics collider),
//! mass, friction, appearance and where a hand grasps them.

use crate::render::{Material, Mesh, Pattern, Pose};
use asor_proto::{Colour, Shape};
use serde::{Deserialize, Serialize};
use std::f32::consts::TAU;

/// One of the eight objects of the authors' set (`Gdataset.object_map`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct ObjectKind {
    /// Shape.
    pub shape: Shape,
    /// Colour.
    pub colour: Colour,
}

/// A convex collider part in the object's local frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Part {
    /// Cuboid with half extents, at a local pose.
    Cuboid {
        /// Half extents.
        half: [f32; 3],
        /// Local pose.
        pose: Pose,
    },
    /// Cylinder along local Z.
    Cylinder {
        /// Radius.
        radius: f32,
        /// Half height.
        half_height: f32,
        /// Local pose.
        pose: Pose,
    },
}

/// Where and how the expert grasps an object, in its local frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraspSpec {
    /// Point between the fingertips at the moment of closing.
    pub point: [f32; 3],
    /// Yaw (about local Z) of the line along which the fingers close.
    pub closing_yaw: f32,
}

impl ObjectKind {
    /// The authors' eight objects, in their id order.
    pub const ALL: [ObjectKind; 8] = [
        ObjectKind::new(Shape::Plate, Colour::White),
        ObjectKind::new(Shape::Box, Colour::Blue),
        ObjectKind::new(Shape::QrBox, Colour::BlackWhite),
        ObjectKind::new(Shape::Towel, Colour::White),
        ObjectKind::new(Shape::BubbleWrap, Colour::Red),
        ObjectKind::new(Shape::Ring, Colour::Blue),
        ObjectKind::new(Shape::Bowl, Colour::Red),
        ObjectKind::new(Shape::Dumbbell, Colour::Black),
    ];

    /// An object kind.
    pub const fn new(shape: Shape, colour: Colour) -> ObjectKind {
        ObjectKind { shape, colour }
    }

    /// The object of the set with this shape and colour, if there is one.
    pub fn find(shape: Shape, colour: Colour) -> Option<ObjectKind> {
        Self::ALL
            .into_iter()
            .find(|k| k.shape == shape && k.colour == colour)
    }

    /// The authors' object id (1..=8).
    pub fn id(&self) -> u8 {
        Self::ALL
            .iter()
            .position(|k| k == self)
            .map_or(0, |i| i as u8 + 1)
    }

    /// `shape-colour`, e.g. `bowl-red`.
    pub fn slug(&self) -> String {
        format!("{}-{}", self.shape.name(), self.colour.name())
    }

    /// Half extents of the axis-aligned bounding box in the local frame.
    pub fn half_extents(&self) -> [f32; 3] {
        match self.shape {
            Shape::Plate => [PLATE_R, PLATE_R, PLATE_H / 2.0],
            Shape::Box => [0.0275, 0.0275, 0.025],
            Shape::QrBox => [0.03, 0.03, 0.03],
            Shape::BubbleWrap => [0.045, 0.026, 0.011],
            Shape::Bowl => [BOWL_RIM, BOWL_RIM, BOWL_H / 2.0],
            Shape::Towel => [0.045, 0.026, 0.0125],
            Shape::Dumbbell => [DB_BAR_HALF + DB_BELL_HALF, DB_BELL_R, DB_BELL_R],
            Shape::Ring => [RING_OUT, RING_OUT, RING_H / 2.0],
        }
    }

    /// Radius of the footprint's bounding circle, used for placement.
    pub fn footprint_radius(&self) -> f32 {
        let h = self.half_extents();
        match self.shape {
            Shape::Plate | Shape::Bowl | Shape::Ring => h[0],
            _ => h[0].hypot(h[1]),
        }
    }

    /// Mass in kilograms.
    pub fn mass(&self) -> f32 {
        match self.shape {
            Shape::Plate => 0.15,
            Shape::Box => 0.08,
            Shape::QrBox => 0.09,
            Shape::BubbleWrap => 0.02,
            Shape::Bowl => 0.10,
            Shape::Towel => 0.05,
            Shape::Dumbbell => 0.06,
            Shape::Ring => 0.03,
        }
    }

    /// Friction coefficient against the table and the fingers.
    pub fn friction(&self) -> f32 {
        match self.shape {
            Shape::Towel | Shape::BubbleWrap | Shape::Dumbbell => 0.9,
            Shape::Plate | Shape::Bowl => 0.5,
            _ => 0.6,
        }
    }

    /// Angular damping: the foam dumbbell's round bells would otherwise roll
    /// away from the slightest touch, which real foam does not.
    pub fn angular_damping(&self) -> f32 {
        match self.shape {
            Shape::Dumbbell => 6.0,
            _ => 0.6,
        }
    }

    /// Surface appearance.
    pub fn material(&self) -> Material {
        let albedo = match self.colour {
            Colour::White => [0.82, 0.82, 0.80],
            Colour::Blue => [0.08, 0.18, 0.62],
            Colour::BlackWhite => [0.9, 0.9, 0.9],
            Colour::Black => [0.04, 0.04, 0.045],
            Colour::Red => [0.70, 0.06, 0.05],
        };
        let (pattern, specular, shininess) = match self.shape {
            Shape::QrBox => (Pattern::Qr { seed: 3 }, 0.1, 16.0),
            Shape::BubbleWrap => (Pattern::Bubbles, 0.6, 40.0),
            Shape::Towel => (Pattern::TowelFolds, 0.0, 4.0),
            Shape::Plate | Shape::Bowl => (Pattern::Plain, 0.5, 48.0),
            Shape::Dumbbell => (Pattern::Plain, 0.05, 8.0),
            _ => (Pattern::Plain, 0.2, 16.0),
        };
        Material {
            albedo,
            pattern,
            specular,
            shininess,
        }
    }

    /// The render mesh, centred on its bounding box.
    pub fn mesh(&self) -> Mesh {
        let [hx, hy, hz] = self.half_extents();
        match self.shape {
            Shape::Plate => {
                let floor = Mesh::cylinder(PLATE_R - PLATE_WALL, PLATE_FLOOR / 2.0, 16);
                let rim = Mesh::ring(PLATE_R, PLATE_R - PLATE_WALL, PLATE_H / 2.0, 16);
                Mesh::merge(&[
                    (&floor, at([0.0, 0.0, -PLATE_H / 2.0 + PLATE_FLOOR / 2.0])),
                    (&rim, Pose::IDENTITY),
                ])
            }
            Shape::Box | Shape::QrBox => Mesh::cuboid([hx, hy, hz]),
            Shape::BubbleWrap => Mesh::cuboid([hx, hy, hz]),
            Shape::Towel => Mesh::towel([hx, hy, hz], 3),
            Shape::Bowl => Mesh::bowl(BOWL_RIM, BOWL_BASE, BOWL_H, BOWL_WALL, 14),
            Shape::Dumbbell => Mesh::dumbbell(DB_BAR_HALF, DB_BAR_R, DB_BELL_R, DB_BELL_HALF, 12),
            Shape::Ring => Mesh::ring(RING_OUT, RING_IN, RING_H / 2.0, 16),
        }
    }

    /// Convex parts of the physics collider, in the same local frame as the mesh.
    pub fn parts(&self) -> Vec<Part> {
        let [hx, hy, hz] = self.half_extents();
        match self.shape {
            Shape::Plate => {
                let mut v = vec![Part::Cylinder {
                    radius: PLATE_R - PLATE_WALL,
                    half_height: PLATE_FLOOR / 2.0,
                    pose: at([0.0, 0.0, -hz + PLATE_FLOOR / 2.0]),
                }];
                v.extend(wall_segments(PLATE_R, PLATE_WALL, PLATE_H, 0.0, 16));
                v
            }
            Shape::Bowl => {
                let mut v = vec![Part::Cylinder {
                    radius: BOWL_BASE,
                    half_height: BOWL_WALL / 2.0,
                    pose: at([0.0, 0.0, -hz + BOWL_WALL / 2.0]),
                }];
                let mid_r = (BOWL_RIM + BOWL_BASE) / 2.0;
                let slope = ((BOWL_RIM - BOWL_BASE) / BOWL_H).atan();
                v.extend(wall_segments(
                    mid_r + BOWL_WALL / 2.0,
                    BOWL_WALL,
                    BOWL_H,
                    slope,
                    16,
                ));
                v
            }
            Shape::Ring => wall_segments(RING_OUT, RING_OUT - RING_IN, RING_H, 0.0, 16),
            Shape::Dumbbell => {
                let y90 = Pose {
                    rotation: [
                        0.0,
                        std::f32::consts::FRAC_1_SQRT_2,
                        0.0,
                        std::f32::consts::FRAC_1_SQRT_2,
                    ],
                    translation: [0.0; 3],
                };
                let along = |x: f32| Pose {
                    translation: [x, 0.0, 0.0],
                    ..y90
                };
                vec![
                    Part::Cylinder {
                        radius: DB_BAR_R,
                        half_height: DB_BAR_HALF,
                        pose: along(0.0),
                    },
                    Part::Cylinder {
                        radius: DB_BELL_R,
                        half_height: DB_BELL_HALF,
                        pose: along(DB_BAR_HALF),
                    },
                    Part::Cylinder {
                        radius: DB_BELL_R,
                        half_height: DB_BELL_HALF,
                        pose: along(-DB_BAR_HALF),
                    },
                ]
            }
            _ => vec![Part::Cuboid {
                half: [hx, hy, hz],
                pose: Pose::IDENTITY,
            }],
        }
    }

    /// Where a hand takes hold of the object.
    pub fn grasp(&self) -> GraspSpec {
        let [_, _, hz] = self.half_extents();
        match self.shape {
            // Pinch the rim wall, fingers closing radially.
            Shape::Plate => GraspSpec {
                point: [-(PLATE_R - PLATE_WALL / 2.0), 0.0, hz - 0.005],
                closing_yaw: 0.0,
            },
            Shape::Bowl => GraspSpec {
                point: [
                    -(BOWL_BASE + (BOWL_RIM - BOWL_BASE) * 0.45),
                    0.0,
                    -hz + 0.45 * BOWL_H,
                ],
                closing_yaw: 0.0,
            },
            Shape::Ring => GraspSpec {
                point: [-(RING_OUT + RING_IN) / 2.0, 0.0, 0.0],
                closing_yaw: 0.0,
            },
            // Close on the bar between the bells.
            Shape::Dumbbell => GraspSpec {
                point: [0.0, 0.0, 0.0],
                closing_yaw: TAU / 4.0,
            },
            // Boxes and sheets: across the short side, a little below the top.
            _ => GraspSpec {
                point: [0.0, 0.0, (hz - 0.008).max(0.0)],
                closing_yaw: TAU / 4.0,
            },
        }
    }
}

const PLATE_R: f32 = 0.07;
const PLATE_H: f32 = 0.018;
const PLATE_WALL: f32 = 0.007;
const PLATE_FLOOR: f32 = 0.005;
const BOWL_RIM: f32 = 0.06;
const BOWL_BASE: f32 = 0.035;
const BOWL_H: f32 = 0.05;
const BOWL_WALL: f32 = 0.006;
const DB_BAR_HALF: f32 = 0.03;
const DB_BAR_R: f32 = 0.011;
const DB_BELL_R: f32 = 0.024;
const DB_BELL_HALF: f32 = 0.018;
const RING_OUT: f32 = 0.045;
const RING_IN: f32 = 0.029;
const RING_H: f32 = 0.014;

fn at(t: [f32; 3]) -> Pose {
    Pose {
        rotation: [0.0, 0.0, 0.0, 1.0],
        translation: t,
    }
}

/// A quaternion for a rotation of `yaw` about Z followed by `tilt` about the
/// rotated X axis.
fn yaw_tilt(yaw: f32, tilt: f32) -> [f32; 4] {
    let (sz, cz) = (yaw / 2.0).sin_cos();
    let (sx, cx) = (tilt / 2.0).sin_cos();
    // q = qz * qx
    [cz * sx, sz * sx, sz * cx, cz * cx]
}

/// A circular wall of `n` cuboid segments: outer radius `outer`, thickness
/// `wall`, height `height`, leaning outward by `slope` radians, bottom at
/// −height/2.
fn wall_segments(outer: f32, wall: f32, height: f32, slope: f32, n: u32) -> Vec<Part> {
    let r = outer - wall / 2.0;
    let half_len = r * (std::f32::consts::PI / n as f32).tan() + wall / 2.0;
    (0..n)
        .map(|i| {
            let a = i as f32 / n as f32 * TAU;
            let (s, c) = a.sin_cos();
            // Segment local frame: X along the tangent, Y radial, Z up.
            let yaw = a - TAU / 4.0;
            Part::Cuboid {
                half: [half_len, wall / 2.0, height / 2.0 / slope.cos()],
                pose: Pose {
                    rotation: yaw_tilt(yaw + TAU / 2.0, slope),
                    translation: [c * r, s * r, 0.0],
                },
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_set_matches_the_authors_ids_and_the_paper_tasks() {
        assert_eq!(ObjectKind::ALL.len(), 8);
        assert_eq!(ObjectKind::new(Shape::Plate, Colour::White).id(), 1);
        assert_eq!(ObjectKind::new(Shape::Dumbbell, Colour::Black).id(), 8);
        for t in asor_proto::TaskSpec::PAPER {
            assert!(ObjectKind::find(t.shape, t.colour).is_some(), "{t}");
        }
    }

    #[test]
    fn meshes_are_centred_and_match_the_collider_extents() {
        for k in ObjectKind::ALL {
            let (lo, hi) = k.mesh().aabb();
            let h = k.half_extents();
            for i in 0..3 {
                assert!(
                    (lo[i] + hi[i]).abs() < 2e-3,
                    "{} axis {i}: {lo:?} {hi:?}",
                    k.slug()
                );
                assert!(
                    ((hi[i] - lo[i]) / 2.0 - h[i]).abs() < 3e-3,
                    "{} axis {i}: mesh {} vs {}",
                    k.slug(),
                    (hi[i] - lo[i]) / 2.0,
                    h[i]
                );
            }
            assert!(!k.parts().is_empty());
            let g = k.grasp();
            assert!(g.point.iter().zip(h).all(|(p, e)| p.abs() <= e));
        }
    }
}
