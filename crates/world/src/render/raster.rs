//! The rasteriser: an item's vertices transformed into the frame once, its
//! front faces clipped and rasterised into the sample buffers (nearest
//! `1/depth`, and the triangle each sample sees), the shadow it casts on the
//! table, and the shading of a triangle at a sample.

use super::clip::{self, FAR, INVALID, Setup, View, Winding};
use super::math::{M3, V3, add, cross, dot, finite3, mat_vec, mul, normalize, scale, sub};
use super::shade::{self, Lighting, albedo};
use super::{Material, Mesh, Pattern};

/// `tri_of` value of a sample where nothing was drawn.
pub(super) const NONE: u32 = u32::MAX;

/// Specular terms below this fraction of the light are not computed.
const SPECULAR_FLOOR: f32 = 1e-4;

/// A vertex of the frame, transformed once: what shading interpolates.
#[derive(Debug, Clone, Copy)]
pub(super) struct SVert {
    world: V3,
    local: V3,
    /// World-space normal, not necessarily unit.
    normal: V3,
}

/// A rasterised triangle, kept for shading the samples it won.
#[derive(Debug, Clone, Copy)]
pub(super) struct TriRec {
    /// Indices into the frame's vertices.
    v: [u32; 3],
    /// Index into the frame's item table.
    pub(super) item: u32,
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
pub(super) struct ItemInfo {
    pub(super) material: Material,
    pub(super) id: u16,
    /// Local bounding-box centre and half extents: QR and bubble patterns map
    /// onto the box's faces.
    pub(super) centre: V3,
    pub(super) half: V3,
    /// Sanitised specular strength and exponent.
    pub(super) ks: f32,
    pub(super) shininess: f32,
    /// Square of the `n·h` below which the highlight is under [`SPECULAR_FLOOR`].
    pub(super) cut2: f32,
}

impl ItemInfo {
    pub(super) fn new(material: &Material, id: u16, lo: V3, hi: V3) -> ItemInfo {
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
pub(super) struct Proj {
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
            match clip::snap(s) {
                Some(f) => fixed = f,
                // Keep it off the fast path; clipping sorts it out.
                None => code |= INVALID,
            }
        }
        Proj { code, fixed, s }
    }
}

/// The sample buffers and what is drawn into them.
pub(super) struct Raster {
    pub(super) view: View,
    pub(super) sw: usize,
    pub(super) sh: usize,
    /// `1/depth` of the nearest surface per sample; 0 is empty.
    pub(super) depth: Vec<f32>,
    /// Index into `tris` of the surface seen by each sample.
    pub(super) tri_of: Vec<u32>,
    pub(super) verts: Vec<SVert>,
    pub(super) tris: Vec<TriRec>,
    pub(super) proj: Vec<Proj>,
    /// When set, every triangle drawn writes this index and keeps no record
    /// (the table: one surface, shaded analytically, so its two triangles
    /// must not look like an edge to the resolve).
    pub(super) shared_index: Option<u32>,
}

impl Raster {
    /// Transforms an item's vertices into the frame and rasterises its
    /// front faces. Returns the local bounding box of its finite vertices.
    pub(super) fn draw_mesh(&mut self, mesh: &Mesh, rot: &M3, t: V3, item: u32) -> (V3, V3) {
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
            let Some(f) = clip::snap(scr[k]) else {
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
    pub(super) fn cast_shadow(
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
            match clip::snap(self.view.project(out[k])) {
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
    pub(super) fn shade(
        &self,
        tri: u32,
        x: f32,
        y: f32,
        info: &[ItemInfo],
        light: &Lighting,
    ) -> V3 {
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
