//! Surface patterns, lighting and sRGB encoding.
//!
//! Everything here is plain arithmetic on its inputs (no libm transcendental
//! calls in the per-pixel paths), which keeps it fast and the output
//! bit-for-bit reproducible.

use super::math::{V3, add, dot, floor_i, normalize, round_f, scale, sub};
use super::{Light, Material, Pattern};

/// A light prepared for shading: sanitised and pre-multiplied.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Lighting {
    /// Unit vector toward the light.
    pub to_light: V3,
    /// Light tint × ambient intensity.
    pub ambient: V3,
    /// Light tint × directional intensity.
    pub direct: V3,
    pub eye: V3,
}

fn nonneg(x: f32) -> f32 {
    if x > 0.0 && x.is_finite() { x } else { 0.0 }
}

impl Lighting {
    pub fn new(light: &Light, eye: V3) -> Lighting {
        let colour = light.colour.map(nonneg);
        // A light with no usable direction contributes ambient only.
        let (to_light, intensity) = match normalize(light.direction) {
            Some(d) => (scale(d, -1.0), nonneg(light.intensity)),
            None => ([0.0, 0.0, 1.0], 0.0),
        };
        Lighting {
            to_light,
            ambient: scale(colour, nonneg(light.ambient)),
            direct: scale(colour, intensity),
            eye,
        }
    }

    /// The Blinn-Phong factor `(n·h)^shininess` at `world` for unit normal
    /// `n`, or 0 when `(n·h)² < cut2` (too faint to matter: skips the power).
    #[inline]
    pub fn specular(&self, n: V3, world: V3, cut2: f32, shininess: f32) -> f32 {
        let e = sub(self.eye, world);
        let d2 = dot(e, e);
        if d2.is_nan() || d2 <= 0.0 {
            return 0.0;
        }
        let h = add(self.to_light, scale(e, 1.0 / d2.sqrt()));
        let nh = dot(n, h);
        if nh.is_nan() || nh <= 0.0 {
            return 0.0;
        }
        let hh = dot(h, h);
        if nh * nh < cut2 * hh {
            return 0.0;
        }
        pow_unit(nh / hh.sqrt(), shininess)
    }
}

/// `t^s` for `t ≤ 1`, `s ≥ 1` (0 for `t ≤ 0` or NaN), to about 1e-4
/// relative, from float bits and short series: deterministic everywhere and
/// far cheaper than `powf`. Branch-free (selects only), so loops over it
/// vectorise.
#[inline(always)]
pub(crate) fn pow_unit(t: f32, s: f32) -> f32 {
    let valid = t > 0.0;
    let t = if valid { t.min(1.0) } else { 1.0 };
    // log2 t = exponent + log2 m, m ∈ [√½, √2), via ln m = 2·atanh((m−1)/(m+1)).
    let bits = t.to_bits();
    let e0 = ((bits >> 23) & 0xff) as i32 - 127;
    let m0 = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    let big = m0 > std::f32::consts::SQRT_2;
    let m = if big { 0.5 * m0 } else { m0 };
    let e = e0 + big as i32;
    let a = (m - 1.0) / (m + 1.0);
    let a2 = a * a;
    let ln_m = 2.0 * a * (1.0 + a2 * (1.0 / 3.0 + a2 * 0.2));
    let y = s * (e as f32 + ln_m * std::f32::consts::LOG2_E);
    let in_range = valid && y >= -126.0;
    // 2^y = 2^i · e^(f·ln 2), |f| ≤ ½.
    let yc = if in_range { y } else { 0.0 };
    let i = round_f(yc);
    let f = (yc - i) * std::f32::consts::LN_2;
    let p = 1.0 + f * (1.0 + f * (0.5 + f * (1.0 / 6.0 + f * (1.0 / 24.0 + f * (1.0 / 120.0)))));
    let r = p * f32::from_bits(((i as i32 + 127) as u32) << 23);
    if in_range { r } else { 0.0 }
}

/// lowbias32 integer hash.
#[inline]
fn hash32(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb_352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846c_a68b);
    x ^= x >> 16;
    x
}

#[inline]
fn hash3(a: i32, b: i32, c: u32) -> u32 {
    hash32((a as u32) ^ hash32((b as u32) ^ hash32(c)))
}

#[inline(always)]
fn unit(h: u32) -> f32 {
    // Through i32: the value fits, and signed conversion vectorises.
    ((h >> 8) as i32) as f32 * (1.0 / 16_777_216.0)
}

/// A periodic bump shaped like `0.5 + 0.5·cos(2πx)`: 1 at integers, 0 halfway.
#[inline(always)]
fn wave(x: f32) -> f32 {
    let d = 1.0 - 2.0 * (x - round_f(x)).abs();
    d * d * (3.0 - 2.0 * d)
}

