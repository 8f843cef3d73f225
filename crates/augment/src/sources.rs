//! The data a [`crate::Sampler`] draws from, opened and validated once.

use std::path::Path;
use std::sync::OnceLock;

use asor_data::cutouts::GRID_CELLS;
use asor_data::{CutoutLibrary, DataError, Dataset, Episode, EpisodeMeta, SceneObject, StillSet};
use asor_proto::TaskSpec;
use asor_proto::task::{Colour, Shape};
use asor_world::objects::ObjectKind;
use asor_world::scene::Placement;
use asor_world::view::{Look, OBJECT_ID0};
use asor_world::{Clutter, Joints, SceneSpec, Sim, SimConfig};
use image::RgbImage;

use crate::error::AugmentError;
use crate::layout::TargetMask;

/// Sub-directory of the clean demonstrations (O_D) in an `asor quickstart`
/// directory.
pub const DEMOS_DIR: &str = "demos-clean";
/// Sub-directory of the empty-table stills (O_E).
pub const EMPTY_DIR: &str = "empty";
/// Sub-directory of the cut-out library.
pub const CUTOUTS_DIR: &str = "cutouts";
/// Sub-directory of the real-clutter stills (O_RC).
pub const REAL_CLUTTER_DIR: &str = "real-clutter";
/// Sub-directory of the O_RC stills' clean twins (optional): still `i` is
/// O_RC still `i`'s scene with the target alone.
pub const REAL_CLUTTER_CLEAN_DIR: &str = "real-clutter-clean";

/// How an episode's target mask was found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MaskSource {
    /// `SceneSpec::for_task(task, clutter, seed)` rebuilt exactly the
    /// objects of `episode.json` (the way `asor sim record` makes scenes).
    Rebuilt,
    /// The scene recorded in `episode.json`'s `extra.scene` (the seed did
    /// not rebuild it, e.g. another simulator version).
    Recorded,
    /// Neither: the objects listed in `episode.json` rendered under the
    /// studio look with the arm parked (approximate: no arm occlusion, no
    /// camera jitter).
    Projected,
}

/// The target's visible pixels in an episode's first frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EpisodeTarget {
    /// The mask.
    pub mask: TargetMask,
    /// How it was found.
    pub source: MaskSource,
    /// Whether the rebuilt scene renders frame 0 byte for byte (only
    /// checked for [`MaskSource::Rebuilt`] and [`MaskSource::Recorded`]).
    pub frame0_identical: bool,
}

/// Where the training data lives: a directory laid out as `asor quickstart`
/// writes it (demo set(s), empty stills, cut-outs, real-clutter stills).
///
/// Opening validates everything and fails with an error naming the bad
/// path: a missing directory, a size that differs from the first demo set's
/// (or a non-square one), a task whose object the simulator or the cut-out
/// library does not have, a demo set without episodes, an empty still set.
#[derive(Debug)]
pub struct Sources {
    demos: Vec<Dataset>,
    /// Flat episode list: (dataset, episode in dataset).
    flat: Vec<(usize, usize)>,
    empty: StillSet,
    cutouts: CutoutLibrary,
    real_clutter: Option<StillSet>,
    /// The O_RC stills' clean twins, index for index.
    rc_twins: Option<StillSet>,
    size: u32,
    tasks: Vec<TaskSpec>,
    targets: Vec<OnceLock<EpisodeTarget>>,
    /// Decoded O_E and O_RC stills, kept once read (they are few and small).
    empty_cache: Vec<OnceLock<RgbImage>>,
    rc_cache: Vec<OnceLock<RgbImage>>,
    twin_cache: Vec<OnceLock<RgbImage>>,
}

fn check_dir(what: &'static str, path: &Path) -> Result<(), AugmentError> {
    if path.is_dir() {
        Ok(())
    } else {
        Err(AugmentError::MissingDir {
            what,
            path: path.to_owned(),
        })
    }
}

fn data_err(what: &'static str, path: &Path) -> impl FnOnce(DataError) -> AugmentError {
    let path = path.to_owned();
    move |source| AugmentError::data(what, path, source)
}

/// The object a task is about.
pub(crate) fn task_object(task: &TaskSpec) -> (Shape, Colour) {
    (task.shape, task.colour)
}

fn object_name(o: (Shape, Colour)) -> String {
    format!("{} {}", o.1.name(), o.0.name())
}

