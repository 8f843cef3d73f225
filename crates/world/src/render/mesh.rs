//! Triangle meshes and the constructors for the scene's object shapes.
//!
//! Conventions shared by every constructor:
//! - Each mesh is centred on the centre of its axis-aligned bounding box, so a
//!   physics collider placed at the same pose lines up with it.
//! - Triangles wind counter-clockwise seen from outside (outward normals); the
//!   renderer culls back faces, so this matters.
//! - Normals are per vertex and unit length. Hard edges duplicate vertices.
//! - Segment counts are rounded up to an even number in `4..=256`: an even
//!   polygon is point-symmetric, which keeps the bounding box centred.

use super::Pose;
use super::math::{V3, add, cross, dot, mat_vec, normalize, quat_to_mat, sub};
use std::f32::consts::{FRAC_PI_2, PI, TAU};

/// A triangle mesh in an object's local frame (metres).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    /// Vertex positions.
    pub positions: Vec<[f32; 3]>,
    /// Unit normal of each vertex, parallel to `positions`.
    pub normals: Vec<[f32; 3]>,
    /// Vertex indices, counter-clockwise seen from outside.
    pub triangles: Vec<[u32; 3]>,
}

/// Rows of the bowl's wall profile, bottom to top.
const BOWL_ROWS: usize = 4;

fn even_segments(n: u32) -> usize {
    let n = n.clamp(4, 256);
    (n + (n & 1)) as usize
}

/// Non-negative and finite, else 0: keeps constructors from building NaN
/// geometry out of bad arguments.
fn pos(x: f32) -> f32 {
    if x > 0.0 && x.is_finite() { x } else { 0.0 }
}

impl Mesh {
    fn vert(&mut self, p: V3, n: V3) -> u32 {
        let i = self.positions.len() as u32;
        self.positions.push(p);
        self.normals.push(normalize(n).unwrap_or([0.0, 0.0, 1.0]));
        i
    }

    /// Adds a triangle, choosing the winding that agrees with the vertex
    /// normals. Orientation by construction is less error-prone than getting
    /// every index order right by hand.
    fn tri(&mut self, a: u32, b: u32, c: u32) {
        let p = |i: u32| self.positions[i as usize];
        let n = |i: u32| self.normals[i as usize];
        let g = cross(sub(p(b), p(a)), sub(p(c), p(a)));
        let reference = add(add(n(a), n(b)), n(c));
        if dot(g, reference) < 0.0 {
            self.triangles.push([a, c, b]);
        } else {
            self.triangles.push([a, b, c]);
        }
    }

    /// A planar quad `p0 p1 p2 p3` (in cyclic order) with flat normal `n`.
    fn quad(&mut self, p: [V3; 4], n: V3) {
        let i = p.map(|q| self.vert(q, n));
        self.tri(i[0], i[1], i[2]);
        self.tri(i[0], i[2], i[3]);
    }

    /// A flat disc (or annulus when `r_in > 0`) at height `z` facing `nz` (±1).
    fn annulus(&mut self, r_in: f32, r_out: f32, z: f32, nz: f32, seg: usize) {
        let n = [0.0, 0.0, nz];
        if r_in <= 0.0 {
            let c = self.vert([0.0, 0.0, z], n);
            let rim: Vec<u32> = (0..seg)
                .map(|i| {
                    let (s, co) = (TAU * i as f32 / seg as f32).sin_cos();
                    self.vert([r_out * co, r_out * s, z], n)
                })
                .collect();
            for i in 0..seg {
                self.tri(c, rim[i], rim[(i + 1) % seg]);
            }
        } else {
            let ring: Vec<(u32, u32)> = (0..seg)
                .map(|i| {
                    let (s, co) = (TAU * i as f32 / seg as f32).sin_cos();
                    (
                        self.vert([r_in * co, r_in * s, z], n),
                        self.vert([r_out * co, r_out * s, z], n),
                    )
                })
                .collect();
            for i in 0..seg {
                let (a, b) = ring[i];
                let (c, d) = ring[(i + 1) % seg];
                self.tri(a, b, d);
                self.tri(a, d, c);
            }
        }
    }

