//! The authors' augmentation (`seed-code.md` §4): paste an object cut-out
//! onto a frame, at a 4×4 grid cell with a little jitter and rotation.
//!
//! The authors call PIL's `obj.rotate(deg, BICUBIC)` and
//! `im.paste(obj, (x, y), mask=obj)`. Here the rotation is bilinear on
//! premultiplied colour (so transparent pixels never bleed into the edge)
//! and the alpha is thresholded at 0.5 after rotation: every output pixel is
//! either the original frame pixel or a cut-out colour, never a blend of the
//! two. (PIL would blend the fractional edge alpha that its rotation makes.)

use image::{GrayImage, Luma, RgbImage, RgbaImage};

/// Pastes `cutout` onto `frame` with its top-left corner at `top_left`
/// (frame pixels, any value: whatever falls outside the frame is clipped),
/// after rotating it by `rotation_deg` degrees counter-clockwise about its
/// centre without enlarging its canvas (PIL `rotate` without `expand`).
///
/// A cut-out pixel is pasted where its alpha is at least 0.5 after
/// rotation. Returns the mask of the pasted pixels (255 pasted, 0 kept),
/// the size of the frame. A non-finite rotation counts as 0.
pub fn paste(
    frame: &mut RgbImage,
    cutout: &RgbaImage,
    top_left: (i32, i32),
    rotation_deg: f32,
) -> GrayImage {
    let (fw, fh) = frame.dimensions();
    let mut mask = GrayImage::new(fw, fh);
    let (cw, ch) = cutout.dimensions();
    let (xs, ys) = (clip(top_left.0, cw, fw), clip(top_left.1, ch, fh));
    let (Some((x0, x1)), Some((y0, y1))) = (xs, ys) else {
        return mask;
    };
    let deg = if rotation_deg.is_finite() {
        f64::from(rotation_deg).rem_euclid(360.0)
    } else {
        0.0
    };
    let sampler = Rotation::new(cutout, deg);
    for y in y0..y1 {
        for x in x0..x1 {
            if let Some(rgb) = sampler.sample(x, y) {
                let fx = (i64::from(top_left.0) + i64::from(x)) as u32;
                let fy = (i64::from(top_left.1) + i64::from(y)) as u32;
                frame.put_pixel(fx, fy, image::Rgb(rgb));
                mask.put_pixel(fx, fy, Luma([255]));
            }
        }
    }
    mask
}

/// The cut-out columns (or rows) `lo..hi` that land inside a frame of
/// `frame_len` when the cut-out of `len` starts at `offset`.
fn clip(offset: i32, len: u32, frame_len: u32) -> Option<(u32, u32)> {
    let offset = i64::from(offset);
    let lo = (-offset).max(0);
    let hi = (i64::from(frame_len) - offset).min(i64::from(len));
    (lo < hi).then_some((lo as u32, hi as u32))
}

/// Inverse mapping of a rotation about the cut-out centre, sampling at
/// pixel centres like PIL's affine transform.
struct Rotation<'a> {
    img: &'a RgbaImage,
    identity: bool,
    cos: f64,
    sin: f64,
    cx: f64,
    cy: f64,
}

