//! Deterministic training batches of the five ASOR image streams.

use asor_proto::TaskSpec;
use asor_proto::task::{Colour, Shape};
use asor_world::Rng;
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::error::AugmentError;
use crate::layout::{Layout, LayoutItem, LayoutRules, TargetMask, draw_layout, paste_layout};
use crate::preprocess::Preprocess;
use crate::sources::{Sources, task_object};

/// Sampler settings.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SamplerConfig {
    /// Model input side; the source images are resized if it differs (the
    /// pasting is done at the source size first, as the authors paste on
    /// the raw frame).
    pub size: u32,
    /// Sequences per batch (authors: 10).
    pub seqs: usize,
    /// Frames per sequence (authors: 4).
    pub seq_len: usize,
    /// Rows between the frames of a sequence (authors: 5, about 0.5 s).
    pub step_size: usize,
    /// Distractors pasted into O_DA, inclusive range (authors: 1..=2).
    pub distractors: (usize, usize),
    /// Distractors pasted into O_EAC, inclusive range (authors: 1..=2).
    pub clutter_eac: (usize, usize),
    /// Crop jitter: each shift coordinate is uniform in
    /// `-jitter_px..=jitter_px` model-input pixels (authors: 10/224 of the
    /// width, see [`SamplerConfig::authors_jitter`]).
    pub jitter_px: i32,
}

impl SamplerConfig {
    /// The authors' crop jitter at input side `size`: `round(10 * size / 224)`.
    pub fn authors_jitter(size: u32) -> i32 {
        ((f64::from(size) * 10.0 / 224.0).round()) as i32
    }

    /// The authors' batch (10 sequences × 4 frames, step 5, 1–2
    /// distractors) at input side `size`.
    pub fn paper(size: u32) -> SamplerConfig {
        SamplerConfig {
            size,
            seqs: 10,
            seq_len: 4,
            step_size: 5,
            distractors: (1, 2),
            clutter_eac: (1, 2),
            jitter_px: SamplerConfig::authors_jitter(size),
        }
    }

    /// The small CPU configuration: size 64, 2 sequences × 4 frames,
    /// step 5.
    pub fn cpu() -> SamplerConfig {
        SamplerConfig {
            seqs: 2,
            ..SamplerConfig::paper(64)
        }
    }

    /// Elements per batch: `seqs * seq_len`.
    pub fn elements(&self) -> usize {
        self.seqs * self.seq_len
    }

    /// Rows one sequence spans: `(seq_len - 1) * step_size + 1`.
    pub fn span(&self) -> usize {
        (self.seq_len.saturating_sub(1))
            .saturating_mul(self.step_size)
            .saturating_add(1)
    }
}

/// Where element `i` of a batch came from, beyond the episode and row.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ElementInfo {
    /// Crop shift of the O_D / O_DA frame (the sequence's).
    pub demo_shift: (i32, i32),
    /// Index of the O_E still under the O_EA / O_EAC image.
    pub empty_index: usize,
    /// The pasted target of O_EA.
    pub ea_target: LayoutItem,
    /// The distractors added for O_EAC.
    pub eac_layout: Layout,
    /// Crop shift of O_EA and O_EAC (one per still image).
    pub ea_shift: (i32, i32),
    /// Index of the O_RC still, `None` when `rc` repeats O_EAC.
    pub rc_index: Option<usize>,
    /// Crop shift of the O_RC still.
    pub rc_shift: (i32, i32),
}

/// One training batch. Image tensors are flat CHW `f32`, row-major
/// `[seqs * seq_len, 3, size, size]`; element `i` is sequence
/// `i / seq_len`, frame `i % seq_len`.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    /// O_D: demo frames (clean).
    pub d: Vec<f32>,
    /// O_DA: the same frames + 1–2 synthetic cut-out distractors (never the
    /// target's shape and colour), the same objects, cells and jitter on
    /// every frame of a sequence.
    pub da: Vec<f32>,
    /// O_EA: an empty-table still + the synthetic target cut-out at a
    /// random cell (an independent image per element).
    pub ea: Vec<f32>,
    /// O_EAC: the same O_EA image + 1–2 synthetic distractors.
    pub eac: Vec<f32>,
    /// O_RC: a rendered cluttered still that contains the target; where
    /// the real-clutter set has none, a copy of the O_EAC image with
    /// `rc_valid = false`.
    pub rc: Vec<f32>,
    /// Per element: whether `rc` is a real O_RC still.
    pub rc_valid: Vec<bool>,
    /// O_RC's clean twins ([`Sources::clean_twin_frame`]) under the same
    /// shift, where the sources have them (else empty); an element without
    /// a real O_RC still repeats its O_EA image.
    pub rc_twin: Vec<f32>,
    /// Per element: the sequence's task.
    pub tasks: Vec<TaskSpec>,
    /// Per element: the demo row's targets (`Step::targets()`, the authors'
    /// `[gripper, j1..j6]`).
    pub joints: Vec<[f32; 7]>,
    /// Per element: episode index in [`Sources::episode`] numbering.
    pub episode: Vec<usize>,
    /// Per element: row of the frame in its episode.
    pub frame_index: Vec<usize>,
    /// Per sequence: the O_DA distractor layout.
    pub da_layouts: Vec<Layout>,
    /// Per element: the rest of the provenance.
    pub info: Vec<ElementInfo>,
}

