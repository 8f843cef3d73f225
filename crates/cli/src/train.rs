//! `asor train`: trains one method's networks on a data directory, with
//! a Rerun recording of the losses and pictures, atomic checkpoints, and an
//! exact `--resume`.
//!
//! Exactness of a resume rests on three things: batch `k` is a pure
//! function of (data, sampler config, seed, k) (`asor_augment::Sampler`),
//! the reparameterisation noise of step `k` comes from `Rng::derive(seed,
//! k)`, and the checkpoint holds the optimisers' moments next to the
//! weights and running statistics.

use std::collections::HashMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use asor_augment::{Batch, LiveClutter, Preprocess, Sampler, SamplerConfig, Sources};
use asor_kernels::{AdamW, AdamWState};
use asor_model::{
    ATT_PREFIX, AsorModel, LossOptions, MaskGrad, Method, Mode, ModelConfig, RcTwins, Stream,
    StreamNegatives, TrainBatch, absent_paper_task, checkpoint, class_labels, negative_tasks,
    streams_for, task_tensors,
};
use asor_world::Rng;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{Optimizer, ParamsAdamW, VarMap};
use serde::{Deserialize, Serialize};

use crate::rrd::APP_ID;

/// Everything that defines a training run; stored in the checkpoint so a
/// resume continues with the same settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainPlan {
    /// The network configuration.
    pub model: ModelConfig,
    /// The data directory (laid out as `asor quickstart` writes it).
    pub data: PathBuf,
    /// Joint (vision + motor) training steps.
    pub steps: u64,
    /// Sequences per batch (each of `model.seq_len` frames, per stream).
    pub seqs: usize,
    /// Learning rate of the attention, encoder, generator and motor networks.
    pub lr: f64,
    /// Learning rate of the discriminator.
    pub dis_lr: f64,
    /// Weight decay of both optimisers.
    pub weight_decay: f64,
    /// The seed of everything random in the run.
    pub seed: u64,
    /// Steps between checkpoints.
    pub checkpoint_every: u64,
    /// Steps between logged losses.
    pub log_every: u64,
    /// Steps between logged pictures.
    pub image_every: u64,
    /// Motor fine-tuning steps on cached latents after the joint training.
    pub motor_steps: u64,
    /// Motor fine-tuning learning rate (the authors' 1e-3).
    pub motor_lr: f64,
    /// Augmented copies per demonstration for the motor fine-tuning (ASOR methods).
    pub motor_copies: usize,
    /// Steps at the start in which the attention L1 and similarity terms
    /// are off (classification and reconstruction shape the mask first).
    #[serde(default)]
    pub att_warmup: u64,
    /// Steps over which those terms then ramp linearly to full weight.
    #[serde(default)]
    pub att_ramp: u64,
    /// The gradient through the attention mask.
    #[serde(default)]
    pub mask_grad: MaskGrad,
    /// Keep the masked-frame reconstruction out of the attention gradient
    /// (the authors' `unchain_backward`).
    #[serde(default)]
    pub cut_rec_att: bool,
    /// Sequences per motor fine-tuning batch (the authors' 100).
    #[serde(default = "default_motor_batch")]
    pub motor_batch: usize,
    /// The authors' target noise in the motor fine-tuning: each target
    /// joint moves by `N(0, std_task · |N(0, σ)|)` with σ this value
    /// (their 0.05) and `std_task` the joint's spread over the task's demos.
    #[serde(default)]
    pub motor_target_noise: f64,
    /// Steps of the attention network alone (its classification, L1 and
    /// similarity terms, nothing else runs) before the joint steps; the
    /// warm-up and ramp count from the first of them.
    #[serde(default)]
    pub att_pretrain: u64,
    /// Sequences per batch of those steps (0: `seqs`).
    #[serde(default)]
    pub att_seqs: usize,
    /// Classify clean frames under an absent object's code as "not here"
    /// ([`LossOptions::att_negatives`]).
    #[serde(default)]
    pub att_negatives: bool,
    /// Classify cluttered frames under an absent object's code as "not
    /// here" too ([`LossOptions::att_clutter_negatives`]).
    #[serde(default)]
    pub att_clutter_negatives: bool,
    /// Factor on the attention L1 term ([`LossOptions::att_l1_scale`]).
    #[serde(default = "one")]
    pub att_l1_scale: f64,
    /// Classify the masked frame ([`LossOptions::att_classify_masked`]).
    #[serde(default)]
    pub att_classify_masked: bool,
    /// Attention-only steps after each joint step (0: none). They draw
    /// from the attention steps' sampler and optimiser and advance
    /// `att_step`, so a resumed run repeats them exactly.
    #[serde(default)]
    pub att_interleave: u64,
    /// The interleaved attention steps follow every this many joint steps
    /// (1: each).
    #[serde(default = "one_u64")]
    pub att_interleave_every: u64,
    /// The similarity term on rendered pairs (O_RC and its clean twin,
    /// [`LossOptions::att_rc_pairs`]); may be turned on at a resume.
    #[serde(default)]
    pub att_rc_pairs: bool,
    /// Factor on the rendered-pair term ([`LossOptions::att_rc_scale`]);
    /// may change at a resume.
    #[serde(default = "one")]
    pub att_rc_scale: f64,
    /// The joint step from which the attention network is frozen
    /// ([`LossOptions::att_frozen`]; no interleaved attention steps after
    /// it); may change at a resume.
    #[serde(default)]
    pub att_freeze_at: Option<u64>,
    /// The floor under each frame's open share of the mask
    /// ([`LossOptions::att_area_floor`]; 0: none).
    #[serde(default)]
    pub att_area_floor: f64,
    /// The ceiling over each frame's open share of the mask
    /// ([`LossOptions::att_area_ceiling`]; `None`: none).
    #[serde(default)]
    pub att_area_ceiling: Option<f64>,
    /// The cut's split backward ([`LossOptions::cut_split`]); runs started
    /// before it have none (and keep none at a resume).
    #[serde(default)]
    pub cut_split: bool,
}

fn one_u64() -> u64 {
    1
}

fn one() -> f64 {
    1.0
}

fn default_motor_batch() -> usize {
    16
}