impl Sources {
    /// Opens `dir/demos-clean`, `dir/empty`, `dir/cutouts` and
    /// `dir/real-clutter` (all four required), and the O_RC stills' clean
    /// twins in `dir/real-clutter-clean` where that directory exists.
    pub fn open(dir: &Path) -> Result<Sources, AugmentError> {
        check_dir("data directory", dir)?;
        let s = Sources::open_parts(
            &[&dir.join(DEMOS_DIR)],
            &dir.join(EMPTY_DIR),
            &dir.join(CUTOUTS_DIR),
            Some(&dir.join(REAL_CLUTTER_DIR)),
        )?;
        let twins = dir.join(REAL_CLUTTER_CLEAN_DIR);
        if twins.exists() {
            s.with_clean_twins(&twins)
        } else {
            Ok(s)
        }
    }

    /// Adds the O_RC stills' clean twins from `dir`: a still set of the
    /// same size holding exactly as many stills as the O_RC set, each with
    /// the same task.
    pub fn with_clean_twins(mut self, dir: &Path) -> Result<Sources, AugmentError> {
        const WHAT: &str = "real-clutter clean twin set";
        let Some(rc) = &self.real_clutter else {
            return Err(AugmentError::Config(format!(
                "{}: clean twins need the real-clutter still set",
                dir.display()
            )));
        };
        check_dir(WHAT, dir)?;
        let t = StillSet::open(dir).map_err(data_err(WHAT, dir))?;
        let found = t.manifest().image_size();
        if found != (self.size, self.size) {
            return Err(AugmentError::ImageSize {
                what: WHAT,
                path: dir.to_owned(),
                found,
                reference: rc.frame_path(0),
                expected: (self.size, self.size),
            });
        }
        if t.len() != rc.len() {
            return Err(AugmentError::Config(format!(
                "{}: {} clean twins for {} real-clutter stills",
                dir.display(),
                t.len(),
                rc.len()
            )));
        }
        if let Some(i) = (0..t.len()).find(|&i| t.labels()[i].task != rc.labels()[i].task) {
            return Err(AugmentError::Config(format!(
                "{}: twin {i} has another task than real-clutter still {i}",
                dir.display()
            )));
        }
        self.twin_cache = (0..t.len()).map(|_| OnceLock::new()).collect();
        self.rc_twins = Some(t);
        Ok(self)
    }

    /// Opens the given parts: one or more demo sets (their episodes are
    /// concatenated in the order given), the O_E stills, the cut-out
    /// library and optionally the O_RC stills.
    pub fn open_parts(
        demos: &[&Path],
        empty: &Path,
        cutouts: &Path,
        real_clutter: Option<&Path>,
    ) -> Result<Sources, AugmentError> {
        if demos.is_empty() {
            return Err(AugmentError::NoDemos);
        }
        let mut sets = Vec::new();
        for &d in demos {
            check_dir("demo set", d)?;
            let ds = Dataset::open(d).map_err(data_err("demo set", d))?;
            if ds.is_empty() {
                return Err(AugmentError::NoEpisodes { path: d.to_owned() });
            }
            sets.push(ds);
        }
        let reference = demos[0].to_owned();
        let expected = sets[0].manifest().image_size();
        if expected.0 != expected.1 || expected.0 == 0 {
            return Err(AugmentError::NotSquare {
                what: "demo set",
                path: reference,
                found: expected,
            });
        }
        let same_size = |what: &'static str, path: &Path, found: (u32, u32)| {
            if found == expected {
                Ok(())
            } else {
                Err(AugmentError::ImageSize {
                    what,
                    path: path.to_owned(),
                    found,
                    reference: reference.clone(),
                    expected,
                })
            }
        };
        for (ds, &d) in sets.iter().zip(demos) {
            same_size("demo set", d, ds.manifest().image_size())?;
        }

        check_dir("empty-table still set", empty)?;
        let empty_set = StillSet::open(empty).map_err(data_err("empty-table still set", empty))?;
        same_size(
            "empty-table still set",
            empty,
            empty_set.manifest().image_size(),
        )?;
        if empty_set.is_empty() {
            return Err(AugmentError::NoStills {
                what: "empty-table still set",
                path: empty.to_owned(),
            });
        }