    /// A surface of revolution through the profile points `(r, z)` with
    /// profile normals `(nr, nz)`; smooth around the axis and along the profile.
    fn revolve(&mut self, profile: &[(f32, f32)], normals: &[(f32, f32)], seg: usize) {
        let rows: Vec<Vec<u32>> = profile
            .iter()
            .zip(normals)
            .map(|(&(r, z), &(nr, nz))| {
                (0..seg)
                    .map(|i| {
                        let (s, c) = (TAU * i as f32 / seg as f32).sin_cos();
                        self.vert([r * c, r * s, z], [nr * c, nr * s, nz])
                    })
                    .collect()
            })
            .collect();
        for w in rows.windows(2) {
            let (lo, hi) = (&w[0], &w[1]);
            for i in 0..seg {
                let j = (i + 1) % seg;
                self.tri(lo[i], lo[j], hi[j]);
                self.tri(lo[i], hi[j], hi[i]);
            }
        }
    }

    /// A box with half extents `half`, centred on the origin.
    pub fn cuboid(half: [f32; 3]) -> Mesh {
        let h = half.map(pos);
        let mut m = Mesh::default();
        for axis in 0..3 {
            let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
            for sign in [-1.0f32, 1.0] {
                let corner = |a: f32, b: f32| {
                    let mut p = [0.0; 3];
                    p[axis] = sign * h[axis];
                    p[u] = a * h[u];
                    p[v] = b * h[v];
                    p
                };
                let mut n = [0.0; 3];
                n[axis] = sign;
                m.quad(
                    [
                        corner(-1.0, -1.0),
                        corner(1.0, -1.0),
                        corner(1.0, 1.0),
                        corner(-1.0, 1.0),
                    ],
                    n,
                );
            }
        }
        m
    }

    /// A closed cylinder along local Z, centred on the origin: `z` spans
    /// `±half_height`, smooth side, flat caps.
    pub fn cylinder(radius: f32, half_height: f32, segments: u32) -> Mesh {
        let (r, hh, seg) = (pos(radius), pos(half_height), even_segments(segments));
        let mut m = Mesh::default();
        m.revolve(&[(r, -hh), (r, hh)], &[(1.0, 0.0), (1.0, 0.0)], seg);
        m.annulus(0.0, r, hh, 1.0, seg);
        m.annulus(0.0, r, -hh, -1.0, seg);
        m
    }

    /// A flat annulus with thickness (a washer) along local Z, centred on the
    /// origin, with a hole of `inner_radius` through the middle. `inner_radius`
    /// is clamped below `outer_radius`.
    pub fn ring(outer_radius: f32, inner_radius: f32, half_height: f32, segments: u32) -> Mesh {
        let (ro, hh, seg) = (pos(outer_radius), pos(half_height), even_segments(segments));
        let ri = pos(inner_radius).min(ro * 0.999);
        let mut m = Mesh::default();
        m.revolve(&[(ro, -hh), (ro, hh)], &[(1.0, 0.0), (1.0, 0.0)], seg);
        m.revolve(&[(ri, -hh), (ri, hh)], &[(-1.0, 0.0), (-1.0, 0.0)], seg);
        m.annulus(ri, ro, hh, 1.0, seg);
        m.annulus(ri, ro, -hh, -1.0, seg);
        m
    }