impl TrainPlan {
    /// The loss options of joint step `k` (the attention warm-up ramp).
    pub fn loss_options(&self, k: u64) -> LossOptions {
        let mask_terms = if k < self.att_warmup {
            0.0
        } else if self.att_ramp == 0 {
            1.0
        } else {
            ((k - self.att_warmup + 1) as f64 / self.att_ramp as f64).min(1.0)
        };
        LossOptions {
            mask_terms,
            att_l1_scale: self.att_l1_scale,
            mask_grad: self.mask_grad,
            cut_rec_att: self.cut_rec_att,
            cut_split: self.cut_split,
            att_negatives: self.att_negatives,
            att_clutter_negatives: self.att_clutter_negatives,
            att_classify_masked: self.att_classify_masked,
            att_rc_pairs: self.att_rc_pairs,
            att_rc_scale: self.att_rc_scale,
            att_frozen: false,
            att_area_floor: self.att_area_floor,
            att_area_ceiling: self.att_area_ceiling,
        }
    }

    /// Whether joint step `k` runs behind a frozen attention network.
    pub fn att_frozen_at(&self, k: u64) -> bool {
        self.att_freeze_at.is_some_and(|f| k >= f)
    }
}

/// What the checkpoint's `trainer.json` holds.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct TrainerState {
    plan: TrainPlan,
    /// Attention-only steps done (of `plan.att_pretrain`).
    #[serde(default)]
    att_step: u64,
    step: u64,
    motor_done: bool,
    wall_seconds: f64,
    command_lines: Vec<String>,
}

const TRAINER_FILE: &str = "trainer.json";
const OPT_NET_FILE: &str = "optimizer-net.safetensors";
const OPT_DIS_FILE: &str = "optimizer-dis.safetensors";
const OPT_ATT_FILE: &str = "optimizer-att.safetensors";
/// Mixed into the seed for the attention-only steps' batches.
const ATT_SEED: u64 = 0x6174_7465_6e74;
/// The motor network as the joint training left it, before its
/// fine-tuning: a fine-tuning with other settings starts from it again.
const MOTOR_JOINT_FILE: &str = "motor-joint.safetensors";
/// The checkpoint directory inside a run directory.
pub const CHECKPOINT_DIR: &str = "checkpoint";

/// The attention-only steps' own batches and metrics file.
struct AttentionRun {
    sampler: Sampler,
    seqs: usize,
    seed: u64,
    metrics: fs::File,
    /// The header line the rows below it follow (the file's last one), so
    /// a resume that changes the logged terms (an area ceiling set at a
    /// `--resume`) writes a new one.
    head: Option<String>,
}

/// The last header line (`att_step,…`) of a metrics file, if any.
fn last_header(path: &Path) -> Option<String> {
    let text = fs::read_to_string(path).ok()?;
    text.lines()
        .rev()
        .find(|l| l.starts_with("att_step,"))
        .map(str::to_owned)
}

/// A progress callback: (done, total, message).
pub type Progress<'a> = &'a mut dyn FnMut(u64, u64, &str);

/// The training inputs of a batch as tensors (`sources` for the objects
/// of its O_RC stills).
pub fn to_tensors(
    b: &Batch,
    sources: &Sources,
    cfg: &ModelConfig,
    seqs: usize,
    seed: u64,
    step: u64,
    dev: &Device,
) -> Result<TrainBatch> {
    let n = seqs * cfg.seq_len;
    let s = cfg.size;
    let streams = streams_for(cfg);
    let img = |v: &Vec<f32>| Tensor::from_slice(v, (n, 3, s, s), dev);
    let mut images = Vec::new();
    for st in &streams {
        let data = match st {
            Stream::D => &b.d,
            Stream::Da => &b.da,
            Stream::Ea => &b.ea,
            Stream::Eac => &b.eac,
            Stream::Rc => &b.rc,
        };
        images.push((*st, img(data)?));
    }
    let (task13, task17) = task_tensors(&b.tasks, dev)?;
    let (negative13, _) = task_tensors(&negative_tasks(&b.tasks), dev)?;
    let clutter_negatives = clutter_negatives(b, sources, &streams, step, dev)?;
    let (shape, colour) = class_labels(&b.tasks, dev)?;
    let joints: Vec<f32> = b.joints.iter().flatten().copied().collect();
    let mut rng = Rng::derive(seed ^ 0x006e_6f69_7365, step);
    let mut normal = |k: usize| -> Vec<f32> { (0..k).map(|_| rng.normal()).collect() };
    let noise = normal(streams.len() * n * cfg.dz);
    let prior = normal(n * cfg.dz);
    Ok(TrainBatch {
        images,
        task13,
        negative13,
        clutter_negatives,
        task17,
        shape,
        colour,
        joints: Tensor::from_vec(joints, (seqs, cfg.seq_len, 7), dev)?,
        noise: Tensor::from_vec(noise, (streams.len() * n, cfg.dz), dev)?,
        prior_z: Tensor::from_vec(prior, (n, cfg.dz), dev)?,
        rc_twins: rc_twins(b, cfg, dev)?,
    })
}

/// The elements with a real O_RC still and the still's clean twin, when
/// the batch has twins.
fn rc_twins(b: &Batch, cfg: &ModelConfig, dev: &Device) -> Result<Option<RcTwins>> {
    if b.rc_twin.is_empty() {
        return Ok(None);
    }
    let s = cfg.size;
    let len = 3 * s * s;
    let rows: Vec<u32> = (0..b.len())
        .filter(|&i| b.rc_valid[i])
        .map(|i| i as u32)
        .collect();
    let mut images = Vec::with_capacity(rows.len() * len);
    for &i in &rows {
        images.extend_from_slice(&b.rc_twin[i as usize * len..(i as usize + 1) * len]);
    }
    let m = rows.len();
    Ok(Some(RcTwins {
        rows: Tensor::from_vec(rows, m, dev)?,
        images: Tensor::from_vec(images, (m, 3, s, s), dev)?,
    }))
}