impl Batch {
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.tasks.len()
    }

    /// Whether the batch has no elements.
    pub fn is_empty(&self) -> bool {
        self.tasks.is_empty()
    }
}

/// What one task draws from.
#[derive(Debug, Clone)]
struct TaskPool {
    task: TaskSpec,
    /// (flat episode, number of valid starts) with at least one start.
    episodes: Vec<(usize, u64)>,
    total_starts: u64,
    /// Library objects other than the target.
    others: Vec<(Shape, Colour)>,
    /// O_RC stills for this target (best tier available).
    rc: Vec<usize>,
}

/// Draws batches. Every batch is a pure function of (sources, config, seed,
/// batch index), so a resumed training run continues exactly by continuing
/// the index; batches can be built in any order, on any thread.
#[derive(Debug)]
pub struct Sampler {
    sources: Sources,
    cfg: SamplerConfig,
    seed: u64,
    pools: Vec<TaskPool>,
}

const TAG_TASKS: u64 = 0x7A5C_0001;
const TAG_BATCH: u64 = 0x7A5C_0002;
const STREAM_SEQ: u64 = 1 << 40;
const STREAM_ELEM: u64 = 2 << 40;

/// Uniform in `0..n` from 64 random bits (Lemire's multiply-shift).
fn below_u64(r: u64, n: u64) -> u64 {
    ((u128::from(r) * u128::from(n)) >> 64) as u64
}

fn draw_shift(rng: &mut Rng, j: i32) -> (i32, i32) {
    if j <= 0 {
        return (0, 0);
    }
    let j = i64::from(j);
    (
        rng.int_inclusive(-j, j) as i32,
        rng.int_inclusive(-j, j) as i32,
    )
}

fn draw_count(rng: &mut Rng, range: (usize, usize)) -> usize {
    range.0 + rng.below(range.1 - range.0 + 1)
}

