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

mod math;
pub mod mesh;
mod raster;
mod shade;
#[cfg(test)]
mod tests;

pub use mesh::Mesh;

use math::{M3, V3, add, cross, dot, finite3, mat_vec, mul, normalize, quat_to_mat, scale, sub};
use raster::{FAR, INVALID, NEAR, Setup, View, Winding};
use shade::{Lighting, SplitMix, albedo, encode};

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

/// `tri_of` value of a sample where nothing was drawn.
const NONE: u32 = u32::MAX;

/// Specular terms below this fraction of the light are not computed.
const SPECULAR_FLOOR: f32 = 1e-4;

/// A vertex of the frame, transformed once: what shading interpolates.
#[derive(Debug, Clone, Copy)]
struct SVert {
    world: V3,
    local: V3,
    /// World-space normal, not necessarily unit.
    normal: V3,
}

/// A rasterised triangle, kept for shading the samples it won.
#[derive(Debug, Clone, Copy)]
struct TriRec {
    /// Indices into the frame's vertices.
    v: [u32; 3],
    /// Index into the frame's item table.
    item: u32,
    /// Sample-grid position of vertex 0, the origin of the planes below.
    origin: [f32; 2],
    /// Screen-space barycentric weight of vertex 1 (then 2): `w = b·(p − origin)`.
    b1: [f32; 2],
    b2: [f32; 2],
    /// `1/depth` of each vertex, for perspective-correct interpolation.
    iw: [f32; 3],
    /// Unit normal used when `flat` (all three vertex normals agree), and the
    /// fallback when interpolated normals cancel.
    n: V3,
    flat: bool,
}

/// Per-item constants of a frame.
#[derive(Debug, Clone, Copy)]
struct ItemInfo {
    material: Material,
    id: u16,
    /// Local bounding-box centre and half extents: QR and bubble patterns map
    /// onto the box's faces.
    centre: V3,
    half: V3,
    /// Sanitised specular strength and exponent.
    ks: f32,
    shininess: f32,
    /// Square of the `n·h` below which the highlight is under [`SPECULAR_FLOOR`].
    cut2: f32,
}

impl ItemInfo {
    fn new(material: &Material, id: u16, lo: V3, hi: V3) -> ItemInfo {
        let mut centre = [0.0; 3];
        let mut half = [1e-6; 3];
        for k in 0..3 {
            if lo[k] <= hi[k] {
                centre[k] = 0.5 * (lo[k] + hi[k]);
                half[k] = (0.5 * (hi[k] - lo[k])).max(1e-6);
            }
        }
        let ks = if material.specular > 0.0 && material.specular.is_finite() {
            material.specular
        } else {
            0.0
        };
        let shininess = if material.shininess.is_finite() {
            material.shininess.clamp(1.0, 1e4)
        } else {
            1.0
        };
        let cut = shade::pow_unit(SPECULAR_FLOOR, 1.0 / shininess);
        ItemInfo {
            material: *material,
            id,
            centre,
            half,
            ks,
            shininess,
            cut2: cut * cut,
        }
    }
}

/// Outcode bit, in the shadow pass, of a vertex on or below the table plane.
/// As an outcode it rejects triangles lying wholly on or under the table.
const BELOW: u8 = 0x40;

/// Twice the signed area of a snapped polygon on the y-down sample grid
/// (negative for faces toward the camera).
fn signed_area(v: &[[i32; 2]]) -> i64 {
    let n = v.len();
    (0..n)
        .map(|k| {
            let (a, b) = (v[k], v[(k + 1) % n]);
            a[0] as i64 * b[1] as i64 - b[0] as i64 * a[1] as i64
        })
        .sum()
}

/// A vertex of the mesh being drawn, projected.
#[derive(Debug, Clone, Copy, Default)]
struct Proj {
    /// Clip outcode.
    code: u8,
    /// Sample-grid position snapped to the fixed-point grid (when `code == 0`).
    fixed: [i32; 2],
    /// Sample-grid `[x, y, 1/depth]` (when `code == 0`).
    s: [f32; 3],
}

impl Proj {
    #[inline]
    fn new(view: &View, v: V3, extra: u8) -> Proj {
        let mut code = view.outcode(v) | extra;
        let (mut s, mut fixed) = ([0.0; 3], [0; 2]);
        if code & !BELOW == 0 {
            s = view.project(v);
            match raster::snap(s) {
                Some(f) => fixed = f,
                // Keep it off the fast path; clipping sorts it out.
                None => code |= INVALID,
            }
        }
        Proj { code, fixed, s }
    }
}

/// The sample buffers and what is drawn into them.
struct Raster {
    view: View,
    sw: usize,
    sh: usize,
    /// `1/depth` of the nearest surface per sample; 0 is empty.
    depth: Vec<f32>,
    /// Index into `tris` of the surface seen by each sample.
    tri_of: Vec<u32>,
    verts: Vec<SVert>,
    tris: Vec<TriRec>,
    proj: Vec<Proj>,
    /// When set, every triangle drawn writes this index and keeps no record
    /// (the table: one surface, shaded analytically, so its two triangles
    /// must not look like an edge to the resolve).
    shared_index: Option<u32>,
}

