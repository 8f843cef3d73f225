//! A trained checkpoint as an [`asor_eval::BatchPolicy`]: the frames go
//! through the same preprocessing as training (`asor_augment::Preprocess`),
//! then the three stages of [`asor_model::Runner`] (attention → encoder →
//! motor), for [`LANES`] (or a few more) independent episodes at once in
//! forward passes of [`rows_for`] frames (3 for the `cpu` configuration).
//!
//! ## Why every forward pass has the same number of rows
//! A trial's result must not depend on which other trials share its pass.
//! Batch norm runs on its running statistics, so each row's maths is its
//! own, but the float rounding of a row is not: the GEMMs under the linear
//! and convolution layers pick their kernel and the blocking of their
//! reduction from the matrix shapes (`gemm` takes a matrix-vector path for
//! one row, a dot-product kernel while `rows × outputs ≤ 256`, a depth
//! block of 512 while both sides are ≤ 64 and a cache-derived one beyond;
//! `asor-kernels` cuts a batch into sample groups by its size). A batch of
//! 1 and a batch of 16 differ in the last bits (about 1e-7 in the command
//! rows), and a last bit can change a trial. So the shape never changes:
//! the frames of one call are packed in order into passes of exactly
//! `rows_for(config)` rows, the last one filled up with zero rows. A row's bits then
//! depend on its own frame, task and state only, not on its place in the
//! pass or on its neighbours (the tests below check it), so a trial run
//! alone gives the same result as beside fifteen others, and the report
//! does not depend on `--threads` or on the order trials finish in. The
//! kernels' sample groups also follow their thread count, so the harness
//! runs every policy on a one-thread rayon pool (`asor_eval::as_worker`):
//! the core count does not enter either. (The GEMM blocking still follows
//! the cache sizes, as for any batch size.)
//!
//! The generator (the reconstruction) only runs when pictures are asked
//! for: the command does not depend on it.
//!
//! ## Where the time goes
//! Measured on this 2-core machine (AMD EPYC, AVX2, 512 KiB L2 a core) with
//! the shipped `asor-ea-cpu` checkpoint, one thread: a policy step costs
//! the attention network ~1.0 ms a row, the encoder ~0.72 ms, the motor
//! network ~0.1 ms (at 3 rows), the render 0.28 ms and the five control
//! steps of physics 0.27 ms (`profile_trial_costs`, `batch_cost`). In a
//! `perf` profile of `asor eval` the forward passes are 88 % of the CPU
//! time: the convolutions (`asor-kernels`, GEMM at ~45 % of the core's fp32
//! peak) 67 %, the eval-mode batch norms (three candle passes each) 10 %,
//! the motor network 6 %; the simulator is 11 %. A trial of that
//! checkpoint averages ~180 policy steps, ~0.48 CPU s.
//!
//! Passes of more rows do not pay: a row costs the same from 2 to 32 rows
//! in the networks' convolutions, and whole evaluations in passes of 8 and
//! 16 rows took 1.0× and 1.14× the CPU time of passes of 3 (`eval_speed`,
//! interleaved, 2 × 60 trials each): 16 frames' feature maps no longer fit
//! in L2. `asor eval` runs candle's own ops on the workers' threads
//! ([`candle_inline`]), which removes a `/proc/cpuinfo` parse from every
//! matmul.

use std::path::Path;

use asor_augment::{Preprocess, chw_to_rgb};
use asor_eval::{BatchPolicy, EvalError, Observation, PolicyAction, PolicyViz};
use asor_model::layers::LstmState;
use asor_model::nets::MotorState;
use asor_model::{AsorModel, Calibration, Mode, checkpoint};
use asor_proto::{ConfidenceGate, TaskSpec};
use candle_core::{DType, Device, Tensor};
use image::{GrayImage, RgbImage};

/// The most rows of a forward pass.
pub const MAX_ROWS: usize = 8;

/// Episodes a [`ModelPolicy`] runs at once, at least (rounded up to whole passes).
pub const LANES: usize = 16;

/// candle runs an element-wise op over this many elements or more on its
/// shared spinning thread pool (`PAR_ELEMWISE_MIN` in candle-core 0.11):
/// with two evaluation workers on two cores that pool thread is shared
/// and waited for by both, which cost three times the CPU time (measured).
const CANDLE_PARALLEL_ELEMENTS: usize = 64 * 1024;

/// Rows of every forward pass of a model: as many as keep its largest
/// activation (the input or the first feature map) under candle's parallel
/// threshold, at most [`MAX_ROWS`], at least 1 (for the `cpu` models 3,
/// also the fastest measured: see the module docs). It depends on the
/// configuration only, never on the evaluation: changing it changes the
/// float rounding of every trial (see the module docs).
pub fn rows_for(cfg: &asor_model::ModelConfig) -> usize {
    let per_row = (3 * cfg.size * cfg.size).max(cfg.width * (cfg.size / 2).pow(2));
    ((CANDLE_PARALLEL_ELEMENTS - 1) / per_row.max(1)).clamp(1, MAX_ROWS)
}

/// Environment variables [`candle_inline`] sets, when unset, to 1.
pub const CANDLE_THREAD_VARS: [&str; 2] = ["RAYON_NUM_THREADS", "CANDLE_NUM_THREADS"];

/// Makes candle's own CPU ops run on the calling thread for the rest of the
/// process, as the evaluation workers want (each is one core's worth of
/// work already): sets [`CANDLE_THREAD_VARS`] to 1 where the user has not
/// set them, and returns the ones it set. Two costs it removes, both in
/// candle-core 0.11:
/// * every matmul asks `utils::get_num_threads`, which with
///   `RAYON_NUM_THREADS` unset counts the physical cores by parsing
///   `/proc/cpuinfo` (`num_cpus::get_physical`, not cached): about 17 times
///   a forward pass, ~6 % of an evaluation's CPU time in `perf`;
/// * element-wise ops over 64 Ki elements go to one process-wide spinning
///   pool (`CANDLE_NUM_THREADS` − 1 threads) that both workers queue for.
///
/// Neither changes a result: the element-wise ops and the matmuls'
/// parallel split are per output element, so their bits are the same on any
/// number of threads (the tests run without these variables).
///
/// Must run before the process starts any other thread (first thing in
/// `asor eval`): `std::env::set_var` is only sound then.
pub fn candle_inline() -> Vec<&'static str> {
    CANDLE_THREAD_VARS
        .into_iter()
        .filter(|var| set_if_unset(var, "1"))
        .collect()
}