/// The face of the object's bounding box nearest the point, as
/// `(face index 0..6, u, v)` with `u, v` the other two local coordinates.
#[inline]
fn face(p: V3, half: V3) -> (u32, f32, f32, f32, f32) {
    let r = [
        p[0].abs() / half[0],
        p[1].abs() / half[1],
        p[2].abs() / half[2],
    ];
    let axis = if r[0] >= r[1] && r[0] >= r[2] {
        0
    } else if r[1] >= r[2] {
        1
    } else {
        2
    };
    let (a, b) = ((axis + 1) % 3, (axis + 2) % 3);
    let f = 2 * axis as u32 + (p[axis] >= 0.0) as u32;
    (f, p[a], p[b], half[a], half[b])
}

/// Cells across a QR face (the border adds one more on each side).
const QR_CELLS: i32 = 8;
/// Centre-to-centre spacing of bubbles, metres.
const BUBBLE_PITCH: f32 = 0.016;
/// Period of the towel's darkening folds, metres.
const TOWEL_FOLD: f32 = 0.03;
/// Period of the towel's weave, metres.
const TOWEL_WEAVE: f32 = 0.003;
/// Width of the table's planks, metres.
const PLANK: f32 = 0.11;

/// Surface colour (linear RGB) of `m` at the object-local point `p`; `half` is
/// the object's bounding-box half extents (the QR code spans each face).
pub(crate) fn albedo(m: &Material, p: V3, half: V3) -> V3 {
    let a = m.albedo;
    match m.pattern {
        Pattern::Plain => a,
        Pattern::Qr { seed } => scale(a, qr(p, half, seed)),
        Pattern::Bubbles => scale(a, bubbles(p, half)),
        Pattern::TowelFolds => {
            let fold = wave(p[0] / TOWEL_FOLD);
            let weave = wave(p[0] / TOWEL_WEAVE) + wave(p[1] / TOWEL_WEAVE);
            scale(a, (1.0 - 0.28 * fold) * (0.92 + 0.05 * weave))
        }
        Pattern::Wood => wood(a, p[0], p[1]),
    }
}

/// 1 for light cells and the border, near 0 for dark cells.
fn qr(p: V3, half: V3, seed: u32) -> f32 {
    const DARK: f32 = 0.02;
    let (f, u, v, hu, hv) = face(p, half);
    let n = QR_CELLS + 2;
    let cell = |x: f32, h: f32| floor_i((x / h + 1.0) * 0.5 * n as f32).clamp(0, n - 1) - 1;
    let (i, j) = (cell(u, hu), cell(v, hv));
    if i < 0 || j < 0 || i >= QR_CELLS || j >= QR_CELLS {
        return 1.0;
    }
    // Three 3×3 finder rings with a light separator, as on a real code.
    let far = QR_CELLS - 3;
    for (ci, cj) in [(0, 0), (far, 0), (0, far)] {
        let (di, dj) = (i - ci, j - cj);
        if (-1..=3).contains(&di) && (-1..=3).contains(&dj) {
            let ring = (0..3).contains(&di) && (0..3).contains(&dj) && !(di == 1 && dj == 1);
            return if ring { DARK } else { 1.0 };
        }
    }
    if hash3(i + 16 * j, f as i32, seed) & 1 == 1 {
        DARK
    } else {
        1.0
    }
}

fn bubbles(p: V3, half: V3) -> f32 {
    let (_, u, v, _, _) = face(p, half);
    // A hexagonal lattice is two offset rectangular ones.
    let (px, py) = (BUBBLE_PITCH, BUBBLE_PITCH * 1.732_050_8);
    let near = |ox: f32, oy: f32| {
        let x = u - ox;
        let y = v - oy;
        let dx = x - px * round_f(x * (1.0 / px));
        let dy = y - py * round_f(y * (1.0 / py));
        dx * dx + dy * dy
    };
    let d2 = near(0.0, 0.0).min(near(0.5 * px, 0.5 * py));
    let r = 0.42 * BUBBLE_PITCH;
    let t2 = d2 / (r * r);
    if t2 < 0.64 {
        0.9 + 0.4 * (1.0 - t2 / 0.64)
    } else if t2 < 1.0 {
        0.68
    } else {
        0.86
    }
}