impl Raster {
    /// Transforms an item's vertices into the frame and rasterises its
    /// front faces. Returns the local bounding box of its finite vertices.
    fn draw_mesh(&mut self, mesh: &Mesh, rot: &M3, t: V3, item: u32) -> (V3, V3) {
        let base = self.verts.len();
        let count = mesh.positions.len();
        self.proj.clear();
        self.verts.reserve(count);
        let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        for (i, &p) in mesh.positions.iter().enumerate() {
            let n = mesh.normals.get(i).copied().unwrap_or([0.0; 3]);
            let world = add(mat_vec(rot, p), t);
            self.proj
                .push(Proj::new(&self.view, self.view.world_to_view(world), 0));
            self.verts.push(SVert {
                world,
                local: p,
                normal: mat_vec(rot, n),
            });
            if finite3(p) {
                for k in 0..3 {
                    lo[k] = lo[k].min(p[k]);
                    hi[k] = hi[k].max(p[k]);
                }
            }
        }
        let eye = self.view.eye;
        for tri in &mesh.triangles {
            let [a, b, c] = [tri[0] as usize, tri[1] as usize, tri[2] as usize];
            if a >= count || b >= count || c >= count {
                continue;
            }
            let (pa, pb, pc) = (self.proj[a], self.proj[b], self.proj[c]);
            let (ca, cb, cc) = (pa.code, pb.code, pc.code);
            if ca & cb & cc != 0 {
                continue;
            }
            let vi = [(base + a) as u32, (base + b) as u32, (base + c) as u32];
            if ca | cb | cc == 0 {
                // Back faces are culled by the set-up's winding test.
                if let Some(st) = Setup::new([pa.fixed, pb.fixed, pc.fixed], self.sw, self.sh) {
                    let p = [pa.s, pb.s, pc.s];
                    if p[0][2] >= 1.0 / FAR || p[1][2] >= 1.0 / FAR || p[2][2] >= 1.0 / FAR {
                        self.raster_tri(&st, p, vi, item);
                    }
                }
                continue;
            }
            let [wa, wb, wc] = vi.map(|i| self.verts[i as usize].world);
            let views = [wa, wb, wc].map(|w| self.view.world_to_view(w));
            // Before clipping, cull back faces in world space: exact under
            // perspective, and the clipped pieces keep the verdict.
            if views.iter().all(|v| finite3(*v))
                && dot(cross(sub(wb, wa), sub(wc, wa)), sub(eye, wa)) > 0.0
            {
                self.clip_tri(vi, views, item);
            }
        }
        (lo, hi)
    }

    /// Clips a triangle straddling the near plane or guard band and
    /// rasterises the pieces; new vertices join the frame's vertex list.
    fn clip_tri(&mut self, vi: [u32; 3], views: [V3; 3], item: u32) {
        let mut rec = [[0.0f32; 12]; 3];
        for k in 0..3 {
            let s = self.verts[vi[k] as usize];
            rec[k][..3].copy_from_slice(&views[k]);
            rec[k][3..6].copy_from_slice(&s.world);
            rec[k][6..9].copy_from_slice(&s.local);
            rec[k][9..12].copy_from_slice(&s.normal);
        }
        let mut out = [[0.0f32; 12]; 9];
        let n = self.view.clip(rec, &mut out);
        if n < 3 || !out[..n].iter().all(|r| r.iter().all(|c| c.is_finite())) {
            return;
        }
        let mut scr = [[0.0f32; 3]; 9];
        let mut fixed = [[0i32; 2]; 9];
        for k in 0..n {
            // Clipped vertices lie on the clip planes, perhaps a rounding
            // error outside: project them regardless.
            scr[k] = self.view.project([out[k][0], out[k][1], out[k][2]]);
            let Some(f) = raster::snap(scr[k]) else {
                return;
            };
            fixed[k] = f;
        }
        let first = self.verts.len() as u32;
        for r in &out[..n] {
            self.verts.push(SVert {
                world: [r[3], r[4], r[5]],
                local: [r[6], r[7], r[8]],
                normal: [r[9], r[10], r[11]],
            });
        }
        for k in 1..n - 1 {
            let idx = [first, first + k as u32, first + k as u32 + 1];
            if let Some(st) = Setup::new([fixed[0], fixed[k], fixed[k + 1]], self.sw, self.sh) {
                self.raster_tri(&st, [scr[0], scr[k], scr[k + 1]], idx, item);
            }
        }
    }

    /// Rasterises one set-up, front-facing triangle into the depth and
    /// triangle buffers; `p` are its sample-grid `[x, y, 1/depth]`.
    fn raster_tri(&mut self, st: &Setup, p: [[f32; 3]; 3], mut vi: [u32; 3], item: u32) {
        // Match the set-up's positive-area vertex order.
        let s = [p[0], p[2], p[1]];
        vi.swap(1, 2);
        let (e1x, e1y) = (s[1][0] - s[0][0], s[1][1] - s[0][1]);
        let (e2x, e2y) = (s[2][0] - s[0][0], s[2][1] - s[0][1]);
        let det = e1x * e2y - e1y * e2x;
        if !(det.abs() > 0.0 && det.is_finite()) {
            return;
        }
        let inv = 1.0 / det;
        let b1 = [e2y * inv, -e2x * inv];
        let b2 = [-e1y * inv, e1x * inv];
        let iw = [s[0][2], s[1][2], s[2][2]];
        let dzdx = (iw[1] - iw[0]) * b1[0] + (iw[2] - iw[0]) * b2[0];
        let dzdy = (iw[1] - iw[0]) * b1[1] + (iw[2] - iw[0]) * b2[1];
        let z0 =
            iw[0] + dzdx * (st.x0 as f32 + 0.5 - s[0][0]) + dzdy * (st.y0 as f32 + 0.5 - s[0][1]);
        let index = self.shared_index.unwrap_or(self.tris.len() as u32);
        if !st.fill_depth(
            self.sw,
            z0,
            dzdx,
            dzdy,
            &mut self.depth,
            &mut self.tri_of,
            index,
        ) || self.shared_index.is_some()
        {
            return;
        }
        let [v0, v1, v2] = vi.map(|i| self.verts[i as usize]);
        // The winding was swapped to make the area positive, so the face
        // normal of (v0, v1, v2) now points away from the eye: negate it.
        let face = normalize(cross(sub(v2.world, v0.world), sub(v1.world, v0.world)))
            .unwrap_or([0.0, 0.0, 1.0]);
        let (n, flat) = if v0.normal == v1.normal && v1.normal == v2.normal {
            (normalize(v0.normal).unwrap_or(face), true)
        } else {
            (face, false)
        };
        self.tris.push(TriRec {
            v: vi,
            item,
            origin: [s[0][0], s[0][1]],
            b1,
            b2,
            iw,
            n,
            flat,
        });
    }