impl Sampler {
    /// A sampler; checks that `cfg` fits the sources: positive sizes,
    /// `jitter_px` in `0..size`, ordered distractor ranges that the cut-out
    /// library can fill (distinct non-target objects, free cells), and a
    /// sequence of `seq_len` rows `step_size` apart in some episode of every
    /// task.
    pub fn new(sources: Sources, cfg: SamplerConfig, seed: u64) -> Result<Sampler, AugmentError> {
        let bad = |m: String| Err(AugmentError::Config(m));
        if cfg.size == 0 || cfg.seqs == 0 || cfg.seq_len == 0 || cfg.step_size == 0 {
            return bad(format!(
                "size, seqs, seq_len and step_size must be positive (got {}, {}, {}, {})",
                cfg.size, cfg.seqs, cfg.seq_len, cfg.step_size
            ));
        }
        if cfg.jitter_px < 0 || cfg.jitter_px as i64 >= i64::from(cfg.size) {
            return bad(format!(
                "jitter_px {} must be in 0..{}",
                cfg.jitter_px, cfg.size
            ));
        }
        for (name, r, cells) in [
            ("distractors", cfg.distractors, 16),
            ("clutter_eac", cfg.clutter_eac, 15),
        ] {
            if r.0 > r.1 {
                return bad(format!("{name} range {}..={} is empty", r.0, r.1));
            }
            if r.1 > cells {
                return bad(format!(
                    "{name} up to {} but only {cells} grid cells are free",
                    r.1
                ));
            }
        }
        let span = cfg.span() as u64;
        let lib_objects = sources.cutouts().objects();
        let mut pools = Vec::new();
        for task in sources.tasks() {
            let target = task_object(&task);
            let others: Vec<(Shape, Colour)> = lib_objects
                .iter()
                .copied()
                .filter(|&o| o != target)
                .collect();
            let need = cfg.distractors.1.max(cfg.clutter_eac.1);
            if others.len() < need {
                return bad(format!(
                    "up to {need} distractors for {task}, but the cut-out library has only {} other objects",
                    others.len()
                ));
            }
            let mut episodes = Vec::new();
            let mut longest = 0;
            for i in 0..sources.episode_count() {
                let Some(ep) = sources.episode(i) else {
                    continue;
                };
                if ep.meta().task != task {
                    continue;
                }
                longest = longest.max(ep.len());
                let starts = (ep.len() as u64 + 1).saturating_sub(span);
                if starts > 0 {
                    episodes.push((i, starts));
                }
            }
            if episodes.is_empty() {
                return bad(format!(
                    "no episode of {task} holds {} frames {} rows apart ({span} rows); the longest has {longest}",
                    cfg.seq_len, cfg.step_size
                ));
            }
            let total_starts = episodes.iter().map(|e| e.1).sum();
            let rc = sources
                .real_clutter()
                .map(|set| {
                    let labels = set.labels();
                    let by_task: Vec<usize> = (0..labels.len())
                        .filter(|&i| labels[i].task.is_some_and(|t| task_object(&t) == target))
                        .collect();
                    if !by_task.is_empty() {
                        return by_task;
                    }
                    (0..labels.len())
                        .filter(|&i| {
                            labels[i]
                                .objects
                                .iter()
                                .any(|o| (o.shape, o.colour) == target)
                        })
                        .collect()
                })
                .unwrap_or_default();
            pools.push(TaskPool {
                task,
                episodes,
                total_starts,
                others,
                rc,
            });
        }
        Ok(Sampler {
            sources,
            cfg,
            seed,
            pools,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &SamplerConfig {
        &self.cfg
    }

    /// The sources.
    pub fn sources(&self) -> &Sources {
        &self.sources
    }

    /// The seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The tasks drawn from, in [`Sources::tasks`] order.
    pub fn tasks(&self) -> Vec<TaskSpec> {
        self.pools.iter().map(|p| p.task).collect()
    }

    /// The task pool of global sequence number `g = index * seqs + s`:
    /// consecutive runs of `T` sequences (T = number of tasks) are a
    /// random permutation of the tasks, so every task gets the same share
    /// within `T` sequences, across batch boundaries.
    fn pool_of(&self, g: u128) -> usize {
        let t = self.pools.len() as u128;
        let epoch = (g / t) as u64;
        let pos = (g % t) as usize;
        let mut perm: Vec<usize> = (0..self.pools.len()).collect();
        Rng::derive(self.seed ^ TAG_TASKS, epoch).shuffle(&mut perm);
        perm[pos]
    }

    /// Batch number `index`: a pure function of (sources, config, seed,
    /// index). Errors only if a frame cannot be read.
    pub fn batch(&self, index: u64) -> Result<Batch, AugmentError> {
        let cfg = &self.cfg;
        let n = cfg.elements();
        let pre = Preprocess { size: cfg.size };
        let len = pre.len();
        let size = self.sources.image_size();
        let lib = self.sources.cutouts();
        let base = Rng::derive(self.seed ^ TAG_BATCH, index).next_u64();
        let mut b = Batch {
            d: vec![0.0; n * len],
            da: vec![0.0; n * len],
            ea: vec![0.0; n * len],
            eac: vec![0.0; n * len],
            rc: vec![0.0; n * len],
            rc_valid: Vec::with_capacity(n),
            rc_twin: if self.sources.has_clean_twins() {
                vec![0.0; n * len]
            } else {
                Vec::new()
            },
            tasks: Vec::with_capacity(n),
            joints: Vec::with_capacity(n),
            episode: Vec::with_capacity(n),
            frame_index: Vec::with_capacity(n),
            da_layouts: Vec::with_capacity(cfg.seqs),
            info: Vec::with_capacity(n),
        };
        for s in 0..cfg.seqs {
            let g = u128::from(index) * cfg.seqs as u128 + s as u128;
            let pool = &self.pools[self.pool_of(g)];
            let mut rng = Rng::derive(base, STREAM_SEQ + s as u64);
            // Episode and start, uniform over the task's valid starts.
            let mut k = below_u64(rng.next_u64(), pool.total_starts);
            let mut at = pool.episodes[0];
            for &e in &pool.episodes {
                if k < e.1 {
                    at = e;
                    break;
                }
                k -= e.1;
            }
            let (flat, start) = (at.0, k as usize);
            let ep = self.sources.episode(flat).ok_or_else(|| {
                AugmentError::Config(format!("episode {flat} vanished from the sources"))
            })?;
            let frames = ep
                .sequence(start, cfg.seq_len, cfg.step_size)
                .map_err(|source| AugmentError::data("demo episode", ep.dir(), source))?;
            let demo_shift = draw_shift(&mut rng, cfg.jitter_px);
            let target = self.sources.episode_target(flat).map(|t| &t.mask);
            let count = draw_count(&mut rng, cfg.distractors);
            let layout = draw_layout(
                &mut rng,
                lib,
                count,
                &LayoutRules {
                    objects: &pool.others,
                    taken_cells: &[],
                    target,
                    frame_size: (size, size),
                },
            );
            for (f, (frame, step)) in frames.iter().enumerate() {
                let e = s * cfg.seq_len + f;
                let out = e * len..(e + 1) * len;
                pre.chw_into(frame, demo_shift, &mut b.d[out.clone()]);
                let mut mixed = frame.clone();
                paste_layout(&mut mixed, lib, &layout);
                pre.chw_into(&mixed, demo_shift, &mut b.da[out.clone()]);
                b.tasks.push(pool.task);
                b.joints.push(step.targets());
                b.episode.push(flat);
                b.frame_index.push(start + f * cfg.step_size);
                let info = self.still_element(
                    &mut Rng::derive(base, STREAM_ELEM + e as u64),
                    pool,
                    &pre,
                    out,
                    &mut b,
                )?;
                b.info.push(ElementInfo { demo_shift, ..info });
            }
            b.da_layouts.push(layout);
        }
        Ok(b)
    }

    /// Builds O_EA, O_EAC and O_RC of one element into `b` at `out`.
    fn still_element(
        &self,
        rng: &mut Rng,
        pool: &TaskPool,
        pre: &Preprocess,
        out: std::ops::Range<usize>,
        b: &mut Batch,
    ) -> Result<ElementInfo, AugmentError> {
        let cfg = &self.cfg;
        let lib = self.sources.cutouts();
        let size = self.sources.image_size();
        let empty = self.sources.empty();
        let empty_index = rng.below(empty.len());
        let mut img: RgbImage = self.sources.empty_frame(empty_index)?.clone();
        let target = task_object(&pool.task);
        let ea_target = LayoutItem {
            shape: target.0,
            colour: target.1,
            cell: 1 + rng.below(16) as u8,
            draws: [rng.next_u64(), rng.next_u64(), rng.next_u64()],
        };
        let tmask = paste_layout(
            &mut img,
            lib,
            &Layout {
                items: vec![ea_target],
            },
        );
        let tmask = TargetMask::from_gray(&tmask);
        let ea_shift = draw_shift(rng, cfg.jitter_px);
        pre.chw_into(&img, ea_shift, &mut b.ea[out.clone()]);
        let count = draw_count(rng, cfg.clutter_eac);
        let eac_layout = draw_layout(
            rng,
            lib,
            count,
            &LayoutRules {
                objects: &pool.others,
                taken_cells: &[ea_target.cell],
                target: Some(&tmask),
                frame_size: (size, size),
            },
        );
        paste_layout(&mut img, lib, &eac_layout);
        pre.chw_into(&img, ea_shift, &mut b.eac[out.clone()]);
        let rc_shift = draw_shift(rng, cfg.jitter_px);
        let rc_index = match pool.rc.is_empty() {
            false => {
                let i = pool.rc[rng.below(pool.rc.len())];
                let still = self.sources.real_clutter_frame(i)?;
                pre.chw_into(still, rc_shift, &mut b.rc[out.clone()]);
                if !b.rc_twin.is_empty() {
                    let twin = self.sources.clean_twin_frame(i)?;
                    pre.chw_into(twin, rc_shift, &mut b.rc_twin[out.clone()]);
                }
                Some(i)
            }
            true => {
                let (src, dst) = (b.eac[out.clone()].to_vec(), &mut b.rc[out.clone()]);
                dst.copy_from_slice(&src);
                if !b.rc_twin.is_empty() {
                    let src = b.ea[out.clone()].to_vec();
                    b.rc_twin[out].copy_from_slice(&src);
                }
                None
            }
        };
        b.rc_valid.push(rc_index.is_some());
        let rc_shift = if rc_index.is_some() {
            rc_shift
        } else {
            ea_shift
        };
        Ok(ElementInfo {
            demo_shift: (0, 0),
            empty_index,
            ea_target,
            eac_layout,
            ea_shift,
            rc_index,
            rc_shift,
        })
    }
}
