//! Layouts of pasted cut-outs: which objects, at which grid cells, with
//! which jitter; drawing them the authors' way and pasting them.
//!
//! The authors (`Gdataset.mix_image`, `seed-code.md` §4) draw
//! `randint(1, 2)` distinct distractor objects among those that are not the
//! target, each at its own grid cell (cells without replacement), with an
//! offset of `randint(size//16) - size//32` pixels per axis and a rotation
//! of `randint(30) - 15` degrees, and hard-paste them with the alpha mask.
//! [`asor_data::paste_in_cell`] and [`PasteJitter::from_random`] do the
//! paste; this module draws the layout and adds one rule of ours: a layout
//! that would hide more than half of the target's visible pixels is
//! redrawn.

use asor_data::cutouts::GRID_CELLS;
use asor_data::{CutoutLibrary, PasteJitter, paste_in_cell};
use asor_proto::task::{Colour, Shape};
use asor_world::Rng;
use image::imageops::{self, FilterType};
use image::{GrayImage, RgbImage, RgbaImage};
use serde::{Deserialize, Serialize};
use std::borrow::Cow;

/// Tries per distractor count before a layout with one object fewer is
/// tried (see [`draw_layout`]).
pub const LAYOUT_TRIES: usize = 24;

/// One pasted object.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct LayoutItem {
    /// Object shape.
    pub shape: Shape,
    /// Object colour.
    pub colour: Colour,
    /// Grid cell 1..=16 (row-major 4×4); also selects the cut-out, which
    /// was photographed (rendered) at that cell.
    pub cell: u8,
    /// The three random integers of [`PasteJitter::from_random`] (x offset,
    /// y offset, rotation), kept raw so the same layout can be pasted into
    /// frames of any size.
    pub draws: [u64; 3],
}

impl LayoutItem {
    /// The authors' jitter for a frame of width `image_size`.
    pub fn jitter(&self, image_size: u32) -> PasteJitter {
        PasteJitter::from_random(image_size, self.draws[0], self.draws[1], self.draws[2])
    }

    /// The object as `(shape, colour)`.
    pub fn object(&self) -> (Shape, Colour) {
        (self.shape, self.colour)
    }
}

/// A set of pasted objects, pasted in order (later ones on top).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Layout {
    /// The objects.
    pub items: Vec<LayoutItem>,
}

impl Layout {
    /// Number of objects.
    pub fn len(&self) -> usize {
        self.items.len()
    }

    /// Whether nothing is pasted.
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }
}

/// Pastes one item onto `frame` (cut-out resized if the library's frame
/// size differs from the frame's); returns its mask. An item whose cut-out
/// is not in the library pastes nothing.
pub fn paste_item(frame: &mut RgbImage, lib: &CutoutLibrary, item: &LayoutItem) -> GrayImage {
    let Some(cut) = lib.get(item.shape, item.colour, item.cell) else {
        return GrayImage::new(frame.width(), frame.height());
    };
    let rgba: Cow<'_, RgbaImage> = if cut.frame_size == frame.dimensions() {
        Cow::Borrowed(&cut.rgba)
    } else {
        Cow::Owned(rescale(&cut.rgba, cut.frame_size, frame.dimensions()))
    };
    paste_in_cell(frame, &rgba, item.cell, item.jitter(frame.width()))
}

/// Pastes every item of `layout`; returns the union of their masks
/// (255 where anything was pasted).
pub fn paste_layout(frame: &mut RgbImage, lib: &CutoutLibrary, layout: &Layout) -> GrayImage {
    let mut union = GrayImage::new(frame.width(), frame.height());
    for item in &layout.items {
        let m = paste_item(frame, lib, item);
        for (u, v) in union.iter_mut().zip(m.iter()) {
            *u |= *v;
        }
    }
    union
}

/// Resizes a cut-out made for frames of `from` to frames of `to`, on
/// premultiplied colour so the transparent background never bleeds into
/// the edge.
fn rescale(rgba: &RgbaImage, from: (u32, u32), to: (u32, u32)) -> RgbaImage {
    let sx = f64::from(to.0) / f64::from(from.0.max(1));
    let sy = f64::from(to.1) / f64::from(from.1.max(1));
    let w = ((f64::from(rgba.width()) * sx).round() as u32).max(1);
    let h = ((f64::from(rgba.height()) * sy).round() as u32).max(1);
    let mut pre = rgba.clone();
    for p in pre.pixels_mut() {
        let a = u16::from(p[3]);
        for k in 0..3 {
            p[k] = ((u16::from(p[k]) * a + 127) / 255) as u8;
        }
    }
    let mut out = imageops::resize(&pre, w, h, FilterType::Triangle);
    for p in out.pixels_mut() {
        let a = u16::from(p[3]);
        for k in 0..3 {
            if let Some(v) = (u16::from(p[k]) * 255 + a / 2).checked_div(a) {
                p[k] = v.min(255) as u8;
            }
        }
    }
    out
}

/// Visible pixels of the target in a frame: a row-major mask and its count.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TargetMask {
    /// Frame width.
    pub width: u32,
    /// Frame height.
    pub height: u32,
    /// `true` where the target is seen.
    pub pixels: Vec<bool>,
    /// Number of `true` pixels.
    pub count: usize,
}

impl TargetMask {
    /// A mask from a row-major `bool` vector.
    pub fn new(width: u32, height: u32, pixels: Vec<bool>) -> TargetMask {
        let count = pixels.iter().filter(|&&b| b).count();
        TargetMask {
            width,
            height,
            pixels,
            count,
        }
    }

