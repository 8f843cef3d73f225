//! [`AsorModel`]: the networks of one method, their joint training losses
//! (`seed-code.md` §3 weights, the paper's terms), and the vision pass used
//! at run time.

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, IndexOp, Result, Tensor, Var};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::config::ModelConfig;
use crate::layers::{Mode, cross_entropy, mse, resize};
use crate::nets::{
    Attention, AttentionOut, Discriminator, Encoded, Encoder, Generator, MaskGrad, Motor,
    MotorState,
};

/// The five image streams of ASOR (paper §3; `seed-code.md` §4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Stream {
    /// O_D: demonstration frames (uncluttered).
    D,
    /// O_DA: the same frames with synthetic distractors.
    Da,
    /// O_EA: an empty-table image with a synthetic target.
    Ea,
    /// O_EAC: O_EA with synthetic clutter.
    Eac,
    /// O_RC: a real cluttered scene that contains the target.
    Rc,
}

impl Stream {
    /// All five, in the order of a batch.
    pub const ALL: [Stream; 5] = [Stream::D, Stream::Da, Stream::Ea, Stream::Eac, Stream::Rc];

    /// The clean image this stream must reconstruct, if any
    /// (`L_rec`, `L_fea`): O_D for O_D and O_DA, O_EA for O_EA and O_EAC.
    pub fn clean_target(self) -> Option<Stream> {
        match self {
            Stream::D | Stream::Da => Some(Stream::D),
            Stream::Ea | Stream::Eac => Some(Stream::Ea),
            Stream::Rc => None,
        }
    }

    /// Whether the discriminator takes this stream as real (`L_real`:
    /// O_D and O_EA; the synthetic-on-empty image counts as real).
    pub fn is_real_for_d(self) -> bool {
        matches!(self, Stream::D | Stream::Ea)
    }

    /// Whether the motor loss uses this stream (O_D and O_DA: they carry
    /// the demonstrated commands).
    pub fn has_commands(self) -> bool {
        matches!(self, Stream::D | Stream::Da)
    }
}

/// The streams a method trains on.
pub fn streams_for(cfg: &ModelConfig) -> Vec<Stream> {
    if cfg.method.asor_streams() {
        Stream::ALL.to_vec()
    } else {
        vec![Stream::D]
    }
}

/// One training batch as tensors. Every stream holds `n = seqs · seq_len`
/// images (element i is frame `i % seq_len` of sequence `i / seq_len`) and
/// shares the per-element labels.
pub struct TrainBatch {
    /// `(stream, [n, 3, s, s])` in [`Stream::ALL`] order, the method's streams only.
    pub images: Vec<(Stream, Tensor)>,
    /// Shape + colour one-hot `[n, 13]`.
    pub task13: Tensor,
    /// Shape + colour one-hot `[n, 13]` of an object absent from the clean
    /// frames (O_D, O_EA) of each element ([`crate::negative_tasks`]).
    pub negative13: Tensor,
    /// Per cluttered stream (O_EAC, O_RC): the elements whose frame lacks
    /// some paper object, and that object's code
    /// ([`LossOptions::att_clutter_negatives`]); empty when not drawn.
    pub clutter_negatives: Vec<StreamNegatives>,
    /// Action + shape + colour one-hot `[n, 17]`.
    pub task17: Tensor,
    /// Target shape class `[n]` u32, 1..=8 (0 is "fake").
    pub shape: Tensor,
    /// Target colour class `[n]` u32, 1..=5.
    pub colour: Tensor,
    /// Demonstrated commands `[seqs, seq_len, 7]`.
    pub joints: Tensor,
    /// Reparameterisation noise `[streams · n, dz]`.
    pub noise: Tensor,
    /// Latents drawn from the prior for `L_noise` `[n, dz]`.
    pub prior_z: Tensor,
    /// The O_RC frames' clean twins, where the data has them
    /// ([`LossOptions::att_rc_pairs`]).
    pub rc_twins: Option<RcTwins>,
}

/// Clean twins of some O_RC frames: the same rendered scene with the
/// target alone, for a similarity term on rendered (not pasted) clutter.
pub struct RcTwins {
    /// The elements whose O_RC frame has a twin, `[m]` u32.
    pub rows: Tensor,
    /// Their twins `[m, 3, s, s]`, under the O_RC frame's shift.
    pub images: Tensor,
}

/// Negatives in one cluttered stream: under the code of an object that is
/// not in the frame, the classifier must answer class 0 — so a mask placed
/// by the code alone, over whatever object happens to lie there, is wrong.
pub struct StreamNegatives {
    /// The stream.
    pub stream: Stream,
    /// The elements that have an absent paper object, `[m]` u32.
    pub rows: Tensor,
    /// Shape + colour one-hot `[m, 13]` of that object.
    pub code13: Tensor,
}

