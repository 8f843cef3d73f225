//! Projection, clipping and the fixed-point triangle set-up under the
//! rasteriser (`raster`).
//!
//! Coverage uses integer edge functions on vertices snapped to 1/256 of a
//! sample with the top-left fill rule, so triangles sharing an edge neither
//! overlap nor leave cracks. Triangles are clipped in view space against the
//! near plane and a guard band a few screens wide, which bounds every integer
//! that the edge functions see.

use super::Camera;
use super::math::{V3, cross, dot, finite3, normalize, sub};

/// Near plane distance in metres.
pub(crate) const NEAR: f32 = 0.01;
/// Far plane distance in metres: triangles wholly beyond it are dropped.
pub(crate) const FAR: f32 = 10.0;
/// The guard band spans this many half-screens either side of the centre.
const GUARD: f32 = 4.0;
/// Sub-sample precision of the snapped vertex coordinates.
const SUB_BITS: u32 = 8;
const SUB: i64 = 1 << SUB_BITS;
const SUBF: f32 = SUB as f32;

/// Outcode bit of a vertex that is not finite: triangles using it are skipped.
pub(crate) const INVALID: u8 = 0x80;

/// The camera, expressed for a sample grid of `sw × sh`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct View {
    pub eye: V3,
    right: V3,
    up: V3,
    fwd: V3,
    focal: f32,
    cx: f32,
    cy: f32,
    /// `focal / (GUARD · cx)`: a view-space point is inside the guard band
    /// when `|x · gx| ≤ w`.
    gx: f32,
    gy: f32,
}

impl View {
    /// `scale` multiplies the camera's pixel grid (the supersampling factor).
    pub fn new(camera: &Camera, scale: u32) -> View {
        let w = camera.width as f32 * scale as f32;
        let h = camera.height as f32 * scale as f32;
        let eye = if finite3(camera.eye) {
            camera.eye
        } else {
            [0.0; 3]
        };
        let target = if finite3(camera.target) {
            camera.target
        } else {
            [0.0; 3]
        };
        // A degenerate camera looks straight down rather than failing.
        let fwd = normalize(sub(target, eye)).unwrap_or([0.0, 0.0, -1.0]);
        // An up hint parallel to the view direction (a top-down camera with
        // up = Z) falls back to world +Y, then +X, as the image's up.
        let right = [camera.up, [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]
            .into_iter()
            .filter(|u| finite3(*u))
            .find_map(|u| {
                let r = cross(fwd, u);
                if dot(r, r) > 1e-8 { normalize(r) } else { None }
            })
            .unwrap_or([1.0, 0.0, 0.0]);
        let up = cross(right, fwd);
        let fov = if camera.fovy_deg.is_finite() {
            camera.fovy_deg.clamp(1.0, 179.0)
        } else {
            60.0
        };
        let focal = 0.5 * h / (0.5 * fov.to_radians()).tan();
        let (cx, cy) = (0.5 * w, 0.5 * h);
        View {
            eye,
            right,
            up,
            fwd,
            focal,
            cx,
            cy,
            gx: focal / (GUARD * cx.max(0.5)),
            gy: focal / (GUARD * cy.max(0.5)),
        }
    }

    /// World → view: `[right, up, forward depth]`.
    #[inline]
    pub fn world_to_view(&self, p: V3) -> V3 {
        let d = sub(p, self.eye);
        [dot(d, self.right), dot(d, self.up), dot(d, self.fwd)]
    }

    /// The ray through sample-grid point `(x, y)` is `d00 + x·dx + y·dy`
    /// (unnormalised, unit depth along the view axis): returns
    /// `[d00, dx, dy]`.
    pub fn ray_basis(&self) -> [V3; 3] {
        let inv_f = 1.0 / self.focal;
        let d00 = [0, 1, 2]
            .map(|k| self.fwd[k] - self.right[k] * self.cx * inv_f + self.up[k] * self.cy * inv_f);
        [
            d00,
            self.right.map(|c| c * inv_f),
            self.up.map(|c| -c * inv_f),
        ]
    }

    /// Which clip planes a view-space point is outside of.
    #[inline]
    pub fn outcode(&self, v: V3) -> u8 {
        if !finite3(v) {
            return INVALID;
        }
        let w = v[2];
        let (x, y) = (v[0] * self.gx, v[1] * self.gy);
        (w < NEAR) as u8
            | ((x < -w) as u8) << 1
            | ((x > w) as u8) << 2
            | ((y < -w) as u8) << 3
            | ((y > w) as u8) << 4
    }

    /// View space → sample-grid coordinates `[x, y (down), 1/depth]`.
    #[inline]
    pub fn project(&self, v: V3) -> [f32; 3] {
        let iw = 1.0 / v[2];
        [
            self.cx + self.focal * v[0] * iw,
            self.cy - self.focal * v[1] * iw,
            iw,
        ]
    }

    /// Signed distances of `v` to the five clip planes (inside ≥ 0).
    fn plane_dist(&self, v: &[f32], plane: usize) -> f32 {
        let w = v[2];
        match plane {
            0 => w - NEAR,
            1 => w + v[0] * self.gx,
            2 => w - v[0] * self.gx,
            3 => w + v[1] * self.gy,
            _ => w - v[1] * self.gy,
        }
    }

    /// Clips a triangle given as vertex records whose first three components
    /// are view-space coordinates (the rest are attributes, interpolated along
    /// with them) against the near plane and the guard band. Writes the convex
    /// result to `out` and returns its vertex count (0, or 3 to 8).
    pub fn clip<const N: usize>(&self, tri: [[f32; N]; 3], out: &mut [[f32; N]; 9]) -> usize {
        let mut a = [[0.0f32; N]; 9];
        a[..3].copy_from_slice(&tri);
        let mut n = 3;
        for plane in 0..5 {
            let mut m = 0;
            for i in 0..n {
                let (p, q) = (a[i], a[(i + 1) % n]);
                let (dp, dq) = (self.plane_dist(&p, plane), self.plane_dist(&q, plane));
                if dp >= 0.0 {
                    out[m] = p;
                    m += 1;
                }
                if (dp >= 0.0) != (dq >= 0.0) && m < 9 {
                    let t = dp / (dp - dq);
                    let mut r = [0.0f32; N];
                    for k in 0..N {
                        r[k] = p[k] + (q[k] - p[k]) * t;
                    }
                    out[m] = r;
                    m += 1;
                }
                if m >= 9 {
                    break;
                }
            }
            n = m;
            if n < 3 {
                return 0;
            }
            a = *out;
        }
        // Rounding may leave a vertex a hair in front of the near plane.
        for v in out[..n].iter_mut() {
            v[2] = v[2].max(NEAR * 0.5);
        }
        n
    }
}

/// A triangle set up for scanning: bounding box in samples and integer edge
/// functions at its first sample, with per-sample steps.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Setup {
    pub x0: usize,
    pub x1: usize,
    pub y0: usize,
    pub y1: usize,
    /// Edge functions (bias for the fill rule folded in) at sample `(x0, y0)`.
    e: [i64; 3],
    dx: [i64; 3],
    dy: [i64; 3],
}

