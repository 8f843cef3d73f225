//! Conversions from the simulator's frames to images.

use asor_world::render::Frame;
use image::{Rgb, RgbImage, Rgba, RgbaImage};

/// The frame as an RGB image.
pub fn rgb(frame: &Frame) -> RgbImage {
    RgbImage::from_raw(frame.width, frame.height, frame.rgb.clone())
        .unwrap_or_else(|| RgbImage::from_pixel(frame.width, frame.height, Rgb([0, 0, 0])))
}

/// The pixels of item `id` with a hard alpha mask (255 where the item is
/// seen at the pixel centre, 0 elsewhere).
pub fn alpha_cut(frame: &Frame, id: u16) -> RgbaImage {
    RgbaImage::from_fn(frame.width, frame.height, |x, y| {
        let i = (y * frame.width + x) as usize;
        let c = &frame.rgb[3 * i..3 * i + 3];
        let a = if frame.ids[i] == id { 255 } else { 0 };
        Rgba([c[0], c[1], c[2], a])
    })
}

/// Mask of item `id`.
pub fn mask(frame: &Frame, id: u16) -> Vec<bool> {
    frame.ids.iter().map(|&v| v == id).collect()
}