    /// An open-top bowl along local Z with a flat bottom and a curved wall of
    /// thickness `wall`; the inside is visible from above.
    ///
    /// Centred on its bounding box: the bottom is at `z = -height/2`, the rim at
    /// `z = +height/2`. The outer wall widens from `base_radius` at the bottom
    /// to `rim_radius` at the top along a quarter sine (steep near the bottom,
    /// vertical at the rim). The inner floor is at `-height/2 + wall`. `wall`
    /// is clamped to at most `0.45·height` and `0.9·min(base, rim)`.
    pub fn bowl(rim_radius: f32, base_radius: f32, height: f32, wall: f32, segments: u32) -> Mesh {
        let (rim, base, h, seg) = (
            pos(rim_radius),
            pos(base_radius),
            pos(height),
            even_segments(segments),
        );
        let w = pos(wall).min(0.45 * h).min(0.9 * rim.min(base));
        let z0 = -0.5 * h;
        let mut outer = Vec::with_capacity(BOWL_ROWS + 1);
        let mut outer_n = Vec::with_capacity(BOWL_ROWS + 1);
        let mut inner = Vec::with_capacity(BOWL_ROWS + 1);
        let mut inner_n = Vec::with_capacity(BOWL_ROWS + 1);
        for k in 0..=BOWL_ROWS {
            let t = k as f32 / BOWL_ROWS as f32;
            let (s, c) = (t * FRAC_PI_2).sin_cos();
            let r = base + (rim - base) * s;
            let dr = (rim - base) * FRAC_PI_2 * c;
            outer.push((r, z0 + t * h));
            // Normal of the profile (dr, dz) rotated a quarter turn outward.
            outer_n.push(unit2(h, -dr));
            inner.push((r - w, z0 + w + t * (h - w)));
            inner_n.push(unit2(-(h - w), dr));
        }
        let mut m = Mesh::default();
        m.revolve(&outer, &outer_n, seg);
        m.revolve(&inner, &inner_n, seg);
        m.annulus(rim - w, rim, z0 + h, 1.0, seg);
        m.annulus(0.0, base - w, z0 + w, 1.0, seg);
        m.annulus(0.0, base, z0, -1.0, seg);
        m
    }

    /// A dumbbell along local X: a bar of radius `bar_radius` with a cylindrical
    /// bell of radius `bell_radius` at each end.
    ///
    /// Each bell is centred at `x = ±bar_half_length` and spans
    /// `bar_half_length ± bell_half_length`, so the whole dumbbell spans
    /// `x ∈ ±(bar_half_length + bell_half_length)`; the visible bar runs between
    /// the bells' inner faces. `bar_half_length` is clamped to at least
    /// `bell_half_length`. Centred on the origin.
    pub fn dumbbell(
        bar_half_length: f32,
        bar_radius: f32,
        bell_radius: f32,
        bell_half_length: f32,
        segments: u32,
    ) -> Mesh {
        let bell_hl = pos(bell_half_length);
        let bar_hl = pos(bar_half_length).max(bell_hl);
        // Local Z → X: a quarter turn about Y.
        let s = std::f32::consts::FRAC_1_SQRT_2;
        let turn = [0.0, s, 0.0, s];
        let bar = Mesh::cylinder(bar_radius, bar_hl - bell_hl, segments);
        let bell = Mesh::cylinder(bell_radius, bell_hl, segments);
        let at = |x: f32| Pose {
            rotation: turn,
            translation: [x, 0.0, 0.0],
        };
        Mesh::merge(&[(&bar, at(0.0)), (&bell, at(-bar_hl)), (&bell, at(bar_hl))])
    }