/// The objects each element's cluttered frames show — O_EAC: the pasted
/// target and distractors; O_RC: the still's label (O_EAC's when `rc`
/// repeats it) — and for each element with an absent paper object, that
/// object's code, rotating with the element and the step.
fn clutter_negatives(
    b: &Batch,
    sources: &Sources,
    streams: &[Stream],
    step: u64,
    dev: &Device,
) -> Result<Vec<StreamNegatives>> {
    let rc_labels = sources.real_clutter().map(|s| s.labels());
    let mut out = Vec::new();
    for &stream in streams {
        if !matches!(stream, Stream::Eac | Stream::Rc) {
            continue;
        }
        let mut rows = Vec::new();
        let mut tasks = Vec::new();
        for (i, (task, info)) in b.tasks.iter().zip(&b.info).enumerate() {
            let mut present = vec![(task.shape, task.colour)];
            match (stream, info.rc_index, rc_labels) {
                (Stream::Rc, Some(j), Some(labels)) => {
                    let l = labels
                        .get(j)
                        .with_context(|| format!("O_RC still {j} has no label"))?;
                    present.extend(l.objects.iter().map(|o| (o.shape, o.colour)));
                }
                _ => present.extend(info.eac_layout.items.iter().map(|o| (o.shape, o.colour))),
            }
            if let Some(t) = absent_paper_task(*task, &present, i + step as usize) {
                rows.push(i as u32);
                tasks.push(t);
            }
        }
        let m = rows.len();
        let code13 = if m == 0 {
            Tensor::zeros((0, 13), DType::F32, dev)?
        } else {
            task_tensors(&tasks, dev)?.0
        };
        out.push(StreamNegatives {
            stream,
            rows: Tensor::from_vec(rows, m, dev)?,
            code13,
        });
    }
    Ok(out)
}

/// A trainable model: seeded initial weights, or a checkpoint's.
pub fn init_model(
    cfg: &ModelConfig,
    seed: u64,
    from: Option<&Path>,
    dev: &Device,
) -> Result<(VarMap, AsorModel)> {
    let (varmap, model) = checkpoint::trainable(cfg, None, dev)?;
    match from {
        Some(dir) => {
            let mut vm = varmap.clone();
            vm.load(checkpoint::weights_path(dir))
                .with_context(|| format!("loading {}", dir.display()))?;
        }
        None => seed_weights(&varmap, seed)?,
    }
    Ok((varmap, model))
}

/// Draws every weight matrix / kernel (the variables candle initialised
/// from Normal(0.02)) again from the run's seed, so a seed means the same
/// initial network (candle's CPU generator cannot be seeded). Each
/// variable's values come from a generator derived from its name, so they
/// do not depend on construction order.
fn seed_weights(vm: &VarMap, seed: u64) -> Result<()> {
    let data = vm.data().lock().expect("varmap lock");
    for (name, var) in data.iter() {
        if !name.ends_with("weight") {
            continue;
        }
        let tag = name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
            (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3)
        });
        let mut rng = Rng::derive(seed, tag);
        let n = var.elem_count();
        let v: Vec<f32> = (0..n)
            .map(|_| rng.normal() * asor_model::layers::INIT_STD as f32)
            .collect();
        var.set(&Tensor::from_vec(v, var.shape(), var.device())?)?;
    }
    Ok(())
}

fn optimizer(vars: Vec<Var>, lr: f64, wd: f64) -> Result<AdamW> {
    Ok(AdamW::new(
        vars,
        ParamsAdamW {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: wd,
        },
    )?)
}

fn state_bytes(st: &AdamWState) -> Result<Vec<u8>> {
    let mut map: HashMap<String, Tensor> = HashMap::new();
    map.insert("step".into(), Tensor::new(&[st.step as u32], &Device::Cpu)?);
    for (i, (m, v)) in st.moments.iter().enumerate() {
        map.insert(
            format!("m.{i:05}"),
            Tensor::from_slice(m, m.len(), &Device::Cpu)?,
        );
        map.insert(
            format!("v.{i:05}"),
            Tensor::from_slice(v, v.len(), &Device::Cpu)?,
        );
    }
    let tmp = std::env::temp_dir().join(format!(
        "asor-opt-{}-{}.safetensors",
        std::process::id(),
        st.moments.len()
    ));
    candle_core::safetensors::save(&map, &tmp)?;
    let bytes = fs::read(&tmp)?;
    let _ = fs::remove_file(&tmp);
    Ok(bytes)
}

fn read_state(path: &Path) -> Result<AdamWState> {
    let map = candle_core::safetensors::load(path, &Device::Cpu)
        .with_context(|| format!("reading optimizer state {}", path.display()))?;
    let step = map
        .get("step")
        .context("optimizer state without a step")?
        .to_vec1::<u32>()?[0] as usize;
    let mut moments = Vec::new();
    for i in 0.. {
        let (Some(m), Some(v)) = (map.get(&format!("m.{i:05}")), map.get(&format!("v.{i:05}")))
        else {
            break;
        };
        moments.push((m.to_vec1::<f32>()?, v.to_vec1::<f32>()?));
    }
    Ok(AdamWState { step, moments })
}

/// The plan stored in the checkpoint of the run in `out`.
pub fn stored_plan(out: &Path) -> Result<TrainPlan> {
    checkpoint::recover(&out.join(CHECKPOINT_DIR))?;
    let path = out.join(CHECKPOINT_DIR).join(TRAINER_FILE);
    let text = fs::read_to_string(&path)
        .with_context(|| format!("--resume: no checkpoint at {}", path.display()))?;
    let st: TrainerState =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    Ok(st.plan)
}

const MOTOR_PREFIX: &str = "mdn.";

/// The variables under `prefix` as safetensors bytes.
fn prefix_bytes(vm: &VarMap, prefix: &str) -> Result<Vec<u8>> {
    let map: HashMap<String, Tensor> = {
        let data = vm.data().lock().expect("varmap lock");
        data.iter()
            .filter(|(k, _)| k.starts_with(prefix))
            .map(|(k, v)| Ok((k.clone(), v.as_tensor().copy()?)))
            .collect::<candle_core::Result<_>>()?
    };
    let tmp = std::env::temp_dir().join(format!("asor-vars-{}.safetensors", std::process::id()));
    candle_core::safetensors::save(&map, &tmp)?;
    let bytes = fs::read(&tmp)?;
    let _ = fs::remove_file(&tmp);
    Ok(bytes)
}

/// Sets the variables under `prefix` from a safetensors file.
fn set_prefix(vm: &VarMap, path: &Path, prefix: &str) -> Result<()> {
    let map = candle_core::safetensors::load(path, &Device::Cpu)
        .with_context(|| format!("reading {}", path.display()))?;
    let data = vm.data().lock().expect("varmap lock");
    for (k, var) in data.iter().filter(|(k, _)| k.starts_with(prefix)) {
        let t = map
            .get(k)
            .with_context(|| format!("{} lacks {k}", path.display()))?;
        var.set(t)
            .with_context(|| format!("{}: {k}", path.display()))?;
    }
    Ok(())
}

