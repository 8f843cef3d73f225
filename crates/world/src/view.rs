//! What the camera sees: the fixed camera, per-episode appearance, and the
//! draw list built from the simulator state.

use crate::physics::{LinkPoses, TABLE_MAX, TABLE_MIN, links};
use crate::render::{
    self, Camera, DrawItem, Light, Material, Mesh, Pattern, Pose, RenderOptions, Renderer, Table,
};
use crate::rng::Rng;
use serde::{Deserialize, Serialize};

/// Id of table pixels in [`render::Frame::ids`].
pub const TABLE_ID: u16 = 0;
/// Id of arm pixels.
pub const ARM_ID: u16 = 1;
/// Id of object `i`'s pixels is `OBJECT_ID0 + i`.
pub const OBJECT_ID0: u16 = 2;

/// Appearance of one episode: light, table tint, object colour jitter,
/// camera jitter, sensor noise.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Look {
    /// Direction the light travels.
    pub light_dir: [f32; 3],
    /// Light tint.
    pub light_colour: [f32; 3],
    /// Directional intensity.
    pub intensity: f32,
    /// Ambient intensity.
    pub ambient: f32,
    /// Multiplies the table's albedo.
    pub table_tint: [f32; 3],
    /// Multiplies each object's albedo (by object index; missing = 1).
    pub albedo_jitter: Vec<[f32; 3]>,
    /// Offset of the camera eye in metres.
    pub eye_offset: [f32; 3],
    /// Sensor noise std in 8-bit levels.
    pub noise_std: f32,
    /// Seed of the sensor noise.
    pub noise_seed: u64,
    /// Shadows drawn.
    pub shadows: bool,
    /// Supersampling per axis.
    pub supersample: u32,
}

impl Look {
    /// A random look for a recorded episode.
    pub fn random(rng: &mut Rng) -> Look {
        let az = rng.range(0.0, std::f32::consts::TAU);
        let el = rng.range(0.9, 1.35); // 52°–77° above the horizon
        let warm = rng.range(-0.08, 0.08);
        let tint = |rng: &mut Rng, s: f32| {
            [
                1.0 + rng.range(-s, s),
                1.0 + rng.range(-s, s),
                1.0 + rng.range(-s, s),
            ]
        };
        Look {
            light_dir: [-az.cos() * el.cos(), -az.sin() * el.cos(), -el.sin()],
            light_colour: [1.0 + warm, 1.0, 1.0 - warm],
            intensity: rng.range(0.75, 1.05),
            ambient: rng.range(0.25, 0.4),
            table_tint: tint(rng, 0.08),
            albedo_jitter: (0..8).map(|_| tint(rng, 0.06)).collect(),
            eye_offset: [
                rng.range(-0.006, 0.006),
                rng.range(-0.006, 0.006),
                rng.range(-0.006, 0.006),
            ],
            noise_std: rng.range(1.5, 3.5),
            noise_seed: rng.next_u64(),
            shadows: true,
            supersample: 2,
        }
    }

    /// The fixed look of the cut-out photographs: light from straight above,
    /// no shadow, no noise, hard (aliased) edges.
    pub fn studio() -> Look {
        Look {
            light_dir: [0.0, 0.0, -1.0],
            light_colour: [1.0, 1.0, 1.0],
            intensity: 0.9,
            ambient: 0.35,
            table_tint: [1.0, 1.0, 1.0],
            albedo_jitter: Vec::new(),
            eye_offset: [0.0; 3],
            noise_std: 0.0,
            noise_seed: 0,
            shadows: false,
            supersample: 1,
        }
    }
}

/// The fixed camera, mostly top-down over the workspace with the arm's base
/// at the bottom edge of the image, like the authors' camera-1.
pub fn camera(size: u32, eye_offset: [f32; 3]) -> Camera {
    Camera {
        eye: [eye_offset[0], 0.07 + eye_offset[1], 0.60 + eye_offset[2]],
        target: [0.0, 0.21, 0.0],
        up: [0.0, 1.0, 0.0],
        fovy_deg: 44.0,
        width: size,
        height: size,
    }
}

fn mul(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] * b[0], a[1] * b[1], a[2] * b[2]]
}

