//! The table top, shaded analytically rather than from triangles.

use super::clip::View;
use super::math::{V3, add, dot, mul, scale, sub};
use super::raster::ItemInfo;
use super::shade::{self, Lighting, albedo};
use super::{Pattern, Table};

/// A pixel's share of table to colour in the row's batch: pixel column, the
/// fraction of those table samples in shadow, and their weight in the pixel.
pub(super) type TableShare = (u32, f32, f32);

/// The table top shaded analytically: the ray through a sample meets the
/// plane, so no triangle data is needed, and the normal and diffuse term are
/// constants of the frame.
#[derive(Debug, Clone)]
pub(super) struct TableShade {
    pub(super) info: ItemInfo,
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
    pub(super) fn new(tb: &Table, view: &View, light: &Lighting) -> TableShade {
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
    pub(super) fn colour(&self, base: V3, sp: f32, shadow: f32) -> V3 {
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
    pub(super) fn fill_parts(
        &self,
        w: usize,
        h: usize,
        ss: usize,
        base: &mut Vec<V3>,
        spec: &mut Vec<f32>,
    ) {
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
    pub(super) fn shade_run(&self, base: &[V3], spec: &[f32], run: &[TableShare], out: &mut [f32]) {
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