/// Trains a run in `out` (a new run, or `resume` an existing one).
pub fn train(
    out: &Path,
    plan: Option<TrainPlan>,
    resume: bool,
    prefetch: bool,
    command_line: &str,
    progress: Progress,
) -> Result<PathBuf> {
    let dev = Device::Cpu;
    let ck = out.join(CHECKPOINT_DIR);
    let (mut state, from) = if resume {
        if checkpoint::recover(&ck)? {
            tracing::warn!(
                "{}: put back the previous checkpoint (a save had stopped mid-swap)",
                ck.display()
            );
        }
        let path = ck.join(TRAINER_FILE);
        let text = fs::read_to_string(&path)
            .with_context(|| format!("--resume: no checkpoint at {}", path.display()))?;
        let mut st: TrainerState =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        if let Some(p) = plan {
            // Only the step budgets and the motor fine-tuning (which runs
            // after the joint steps, from the frozen vision) may change.
            let mut same = p.clone();
            same.steps = st.plan.steps;
            same.motor_steps = st.plan.motor_steps;
            same.motor_lr = st.plan.motor_lr;
            same.motor_batch = st.plan.motor_batch;
            same.motor_copies = st.plan.motor_copies;
            same.motor_target_noise = st.plan.motor_target_noise;
            // How many attention steps follow each joint step may change
            // between invocations (the command lines record each).
            same.att_interleave = st.plan.att_interleave;
            same.att_interleave_every = st.plan.att_interleave_every;
            same.att_rc_pairs = st.plan.att_rc_pairs;
            same.att_rc_scale = st.plan.att_rc_scale;
            same.att_freeze_at = st.plan.att_freeze_at;
            same.att_area_ceiling = st.plan.att_area_ceiling;
            // A run keeps the backward it started with (runs from before
            // the split have none), whatever this command line says.
            same.cut_split = st.plan.cut_split;
            // The attention-only steps may grow while no joint step has run.
            if st.step == 0 && p.att_pretrain >= st.att_step {
                same.att_pretrain = st.plan.att_pretrain;
            }
            if same != st.plan {
                bail!(
                    "--resume: the run in {} was started with other settings; only --steps, the --motor-* settings and (before the joint steps) --att-pretrain may change",
                    out.display()
                );
            }
            let motor_same = p.motor_lr == st.plan.motor_lr
                && p.motor_batch == st.plan.motor_batch
                && p.motor_copies == st.plan.motor_copies
                && p.motor_target_noise == st.plan.motor_target_noise;
            if !motor_same {
                st.motor_done = false;
                st.plan.motor_lr = p.motor_lr;
                st.plan.motor_batch = p.motor_batch;
                st.plan.motor_copies = p.motor_copies;
                st.plan.motor_target_noise = p.motor_target_noise;
            }
            if p.steps < st.step {
                bail!(
                    "--resume: --steps {} is below the {} steps already done",
                    p.steps,
                    st.step
                );
            }
            if p.steps > st.plan.steps || p.motor_steps != st.plan.motor_steps {
                st.motor_done = st.motor_done
                    && p.steps == st.plan.steps
                    && p.motor_steps == st.plan.motor_steps;
            }
            st.plan.steps = p.steps;
            st.plan.motor_steps = p.motor_steps;
            st.plan.att_pretrain = p.att_pretrain;
            st.plan.att_interleave = p.att_interleave;
            st.plan.att_interleave_every = p.att_interleave_every;
            st.plan.att_rc_pairs = p.att_rc_pairs;
            st.plan.att_rc_scale = p.att_rc_scale;
            st.plan.att_freeze_at = p.att_freeze_at;
            st.plan.att_area_ceiling = p.att_area_ceiling;
        }
        st.command_lines.push(command_line.to_string());
        (st, Some(ck.clone()))
    } else {
        let Some(p) = plan else {
            bail!("no training plan")
        };
        if out.exists() && fs::read_dir(out)?.next().is_some() {
            bail!(
                "{} is not empty (use --resume to continue the run there)",
                out.display()
            );
        }
        (
            TrainerState {
                plan: p,
                att_step: 0,
                step: 0,
                motor_done: false,
                wall_seconds: 0.0,
                command_lines: vec![command_line.to_string()],
            },
            None,
        )
    };
    let plan = state.plan.clone();
    let cfg = plan.model.clone();
    cfg.validate()?;
    // Bad data stops here, before any training.
    let sources = Sources::open(&plan.data)
        .with_context(|| format!("opening the training data {}", plan.data.display()))?;
    if plan.att_rc_pairs && !sources.has_clean_twins() {
        bail!(
            "--att-rc-pairs: {} has no {}/ (record it with `asor sim record --set real-clutter --clean-twins`)",
            plan.data.display(),
            asor_augment::REAL_CLUTTER_CLEAN_DIR
        );
    }
    if sources.image_size() as usize != cfg.size {
        bail!(
            "the data in {} is {}x{} but the {} model takes {}x{}",
            plan.data.display(),
            sources.image_size(),
            sources.image_size(),
            cfg.method,
            cfg.size,
            cfg.size
        );
    }
    let scfg = SamplerConfig {
        size: cfg.size as u32,
        seqs: plan.seqs,
        seq_len: cfg.seq_len,
        step_size: cfg.step_size,
        distractors: (1, 2),
        clutter_eac: (1, 2),
        jitter_px: (cfg.size as i32 * 10) / 224,
    };
    let sampler = Sampler::new(sources, scfg, plan.seed).context("setting up the batch sampler")?;
    fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;

    let (varmap, model) = init_model(&cfg, plan.seed, from.as_deref(), &dev)?;
    let (net_vars, dis_vars) = checkpoint::split_vars(&varmap);
    let mut opt_net = optimizer(
        net_vars.iter().map(|(_, v)| v.clone()).collect(),
        plan.lr,
        plan.weight_decay,
    )?;
    let mut opt_dis = optimizer(dis_vars, plan.dis_lr, plan.weight_decay)?;
    // Attention-only steps first (explicit attention only), with their own
    // optimiser: the joint steps start every network's moments afresh.
    let pretrain = if cfg.method.explicit_attention() {
        plan.att_pretrain
    } else {
        0
    };
    let interleave = if cfg.method.explicit_attention() {
        plan.att_interleave
    } else {
        0
    };
    let mut opt_att = if pretrain > 0 || interleave > 0 {
        let att_vars: Vec<Var> = net_vars
            .iter()
            .filter(|(name, _)| name.starts_with(ATT_PREFIX))
            .map(|(_, v)| v.clone())
            .collect();
        let mut o = optimizer(att_vars, plan.lr, plan.weight_decay)?;
        if let Some(dir) = &from {
            let f = dir.join(OPT_ATT_FILE);
            if f.is_file() {
                o.import_state(read_state(&f)?)?;
            }
        }
        Some(o)
    } else {
        None
    };
    if let Some(dir) = &from {
        opt_net.import_state(read_state(&dir.join(OPT_NET_FILE))?)?;
        opt_dis.import_state(read_state(&dir.join(OPT_DIS_FILE))?)?;
        // More joint steps after a fine-tuning: they continue from the
        // motor network the joint steps left, as an uninterrupted run would.
        let stored = dir.join(MOTOR_JOINT_FILE);
        if state.step < plan.steps && stored.is_file() {
            set_prefix(&varmap, &stored, MOTOR_PREFIX)?;
        }
    }
    let rrd_name = if state.step == 0 {
        "train.rrd".to_string()
    } else {
        format!("train-from-{}.rrd", state.step)
    };
    let rec = rerun::RecordingStreamBuilder::new(APP_ID)
        .recording_id(format!("train-{}-{}", cfg.method, plan.seed))
        .save(out.join(&rrd_name))
        .context("opening the training recording")?;
    let mut metrics = fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(out.join("metrics.csv"))
        .context("opening metrics.csv")?;
    let t0 = Instant::now();
    let wall_before = state.wall_seconds;
    // Joint steps already done when this invocation started with none to do.
    let joint_done_before = from.is_some() && state.step >= plan.steps;
    let save = |state: &TrainerState,
                opt_net: &AdamW,
                opt_dis: &AdamW,
                opt_att: Option<&AdamW>,
                motor_joint: Option<&[u8]>|
     -> Result<()> {
        let json = serde_json::to_vec_pretty(state)?;
        let mut files = vec![
            (TRAINER_FILE, json),
            (OPT_NET_FILE, state_bytes(&opt_net.export_state()?)?),
            (OPT_DIS_FILE, state_bytes(&opt_dis.export_state()?)?),
        ];
        if let Some(o) = opt_att {
            files.push((OPT_ATT_FILE, state_bytes(&o.export_state()?)?));
        }
        if let Some(m) = motor_joint {
            files.push((MOTOR_JOINT_FILE, m.to_vec()));
        }
        checkpoint::save(&ck, &cfg, &varmap, &files)?;
        Ok(())
    };
    let every = plan.att_interleave_every.max(1);
    // Attention steps interleaved up to joint step `j`.
    let interleaved = |j: u64| (j / every) * interleave;
    let total = pretrain + plan.steps + interleaved(plan.steps) + plan.motor_steps;
    let mut att_run = if opt_att.is_some() {
        let att_seqs = if plan.att_seqs == 0 {
            plan.seqs
        } else {
            plan.att_seqs
        };
        let att_seed = plan.seed ^ ATT_SEED;
        let sampler = Sampler::new(
            Sources::open(&plan.data)?,
            SamplerConfig {
                seqs: att_seqs,
                ..scfg
            },
            att_seed,
        )
        .context("setting up the attention batch sampler")?;
        let path = out.join("metrics-att.csv");
        let head = last_header(&path);
        let metrics = fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .context("opening metrics-att.csv")?;
        Some(AttentionRun {
            sampler,
            seqs: att_seqs,
            seed: att_seed,
            metrics,
            head,
        })
    } else {
        None
    };
    let mut attention_step = |state: &mut TrainerState,
                              opt: &mut AdamW,
                              last: bool|
     -> Result<f32> {
        let run = att_run
            .as_mut()
            .expect("an attention sampler with an attention optimiser");
        let k = state.att_step;
        let batch = run
            .sampler
            .batch(k)
            .with_context(|| format!("building attention batch {k}"))?;
        let tb = to_tensors(
            &batch,
            run.sampler.sources(),
            &cfg,
            run.seqs,
            run.seed,
            k,
            &dev,
        )?;
        let losses = model
            .attention_losses(&tb, &plan.loss_options(k))?
            .context("attention steps need explicit attention")?;
        let scalars: Vec<(&str, f32)> = losses
            .terms
            .iter()
            .map(|(n, t)| Ok((*n, t.to_scalar::<f32>()?)))
            .collect::<Result<_>>()?;
        let net = losses.net.to_scalar::<f32>()?;
        if !net.is_finite() {
            bail!("attention step {k}: loss is {net}; stopping (the last checkpoint is intact)");
        }
        opt.step(&losses.net.backward()?)?;
        state.att_step += 1;
        if k.is_multiple_of(plan.log_every) || last {
            rec.set_time_sequence("att_step", k as i64);
            rec.log("att_loss/total", &rerun::Scalars::single(f64::from(net)))?;
            for (name, v) in &scalars {
                rec.log(
                    format!("att_loss/{name}"),
                    &rerun::Scalars::single(f64::from(*v)),
                )?;
            }
            let line: Vec<String> = scalars.iter().map(|(_, v)| format!("{v:.6}")).collect();
            let names: Vec<&str> = scalars.iter().map(|(n, _)| *n).collect();
            let head = format!("att_step,total,{}", names.join(","));
            if run.head.as_deref() != Some(head.as_str()) {
                writeln!(run.metrics, "{head}")?;
                run.head = Some(head);
            }
            writeln!(run.metrics, "{k},{net:.6},{}", line.join(","))?;
        }
        if k.is_multiple_of(plan.image_every) {
            log_pictures(&rec, &model, &tb, "att_step", k)?;
        }
        Ok(net)
    };
    while state.att_step < pretrain {
        let opt = opt_att
            .as_mut()
            .expect("an attention optimiser when pretraining");
        let last = state.att_step + 1 == pretrain;
        let net = attention_step(&mut state, opt, last)?;
        state.wall_seconds = wall_before + t0.elapsed().as_secs_f64();
        if state.att_step % plan.checkpoint_every == 0 || state.att_step == pretrain {
            save(&state, &opt_net, &opt_dis, Some(&*opt), None)?;
        }
        progress(state.att_step, total, &format!("attention loss {net:.3}"));
    }
    // Batch k + 1 is sampled (and made tensors) on another thread while
    // step k runs; it is the same batch either way (a pure function of the
    // data, the plan and k).
    let joint_batch = |k: u64| -> Result<TrainBatch> {
        let batch = sampler
            .batch(k)
            .with_context(|| format!("building batch {k}"))?;
        to_tensors(
            &batch,
            sampler.sources(),
            &cfg,
            plan.seqs,
            plan.seed,
            k,
            &dev,
        )
    };
    let mut split = StepSplit::default();
    let first_step = state.step;
    let joint_t0 = Instant::now();
    std::thread::scope(|scope| -> Result<()> {
        let mut pending: Option<std::thread::ScopedJoinHandle<'_, Result<TrainBatch>>> = None;
        while state.step < plan.steps {
            let k = state.step;
            let t = Instant::now();
            let tb = match pending.take() {
                Some(h) => h
                    .join()
                    .map_err(|_| anyhow::anyhow!("the batch sampling thread panicked"))??,
                None => joint_batch(k)?,
            };
            split.sampling += t.elapsed().as_secs_f64();
            if prefetch && k + 1 < plan.steps {
                let joint_batch = &joint_batch;
                pending = Some(scope.spawn(move || joint_batch(k + 1)));
            }
            let frozen = plan.att_frozen_at(k);
            let mut opts = plan.loss_options(pretrain + k);
            opts.att_frozen = frozen;
            let t = Instant::now();
            let losses = model.losses(&tb, &opts)?;
            let scalars = losses.scalars()?;
            split.forward += t.elapsed().as_secs_f64();
            if let Some((name, v)) = scalars.iter().find(|(_, v)| !v.is_finite()) {
                bail!("step {k}: loss {name} is {v}; stopping (the last checkpoint is intact)");
            }
            let t = Instant::now();
            let g_net = losses.net_grads(&net_vars)?;
            let g_dis = losses.dis.backward()?;
            split.backward += t.elapsed().as_secs_f64();
            let t = Instant::now();
            opt_net.step(&g_net)?;
            opt_dis.step(&g_dis)?;
            split.optimiser += t.elapsed().as_secs_f64();
            split.steps += 1;
            split.images += tb
                .images
                .iter()
                .map(|(_, t)| t.dims()[0] as u64)
                .sum::<u64>();
            // The attention steps that follow joint step k; a checkpoint is
            // only written after them, so a resume never starts inside them.
            let due = if (k + 1).is_multiple_of(every) && !frozen {
                interleave
            } else {
                0
            };
            for _ in 0..due {
                let opt = opt_att
                    .as_mut()
                    .expect("an attention optimiser when interleaving");
                attention_step(&mut state, opt, false)?;
            }
            state.step += 1;
            if k % plan.log_every == 0 || state.step == plan.steps {
                rec.set_time_sequence("step", k as i64);
                for (name, v) in &scalars {
                    rec.log(
                        format!("loss/{name}"),
                        &rerun::Scalars::single(f64::from(*v)),
                    )?;
                }
                let line: Vec<String> = scalars.iter().map(|(_, v)| format!("{v:.6}")).collect();
                if k == 0 {
                    let head: Vec<&str> = scalars.iter().map(|(n, _)| *n).collect();
                    writeln!(metrics, "step,{}", head.join(","))?;
                }
                writeln!(metrics, "{k},{}", line.join(","))?;
            }
            if k % plan.image_every == 0 {
                log_pictures(&rec, &model, &tb, "step", k)?;
            }
            state.wall_seconds = wall_before + t0.elapsed().as_secs_f64();
            if state.step % plan.checkpoint_every == 0 || state.step == plan.steps {
                save(&state, &opt_net, &opt_dis, opt_att.as_ref(), None)?;
            }
            let net = scalars[0].1;
            progress(
                pretrain + state.step + interleaved(state.step),
                total,
                &format!("loss {net:.3}"),
            );
        }
        Ok(())
    })?;
    if split.steps > 0 {
        let line = split.line(joint_t0.elapsed().as_secs_f64(), prefetch);
        tracing::info!("joint steps {first_step}..{}: {line}", state.step);
        let path = out.join("timing.json");
        fs::write(
            &path,
            serde_json::to_string_pretty(&split.json(joint_t0.elapsed().as_secs_f64(), prefetch))?
                + "\n",
        )
        .with_context(|| format!("writing {}", path.display()))?;
    }
    if !state.motor_done && plan.motor_steps > 0 {
        // Fine-tune from the motor network the joint steps left: the stored
        // one when no joint step ran now, else the current one.
        let stored = ck.join(MOTOR_JOINT_FILE);
        let motor_joint = if joint_done_before && stored.is_file() {
            let bytes =
                fs::read(&stored).with_context(|| format!("reading {}", stored.display()))?;
            set_prefix(&varmap, &stored, MOTOR_PREFIX)?;
            bytes
        } else {
            prefix_bytes(&varmap, MOTOR_PREFIX)?
        };
        finetune_motor(&model, &varmap, &sampler, &plan, &rec, &mut |d, m| {
            progress(
                pretrain + plan.steps + interleaved(plan.steps) + d,
                total,
                m,
            )
        })?;
        state.motor_done = true;
        state.wall_seconds = wall_before + t0.elapsed().as_secs_f64();
        save(
            &state,
            &opt_net,
            &opt_dis,
            opt_att.as_ref(),
            Some(&motor_joint),
        )?;
    }
    if !ck.join(TRAINER_FILE).is_file() {
        // Nothing to train (`--steps 0`): the checkpoint holds the initial networks.
        save(&state, &opt_net, &opt_dis, opt_att.as_ref(), None)?;
    }
    rec.flush_blocking()
        .context("flushing the training recording")?;
    Ok(ck)
}