    /// Adds to `shadow` the shadow that the item whose vertices start at
    /// `base` casts on the plane `z = plane_z` along the unit light direction
    /// `dir` (`dir[2] < 0`). The camera must be above the plane: then the
    /// faces toward the light, which for a closed mesh together cover its
    /// shadow, project to front-facing (negative-area) triangles.
    fn cast_shadow(
        &mut self,
        base: usize,
        mesh: &Mesh,
        dir: V3,
        plane_z: f32,
        shadow: &mut Winding,
    ) {
        let count = mesh.positions.len();
        if self.verts.len() < base + count {
            return;
        }
        self.proj.clear();
        let inv_dz = -1.0 / dir[2];
        let shadow_point = |p: V3| {
            // Points below the plane stay where they are: they cannot shade it.
            let t = ((p[2] - plane_z) * inv_dz).max(0.0);
            [p[0] + dir[0] * t, p[1] + dir[1] * t, plane_z]
        };
        for i in 0..count {
            let p = self.verts[base + i].world;
            let below = if p[2] > plane_z { 0 } else { BELOW };
            self.proj.push(Proj::new(
                &self.view,
                self.view.world_to_view(shadow_point(p)),
                below,
            ));
        }
        for tri in &mesh.triangles {
            let [a, b, c] = [tri[0] as usize, tri[1] as usize, tri[2] as usize];
            if a >= count || b >= count || c >= count {
                continue;
            }
            let (pa, pb, pc) = (self.proj[a], self.proj[b], self.proj[c]);
            let (ca, cb, cc) = (pa.code, pb.code, pc.code);
            if ca & cb & cc != 0 {
                continue;
            }
            if (ca | cb | cc) & !BELOW == 0 {
                let v = [pa.fixed, pb.fixed, pc.fixed];
                if signed_area(&v) < 0 {
                    shadow.add_polygon(&v);
                }
            } else {
                let views = [a, b, c].map(|i| {
                    self.view
                        .world_to_view(shadow_point(self.verts[base + i].world))
                });
                if views.iter().all(|v| finite3(*v)) {
                    self.clip_shadow(views, shadow);
                }
            }
        }
    }

    fn clip_shadow(&self, views: [V3; 3], shadow: &mut Winding) {
        let mut out = [[0.0f32; 3]; 9];
        let n = self.view.clip(views, &mut out);
        let mut fixed = [[0i32; 2]; 9];
        for k in 0..n {
            match raster::snap(self.view.project(out[k])) {
                Some(f) => fixed[k] = f,
                None => return,
            }
        }
        if n >= 3 && signed_area(&fixed[..n]) < 0 {
            shadow.add_polygon(&fixed[..n]);
        }
    }

    /// Linear colour of item triangle `tri` at sample-grid point `(x, y)`.
    #[inline]
    fn shade(&self, tri: u32, x: f32, y: f32, info: &[ItemInfo], light: &Lighting) -> V3 {
        let r = &self.tris[tri as usize];
        let it = &info[r.item as usize];
        let m = &it.material;
        let (dx, dy) = (x - r.origin[0], y - r.origin[1]);
        let w1 = r.b1[0] * dx + r.b1[1] * dy;
        let w2 = r.b2[0] * dx + r.b2[1] * dy;
        let w0 = 1.0 - w1 - w2;
        let q = [w0 * r.iw[0], w1 * r.iw[1], w2 * r.iw[2]];
        let sum = q[0] + q[1] + q[2];
        let l = if sum > 0.0 {
            let inv = 1.0 / sum;
            [q[0] * inv, q[1] * inv, q[2] * inv]
        } else {
            [w0, w1, w2]
        };
        let [v0, v1, v2] = r.v.map(|i| &self.verts[i as usize]);
        let lerp = |a: V3, b: V3, c: V3| {
            [
                a[0] * l[0] + b[0] * l[1] + c[0] * l[2],
                a[1] * l[0] + b[1] * l[1] + c[1] * l[2],
                a[2] * l[0] + b[2] * l[1] + c[2] * l[2],
            ]
        };
        let n = if r.flat {
            r.n
        } else {
            normalize(lerp(v0.normal, v1.normal, v2.normal)).unwrap_or(r.n)
        };
        let base = if m.pattern == Pattern::Plain {
            m.albedo
        } else {
            let local = lerp(v0.local, v1.local, v2.local);
            albedo(m, sub(local, it.centre), it.half)
        };
        let ambient = mul(base, light.ambient);
        let ndl = dot(n, light.to_light);
        if ndl <= 0.0 {
            return ambient;
        }
        let mut c = add(ambient, scale(mul(base, light.direct), ndl));
        if it.ks > 0.0 {
            let world = lerp(v0.world, v1.world, v2.world);
            let s = light.specular(n, world, it.cut2, it.shininess);
            if s > 0.0 {
                c = add(c, scale(light.direct, it.ks * s));
            }
        }
        c
    }
}

