//! Software camera renderer: a deterministic z-buffer rasteriser.
//!
//! Perspective projection, Lambert + ambient + specular shading, shadows cast
//! on the table, procedural textures (QR pattern, bubbles, towel folds, wood),
//! supersampled edges and seeded sensor noise. Single-threaded and free of
//! global state: the same inputs give the same bytes. [`render`] is the entry
//! point; [`Renderer`] does the same while keeping its buffers between calls.
//!
//! Conventions:
//! - World frame Z up, metres. The image's row 0 is at the top. The camera's
//!   right is `forward × up`; when `up` is parallel to the view direction (a
//!   straight-down camera with `up = Z`) world +Y, then +X, is used as up.
//!   [`Camera::project`] maps world points to pixel coordinates.
//! - Meshes wind counter-clockwise seen from outside: back faces are culled.
//! - Patterns are evaluated at the object-local position. `Qr` maps an
//!   8×8-cell code (three finder rings, a one-cell light border) onto each
//!   face of the item's bounding box; light cells take the albedo, dark cells
//!   are near black, so a white albedo gives a black-and-white code.
//!   `Bubbles` is a 1.6 cm hexagonal grid of domes, `TowelFolds` 3 cm folds
//!   along local X over a 3 mm weave, `Wood` 11 cm planks along X with grain:
//!   all scale the albedo, so give wood a brown one (e.g. `[0.45, 0.27, 0.13]`).
//! - Only the table receives shadows (planar projection along the light).
//!
//! The parts: this module holds the public types and [`render`]; `renderer`
//! the [`Renderer`] and its cache of what a camera, light and table fix;
//! `raster` the rasteriser (an item's triangles into the sample buffers, its
//! shadow, a triangle's shading), on `clip`'s projection, clipping and
//! fixed-point set-up; `table` the analytic table shading; `resolve` the
//! sample buffers into a frame; `noise` the sensor noise; `shade` lighting,
//! patterns and sRGB; `mesh` the meshes; `math` the vector helpers.

mod clip;
mod math;
pub mod mesh;
mod noise;
mod raster;
mod renderer;
mod resolve;
mod shade;
mod table;
#[cfg(test)]
mod tests;

pub use mesh::Mesh;
pub use renderer::Renderer;

use clip::{NEAR, View};
use math::finite3;

/// A rigid pose: unit quaternion `[x, y, z, w]` and translation in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Rotation as a unit quaternion `[x, y, z, w]`.
    pub rotation: [f32; 4],
    /// Translation in metres.
    pub translation: [f32; 3],
}

impl Pose {
    /// The identity pose.
    pub const IDENTITY: Pose = Pose {
        rotation: [0.0, 0.0, 0.0, 1.0],
        translation: [0.0, 0.0, 0.0],
    };
}

/// Procedural surface pattern, evaluated at the object-local position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pattern {
    /// Uniform colour.
    Plain,
    /// Black-and-white QR-like cells on every face; the seed picks the cells.
    Qr {
        /// Picks which cells are black.
        seed: u32,
    },
    /// Bubble wrap: a hexagonal grid of small bright domes.
    Bubbles,
    /// Towel: soft parallel folds and a fine weave.
    TowelFolds,
    /// Table top: wood grain.
    Wood,
}

/// How a surface looks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Material {
    /// Linear RGB albedo in `[0, 1]`.
    pub albedo: [f32; 3],
    /// Surface pattern.
    pub pattern: Pattern,
    /// Specular strength in `[0, 1]` (Blinn-Phong).
    pub specular: f32,
    /// Blinn-Phong exponent.
    pub shininess: f32,
}

/// One thing to draw.
#[derive(Debug, Clone, Copy)]
pub struct DrawItem<'a> {
    /// Geometry in the item's local frame.
    pub mesh: &'a Mesh,
    /// Local → world.
    pub pose: Pose,
    /// Appearance.
    pub material: Material,
    /// Written to [`Frame::ids`] where this item is visible. [`NO_ID`] is reserved.
    pub id: u16,
    /// Whether the item casts a shadow onto the table.
    pub casts_shadow: bool,
}

/// The pinhole camera. World frame is Z-up, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// Eye position.
    pub eye: [f32; 3],
    /// Point looked at.
    pub target: [f32; 3],
    /// Up hint.
    pub up: [f32; 3],
    /// Vertical field of view in degrees.
    pub fovy_deg: f32,
    /// Output width in pixels.
    pub width: u32,
    /// Output height in pixels.
    pub height: u32,
}

/// A directional light plus ambient term.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Light {
    /// Direction the light travels (from the light toward the scene), need not be normalised.
    pub direction: [f32; 3],
    /// Linear RGB colour of the light (tint).
    pub colour: [f32; 3],
    /// Directional intensity.
    pub intensity: f32,
    /// Ambient intensity.
    pub ambient: f32,
}

/// The table the scene stands on: an axis-aligned rectangle at height `z`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Table {
    /// Minimum corner `[x, y]` in metres.
    pub min: [f32; 2],
    /// Maximum corner `[x, y]` in metres.
    pub max: [f32; 2],
    /// Height of the top surface.
    pub z: f32,
    /// Appearance of the top.
    pub material: Material,
    /// Id written for table pixels.
    pub id: u16,
}