/// Logs the first sequence's inputs, reconstructions and attention.
fn log_pictures(
    rec: &rerun::RecordingStream,
    model: &AsorModel,
    tb: &TrainBatch,
    timeline: &'static str,
    step: u64,
) -> Result<()> {
    rec.set_time_sequence(timeline, step as i64);
    let cfg = model.config();
    let s = cfg.size;
    let zeros = Tensor::zeros((1, cfg.dz), DType::F32, model.device())?;
    for (st, imgs) in &tb.images {
        let x = imgs.narrow(0, 0, 1)?;
        let v = model.vision(&x, &tb.task13.narrow(0, 0, 1)?, &zeros, Mode::Eval)?;
        let name = format!("{st:?}").to_lowercase();
        rec.log(format!("train/{name}/input"), &to_image(&x, s)?)?;
        rec.log(
            format!("train/{name}/reconstruction"),
            &to_image(&v.generated.narrow(1, 0, 3)?, s)?,
        )?;
        if let (Some(a), Some(m)) = (&v.attention, &v.masked) {
            rec.log(format!("train/{name}/masked"), &to_image(m, s)?)?;
            let side = cfg.att_side();
            let mask: Vec<f32> = a.mask.flatten_all()?.to_vec1()?;
            let bytes: Vec<u8> = mask
                .iter()
                .map(|v| (v.clamp(0.0, 1.0) * 255.0) as u8)
                .collect();
            rec.log(
                format!("train/{name}/attention"),
                &rerun::Image::from_l8(bytes, [side as u32, side as u32]),
            )?;
        }
    }
    Ok(())
}