impl<'a> Rotation<'a> {
    fn new(img: &'a RgbaImage, deg: f64) -> Rotation<'a> {
        let rad = deg.to_radians();
        Rotation {
            img,
            identity: deg == 0.0,
            cos: rad.cos(),
            sin: rad.sin(),
            cx: f64::from(img.width()) / 2.0,
            cy: f64::from(img.height()) / 2.0,
        }
    }

    /// Premultiplied RGBA at integer pixel `(x, y)`; zero outside.
    fn texel(&self, x: i64, y: i64) -> [f64; 4] {
        if x < 0 || y < 0 || x >= i64::from(self.img.width()) || y >= i64::from(self.img.height()) {
            return [0.0; 4];
        }
        let p = self.img.get_pixel(x as u32, y as u32).0;
        let a = f64::from(p[3]) / 255.0;
        [
            f64::from(p[0]) * a,
            f64::from(p[1]) * a,
            f64::from(p[2]) * a,
            a,
        ]
    }

    /// The colour of output pixel `(x, y)` of the rotated cut-out, if its
    /// alpha is at least 0.5.
    fn sample(&self, x: u32, y: u32) -> Option<[u8; 3]> {
        if self.identity {
            let p = self.img.get_pixel(x, y).0;
            return (p[3] >= 128).then_some([p[0], p[1], p[2]]);
        }
        // Output pixel centre relative to the rotation centre.
        let px = f64::from(x) + 0.5 - self.cx;
        let py = f64::from(y) + 0.5 - self.cy;
        // Source position in pixel-index coordinates (centres at integers).
        let sx = self.cos * px - self.sin * py + self.cx - 0.5;
        let sy = self.sin * px + self.cos * py + self.cy - 0.5;
        let (x0, y0) = (sx.floor(), sy.floor());
        let (tx, ty) = (sx - x0, sy - y0);
        let (x0, y0) = (x0 as i64, y0 as i64);
        let mut acc = [0.0f64; 4];
        for (dx, dy, w) in [
            (0, 0, (1.0 - tx) * (1.0 - ty)),
            (1, 0, tx * (1.0 - ty)),
            (0, 1, (1.0 - tx) * ty),
            (1, 1, tx * ty),
        ] {
            if w == 0.0 {
                continue;
            }
            let t = self.texel(x0 + dx, y0 + dy);
            for k in 0..4 {
                acc[k] += w * t[k];
            }
        }
        let a = acc[3];
        if a < 0.5 {
            return None;
        }
        let c = |k: usize| (acc[k] / a).round().clamp(0.0, 255.0) as u8;
        Some([c(0), c(1), c(2)])
    }
}

/// Top-left corner of grid cell `cell` (1..=16, row-major 4×4) in a square
/// frame of `image_size`: the authors'
/// `((cell-1) % 4 * size/5, (cell-1) // 4 * size/5)`. Cells outside 1..=16
/// follow the same formula with Python's floor semantics (and land off the
/// grid).
pub fn grid_cell_origin(cell: u8, image_size: u32) -> (f32, f32) {
    let (col, row) = cell_col_row(cell);
    let size = f64::from(image_size);
    (
        (f64::from(col) * size / 5.0) as f32,
        (f64::from(row) * size / 5.0) as f32,
    )
}

fn cell_col_row(cell: u8) -> (i32, i32) {
    let k = i32::from(cell) - 1;
    (k.rem_euclid(4), k.div_euclid(4))
}

/// The authors' random offset and rotation of one pasted object.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PasteJitter {
    /// Horizontal offset in pixels, in `-size/32 ..= size/32 - 1`.
    pub dx: i32,
    /// Vertical offset in pixels, in `-size/32 ..= size/32 - 1`.
    pub dy: i32,
    /// Rotation in degrees, in `-15 ..= 14`.
    pub rotation_deg: f32,
}

impl PasteJitter {
    /// No offset, no rotation.
    pub const NONE: PasteJitter = PasteJitter {
        dx: 0,
        dy: 0,
        rotation_deg: 0.0,
    };

    /// The jitter from three caller-provided random integers, as the
    /// authors draw it: `randint(size//16) - size//32` for each offset and
    /// `randint(30) - 15` for the rotation (here `r % n` stands for
    /// `randint(n)`).
    pub fn from_random(image_size: u32, r_dx: u64, r_dy: u64, r_rotation: u64) -> PasteJitter {
        let span = u64::from(image_size / 16);
        let half = (image_size / 32) as i32;
        let off = |r: u64| {
            if span == 0 {
                0
            } else {
                (r % span) as i32 - half
            }
        };
        PasteJitter {
            dx: off(r_dx),
            dy: off(r_dy),
            rotation_deg: ((r_rotation % 30) as i32 - 15) as f32,
        }
    }

    /// Top-left pixel of a cut-out pasted at `cell` with this jitter:
    /// the cell origin plus the offset, truncated toward zero as PIL's
    /// `paste` does with a float box.
    pub fn top_left(&self, cell: u8, image_size: u32) -> (i32, i32) {
        let (col, row) = cell_col_row(cell);
        let size = i64::from(image_size);
        // (c * size / 5 + d) truncated = (c * size + 5 d) / 5 in integers.
        let at = |c: i32, d: i32| {
            let v = (i64::from(c) * size + 5 * i64::from(d)) / 5;
            v.clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32
        };
        (at(col, self.dx), at(row, self.dy))
    }
}