/// Snaps a sample-grid position to the fixed-point grid; `None` when it is
/// not finite or absurdly far out (callers clip to the guard band first, so
/// only a NaN or a wildly imprecise clip result gets here).
#[inline]
pub(crate) fn snap(p: [f32; 3]) -> Option<[i32; 2]> {
    const LIMIT: f32 = (1 << 20) as f32;
    if !(p[0].abs() < LIMIT && p[1].abs() < LIMIT) {
        return None;
    }
    // Round half away from zero with a cast: `f32::round` is a libm call on
    // baseline x86-64. Shared vertices snap identically, which is what keeps
    // neighbouring triangles watertight.
    let r = |x: f32| {
        let v = x * SUBF;
        (v + 0.5f32.copysign(v)) as i32
    };
    Some([r(p[0]), r(p[1])])
}

#[inline]
fn top_left(a: [i64; 2], b: [i64; 2]) -> bool {
    (a[1] == b[1] && b[0] > a[0]) || b[1] < a[1]
}

impl Setup {
    /// `v` are snapped sample-grid positions (see [`snap`]) of a triangle
    /// facing the camera: counter-clockwise in the world seen from the eye,
    /// which is a negative area on the y-down sample grid. `None` for back
    /// faces, no area, or no sample centre covered. Vertices 1 and 2 are
    /// swapped internally to make the area positive.
    #[inline(always)]
    pub fn new(v: [[i32; 2]; 3], sw: usize, sh: usize) -> Option<Setup> {
        let mut v = v.map(|p| [p[0] as i64, p[1] as i64]);
        let orient = |a: [i64; 2], b: [i64; 2], c: [i64; 2]| {
            (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        };
        // Back faces (half of all) go first, before any other work.
        if orient(v[0], v[1], v[2]) >= 0 {
            return None;
        }
        // The edge functions below assume a positive area.
        v.swap(1, 2);
        let half = SUB / 2;
        let min_x = v[0][0].min(v[1][0]).min(v[2][0]);
        let max_x = v[0][0].max(v[1][0]).max(v[2][0]);
        let min_y = v[0][1].min(v[1][1]).min(v[2][1]);
        let max_y = v[0][1].max(v[1][1]).max(v[2][1]);
        // Sample i has its centre at i·SUB + SUB/2. Small triangles often fall
        // between sample centres: reject them before any edge set-up.
        let first = |m: i64| (m - half + SUB - 1) >> SUB_BITS;
        let last = |m: i64| (m - half) >> SUB_BITS;
        let x0 = first(min_x).max(0);
        let y0 = first(min_y).max(0);
        let x1 = last(max_x).min(sw as i64 - 1);
        let y1 = last(max_y).min(sh as i64 - 1);
        if x0 > x1 || y0 > y1 {
            return None;
        }
        let start = [x0 * SUB + half, y0 * SUB + half];
        let mut e = [0i64; 3];
        let mut dx = [0i64; 3];
        let mut dy = [0i64; 3];
        for i in 0..3 {
            // Edge i is opposite vertex i.
            let (a, b) = (v[(i + 1) % 3], v[(i + 2) % 3]);
            let bias = if top_left(a, b) { 0 } else { -1 };
            e[i] = orient(a, b, start) + bias;
            dx[i] = (a[1] - b[1]) * SUB;
            dy[i] = (b[0] - a[0]) * SUB;
        }
        Some(Setup {
            x0: x0 as usize,
            x1: x1 as usize,
            y0: y0 as usize,
            y1: y1 as usize,
            e,
            dx,
            dy,
        })
    }

    /// Calls `f(y, xa, xb, e)` for each sample row `y` with the column range
    /// `xa..=xb` that may hold covered samples and the edge values `e` at
    /// `(xa, y)`. Wide triangles get each row's range narrowed to the edges'
    /// crossings (tracked in floating point, with a sample of slack either
    /// side); callers still test every sample exactly, so the narrowing only
    /// saves work and never changes coverage.
    #[inline]
    fn for_each_span(&self, mut f: impl FnMut(usize, usize, usize, [i64; 3])) {
        let width = (self.x1 - self.x0) as i64;
        let mut e_row = self.e;
        if width < 8 {
            for y in self.y0..=self.y1 {
                f(y, self.x0, self.x1, e_row);
                for (e, d) in e_row.iter_mut().zip(self.dy) {
                    *e += d;
                }
            }
            return;
        }
        let mut cross = [0.0f64; 3];
        let mut slope = [0.0f64; 3];
        for k in 0..3 {
            if self.dx[k] != 0 {
                let inv = 1.0 / self.dx[k] as f64;
                cross[k] = -(self.e[k] as f64) * inv;
                slope[k] = -(self.dy[k] as f64) * inv;
            }
        }
        for y in self.y0..=self.y1 {
            let (mut lo, mut hi, mut empty) = (0i64, width, false);
            for k in 0..3 {
                if self.dx[k] > 0 {
                    lo = lo.max(cross[k] as i64 - 1);
                } else if self.dx[k] < 0 {
                    hi = hi.min(cross[k] as i64 + 2);
                } else {
                    empty |= e_row[k] < 0;
                }
                cross[k] += slope[k];
            }
            if !empty && lo <= hi {
                let e = [0, 1, 2].map(|k| e_row[k] + self.dx[k] * lo);
                f(y, self.x0 + lo as usize, self.x0 + hi as usize, e);
            }
            for (e, d) in e_row.iter_mut().zip(self.dy) {
                *e += d;
            }
        }
    }

    /// Depth-tested write of `tri` into the sample buffers. `z` is `1/depth`
    /// at sample `(x0, y0)` with its per-sample steps; larger is nearer.
    /// Returns whether any sample was written.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    pub fn fill_depth(
        &self,
        sw: usize,
        z: f32,
        dzdx: f32,
        dzdy: f32,
        depth: &mut [f32],
        ids: &mut [u32],
        tri: u32,
    ) -> bool {
        let mut wrote = false;
        let (x0, y0) = (self.x0, self.y0);
        let dx = self.dx;
        self.for_each_span(|y, xa, xb, [mut e0, mut e1, mut e2]| {
            let row = y * sw;
            let (lo, hi) = (row + xa, row + xb + 1);
            let (Some(zr), Some(ir)) = (depth.get_mut(lo..hi), ids.get_mut(lo..hi)) else {
                return;
            };
            let mut zz = z + dzdy * (y - y0) as f32 + dzdx * (xa - x0) as f32;
            for (zs, is) in zr.iter_mut().zip(ir.iter_mut()) {
                if (e0 | e1 | e2) >= 0 && zz > *zs {
                    *zs = zz;
                    *is = tri;
                    wrote = true;
                }
                e0 += dx[0];
                e1 += dx[1];
                e2 += dx[2];
                zz += dzdx;
            }
        });
        wrote
    }
}

