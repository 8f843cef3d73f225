//! Small generated data directories for the tests, laid out as
//! `asor quickstart` writes them and recorded the way `asor sim record`
//! records (same seeds, same scene builders, same cut-out rule).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use asor_data::{
    Cutout, CutoutWriter, DatasetKind, DatasetWriter, EpisodeMeta, ManifestHeader, SceneObject,
    Step, StillLabel, StillsWriter,
};
use asor_proto::TaskSpec;
use asor_world::expert::Expert;
use asor_world::objects::ObjectKind;
use asor_world::render::Frame;
use asor_world::view::OBJECT_ID0;
use asor_world::{Clutter, SIM_VERSION, SceneSpec, Sim, SimConfig};
use image::{Rgb, RgbImage, Rgba, RgbaImage};

use crate::sources::{CUTOUTS_DIR, DEMOS_DIR, EMPTY_DIR, REAL_CLUTTER_CLEAN_DIR, REAL_CLUTTER_DIR};

/// Bump when the fixture's content changes.
const FIXTURE_VERSION: u32 = 2;

/// Tasks of the fixture's demos: a pick-up and a push.
pub const TASKS: [TaskSpec; 2] = [TaskSpec::PAPER[0], TaskSpec::PAPER[8]];
/// Episodes per task.
pub const EPISODES: usize = 2;
/// Frames per episode.
pub const FRAMES: usize = 21;
/// Stills per still set.
pub const STILLS: usize = 6;