/// A `[1, 3, s, s]` tensor in [-1, 1] as a Rerun RGB image.
fn to_image(x: &Tensor, s: usize) -> Result<rerun::Image> {
    let v: Vec<f32> = x.flatten_all()?.to_vec1()?;
    Ok(rerun::Image::from_rgb24(
        chw_to_rgb(&v, s),
        [s as u32, s as u32],
    ))
}

pub use asor_augment::chw_to_rgb;

/// One demonstration as motor training data: latents every row, targets every row.
struct MotorSeq {
    task: asor_proto::TaskSpec,
    z: Vec<Vec<f32>>,
    joints: Vec<[f32; 7]>,
}

/// Where the joint steps' time goes (wall seconds, summed over the steps):
/// waiting for the batch (all of its sampling without prefetch; only what
/// the step before did not hide with it), the losses, the backward passes,
/// the optimisers' updates.
#[derive(Debug, Default)]
struct StepSplit {
    steps: u64,
    images: u64,
    sampling: f64,
    forward: f64,
    backward: f64,
    optimiser: f64,
}

impl StepSplit {
    fn line(&self, wall: f64, prefetch: bool) -> String {
        let n = self.steps.max(1) as f64;
        format!(
            "{:.1} images/s ({} steps, {:.3} s a step; per step: sampling{} {:.3} s, forward {:.3} s, backward {:.3} s, optimiser {:.3} s)",
            self.images as f64 / wall.max(1e-9),
            self.steps,
            wall / n,
            if prefetch { " wait" } else { "" },
            self.sampling / n,
            self.forward / n,
            self.backward / n,
            self.optimiser / n
        )
    }