/// Shadow coverage as winding numbers: every polygon added contributes the
/// same sign inside itself, so the union of all of them is where the sum is
/// non-zero. Each polygon costs one walk down its edges (a ±1 per sample
/// row at the crossing) instead of a scan of its bounding box, and an edge
/// shared by two polygons cancels exactly: both compute it from the same
/// canonically ordered endpoints.
#[derive(Debug)]
pub(crate) struct Winding {
    sw: usize,
    sh: usize,
    /// Per sample: crossings until [`Winding::finish`], winding numbers after.
    pub counts: Vec<i16>,
    /// Rows touched so far, `first..last`.
    rows: (usize, usize),
}

impl Winding {
    /// `counts` is recycled storage (any contents).
    pub fn new(sw: usize, sh: usize, mut counts: Vec<i16>) -> Winding {
        counts.clear();
        counts.resize(sw * sh, 0);
        Winding {
            sw,
            sh,
            counts,
            rows: (sh, 0),
        }
    }

    /// Adds the closed polygon `v` (snapped sample-grid positions). Callers
    /// add polygons of one orientation only.
    pub fn add_polygon(&mut self, v: &[[i32; 2]]) {
        if let Some(&last) = v.last() {
            let mut prev = last;
            for &p in v {
                self.add_edge(prev, p);
                prev = p;
            }
        }
    }

