//! Helpers shared by the unit tests.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use asor_proto::task::{Colour, Shape, TaskSpec};
use image::{Rgb, RgbImage};

use crate::csv::Step;
use crate::episode::{EpisodeMeta, SceneObject};
use crate::manifest::{DatasetKind, ManifestHeader};

/// A unique directory under the system temp dir, removed on drop.
pub struct TempDir(PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> TempDir {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.subsec_nanos());
        let p = std::env::temp_dir().join(format!(
            "asor-data-{tag}-{}-{n}-{nanos}",
            std::process::id()
        ));
        std::fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }

    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A frame whose every pixel depends on its position and on `seed`.
pub fn frame(w: u32, h: u32, seed: u8) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        Rgb([
            (x as u8).wrapping_mul(17).wrapping_add(seed),
            (y as u8)
                .wrapping_mul(29)
                .wrapping_add(seed.wrapping_mul(3)),
            seed ^ (x as u8 + y as u8),
        ])
    })
}

/// A `demos` header for frames of `w`×`h`.
pub fn header(w: u32, h: u32) -> ManifestHeader {
    let mut h = ManifestHeader::new(DatasetKind::Demos, w, h);
    h.tasks = vec![TaskSpec::PAPER[0]];
    h.seed = 7;
    h.simulator = "asor-world test".into();
    h.clutter = "none".into();
    h.command_line = "cargo test".into();
    h
}

/// Metadata with one object, the target.
pub fn meta(task: TaskSpec) -> EpisodeMeta {
    let mut m = EpisodeMeta::new(task, 1);
    m.objects = vec![SceneObject {
        shape: task.shape,
        colour: task.colour,
        x: 0.1,
        y: -0.2,
        yaw: 0.3,
    }];
    m
}

/// A step with awkward floats that depend on `i`.
pub fn step(timestamp: u64, task: TaskSpec, i: usize) -> Step {
    let f = i as f32;
    Step {
        timestamp,
        task: task.action.code(),
        user: 2,
        gripper: if i.is_multiple_of(3) { 1.0 } else { 0.1 * f },
        joints: [0.75 + f / 3.0, 0.8, 0.625 - f / 7.0, 0.7, 0.675, 0.0],
    }
}

/// A shape/colour pair for tests that need one.
pub const RED_BOWL: (Shape, Colour) = (Shape::Bowl, Colour::Red);