/// The scalar losses of one step (detached values for logging are read
/// with [`Losses::scalars`]).
pub struct Losses {
    /// Everything the attention, encoder, generator and motor networks minimise
    /// (but `rec_att_cut`, when the options cut it).
    pub net: Tensor,
    /// The weighted masked-frame reconstruction term when
    /// [`LossOptions::cut_rec_att`] holds: it trains the encoder and the
    /// generator but not the attention network (the authors'
    /// `unchain_backward`); [`Losses::net_grads`] backpropagates it apart.
    pub rec_att_cut: Option<Tensor>,
    /// How [`Losses::net_grads`] splits the backward pass when the cut
    /// holds: `net`'s value is the same, but its graph reaches the
    /// attention network only through the split's own terms.
    split: Option<CutSplit>,
    /// The discriminator's loss `L_D`.
    pub dis: Tensor,
    /// Named terms (unweighted), for logging.
    pub terms: Vec<(&'static str, Tensor)>,
}

/// The cut's backward in three passes, so that no pass walks the attention
/// network for a gradient it then drops: the encoder reads `leaf`, a copy
/// of the masked frames with no graph behind it.
struct CutSplit {
    /// Every term of `net` the encoder's input reaches (all but the
    /// attention's own): its backward stops at `leaf`.
    through: Tensor,
    /// The attention's own terms (classification, L1, floor, similarity).
    att_own: Tensor,
    /// The encoder's input.
    leaf: Var,
    /// The masked frames, with the attention's graph behind them.
    masked: Tensor,
}

impl Losses {
    /// The gradients of everything the networks but D minimise, for
    /// `vars` (name, variable): `net`, plus `rec_att_cut` for every variable
    /// outside the attention network (names under `att.`).
    ///
    /// With the split (the cut in [`AsorModel::losses`]) that is three
    /// passes: the terms behind the encoder, down to its input; the cut
    /// term, down to the same input (the generator and the encoder only);
    /// and the attention network once, from its own terms and the first
    /// pass's gradient at the encoder's input. The gradients are those of
    /// one pass over `net` and one over the cut term without the attention.
    pub fn net_grads(&self, vars: &[(String, Var)]) -> Result<GradStore> {
        let first = self.split.as_ref().map_or(&self.net, |s| &s.through);
        let mut grads = first.backward()?;
        let Some(cut) = &self.rec_att_cut else {
            return Ok(grads);
        };
        if let Some(split) = &self.split {
            let att_loss = match grads.remove(split.leaf.as_tensor()) {
                Some(g) => (&split.att_own + (&split.masked * g.detach())?.sum_all()?)?,
                None => split.att_own.clone(),
            };
            let att = att_loss.backward()?;
            for (name, var) in vars {
                if let (true, Some(g)) = (name.starts_with(ATT_PREFIX), att.get(var.as_tensor())) {
                    grads.insert(var.as_tensor(), g.clone());
                }
            }
        }
        let extra = cut.backward()?;
        for (name, var) in vars {
            if name.starts_with(ATT_PREFIX) {
                continue;
            }
            let Some(g2) = extra.get(var.as_tensor()) else {
                continue;
            };
            let sum = match grads.get(var.as_tensor()) {
                Some(g) => (g + g2)?,
                None => g2.clone(),
            };
            grads.insert(var.as_tensor(), sum);
        }
        Ok(grads)
    }

