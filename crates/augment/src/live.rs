//! Live synthetic clutter for the augmentor service.

use asor_data::CutoutLibrary;
use asor_proto::TaskSpec;
use asor_proto::task::{Colour, Shape};
use asor_world::Rng;
use image::{GrayImage, RgbImage};

use crate::layout::{Layout, LayoutRules, draw_layout, paste_layout};
use crate::sources::task_object;

/// Live augmentation for the augmentor service: pastes synthetic clutter
/// into a running camera stream, the same layout on every frame while the
/// layout is kept (as the authors keep one layout over a demo sequence).
///
/// The target's pixels in a live frame are unknown here, so the
/// coverage rule of the sampler is not applied; the layout only avoids the
/// target's object.
#[derive(Debug, Clone)]
pub struct LiveClutter {
    cutouts: CutoutLibrary,
    count: (usize, usize),
    rng: Rng,
    layout: Layout,
    target: Option<TaskSpec>,
}

impl LiveClutter {
    /// A live augmentor pasting `count.0..=count.1` distractors (clamped to
    /// what the library and the 16 cells allow; a reversed range is read
    /// as its minimum), drawn from `seed`. It starts with an empty layout:
    /// call [`LiveClutter::new_layout`] once the task is known.
    pub fn new(cutouts: CutoutLibrary, count: (usize, usize), seed: u64) -> LiveClutter {
        LiveClutter {
            cutouts,
            count: (count.0, count.1.max(count.0)),
            rng: Rng::derive(seed, 0x11FE),
            layout: Layout::default(),
            target: None,
        }
    }

    /// Draws a new set of objects, cells and jitter, never the target's
    /// object (any object when `target` is `None`).
    pub fn new_layout(&mut self, target: Option<TaskSpec>) {
        self.target = target;
        let exclude = target.as_ref().map(task_object);
        let objects: Vec<(Shape, Colour)> = self
            .cutouts
            .objects()
            .into_iter()
            .filter(|&o| Some(o) != exclude)
            .collect();
        let n = self.count.0 + self.rng.below(self.count.1 - self.count.0 + 1);
        self.layout = draw_layout(
            &mut self.rng,
            &self.cutouts,
            n,
            &LayoutRules {
                objects: &objects,
                taken_cells: &[],
                target: None,
                frame_size: self.cutouts.manifest().image_size(),
            },
        );
    }

    /// Pastes the current layout (cut-outs resized to the frame if its size
    /// differs from the library's).
    pub fn apply(&self, frame: &mut RgbImage) {
        self.apply_mask(frame);
    }

    /// [`LiveClutter::apply`], returning the mask of the pasted pixels.
    pub fn apply_mask(&self, frame: &mut RgbImage) -> GrayImage {
        paste_layout(frame, &self.cutouts, &self.layout)
    }

    /// The current layout.
    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// The target the current layout avoids.
    pub fn target(&self) -> Option<TaskSpec> {
        self.target
    }

    /// The cut-out library.
    pub fn cutouts(&self) -> &CutoutLibrary {
        &self.cutouts
    }
}