    /// A folded towel: a slab with half extents `half` whose top surface waves
    /// gently along X (`folds` full waves across the length) and whose top
    /// edges are rounded. Flat bottom at `z = -half[2]`; the crest of the top
    /// reaches `z = +half[2]` at `x = 0`, so the box stays centred.
    pub fn towel(half: [f32; 3], folds: u32) -> Mesh {
        let [hx, hy, hz] = half.map(pos);
        let folds = folds.min(32);
        let amp = if folds == 0 { 0.0 } else { 0.6 * hz };
        let round = 0.8 * hz.min(0.25 * hx).min(0.25 * hy);
        let height = |x: f32, y: f32| {
            let wave = amp * 0.5 * (1.0 - (PI * folds as f32 * x / hx.max(1e-9)).cos());
            let edge = (hx - x.abs()).min(hy - y.abs()).max(0.0);
            let drop = if edge < round {
                let d = round - edge;
                round - (round * round - d * d).max(0.0).sqrt()
            } else {
                0.0
            };
            hz - wave - drop
        };
        let xs = grid_coords(hx, (6 * folds as usize).clamp(6, 48), round);
        let ys = grid_coords(hy, 2, round);
        let (nx, ny) = (xs.len(), ys.len());

        // Top: a height field with area-weighted smooth normals.
        let mut pts = Vec::with_capacity(nx * ny);
        for &y in &ys {
            for &x in &xs {
                pts.push([x, y, height(x, y)]);
            }
        }
        let mut acc = vec![[0.0f32; 3]; pts.len()];
        let mut cells = Vec::new();
        for j in 0..ny - 1 {
            for i in 0..nx - 1 {
                let (a, b, c, d) = (
                    j * nx + i,
                    j * nx + i + 1,
                    (j + 1) * nx + i + 1,
                    (j + 1) * nx + i,
                );
                for [p, q, r] in [[a, b, c], [a, c, d]] {
                    let g = cross(sub(pts[q], pts[p]), sub(pts[r], pts[p]));
                    for v in [p, q, r] {
                        acc[v] = add(acc[v], g);
                    }
                    cells.push([p, q, r]);
                }
            }
        }
        let mut m = Mesh::default();
        for (p, n) in pts.iter().zip(&acc) {
            m.vert(*p, if n[2] > 0.0 { *n } else { [0.0, 0.0, 1.0] });
        }
        for [p, q, r] in cells {
            m.tri(p as u32, q as u32, r as u32);
        }

        // Vertical side walls from the top's boundary down to the bottom.
        let side = |m: &mut Mesh, line: &[V3], n: V3| {
            for w in line.windows(2) {
                let (a, b) = (w[0], w[1]);
                m.quad([[a[0], a[1], -hz], [b[0], b[1], -hz], b, a], n);
            }
        };
        let row = |j: usize| -> Vec<V3> { (0..nx).map(|i| pts[j * nx + i]).collect() };
        let col = |i: usize| -> Vec<V3> { (0..ny).map(|j| pts[j * nx + i]).collect() };
        side(&mut m, &row(0), [0.0, -1.0, 0.0]);
        side(&mut m, &row(ny - 1), [0.0, 1.0, 0.0]);
        side(&mut m, &col(0), [-1.0, 0.0, 0.0]);
        side(&mut m, &col(nx - 1), [1.0, 0.0, 0.0]);
        m.quad(
            [
                [-hx, -hy, -hz],
                [hx, -hy, -hz],
                [hx, hy, -hz],
                [-hx, hy, -hz],
            ],
            [0.0, 0.0, -1.0],
        );
        m
    }

    /// Composes parts into one mesh, each moved by its pose (positions rotated
    /// and translated, normals rotated). The result is not re-centred: callers
    /// that need a bbox-centred mesh place the parts symmetrically.
    pub fn merge(parts: &[(&Mesh, Pose)]) -> Mesh {
        let mut m = Mesh::default();
        for (part, pose) in parts {
            let r = quat_to_mat(pose.rotation).unwrap_or([
                [1.0, 0.0, 0.0],
                [0.0, 1.0, 0.0],
                [0.0, 0.0, 1.0],
            ]);
            let base = m.positions.len() as u32;
            m.positions.extend(
                part.positions
                    .iter()
                    .map(|&p| add(mat_vec(&r, p), pose.translation)),
            );
            m.normals
                .extend(part.normals.iter().map(|&n| mat_vec(&r, n)));
            // Pad so the vertex arrays stay parallel even for a malformed part.
            m.normals.resize(m.positions.len(), [0.0, 0.0, 1.0]);
            m.triangles.extend(
                part.triangles
                    .iter()
                    .map(|t| t.map(|i| i.saturating_add(base))),
            );
        }
        m
    }

    /// Number of triangles.
    pub fn triangle_count(&self) -> usize {
        self.triangles.len()
    }