/// Meshes of the arm, built once.
#[derive(Debug, Clone)]
pub struct ArmMeshes {
    base: Mesh,
    humerus: Mesh,
    ulna: Mesh,
    palm: Mesh,
    finger: Mesh,
}

impl ArmMeshes {
    /// Builds the meshes from the link dimensions the physics uses.
    pub fn new() -> ArmMeshes {
        let base = Mesh::cylinder(links::BASE_RADIUS, crate::arm::BASE_HEIGHT / 2.0, 12);
        ArmMeshes {
            base,
            humerus: Mesh::cuboid(links::HUMERUS_HALF),
            ulna: Mesh::cuboid(links::ULNA_HALF),
            palm: Mesh::cuboid(links::PALM_HALF),
            finger: Mesh::cuboid(links::FINGER_HALF),
        }
    }
}

impl Default for ArmMeshes {
    fn default() -> Self {
        ArmMeshes::new()
    }
}

const ALUMINIUM: Material = Material {
    albedo: [0.55, 0.56, 0.58],
    pattern: Pattern::Plain,
    specular: 0.7,
    shininess: 32.0,
};
const BLACK_BRACKET: Material = Material {
    albedo: [0.06, 0.06, 0.07],
    pattern: Pattern::Plain,
    specular: 0.3,
    shininess: 24.0,
};

/// Renders a scene state.
#[allow(clippy::too_many_arguments)]
pub fn draw(
    renderer: &mut Renderer,
    size: u32,
    look: &Look,
    arm_meshes: &ArmMeshes,
    arm: Option<&LinkPoses>,
    object_meshes: &[Mesh],
    object_materials: &[Material],
    object_poses: &[Pose],
    frame_index: u64,
) -> render::Frame {
    let mut items = Vec::with_capacity(8 + object_meshes.len());
    if let Some(p) = arm {
        let base_pose = Pose {
            rotation: [0.0, 0.0, 0.0, 1.0],
            translation: p.base.translation,
        };
        for (mesh, pose, material) in [
            (&arm_meshes.base, base_pose, BLACK_BRACKET),
            (&arm_meshes.humerus, p.humerus, ALUMINIUM),
            (&arm_meshes.ulna, p.ulna, ALUMINIUM),
            (&arm_meshes.palm, p.palm, BLACK_BRACKET),
            (&arm_meshes.finger, p.finger_l, BLACK_BRACKET),
            (&arm_meshes.finger, p.finger_r, BLACK_BRACKET),
        ] {
            items.push(DrawItem {
                mesh,
                pose,
                material,
                id: ARM_ID,
                casts_shadow: true,
            });
        }
    }
    for (i, ((mesh, material), pose)) in object_meshes
        .iter()
        .zip(object_materials)
        .zip(object_poses)
        .enumerate()
    {
        let mut m = *material;
        if let Some(j) = look.albedo_jitter.get(i) {
            m.albedo = mul(m.albedo, *j).map(|v| v.clamp(0.0, 1.0));
        }
        items.push(DrawItem {
            mesh,
            pose: *pose,
            material: m,
            id: OBJECT_ID0 + i as u16,
            casts_shadow: true,
        });
    }
    let table = Table {
        min: TABLE_MIN,
        max: TABLE_MAX,
        z: 0.0,
        material: Material {
            albedo: mul([0.55, 0.40, 0.26], look.table_tint),
            pattern: Pattern::Wood,
            specular: 0.15,
            shininess: 12.0,
        },
        id: TABLE_ID,
    };
    let light = Light {
        direction: look.light_dir,
        colour: look.light_colour,
        intensity: look.intensity,
        ambient: look.ambient,
    };
    let opts = RenderOptions {
        supersample: look.supersample,
        shadows: look.shadows,
        noise_std: look.noise_std,
        noise_seed: look
            .noise_seed
            .wrapping_add(frame_index.wrapping_mul(0x9E37_79B9_7F4A_7C15)),
        background: [0.18, 0.18, 0.20],
    };
    renderer.render(
        &camera(size, look.eye_offset),
        &light,
        Some(&table),
        &items,
        &opts,
    )
}
