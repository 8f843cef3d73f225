//! Model-input preprocessing: RGB frame to CHW `f32` in `[-1, 1]`.

use std::borrow::Cow;

use image::RgbImage;
use image::imageops::{self, FilterType};

/// Model-input preprocessing, done identically by trainer, evaluator and
/// camera service.
///
/// The authors' `pre_process_image` (`seed-code.md` §1) is
/// `x / 127.5 - 1`, channel-first, plus a left-right mirror and a fixed
/// keystone homography with a random shift of the crop window. Here:
///
/// * the frame is resized to `size`×`size` (triangle filter, i.e. bilinear
///   when upsampling and area-weighted when downsampling; an exact copy when
///   it already has that size);
/// * it is translated by a whole-pixel `shift` (the authors' crop jitter,
///   about ±10/224 of the width); pixels shifted in from outside are black,
///   `-1`, as PIL's perspective transform leaves them;
/// * **no mirror**: the flip compensated the authors' camera mounting and
///   would only turn our simulated camera's image around;
/// * **no fixed keystone**: it rectified the authors' oblique camera; the
///   simulated camera is already the top-down view the model should see.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Preprocess {
    /// The model input is `size`×`size` RGB.
    pub size: u32,
}

/// `x / 127.5 - 1` for every byte value, so the hot loop is a table look-up.
fn lut() -> &'static [f32; 256] {
    static LUT: std::sync::OnceLock<[f32; 256]> = std::sync::OnceLock::new();
    LUT.get_or_init(|| std::array::from_fn(|v| v as f32 / 127.5 - 1.0))
}

impl Preprocess {
    /// Length of one preprocessed image: `3 * size * size`.
    pub fn len(&self) -> usize {
        3 * (self.size as usize) * (self.size as usize)
    }

    /// Whether the output is empty (`size == 0`).
    pub fn is_empty(&self) -> bool {
        self.size == 0
    }

    /// The frame resized to `size`×`size` as the model input sees it
    /// (triangle filter; borrowed unchanged when it already has that size).
    /// The camera service does this once, so later stages get exact copies.
    pub fn resized<'a>(&self, frame: &'a RgbImage) -> Cow<'a, RgbImage> {
        if frame.dimensions() == (self.size, self.size) {
            Cow::Borrowed(frame)
        } else {
            Cow::Owned(imageops::resize(
                frame,
                self.size,
                self.size,
                FilterType::Triangle,
            ))
        }
    }

    /// RGB frame (any size) → CHW `f32` in `[-1, 1]` (`x / 127.5 - 1`),
    /// resized to `size`×`size`, translated by `shift = (dx, dy)` pixels of
    /// the output: output pixel `(x, y)` shows input pixel `(x - dx, y - dy)`
    /// (positive `dx` moves the content right), black (`-1`) where that is
    /// outside the image.
    pub fn chw(&self, frame: &RgbImage, shift: (i32, i32)) -> Vec<f32> {
        let mut out = vec![0.0; self.len()];
        self.chw_into(frame, shift, &mut out);
        out
    }

    /// [`Preprocess::chw`] into a caller buffer.
    ///
    /// # Panics
    /// If `out.len() != 3 * size * size`.
    pub fn chw_into(&self, frame: &RgbImage, shift: (i32, i32), out: &mut [f32]) {
        assert_eq!(
            out.len(),
            self.len(),
            "Preprocess::chw_into: buffer of {} for a 3x{s}x{s} image",
            out.len(),
            s = self.size
        );
        let s = self.size as usize;
        if s == 0 {
            return;
        }
        if frame.width() == 0 || frame.height() == 0 {
            out.fill(-1.0);
            return;
        }
        let img = self.resized(frame);
        let lut = lut();
        let raw = img.as_raw();
        let plane = s * s;
        let (dx, dy) = (i64::from(shift.0), i64::from(shift.1));
        let (r, rest) = out.split_at_mut(plane);
        let (g, b) = rest.split_at_mut(plane);
        for y in 0..s {
            let sy = y as i64 - dy;
            let row = y * s;
            if !(0..s as i64).contains(&sy) {
                r[row..row + s].fill(-1.0);
                g[row..row + s].fill(-1.0);
                b[row..row + s].fill(-1.0);
                continue;
            }
            let src_row = sy as usize * s;
            for x in 0..s {
                let sx = x as i64 - dx;
                let o = row + x;
                if (0..s as i64).contains(&sx) {
                    let p = 3 * (src_row + sx as usize);
                    r[o] = lut[raw[p] as usize];
                    g[o] = lut[raw[p + 1] as usize];
                    b[o] = lut[raw[p + 2] as usize];
                } else {
                    r[o] = -1.0;
                    g[o] = -1.0;
                    b[o] = -1.0;
                }
            }
        }
    }
}