    /// `(name, value)` of the totals and every term.
    pub fn scalars(&self) -> Result<Vec<(&'static str, f32)>> {
        let mut v = vec![
            (
                "total/net",
                self.net.to_scalar::<f32>()?
                    + match &self.rec_att_cut {
                        Some(t) => t.to_scalar::<f32>()?,
                        None => 0.0,
                    },
            ),
            ("total/dis", self.dis.to_scalar::<f32>()?),
        ];
        for (k, t) in &self.terms {
            v.push((k, t.to_scalar::<f32>()?));
        }
        Ok(v)
    }
}

/// Weights of the loss terms (`seed-code.md` §3: `loss_enc`, `loss_gen`,
/// `loss_classifier`, `robot_loss / 5`; feature matching appears in both
/// `loss_enc` (×10) and `loss_gen` (×2) over 8 terms for 4 pairs, so 6 × the
/// mean over pairs).
pub mod weights {
    /// `L_prior` (KL), ×10.
    pub const PRIOR: f64 = 10.0;
    /// `L_fea`, 0.5 · (10 + 2).
    pub const FEATURE: f64 = 6.0;
    /// Attention similarity between clean and cluttered masked frames, ×10.
    pub const ATT_SIMILARITY: f64 = 10.0;
    /// L1 norm of the attention maps, ×2.
    pub const ATT_L1: f64 = 2.0;
    /// The open-area floor ([`super::LossOptions::att_area_floor`]): each
    /// frame's shortfall below the floor, ×20 (ten times the L1's slope, so
    /// a frame below the floor is pushed open, one above it shut). The
    /// ceiling ([`super::LossOptions::att_area_ceiling`]) costs each
    /// frame's excess above it the same.
    pub const ATT_FLOOR: f64 = 20.0;
    /// Attention shape/colour classification, ×1.
    pub const ATT_CLASS: f64 = 1.0;
    /// `L_rec`, ×200.
    pub const REC: f64 = 200.0;
    /// Masked-frame reconstruction, ×100.
    pub const REC_ATT: f64 = 100.0;
    /// `L_real` inside `L_D`, ×10.
    pub const REAL: f64 = 10.0;
    /// `L_motor`, ×1/5.
    pub const MOTOR: f64 = 0.2;
}

/// Training-time choices of the losses (not part of the network: a
/// checkpoint runs the same whatever trained it).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LossOptions {
    /// Factor on the attention L1 and similarity terms, in [0, 1]: the
    /// trainer's warm-up ramps it from 0 (classification and reconstruction
    /// only) to 1.
    pub mask_terms: f64,
    /// Factor on the attention L1 term on top of the authors' weight (1).
    #[serde(default = "one")]
    pub att_l1_scale: f64,
    /// The gradient through the attention mask.
    pub mask_grad: MaskGrad,
    /// Keep the masked-frame reconstruction term out of the attention
    /// network's gradient, as the authors' `unchain_backward` does.
    pub cut_rec_att: bool,
    /// With the cut: split the backward so that no pass walks the
    /// attention network for the cut term's gradient only to drop it
    /// ([`Losses::net_grads`]; the same gradients up to rounding). Off, the
    /// cut term is backpropagated through every network and its attention
    /// share dropped, as before 2026-12-22: a run keeps the backward it
    /// started with, so that it resumes bit for bit.
    #[serde(default)]
    pub cut_split: bool,
    /// Also classify the clean frames (O_D, O_EA) under a task that names an
    /// absent object, as class 0 ("not here"): without it, a fixed
    /// background lets the attention network open a cell chosen by the task
    /// code alone and the classifier read the task back from where it is.
    #[serde(default)]
    pub att_negatives: bool,
    /// Also classify the cluttered frames (O_EAC, O_RC) under the code of
    /// a paper object absent from them as class 0 ([`TrainBatch::clutter_negatives`]):
    /// clean negatives alone leave "whatever object the code's cell shows"
    /// right on cluttered frames.
    #[serde(default)]
    pub att_clutter_negatives: bool,
    /// Classify the masked frame (a second pass of the attention trunk)
    /// instead of the full frame's features under the mask.
    #[serde(default)]
    pub att_classify_masked: bool,
    /// The authors' similarity term also on rendered pairs: an O_RC frame
    /// masked must equal its clean twin masked ([`TrainBatch::rc_twins`]),
    /// at the similarity weight. Pasted pairs (O_D / O_DA, O_EA / O_EAC)
    /// hold the mask still only where distractors are pasted cut-outs;
    /// rendered objects (shadows, occlusion, lighting) otherwise move it.
    #[serde(default)]
    pub att_rc_pairs: bool,
    /// Factor on the rendered-pair term (1: the similarity weight, 10).
    #[serde(default = "one")]
    pub att_rc_scale: f64,
    /// The attention network is frozen: it runs as at run time (running
    /// statistics), its outputs carry no gradient, and its terms are left
    /// out; the encoder, generator and motor network train on its masks.
    #[serde(default)]
    pub att_frozen: bool,
    /// A floor under each frame's open share of the mask (0: none): the
    /// shortfall `max(0, floor − mean(mask))` of every frame costs
    /// [`weights::ATT_FLOOR`] on top of the L1, so the mask cannot shut on
    /// a frame (the L1 and similarity terms are both least at a shut mask).
    #[serde(default)]
    pub att_area_floor: f64,
    /// A ceiling over each frame's open share of the mask (`None`: none):
    /// the excess `max(0, mean(mask) − ceiling)` of every frame costs
    /// [`weights::ATT_FLOOR`] on top of the L1, so the mask cannot open on
    /// most of a frame (the classification term alone would open it as
    /// wide as helps it).
    #[serde(default)]
    pub att_area_ceiling: Option<f64>,
}

impl Default for LossOptions {
    /// The losses as first implemented: every term at full weight, the exact
    /// mask gradient, the masked-frame term training every network.
    fn default() -> LossOptions {
        LossOptions {
            mask_terms: 1.0,
            att_l1_scale: 1.0,
            mask_grad: MaskGrad::Exact,
            cut_rec_att: false,
            cut_split: true,
            att_negatives: false,
            att_clutter_negatives: false,
            att_classify_masked: false,
            att_rc_pairs: false,
            att_rc_scale: 1.0,
            att_frozen: false,
            att_area_floor: 0.0,
            att_area_ceiling: None,
        }
    }
}

fn one() -> f64 {
    1.0
}

/// The networks of one method.
pub struct AsorModel {
    cfg: ModelConfig,
    /// The attention network (TFA, ASOR-EA).
    pub attention: Option<Attention>,
    /// The VAE encoder.
    pub encoder: Encoder,
    /// The generator.
    pub generator: Generator,
    /// The discriminator (absent in an inference-only model).
    pub discriminator: Option<Discriminator>,
    /// The motor network.
    pub motor: Motor,
    device: Device,
}

/// The vision pass over a batch of images.
pub struct Vision {
    /// The attention output, with explicit attention.
    pub attention: Option<AttentionOut>,
    /// The masked frames `x ⊙ resize(mask)` `[n, 3, s, s]`, with explicit attention.
    pub masked: Option<Tensor>,
    /// The encoder's output.
    pub encoded: Encoded,
    /// The generator's output `[n, 3 or 6, s, s]`.
    pub generated: Tensor,
}

/// Prefix of the discriminator's variables (its own optimiser).
pub const DIS_PREFIX: &str = "dis.";
/// Prefix of the attention network's variables.
pub const ATT_PREFIX: &str = "att.";