    fn json(&self, wall: f64, prefetch: bool) -> serde_json::Value {
        let n = self.steps.max(1) as f64;
        serde_json::json!({
            "prefetch": prefetch,
            "steps": self.steps,
            "images": self.images,
            "wall_s": wall,
            "images_per_s": self.images as f64 / wall.max(1e-9),
            "per_step_s": {
                "total": wall / n,
                "sampling_wait": self.sampling / n,
                "forward": self.forward / n,
                "backward": self.backward / n,
                "optimiser": self.optimiser / n,
            },
        })
    }
}

/// The authors' offline motor training (`train_lstm_reduction.py`): the
/// vision networks are frozen, every demonstration frame (and, for the
/// ASOR methods, augmented copies with synthetic distractors) is encoded
/// once, and the motor network trains on whole episodes from their start,
/// at every phase offset of `step_size`, so that at run time it can run a
/// whole episode from a reset state.
fn finetune_motor(
    model: &AsorModel,
    varmap: &VarMap,
    sampler: &Sampler,
    plan: &TrainPlan,
    rec: &rerun::RecordingStream,
    progress: &mut dyn FnMut(u64, &str),
) -> Result<()> {
    let cfg = model.config();
    let dev = model.device().clone();
    let pre = Preprocess {
        size: cfg.size as u32,
    };
    let copies = if cfg.method.asor_streams() {
        plan.motor_copies
    } else {
        0
    };
    let mut seqs: Vec<MotorSeq> = Vec::new();
    let sources = sampler.sources();
    let mut clutter = LiveClutter::new(sources.cutouts().clone(), (1, 2), plan.seed ^ 0x6d6f_746f);
    let episodes = sources.episode_count();
    for ei in 0..episodes {
        let ep = sources.episode(ei).context("episode index")?;
        let task = ep.meta().task;
        let steps = ep.steps();
        let mut frames = Vec::with_capacity(steps.len());
        for i in 0..steps.len() {
            frames.push(
                ep.frame(i)
                    .with_context(|| format!("episode {ei} frame {i}"))?,
            );
        }
        for copy in 0..=copies {
            if copy > 0 {
                clutter.new_layout(Some(task));
            }
            let mut z = Vec::with_capacity(frames.len());
            for chunk in frames.chunks(64) {
                let mut x = Vec::with_capacity(chunk.len() * 3 * cfg.size * cfg.size);
                for f in chunk {
                    let mut f = f.clone();
                    if copy > 0 {
                        clutter.apply(&mut f);
                    }
                    x.extend(pre.chw(&f, (0, 0)));
                }
                let n = chunk.len();
                let xt = Tensor::from_vec(x, (n, 3, cfg.size, cfg.size), &dev)?;
                let (t13, _) = task_tensors(&vec![task; n], &dev)?;
                let zeros = Tensor::zeros((n, cfg.dz), DType::F32, &dev)?;
                let input = match model.attend(&xt, &t13, Mode::Eval)? {
                    Some((_, masked)) => masked,
                    None => xt,
                };
                let e = model.encode(&input, &t13, &zeros, Mode::Eval)?;
                let m: Vec<Vec<f32>> = e.mean.to_vec2()?;
                z.extend(m);
            }
            seqs.push(MotorSeq {
                task,
                z,
                joints: steps.iter().map(|s| s.targets()).collect(),
            });
        }
        progress(0, &format!("encoding demos {}/{episodes}", ei + 1));
    }
    // Sequences: (demo copy, phase offset) → rows offset, offset+step, …
    let step = cfg.step_size;
    let mut index: Vec<(usize, usize)> = Vec::new();
    for (i, s) in seqs.iter().enumerate() {
        for off in 0..step.min(s.z.len()) {
            if (s.z.len() - off) / step >= 2 {
                index.push((i, off));
            }
        }
    }
    if index.is_empty() {
        bail!("no demonstration is long enough for the motor network");
    }
    let motor_vars: Vec<Var> = {
        let data = varmap.data().lock().expect("varmap lock");
        let mut names: Vec<&String> = data.keys().filter(|k| k.starts_with("mdn.")).collect();
        names.sort();
        names.into_iter().map(|k| data[k].clone()).collect()
    };
    let mut opt = optimizer(motor_vars, plan.motor_lr, plan.weight_decay)?;
    let mut rng = Rng::derive(plan.seed ^ 0x006d_6f74_6f72, 0);
    let spread = joint_spread(&seqs);
    let b = plan.motor_batch.max(1).min(index.len());
    for it in 0..plan.motor_steps {
        let picks: Vec<(usize, usize)> = (0..b).map(|_| index[rng.below(index.len())]).collect();
        let lens: Vec<usize> = picks
            .iter()
            .map(|&(i, off)| (seqs[i].z.len() - off).div_ceil(step))
            .collect();
        let t_max = *lens.iter().max().expect("b > 0");
        let tasks: Vec<asor_proto::TaskSpec> = picks.iter().map(|&(i, _)| seqs[i].task).collect();
        let (_, t17) = task_tensors(&tasks, &dev)?;
        let mut state = model.motor.zero_state(b, &dev)?;
        let mut total = Tensor::zeros((), DType::F32, &dev)?;
        let mut count = 0f64;
        for t in 0..t_max - 1 {
            let mut z: Vec<f32> = Vec::with_capacity(b * cfg.dz);
            let mut y = Vec::with_capacity(b * 7);
            let mut mask = Vec::with_capacity(b);
            for (j, &(i, off)) in picks.iter().enumerate() {
                let s = &seqs[i];
                let live = t + 1 < lens[j];
                let r = off + t * step;
                let rn = if live { r + step } else { r };
                let r = r.min(s.z.len() - 1);
                let rn = rn.min(s.z.len() - 1);
                z.extend(&s.z[r]);
                let mut target = s.joints[rn];
                if plan.motor_target_noise > 0.0 {
                    let sd = &spread[&task_key(s.task)];
                    for (t, sd) in target.iter_mut().zip(sd) {
                        let eps = (rng.normal() * plan.motor_target_noise as f32).abs();
                        *t += rng.normal() * sd * eps;
                    }
                }
                y.extend(target);
                mask.push(if live { 1f32 } else { 0.0 });
            }
            let zt = Tensor::from_vec(z, (b, cfg.dz), &dev)?;
            let yt = Tensor::from_vec(y, (b, 7), &dev)?;
            let mix = model.motor.step(&t17, &zt, &mut state)?;
            let live: f64 = mask.iter().map(|&m| f64::from(m)).sum();
            let mt = Tensor::from_vec(mask, b, &dev)?;
            total = (total + (mix.nll_rows(&yt)? * &mt)?.sum_all()?)?;
            count += live;
        }
        let loss = (total / count.max(1.0))?;
        let v = loss.to_scalar::<f32>()?;
        if !v.is_finite() {
            bail!("motor fine-tuning step {it}: loss is {v}");
        }
        opt.step(&loss.backward()?)?;
        if it % plan.log_every == 0 {
            rec.set_time_sequence("motor_step", it as i64);
            rec.log("loss/motor_finetune", &rerun::Scalars::single(f64::from(v)))?;
        }
        progress(it + 1, &format!("motor nll {v:.3}"));
    }
    Ok(())
}