/// The table top shaded analytically: the ray through a sample meets the
/// plane, so no triangle data is needed, and the normal and diffuse term are
/// constants of the frame.
#[derive(Debug, Clone)]
struct TableShade {
    info: ItemInfo,
    /// Eye relative to the table centre, and the plane's height below the eye.
    eye: V3,
    drop: f32,
    ray: [V3; 3],
    /// Colour factors of lit and shadowed table.
    lit: V3,
    unlit: V3,
    /// The half-vector needs `v = -ray/|ray|`; `l` is toward the light.
    to_light: V3,
    direct: V3,
}

impl TableShade {
    fn new(tb: &Table, view: &View, light: &Lighting) -> TableShade {
        let (hx, hy) = (0.5 * (tb.max[0] - tb.min[0]), 0.5 * (tb.max[1] - tb.min[1]));
        let centre = [tb.min[0] + hx, tb.min[1] + hy, tb.z];
        let ndl = light.to_light[2].max(0.0);
        TableShade {
            info: ItemInfo::new(&tb.material, tb.id, [-hx, -hy, 0.0], [hx, hy, 0.0]),
            eye: sub(view.eye, centre),
            drop: tb.z - view.eye[2],
            ray: view.ray_basis(),
            lit: add(light.ambient, scale(light.direct, ndl)),
            unlit: light.ambient,
            to_light: light.to_light,
            direct: light.direct,
        }
    }

    /// Whether the table gets a highlight at all (loop-invariant).
    #[inline(always)]
    fn has_specular(&self) -> bool {
        self.info.ks > 0.0 && self.to_light[2] > 0.0
    }

    /// The parts of the colour at sample-grid point `(x, y)` that do not
    /// depend on shadow: the albedo at table-local `(x, y)` and the
    /// highlight factor (0 where it is dropped). Branch-free apart from
    /// loop-invariant tests, so a loop over pixels vectorises.
    #[inline(always)]
    fn parts_with(&self, x: f32, y: f32, alb: impl Fn(f32, f32) -> V3) -> (V3, f32) {
        let [d00, ddx, ddy] = self.ray;
        let d = [
            d00[0] + ddx[0] * x + ddy[0] * y,
            d00[1] + ddx[1] * x + ddy[1] * y,
            d00[2] + ddx[2] * x + ddy[2] * y,
        ];
        let t = self.drop / d[2];
        let base = alb(self.eye[0] + d[0] * t, self.eye[1] + d[1] * t);
        let it = &self.info;
        let mut sp = 0.0;
        if self.has_specular() {
            // n = +Z, v = −d/|d|.
            let inv = 1.0 / dot(d, d).sqrt();
            let h = [
                self.to_light[0] - d[0] * inv,
                self.to_light[1] - d[1] * inv,
                self.to_light[2] - d[2] * inv,
            ];
            let (nh, hh) = (h[2], dot(h, h));
            let keep = nh > 0.0 && nh * nh >= it.cut2 * hh;
            let s = shade::pow_unit(nh / hh.sqrt(), it.shininess);
            sp = if keep { s } else { 0.0 };
        }
        (base, sp)
    }

    /// Colour from [`TableShade::parts_with`]'s albedo and highlight, with
    /// `shadow` the fraction of the pixel's table samples in shadow:
    /// blending the light factors shades the base colour only once.
    #[inline(always)]
    fn colour(&self, base: V3, sp: f32, shadow: f32) -> V3 {
        let lit = 1.0 - shadow;
        let k = [0, 1, 2].map(|i| self.lit[i] * lit + self.unlit[i] * shadow);
        let mut c = mul(base, k);
        if self.has_specular() {
            let s = lit * self.info.ks * sp;
            c = add(c, scale(self.direct, s));
        }
        c
    }

    /// Fills `base` and `spec` with [`TableShade::parts_with`] at every
    /// pixel centre of a `w × h` image (row-major).
    fn fill_parts(&self, w: usize, h: usize, ss: usize, base: &mut Vec<V3>, spec: &mut Vec<f32>) {
        base.clear();
        base.resize(w * h, [0.0; 3]);
        spec.clear();
        spec.resize(w * h, 0.0);
        let m = &self.info.material;
        match m.pattern {
            Pattern::Plain => self.fill_with(w, ss, base, spec, |_, _| m.albedo),
            Pattern::Wood => self.fill_with(w, ss, base, spec, |u, v| shade::wood(m.albedo, u, v)),
            _ => self.fill_with(w, ss, base, spec, |u, v| {
                albedo(m, [u, v, 0.0], self.info.half)
            }),
        }
    }

    #[inline(always)]
    fn fill_with(
        &self,
        w: usize,
        ss: usize,
        base: &mut [V3],
        spec: &mut [f32],
        alb: impl Fn(f32, f32) -> V3 + Copy,
    ) {
        let half = 0.5 * ss as f32;
        for (py, (brow, srow)) in base.chunks_mut(w).zip(spec.chunks_mut(w)).enumerate() {
            let y = (py * ss) as f32 + half;
            for (px, (b, s)) in brow.iter_mut().zip(srow.iter_mut()).enumerate() {
                let (c, sp) = self.parts_with((px * ss) as f32 + half, y, alb);
                *b = c;
                *s = sp;
            }
        }
    }