    /// The pixels of a paste mask (non-zero = target).
    pub fn from_gray(mask: &GrayImage) -> TargetMask {
        TargetMask::new(
            mask.width(),
            mask.height(),
            mask.iter().map(|&v| v != 0).collect(),
        )
    }

    /// How many target pixels `cover` (non-zero = covered) hides.
    pub fn covered_by(&self, cover: &GrayImage) -> usize {
        if cover.dimensions() != (self.width, self.height) {
            return 0;
        }
        self.pixels
            .iter()
            .zip(cover.iter())
            .filter(|&(&t, &c)| t && c != 0)
            .count()
    }

    /// The coverage rule: `cover` hides at most half of the visible target
    /// pixels (always true for a target that is not visible).
    pub fn allows(&self, cover: &GrayImage) -> bool {
        2 * self.covered_by(cover) <= self.count
    }
}

/// What [`draw_layout`] must respect.
#[derive(Debug, Clone, Copy)]
pub struct LayoutRules<'a> {
    /// Objects to draw from (distinct objects are drawn without
    /// replacement); the caller leaves the target out.
    pub objects: &'a [(Shape, Colour)],
    /// Cells that are taken (e.g. by a pasted target).
    pub taken_cells: &'a [u8],
    /// The target's visible pixels, if known: a layout whose union mask
    /// hides more than half of them is rejected.
    pub target: Option<&'a TargetMask>,
    /// Frame size the coverage is measured at (the library's frame size
    /// when `target` is `None` is fine: nothing is measured then).
    pub frame_size: (u32, u32),
}

/// Draws a layout of `count` objects (fewer if fewer objects or free cells
/// exist): distinct objects from `rules.objects`, distinct free cells, the
/// authors' jitter. If a target mask is given, a draw whose pasted union
/// hides more than half of the target is rejected and redrawn, up to
/// [`LAYOUT_TRIES`] times per count, then with one object fewer, down to an
/// empty layout (which always passes).
pub fn draw_layout(
    rng: &mut Rng,
    lib: &CutoutLibrary,
    count: usize,
    rules: &LayoutRules<'_>,
) -> Layout {
    let free: Vec<u8> = (1..=GRID_CELLS)
        .filter(|c| !rules.taken_cells.contains(c))
        .collect();
    let count = count.min(rules.objects.len()).min(free.len());
    for n in (1..=count).rev() {
        for _ in 0..LAYOUT_TRIES {
            let layout = draw_once(rng, n, rules.objects, &free);
            match rules.target {
                None => return layout,
                Some(t) => {
                    let (w, h) = rules.frame_size;
                    let mut scratch = RgbImage::new(w, h);
                    if t.allows(&paste_layout(&mut scratch, lib, &layout)) {
                        return layout;
                    }
                }
            }
        }
    }
    Layout::default()
}

/// `n` distinct objects at `n` distinct cells of `free`, with jitter draws;
/// no checks.
pub(crate) fn draw_once(
    rng: &mut Rng,
    n: usize,
    objects: &[(Shape, Colour)],
    free: &[u8],
) -> Layout {
    let mut objs = objects.to_vec();
    let mut cells = free.to_vec();
    partial_shuffle(rng, &mut objs, n);
    partial_shuffle(rng, &mut cells, n);
    Layout {
        items: (0..n)
            .map(|k| LayoutItem {
                shape: objs[k].0,
                colour: objs[k].1,
                cell: cells[k],
                draws: [rng.next_u64(), rng.next_u64(), rng.next_u64()],
            })
            .collect(),
    }
}

/// Moves `n` uniformly drawn elements, in random order, to the front.
fn partial_shuffle<T>(rng: &mut Rng, v: &mut [T], n: usize) {
    for i in 0..n.min(v.len()) {
        let j = i + rng.below(v.len() - i);
        v.swap(i, j);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn partial_shuffle_draws_distinct_elements() {
        let mut rng = Rng::new(3);
        let mut seen = std::collections::BTreeSet::new();
        for _ in 0..200 {
            let mut v: Vec<u8> = (1..=16).collect();
            partial_shuffle(&mut rng, &mut v, 3);
            assert!(v[0] != v[1] && v[1] != v[2] && v[0] != v[2]);
            seen.insert(v[0]);
            let mut s = v.clone();
            s.sort();
            assert_eq!(s, (1..=16).collect::<Vec<u8>>());
        }
        assert_eq!(seen.len(), 16);
    }

    #[test]
    fn rescale_keeps_the_colour_of_opaque_cutouts() {
        let c = RgbaImage::from_fn(8, 6, |x, _| {
            image::Rgba([200, 10, 30, if x < 6 { 255 } else { 0 }])
        });
        let r = rescale(&c, (32, 32), (64, 64));
        assert_eq!(r.dimensions(), (16, 12));
        for p in r.pixels().filter(|p| p[3] == 255) {
            assert_eq!(&p.0[..3], &[200, 10, 30]);
        }
        assert!(r.pixels().filter(|p| p[3] >= 128).count() > 100);
    }

    #[test]
    fn target_mask_rule_is_at_most_half() {
        let t = TargetMask::new(4, 1, vec![true, true, true, false]);
        let cover = |v: [u8; 4]| GrayImage::from_raw(4, 1, v.to_vec()).unwrap();
        assert!(t.allows(&cover([255, 0, 0, 255])));
        assert_eq!(t.covered_by(&cover([255, 255, 0, 255])), 2);
        assert!(!t.allows(&cover([255, 255, 0, 0])));
        let none = TargetMask::new(4, 1, vec![false; 4]);
        assert!(none.allows(&cover([255; 4])));
    }
}