fn task_key(t: asor_proto::TaskSpec) -> [usize; 3] {
    [t.action as usize, t.shape.index(), t.colour.index()]
}

/// Each task's per-joint standard deviation over its demonstrations' rows
/// (the authors' `joints_std`, the scale of their target noise).
fn joint_spread(seqs: &[MotorSeq]) -> HashMap<[usize; 3], [f32; 7]> {
    let mut acc: HashMap<[usize; 3], (f64, [f64; 7], [f64; 7])> = HashMap::new();
    for s in seqs {
        let e = acc
            .entry(task_key(s.task))
            .or_insert((0.0, [0.0; 7], [0.0; 7]));
        for row in &s.joints {
            e.0 += 1.0;
            for (j, &v) in row.iter().enumerate() {
                e.1[j] += f64::from(v);
                e.2[j] += f64::from(v) * f64::from(v);
            }
        }
    }
    acc.into_iter()
        .map(|(k, (n, sum, sq))| {
            let mut sd = [0f32; 7];
            for j in 0..7 {
                let m = sum[j] / n.max(1.0);
                sd[j] = (sq[j] / n.max(1.0) - m * m).max(0.0).sqrt() as f32;
            }
            (k, sd)
        })
        .collect()
}

/// The default plan for a method and preset.
pub fn default_plan(method: Method, preset: &str, data: &Path) -> Result<TrainPlan> {
    let model = ModelConfig::preset(preset, method)?;
    Ok(TrainPlan {
        model,
        data: data.to_owned(),
        steps: 2000,
        seqs: 2,
        lr: 2e-4,
        dis_lr: 2e-4,
        weight_decay: 1e-5,
        seed: 1,
        checkpoint_every: 250,
        log_every: 10,
        image_every: 100,
        motor_steps: 1500,
        motor_lr: 1e-3,
        motor_copies: 2,
        att_warmup: 0,
        att_ramp: 0,
        mask_grad: MaskGrad::Exact,
        cut_rec_att: false,
        motor_batch: default_motor_batch(),
        motor_target_noise: 0.0,
        att_pretrain: 0,
        att_seqs: 0,
        att_negatives: false,
        att_clutter_negatives: false,
        att_l1_scale: 1.0,
        att_classify_masked: false,
        att_interleave: 0,
        att_interleave_every: 1,
        att_rc_pairs: false,
        att_rc_scale: 1.0,
        att_freeze_at: None,
        att_area_floor: 0.0,
        att_area_ceiling: None,
        cut_split: true,
    })
}