/// Sets `var` to `value` unless it is set; says whether it did. Only for
/// [`candle_inline`] and [`train_threads`], before any thread exists.
fn set_if_unset(var: &str, value: &str) -> bool {
    if std::env::var_os(var).is_some() {
        return false;
    }
    // SAFETY: setting the environment races only with a concurrent read or
    // write of it on another thread; `asor eval` and `asor train` call this
    // on their main thread before they start any thread (no progress bar
    // ticker, no worker, no Rerun sink, no rayon pool yet).
    #[allow(unsafe_code)]
    unsafe {
        std::env::set_var(var, value);
    }
    true
}

/// What [`train_threads`] set: each field is `None` where the caller had
/// set the variable (then it was left alone).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TrainThreads {
    /// `RAYON_NUM_THREADS`, set to candle's own count of the cores.
    pub rayon_num_threads: Option<usize>,
    /// `CANDLE_NUM_THREADS`, set to 1.
    pub candle_num_threads: Option<usize>,
}

/// `asor train`'s thread setup, the counterpart of [`candle_inline`]: the
/// convolutions (asor-kernels, on rayon's global pool) and candle's matmuls
/// keep every core; two costs of candle-core 0.11 go.
///
/// * **The `/proc/cpuinfo` parse in every matmul.** With
///   `RAYON_NUM_THREADS` unset, candle asks `num_cpus::get_physical` (it
///   opens and parses `/proc/cpuinfo`, not cached) for each matmul's thread
///   count: ~100 times a no-attention training step and ~200 times an
///   ASOR-EA step (`strace -e openat` on the benchmark), ~0.1 ms a read on a
///   2-core machine. `RAYON_NUM_THREADS` is set to candle's own answer,
///   computed once, and rayon's global pool is built at the size rayon picks
///   without the variable (`available_parallelism`), so neither pool's size
///   changes.
/// * **Candle's spinning element-wise pool.** Element-wise ops over 64 Ki
///   elements (in a training step mostly autograd's gradient sums) go to a
///   pool of `CANDLE_NUM_THREADS` − 1 threads that spin at a barrier between
///   ops, on the cores rayon's workers need for the convolutions (a quarter
///   of the CPU samples of a no-attention step under load, in
///   `BarrierGuard::drop`). `CANDLE_NUM_THREADS=1` runs those ops on the
///   calling thread. Measured side by side (`asor-kernels-bench`,
///   crates/kernels/README.md, fourteenth session): the no-attention step
///   0.78× and the ASOR-EA step 0.90× the time with the pool.
///
/// Neither changes a result: element-wise ops and the matmuls' split are per
/// output element, the same bits on any number of threads.
///
/// Must run before the process starts any other thread (first thing in
/// `asor train`), as [`candle_inline`].
pub fn train_threads() -> TrainThreads {
    // (`RAYON_RS_NUM_CPUS`: rayon's deprecated spelling, which its pool
    // would follow.)
    let rayon_num_threads = if std::env::var_os("RAYON_RS_NUM_CPUS").is_some() {
        None
    } else {
        let candle = candle_core::utils::get_num_threads();
        set_if_unset("RAYON_NUM_THREADS", &candle.to_string()).then(|| {
            // At the size rayon picks without the variable; already built
            // (a library caller's pool), its size stands.
            let rayon_default = std::thread::available_parallelism().map_or(1, |n| n.get());
            let _ = rayon::ThreadPoolBuilder::new()
                .num_threads(rayon_default)
                .build_global();
            candle
        })
    };
    let candle_num_threads = set_if_unset("CANDLE_NUM_THREADS", "1").then_some(1);
    TrainThreads {
        rayon_num_threads,
        candle_num_threads,
    }
}

/// Length of the task code the motor network reads (action, shape, colour).
const TASK17: usize = 17;
/// Length of the shape + colour code the attention network and encoder read.
const TASK13: usize = 13;

/// One lane's episode: its task, its motor state (three LSTM layers'
/// `h` and `c`, `hidden` values each) and its confidence gate.
#[derive(Debug, Clone)]
struct Lane {
    task: TaskSpec,
    h: [Vec<f32>; 3],
    c: [Vec<f32>; 3],
    gate: ConfidenceGate,
}

/// The arm bridge's confidence gate in the closed loop: the checkpoint's
/// calibration turns each step's spread and input error into a margin, and
/// [`ConfidenceGate`] (the bridge's own rule) decides when the arm holds.
#[derive(Debug, Clone)]
pub struct GateSpec {
    /// The checkpoint's calibration.
    pub calibration: Calibration,
    /// The gate's threshold on the margin.
    pub min: f32,
    /// Commands in a row below it before the arm holds (0: measure the
    /// confidence, never hold).
    pub frames: u32,
}

/// What the camera shows the policy instead of the scene, for measuring
/// the confidence gate on inputs no demonstration looked like.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum CameraFault {
    /// The scene as rendered.
    #[default]
    None,
    /// A black frame (a dead or unplugged camera).
    Black,
    /// A covered lens: a uniform dark brown frame.
    Cover,
    /// The table and everything behind it replaced by a coloured
    /// checkerboard (a background no demonstration had); the arm and the
    /// objects as rendered.
    Background,
}

impl CameraFault {
    /// `frame` as the policy sees it under the fault (`sim` renders the ids
    /// the background needs).
    pub fn apply(self, frame: &RgbImage, sim: &asor_world::Sim) -> RgbImage {
        match self {
            CameraFault::None => frame.clone(),
            CameraFault::Black => RgbImage::new(frame.width(), frame.height()),
            CameraFault::Cover => {
                RgbImage::from_pixel(frame.width(), frame.height(), image::Rgb([52, 40, 31]))
            }
            CameraFault::Background => {
                let ids = sim.render_ids(frame.width());
                let mut out = frame.clone();
                let w = frame.width();
                for (i, px) in out.pixels_mut().enumerate() {
                    let id = ids.get(i).copied().unwrap_or(asor_world::render::NO_ID);
                    if id == asor_world::view::TABLE_ID || id == asor_world::render::NO_ID {
                        let (x, y) = (i as u32 % w, i as u32 / w);
                        *px = if (x / 4 + y / 4) % 2 == 0 {
                            image::Rgb([30, 160, 60])
                        } else {
                            image::Rgb([200, 40, 170])
                        };
                    }
                }
                out
            }
        }
    }
}