/// The inverse of [`Preprocess::chw`] at the same size: CHW `f32` in
/// `[-1, 1]` (`3·s·s` values) → RGB bytes, clamped.
pub fn chw_to_rgb(v: &[f32], s: usize) -> Vec<u8> {
    let mut out = vec![0u8; 3 * s * s];
    for c in 0..3 {
        for i in 0..s * s {
            out[i * 3 + c] = (((v[c * s * s + i] + 1.0) * 127.5).clamp(0.0, 255.0)) as u8;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;

    #[test]
    fn known_pixels_give_known_floats() {
        let mut img = RgbImage::from_pixel(4, 4, Rgb([0, 255, 51]));
        img.put_pixel(1, 2, Rgb([255, 0, 102]));
        let p = Preprocess { size: 4 };
        let v = p.chw(&img, (0, 0));
        assert_eq!(v.len(), 48);
        let at = |c: usize, x: usize, y: usize| v[c * 16 + y * 4 + x];
        assert_eq!(at(0, 0, 0), -1.0);
        assert_eq!(at(1, 0, 0), 1.0);
        assert!((at(2, 0, 0) - (-0.6)).abs() < 1e-6, "{}", at(2, 0, 0));
        assert_eq!(at(0, 1, 2), 1.0);
        assert_eq!(at(1, 1, 2), -1.0);
        assert!((at(2, 1, 2) - (-0.2)).abs() < 1e-6);
        // 127.5 is not a byte: 127 and 128 straddle 0.
        let mid =
            Preprocess { size: 1 }.chw(&RgbImage::from_pixel(1, 1, Rgb([127, 128, 0])), (0, 0));
        assert!(mid[0] < 0.0 && mid[0] > -0.01 && mid[1] > 0.0 && mid[1] < 0.01);
    }

    #[test]
    fn shift_moves_content_and_fills_black() {
        let img = RgbImage::from_fn(5, 5, |x, y| Rgb([(10 * x + y) as u8 + 1, 0, 0]));
        let p = Preprocess { size: 5 };
        let base = p.chw(&img, (0, 0));
        let v = p.chw(&img, (2, -1));
        for y in 0..5i32 {
            for x in 0..5i32 {
                let (sx, sy) = (x - 2, y + 1);
                let got = v[(y * 5 + x) as usize];
                if (0..5).contains(&sx) && (0..5).contains(&sy) {
                    assert_eq!(got, base[(sy * 5 + sx) as usize], "({x},{y})");
                } else {
                    assert_eq!(got, -1.0, "({x},{y}) should be black");
                    assert_eq!(v[25 + (y * 5 + x) as usize], -1.0);
                }
            }
        }
        // A shift larger than the image leaves only black.
        assert!(p.chw(&img, (9, 0)).iter().all(|&x| x == -1.0));
        assert!(p.chw(&img, (0, i32::MIN)).iter().all(|&x| x == -1.0));
    }

    #[test]
    fn resizes_other_sizes_and_keeps_the_range() {
        let img = RgbImage::from_fn(10, 6, |x, y| Rgb([(x * 25) as u8, (y * 40) as u8, 255]));
        let p = Preprocess { size: 8 };
        let v = p.chw(&img, (1, 1));
        assert_eq!(v.len(), 3 * 64);
        assert!(v.iter().all(|x| x.is_finite() && (-1.0..=1.0).contains(x)));
        // A uniform image stays uniform (inside the shifted window).
        let u = Preprocess { size: 3 }.chw(&RgbImage::from_pixel(7, 7, Rgb([255, 0, 0])), (0, 0));
        assert!(u[..9].iter().all(|&x| (x - 1.0).abs() < 1e-6));
        assert!(u[9..].iter().all(|&x| (x + 1.0).abs() < 1e-6));
        let mut buf = vec![0.0; 27];
        Preprocess { size: 3 }.chw_into(&RgbImage::new(0, 0), (0, 0), &mut buf);
        assert!(buf.iter().all(|&x| x == -1.0));
    }

    #[test]
    #[should_panic(expected = "buffer of 5")]
    fn chw_into_checks_the_buffer() {
        Preprocess { size: 2 }.chw_into(&RgbImage::new(2, 2), (0, 0), &mut [0.0; 5]);
    }
}