/// Pastes `cutout` at grid `cell` with `jitter`, the authors' placement, in
/// a square frame (the frame width is the grid size). Returns the mask.
pub fn paste_in_cell(
    frame: &mut RgbImage,
    cutout: &RgbaImage,
    cell: u8,
    jitter: PasteJitter,
) -> GrayImage {
    let top_left = jitter.top_left(cell, frame.width());
    paste(frame, cutout, top_left, jitter.rotation_deg)
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{Rgb, Rgba};

    const BG: Rgb<u8> = Rgb([10, 200, 30]);
    const FG: [u8; 3] = [220, 40, 90];

    fn bg(w: u32, h: u32) -> RgbImage {
        RgbImage::from_pixel(w, h, BG)
    }

    /// A uniform-colour disc with soft (fractional-alpha) edges and a
    /// transparent background whose colour is black.
    fn soft_disc(size: u32) -> RgbaImage {
        let c = size as f32 / 2.0;
        RgbaImage::from_fn(size, size, |x, y| {
            let d = ((x as f32 + 0.5 - c).powi(2) + (y as f32 + 0.5 - c).powi(2)).sqrt();
            let a = ((c - 1.0 - d) * 128.0 + 128.0).clamp(0.0, 255.0) as u8;
            if a == 0 {
                Rgba([0, 0, 0, 0])
            } else {
                Rgba([FG[0], FG[1], FG[2], a])
            }
        })
    }

    fn covered(mask: &GrayImage) -> usize {
        mask.pixels().filter(|p| p[0] == 255).count()
    }

    #[test]
    fn alpha_is_hard_for_rotation_0_and_10() {
        let cut = soft_disc(16);
        assert!(
            cut.pixels().any(|p| p[3] > 0 && p[3] < 255),
            "test needs soft edges"
        );
        for rot in [0.0, 10.0, -15.0] {
            let mut f = bg(32, 32);
            let mask = paste(&mut f, &cut, (8, 8), rot);
            let mut changed = 0;
            for (x, y, p) in f.enumerate_pixels() {
                let m = mask.get_pixel(x, y)[0];
                assert!(m == 0 || m == 255);
                if m == 255 {
                    assert_eq!(p.0, FG, "rot {rot}: pasted pixel ({x},{y}) is a blend");
                    changed += 1;
                } else {
                    assert_eq!(*p, BG, "rot {rot}: unmasked pixel ({x},{y}) changed");
                }
            }
            // Roughly the disc's area (radius 7 -> ~154 px).
            assert!((130..=180).contains(&changed), "rot {rot}: {changed}");
        }
    }

    #[test]
    fn rotation_0_copies_exactly_where_alpha_is_at_least_half() {
        let cut = RgbaImage::from_fn(4, 3, |x, y| {
            Rgba([
                x as u8 * 60,
                y as u8 * 80,
                7,
                [0, 127, 128, 255][x as usize],
            ])
        });
        let mut f = bg(10, 10);
        let mask = paste(&mut f, &cut, (2, 5), 0.0);
        for y in 0..3 {
            for x in 0..4 {
                let p = *f.get_pixel(2 + x, 5 + y);
                if x >= 2 {
                    assert_eq!(p.0, [x as u8 * 60, y as u8 * 80, 7]);
                } else {
                    assert_eq!(p, BG);
                }
            }
        }
        assert_eq!(covered(&mask), 6);
        // A full turn is the identity too.
        let mut g = bg(10, 10);
        paste(&mut g, &cut, (2, 5), 360.0);
        assert_eq!(g, f);
    }

    #[test]
    fn rotates_counter_clockwise_like_pil() {
        // A bar on the right half of the middle row ...
        let cut = RgbaImage::from_fn(9, 9, |x, y| {
            if y == 4 && x >= 5 {
                Rgba([255, 255, 255, 255])
            } else {
                Rgba([0, 0, 0, 0])
            }
        });
        let mut f = bg(9, 9);
        let mask = paste(&mut f, &cut, (0, 0), 90.0);
        // ... ends up on the upper half of the middle column.
        for y in 0..4 {
            assert_eq!(mask.get_pixel(4, y)[0], 255, "({}, {y})", 4);
        }
        assert_eq!(covered(&mask), 4);
    }

    #[test]
    fn clips_at_borders_and_far_outside() {
        let cut = RgbaImage::from_pixel(6, 5, Rgba([FG[0], FG[1], FG[2], 255]));
        for rot in [0.0, 10.0] {
            let mut f = bg(20, 10);
            let mask = paste(&mut f, &cut, (-3, -2), rot);
            if rot == 0.0 {
                assert_eq!(covered(&mask), 3 * 3);
            }
            assert!(covered(&mask) > 0);
            let mut f = bg(20, 10);
            let mask = paste(&mut f, &cut, (17, 8), rot);
            if rot == 0.0 {
                assert_eq!(covered(&mask), 3 * 2);
            }
            for off in [
                (i32::MIN, i32::MIN),
                (i32::MAX, i32::MAX),
                (i32::MIN, 0),
                (0, i32::MAX),
                (-6, 0),
                (20, 0),
                (0, 10),
                (0, -5),
            ] {
                let mut f = bg(20, 10);
                let mask = paste(&mut f, &cut, off, rot);
                assert_eq!(covered(&mask), 0, "{off:?}");
                assert_eq!(f, bg(20, 10));
            }
        }
        // Empty images do not panic either.
        let mut f = bg(4, 4);
        assert_eq!(
            covered(&paste(&mut f, &RgbaImage::new(0, 0), (1, 1), 5.0)),
            0
        );
        let mut empty = RgbImage::new(0, 0);
        paste(&mut empty, &cut, (0, 0), 5.0);
        paste(&mut f, &cut, (0, 0), f32::NAN);
    }

    #[test]
    fn grid_origins_match_the_authors() {
        assert_eq!(grid_cell_origin(1, 128), (0.0, 0.0));
        assert_eq!(grid_cell_origin(4, 128), (76.8, 0.0));
        assert_eq!(grid_cell_origin(5, 128), (0.0, 25.6));
        assert_eq!(grid_cell_origin(16, 128), (76.8, 76.8));
        assert_eq!(grid_cell_origin(6, 224), (44.8, 44.8));
        // Python: (0 - 1) % 4 = 3, (0 - 1) // 4 = -1.
        assert_eq!(grid_cell_origin(0, 128), (76.8, -25.6));
    }

    #[test]
    fn jitter_ranges_and_placement() {
        let mut dxs = std::collections::BTreeSet::new();
        let mut rots = std::collections::BTreeSet::new();
        for r in 0..1000u64 {
            let j = PasteJitter::from_random(128, r, r / 8, r * 7);
            dxs.insert(j.dx);
            assert!((-4..=3).contains(&j.dy));
            rots.insert(j.rotation_deg as i32);
        }
        assert_eq!(dxs, (-4..=3).collect());
        assert_eq!(rots, (-15..=14).collect());
        assert_eq!(PasteJitter::from_random(8, 5, 5, 0).dx, 0);

        let j = PasteJitter {
            dx: -4,
            dy: 3,
            rotation_deg: 0.0,
        };
        // 25.6 - 4 = 21.6 -> 21; 0 * 25.6 + 3 = 3; 76.8 + 3 = 79.8 -> 79.
        assert_eq!(j.top_left(2, 128), (21, 3));
        assert_eq!(j.top_left(16, 128), (72, 79));
        assert_eq!(PasteJitter::NONE.top_left(1, 128), (0, 0));

        let cut = RgbaImage::from_pixel(5, 5, Rgba([1, 2, 3, 255]));
        let mut f = bg(128, 128);
        let mask = paste_in_cell(&mut f, &cut, 6, PasteJitter::NONE);
        assert_eq!(covered(&mask), 25);
        assert_eq!(f.get_pixel(25, 25).0, [1, 2, 3]);
        assert_eq!(*f.get_pixel(24, 25), BG);
    }
}