/// A checkpoint run over up to [`LANES`] episodes at once.
pub struct ModelPolicy {
    model: AsorModel,
    pre: Preprocess,
    name: String,
    viz: bool,
    rows: usize,
    lanes: Vec<Option<Lane>>,
    gate: Option<GateSpec>,
    fault: CameraFault,
}

fn policy_err(e: impl std::fmt::Display) -> EvalError {
    EvalError::Policy(e.to_string())
}

impl ModelPolicy {
    /// Loads the checkpoint in `dir`; `viz` asks for attention and
    /// reconstruction pictures each step (for recordings).
    pub fn load(dir: &Path, viz: bool) -> Result<ModelPolicy, EvalError> {
        let model = checkpoint::load(dir, &Device::Cpu)
            .map_err(|e| EvalError::Policy(format!("loading {}: {e}", dir.display())))?;
        Ok(ModelPolicy::new(model, viz))
    }

    /// Wraps a loaded model; passes of [`rows_for`] its configuration.
    pub fn new(model: AsorModel, viz: bool) -> ModelPolicy {
        let rows = rows_for(model.config());
        ModelPolicy::with_rows(model, viz, rows)
    }

    /// Wraps a loaded model with passes of `rows` rows (at least 1) and
    /// [`LANES`] episodes rounded up to whole passes. The row count enters
    /// the float rounding of every trial: one evaluation uses one.
    pub fn with_rows(model: AsorModel, viz: bool, rows: usize) -> ModelPolicy {
        let size = model.config().size as u32;
        let name = model.config().method.to_string();
        let rows = rows.max(1);
        ModelPolicy {
            model,
            pre: Preprocess { size },
            name,
            viz,
            rows,
            lanes: vec![None; LANES.div_ceil(rows) * rows],
            gate: None,
            fault: CameraFault::None,
        }
    }

    /// Measures each step's confidence and holds the arm as the arm
    /// bridge's gate would ([`GateSpec`]).
    pub fn with_gate(mut self, gate: GateSpec) -> ModelPolicy {
        self.gate = Some(gate);
        self
    }

    /// Shows the policy `fault` instead of the scene.
    pub fn with_fault(mut self, fault: CameraFault) -> ModelPolicy {
        self.fault = fault;
        self
    }

    /// Rows of every forward pass.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// The commands (and pictures) for `steps` (lane, frame): the steps in
    /// order, `rows` at a time, the last pass filled up with zero rows.
    fn forward(
        &mut self,
        steps: &[(usize, &RgbImage)],
    ) -> Result<Vec<PolicyAction>, candle_core::Error> {
        let mut out = Vec::with_capacity(steps.len());
        for chunk in steps.chunks(self.rows) {
            out.extend(self.pass(chunk)?);
        }
        Ok(out)
    }

    /// One forward pass of exactly `rows` rows: `steps[i]` in row `i`.
    fn pass(
        &mut self,
        steps: &[(usize, &RgbImage)],
    ) -> Result<Vec<PolicyAction>, candle_core::Error> {
        let cfg = self.model.config();
        let (s, dz, hd, att_side) = (cfg.size, cfg.dz, cfg.hidden, cfg.att_side());
        let dev = self.model.device().clone();
        let plane = 3 * s * s;
        let rows_n = self.rows;
        if steps.len() > rows_n {
            candle_core::bail!("{} rows in a pass of {rows_n}", steps.len());
        }
        let mut x = vec![0f32; rows_n * plane];
        let mut t13 = vec![0f32; rows_n * TASK13];
        let mut t17 = vec![0f32; rows_n * TASK17];
        // Per layer, the rows' h then c.
        let mut state: [(Vec<f32>, Vec<f32>); 3] =
            std::array::from_fn(|_| (vec![0f32; rows_n * hd], vec![0f32; rows_n * hd]));
        for (r, &(l, frame)) in steps.iter().enumerate() {
            let Some(Some(lane)) = self.lanes.get(l) else {
                candle_core::bail!("lane {l} has no episode (reset_lane first)");
            };
            self.pre
                .chw_into(frame, (0, 0), &mut x[r * plane..(r + 1) * plane]);
            let code = lane.task.one_hot();
            t17[r * TASK17..(r + 1) * TASK17].copy_from_slice(&code);
            t13[r * TASK13..(r + 1) * TASK13].copy_from_slice(&code[TASK17 - TASK13..]);
            for (layer, (h, c)) in state.iter_mut().enumerate() {
                h[r * hd..(r + 1) * hd].copy_from_slice(&lane.h[layer]);
                c[r * hd..(r + 1) * hd].copy_from_slice(&lane.c[layer]);
            }
        }
        let t17 = Tensor::from_vec(t17, (rows_n, TASK17), &dev)?;
        let t13 = Tensor::from_vec(t13, (rows_n, TASK13), &dev)?;
        let x = Tensor::from_vec(x, (rows_n, 3, s, s), &dev)?;
        let att = self.model.attend(&x, &t13, Mode::Eval)?;
        let input = att.as_ref().map_or(&x, |(_, masked)| masked);
        let zeros = Tensor::zeros((rows_n, dz), DType::F32, &dev)?;
        let e = self.model.encode(input, &t13, &zeros, Mode::Eval)?;
        let mut layers = Vec::with_capacity(state.len());
        for (h, c) in state {
            layers.push((
                Tensor::from_vec(h, (rows_n, hd), &dev)?,
                Tensor::from_vec(c, (rows_n, hd), &dev)?,
            ));
        }
        let layers: [LstmState; 3] = layers
            .try_into()
            .map_err(|_| candle_core::Error::Msg("three motor layers".into()))?;
        let mut ms = MotorState(layers);
        // The confidence's raw signals only when a gate is on (the mixture's
        // spread and the generator's error; the command depends on neither).
        let (rows, signals) = match &self.gate {
            Some(_) => {
                let (rows, spread) = self.model.motor_step_spread(&t17, &e.mean, &mut ms)?;
                let generated = self.model.generator.fwd(&e.z, Mode::Eval)?;
                let err: Vec<f32> = self.model.input_error(input, &generated)?.to_vec1()?;
                (rows, Some((spread.to_vec1::<f32>()?, err)))
            }
            None => (self.model.motor_step(&t17, &e.mean, &mut ms)?, None),
        };
        let rows: Vec<f32> = rows.flatten_all()?.to_vec1()?;
        if rows.len() != rows_n * 7 {
            candle_core::bail!("the motor network gave {} values", rows.len());
        }
        let mut new_state = Vec::with_capacity(ms.0.len());
        for (h, c) in &ms.0 {
            new_state.push((
                h.flatten_all()?.to_vec1::<f32>()?,
                c.flatten_all()?.to_vec1::<f32>()?,
            ));
        }
        let pictures = if self.viz {
            Some(Pictures::of(
                &self.model,
                &e.z,
                att.as_ref().map(|(a, m)| (&a.mask, m)),
            )?)
        } else {
            None
        };
        let mut out = Vec::with_capacity(steps.len());
        for (r, &(l, _)) in steps.iter().enumerate() {
            let mut row = [0f32; 7];
            row.copy_from_slice(&rows[r * 7..(r + 1) * 7]);
            let confidence = match (&self.gate, &signals) {
                (Some(g), Some((sp, err))) => Some(g.calibration.confidence(sp[r], err[r])),
                _ => None,
            };
            let mut hold = false;
            if let Some(Some(lane)) = self.lanes.get_mut(l) {
                for (layer, (h, c)) in new_state.iter().enumerate() {
                    lane.h[layer].copy_from_slice(&h[r * hd..(r + 1) * hd]);
                    lane.c[layer].copy_from_slice(&c[r * hd..(r + 1) * hd]);
                }
                if let Some(c) = &confidence {
                    hold = !lane.gate.admit(c);
                }
            }
            let viz = match &pictures {
                Some(p) => p.row(r, s, att_side),
                None => PolicyViz::default(),
            };
            out.push(PolicyAction {
                row,
                viz,
                hold,
                confidence,
            });
        }
        Ok(out)
    }
}