        check_dir("cut-out library", cutouts)?;
        let lib = CutoutLibrary::open(cutouts).map_err(data_err("cut-out library", cutouts))?;
        same_size("cut-out library", cutouts, lib.manifest().image_size())?;
        for o in lib.objects() {
            let cells: Vec<u8> = (1..=GRID_CELLS)
                .filter(|&c| lib.get(o.0, o.1, c).is_none())
                .collect();
            if !cells.is_empty() {
                return Err(AugmentError::MissingCutouts {
                    path: cutouts.to_owned(),
                    object: object_name(o),
                    cells,
                });
            }
        }

        let rc = match real_clutter {
            None => None,
            Some(p) => {
                check_dir("real-clutter still set", p)?;
                let s = StillSet::open(p).map_err(data_err("real-clutter still set", p))?;
                same_size("real-clutter still set", p, s.manifest().image_size())?;
                if s.is_empty() {
                    return Err(AugmentError::NoStills {
                        what: "real-clutter still set",
                        path: p.to_owned(),
                    });
                }
                Some(s)
            }
        };

        let mut flat = Vec::new();
        let mut tasks = Vec::new();
        let objects = lib.objects();
        for (di, ds) in sets.iter().enumerate() {
            for (ei, ep) in ds.episodes().iter().enumerate() {
                let task = ep.meta().task;
                let unknown = |reason: String| AugmentError::UnknownTask {
                    path: ep.dir().to_owned(),
                    task: task.to_string(),
                    reason,
                };
                if ObjectKind::find(task.shape, task.colour).is_none() {
                    return Err(unknown("the simulator has no such object".into()));
                }
                if !objects.contains(&task_object(&task)) {
                    return Err(unknown(format!(
                        "the cut-out library {} has no {}",
                        cutouts.display(),
                        object_name(task_object(&task))
                    )));
                }
                if !tasks.contains(&task) {
                    tasks.push(task);
                }
                flat.push((di, ei));
            }
        }
        let targets = flat.iter().map(|_| OnceLock::new()).collect();
        let empty_cache = (0..empty_set.len()).map(|_| OnceLock::new()).collect();
        let rc_cache = (0..rc.as_ref().map_or(0, StillSet::len))
            .map(|_| OnceLock::new())
            .collect();
        Ok(Sources {
            demos: sets,
            flat,
            empty: empty_set,
            cutouts: lib,
            real_clutter: rc,
            rc_twins: None,
            size: expected.0,
            tasks,
            targets,
            empty_cache,
            rc_cache,
            twin_cache: Vec::new(),
        })
    }

    /// Side of the (square) source images.
    pub fn image_size(&self) -> u32 {
        self.size
    }

    /// The tasks present in the demos, in order of first appearance.
    pub fn tasks(&self) -> Vec<TaskSpec> {
        self.tasks.clone()
    }

    /// The demo sets, in the order given.
    pub fn demos(&self) -> &[Dataset] {
        &self.demos
    }

    /// Number of episodes over all demo sets.
    pub fn episode_count(&self) -> usize {
        self.flat.len()
    }

    /// Episode `i` of the concatenation of all demo sets (the numbering of
    /// [`crate::Batch::episode`]).
    pub fn episode(&self, i: usize) -> Option<&Episode> {
        let &(d, e) = self.flat.get(i)?;
        self.demos[d].episode(e)
    }

    /// The empty-table stills (O_E).
    pub fn empty(&self) -> &StillSet {
        &self.empty
    }

    /// The cut-out library.
    pub fn cutouts(&self) -> &CutoutLibrary {
        &self.cutouts
    }

    /// The real-clutter stills (O_RC), if given.
    pub fn real_clutter(&self) -> Option<&StillSet> {
        self.real_clutter.as_ref()
    }

    /// O_E still `i`, decoded on first use and kept in memory.
    pub fn empty_frame(&self, i: usize) -> Result<&RgbImage, AugmentError> {
        cached_still(&self.empty, &self.empty_cache, i, "empty-table still")
    }

    /// O_RC still `i`, decoded on first use and kept in memory; an error if
    /// there is no O_RC set.
    pub fn real_clutter_frame(&self, i: usize) -> Result<&RgbImage, AugmentError> {
        match &self.real_clutter {
            Some(set) => cached_still(set, &self.rc_cache, i, "real-clutter still"),
            None => Err(AugmentError::Config("no real-clutter still set".into())),
        }
    }

    /// Whether the O_RC stills have clean twins.
    pub fn has_clean_twins(&self) -> bool {
        self.rc_twins.is_some()
    }

    /// O_RC still `i`'s clean twin, decoded on first use and kept; an
    /// error if there are no twins.
    pub fn clean_twin_frame(&self, i: usize) -> Result<&RgbImage, AugmentError> {
        match &self.rc_twins {
            Some(set) => cached_still(set, &self.twin_cache, i, "clean twin"),
            None => Err(AugmentError::Config(
                "no clean twins of the real-clutter stills".into(),
            )),
        }
    }

    /// The target's visible pixels in the first frame of episode `i`,
    /// computed on first use (one render) and cached. `None` if `i` is out
    /// of range.
    pub fn episode_target(&self, i: usize) -> Option<&EpisodeTarget> {
        let ep = self.episode(i)?;
        Some(self.targets[i].get_or_init(|| episode_target(ep, self.size)))
    }
}