/// A unique directory under the system temp dir, removed on drop.
pub struct TempDir(PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> TempDir {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let p = std::env::temp_dir().join(format!("asor-augment-{tag}-{}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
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

fn rgb(frame: &Frame) -> RgbImage {
    RgbImage::from_raw(frame.width, frame.height, frame.rgb.clone())
        .unwrap_or_else(|| RgbImage::from_pixel(frame.width, frame.height, Rgb([0, 0, 0])))
}

fn alpha_cut(frame: &Frame, id: u16) -> RgbaImage {
    RgbaImage::from_fn(frame.width, frame.height, |x, y| {
        let i = (y * frame.width + x) as usize;
        let c = &frame.rgb[3 * i..3 * i + 3];
        let a = if frame.ids[i] == id { 255 } else { 0 };
        Rgba([c[0], c[1], c[2], a])
    })
}

fn header(kind: DatasetKind, size: u32) -> ManifestHeader {
    let mut h = ManifestHeader::new(kind, size, size);
    h.simulator = SIM_VERSION.to_owned();
    h.command_line = "asor-augment test fixture".into();
    h
}

fn objects_of(spec: &SceneSpec) -> Vec<SceneObject> {
    spec.objects
        .iter()
        .map(|p| SceneObject {
            shape: p.kind.shape,
            colour: p.kind.colour,
            x: p.x,
            y: p.y,
            yaw: p.yaw,
        })
        .collect()
}

fn label(task: Option<TaskSpec>, sim: &Sim, spec: &SceneSpec) -> StillLabel {
    let r = sim.joints().to_pulses().to_dataset_row(sim.joints().grip);
    StillLabel {
        task,
        gripper: r[0],
        joints: [r[1], r[2], r[3], r[4], r[5], r[6]],
        objects: objects_of(spec),
    }
}

/// Writes a demo set: `episodes` episodes of each task, the first `frames`
/// frames of the expert's demonstration.
pub fn write_demos(dir: &Path, size: u32, tasks: &[TaskSpec], episodes: usize, frames: usize) {
    let mut h = header(DatasetKind::Demos, size);
    h.tasks = tasks.to_vec();
    let mut w = DatasetWriter::create(dir, h).unwrap();
    for (ti, task) in tasks.iter().enumerate() {
        for i in 0..episodes {
            let seed = 1000 + 17 * ti as u64 + i as u64;
            let spec = SceneSpec::for_task(*task, Clutter::NONE, seed).unwrap();
            let mut sim = Sim::new(&spec, SimConfig::default());
            let mut expert = Expert::new(*task, seed);
            let mut meta = EpisodeMeta::new(*task, seed);
            meta.objects = objects_of(&spec);
            meta.extra = serde_json::json!({ "scene": serde_json::to_value(&spec).unwrap() });
            let mut ep = w.begin_episode(meta).unwrap();
            let mut k = 0u64;
            // The first `frames` frames of the demonstration (the loop of
            // `run_episode`, cut short).
            while (k as usize) < frames {
                let act = expert.act(&sim);
                let r = act.pulses.to_dataset_row(act.open);
                let step = Step {
                    timestamp: k,
                    task: task.action.code(),
                    user: 0,
                    gripper: r[0],
                    joints: [r[1], r[2], r[3], r[4], r[5], r[6]],
                };
                ep.push(&rgb(&sim.render(size)), step).unwrap();
                k += 1;
                if act.done {
                    break;
                }
                sim.command(&act.pulses);
                sim.step();
            }
            assert_eq!(k as usize, frames, "the expert finished early");
            ep.finish().unwrap();
        }
    }
}

/// Writes `count` O_E stills.
pub fn write_empty(dir: &Path, size: u32, count: usize) {
    let mut w = StillsWriter::create(dir, header(DatasetKind::Empty, size)).unwrap();
    for i in 0..count {
        let spec = SceneSpec::empty(7_919 + i as u64);
        let mut sim = Sim::new(&spec, SimConfig::default());
        w.push(&rgb(&sim.render(size)), &label(None, &sim, &spec))
            .unwrap();
    }
    w.finish().unwrap();
}

/// Writes `count` O_RC stills, cycling through `tasks`; with `twins`,
/// their clean twins (the target alone) there.
pub fn write_real_clutter(
    dir: &Path,
    twins: Option<&Path>,
    size: u32,
    tasks: &[TaskSpec],
    count: usize,
) {
    let mut w = StillsWriter::create(dir, header(DatasetKind::RealClutter, size)).unwrap();
    let mut tw =
        twins.map(|t| StillsWriter::create(t, header(DatasetKind::RealClutter, size)).unwrap());
    for i in 0..count {
        let task = tasks[i % tasks.len()];
        let spec = SceneSpec::real_clutter(task, 3, 500 + i as u64).unwrap();
        let mut sim = Sim::new(&spec, SimConfig::default());
        w.push(&rgb(&sim.render(size)), &label(Some(task), &sim, &spec))
            .unwrap();
        if let Some(tw) = tw.as_mut() {
            let clean = spec.target_alone();
            let mut sim = Sim::new(&clean, SimConfig::default());
            tw.push(&rgb(&sim.render(size)), &label(Some(task), &sim, &clean))
                .unwrap();
        }
    }
    w.finish().unwrap();
    if let Some(tw) = tw {
        tw.finish().unwrap();
    }
}

/// Writes the cut-out library of `objects` at all 16 cells.
pub fn write_cutouts(dir: &Path, size: u32, objects: &[ObjectKind]) {
    let mut w = CutoutWriter::create(dir, header(DatasetKind::Cutouts, size)).unwrap();
    for &kind in objects {
        for cell in 1..=16u8 {
            let spec = SceneSpec::cutout(kind, cell);
            let frame = Sim::new(&spec, SimConfig::default()).render(size);
            let c = Cutout::from_frame(
                kind.shape,
                kind.colour,
                cell,
                &alpha_cut(&frame, OBJECT_ID0),
            )
            .unwrap_or_else(|| panic!("{} invisible at cell {cell}", kind.slug()));
            w.add(&c).unwrap();
        }
    }
    w.finish().unwrap();
}

/// Writes a full data directory into `dir`.
pub fn write_all(dir: &Path, size: u32) {
    write_demos(&dir.join(DEMOS_DIR), size, &TASKS, EPISODES, FRAMES);
    write_empty(&dir.join(EMPTY_DIR), size, STILLS);
    write_cutouts(&dir.join(CUTOUTS_DIR), size, &ObjectKind::ALL);
    write_real_clutter(
        &dir.join(REAL_CLUTTER_DIR),
        Some(&dir.join(REAL_CLUTTER_CLEAN_DIR)),
        size,
        &TASKS[..1],
        STILLS,
    );
}

/// The shared, read-only data directory at `size`, built once per machine
/// (keyed by fixture and simulator version) and reused by later runs.
pub fn shared(size: u32) -> PathBuf {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _guard = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let key: String = SIM_VERSION
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
        .collect();
    let dir = std::env::temp_dir().join(format!(
        "asor-augment-fixture-v{FIXTURE_VERSION}-{key}-{size}"
    ));
    if dir.join(REAL_CLUTTER_DIR).join("manifest.json").is_file() {
        return dir;
    }
    let tmp = std::env::temp_dir().join(format!(
        ".asor-augment-fixture-{}-{size}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).unwrap();
    write_all(&tmp, size);
    if std::fs::rename(&tmp, &dir).is_err() {
        // Another process won the race: use its copy.
        let _ = std::fs::remove_dir_all(&tmp);
    }
    dir
}

/// Copies a directory tree (for tests that damage a fixture).
pub fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let p = e.path();
        let q = to.join(e.file_name());
        if p.is_dir() {
            copy_tree(&p, &q);
        } else {
            std::fs::copy(&p, &q).unwrap();
        }
    }
}