    fn add_edge(&mut self, a: [i32; 2], b: [i32; 2]) {
        let (p, q, dir) = match a[1].cmp(&b[1]) {
            std::cmp::Ordering::Less => (a, b, 1i16),
            std::cmp::Ordering::Greater => (b, a, -1i16),
            std::cmp::Ordering::Equal => return,
        };
        let (p, q) = ([p[0] as i64, p[1] as i64], [q[0] as i64, q[1] as i64]);
        let half = SUB / 2;
        // Sample rows whose centres lie in [p.y, q.y): half-open, so a vertex
        // shared by two edges of a boundary is crossed once.
        let j0 = ((p[1] - half + SUB - 1) >> SUB_BITS).max(0) as usize;
        let j1 = ((q[1] - half + SUB - 1) >> SUB_BITS).clamp(0, self.sh as i64) as usize;
        if j0 >= j1 {
            return;
        }
        self.rows = (self.rows.0.min(j0), self.rows.1.max(j1));
        // The crossing's x in 1/2^16 of a fixed-point unit, stepped by an
        // exact integer per row: no division or float in the row loop.
        const FRAC: u32 = 16;
        // A float division: a 64-bit integer one costs several times more,
        // and this is just as deterministic.
        let step = (((q[0] - p[0]) << FRAC) as f64 / (q[1] - p[1]) as f64) as i64;
        let yc0 = j0 as i64 * SUB + half;
        let mut x = (p[0] << FRAC) + (yc0 - p[1]) * step;
        // First sample whose centre is at or right of the crossing:
        // ceil((x − SUB/2) / SUB).
        let bias = ((SUB << FRAC) - 1) - (half << FRAC);
        let shift = SUB_BITS + FRAC;
        let sw = self.sw as i64;
        for j in j0..j1 {
            let i = (x + bias) >> shift;
            if i < sw {
                let k = j * self.sw + i.max(0) as usize;
                self.counts[k] = self.counts[k].wrapping_add(dir);
            }
            x += step * SUB;
        }
    }

    /// Turns the per-row crossings into winding numbers.
    pub fn finish(&mut self) {
        for j in self.rows.0..self.rows.1 {
            let mut acc = 0i16;
            for c in &mut self.counts[j * self.sw..(j + 1) * self.sw] {
                acc = acc.wrapping_add(*c);
                *c = acc;
            }
        }
    }
}