/// Render settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderOptions {
    /// Samples per pixel along each axis (1 = aliased hard edges, 2 = 4 samples per pixel).
    pub supersample: u32,
    /// Draw shadows on the table.
    pub shadows: bool,
    /// Standard deviation of additive Gaussian sensor noise, in 8-bit levels (0 = none).
    pub noise_std: f32,
    /// Seed of the sensor noise.
    pub noise_seed: u64,
    /// Background colour where nothing is drawn (linear RGB).
    pub background: [f32; 3],
}

/// Id of pixels where nothing was drawn.
pub const NO_ID: u16 = u16::MAX;

/// A rendered image.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Row-major RGB, 8 bits per channel, sRGB-encoded.
    pub rgb: Vec<u8>,
    /// Row-major id of the item seen at each pixel centre ([`NO_ID`] for none).
    pub ids: Vec<u16>,
}

impl Camera {
    /// Where a world point lands in the output image: `[x, y]` in pixels, x to
    /// the right and y down, pixel `(i, j)` spanning `[i, i+1) × [j, j+1)` (its
    /// centre is at `i + 0.5`). `None` when the point is behind the near plane
    /// (1 cm) or not finite. Points outside the image still project.
    pub fn project(&self, world: [f32; 3]) -> Option<[f32; 2]> {
        let view = View::new(self, 1);
        let v = view.world_to_view(world);
        if !(finite3(v) && v[2] >= NEAR) {
            return None;
        }
        let s = view.project(v);
        Some([s[0], s[1]])
    }
}

impl Frame {
    /// The RGB value of pixel `(x, y)` (row `y` from the top), if inside.
    pub fn pixel(&self, x: u32, y: u32) -> Option<[u8; 3]> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let i = 3 * (y as usize * self.width as usize + x as usize);
        let p = self.rgb.get(i..i + 3)?;
        Some([p[0], p[1], p[2]])
    }

    /// The id seen at pixel `(x, y)`, if inside.
    pub fn id(&self, x: u32, y: u32) -> Option<u16> {
        if x >= self.width || y >= self.height {
            return None;
        }
        self.ids
            .get(y as usize * self.width as usize + x as usize)
            .copied()
    }
}

/// Renders one camera image of the scene.
///
/// - **Geometry.** World frame Z-up, metres. Perspective camera with the near
///   plane at 1 cm; triangles wholly beyond 10 m are dropped. Back faces are
///   culled, so meshes must wind counter-clockwise seen from outside (all
///   [`Mesh`] constructors do). Triangles crossing the near plane are clipped;
///   triangles with non-finite or out-of-range vertices, and items whose pose
///   is not finite, are skipped.
/// - **Sampling.** `opts.supersample` (clamped to `1..=4`) samples per pixel
///   along each axis on a regular grid, box-filtered in linear RGB. Coverage is
///   exact (fixed-point edge functions, top-left rule). Shading is per
///   surface per pixel (as in multisampling): a pixel whose samples all see
///   one surface is shaded once, at its centre; an edge pixel once per
///   surface, weighted by its samples. Textures are therefore not
///   supersampled, silhouettes and shadow edges are.
/// - **Shading.** Linear RGB: `albedo·tint·(ambient + intensity·max(0, n·l))`
///   plus a Blinn-Phong highlight `tint·intensity·specular·(n·h)^shininess`.
///   Surfaces facing away from the light get ambient only (objects do not
///   otherwise shadow each other). Patterns are evaluated at the
///   perspective-correct object-local position.
/// - **Table.** A rectangle at `table.z` (id `table.id`), seen from above
///   only; outside it, and wherever nothing is drawn, `opts.background`
///   shows. Pattern coordinates on the table are relative to its centre; it
///   is coloured at pixel centres.
/// - **Shadows.** With `opts.shadows`, each item with `casts_shadow` casts a
///   planar projected shadow along `light.direction` onto the table top, and
///   only the table receives shadows: table samples inside the shadow get
///   ambient light only. The shadow is the union of the item's faces toward
///   the light, so it is whole for closed meshes (all [`Mesh`] constructors).
///   Shadows need a light travelling downward and a camera above the table.
///   Edges are as soft as the supersampling makes them.
/// - **Ids.** Per pixel, the id of the surface at the pixel-centre sample. For
///   an even `supersample`, where no sample sits at the centre, it is the id
///   held by most of the four samples around the centre, ties going to the
///   nearest surface.
/// - **Output.** sRGB-encoded 8-bit (linear values clamped to `[0, 1]`), then
///   additive noise of std `opts.noise_std` levels per channel (approximately
///   Gaussian: a sum of four uniforms), clamped and rounded (ties to even).
///   The noise stream depends only on `opts.noise_seed`; `noise_std = 0` adds
///   none.
///
/// The result is a pure function of the arguments.
pub fn render(
    camera: &Camera,
    light: &Light,
    table: Option<&Table>,
    items: &[DrawItem<'_>],
    opts: &RenderOptions,
) -> Frame {
    Renderer::new().render(camera, light, table, items, opts)
}