    /// Adds a row's table shares to `out` (the row's linear RGB), each
    /// coloured at its pixel centre from the row's cached parts.
    fn shade_run(&self, base: &[V3], spec: &[f32], run: &[TableShare], out: &mut [f32]) {
        for &(px, s, weight) in run {
            let px = px as usize;
            let (Some(&b), Some(&sp), Some(o)) =
                (base.get(px), spec.get(px), out.get_mut(3 * px..3 * px + 3))
            else {
                continue;
            };
            let c = self.colour(b, sp, s);
            o[0] += weight * c[0];
            o[1] += weight * c[1];
            o[2] += weight * c[2];
        }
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

/// Takes a buffer for reuse, leaving an empty one behind.
fn emptied<T>(v: &mut Vec<T>) -> Vec<T> {
    let mut v = std::mem::take(v);
    v.clear();
    v
}

/// [`render`] with working memory kept between calls.
///
/// A frame needs several sample-sized buffers (about 0.6 MB at 128×128 with
/// supersample 2). Allocated afresh per call they come back from the kernel
/// as new pages, and the page faults cost a noticeable share of a small
/// frame; a `Renderer` reuses them. Its output is bit-identical to
/// [`render`]'s for the same arguments: nothing of one call's scene carries
/// into the next. It also keeps what depends only on the camera, light,
/// table and supersampling (the table's coverage, depth and shading at each
/// pixel), recomputed whenever any of those inputs differs bitwise from the
/// last call, so reuse only saves time.
#[derive(Debug, Default)]
pub struct Renderer {
    depth: Vec<f32>,
    tri_of: Vec<u32>,
    verts: Vec<SVert>,
    tris: Vec<TriRec>,
    proj: Vec<Proj>,
    shadow: Vec<i16>,
    fixed: Fixed,
}

/// Words of a [`Fixed::key`].
const KEY_LEN: usize = 36;

/// The bits of everything [`Fixed`] depends on: camera, light, table and
/// supersampling. Compared bitwise, so a cached result is only reused for
/// inputs that would compute it identically.
fn fixed_key(camera: &Camera, light: &Light, table: Option<&Table>, ss: usize) -> [u32; KEY_LEN] {
    let mut k = [0u32; KEY_LEN];
    let mut n = 0;
    let mut put = |v: u32| {
        k[n] = v;
        n += 1;
    };
    for c in camera.eye.iter().chain(&camera.target).chain(&camera.up) {
        put(c.to_bits());
    }
    put(camera.fovy_deg.to_bits());
    put(camera.width);
    put(camera.height);
    for c in light.direction.iter().chain(&light.colour) {
        put(c.to_bits());
    }
    put(light.intensity.to_bits());
    put(light.ambient.to_bits());
    put(ss as u32);
    if let Some(t) = table {
        put(1);
        for c in t.min.iter().chain(&t.max).chain(&[t.z]) {
            put(c.to_bits());
        }
        let m = &t.material;
        for c in &m.albedo {
            put(c.to_bits());
        }
        let (tag, seed) = match m.pattern {
            Pattern::Plain => (0, 0),
            Pattern::Qr { seed } => (1, seed),
            Pattern::Bubbles => (2, 0),
            Pattern::TowelFolds => (3, 0),
            Pattern::Wood => (4, 0),
        };
        put(tag);
        put(seed);
        put(m.specular.to_bits());
        put(m.shininess.to_bits());
        put(t.id as u32);
    }
    k
}

/// What of a frame depends only on the camera, light, table and
/// supersampling (constant over an episode), computed once for them: the
/// sample buffers with only the table drawn, the table's shading set-up,
/// and its albedo and highlight at every pixel centre.
#[derive(Debug, Default)]
struct Fixed {
    key: Option<[u32; KEY_LEN]>,
    depth: Vec<f32>,
    tri_of: Vec<u32>,
    table: Option<TableShade>,
    base: Vec<V3>,
    spec: Vec<f32>,
    /// The colour of each pixel wholly of unshadowed table, as the resolve
    /// would accumulate it.
    lit: Vec<V3>,
}

impl Fixed {
    /// Recomputes everything for a `w × h` image with `ss`² samples per pixel.
    fn build(
        &mut self,
        view: &View,
        lighting: &Lighting,
        table: Option<&Table>,
        (w, h, ss): (usize, usize, usize),
    ) {
        let (sw, sh) = (w * ss, h * ss);
        let mut depth = emptied(&mut self.depth);
        depth.resize(sw * sh, 0.0);
        let mut tri_of = emptied(&mut self.tri_of);
        tri_of.resize(sw * sh, NONE);
        let mut r = Raster {
            view: *view,
            sw,
            sh,
            depth,
            tri_of,
            verts: Vec::new(),
            tris: Vec::new(),
            proj: Vec::new(),
            shared_index: Some(TABLE_KEY),
        };
        // The table is rasterised for coverage and depth only; `TableShade`
        // colours it. Both its triangles write `TABLE_KEY`, so the resolve
        // sees one surface.
        self.table = table.map(|tb| {
            let (hx, hy) = (0.5 * (tb.max[0] - tb.min[0]), 0.5 * (tb.max[1] - tb.min[1]));
            let n = [0.0, 0.0, 1.0];
            let top = Mesh {
                positions: vec![
                    [-hx, -hy, 0.0],
                    [hx, -hy, 0.0],
                    [hx, hy, 0.0],
                    [-hx, hy, 0.0],
                ],
                normals: vec![n; 4],
                triangles: vec![[0, 1, 2], [0, 2, 3]],
            };
            let centre = [tb.min[0] + hx, tb.min[1] + hy, tb.z];
            let identity = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
            r.draw_mesh(&top, &identity, centre, u32::MAX);
            TableShade::new(tb, &r.view, lighting)
        });
        self.depth = r.depth;
        self.tri_of = r.tri_of;
        match &self.table {
            Some(t) => {
                t.fill_parts(w, h, ss, &mut self.base, &mut self.spec);
                self.lit.clear();
                self.lit
                    .extend(self.base.iter().zip(&self.spec).map(|(&b, &sp)| {
                        let c = t.colour(b, sp, 0.0);
                        // `TableShade::shade_run` adds with weight 1 to zero.
                        c.map(|v| 0.0 + 1.0 * v)
                    }));
            }
            None => {
                self.base.clear();
                self.spec.clear();
                self.lit.clear();
            }
        }
    }
}

impl Renderer {
    /// A renderer with no buffers yet (they grow on first use).
    pub fn new() -> Renderer {
        Renderer::default()
    }

    /// Renders one camera image of the scene; see [`render`].
    pub fn render(
        &mut self,
        camera: &Camera,
        light: &Light,
        table: Option<&Table>,
        items: &[DrawItem<'_>],
        opts: &RenderOptions,
    ) -> Frame {
        let (width, height) = (camera.width, camera.height);
        let (w, h) = (width as usize, height as usize);
        if w.saturating_mul(h) == 0 {
            return Frame {
                width,
                height,
                rgb: Vec::new(),
                ids: Vec::new(),
            };
        }
        let ss = opts.supersample.clamp(1, 4) as usize;
        let (sw, sh) = (w * ss, h * ss);
        let view = View::new(camera, ss as u32);
        let lighting = Lighting::new(light, view.eye);
        let table = table.filter(|t| {
            t.z.is_finite()
                && t.min.iter().chain(&t.max).all(|c| c.is_finite())
                && t.max[0] > t.min[0]
                && t.max[1] > t.min[1]
        });
        let key = fixed_key(camera, light, table, ss);
        if self.fixed.key != Some(key) {
            self.fixed.key = None;
            self.fixed.build(&view, &lighting, table, (w, h, ss));
            self.fixed.key = Some(key);
        }
        let fixed = &self.fixed;
        // Start from the table alone: items then win where strictly nearer.
        let mut depth = emptied(&mut self.depth);
        depth.extend_from_slice(&fixed.depth);
        let mut tri_of = emptied(&mut self.tri_of);
        tri_of.extend_from_slice(&fixed.tri_of);
        let mut r = Raster {
            view,
            sw,
            sh,
            depth,
            tri_of,
            verts: emptied(&mut self.verts),
            tris: emptied(&mut self.tris),
            proj: emptied(&mut self.proj),
            shared_index: None,
        };
        r.verts
            .reserve(items.iter().map(|i| i.mesh.positions.len()).sum::<usize>() + 64);
        r.tris
            .reserve(items.iter().map(|i| i.mesh.triangles.len()).sum::<usize>() / 2 + 8);
        // Shadows need a light that comes down onto the table, seen from above.
        let shadow_dir = match (opts.shadows, table, normalize(light.direction)) {
            (true, Some(tb), Some(d))
                if d[2] < -1e-3 && lighting.direct != [0.0; 3] && view.eye[2] > tb.z =>
            {
                Some(d)
            }
            _ => None,
        };
        let shadow_w = if shadow_dir.is_some() { sw } else { 0 };
        let mut shadow = Winding::new(shadow_w, sh, std::mem::take(&mut self.shadow));

        let mut info = Vec::with_capacity(items.len());
        for item in items {
            let t = item.pose.translation;
            let Some(rot) = quat_to_mat(item.pose.rotation).filter(|_| finite3(t)) else {
                continue;
            };
            let index = info.len() as u32;
            let base = r.verts.len();
            let (lo, hi) = r.draw_mesh(item.mesh, &rot, t, index);
            info.push(ItemInfo::new(&item.material, item.id, lo, hi));
            if let (Some(dir), Some(tb)) = (shadow_dir, table)
                && item.casts_shadow
            {
                r.cast_shadow(base, item.mesh, dir, tb.z, &mut shadow);
            }
        }
        // Table samples hold `TABLE_KEY`, above every item triangle.
        let table_first = r.tris.len() as u32;
        let table_shade = fixed.table.as_ref();
        shadow.finish();
        let frame = Resolve {
            r: &r,
            info: &info,
            light: &lighting,
            table: table_shade,
            base: &fixed.base,
            spec: &fixed.spec,
            lit: &fixed.lit,
            table_first,
            mask: &shadow.counts,
            ss,
        }
        .frame(w, h, opts);
        self.depth = r.depth;
        self.tri_of = r.tri_of;
        self.verts = r.verts;
        self.tris = r.tris;
        self.proj = r.proj;
        self.shadow = shadow.counts;
        frame
    }
}

/// Resolve key of a sample that sees the table (whichever of its triangles);
/// samples that see nothing have key [`NONE`], items their triangle index.
const TABLE_KEY: u32 = NONE - 1;

/// Per-pixel working space of [`Resolve::mixed`]: the distinct surfaces a
/// pixel's samples see.
struct Scratch {
    /// Distinct keys with their sample counts, first sample and id.
    keys: [u32; 16],
    count: [u32; 16],
    first: [u8; 16],
    ids: [u16; 16],
    /// Which distinct key each sample saw.
    which: [u8; 16],
}

/// A pixel's share of table to colour in the row's batch: pixel column, the
/// fraction of those table samples in shadow, and their weight in the pixel.
type TableShare = (u32, f32, f32);

/// Shading, filtering, encoding and noise: sample buffers → output frame.
struct Resolve<'a> {
    r: &'a Raster,
    info: &'a [ItemInfo],
    light: &'a Lighting,
    table: Option<&'a TableShade>,
    /// The table's albedo and highlight per pixel centre (row-major).
    base: &'a [V3],
    spec: &'a [f32],
    /// The colour of a pixel wholly of unshadowed table.
    lit: &'a [V3],
    /// Triangles from this index on are the table's.
    table_first: u32,
    /// Shadow winding numbers, non-zero in shadow (empty without shadows).
    mask: &'a [i16],
    ss: usize,
}

impl Resolve<'_> {
    /// What a sample sees: an item triangle, the table, or nothing.
    #[inline]
    fn key(&self, idx: usize) -> u32 {
        let t = self.r.tri_of[idx];
        if t != NONE && t >= self.table_first {
            TABLE_KEY
        } else {
            t
        }
    }

    /// How many of the pixel's samples lie in shadow (all of them table
    /// samples when the pixel is wholly table).
    #[inline]
    fn shadow_count(&self, corner: usize) -> u32 {
        if self.mask.is_empty() {
            return 0;
        }
        let (m, sw, ss) = (self.mask, self.r.sw, self.ss);
        (0..ss)
            .map(|sy| {
                m[corner + sy * sw..corner + sy * sw + ss]
                    .iter()
                    .map(|&c| (c != 0) as u32)
                    .sum::<u32>()
            })
            .sum()
    }

    #[inline]
    fn id(&self, key: u32) -> u16 {
        if key == NONE {
            NO_ID
        } else if key == TABLE_KEY {
            self.table.map_or(NO_ID, |t| t.info.id)
        } else {
            self.info[self.r.tris[key as usize].item as usize].id
        }
    }

    fn frame(&self, w: usize, h: usize, opts: &RenderOptions) -> Frame {
        let (ss, sw) = (self.ss, self.r.sw);
        let background = opts.background.map(|c| if c.is_finite() { c } else { 0.0 });
        let inv_n = 1.0 / (ss * ss) as f32;
        let mut row_lin = vec![0.0f32; w * 3];
        let mut rgb = vec![0u8; w * h * 3];
        let mut noise = Noise::new(opts);
        let mut ids = vec![NO_ID; w * h];
        let mut scratch = Scratch {
            keys: [0; 16],
            count: [0; 16],
            first: [0; 16],
            ids: [0; 16],
            which: [0; 16],
        };
        // The table parts of a row, coloured together afterwards in one
        // tight (vectorised) loop at the pixel centres.
        let mut table_run: Vec<TableShare> = Vec::with_capacity(2 * w);
        let half = 0.5 * ss as f32;
        for py in 0..h {
            table_run.clear();
            row_lin.fill(0.0);
            for px in 0..w {
                let corner = py * ss * sw + px * ss;
                let out = py * w + px;
                // Most pixels see one surface with all their samples: shade
                // those once, at the pixel centre.
                let c = match self.uniform(corner) {
                    Some(NONE) => background,
                    Some(t) if t < self.table_first => {
                        ids[out] = self.info[self.r.tris[t as usize].item as usize].id;
                        let (x, y) = ((px * ss) as f32 + half, (py * ss) as f32 + half);
                        self.r.shade(t, x, y, self.info, self.light)
                    }
                    Some(_) if self.table.is_some() => {
                        ids[out] = self.table.map_or(NO_ID, |t| t.info.id);
                        let shadowed = self.shadow_count(corner);
                        match self.lit.get(out) {
                            Some(&c) if shadowed == 0 => c,
                            _ => {
                                table_run.push((px as u32, shadowed as f32 * inv_n, 1.0));
                                continue;
                            }
                        }
                    }
                    _ => self.mixed(
                        px,
                        py,
                        corner,
                        &mut ids[out],
                        &mut scratch,
                        &mut table_run,
                        background,
                        inv_n,
                    ),
                };
                row_lin[3 * px..3 * px + 3].copy_from_slice(&c);
            }
            if let Some(t) = self.table {
                let row = py * w..(py + 1) * w;
                if let (Some(b), Some(sp)) = (self.base.get(row.clone()), self.spec.get(row)) {
                    t.shade_run(b, sp, &table_run, &mut row_lin);
                }
            }
            noise.encode(&row_lin, &mut rgb[py * w * 3..(py + 1) * w * 3]);
        }
        Frame {
            width: w as u32,
            height: h as u32,
            rgb,
            ids,
        }
    }

    /// The triangle (or [`NONE`]) seen by every sample of the pixel whose
    /// first sample is `corner`, if they all see the same.
    #[inline]
    fn uniform(&self, corner: usize) -> Option<u32> {
        let (t, sw) = (&self.r.tri_of, self.r.sw);
        let t0 = t[corner];
        let same = if self.ss == 2 {
            t[corner + 1] == t0 && t[corner + sw] == t0 && t[corner + sw + 1] == t0
        } else {
            (0..self.ss).all(|sy| {
                t[corner + sy * sw..corner + sy * sw + self.ss]
                    .iter()
                    .all(|&x| x == t0)
            })
        };
        same.then_some(t0)
    }

    /// A pixel whose samples see different surfaces: the box-filtered colour of its item and background samples,
    /// with its table share queued in `run`; its id is written to `id`.
    /// Each distinct item triangle is shaded once, at the first of its
    /// samples (so inside it).
    #[allow(clippy::too_many_arguments)]
    fn mixed(
        &self,
        px: usize,
        py: usize,
        corner: usize,
        id: &mut u16,
        s: &mut Scratch,
        run: &mut Vec<TableShare>,
        background: V3,
        inv_n: f32,
    ) -> V3 {
        let (ss, sw) = (self.ss, self.r.sw);
        let mut nd = 0;
        let mut shadowed = 0;
        for (k, (sy, sx)) in (0..ss)
            .flat_map(|sy| (0..ss).map(move |sx| (sy, sx)))
            .enumerate()
        {
            let idx = corner + sy * sw + sx;
            let key = self.key(idx);
            if key == TABLE_KEY {
                shadowed += self.mask.get(idx).is_some_and(|&c| c != 0) as u32;
            }
            let j = match s.keys[..nd].iter().position(|&d| d == key) {
                Some(j) => j,
                None => {
                    s.keys[nd] = key;
                    s.count[nd] = 0;
                    s.first[nd] = k as u8;
                    nd += 1;
                    nd - 1
                }
            };
            s.count[j] += 1;
            s.which[k] = j as u8;
        }
        let mut acc = [0.0f32; 3];
        for j in 0..nd {
            let key = s.keys[j];
            let weight = s.count[j] as f32 * inv_n;
            s.ids[j] = self.id(key);
            let c = if key == NONE {
                background
            } else if key == TABLE_KEY {
                run.push((px as u32, shadowed as f32 / s.count[j] as f32, weight));
                continue;
            } else {
                let k = s.first[j] as usize;
                let (x, y) = (
                    (px * ss + k % ss) as f32 + 0.5,
                    (py * ss + k / ss) as f32 + 0.5,
                );
                self.r.shade(key, x, y, self.info, self.light)
            };
            acc = add(acc, scale(c, weight));
        }
        *id = self.centre_id(corner, s);
        acc
    }

    /// The id at the pixel centre: the centre sample for odd supersampling,
    /// else the majority of the four central samples, ties to the nearest.
    fn centre_id(&self, corner: usize, s: &Scratch) -> u16 {
        let (ss, sw) = (self.ss, self.r.sw);
        let c = ss / 2;
        let id_of = |k: usize| s.ids[s.which[k] as usize];
        if ss % 2 == 1 {
            return id_of(c * ss + c);
        }
        let at = |sy: usize, sx: usize| (id_of(sy * ss + sx), self.r.depth[corner + sy * sw + sx]);
        let cand = [at(c - 1, c - 1), at(c - 1, c), at(c, c - 1), at(c, c)];
        let votes = |id: u16| cand.iter().filter(|c| c.0 == id).count();
        let mut best = cand[0];
        let mut best_votes = votes(best.0);
        for &c in &cand[1..] {
            let v = votes(c.0);
            if v > best_votes || (v == best_votes && c.1 > best.1) {
                best = c;
                best_votes = v;
            }
        }
        best.0
    }
}

/// Linear RGB → sRGB 8-bit with sensor noise: one stream of deviates from
/// the seed, consumed channel by channel, row by row.
struct Noise {
    std: f32,
    rng: SplitMix,
}

impl Noise {
    fn new(opts: &RenderOptions) -> Noise {
        let std = if opts.noise_std.is_finite() && opts.noise_std > 0.0 {
            opts.noise_std
        } else {
            0.0
        };
        Noise {
            std,
            rng: SplitMix(opts.noise_seed),
        }
    }