/// Wood grain at table-local `(x, y)`: planks along X with dark seams, bent
/// growth rings and fine streaks. Branch-free, so the table loop vectorises.
#[inline(always)]
pub(crate) fn wood(a: V3, x: f32, y: f32) -> V3 {
    // Planks are centred on integer rows; `fy ∈ [-0.5, 0.5]` across one.
    let row = y * (1.0 / PLANK);
    let centre = round_f(row);
    let fy = row - centre;
    let ph = (centre as i32 as u32).wrapping_mul(0x9e37_79b1);
    let tone = 0.9 + 0.2 * unit(ph);
    // Each plank's rings are offset and bent differently; the fine streaks
    // come from an incommensurate high-frequency wave.
    // Periods of 3–5 cm keep the grain from aliasing at 64 px, where the
    // table is shaded once per pixel of about a centimetre.
    let bend = 1.8 * wave(x * 1.7 + unit(ph.rotate_left(11)));
    let ring = wave(y * 30.0 + bend + 0.6 * wave(x * 4.3 + y * 7.1));
    let streak = wave(x * 23.0 + y * 5.3);
    let grain = tone * (0.74 + 0.26 * ring) * (0.95 + 0.08 * streak);
    let seam = fy.abs() > 0.48;
    let f = if seam { 0.5 * tone } else { grain };
    // Dark late wood is redder than the early wood.
    let warm = if seam { 0.0 } else { 1.0 - ring };
    [
        a[0] * f,
        a[1] * f * (1.0 - 0.12 * warm),
        a[2] * f * (1.0 - 0.25 * warm),
    ]
}

// ---------------------------------------------------------------------------
// sRGB encoding

/// Least-squares fit of 255·sRGB(x) as a quintic in `x^¼` over the curve's
/// power segment: within 0.002 of an 8-bit level in f32, branch-free, and
/// vectorisable (two square roots and five multiply-adds). The constant term
/// is nudged so that 1.0 encodes to exactly 255.
const SRGB_POLY: [f32; 6] = [
    -15.640_472,
    41.320_76,
    320.113_2,
    -147.232_45,
    73.810_234,
    -17.371_252,
];

/// Linear `[0, 1]` → sRGB in 8-bit units (not rounded). Out-of-range and NaN
/// inputs clamp.
#[inline(always)]
pub(crate) fn encode(v: f32) -> f32 {
    let x = if v > 0.0 { v.min(1.0) } else { 0.0 };
    let u = x.sqrt().sqrt();
    let c = SRGB_POLY;
    let p = c[0] + u * (c[1] + u * (c[2] + u * (c[3] + u * (c[4] + u * c[5]))));
    if x <= 0.003_130_8 {
        12.92 * 255.0 * x
    } else {
        p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn srgb_encoding_matches_the_standard_curve() {
        for k in 0..=20000 {
            let x = k as f32 / 20000.0;
            let exact = if x <= 0.003_130_8 {
                12.92 * x
            } else {
                1.055 * x.powf(1.0 / 2.4) - 0.055
            } * 255.0;
            let got = encode(x);
            assert!((got - exact).abs() < 0.005, "x {x}: {got} vs {exact}");
        }
        assert_eq!(encode(f32::NAN), 0.0);
        assert_eq!(encode(-1.0), 0.0);
        assert!((encode(7.0) - 255.0).abs() < 1e-3);
    }

    #[test]
    fn pow_unit_matches_powf() {
        for s in [1.0f32, 4.0, 16.0, 64.0, 200.0] {
            for k in 0..=1000 {
                let t = k as f32 / 1000.0;
                let (got, want) = (pow_unit(t, s), t.powf(s));
                assert!(
                    (got - want).abs() <= 2e-4 * want + 1e-7,
                    "{t}^{s}: {got} vs {want}"
                );
            }
        }
        assert_eq!(pow_unit(-0.5, 8.0), 0.0);
        assert_eq!(pow_unit(f32::NAN, 8.0), 0.0);
    }

    #[test]
    fn specular_peaks_at_the_mirror_direction() {
        let l = Lighting::new(
            &Light {
                direction: [0.0, 0.0, -1.0],
                colour: [1.0; 3],
                intensity: 1.0,
                ambient: 0.0,
            },
            [0.0, 0.0, 1.0],
        );
        let up = [0.0, 0.0, 1.0];
        let on = l.specular(up, [0.0; 3], 0.0, 32.0);
        let off = l.specular(up, [0.5, 0.0, 0.0], 0.0, 32.0);
        assert!((on - 1.0).abs() < 1e-4, "{on}");
        // The half vector is 13.3° off the normal: cos^32 ≈ 0.42.
        assert!((off - 0.417).abs() < 0.01, "{off}");
        // Under the cut-off the highlight is dropped.
        assert_eq!(l.specular(up, [0.5, 0.0, 0.0], 0.99, 32.0), 0.0);
    }
}