fn cached_still<'a>(
    set: &StillSet,
    cache: &'a [OnceLock<RgbImage>],
    i: usize,
    what: &'static str,
) -> Result<&'a RgbImage, AugmentError> {
    let cell = cache.get(i).ok_or_else(|| {
        AugmentError::Config(format!(
            "{what} {i} out of range (the set has {})",
            set.len()
        ))
    })?;
    if let Some(img) = cell.get() {
        return Ok(img);
    }
    let img = set
        .frame(i)
        .map_err(|source| AugmentError::data(what, set.frame_path(i), source))?;
    Ok(cell.get_or_init(|| img))
}

fn objects_match(spec: &SceneSpec, objects: &[SceneObject]) -> bool {
    spec.objects.len() == objects.len()
        && spec.objects.iter().zip(objects).all(|(p, o)| {
            p.kind.shape == o.shape
                && p.kind.colour == o.colour
                && (p.x - o.x).abs() <= 1e-6
                && (p.y - o.y).abs() <= 1e-6
                && (p.yaw - o.yaw).abs() <= 1e-6
        })
}

/// The scene of an episode: rebuilt from its seed as `asor sim record`
/// does, else the recorded `extra.scene`, else a projection of the listed
/// objects.
pub(crate) fn episode_scene(meta: &EpisodeMeta) -> (SceneSpec, MaskSource) {
    let n = meta.clutter.min(7) as u8;
    // `for_task` draws the clutter count with one `below` call whatever the
    // range, so a fixed count reproduces a scene recorded with any range.
    let clutter = Clutter::exactly(n);
    if let Ok(spec) = SceneSpec::for_task(meta.task, clutter, meta.seed)
        && objects_match(&spec, &meta.objects)
    {
        return (spec, MaskSource::Rebuilt);
    }
    if let Some(v) = meta.extra.get("scene")
        && let Ok(spec) = <SceneSpec as serde::Deserialize>::deserialize(v)
        && objects_match(&spec, &meta.objects)
    {
        return (spec, MaskSource::Recorded);
    }
    let objects: Vec<Placement> = meta
        .objects
        .iter()
        .filter_map(|o| {
            ObjectKind::find(o.shape, o.colour).map(|kind| Placement {
                kind,
                x: o.x,
                y: o.y,
                yaw: o.yaw,
            })
        })
        .collect();
    let target = objects
        .iter()
        .position(|p| (p.kind.shape, p.kind.colour) == task_object(&meta.task));
    let spec = SceneSpec {
        seed: meta.seed,
        task: Some(meta.task),
        objects,
        target,
        arm: Joints::home(),
        look: Look::studio(),
    };
    (spec, MaskSource::Projected)
}

fn episode_target(ep: &Episode, size: u32) -> EpisodeTarget {
    let (spec, source) = episode_scene(ep.meta());
    let frame = Sim::new(&spec, SimConfig::default()).render(size);
    let pixels = match spec.target {
        Some(t) => {
            let id = OBJECT_ID0 + t as u16;
            frame.ids.iter().map(|&v| v == id).collect()
        }
        None => vec![false; (size * size) as usize],
    };
    let frame0_identical = source != MaskSource::Projected
        && ep
            .frame(0)
            .is_ok_and(|f| f.as_raw().as_slice() == frame.rgb.as_slice());
    EpisodeTarget {
        mask: TargetMask::new(frame.width, frame.height, pixels),
        source,
        frame0_identical,
    }
}