/// Per row of a pass, one image (or map) as floats.
type Rows = Vec<Vec<f32>>;

/// The pictures of one pass for the recordings, row-major per row:
/// the reconstructions, and the attention maps with the masked frames.
struct Pictures {
    reconstruction: Rows,
    attention: Option<(Rows, Rows)>,
}

impl Pictures {
    /// The generator's reconstruction of `z`, and the attention map and
    /// masked frame when the method has them.
    fn of(
        model: &AsorModel,
        z: &Tensor,
        att: Option<(&Tensor, &Tensor)>,
    ) -> Result<Pictures, candle_core::Error> {
        let reconstruction = model
            .generator
            .fwd(z, Mode::Eval)?
            .narrow(1, 0, 3)?
            .flatten_from(1)?
            .to_vec2()?;
        let attention = match att {
            Some((map, masked)) => Some((map.to_vec2()?, masked.flatten_from(1)?.to_vec2()?)),
            None => None,
        };
        Ok(Pictures {
            reconstruction,
            attention,
        })
    }

    /// Row `r`'s pictures at frame size `s`, attention map side `a`.
    fn row(&self, r: usize, s: usize, a: usize) -> PolicyViz {
        let side = s as u32;
        let mut viz = PolicyViz {
            reconstruction: RgbImage::from_raw(side, side, chw_to_rgb(&self.reconstruction[r], s)),
            ..PolicyViz::default()
        };
        if let Some((map, masked)) = &self.attention {
            viz.masked = RgbImage::from_raw(side, side, chw_to_rgb(&masked[r], s));
            viz.attention = GrayImage::from_raw(
                a as u32,
                a as u32,
                map[r]
                    .iter()
                    .map(|v| (v.clamp(0.0, 1.0) * 255.0) as u8)
                    .collect(),
            );
        }
        viz
    }
}

impl BatchPolicy for ModelPolicy {
    fn name(&self) -> String {
        self.name.clone()
    }

    fn input_size(&self) -> u32 {
        self.pre.size
    }

    fn period_steps(&self) -> u32 {
        self.model.config().step_size as u32
    }

    fn lanes(&self) -> usize {
        self.lanes.len()
    }

    fn reset_lane(
        &mut self,
        lane: usize,
        task: TaskSpec,
        _trial_seed: u64,
    ) -> Result<(), EvalError> {
        let hd = self.model.config().hidden;
        let slot = self
            .lanes
            .get_mut(lane)
            .ok_or_else(|| EvalError::Policy(format!("no lane {lane}")))?;
        let gate = match &self.gate {
            Some(g) => ConfidenceGate::new(g.min, g.frames),
            None => ConfidenceGate::new(0.0, 0),
        };
        *slot = Some(Lane {
            task,
            h: std::array::from_fn(|_| vec![0.0; hd]),
            c: std::array::from_fn(|_| vec![0.0; hd]),
            gate,
        });
        Ok(())
    }