    /// Axis-aligned bounding box `(min, max)` of the positions; both zero for
    /// an empty mesh.
    pub fn aabb(&self) -> ([f32; 3], [f32; 3]) {
        let mut it = self.positions.iter();
        let Some(&first) = it.next() else {
            return ([0.0; 3], [0.0; 3]);
        };
        it.fold((first, first), |(lo, hi), p| {
            (
                [lo[0].min(p[0]), lo[1].min(p[1]), lo[2].min(p[2])],
                [hi[0].max(p[0]), hi[1].max(p[1]), hi[2].max(p[2])],
            )
        })
    }
}

fn unit2(a: f32, b: f32) -> (f32, f32) {
    let l = (a * a + b * b).sqrt();
    if l > 0.0 { (a / l, b / l) } else { (1.0, 0.0) }
}

/// Grid coordinates over `[-half, half]`: `n` even uniform steps (so 0 is a
/// node) plus extra nodes inside the rounded band at each end.
fn grid_coords(half: f32, n: usize, round: f32) -> Vec<f32> {
    let n = n + (n & 1);
    let mut v: Vec<f32> = (0..=n)
        .map(|i| -half + 2.0 * half * i as f32 / n as f32)
        .collect();
    for f in [0.3, 1.0] {
        let d = round * f;
        if d < half {
            v.push(-half + d);
            v.push(half - d);
        }
    }
    v.sort_by(f32::total_cmp);
    v.dedup_by(|a, b| (*a - *b).abs() <= 1e-6 * half.max(1e-9));
    if v.len() < 2 {
        v = vec![-half, half];
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Signed volume by the divergence theorem: positive when the winding is outward.
    fn signed_volume(m: &Mesh) -> f64 {
        m.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| m.positions[i as usize].map(f64::from));
                let cr = [
                    b[1] * c[2] - b[2] * c[1],
                    b[2] * c[0] - b[0] * c[2],
                    b[0] * c[1] - b[1] * c[0],
                ];
                (a[0] * cr[0] + a[1] * cr[1] + a[2] * cr[2]) / 6.0
            })
            .sum()
    }

    fn check(name: &str, m: &Mesh) -> f64 {
        assert!(m.triangle_count() > 0, "{name}: empty");
        assert_eq!(m.positions.len(), m.normals.len(), "{name}: arrays differ");
        for n in &m.normals {
            let l = dot(*n, *n).sqrt();
            assert!(n.iter().all(|c| c.is_finite()), "{name}: non-finite normal");
            assert!((l - 1.0).abs() < 1e-4, "{name}: normal length {l}");
        }
        for t in &m.triangles {
            assert!(
                t.iter().all(|&i| (i as usize) < m.positions.len()),
                "{name}: bad index"
            );
            // Every triangle's geometric normal agrees with its vertex normals:
            // winding is outward face by face, not only on balance.
            let [a, b, c] = t.map(|i| m.positions[i as usize]);
            let g = cross(sub(b, a), sub(c, a));
            let ns = t.map(|i| m.normals[i as usize]);
            let area = dot(g, g).sqrt();
            if area > 1e-9 {
                assert!(
                    dot(g, add(add(ns[0], ns[1]), ns[2])) > 0.0,
                    "{name}: triangle {t:?} winds inward"
                );
            }
        }
        let (lo, hi) = m.aabb();
        for k in 0..3 {
            let c = 0.5 * (lo[k] + hi[k]);
            assert!(c.abs() < 1e-5, "{name}: bbox centre {c} on axis {k}");
        }
        let v = signed_volume(m);
        assert!(v > 0.0, "{name}: signed volume {v}");
        v
    }

    #[test]
    fn cuboid_is_closed_outward_and_centred() {
        let v = check("cuboid", &Mesh::cuboid([0.1, 0.2, 0.3]));
        assert!((v - 0.048).abs() < 1e-6, "volume {v}");
        let (lo, hi) = Mesh::cuboid([0.1, 0.2, 0.3]).aabb();
        assert_eq!(lo, [-0.1, -0.2, -0.3]);
        assert_eq!(hi, [0.1, 0.2, 0.3]);
    }

    #[test]
    fn cylinder_volume_matches_polygon_prism() {
        for seg in [3, 5, 16, 24] {
            let m = Mesh::cylinder(0.05, 0.1, seg);
            let v = check("cylinder", &m);
            let n = even_segments(seg) as f64;
            let expect = 0.5 * n * 0.05f64.powi(2) * (std::f64::consts::TAU / n).sin() * 0.2;
            assert!((v - expect).abs() < 1e-7, "seg {seg}: {v} vs {expect}");
            assert_eq!(m.triangle_count(), 4 * even_segments(seg));
        }
    }

    #[test]
    fn ring_has_a_hole() {
        let full = check("cyl", &Mesh::cylinder(0.05, 0.01, 16));
        let ring = check("ring", &Mesh::ring(0.05, 0.03, 0.01, 16));
        let ratio = ring / full;
        assert!((ratio - (1.0 - 0.36)).abs() < 1e-3, "ratio {ratio}");
    }

    #[test]
    fn bowl_is_hollow_and_bottom_at_minus_half_height() {
        let m = Mesh::bowl(0.08, 0.05, 0.06, 0.006, 20);
        let v = check("bowl", &m);
        let (lo, hi) = m.aabb();
        assert!((lo[2] + 0.03).abs() < 1e-6 && (hi[2] - 0.03).abs() < 1e-6);
        assert!((hi[0] - 0.08).abs() < 1e-6);
        // Much less than the solid it encloses: it is a shell.
        let solid = std::f64::consts::PI * 0.065f64.powi(2) * 0.06;
        assert!(v < 0.5 * solid, "bowl volume {v} vs solid {solid}");
        // Something faces up near the axis above the floor: the inner floor.
        let up_inside = m
            .positions
            .iter()
            .zip(&m.normals)
            .any(|(p, n)| p[2] > -0.03 + 0.001 && p[0].hypot(p[1]) < 0.01 && n[2] > 0.99);
        assert!(up_inside);
    }

    #[test]
    fn dumbbell_spans_bar_plus_bell_along_x() {
        let m = Mesh::dumbbell(0.06, 0.01, 0.025, 0.015, 16);
        check("dumbbell", &m);
        let (lo, hi) = m.aabb();
        assert!((hi[0] - 0.075).abs() < 1e-6 && (lo[0] + 0.075).abs() < 1e-6);
        assert!((hi[1] - 0.025).abs() < 1e-6 && (hi[2] - 0.025).abs() < 1e-6);
    }

    #[test]
    fn towel_is_wavy_and_centred() {
        for folds in [0, 1, 3] {
            let m = Mesh::towel([0.08, 0.05, 0.01], folds);
            let v = check("towel", &m);
            assert!(v < 0.16 * 0.1 * 0.02 + 1e-9);
            let (lo, hi) = m.aabb();
            assert!((hi[2] - 0.01).abs() < 1e-6 && (lo[2] + 0.01).abs() < 1e-6);
            assert!((hi[0] - 0.08).abs() < 1e-6 && (hi[1] - 0.05).abs() < 1e-6);
            let tilted = m
                .normals
                .iter()
                .filter(|n| n[2] > 0.0 && n[2] < 0.995)
                .count();
            assert!(folds == 0 || tilted > 10, "folds {folds}: top is flat");
        }
    }

    #[test]
    fn merge_moves_parts_and_keeps_winding() {
        let c = Mesh::cuboid([0.01, 0.02, 0.03]);
        let s = std::f32::consts::FRAC_1_SQRT_2;
        let pose = Pose {
            rotation: [s, 0.0, 0.0, s],
            translation: [1.0, 0.0, 0.0],
        };
        let m = Mesh::merge(&[(&c, pose), (&c, Pose::IDENTITY)]);
        assert_eq!(m.triangle_count(), 24);
        let v = signed_volume(&m);
        assert!((v - 2.0 * 0.02 * 0.04 * 0.06).abs() < 1e-8);
        let (lo, hi) = m.aabb();
        assert!((hi[0] - 1.01).abs() < 1e-6);
        // A quarter turn about X swaps the Y and Z extents of the moved part.
        assert!((hi[1] - 0.03).abs() < 1e-6 && (lo[2] + 0.03).abs() < 1e-6);
    }
}