    fn encode(&mut self, lin: &[f32], out: &mut [u8]) {
        // Clamp, then round to nearest (ties to even) by the float-bits
        // trick: exact, and unlike a saturating cast it vectorises. NaN
        // clamps to 0.
        #[inline(always)]
        #[allow(clippy::manual_clamp)] // `clamp` would keep NaN; max/min map it to 0.
        fn quantise(v: f32) -> u8 {
            ((v.max(0.0).min(255.0) + 12_582_912.0).to_bits() & 0xff) as u8
        }
        if self.std == 0.0 {
            for (o, &v) in out.iter_mut().zip(lin) {
                *o = quantise(encode(v));
            }
            return;
        }
        // The generator is inherently sequential: draw a block of deviates
        // first, so the encoding loop over the block is free to vectorise.
        const BLOCK: usize = 64;
        let mut z = [0.0f32; BLOCK];
        for (out, inp) in out.chunks_mut(BLOCK).zip(lin.chunks(BLOCK)) {
            for p in z.chunks_exact_mut(2).take(inp.len().div_ceil(2)) {
                let (a, b) = self.rng.normal_pair();
                p[0] = self.std * a;
                p[1] = self.std * b;
            }
            for ((o, &v), &n) in out.iter_mut().zip(inp).zip(&z) {
                *o = quantise(encode(v) + n);
            }
        }
    }
}
