//! Tiny fixed-size vector helpers.
//!
//! Plain arrays instead of nalgebra keep the rasteriser's hot loops free of
//! abstraction and make every operation's order (and so its rounding) explicit.

pub(crate) type V3 = [f32; 3];
pub(crate) type M3 = [[f32; 3]; 3];

#[inline]
pub(crate) fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

#[inline]
pub(crate) fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline]
pub(crate) fn scale(a: V3, s: f32) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

#[inline]
pub(crate) fn mul(a: V3, b: V3) -> V3 {
    [a[0] * b[0], a[1] * b[1], a[2] * b[2]]
}

#[inline]
pub(crate) fn dot(a: V3, b: V3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline]
pub(crate) fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[inline]
pub(crate) fn finite3(a: V3) -> bool {
    a[0].is_finite() && a[1].is_finite() && a[2].is_finite()
}

/// Unit vector along `a`, or `None` when `a` is zero or not finite.
#[inline]
pub(crate) fn normalize(a: V3) -> Option<V3> {
    let l2 = dot(a, a);
    if l2 > 1e-30 && l2.is_finite() {
        Some(scale(a, 1.0 / l2.sqrt()))
    } else {
        None
    }
}

/// Rotation matrix (rows) of the quaternion `[x, y, z, w]`, normalising it first.
/// `None` when the quaternion is zero or not finite.
pub(crate) fn quat_to_mat(q: [f32; 4]) -> Option<M3> {
    let n2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
    if !(n2 > 1e-12 && n2.is_finite()) {
        return None;
    }
    let s = 1.0 / n2.sqrt();
    let (x, y, z, w) = (q[0] * s, q[1] * s, q[2] * s, q[3] * s);
    Some([
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ])
}

#[inline]
pub(crate) fn mat_vec(m: &M3, v: V3) -> V3 {
    [dot(m[0], v), dot(m[1], v), dot(m[2], v)]
}

/// `floor` for the pattern code. `f32::floor` is a libm call on baseline
/// x86-64; this is a cast and a compare. Saturates (NaN → 0) instead of panicking.
#[inline]
pub(crate) fn floor_i(x: f32) -> i32 {
    let i = x as i32;
    if (i as f32) > x { i - 1 } else { i }
}

/// Nearest integer (ties to even) as a float, for `|x| < 2^22`: adding and
/// removing 1.5·2^23 leaves no fraction bits. Two adds, no conversions, and
/// exact IEEE arithmetic, so as deterministic as anything else here.
#[inline(always)]
pub(crate) fn round_f(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0;
    (x + MAGIC) - MAGIC
}