impl AsorModel {
    /// Builds the networks for `cfg` from `vb`: a `VarMap` for training, a
    /// checkpoint's tensors for a service. `with_discriminator` is false
    /// for inference.
    pub fn new(cfg: &ModelConfig, vb: VarBuilder, with_discriminator: bool) -> Result<AsorModel> {
        cfg.validate()
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let attention = if cfg.method.explicit_attention() {
            Some(Attention::new(vb.pp("att"), cfg)?)
        } else {
            None
        };
        let discriminator = if with_discriminator {
            Some(Discriminator::new(vb.pp("dis"), cfg)?)
        } else {
            None
        };
        Ok(AsorModel {
            cfg: cfg.clone(),
            attention,
            encoder: Encoder::new(vb.pp("enc"), cfg)?,
            generator: Generator::new(vb.pp("gen"), cfg)?,
            discriminator,
            motor: Motor::new(vb.pp("mdn"), cfg)?,
            device: vb.device().clone(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// The device the weights live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Attention map and masked frames for `[n, 3, s, s]` images (explicit
    /// attention only; `None` otherwise).
    pub fn attend(
        &self,
        x: &Tensor,
        task13: &Tensor,
        mode: Mode,
    ) -> Result<Option<(AttentionOut, Tensor)>> {
        self.attend_with(x, task13, mode, MaskGrad::Exact)
    }

    fn attend_with(
        &self,
        x: &Tensor,
        task13: &Tensor,
        mode: Mode,
        grad: MaskGrad,
    ) -> Result<Option<(AttentionOut, Tensor)>> {
        let Some(att) = &self.attention else {
            return Ok(None);
        };
        let out = att.fwd_with(x, task13, mode, grad)?;
        let (n, _, s, _) = x.dims4()?;
        let a = self.cfg.att_side();
        let up = resize(&out.mask.reshape((n, a, a))?, s, s)?.unsqueeze(1)?;
        let masked = x.broadcast_mul(&up)?;
        Ok(Some((out, masked)))
    }

    /// Encoder input → latent (`encoder_input` is the masked frame with
    /// explicit attention, else the frame).
    pub fn encode(
        &self,
        encoder_input: &Tensor,
        task13: &Tensor,
        noise: &Tensor,
        mode: Mode,
    ) -> Result<Encoded> {
        let t = self.cfg.method.task_in_encoder().then_some(task13);
        self.encoder.fwd(encoder_input, t, noise, mode)
    }

    /// The whole vision pass.
    pub fn vision(
        &self,
        x: &Tensor,
        task13: &Tensor,
        noise: &Tensor,
        mode: Mode,
    ) -> Result<Vision> {
        Ok(self
            .vision_parts(x, task13, noise, mode, MaskGrad::Exact, false, false)?
            .0)
    }

    /// `frozen`: the attention runs as at run time (running statistics)
    /// and its masked frames are detached, behind a frozen network. With
    /// `leaf` (and explicit attention, not frozen) the encoder reads a copy
    /// of the masked frames with no graph behind it, returned beside the
    /// vision ([`CutSplit::leaf`]).
    #[allow(clippy::too_many_arguments)]
    fn vision_parts(
        &self,
        x: &Tensor,
        task13: &Tensor,
        noise: &Tensor,
        mode: Mode,
        grad: MaskGrad,
        frozen: bool,
        leaf: bool,
    ) -> Result<(Vision, Option<Var>)> {
        let att_mode = if frozen { Mode::Eval } else { mode };
        let (attention, masked) = match self.attend_with(x, task13, att_mode, grad)? {
            Some((a, m)) if frozen => (Some(a), Some(m.detach())),
            Some((a, m)) => (Some(a), Some(m)),
            None => (None, None),
        };
        let leaf = match &masked {
            Some(m) if leaf && !frozen => Some(Var::from_tensor(&m.detach())?),
            _ => None,
        };
        let input = leaf
            .as_ref()
            .map(Var::as_tensor)
            .or(masked.as_ref())
            .unwrap_or(x);
        let encoded = self.encode(input, task13, noise, mode)?;
        let generated = self.generator.fwd(&encoded.z, mode)?;
        Ok((
            Vision {
                attention,
                masked,
                encoded,
                generated,
            },
            leaf,
        ))
    }

    /// The motor loss over sequences: `z` `[seqs · T, dz]` (element order as
    /// [`TrainBatch`]), z(t) with the task predicts the command at t+1.
    /// The state starts from zero for every call (the authors carried it
    /// from the clean into the augmented stream, `seed-code.md` §7.4; fixed).
    pub fn motor_loss(&self, z: &Tensor, task17: &Tensor, joints: &Tensor) -> Result<Tensor> {
        let (seqs, t, _) = joints.dims3()?;
        let dz = self.cfg.dz;
        let z = z.reshape((seqs, t, dz))?;
        let task = task17.reshape((seqs, t, task17.dim(1)?))?;
        let mut state = self.motor.zero_state(seqs, &self.device)?;
        let mut total = Tensor::zeros((), DType::F32, &self.device)?;
        for step in 0..t - 1 {
            let mix = self.motor.step(
                &task.i((.., step))?.contiguous()?,
                &z.i((.., step))?.contiguous()?,
                &mut state,
            )?;
            total = (total + mix.nll(&joints.i((.., step + 1))?.contiguous()?)?)?;
        }
        total / (t - 1) as f64
    }

    /// The losses of one training step. The discriminator's loss uses
    /// detached fakes, so `net.backward()` and `dis.backward()` train
    /// disjoint parameter sets when each optimiser holds its own.
    pub fn losses(&self, b: &TrainBatch, opts: &LossOptions) -> Result<Losses> {
        let Some(dis) = &self.discriminator else {
            candle_core::bail!("training needs the discriminator");
        };
        let cfg = &self.cfg;
        let kinds: Vec<Stream> = b.images.iter().map(|(k, _)| *k).collect();
        let ns = kinds.len();
        let n = b.images[0].1.dim(0)?;
        let s = cfg.size;
        let idx = |k: Stream| kinds.iter().position(|&q| q == k);
        let x_all = Tensor::cat(&b.images.iter().map(|(_, t)| t).collect::<Vec<_>>(), 0)?;
        let rep = |t: &Tensor| Tensor::cat(&vec![t; ns], 0);
        let task13 = rep(&b.task13)?;
        let (v, leaf) = self.vision_parts(
            &x_all,
            &task13,
            &b.noise,
            Mode::Train,
            opts.mask_grad,
            opts.att_frozen,
            opts.cut_rec_att && opts.cut_split,
        )?;
        let part = |t: &Tensor, i: usize| t.narrow(0, i * n, n);
        let rec = v.generated.narrow(1, 0, 3)?;
        let mut terms: Vec<(&'static str, Tensor)> = Vec::new();

        // L_prior: KL(N(mean, std²) ‖ N(0, 1)) summed, per stream, scaled as the code.
        let normer = (s * s * 3 * 60) as f64;
        let e = &v.encoded;
        let kl = ((e.mean.sqr()? + (&e.log_std * 2.0)?.exp()?)? - (&e.log_std * 2.0)?)?;
        let kl = ((kl - 1.0)? * 0.5)?.sum_all()?;
        let prior = (kl / (ns as f64 * 5.0 * normer))?;

        // L_rec and L_fea over (input, clean target) pairs.
        let pairs: Vec<(usize, usize)> = kinds
            .iter()
            .enumerate()
            .filter_map(|(i, k)| k.clean_target().and_then(idx).map(|j| (i, j)))
            .collect();
        let real_idx: Vec<usize> = kinds
            .iter()
            .enumerate()
            .filter(|(_, k)| k.is_real_for_d())
            .map(|(i, _)| i)
            .collect();
        let mut rec_terms = Vec::new();
        for &(i, j) in &pairs {
            rec_terms.push(mse(&part(&rec, i)?, &part(&x_all, j)?)?);
        }
        let rec_loss = mean_of(&rec_terms)?;

        // The discriminator on fakes of every stream and the real streams.
        let reals: Vec<Tensor> = real_idx
            .iter()
            .map(|&i| part(&x_all, i))
            .collect::<Result<_>>()?;
        let mut d_in = vec![rec.clone()];
        d_in.extend(reals.iter().cloned());
        let judged = dis.fwd(&Tensor::cat(&d_in, 0)?, Mode::Train)?;
        let real_feat = |stream_i: usize| -> Result<Tensor> {
            let r = real_idx
                .iter()
                .position(|&q| q == stream_i)
                .expect("clean targets are real streams");
            judged.features.narrow(0, (ns + r) * n, n)
        };
        let mut fea_terms = Vec::new();
        for &(i, j) in &pairs {
            fea_terms.push(mse(&judged.features.narrow(0, i * n, n)?, &real_feat(j)?)?);
        }
        let feature = mean_of(&fea_terms)?;

        // L_GD (the paper's): fakes should be classified as the target.
        let fake_shape = judged.shape_logits.narrow(0, 0, ns * n)?;
        let fake_colour = judged.colour_logits.narrow(0, 0, ns * n)?;
        let shape_all = rep(&b.shape)?;
        let colour_all = rep(&b.colour)?;
        let gd = ((cross_entropy(&fake_shape, &shape_all)?
            + cross_entropy(&fake_colour, &colour_all)?)?
            / 2.0)?;

        // The motor loss on the streams with commands.
        let mut motor_terms = Vec::new();
        for (i, k) in kinds.iter().enumerate() {
            if k.has_commands() {
                motor_terms.push(self.motor_loss(&part(&e.z, i)?, &b.task17, &b.joints)?);
            }
        }
        let motor = mean_of(&motor_terms)?;

        let mut net = ((((prior.clone() * weights::PRIOR)? + (&feature * weights::FEATURE)?)?
            + (&rec_loss * weights::REC)?)?
            + (&gd / n as f64)?)?;
        net = (net + (&motor * weights::MOTOR)?)?;
        terms.push(("prior", prior));
        terms.push(("rec", rec_loss));
        terms.push(("feature", feature));
        terms.push(("gd", gd));
        terms.push(("motor", motor));

        let mut rec_att_cut = None;
        let mut split = None;
        if let (true, Some(masked)) = (opts.att_frozen, &v.masked) {
            // Frozen attention: only the masked-frame reconstruction, which
            // trains the encoder and the generator.
            let rec_att_full = v.generated.narrow(1, 3, 3)?;
            let mut ra = Vec::new();
            for &(i, _) in &pairs {
                ra.push(mse(&part(&rec_att_full, i)?, &part(masked, i)?)?);
            }
            let rec_att = mean_of(&ra)?;
            net = (net + (&rec_att * weights::REC_ATT)?)?;
            terms.push(("rec_att", rec_att));
        } else if let (Some(att), Some(masked)) = (&v.attention, &v.masked) {
            let att = &self.classified(att, &x_all, masked, opts, Mode::Train)?;
            let mut at = attention_terms(
                cfg,
                att,
                masked,
                &kinds,
                n,
                (&shape_all, &colour_all),
                (opts.att_area_floor, opts.att_area_ceiling),
            )?;
            if opts.att_negatives || opts.att_clutter_negatives {
                at.add_negatives(self.negatives(b, &x_all, &kinds, n, opts)?)?;
            }
            at.rc_pairs = self.rc_pair_term(b, &kinds, n, opts)?;
            let rec_att_full = v.generated.narrow(1, 3, 3)?;
            let mut ra = Vec::new();
            for &(i, _) in &pairs {
                ra.push(mse(&part(&rec_att_full, i)?, &part(masked, i)?.detach())?);
            }
            let rec_att = mean_of(&ra)?;
            let weighted = (&rec_att * weights::REC_ATT)?;
            let att_own = at.weighted(opts)?;
            let through = net;
            net = (&through + &att_own)?;
            if opts.cut_rec_att {
                rec_att_cut = Some(weighted);
                split = leaf.map(|leaf| CutSplit {
                    through,
                    att_own,
                    leaf,
                    masked: masked.clone(),
                });
            } else {
                net = (net + weighted)?;
            }
            at.push_terms(&mut terms);
            terms.push(("rec_att", rec_att));
        }

        // L_D = L_fake + L_noise + 10·L_real, over n as the code scales it,
        // on detached fakes (a second discriminator pass).
        let noise_img = self
            .generator
            .fwd(&b.prior_z, Mode::Train)?
            .narrow(1, 0, 3)?
            .detach();
        let mut d_in = vec![rec.detach()];
        d_in.extend(reals.iter().cloned());
        d_in.push(noise_img);
        let j2 = dis.fwd(&Tensor::cat(&d_in, 0)?, Mode::Train)?;
        let nr = reals.len();
        let zeros = Tensor::zeros(ns * n, DType::U32, &self.device)?;
        let fake = ((cross_entropy(&j2.shape_logits.narrow(0, 0, ns * n)?, &zeros)?
            + cross_entropy(&j2.colour_logits.narrow(0, 0, ns * n)?, &zeros)?)?
            / 2.0)?;
        let zn = zeros.narrow(0, 0, n)?;
        let off = (ns + nr) * n;
        let noise_l = ((cross_entropy(&j2.shape_logits.narrow(0, off, n)?, &zn)?
            + cross_entropy(&j2.colour_logits.narrow(0, off, n)?, &zn)?)?
            / 2.0)?;
        let real_shape = Tensor::cat(&vec![&b.shape; nr], 0)?;
        let real_colour = Tensor::cat(&vec![&b.colour; nr], 0)?;
        let real = ((cross_entropy(&j2.shape_logits.narrow(0, ns * n, nr * n)?, &real_shape)?
            + cross_entropy(&j2.colour_logits.narrow(0, ns * n, nr * n)?, &real_colour)?)?
            / 2.0)?;
        let dis_loss = (((&fake + &noise_l)? + (&real * weights::REAL)?)? / n as f64)?;
        terms.push(("d_fake", fake));
        terms.push(("d_noise", noise_l));
        terms.push(("d_real", real));
        Ok(Losses {
            net,
            rec_att_cut,
            split,
            dis: dis_loss,
            terms,
        })
    }

    /// The attention network's own objective on a batch, for training it
    /// alone before the joint steps: classification on every stream plus
    /// the L1 and similarity terms (scaled by `opts.mask_terms`), with the
    /// weights of [`AsorModel::losses`]. Only the attention network runs,
    /// so only its variables get a gradient. `None` without explicit
    /// attention.
    pub fn attention_losses(&self, b: &TrainBatch, opts: &LossOptions) -> Result<Option<Losses>> {
        let cfg = &self.cfg;
        let kinds: Vec<Stream> = b.images.iter().map(|(k, _)| *k).collect();
        let ns = kinds.len();
        let n = b.images[0].1.dim(0)?;
        let x_all = Tensor::cat(&b.images.iter().map(|(_, t)| t).collect::<Vec<_>>(), 0)?;
        let rep = |t: &Tensor| Tensor::cat(&vec![t; ns], 0);
        let Some((out, masked)) =
            self.attend_with(&x_all, &rep(&b.task13)?, Mode::Train, opts.mask_grad)?
        else {
            return Ok(None);
        };
        let out = self.classified(&out, &x_all, &masked, opts, Mode::Train)?;
        let at = attention_terms(
            cfg,
            &out,
            &masked,
            &kinds,
            n,
            (&rep(&b.shape)?, &rep(&b.colour)?),
            (opts.att_area_floor, opts.att_area_ceiling),
        )?;
        let mut at = at;
        if opts.att_negatives || opts.att_clutter_negatives {
            at.add_negatives(self.negatives(b, &x_all, &kinds, n, opts)?)?;
        }
        at.rc_pairs = self.rc_pair_term(b, &kinds, n, opts)?;
        let net = at.weighted(opts)?;
        let mut terms = Vec::new();
        at.push_terms(&mut terms);
        Ok(Some(Losses {
            net,
            rec_att_cut: None,
            split: None,
            dis: Tensor::zeros((), DType::F32, &self.device)?,
            terms,
        }))
    }

    /// `out` with the classifier's logits taken, in this order, from the
    /// local features of the frames `x` when the network has that
    /// classifier ([`ModelConfig::local_classifier`]; `mode` is the pass's),
    /// from the masked frames when the options say so
    /// ([`LossOptions::att_classify_masked`]), else as they are.
    fn classified(
        &self,
        out: &AttentionOut,
        x: &Tensor,
        masked: &Tensor,
        opts: &LossOptions,
        mode: Mode,
    ) -> Result<AttentionOut> {
        let Some(att) = &self.attention else {
            candle_core::bail!("no attention network");
        };
        let logits = match att.classify_local(x, &out.mask, mode)? {
            Some(l) => l,
            // Batch statistics of the masked frames, but the running
            // averages stay those of the full frames seen at run time.
            None if opts.att_classify_masked => {
                att.classify_masked(masked, &out.mask, Mode::Batch)?
            }
            None => return Ok(out.clone()),
        };
        Ok(AttentionOut {
            mask: out.mask.clone(),
            shape_logits: logits.0,
            colour_logits: logits.1,
        })
    }

    /// The classification loss of the negatives against class 0 — the
    /// clean frames (O_D, O_EA) under the absent objects' codes
    /// ([`LossOptions::att_negatives`]), the cluttered ones (O_EAC, O_RC)
    /// under theirs ([`LossOptions::att_clutter_negatives`]) — and how many
    /// frames it averages (`None` without any). One pass with batch
    /// statistics that leaves the running averages alone.
    fn negatives(
        &self,
        b: &TrainBatch,
        x_all: &Tensor,
        kinds: &[Stream],
        n: usize,
        opts: &LossOptions,
    ) -> Result<Option<(Tensor, usize)>> {
        let mut xs = Vec::new();
        let mut codes = Vec::new();
        for (i, k) in kinds.iter().enumerate() {
            if opts.att_negatives && matches!(k, Stream::D | Stream::Ea) {
                xs.push(x_all.narrow(0, i * n, n)?);
                codes.push(b.negative13.clone());
            }
            if !opts.att_clutter_negatives {
                continue;
            }
            for neg in b.clutter_negatives.iter().filter(|g| g.stream == *k) {
                if neg.rows.dim(0)? > 0 {
                    xs.push(x_all.narrow(0, i * n, n)?.index_select(&neg.rows, 0)?);
                    codes.push(neg.code13.clone());
                }
            }
        }
        if xs.is_empty() {
            return Ok(None);
        }
        let x = Tensor::cat(&xs, 0)?;
        let m = x.dim(0)?;
        let codes = Tensor::cat(&codes, 0)?;
        let Some((out, masked)) = self.attend_with(&x, &codes, Mode::Batch, opts.mask_grad)? else {
            return Ok(None);
        };
        let out = self.classified(&out, &x, &masked, opts, Mode::Batch)?;
        let none = Tensor::zeros(m, DType::U32, &self.device)?;
        let cls = ((cross_entropy(&out.shape_logits, &none)?
            + cross_entropy(&out.colour_logits, &none)?)?
            / 2.0)?;
        Ok(Some((cls, m)))
    }

    /// The similarity of O_RC frames and their clean twins, masked
    /// ([`LossOptions::att_rc_pairs`]): both in one attention pass with
    /// batch statistics that leaves the running averages alone, so the two
    /// masks of a pair are normalised alike. `None` without the option,
    /// twins or an O_RC stream.
    fn rc_pair_term(
        &self,
        b: &TrainBatch,
        kinds: &[Stream],
        n: usize,
        opts: &LossOptions,
    ) -> Result<Option<Tensor>> {
        let (Some(tw), Some(i)) = (
            b.rc_twins.as_ref().filter(|_| opts.att_rc_pairs),
            kinds.iter().position(|&k| k == Stream::Rc),
        ) else {
            return Ok(None);
        };
        let m = tw.rows.dim(0)?;
        if m == 0 {
            return Ok(None);
        }
        let rc = b.images[i].1.index_select(&tw.rows, 0)?;
        debug_assert_eq!(b.images[i].1.dim(0)?, n);
        let code = b.task13.index_select(&tw.rows, 0)?;
        let x = Tensor::cat(&[&rc, &tw.images], 0)?;
        let Some((_, masked)) = self.attend_with(
            &x,
            &Tensor::cat(&[&code, &code], 0)?,
            Mode::Batch,
            opts.mask_grad,
        )?
        else {
            return Ok(None);
        };
        Ok(Some(mse(
            &masked.narrow(0, 0, m)?,
            &masked.narrow(0, m, m)?,
        )?))
    }

    /// One motor step at run time: the mixture's most probable mean.
    pub fn motor_step(
        &self,
        task17: &Tensor,
        z: &Tensor,
        state: &mut MotorState,
    ) -> Result<Tensor> {
        self.motor.step(task17, z, state)?.mode_mean()
    }

    /// [`AsorModel::motor_step`] with the mixture's spread `[b]`
    /// ([`crate::nets::Mixture::spread`]).
    pub fn motor_step_spread(
        &self,
        task17: &Tensor,
        z: &Tensor,
        state: &mut MotorState,
    ) -> Result<(Tensor, Tensor)> {
        let mix = self.motor.step(task17, z, state)?;
        Ok((mix.mode_mean()?, mix.spread()?))
    }

    /// The generator's mean squared error `[b]` on the frames the encoder
    /// read: `generated` (the generator's output) against `input` (the
    /// masked frame with explicit attention, which the generator's second
    /// three channels reconstruct; else the frame, its first three).
    pub fn input_error(&self, input: &Tensor, generated: &Tensor) -> Result<Tensor> {
        let first = if self.config().method.explicit_attention() {
            3
        } else {
            0
        };
        generated
            .narrow(1, first, 3)?
            .sub(input)?
            .sqr()?
            .flatten_from(1)?
            .mean(1)
    }
}

/// The attention network's terms of one batch (unweighted).
struct AttentionTerms {
    l1: Tensor,
    /// The mean shortfall of the frames' open share below the area floor,
    /// when there is one.
    floor: Option<Tensor>,
    /// The mean excess of the frames' open share above the area ceiling,
    /// when there is one.
    ceiling: Option<Tensor>,
    cls: Tensor,
    /// Frames `cls` averages.
    frames: usize,
    /// The negatives' classification term, when they are used.
    neg: Option<Tensor>,
    sim: Option<Tensor>,
    /// Similarity on rendered pairs (O_RC and its clean twin).
    rc_pairs: Option<Tensor>,
}

impl AttentionTerms {
    /// Folds the negatives into the classification mean (frame-weighted).
    fn add_negatives(&mut self, neg: Option<(Tensor, usize)>) -> Result<()> {
        if let Some((cls, m)) = neg {
            let all = (self.frames + m) as f64;
            self.cls = ((&self.cls * (self.frames as f64 / all))? + (&cls * (m as f64 / all))?)?;
            self.frames += m;
            self.neg = Some(cls);
        }
        Ok(())
    }

    /// `cls + mask_terms · (2 · l1_scale · l1 + 20 · (floor + ceiling) + 10 · (sim + rc_scale · rc_pairs))`.
    fn weighted(&self, opts: &LossOptions) -> Result<Tensor> {
        let mut t = ((&self.l1 * (weights::ATT_L1 * opts.att_l1_scale * opts.mask_terms))?
            + (&self.cls * weights::ATT_CLASS)?)?;
        for band in [&self.floor, &self.ceiling].into_iter().flatten() {
            t = (t + (band * (weights::ATT_FLOOR * opts.mask_terms))?)?;
        }
        if let Some(sim) = &self.sim {
            t = (t + (sim * (weights::ATT_SIMILARITY * opts.mask_terms))?)?;
        }
        if let Some(rc) = &self.rc_pairs {
            t = (t + (rc * (weights::ATT_SIMILARITY * opts.att_rc_scale * opts.mask_terms))?)?;
        }
        Ok(t)
    }

    fn push_terms(&self, terms: &mut Vec<(&'static str, Tensor)>) {
        if let Some(sim) = &self.sim {
            terms.push(("att_similarity", sim.clone()));
        }
        if let Some(rc) = &self.rc_pairs {
            terms.push(("att_rc_pairs", rc.clone()));
        }
        terms.push(("att_l1", self.l1.clone()));
        if let Some(floor) = &self.floor {
            terms.push(("att_floor", floor.clone()));
        }
        if let Some(ceiling) = &self.ceiling {
            terms.push(("att_ceiling", ceiling.clone()));
        }
        terms.push(("att_class", self.cls.clone()));
        if let Some(neg) = &self.neg {
            terms.push(("att_negatives", neg.clone()));
        }
    }
}

/// L1 of the masks, the shortfall below the area floor (`floor` > 0) and
/// the excess above the ceiling (when there is one), shape + colour
/// classification against `(shape, colour)` labels, and
/// the similarity of the masked clean and cluttered frames (O_D / O_DA,
/// O_EA / O_EAC), over `kinds.len()` streams of `n` images each.
fn attention_terms(
    cfg: &ModelConfig,
    att: &AttentionOut,
    masked: &Tensor,
    kinds: &[Stream],
    n: usize,
    (shape_all, colour_all): (&Tensor, &Tensor),
    (floor, ceiling): (f64, Option<f64>),
) -> Result<AttentionTerms> {
    let ns = kinds.len();
    let a2 = cfg.att_side() * cfg.att_side();
    let l1 = (att.mask.sum_all()? / (ns * n * a2) as f64)?;
    let share = att.mask.mean(1)?;
    let floor = if floor > 0.0 {
        // floor − open share, clipped at 0, per frame; then the mean.
        Some(share.affine(-1.0, floor)?.relu()?.mean_all()?)
    } else {
        None
    };
    // open share − ceiling, clipped at 0, per frame; then the mean.
    let ceiling = match ceiling {
        Some(c) => Some(share.affine(1.0, -c)?.relu()?.mean_all()?),
        None => None,
    };
    let cls = ((cross_entropy(&att.shape_logits, shape_all)?
        + cross_entropy(&att.colour_logits, colour_all)?)?
        / 2.0)?;
    let idx = |k: Stream| kinds.iter().position(|&q| q == k);
    let part = |i: usize| masked.narrow(0, i * n, n);
    let mut sim = Vec::new();
    for (clean, clutter) in [(Stream::D, Stream::Da), (Stream::Ea, Stream::Eac)] {
        if let (Some(i), Some(j)) = (idx(clean), idx(clutter)) {
            sim.push(mse(&part(i)?, &part(j)?)?);
        }
    }
    let sim = if sim.is_empty() {
        None
    } else {
        Some(sum_of(&sim)?)
    };
    Ok(AttentionTerms {
        l1,
        floor,
        ceiling,
        cls,
        frames: ns * n,
        neg: None,
        sim,
        rc_pairs: None,
    })
}

fn sum_of(v: &[Tensor]) -> Result<Tensor> {
    let mut acc = v[0].clone();
    for t in &v[1..] {
        acc = (acc + t)?;
    }
    Ok(acc)
}

fn mean_of(v: &[Tensor]) -> Result<Tensor> {
    sum_of(v)? / v.len() as f64
}