    fn act_lanes(
        &mut self,
        steps: &[(usize, Observation<'_>)],
    ) -> Result<Vec<PolicyAction>, EvalError> {
        let mut seen = vec![false; self.lanes.len()];
        for &(l, _) in steps {
            if l >= seen.len() || std::mem::replace(&mut seen[l], true) {
                return Err(EvalError::Policy(format!("lane {l} twice or out of range")));
            }
        }
        if self.fault != CameraFault::None {
            let seen: Vec<RgbImage> = steps
                .iter()
                .map(|(_, o)| self.fault.apply(o.frame, o.sim))
                .collect();
            let frames: Vec<(usize, &RgbImage)> =
                steps.iter().map(|(l, _)| *l).zip(seen.iter()).collect();
            return self.forward(&frames).map_err(policy_err);
        }
        let frames: Vec<(usize, &RgbImage)> = steps.iter().map(|(l, o)| (*l, o.frame)).collect();
        self.forward(&frames).map_err(policy_err)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use asor_eval::{EvalConfig, TrialResult, evaluate_batched};
    use asor_model::{Method, ModelConfig, Runner};
    use asor_world::{Clutter, Joints, Rng};
    use std::path::PathBuf;

    /// A [`ModelPolicy`] that runs one trial at a time: the same forward
    /// pass (`rows_for` rows), but never two trials in it.
    struct OneAtATime(ModelPolicy);

    impl BatchPolicy for OneAtATime {
        fn name(&self) -> String {
            self.0.name()
        }
        fn input_size(&self) -> u32 {
            self.0.input_size()
        }
        fn period_steps(&self) -> u32 {
            self.0.period_steps()
        }
        fn lanes(&self) -> usize {
            1
        }
        fn reset_lane(&mut self, lane: usize, task: TaskSpec, seed: u64) -> Result<(), EvalError> {
            self.0.reset_lane(lane, task, seed)
        }
        fn act_lanes(
            &mut self,
            steps: &[(usize, Observation<'_>)],
        ) -> Result<Vec<PolicyAction>, EvalError> {
            self.0.act_lanes(steps)
        }
    }

    /// A tiny model with every parameter drawn from `seed` (candle's own
    /// generator cannot be seeded): fan-in scaled weights so that the
    /// activations stay of order one, batch-norm statistics near (0, 1),
    /// and a motor head that commands the home pose plus a few per cent,
    /// so that the arm moves and the trials differ.
    fn tiny_model(method: Method, seed: u64) -> AsorModel {
        let cfg = ModelConfig::tiny(method);
        let (vm, model) = checkpoint::trainable(&cfg, None, &Device::Cpu).unwrap();
        let home = Joints::home().to_pulses().to_dataset_row(1.0);
        let data = vm.data().lock().unwrap();
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        let mut rng = Rng::new(seed);
        for name in names {
            let var = &data[name];
            let dims = var.dims().to_vec();
            let fan_in: usize = dims.iter().skip(1).product::<usize>().max(1);
            let n = var.elem_count();
            let v: Vec<f32> = if name.ends_with("running_var") {
                (0..n).map(|_| rng.range(0.5, 1.5)).collect()
            } else if name.ends_with("gamma") {
                (0..n).map(|_| rng.range(0.8, 1.2)).collect()
            } else if name.contains("mu_") && name.ends_with("bias") {
                let k = n / home.len();
                (0..n)
                    .map(|i| home[i / k] + rng.range(-0.01, 0.01))
                    .collect()
            } else if dims.len() >= 2 {
                let gain = if name.contains("mu_") { 0.05 } else { 1.5 };
                let a = gain * (3.0 / fan_in as f32).sqrt();
                (0..n).map(|_| rng.range(-a, a)).collect()
            } else {
                (0..n).map(|_| rng.range(-0.1, 0.1)).collect()
            };
            var.set(&Tensor::from_vec(v, var.shape(), var.device()).unwrap())
                .unwrap();
        }
        drop(data);
        model
    }

    fn cfg(tasks: Vec<TaskSpec>, trials: usize, max_seconds: f32, threads: usize) -> EvalConfig {
        EvalConfig {
            tasks,
            clutter: vec![Clutter::NONE, Clutter::PAPER],
            trials,
            seed: 3,
            max_seconds,
            threads,
            rrd_dir: None,
            rrd_trials: 0,
        }
    }

    fn no_progress(_: usize, _: usize) {}

    /// The frames of a few simulated scenes, as the policy would see them.
    fn frames(size: u32, n: usize) -> Vec<RgbImage> {
        (0..n)
            .map(|i| {
                let task = TaskSpec::PAPER[i % TaskSpec::PAPER.len()];
                let (spec, _) =
                    asor_eval::scene_for_trial(task, Clutter::PAPER, 100 + i as u64).unwrap();
                let mut sim = asor_world::Sim::new(&spec, asor_world::SimConfig::default());
                let f = sim.render(size);
                RgbImage::from_raw(f.width, f.height, f.rgb).unwrap()
            })
            .collect()
    }

    /// A lane's commands are the same bits alone and in a full batch, in any
    /// lane, over several steps (the LSTM state carried along).
    fn rows_do_not_depend_on_the_batch(make: &dyn Fn() -> AsorModel) {
        let alone_policy = ModelPolicy::new(make(), false);
        let size = alone_policy.input_size();
        let pics = frames(size, 24);
        let task = TaskSpec::PAPER[2];
        let mut alone = alone_policy;
        let mut full = ModelPolicy::new(make(), false);
        let mut runner = Runner::new(make());
        runner.reset(task).unwrap();
        let pre = Preprocess { size };
        let n = full.lanes.len();
        let probe = full.rows + 1;
        alone.reset_lane(0, task, 1).unwrap();
        for l in 0..n {
            let t = if l == probe {
                task
            } else {
                TaskSpec::PAPER[l % TaskSpec::PAPER.len()]
            };
            full.reset_lane(l, t, 1).unwrap();
        }
        let mut worst = 0f32;
        for step in 0..4 {
            let me = &pics[(probe + step) % pics.len()];
            let a = alone.forward(&[(0, me)]).unwrap();
            let steps: Vec<(usize, &RgbImage)> = (0..n)
                .map(|l| {
                    (
                        l,
                        if l == probe {
                            me
                        } else {
                            &pics[(l + 3 * step) % pics.len()]
                        },
                    )
                })
                .collect();
            let b = full.forward(&steps).unwrap();
            assert_eq!(
                a[0].row.map(f32::to_bits),
                b[probe].row.map(f32::to_bits),
                "step {step}: {:?} vs {:?}",
                a[0].row,
                b[probe].row
            );
            // The same network as the one-frame Runner, up to float rounding.
            let r = runner.step(&pre.chw(me, (0, 0))).unwrap();
            for (x, y) in r.row.iter().zip(a[0].row) {
                worst = worst.max((x - y).abs());
            }
        }
        assert!(worst < 1e-3, "batched vs Runner: {worst}");
        eprintln!("batched vs Runner (batch 1): largest difference {worst:e}");
    }

    #[test]
    fn tiny_rows_do_not_depend_on_the_batch() {
        // The `cpu` models' first feature map is 16 x 32 x 32 per frame: three
        // rows stay under candle's parallel threshold.
        assert_eq!(rows_for(&ModelConfig::cpu(Method::AsorEa)), 3);
        assert_eq!(rows_for(&ModelConfig::tiny(Method::AsorEa)), MAX_ROWS);
        for method in [Method::AsorEa, Method::NoAttention, Method::AsorIa] {
            asor_eval::as_worker(|| rows_do_not_depend_on_the_batch(&|| tiny_model(method, 9)))
                .unwrap();
        }
    }

    fn shipped(name: &str) -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../../models")
            .join(name)
    }

    #[test]
    fn shipped_cpu_rows_do_not_depend_on_the_batch() {
        for name in ["asor-ea-cpu", "no-attention-cpu"] {
            let dir = shipped(name);
            asor_eval::as_worker(|| {
                rows_do_not_depend_on_the_batch(&|| checkpoint::load(&dir, &Device::Cpu).unwrap())
            })
            .unwrap();
        }
    }

    fn same_trials(a: &[TrialResult], b: &[TrialResult]) {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert_eq!(x, y);
            assert_eq!(x.seconds.to_bits(), y.seconds.to_bits());
            assert_eq!(x.tool_travel_m.to_bits(), y.tool_travel_m.to_bits());
        }
    }

    #[test]
    fn batched_trials_are_the_trials_run_one_at_a_time() {
        let make = || tiny_model(Method::AsorEa, 5);
        let c = cfg(TaskSpec::PAPER[..4].to_vec(), 5, 12.0, 1);
        let one = evaluate_batched(
            &c,
            || Ok(OneAtATime(ModelPolicy::new(make(), false))),
            &no_progress,
        )
        .unwrap();
        let many = evaluate_batched(
            &EvalConfig {
                threads: 2,
                ..c.clone()
            },
            || Ok(ModelPolicy::new(make(), false)),
            &no_progress,
        )
        .unwrap();
        same_trials(&one.trials, &many.trials);
        // The arm moved, differently from trial to trial.
        let travel: Vec<f32> = one.trials.iter().map(|t| t.tool_travel_m).collect();
        assert!(travel.iter().all(|&t| t > 0.0), "{travel:?}");
        assert!(travel.iter().any(|&t| t != travel[0]), "{travel:?}");
    }

    #[test]
    fn shipped_checkpoint_batched_is_one_at_a_time() {
        let dir = shipped("asor-ea-cpu");
        let c = cfg(vec![TaskSpec::PAPER[0], TaskSpec::PAPER[8]], 3, 20.0, 1);
        let load = || ModelPolicy::load(&dir, false);
        let one = evaluate_batched(&c, || load().map(OneAtATime), &no_progress).unwrap();
        let many = evaluate_batched(
            &EvalConfig {
                threads: 2,
                ..c.clone()
            },
            load,
            &no_progress,
        )
        .unwrap();
        same_trials(&one.trials, &many.trials);
        eprintln!("{}", one.markdown());
    }

    /// Set by [`train_threads_keep_every_pool`] for its child: `unset`
    /// (the child checks what is set) or the value the parent gave both
    /// variables (the child checks nothing changes).
    const THREADS_CHILD: &str = "ASOR_TRAIN_THREADS_CHILD";

    #[test]
    #[ignore = "the child process of train_threads_keep_every_pool"]
    fn train_threads_child() {
        let Ok(mode) = std::env::var(THREADS_CHILD) else {
            return;
        };
        let logical = std::thread::available_parallelism().unwrap().get();
        let nothing = TrainThreads {
            rayon_num_threads: None,
            candle_num_threads: None,
        };
        if mode == "unset" {
            assert!(std::env::var_os("RAYON_NUM_THREADS").is_none());
            assert!(std::env::var_os("CANDLE_NUM_THREADS").is_none());
            let candle = candle_core::utils::get_num_threads();
            assert_eq!(
                train_threads(),
                TrainThreads {
                    rayon_num_threads: Some(candle),
                    candle_num_threads: Some(1),
                }
            );
            assert_eq!(
                std::env::var("RAYON_NUM_THREADS").as_deref(),
                Ok(candle.to_string().as_str())
            );
            assert_eq!(std::env::var("CANDLE_NUM_THREADS").as_deref(), Ok("1"));
            // candle's matmuls keep their count, rayon's pool the size it
            // picks with the variable unset.
            assert_eq!(candle_core::utils::get_num_threads(), candle);
            assert_eq!(rayon::current_num_threads(), logical);
            // Set now: a second call touches nothing.
            assert_eq!(train_threads(), nothing);
        } else {
            assert_eq!(train_threads(), nothing);
            assert_eq!(
                std::env::var("RAYON_NUM_THREADS").as_deref(),
                Ok(mode.as_str())
            );
            assert_eq!(
                std::env::var("CANDLE_NUM_THREADS").as_deref(),
                Ok(mode.as_str())
            );
            assert_eq!(rayon::current_num_threads(), mode.parse::<usize>().unwrap());
        }
    }

    /// `asor train`'s thread setup, in child processes of this test binary
    /// (a test cannot set the environment): with the variables unset they
    /// are set and rayon's pool keeps its default size; with them set,
    /// nothing changes.
    #[test]
    fn train_threads_keep_every_pool() {
        for mode in ["unset", "3"] {
            let mut child = std::process::Command::new(std::env::current_exe().unwrap());
            child
                .args([
                    "--ignored",
                    "--exact",
                    "--test-threads=1",
                    "policy::tests::train_threads_child",
                ])
                .env(THREADS_CHILD, mode)
                .env_remove("RAYON_RS_NUM_CPUS");
            for var in CANDLE_THREAD_VARS {
                if mode == "unset" {
                    child.env_remove(var);
                } else {
                    child.env(var, mode);
                }
            }
            let run = child.output().unwrap();
            let out = String::from_utf8_lossy(&run.stdout);
            assert!(
                run.status.success() && out.contains("1 passed"),
                "child ({mode}): {}\n{out}{}",
                run.status,
                String::from_utf8_lossy(&run.stderr)
            );
        }
    }

    /// Where [`asor_eval_path_child`] writes its trials (set by the parent test).
    const CHILD_OUT: &str = "ASOR_EVAL_PATH_CHILD_OUT";

    fn shipped_cfg() -> EvalConfig {
        cfg(vec![TaskSpec::PAPER[0], TaskSpec::PAPER[8]], 3, 20.0, 1)
    }

    /// `asor eval`'s path: the environment [`candle_inline`] sets (given by
    /// the parent test, as a test cannot set it), two workers in lockstep.
    #[test]
    #[ignore = "the child process of asor_eval_path_is_one_at_a_time"]
    fn asor_eval_path_child() {
        let Some(out) = std::env::var_os(CHILD_OUT) else {
            return;
        };
        for var in CANDLE_THREAD_VARS {
            assert_eq!(std::env::var(var).as_deref(), Ok("1"), "{var}");
        }
        // Nothing left to set: the parent set it all.
        assert!(candle_inline().is_empty());
        let dir = shipped("asor-ea-cpu");
        let many = evaluate_batched(
            &EvalConfig {
                threads: 2,
                ..shipped_cfg()
            },
            || ModelPolicy::load(&dir, false),
            &no_progress,
        )
        .unwrap();
        std::fs::write(out, serde_json::to_vec(&many.trials).unwrap()).unwrap();
    }

    /// The trials of `asor eval`'s path (candle inline, lockstep, two
    /// workers), run in a child process of this test binary, are the
    /// trials run one at a time here without that environment, bit for bit.
    #[test]
    fn asor_eval_path_is_one_at_a_time() {
        let dir = shipped("asor-ea-cpu");
        let one = evaluate_batched(
            &shipped_cfg(),
            || ModelPolicy::load(&dir, false).map(OneAtATime),
            &no_progress,
        )
        .unwrap();
        let out = std::env::temp_dir().join(format!("asor-eval-path-{}.json", std::process::id()));
        let mut child = std::process::Command::new(std::env::current_exe().unwrap());
        child
            .args([
                "--ignored",
                "--exact",
                "policy::tests::asor_eval_path_child",
            ])
            .env(CHILD_OUT, &out);
        for var in CANDLE_THREAD_VARS {
            child.env(var, "1");
        }
        let run = child.output().unwrap();
        assert!(
            run.status.success(),
            "child: {}\n{}{}",
            run.status,
            String::from_utf8_lossy(&run.stdout),
            String::from_utf8_lossy(&run.stderr)
        );
        let many: Vec<TrialResult> = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
        let _ = std::fs::remove_file(&out);
        same_trials(&one.trials, &many);
        assert!(one.trials.iter().all(|t| t.tool_travel_m > 0.0));
    }
}

/// Where the time of a trial goes, measured on the shipped checkpoints:
/// `cargo test --release --workspace --locked --lib -- --ignored --nocapture profile_trial_costs`.
#[cfg(test)]
mod profile {
    use super::*;
    use asor_model::{Runner, TaskCode};
    use asor_world::{Clutter, Pulses, Sim, SimConfig};
    use std::path::PathBuf;
    use std::time::{Duration, Instant};

    #[derive(Default)]
    struct Clock(Duration, usize);

    impl Clock {
        fn time<T>(&mut self, f: impl FnOnce() -> T) -> T {
            let t = Instant::now();
            let r = f();
            self.0 += t.elapsed();
            self.1 += 1;
            r
        }
        fn ms(&self) -> f64 {
            self.0.as_secs_f64() * 1e3
        }
    }

    #[test]
    #[ignore = "a measurement, not a check"]
    fn profile_trial_costs() {
        for name in ["asor-ea-cpu", "no-attention-cpu"] {
            let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("../../models")
                .join(name);
            let model = checkpoint::load(&dir, &Device::Cpu).unwrap();
            let size = model.config().size as u32;
            let period = model.config().step_size as u32;
            let pre = Preprocess { size };
            let mut runner = Runner::new(checkpoint::load(&dir, &Device::Cpu).unwrap());
            let (mut physics, mut render, mut prep) =
                (Clock::default(), Clock::default(), Clock::default());
            let (mut att, mut vis, mut gen_less, mut motor) = (
                Clock::default(),
                Clock::default(),
                Clock::default(),
                Clock::default(),
            );
            let mut frames = Vec::new();
            let total = Instant::now();
            for (i, task) in TaskSpec::PAPER.iter().take(4).enumerate() {
                for clutter in [Clutter::NONE, Clutter::PAPER] {
                    let (spec, _) =
                        asor_eval::scene_for_trial(*task, clutter, 7 + i as u64).unwrap();
                    let mut sim = Sim::new(&spec, SimConfig::default());
                    runner.reset(*task).unwrap();
                    let code = TaskCode::new(*task, &Device::Cpu).unwrap();
                    let mut state = model.motor_state().unwrap();
                    for k in 0..300u32 {
                        if k % period == 0 {
                            let f = render.time(|| sim.render(size));
                            let img = RgbImage::from_raw(f.width, f.height, f.rgb).unwrap();
                            let x = prep.time(|| pre.chw(&img, (0, 0)));
                            // The one-frame path, stage by stage.
                            let a = att.time(|| model.attention_step(&x, &code).unwrap());
                            let input = a.as_ref().map_or(&x[..], |a| &a.masked[..]);
                            let v = vis.time(|| model.vision_step(input, &code).unwrap());
                            gen_less.time(|| {
                                let t = Tensor::from_slice(
                                    input,
                                    (1, 3, size as usize, size as usize),
                                    &Device::Cpu,
                                )
                                .unwrap();
                                let (t13, _) =
                                    asor_model::task_tensors(&[*task], &Device::Cpu).unwrap();
                                let z =
                                    Tensor::zeros((1, model.config().dz), DType::F32, &Device::Cpu)
                                        .unwrap();
                                model
                                    .encode(&t, &t13, &z, Mode::Eval)
                                    .unwrap()
                                    .mean
                                    .flatten_all()
                                    .unwrap()
                                    .to_vec1::<f32>()
                                    .unwrap()
                            });
                            let row =
                                motor.time(|| model.motor_row(&v.mean, &code, &mut state).unwrap());
                            if let Some(p) = Pulses::from_dataset_row(&row) {
                                sim.command(&p);
                            }
                            frames.push(img);
                        }
                        physics.time(|| sim.step());
                    }
                }
            }
            let wall = total.elapsed().as_secs_f64() * 1e3;
            let steps = physics.1;
            eprintln!(
                "{name}: {} trials x 300 control steps, {} policy steps, {wall:.0} ms",
                8, render.1
            );
            for (what, c) in [
                ("physics (Sim::step, per control step)", &physics),
                ("render (Sim::render, per policy step)", &render),
                ("preprocess (Preprocess::chw)", &prep),
                ("attention_step", &att),
                ("vision_step (encoder + generator)", &vis),
                ("encoder alone", &gen_less),
                ("motor_row", &motor),
            ] {
                eprintln!(
                    "  {what:42} {:8.1} ms total {:8.3} ms each ({:4.1} %)",
                    c.ms(),
                    c.ms() / c.1.max(1) as f64,
                    100.0 * c.ms() / wall
                );
            }
            let _ = steps;
            // The batched passes: LANES frames, ROWS at a time.
            let mut batched =
                ModelPolicy::new(checkpoint::load(&dir, &Device::Cpu).unwrap(), false);
            let n = batched.lanes.len();
            for l in 0..n {
                batched
                    .reset_lane(l, TaskSpec::PAPER[l % TaskSpec::PAPER.len()], 1)
                    .unwrap();
            }
            let mut fw = Clock::default();
            for chunk in frames.chunks(n).filter(|c| c.len() == n) {
                let steps: Vec<(usize, &RgbImage)> = chunk.iter().enumerate().collect();
                fw.time(|| batched.forward(&steps).unwrap());
            }
            eprintln!(
                "  batched forward of {n} frames in passes of {} (preprocess, attention, encoder, motor): {:.2} ms a call, {:.3} ms a row",
                batched.rows,
                fw.ms() / fw.1.max(1) as f64,
                fw.ms() / (fw.1.max(1) * n) as f64
            );
        }
    }
}

/// Closed-loop evaluation speed of the shipped `asor-ea-cpu` checkpoint at
/// several pass sizes, interleaved in one process (round-robin, so a change
/// of machine load hits every variant alike):
/// `ASOR_EVAL_SPEED_ROWS=3,5,8,16 ASOR_EVAL_SPEED_ROUNDS=2 cargo test --release --workspace --lib -- --ignored --nocapture eval_speed`.
#[cfg(test)]
mod eval_speed {
    use super::*;
    use asor_eval::{EvalConfig, evaluate_batched};
    use asor_world::Clutter;
    use std::time::Instant;

    /// CPU seconds (user + system) this process has used so far.
    fn cpu_seconds() -> f64 {
        let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
        let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
        let f: Vec<f64> = rest
            .split_whitespace()
            .map(|v| v.parse().unwrap_or(0.0))
            .collect();
        // Fields 14 and 15 of stat(5), counted after the command name; 100 ticks a second.
        (f.get(11).copied().unwrap_or(0.0) + f.get(12).copied().unwrap_or(0.0)) / 100.0
    }

    fn env_list(name: &str, default: &[usize]) -> Vec<usize> {
        std::env::var(name).map_or_else(
            |_| default.to_vec(),
            |v| v.split(',').filter_map(|x| x.trim().parse().ok()).collect(),
        )
    }

    #[test]
    #[ignore = "a measurement, not a check"]
    fn eval_speed() {
        let dir =
            std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models/asor-ea-cpu");
        let rows = env_list("ASOR_EVAL_SPEED_ROWS", &[3, 5, 8, 16]);
        let rounds = env_list("ASOR_EVAL_SPEED_ROUNDS", &[2])[0];
        let trials = env_list("ASOR_EVAL_SPEED_TRIALS", &[2])[0];
        let cfg = EvalConfig {
            tasks: TaskSpec::PAPER.to_vec(),
            clutter: vec![Clutter::NONE, Clutter::PAPER],
            trials,
            seed: 1,
            max_seconds: 120.0,
            threads: 0,
            rrd_dir: None,
            rrd_trials: 0,
        };
        let mut first: Vec<Option<Vec<asor_eval::TrialResult>>> = vec![None; rows.len()];
        for round in 0..rounds {
            for (i, &r) in rows.iter().enumerate() {
                let (cpu, t) = (cpu_seconds(), Instant::now());
                let rep = evaluate_batched(
                    &cfg,
                    || {
                        ModelPolicy::load(&dir, false)
                            .map(|p| ModelPolicy::with_rows(p.model, false, r))
                    },
                    &|_, _| {},
                )
                .unwrap();
                let (wall, cpu) = (t.elapsed().as_secs_f64(), cpu_seconds() - cpu);
                let n = rep.trials.len();
                let steps: u64 = rep.trials.iter().map(|t| t.policy_steps).sum();
                let ok = rep.trials.iter().filter(|t| t.success).count();
                let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
                eprintln!(
                    "round {round} rows {r:2}: {n} trials ({ok} successes, {steps} policy steps) in {wall:.1} s = {:.1} trials/min; {cpu:.1} CPU s = {:.3} CPU s/trial; load {}",
                    n as f64 * 60.0 / wall,
                    cpu / n as f64,
                    load.split_whitespace().next().unwrap_or("?")
                );
                match &first[i] {
                    Some(f) => assert_eq!(f, &rep.trials, "rows {r}: a rerun differs"),
                    None => first[i] = Some(rep.trials),
                }
            }
        }
    }
}

#[cfg(test)]
mod batch_cost {
    use super::*;
    use std::time::Instant;

    #[test]
    #[ignore = "a measurement, not a check"]
    fn batch_cost() {
        let dir =
            std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models/asor-ea-cpu");
        let model = checkpoint::load(&dir, &Device::Cpu).unwrap();
        let cfg = model.config().clone();
        let s = cfg.size;
        for n in [1usize, 2, 4, 8, 16, 32] {
            let x = Tensor::ones((n, 3, s, s), DType::F32, &Device::Cpu).unwrap();
            let tasks: Vec<TaskSpec> = (0..n).map(|i| TaskSpec::PAPER[i % 10]).collect();
            let (t13, t17) = asor_model::task_tensors(&tasks, &Device::Cpu).unwrap();
            let z = Tensor::zeros((n, cfg.dz), DType::F32, &Device::Cpu).unwrap();
            let reps = 64 / n;
            let mut ta = 0.0;
            let mut te = 0.0;
            let mut tm = 0.0;
            for _ in 0..reps {
                let t = Instant::now();
                let (_, masked) = model.attend(&x, &t13, Mode::Eval).unwrap().unwrap();
                let _ = masked.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                ta += t.elapsed().as_secs_f64();
                let t = Instant::now();
                let e = model.encode(&masked, &t13, &z, Mode::Eval).unwrap();
                let _ = e.mean.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                te += t.elapsed().as_secs_f64();
                let t = Instant::now();
                let mut st = model.motor.zero_state(n, &Device::Cpu).unwrap();
                let _ = model
                    .motor_step(&t17, &e.mean, &mut st)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap();
                tm += t.elapsed().as_secs_f64();
            }
            let per = |t: f64| t * 1e3 / (reps * n) as f64;
            eprintln!(
                "n={n:2}: per row attention {:.3} ms, encoder {:.3} ms, motor {:.3} ms",
                per(ta),
                per(te),
                per(tm)
            );
            if std::env::var_os("ASOR_KERNEL_PROFILE").is_some() {
                eprintln!("   {:?}", asor_kernels::cpu::profile::report());
            }
        }
    }
}
